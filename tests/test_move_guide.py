"""The moving task's guide (``move.guide="route"``): the route, the reference's rule by hand, the
observation and state it adds, and the deep methods trained with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import load_script
from swarmq_torch import train
from swarmq_torch.config import ConfigError
from swarmq_torch.envs.moving import MoveEnv
from swarmq_torch.sim import move_guide
from swarmq_torch.sim import move_policies as mp
from swarmq_torch.sim.moving import STAY, MoveConfig, move_map, move_maps
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig, make_world

GUIDED = MoveConfig(guide="route")
LEFT = 2


def open_env(**kw) -> MoveEnv:
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    return MoveEnv(move_map(w, GUIDED), move=GUIDED, **kw)


def test_the_route_is_a_cheapest_leader_path_from_its_start_to_its_goal_slot():
    maps = move_maps("move-50-9:validation", 4, GUIDED)
    env = MoveEnv(maps, batch_size=4, move=GUIDED)
    H = env.tables.height
    L, rel, clash = mp.leader_frame(maps, H)
    field = mp.planned_field(maps, env.tables, L, clash)[:, -1]  # [M, S]
    routes = env._guide
    assert torch.equal(routes.rel, rel[0])
    for i, m in enumerate(maps):
        n = int(routes.length[i, 0])
        path = routes.cells[i, 0, :n]
        assert int(path[0]) == int(env.tables.starts[i, L[i]])
        gx, gy = m.goal[int(L[i])]
        assert int(path[-1]) == gx * H + gy
        assert (routes.cells[i, 0, n:] == path[-1]).all()  # padded with the last cell
        xy = torch.stack([path // H, path % H], -1)
        assert ((xy[1:] - xy[:-1]).abs().sum(-1) == 1).all()  # one move per step
        assert not m.world.obstacles[xy[:, 0], xy[:, 1]].any()
        assert (field[i, path[1:]] < field[i, path[:-1]]).all()  # down the leader's field
        cost = (1 + mp.CLEARANCE * clash[i][path[1:]]).sum()
        assert int(cost) == int(field[i, path[0]])  # a cheapest path of the leader's costs


def test_the_reference_moves_on_waits_on_a_lagging_formation_at_most_guide_wait_steps():
    env = open_env()
    env.reset()
    scale = float(env.observer.r)  # guide_offset is in view radii, clipped to [-1, 1]
    assert (env.observation()["guide_offset"] == 0).all() and int(env.ref[0]) == 0
    refs = []
    for _ in range(10):  # nobody moves: the reference runs 2 ahead, then waits 3 steps per cell
        env.advance(torch.full((1, 4), STAY))
        refs.append(int(env.ref[0]))
    assert refs == [1, 2, 3, 3, 3, 3, 4, 4, 4, 4]
    off = env.observation()["guide_offset"][0] * scale
    assert (off == torch.tensor([-4.0, 0.0])).all()  # every slot 4 cells left (radius 5)
    refs = []
    for _ in range(6):  # the formation walks left: 2 behind, the reference moves every step
        env.advance(torch.full((1, 4), LEFT))
        refs.append(int(env.ref[0]))
    assert refs == [5, 5, 6, 7, 8, 9] and int(env.waited[0]) == 0


def test_advance_ref_by_hand():
    ref, waited = torch.tensor([0, 5, 5, 9, 2]), torch.tensor([0, 0, 3, 0, 1])
    behind = torch.tensor([2, 3, 3, 0, 0])
    last = torch.tensor([9, 9, 9, 9, 9])
    running = torch.tensor([True, True, True, True, False])
    r, w = move_guide.advance_ref(ref, waited, behind, last, 2, 3, running)
    assert r.tolist() == [1, 5, 6, 9, 2] and w.tolist() == [0, 1, 0, 0, 1]


def test_the_guide_is_in_the_state_the_spec_and_the_observation_size():
    from torchrl.envs.utils import check_env_specs

    env = open_env(batch_size=2)
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "observation"].shape[-1] == env.obs_size == env.observer.size + 6
    assert {"ref"} <= set(env.obs_state()) and "guide" in td.keys()
    for _ in range(3):
        env.advance(torch.full((2, 4), STAY))
    saved = env.get_state()
    fresh = open_env(batch_size=2)
    fresh.set_state(saved)
    assert torch.equal(fresh.ref, env.ref) and torch.equal(fresh.waited, env.waited)
    assert torch.equal(fresh.observe(), env.observe())
    bad = {**saved, "ref": torch.full((2,), 10**6)}
    with pytest.raises(ValueError, match="env state ref: outside"):
        fresh.set_state(bad)
    task = TaskConfig(kind="move", move=GUIDED)
    w = make_world(WorldConfig())
    assert task.observation_size(w) == TaskConfig(kind="move").observation_size(w) + 2
    with pytest.raises(ConfigError, match="move.guide"):
        TaskConfig.from_dict({"kind": "move", "move": {"guide": "leader"}})


def test_a_guided_env_keeps_the_task_and_its_rewards():
    """The guide adds an observation; the baselines' episodes are those without it."""
    maps = move_maps("move-50-9:validation", 5, MoveConfig())
    plain = [move_map(m.world, GUIDED) for m in maps]
    a = mp.POLICY_MAKERS["leader"]
    from swarmq_torch.envs.moving import run_episodes

    assert run_episodes(a, maps, 400) == run_episodes(a, plain, 400, move=GUIDED)


def test_the_guide_reward_is_the_lag_from_the_slot_shown():
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    mv = MoveConfig(guide="route", guide_reward=-0.5)
    env = MoveEnv(move_map(w, mv), move=mv)
    env.reset()
    _, r, _ = env.advance(torch.full((1, 4), STAY))  # shown ref 0: on its slot, no lag
    assert torch.allclose(r, torch.full((1, 4), -1.0))
    _, r, _ = env.advance(torch.full((1, 4), STAY))  # shown ref 1: one cell behind
    assert torch.allclose(r, torch.full((1, 4), -1.5))
    _, r, _ = env.advance(torch.full((1, 4), LEFT))  # shown ref 2, one cell on: still one behind
    assert torch.allclose(r, torch.full((1, 4), -1.5))


def test_the_guides_shaping_is_its_lag_by_hand():
    from swarmq_torch.learn.deep.shaping import Shaping

    env = open_env()
    env.reset()
    sh = Shaping(env, 0.5, 0.9, "cpu")
    before = {k: v.clone() for k, v in env.obs_state().items()}
    env.advance(torch.full((1, 4), STAY))  # ref 0 -> 1: every agent one cell behind
    after = {k: v.clone() for k, v in env.obs_state().items()}
    bonus = sh.bonus_of(env.map_idx, before, after, torch.zeros(1, 4, dtype=torch.bool))
    assert torch.allclose(bonus, torch.full((1, 4), 0.9 * -0.5 * 1 - 0.0))


# --------------------------------------------------------------------------- deep methods
GUIDED_TASK = dict(kind="move", max_steps=40, view_radius=2, world=dict(width=8, height=8, agents=2),
                   maps=dict(density_min=0.0, density_max=0.1, n_train=16),
                   move=dict(waypoints=[[2, 0]], guide="route", guide_slack=1))  # fmt: skip


def tiny_guided(**kw):
    from swarmq_torch import DQNConfig

    base = dict(frames=1024, num_envs=8, steps_per_batch=8, eval_max_steps=40, learning_starts=64,
                batch_size=16, buffer_size=2000, eps_frames=1000, hidden=32, eval_maps=3,
                threads=1, log_seconds=1e9, checkpoint_frames=10**9, shaping=0.5)  # fmt: skip
    task = kw.pop("task", GUIDED_TASK)
    return DQNConfig.from_dict({**base, **kw, "task": task})


def _weights(res) -> dict:
    return {k: v.detach().clone() for k, v in res.value.state_dict().items()}


def test_guided_the_fused_loop_is_the_torchrl_loop_and_resumes_exactly(tmp_path):
    a = train(
        tiny_guided(loop="torchrl", method="dqn-sie-distill", distill_every=8, distill_steps=2)
    )
    b = train(tiny_guided(loop="fused", method="dqn-sie-distill", distill_every=8, distill_steps=2))
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes
    assert "ref" in b.run.replay.state
    whole = train(tiny_guided(), out=tmp_path / "whole")
    part = tmp_path / "part"
    train(tiny_guided(), out=part, stop_after=3 * 64)
    resumed = train(tiny_guided(), out=part, resume=True)
    wa, wb = _weights(whole), _weights(resumed)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("lag", ["way", "map"])
def test_with_a_way_lag_the_maps_reach_and_the_action_mask_the_fused_loop_is_the_torchrl_loop(lag):
    move = {**GUIDED_TASK["move"], "guide_path": True, "guide_lag": lag, "guide_reach": "map"}
    task = {**GUIDED_TASK, "move": move}
    runs = [train(tiny_guided(loop=loop, task=task, action_mask=True))
            for loop in ("torchrl", "fused")]  # fmt: skip
    wa, wb = _weights(runs[0]), _weights(runs[1])
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert runs[0].run.counters.episodes == runs[1].run.counters.episodes
    # A masked network's episodes never move an agent into a wall (stay is legal, so it may wait).
    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, NetworkMover, eval_task

    cfg = runs[1].run.cfg
    maps = cfg.task.map_set("heldout", 3)
    weights = {k: v for k, v in runs[1].value.state_dict().items()}
    pol = LoadedPolicy(cfg, weights, 2).policy(maps[0], 0.0, eval_task(cfg))
    mover = NetworkMover(pol)
    acts = []

    class Recording:
        def bind(self, env):
            act = mover.bind(env)

            def rec(pos, t, stage):
                a = act(pos, t, stage)
                acts.append(torch.gather(env.action_mask(), 2, a[..., None]).all())
                return a

            return rec

    run_episodes(Recording(), maps, 40, move=cfg.task.move, view_radius=cfg.task.view_radius)
    assert acts and all(bool(x) for x in acts)


def test_guided_observations_are_rebuilt_from_the_stored_state():
    from swarmq_torch.learn.deep.run import DeepRun

    run = DeepRun(tiny_guided())
    env, g = run.env, torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(40):
        state = {k: v.clone() for k, v in env.obs_state().items()}
        seen |= set(np.unique(state["ref"].numpy()).tolist())
        assert torch.equal(
            env.observe_state(env.map_idx.clone(), state)["observation"], env.observe()
        )
        env.advance(torch.randint(0, 5, env.pos.shape, generator=g))
        env.reset_worlds(env.over)
    assert len(seen) > 2
    run.close()


def test_the_leaders_step_is_the_cheapest_not_the_lowest_cost_to_go():
    """A neighbour lower on the field behind an expensive cell loses to a dearer-field cheap one."""
    field = torch.tensor([[7, 5, 6, 0]])  # cost-to-go of cells 0..3
    tau = torch.tensor([[1, 9, 1, 1]])  # entering cell 1 costs 9: 14 that way, 7 by cell 2
    nxt5 = torch.tensor([[1, 2, 0, 0, 0]])  # up, down, left and right (walls), stay
    assert mp.leader_move(field, tau, nxt5, torch.tensor([0]), torch.tensor([False])).item() == 1
    assert mp.leader_move(field, tau, nxt5, torch.tensor([0]), torch.tensor([True])).item() == STAY


# --------------------------------------------------------------------------- the path feature
PATHED = MoveConfig(guide="route", guide_path=True)


def _scattered_env(n=6, steps=25):
    maps = move_maps("move-50-16:validation", n, PATHED)
    env = MoveEnv(maps, batch_size=n, move=PATHED, view_radius=3)
    env.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        env.advance(torch.randint(0, 5, env.pos.shape, generator=g))
    return env


def _window_args():
    """A scattered env, its state and the arguments of ``window_ways`` on it (view radius 3)."""
    env = _scattered_env()
    st = env.obs_state()
    pos = st["pos"].long()
    xy = env.xy(pos)
    nxt = env.tables.next_state[env.map_idx[:, None], pos]
    slots = env.guided_slots(env.map_idx, st)
    return (
        env,
        st,
        pos,
        xy,
        slots,
        (env._walls, env.map_idx, xy, slots, env.xy(nxt) - xy[..., None, :], 3),
    )


def test_the_path_bits_of_both_backends_agree_and_point_down_a_bfs_inside_the_view():
    from swarmq_torch.sim.bounds import bfs_fields

    env, st, pos, xy, slots, args = _window_args()
    bits = move_guide.path_steps(*args, backend="torch")
    if move_guide._NUMBA:
        assert torch.equal(bits, move_guide.path_steps(*args, backend="numba"))
    assert torch.equal(bits, st["hint"])
    # Where the slot is near and free, a set bit is a move down the map's own BFS field.
    obst = np.stack([m.world.obstacles for m in env.maps])
    field = torch.from_numpy(bfs_fields(obst, slots.numpy())).long()  # [B, K, S]
    steps = move_guide.unpack_steps(bits)
    near = move_guide.lag(xy, slots) <= 2
    here = torch.gather(field, 2, pos[..., None])[..., 0]
    nxt = env.tables.next_state[env.map_idx[:, None], pos]
    down = torch.gather(field, 2, nxt) < here[..., None]
    checked = near[..., None] & (steps > 0)
    assert checked.any() and down[checked].all()
    with pytest.raises(ValueError, match="backend: got 'gpu'"):
        move_guide.path_steps(*args, backend="gpu")


def test_path_bits_by_hand_around_a_wall():
    walls = move_guide.padded_walls(torch.zeros(1, 5, 5, dtype=torch.bool), 2)
    walls[0, 2 + 3, 2 + 2] = True  # a wall at (3, 2), between the agent at (2, 2) and its slot
    step = torch.tensor([[[[0, 1], [0, -1], [-1, 0], [0, 0]]]])  # up, down, left; right: the wall
    for backend in ("torch", "numba") if move_guide._NUMBA else ("torch",):
        bits = move_guide.path_steps(walls, torch.tensor([0]), torch.tensor([[[2, 2]]]),
                                     torch.tensor([[[4, 2]]]), step, 2, backend=backend)  # fmt: skip
        # The way round the wall goes up or down (4 steps), not left or into the wall.
        assert move_guide.unpack_steps(bits)[0, 0].tolist() == [1.0, 1.0, 0.0, 0.0]
        on = move_guide.path_steps(walls, torch.tensor([0]), torch.tensor([[[4, 2]]]),
                                   torch.tensor([[[4, 2]]]), step, 2, backend=backend)  # fmt: skip
        assert int(on) == 0  # on the slot: no move shortens the way


def test_the_maps_reach_by_hand_a_way_out_of_a_window_that_holds_none():
    walls = move_guide.padded_walls(torch.zeros(1, 9, 9, dtype=torch.bool), 2)
    walls[0, 2 + 3, 2 + 2 : 2 + 9] = True  # a wall along x = 3 from y = 2 up: the gap is below
    step = torch.tensor([[[[0, 1], [0, -1], [-1, 0], [0, 0]]]])  # up, down, left; right: the wall
    at, slot = torch.tensor([[[2, 4]]]), torch.tensor([[[8, 4]]])  # the slot beyond the window
    for backend in ("torch", "numba") if move_guide._NUMBA else ("torch",):
        args = (walls, torch.tensor([0]), at, slot, step, 2)
        assert int(move_guide.path_steps(*args, backend=backend)) == 0  # the window: no way
        bits = move_guide.path_steps(*args, backend=backend, reach="map")
        assert move_guide.unpack_steps(bits)[0, 0].tolist() == [0.0, 1.0, 0.0, 0.0]  # down, round
        win = move_guide.window_ways(*args, backend=backend)[1]
        assert torch.equal(move_guide.window_ways(*args, backend=backend, reach="map")[1], win)
        home = move_guide.path_steps(walls, torch.tensor([0]), slot, slot, step, 2, backend=backend,
                                     reach="map")  # fmt: skip
        assert int(home) == 0
    with pytest.raises(ValueError, match="reach: got 'far'"):
        move_guide.path_steps(*args, reach="far")


def test_the_maps_reach_of_both_backends_agrees_and_points_down_the_maps_bfs_where_used():
    from swarmq_torch.sim.bounds import bfs_fields

    env, st, pos, xy, slots, args = _window_args()
    bits, way = move_guide.window_ways(*args, backend="torch", reach="map")
    if move_guide._NUMBA:
        nb_bits, nb_way = move_guide.window_ways(*args, backend="numba", reach="map")
        assert torch.equal(bits, nb_bits) and torch.equal(way, nb_way)
    win_bits, win_way = move_guide.window_ways(*args, backend="torch")
    assert torch.equal(way, win_way)
    aim = slots - xy + 3
    blind = ((aim < 0) | (aim > 6)).any(-1) | ((win_bits == 0) & (win_way > 0))
    assert blind.any() and (~blind).any() and torch.equal(bits[~blind], win_bits[~blind])
    obst = np.stack([m.world.obstacles for m in env.maps])
    field = torch.from_numpy(bfs_fields(obst, slots.numpy())).long()  # [B, K, S]
    here = torch.gather(field, 2, pos[..., None])[..., 0]
    nxt = env.tables.next_state[env.map_idx[:, None], pos]
    down = (torch.gather(field, 2, nxt) < here[..., None]).float()  # a wall's move stays: never
    assert torch.equal(move_guide.unpack_steps(bits)[blind], down[blind])
    assert (bits[blind] != win_bits[blind]).any()  # the whole map's way is not the window's
    mv = MoveConfig(guide="route", guide_path=True, guide_reach="map")
    m_env = MoveEnv(env.maps, batch_size=len(env.maps), move=mv, view_radius=3)
    assert torch.equal(m_env._path_bits(env.map_idx, st), bits)
    with pytest.raises(ConfigError, match="guide_reach"):
        MoveConfig(guide_reach="far")


def test_the_way_by_hand_around_a_wall_beyond_the_window_and_with_no_way():
    walls = move_guide.padded_walls(torch.zeros(1, 9, 9, dtype=torch.bool), 2)
    walls[0, 2 + 3, 2 + 2] = True  # a wall at (3, 2), between the agent at (2, 2) and the slot
    boxed = walls.clone()  # the agent walled in on its cell: no way inside the window
    boxed[0, 2 + 1, 2 + 2] = boxed[0, 2 + 2, 2 + 1] = boxed[0, 2 + 2, 2 + 3] = True
    step = torch.zeros(1, 1, 4, 2, dtype=torch.long)

    def way(at, slot, backend, w=walls):
        return int(move_guide.window_ways(w, torch.tensor([0]), torch.tensor([[at]]),
                                          torch.tensor([[slot]]), step, 2, backend=backend)[1])  # fmt: skip

    for backend in ("torch", "numba") if move_guide._NUMBA else ("torch",):
        assert way([2, 2], [4, 2], backend) == 4  # round the wall: L1 is 2
        assert way([2, 2], [2, 2], backend) == 0
        assert way([2, 2], [2, 3], backend) == 1
        assert way([0, 0], [8, 0], backend) == 8  # slot 6 cells beyond the window: 2 inside + 6
        assert way([2, 2], [4, 2], backend, boxed) == 2 * 5 + 1  # the cut (2 (2r + 1)) plus 1
        assert way([2, 2], [2, 8], backend, boxed) == 2 * 5 + 1 + 4  # and the rest beyond it


def test_the_way_lag_of_both_backends_agrees_is_never_below_l1_and_drives_the_guide():
    env, st, pos, xy, slots, args = _window_args()
    bits, way = move_guide.window_ways(*args, backend="torch")
    if move_guide._NUMBA:
        nb_bits, nb_way = move_guide.window_ways(*args, backend="numba")
        assert torch.equal(bits, nb_bits) and torch.equal(way, nb_way)
    l1 = move_guide.lag(xy, slots)
    assert (way >= l1).all() and (way > l1).any()  # the scattered agents have walls in the way
    mv = MoveConfig(guide="route", guide_path=True, guide_lag="way")
    w_env = MoveEnv(env.maps, batch_size=len(env.maps), move=mv, view_radius=3)
    w_env.set_state(env.get_state())
    assert torch.equal(w_env.guide_lag(w_env.map_idx, st), way)
    assert torch.equal(env.guide_lag(env.map_idx, st), l1)
    with pytest.raises(ConfigError, match="guide_lag"):
        MoveConfig(guide_lag="bfs")


def test_the_map_lag_is_the_maps_bfs_way_in_both_backends():
    from swarmq_torch.sim.bounds import bfs_fields

    env, st, pos, xy, slots, args = _window_args()
    mv = MoveConfig(guide="route", guide_path=True, guide_lag="map")
    m_env = MoveEnv(env.maps, batch_size=len(env.maps), move=mv, view_radius=3)
    m_env.set_state(env.get_state())
    lag = m_env.guide_lag(m_env.map_idx, st)
    obst = np.stack([m.world.obstacles for m in env.maps])
    field = torch.from_numpy(bfs_fields(obst, slots.numpy())).long()  # [B, K, S]
    assert torch.equal(lag, torch.gather(field, 2, pos[..., None])[..., 0])
    l1 = move_guide.lag(xy, slots)
    assert (lag >= l1).all() and (lag > l1).any()  # the scattered agents have walls in the way
    K, (walls, m, _, _, step, r) = xy.shape[1], args
    flat = (walls, m.repeat_interleave(K), (xy + r).flatten(0, 1), (slots + r).flatten(0, 1),
            step.flatten(0, 1))  # fmt: skip
    ways = [
        move_guide.map_ways(*flat, backend=b) for b in ("torch", "numba")[: 1 + move_guide._NUMBA]
    ]
    assert all(torch.equal(w[0], ways[0][0]) and torch.equal(w[1], ways[0][1]) for w in ways)
    boxed = move_guide.padded_walls(torch.zeros(1, 5, 5, dtype=torch.bool), 1)
    boxed[0, 1 + 2, 1:6] = True  # a wall across x = 2: no way from x = 0 to x = 4
    bits, far = move_guide.map_ways(boxed, torch.tensor([0]), torch.tensor([[1, 1]]),
                                    torch.tensor([[5, 1]]), torch.zeros(1, 4, 2, dtype=torch.long))  # fmt: skip
    assert int(bits) == 0 and int(far) == 7 * 7  # no way: the padded map's cell count


@pytest.mark.parametrize("lag, expected", [("way", -1.5), ("map", -1.5)])
def test_the_guide_reward_pays_the_way_lag(lag, expected):
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    mv = MoveConfig(guide="route", guide_reward=-0.5, guide_lag=lag)
    env = MoveEnv(move_map(w, mv), move=mv)
    env.reset()
    env.advance(torch.full((1, 4), STAY))
    _, r, _ = env.advance(torch.full((1, 4), STAY))  # shown ref 1: one cell behind, no wall
    assert torch.allclose(r, torch.full((1, 4), expected))


def test_the_path_feature_is_in_the_observation_and_rebuilt_from_the_state():
    env = _scattered_env(n=3, steps=10)
    assert env.obs_size == env.observer.size + 10
    assert env.obs_state_spec()["hint"][1] == torch.uint8
    state = {k: v.clone() for k, v in env.obs_state().items()}
    assert torch.equal(env.observe_state(env.map_idx.clone(), state)["observation"], env.observe())
    assert env.observation()["guide_step"].shape == (3, 16, 4)


def test_the_guided_planner_follows_the_guide_from_the_command_line(tmp_path):
    import json

    from swarmq_torch.cli import main

    out = tmp_path / "g.json"
    assert main(["evaluate", "--task", "move", "--policy", "guided", "--maps", "move-50-9",
                 "--n-maps", "2", "--out", str(out)]) in (0, None)  # fmt: skip
    rep = json.loads(out.read_text())
    assert rep["success_rate"]["mean"] == 1.0 and rep["move"]["guide"] == "route"


def test_a_run_whose_maps_file_lists_the_whole_move_table_is_still_read(tmp_path):
    """Runs written before the move table grew list all its fields in maps.json: read back, only
    the fields that make maps must match; an edited map field is refused."""
    import json

    from swarmq_torch.runs.evaluation import evaluate_run

    out = tmp_path / "run"
    train(tiny_guided(frames=128, eval_maps=0), out=out)
    d = json.loads((out / "maps.json").read_text())
    assert set(d["move"]) == {"goal_x", "goal_y", "start", "waypoints"}
    d["move"] = {**d["move"], "step_reward": -1.0, "deviation_reward": -0.1}  # the old file
    (out / "maps.json").write_text(json.dumps(d, indent=1))
    assert evaluate_run(out, n_maps=2)["task"] == "move"
    d["move"]["goal_x"] = 1
    (out / "maps.json").write_text(json.dumps(d, indent=1))
    with pytest.raises(ValueError, match="maps.json is missing or differs"):
        evaluate_run(out, n_maps=2)


def test_the_follow_rate_and_masked_eval_scripts_run_on_a_guided_run(tmp_path, capsys):
    """One subprocess run per script (its command line as a user types it); the other cases call
    its ``main`` in this process."""
    import json
    import subprocess
    import sys

    def last_json(text):
        return json.loads(text.strip().splitlines()[-1])

    out = tmp_path / "run"
    train(tiny_guided(frames=128, eval_maps=0), out=out)
    follow, follow_mod = load_script("move_follow_rate")
    done = subprocess.run([sys.executable, str(follow), "--run", str(out), "--maps", "heldout",
                           "--n-maps", "2", "--steps", "5"], capture_output=True, text=True,
                          check=True)  # fmt: skip
    rep = last_json(done.stdout)
    assert rep["maps"] == 2 and set(rep) == {"maps", "l1", "path"}
    capsys.readouterr()
    follow_mod.main(["--policy", "guided", "--maps", "move-50-9", "--n-maps", "2", "--steps", "5"])
    rep = last_json(capsys.readouterr().out)
    assert rep["maps"] == 2 and set(rep) == {"maps", "l1", "path"}
    with pytest.raises(SystemExit) as bad:
        follow_mod.main([])
    assert bad.value.code == 2 and "give --run or --policy" in capsys.readouterr().err
    masked, masked_mod = load_script("move_masked_eval")
    done = subprocess.run([sys.executable, str(masked), "--run", str(out), "--maps", "heldout",
                           "--n-maps", "2"], capture_output=True, text=True, check=True)  # fmt: skip
    rep = last_json(done.stdout)
    assert rep["maps"] == 2 and rep["trained_masked"] is False
    assert 0 <= rep["masked"] <= 1 and 0 <= rep["unmasked"] <= 1
    from swarmq_torch.runs.evaluation import evaluate_run

    report = tmp_path / "ev.json"
    report.write_text(json.dumps(evaluate_run(out, "heldout", 2)))
    capsys.readouterr()
    masked_mod.main(
        ["--run", str(out), "--maps", "heldout", "--n-maps", "2", "--walls", str(report)]
    )
    rep = last_json(capsys.readouterr().out)
    failed = sum(r["success_rate"] == 0 for r in json.loads(report.read_text())["per_map"])
    assert (
        rep["failed_maps"] == failed and rep["agents_into_a_wall"] >= rep["of_them_with_a_path_bit"]
    )
    masked_mod.main(
        ["--run", str(out), "--maps", "heldout", "--n-maps", "2", "--stuck", str(report)]
    )
    maps = last_json(capsys.readouterr().out)
    assert len(maps) == failed and all(m["agents"] for m in maps)  # a failed map has an agent off
    for a in (a for m in maps for a in m["agents"]):
        assert 1 <= a["cells_in_last_40_steps"] <= 40 and 0 <= a["guide_step_bits"] <= 15
    old = json.loads(report.read_text())
    del old["action_mask"]
    report.write_text(json.dumps(old))
    with pytest.raises(SystemExit):
        masked_mod.main(
            ["--run", str(out), "--maps", "heldout", "--n-maps", "2", "--stuck", str(report)]
        )
    assert "does not say how the network acted" in capsys.readouterr().err


def test_the_follower_recipe_file_is_the_documented_command():
    """``scripts/move_follower.toml`` and the training command of docs/moving.md build one config."""
    import shlex
    from pathlib import Path

    from swarmq_torch.cli import build_config, make_parser

    root = Path(__file__).parents[1]
    doc = (root / "docs" / "moving.md").read_text()
    start = doc.index("python3 -m swarmq_torch train --task move --method dqn-shared --seed $s")
    cmd = doc[start : doc.index("--out runs/move-lagmap-s$s", start)].replace("\\\n", " ")
    argv = [
        *shlex.split(cmd.replace("$s", "0"))[3:],
        "--out",
        "x",
    ]  # after "python3 -m swarmq_torch"
    parser = make_parser()
    documented = build_config(parser.parse_args(argv)).to_dict()
    recipe = root / "scripts" / "move_follower.toml"
    args = parser.parse_args(["train", "--config", str(recipe), "--seed", "0", "--out", "x"])
    from_file = build_config(args)
    assert from_file.to_dict() == documented
    assert documented["task"]["move"]["guide_lag"] == "map"  # the block this test reads
