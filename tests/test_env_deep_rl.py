"""FormationEnv for deep RL: observations, TorchRL conventions, rendering, devices (adapters and the
recipe: test_ecosystem.py)."""

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Unbounded
from torchrl.envs import Compose, RewardSum, TensorDictPrimer, TransformedEnv, check_env_specs
from torchrl.modules import MLP, QValueModule
from torchrl.record import PixelRenderTransform

from conftest import SMALL, tiny_world
from swarmq_torch.envs.formation import CELL_PX, COLOURS, FormationEnv
from swarmq_torch.sim.observations import LOCAL_CHANNELS, OBS_KINDS
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig, make_world

ROOT = Path(__file__).resolve().parents[1]


def small(**kw):
    return WorldConfig(**{**SMALL, **kw})


@pytest.mark.parametrize("obs", OBS_KINDS)
@pytest.mark.parametrize("B,maps", [(1, 1), (3, 1), (3, 3)])
def test_check_env_specs_for_every_observation(obs, B, maps):
    worlds = [make_world(small(seed=s)) for s in range(maps)]
    env = FormationEnv(worlds, batch_size=B, obs=obs, max_steps=30)
    check_env_specs(env)
    td = env.rollout(35, break_when_any_done=False)
    o = td["next", "agents", "observation"]
    assert (
        o.dtype == torch.float32 and o.shape[:3] == (B, 35, 4) and o.shape[-1] == env.observer.size
    )


# --------------------------------------------------------------------------- the local view
HAND = ["..T..", ".#...", "..A..", "A...T"]  # 5 x 4, top row first


def expected_view(world, pos, taken, r):
    """The documented local view, cell by cell, in plain Python."""
    H, K = world.height, len(pos)
    cells = [(int(s) // H, int(s) % H) for s in pos]
    targets = [tuple(map(int, t)) for t in world.targets]
    side = 2 * r + 1
    out = np.zeros((K, len(LOCAL_CHANNELS), side, side), dtype=np.float32)
    for k, (x, y) in enumerate(cells):
        for u in range(side):
            for v in range(side):
                cx, cy = x + u - r, y + v - r
                inside = 0 <= cx < world.width and 0 <= cy < H
                out[k, 0, u, v] = 1.0 if not inside else float(world.obstacles[cx, cy])
                out[k, 1, u, v] = sum(1 for i, c in enumerate(cells) if i != k and c == (cx, cy))
                for j, t in enumerate(targets):
                    if t == (cx, cy):
                        out[k, 3 if taken[j] else 2, u, v] = 1.0
                out[k, 4, u, v] = float(inside and world.in_rect(world.roi, cx, cy))
    return out


def test_the_local_view_by_hand():
    w = tiny_world(HAND, roi=[4, 0, 1, 1], base=[0, 0, 1, 1])
    env = FormationEnv(w, obs="local", view_radius=2, max_steps=10)
    td = env.reset()
    view = td["agents", "view"][0]  # [K, C, 5, 5]; agent 0 at (0, 0), agent 1 at (2, 1)
    assert view.shape == (2, 5, 5, 5)
    assert view[0, 0, :, :2].eq(1).all() and view[0, 0, :2, :].eq(1).all()  # outside the grid
    assert view[0, 0, 3, 4] == 1  # the obstacle at (1, 2)
    assert view[0, 1, 4, 3] == 1 and view[0, 1].sum() == 1  # agent 1, and not itself
    assert view[1, 0, :, 0].eq(1).all()  # below the bottom row
    assert view[1, 2, 2, 4] == 1 and view[1, 2, 4, 1] == 1  # the free targets (2, 3), (4, 0)
    assert view[1, 4, 4, 1] == 1 and view[1, 4].sum() == 1  # the one-cell ROI at (4, 0)
    vec = td["agents", "vector"][0, 1]
    assert torch.allclose(vec, torch.tensor([2 / 5, -1 / 4, 0.0, 2 / 4, 0.0]))
    flat = td["agents", "observation"][0]
    assert torch.equal(flat, torch.cat([view.flatten(1), td["agents", "vector"][0]], -1))


@pytest.mark.parametrize("seed", range(4))
def test_the_local_view_cell_by_cell_on_random_worlds(seed):
    w = make_world(small(seed=seed, obstacle_density=0.15))
    env = FormationEnv(w, batch_size=2, obs="local", view_radius=3, max_steps=50)
    env.set_seed(seed)
    td = env.reset()
    for _ in range(12):
        td = env.step(env.rand_action(td))["next"]
        for b in range(2):
            want = expected_view(w, env.pos[b].tolist(), env.taken[b].tolist(), 3)
            assert np.array_equal(td["agents", "view"][b].numpy(), want)


def test_coords_and_cell_observations():
    w = tiny_world(HAND, roi=[4, 0, 1, 1], base=[0, 0, 1, 1])
    env = FormationEnv(w, obs="coords", max_steps=10)
    o = env.reset()["agents", "observation"][0]
    assert torch.allclose(o[1], torch.tensor([2 / 4, 1 / 3, 0.0, 0, 1, 1, 1]))  # x, y, t, id, free
    cell = FormationEnv(w, obs="cell", max_steps=10).reset()
    assert torch.equal(cell["agents", "observation"][0].argmax(-1), cell["agents", "cell"][0])


# --------------------------------------------------------------------------- conventions
@pytest.mark.parametrize("bs", [3, [3], (3,), torch.Size([3])])
def test_batch_size_forms(bs):
    assert FormationEnv(small(), batch_size=bs).batch_size == torch.Size([3])


@pytest.mark.parametrize("bs", [0, [2, 3], "2", True, 1.5, []])
def test_bad_batch_sizes_name_the_argument(bs):
    with pytest.raises(ValueError, match="^batch_size: "):
        FormationEnv(small(), batch_size=bs)


def test_group_map_and_agent_names():
    env = FormationEnv(small())
    assert env.group_map == {"agents": ["agent_0", "agent_1", "agent_2", "agent_3"]}


def test_render_modes_and_pixels(capsys):
    env = FormationEnv(small(), batch_size=2, render_mode="rgb_array")
    env.reset()
    px = env.render()
    assert px.dtype == torch.uint8 and px.shape == (2, 12 * CELL_PX, 12 * CELL_PX, 3)
    x, y = (int(v) for v in env.worlds[0].starts[0])
    row, col = (11 - y) * CELL_PX, x * CELL_PX  # top row first
    assert px[0, row, col].tolist() == list(COLOURS["agent"])
    tx, ty = (int(v) for v in env.worlds[0].targets[0])
    assert px[1, (11 - ty) * CELL_PX, tx * CELL_PX].tolist() == list(COLOURS["free_target"])
    assert isinstance(env.render("ansi"), str) and env.render("ansi").count("\n") == 11
    assert env.render("human") is None and capsys.readouterr().out.count("world ") == 2
    with pytest.raises(ValueError, match="^mode: "):
        env.render("svg")
    with pytest.raises(ValueError, match="^render_mode: "):
        FormationEnv(small(), render_mode="svg")


def test_primer_pixels_and_reward_sum_infer_the_one_reset_key():
    base = FormationEnv(small(), batch_size=3, render_mode="rgb_array", max_steps=20)
    assert base.reset_keys == ["_reset"]
    env = TransformedEnv(
        base,
        Compose(
            TensorDictPrimer(hidden=Unbounded(shape=(8,)), expand_specs=True),
            RewardSum(in_keys=[("agents", "reward")], out_keys=[("agents", "episode_reward")]),
            PixelRenderTransform(),
        ),
    )
    check_env_specs(env)
    td = env.rollout(25, break_when_any_done=False)
    assert td["pixels"].shape == (3, 25, 12 * CELL_PX, 12 * CELL_PX, 3)
    assert td["hidden"].shape == (3, 25, 8)
    assert td["next", "agents", "episode_reward"].shape == (3, 25, 4, 1)


@pytest.mark.parametrize("which", ["composite", "leaf"])
def test_qvalue_module_recipes(which):
    env = FormationEnv(small(), batch_size=2, obs="coords")
    spec = env.full_action_spec_unbatched
    if which == "leaf":
        spec = spec["agents", "action"][0]  # one agent's Categorical(4)
    net = TensorDictModule(
        MLP(in_features=env.observer.size, out_features=4, num_cells=[16]),
        in_keys=[("agents", "observation")],
        out_keys=[("agents", "action_value")],
    )
    q = QValueModule(
        spec=spec,
        action_value_key=("agents", "action_value"),
        out_keys=[
            ("agents", "action"),
            ("agents", "action_value"),
            ("agents", "chosen_action_value"),
        ],
    )
    td = env.rollout(5, TensorDictSequential(net, q))
    assert td["agents", "action"].shape == (2, 5, 4)


def test_small_grids_get_fitting_defaults():
    w = make_world(WorldConfig(width=10, height=10, agents=4))
    assert w.base == (0, 0, 5, 5) and w.roi == (5, 5, 5, 5)
    assert make_world(WorldConfig()).roi == (42, 42, 8, 8)  # the paper's, unchanged
    with pytest.raises(ValueError, match="roi_size"):
        make_world(WorldConfig(width=10, height=10, agents=16))


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present")
def test_cuda_without_cuda_names_the_device():
    with pytest.raises(ValueError, match="^device: 'cuda' requested but CUDA is not available"):
        FormationEnv(small(), device="cuda")


def test_env_to_keeps_its_state_together():
    env = FormationEnv(small(), batch_size=2)
    env.rollout(3)
    assert env.to("cpu") is env and all(getattr(env, n).device.type == "cpu" for n in env.STATE)


@pytest.mark.gpu
def test_env_to_cuda_moves_its_state():
    env = FormationEnv(small(), batch_size=2).to("cuda")
    td = env.rollout(5)
    assert td.device.type == "cuda" and all(getattr(env, n).is_cuda for n in env.STATE)


def test_env_from_a_task_and_from_a_train_config():
    from swarmq_torch.learn.tabular.build import env_for
    from swarmq_torch.learn.tabular.config import TrainConfig

    cfg = TrainConfig(
        method="sql-sie", trials=3, task=TaskConfig(obs="coords", view_radius=2, world=small())
    )
    env = env_for(cfg)
    assert env.batch_size == torch.Size([3]) and env.observer.kind == "coords"
    assert env.tables.roi_border == "wall" and env.scheme == cfg.reward_scheme()
    bare = FormationEnv.from_config(cfg.task, batch_size=2)  # the task alone: SQL's rewards
    assert bare.tables.roi_border == "free" and bare.scheme.roi == 0.0
    per_trial = env_for(cfg.replace({"map_per_trial": True, "task.obs": "local"}))
    assert len(per_trial.worlds) == 3 and per_trial.observer.r == 2
    check_env_specs(per_trial)


def test_the_fused_local_view_is_the_torch_reference():
    """The numba routine of the local observation equals the torch code, bit for bit, on random
    states of several shapes (cells, taken targets, steps, maps)."""
    from swarmq_torch.sim import local_view
    from swarmq_torch.sim.maps import MapDistribution

    if not local_view.AVAILABLE:
        pytest.skip("numba is not installed")
    for W, K, r, M in ((12, 4, 2, 3), (30, 16, 4, 5), (20, 8, 5, 1)):
        task = TaskConfig(world=dict(width=W, height=W, agents=K), view_radius=r,
                          maps=MapDistribution(n_train=M))  # fmt: skip
        ob = FormationEnv.from_config(task, batch_size=3, seed=1).observer
        g = torch.Generator().manual_seed(W)
        for trial in range(10):
            N = 9
            args = (torch.randint(0, M, (N,), generator=g), torch.randint(0, W * W, (N, K), generator=g),
                    torch.rand(N, K, generator=g) < (1.0 if trial == 0 else 0.5),
                    torch.randint(0, 500, (N,), generator=g))  # fmt: skip
            ob.fast = True
            fast = ob(*args)
            ob.fast = False
            ref = ob(*args)
            for key in ("observation", "view", "vector"):
                assert torch.equal(fast[key], ref[key]), (W, K, r, key)


# --------------------------------------------------------------------------- the target path
def _bfs(world, goal, walls=()) -> dict:
    """Steps from every free cell to ``goal`` in plain Python (4-neighbour moves), the cells
    ``walls`` blocked too."""
    from collections import deque

    W, H = world.width, world.height
    dist, todo = {goal: 0}, deque([goal])
    while todo:
        x, y = todo.popleft()
        for nx, ny in ((x, y + 1), (x, y - 1), (x - 1, y), (x + 1, y)):
            blocked = world.obstacles[nx, ny] if 0 <= nx < W and 0 <= ny < H else True
            if not blocked and (nx, ny) not in walls and (nx, ny) not in dist:
                dist[(nx, ny)] = dist[(x, y)] + 1
                todo.append((nx, ny))
    return dist


def _nearest(fields: list, cell) -> float:
    return min((f[cell] for f in fields if cell in f), default=float("inf"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_target_path_points_along_shortest_paths_to_the_nearest_free_target(seed):
    """``("agents", "target_step")``: 1 for a move whose cell is nearer (by BFS, in plain Python
    here) to the nearest free target than the agent's; the observation ends with it."""
    world = make_world(small(seed=seed, obstacle_density=0.25))
    env = FormationEnv(world, batch_size=1, target_path=True, max_steps=30, seed=seed)
    td = env.reset()
    g = torch.Generator().manual_seed(seed)
    fields = [_bfs(world, tuple(map(int, t))) for t in world.targets]
    free_cells = (~torch.as_tensor(world.obstacles)).flatten().nonzero()[:, 0]
    for _ in range(5):
        pos = free_cells[torch.randint(len(free_cells), (1, env.n_agents), generator=g)]
        taken = torch.rand(1, env.n_agents, generator=g) < 0.5
        state = {"pos": pos, "taken": taken, "step": torch.zeros(1, dtype=torch.int64)}
        got = env.observe_state(torch.zeros(1, dtype=torch.int64), state)
        H = world.height
        free = [f for j, f in enumerate(fields) if not taken[0, j]]
        for k, s in enumerate(pos[0].tolist()):
            here = _nearest(free, (s // H, s % H))
            want = []
            for a in range(4):
                nxt = int(env.tables.next_state[0, s, a])
                want.append(float(_nearest(free, (nxt // H, nxt % H)) < here))
            assert got["target_step"][0, k].tolist() == want, (k, s)
        assert torch.equal(got["observation"][..., -4:], got["target_step"])
    assert td["agents", "observation"].shape[-1] == env.observer.size + 4
    check_env_specs(env)


def test_the_target_path_is_a_task_option_and_not_for_the_moving_task():
    from swarmq_torch.config import ConfigError

    t = TaskConfig.from_dict({"world": dict(SMALL), "target_path": True})
    env = FormationEnv.from_config(t)
    assert env.target_path and env.obs_size == t.observation_size(env.worlds[0])
    with pytest.raises(ConfigError) as e:
        TaskConfig.from_dict({"kind": "move", "target_path": True})
    with pytest.raises(ConfigError, match="last_move"):
        TaskConfig.from_dict({"kind": "move", "last_move": True})
    assert e.value.field == "task.target_path"
    with pytest.raises(ValueError, match="target_path"):
        FormationEnv(make_world(small()), target_path=1)


def test_a_state_handed_out_does_not_change_as_the_env_steps():
    """``get_state`` copies: on the CPU a tensor's ``.cpu()`` is itself, which the next steps and
    resets change in place; the state restored later is the one handed out."""
    env = FormationEnv(make_world(small()), batch_size=2, max_steps=20, seed=0)
    env.reset()
    st = env.get_state()
    before = {k: v.clone() for k, v in st["episode"].items()}
    env.advance(torch.zeros(2, env.n_agents, dtype=torch.int64))
    env.reset_worlds(torch.tensor([True, False]))
    assert all(torch.equal(st["episode"][k], v) for k, v in before.items())


def _bottleneck_by_search(cost) -> int:
    """The bottleneck of a perfect assignment by trying every permutation (small K only)."""
    import itertools

    n = len(cost)
    return min(max(cost[i][p[i]] for i in range(n)) for p in itertools.permutations(range(n)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_assigned_target_path_follows_a_bottleneck_assignment_kept_in_the_state(seed):
    """``path_to="assigned"``: every unfinished agent holds a distinct free target whose largest
    BFS distance (plain Python here) is the bottleneck found by search; finished agents hold K; the
    assignment changes only when a target is taken; the target path points along a shortest path to
    the agent's own target; the state round-trips and a bad one is refused, naming the entry."""
    world = make_world(small(seed=seed, obstacle_density=0.2))
    env = FormationEnv(world, batch_size=2, target_path=True, path_to="assigned", max_steps=40,
                       seed=seed)  # fmt: skip
    check_env_specs(env)
    td = env.reset()
    K, H = env.n_agents, world.height
    fields = [_bfs(world, tuple(map(int, t))) for t in world.targets]
    g = torch.Generator().manual_seed(seed)
    fresh = torch.ones(2, dtype=torch.bool)  # assigned at this step (at the reset, or on a take)
    for _ in range(12):
        a = env.assigned
        for b in range(2):
            fin, taken = env.finished[b], env.taken[b]
            agents = [k for k in range(K) if not fin[k]]
            assert all(int(a[b, k]) == K for k in range(K) if fin[k])
            mine = [int(a[b, k]) for k in agents]
            assert len(set(mine)) == len(mine) and not any(bool(taken[j]) for j in mine)
            cells = [(int(env.pos[b, k]) // H, int(env.pos[b, k]) % H) for k in agents]
            free = [j for j in range(K) if not taken[j]]
            cost = [[fields[j][c] for j in free] for c in cells]
            if agents and fresh[b]:
                got = max(fields[j][c] for j, c in zip(mine, cells))
                assert got == _bottleneck_by_search(cost)
            bits = td["agents", "target_step"][b]
            for k, c in zip(agents, cells):
                s = int(env.pos[b, k])
                here = fields[int(a[b, k])][c]
                for act in range(4):
                    n = int(env.tables.next_state[0, s, act])
                    nearer = fields[int(a[b, k])][(n // H, n % H)] < here
                    assert bits[k, act].item() == float(nearer), (b, k, act)
        before_taken, before = env.taken.clone(), env.assigned.clone()
        act = td["agents", "target_step"].argmax(-1)
        act = torch.where(
            torch.rand(2, K, generator=g) < 0.3, torch.randint(0, 4, (2, K), generator=g), act
        )
        td = env.step(td.set(("agents", "action"), act))["next"]
        same = (env.taken == before_taken).all(1)
        fresh = ~same
        assert torch.equal(env.assigned[same], before[same])
        assert torch.equal(td["agents", "assigned"], env.assigned)
    st = env.get_state()
    env.reset_worlds(torch.tensor([True, True]))
    env.set_state(st)
    assert torch.equal(env.assigned, st["assigned"])
    with pytest.raises(ValueError, match="env state assigned"):
        env.set_state({**st, "assigned": st["assigned"] + K + 1})
    with pytest.raises(ValueError, match="path_to"):
        FormationEnv(world, path_to="farthest")


@pytest.mark.parametrize("walls", ["finished", "planner"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_walled_target_path_goes_round_the_finished_agents(seed, walls):
    """``path_walls="finished"``: the target path and its distance (``("agents",
    "path_distance")``) are those of a BFS (plain Python here) with the finished agents' cells as
    walls, to each agent's assigned target; ``"planner"``: also round the other free targets,
    where a path can (the distance without that where none can). They are in the state, so the
    observation rebuilt from it is the env's, and a state without them is refused. The plain path
    differs on some step (the walls matter), and a bad value is refused naming the field."""
    world = make_world(small(seed=seed, obstacle_density=0.15))
    kw = dict(batch_size=2, target_path=True, path_to="assigned", agent_blocking=True,
              max_steps=60, seed=seed)  # fmt: skip
    env = FormationEnv(world, path_walls=walls, **kw)
    plain = FormationEnv(world, **kw)
    check_env_specs(env)
    td, tp = env.reset(), plain.reset()
    K, H, S = env.n_agents, world.height, env.tables.n_states
    g = torch.Generator().manual_seed(seed)
    differed = False
    for _ in range(30):
        for b in range(2):
            cells = {(int(env.pos[b, k]) // H, int(env.pos[b, k]) % H)
                     for k in range(K) if env.finished[b, k]}  # fmt: skip
            for k in range(K):
                if env.finished[b, k]:
                    continue
                j, s = int(env.assigned[b, k]), int(env.pos[b, k])
                field = _bfs(world, tuple(map(int, world.targets[j])), cells)
                if walls == "planner":
                    others = {tuple(map(int, world.targets[i])) for i in range(K)
                              if i != j and not env.taken[b, i]}  # fmt: skip
                    field = {**field, **_bfs(world, tuple(map(int, world.targets[j])),
                                             cells | others)}  # fmt: skip
                here = field.get((s // H, s % H), float("inf"))
                assert td["agents", "path_distance"][b, k] == (S if here == float("inf") else here)
                for act in range(4):
                    n = int(env.tables.next_state[0, s, act])
                    nearer = field.get((n // H, n % H), float("inf")) < here
                    assert td["agents", "target_step"][b, k, act].item() == float(nearer)
        differed |= not torch.equal(td["agents", "target_step"], tp["agents", "target_step"])
        rebuilt = env.observe_state(env.map_idx, env.obs_state())
        assert torch.equal(rebuilt["observation"], td["agents", "observation"])
        act = td["agents", "target_step"].argmax(-1)
        act = torch.where(
            torch.rand(2, K, generator=g) < 0.2, torch.randint(0, 4, (2, K), generator=g), act
        )
        td = env.step(td.set(("agents", "action"), act))["next"]
        tp = plain.step(tp.set(("agents", "action"), act))["next"]
    assert differed
    st = env.get_state()
    env.reset_worlds(torch.tensor([True, True]))
    env.set_state(st)
    assert torch.equal(env.observe(), td["agents", "observation"])
    with pytest.raises(ValueError, match="'path'"):
        env.target_steps(env.map_idx, {k: v for k, v in env.obs_state().items() if k != "path"})
    with pytest.raises(ValueError, match="path_walls"):
        FormationEnv(world, path_walls="agents")


@pytest.mark.parametrize("field,good,bad,attr", [("path_to", "assigned", "farthest", "assigning"),
                                                  ("path_walls", "finished", "agents", "walled")])  # fmt: skip
def test_a_path_option_is_a_task_option_and_not_for_the_moving_task(field, good, bad, attr):
    from swarmq_torch.config import ConfigError

    t = TaskConfig.from_dict({"world": dict(SMALL), "target_path": True, field: good})
    assert getattr(FormationEnv.from_config(t), attr)
    for d in ({"kind": "move", field: good}, {field: bad}):
        with pytest.raises(ConfigError) as e:
            TaskConfig.from_dict(d)
        assert e.value.field == f"task.{field}"


def test_the_last_move_is_the_move_of_the_last_step_and_nothing_at_a_start():
    env = FormationEnv(make_world(small()), batch_size=2, last_move=True, target_path=True,
                       max_steps=5)  # fmt: skip
    check_env_specs(env)
    td = env.reset()
    assert td["agents", "last_move"].sum() == 0
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        a = torch.randint(0, 4, (2, env.n_agents), generator=g)
        td = env.step(td.set(("agents", "action"), a))["next"]
        want = torch.nn.functional.one_hot(a, 4).float()
        assert torch.equal(td["agents", "last_move"], want)
        assert torch.equal(td["agents", "observation"][..., -4:], want)
    st = env.get_state()
    env.reset_worlds(torch.tensor([True, False]))
    assert (
        env.observation()["last_move"][0].sum() == 0 and env.observation()["last_move"][1].sum() > 0
    )
    env.set_state(st)
    assert torch.equal(env.observation()["last_move"], want)
    bad = {**st, "last": st["last"] + 9}
    with pytest.raises(ValueError, match="env state last"):
        env.set_state(bad)
    assert env.obs_size == env.observer.size + 8


def test_revisits_count_the_cells_an_agent_left_in_its_last_moves():
    """``revisit_window=N``: each agent's ``revisits`` is how many of the cells it left in its last
    N moves are its cell now, checked against lists kept by hand over random steps with blocking
    (a step without a move adds nothing); a reset clears a world's history, the state round-trips
    and a bad one is refused naming ``recent``; off, the key is absent."""
    N, B = 3, 2
    env = FormationEnv(make_world(small()), batch_size=B, revisit_window=N, max_steps=60,
                       agent_blocking=True)  # fmt: skip
    check_env_specs(env)
    td = env.reset()
    K = env.n_agents
    left = [[[] for _ in range(K)] for _ in range(B)]
    g = torch.Generator().manual_seed(4)
    for _ in range(40):
        before = env.pos.clone()
        running = ~env.over
        a = torch.randint(0, 4, (B, K), generator=g)
        td = env.step(td.set(("agents", "action"), a))["next"]
        for b in range(B):
            for k in range(K):
                if running[b] and env.pos[b, k] != before[b, k]:
                    left[b][k] = (left[b][k] + [int(before[b, k])])[-N:]
        want = [[left[b][k].count(int(env.pos[b, k])) for k in range(K)] for b in range(B)]
        assert td["agents", "revisits"][..., 0].tolist() == want
    assert int(td["agents", "revisits"].max()) > 0  # random steps come back to a cell
    st = env.get_state()
    env.reset_worlds(torch.tensor([True, False]))
    assert env.revisits()[0].sum() == 0 and torch.equal(env.recent[1], st["recent"][1])
    env.set_state(st)
    assert torch.equal(env.recent, st["recent"])
    for bad in (-2, env.tables.n_states):
        recent = st["recent"].clone()
        recent[0, 0, 0] = bad
        with pytest.raises(ValueError, match="env state recent"):
            env.set_state({**st, "recent": recent})
    assert ("agents", "revisits") not in FormationEnv(make_world(small())).reset().keys(True)
    with pytest.raises(ValueError, match="revisit_window"):
        FormationEnv(make_world(small()), revisit_window=-1)
    from swarmq_torch.config import ConfigError

    with pytest.raises(ConfigError) as e:
        TaskConfig.from_dict({"kind": "move", "revisit_window": 4})
    assert e.value.field == "task.revisit_window"


def test_give_way_masks_the_held_moves_of_an_agent_that_waited_patience_steps():
    """``give_way=P`` (with blocking): each agent's ``held_waits`` counts the steps in a row it chose a
    move onto a cell another agent held at the step's start, and once it reaches ``P`` its
    ``action_mask`` holds no move onto a held cell (unless no other move is legal), checked against
    a count and a mask kept by hand over steps of a policy that pushes into other agents where its
    mask lets it; a reset clears the count, the state round-trips and a bad one is refused naming
    ``held_waits``; refused without blocking, and for kind=move."""
    P, B = 2, 3
    env = FormationEnv(make_world(small()), batch_size=B, give_way=P, max_steps=60,
                       agent_blocking=True)  # fmt: skip
    check_env_specs(env)
    td = env.reset()
    K, A = env.n_agents, env.n_actions
    waited = torch.zeros(B, K, dtype=torch.int64)
    g = torch.Generator().manual_seed(5)
    ruled = 0
    for _ in range(50):
        nxt = env.tables.next_state[env.map_idx[:, None], env.pos]  # [B, K, A]
        held = torch.zeros(B, K, A, dtype=torch.bool)
        for b in range(B):
            for k in range(K):
                others = {int(env.pos[b, j]) for j in range(K) if j != k}
                for a in range(A):
                    c = int(nxt[b, k, a])
                    held[b, k, a] = c != int(env.pos[b, k]) and c in others
        legal = env.legal_actions(env.map_idx, env.pos)
        free = legal & ~held
        want = legal.clone()
        for b in range(B):
            for k in range(K):
                if waited[b, k] >= P and free[b, k].any():
                    want[b, k] = free[b, k]
                    ruled += int(bool((legal[b, k] & held[b, k]).any()))
        want = torch.where(env.finished[..., None], torch.eye(A, dtype=torch.bool)[0], want)
        mask = td["agents", "action_mask"]
        assert torch.equal(mask, want)
        push = mask & held  # a held move where the mask allows one, else a random allowed move
        score = torch.rand(B, K, A, generator=g) + 2 * push
        a = score.masked_fill(~mask, -1).argmax(-1)
        chose = held.gather(-1, a[..., None])[..., 0] & ~env.over[:, None] & ~env.finished
        waited = torch.where(chose, waited + 1, torch.zeros_like(waited))
        td = env.step(td.set(("agents", "action"), a))["next"]
        assert torch.equal(env.held_waits, waited)
    assert ruled > 0  # the rule acted: an agent that had waited had a held move masked out
    st = env.get_state()
    assert torch.equal(st["held_waits"], env.held_waits)
    env.reset_worlds(torch.tensor([True] + [False] * (B - 1)))
    assert env.held_waits[0].sum() == 0
    env.set_state(st)
    assert torch.equal(env.held_waits, st["held_waits"])
    for bad in (-1, env.max_steps + 1):
        w = st["held_waits"].clone()
        w[0, 0] = bad
        with pytest.raises(ValueError, match="env state held_waits"):
            env.set_state({**st, "held_waits": w})
    assert "held_waits" not in FormationEnv(make_world(small()), agent_blocking=True).get_state()
    with pytest.raises(ValueError, match="give_way"):
        FormationEnv(make_world(small()), give_way=2)  # no blocking: nobody holds a cell
    with pytest.raises(ValueError, match="give_way"):
        FormationEnv(make_world(small()), give_way=-1, agent_blocking=True)
    from swarmq_torch.config import ConfigError

    for d in ({"kind": "move", "give_way": 3}, {"give_way": 3}):
        with pytest.raises(ConfigError) as e:
            TaskConfig.from_dict(d)
        assert e.value.field == "task.give_way"
