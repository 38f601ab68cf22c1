"""The moving-formation task: the deviation (exact, on hand-made cases and against brute force), its
maps, the episode rules (stay, arrival, metrics), the two baselines, and the interface."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmq_torch.config import ConfigError
from swarmq_torch.envs.moving import run_episodes
from swarmq_torch.runs.evaluation import evaluate_policy
from swarmq_torch.sim.move_policies import POLICY_MAKERS, policy_move
from swarmq_torch.sim.moving import (
    STAY,
    MoveConfig,
    formation_deviation,
    move_map,
    move_maps,
)
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig, make_world

LINE = torch.tensor([[0, 0], [1, 0], [2, 0]])


def dev(points, offsets=LINE):
    return int(formation_deviation(torch.tensor(points), offsets))


def test_deviation_on_hand_made_cases():
    assert dev([[5, 5], [6, 5], [7, 5]]) == 0  # the formation, translated
    assert dev([[5, 5], [6, 5], [9, 6]]) == 3  # one agent 2 right and 1 up of its slot
    assert dev([[0, 0], [1, 0], [2, 0]], LINE[[2, 1, 0]]) == 4  # slots are fixed: reversed costs
    # The best translation is the median: two agents agree, the third pays alone.
    assert dev([[0, 0], [1, 0], [12, 0]]) == 10
    # An even K: any point between the middle values is best.
    assert dev([[0, 0], [0, 4]], torch.tensor([[0, 0], [0, 0]])) == 4


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-6, 6), st.integers(-6, 6)), min_size=1, max_size=6),
       st.integers(0, 2**31))  # fmt: skip
def test_deviation_is_the_best_translation_by_brute_force(points, seed):
    p = torch.tensor(points)
    o = torch.as_tensor(np.random.default_rng(seed).integers(-3, 4, p.shape))
    best = min(int((p - (torch.tensor([vx, vy]) + o)).abs().sum())
               for vx in range(-12, 13) for vy in range(-12, 13))  # fmt: skip
    assert int(formation_deviation(p, o)) == best


def open_map(width=20, agents=4):
    w = make_world(WorldConfig(width=width, height=width, agents=agents, obstacle_density=0.0))
    return move_map(w, MoveConfig())


def test_a_move_map_shifts_the_slots_to_the_goal_region():
    m = open_map()
    shift = m.goal - m.world.targets
    assert (shift == shift[0]).all() and shift[0].tolist() == [-m.world.roi[0], 0]
    assert np.array_equal(m.world.starts, m.world.targets)  # it starts formed
    with pytest.raises(ConfigError, match="move.goal_x"):
        move_map(m.world, MoveConfig(goal_x=19))
    walled = m.world.obstacles.copy()
    gx, gy = m.goal[0]
    walled[max(0, gx - 1) : gx + 2, max(0, gy - 1) : gy + 2] = True
    walled[gx, gy] = False
    import dataclasses

    with pytest.raises(ConfigError, match="move: slot .* cannot be reached"):
        move_map(dataclasses.replace(m.world, obstacles=walled), MoveConfig())


@pytest.mark.parametrize("policy", ["shortest", "leader"])
def test_on_open_ground_both_baselines_translate_the_formation_whole(policy):
    m = open_map()
    (row,) = run_episodes(POLICY_MAKERS[policy], [m], 200)
    assert row["success_rate"] == 1.0 and row["makespan"] == m.world.roi[0]
    assert row["formation_deviation"] == 0 and row["exact_share"] == 1.0
    assert row["sum_of_costs"] == 4 * m.world.roi[0] and row["moves"] == 4 * m.world.roi[0]


def test_staying_is_an_action_and_a_failure_is_scored_at_the_limit():
    def stay(maps, tables):
        return lambda pos, t, stage: torch.full_like(pos, STAY)

    (row,) = run_episodes(stay, [open_map()], 30)
    assert row == {"success_rate": 0.0, "makespan": 30.0, "sum_of_costs": 120.0,
                   "formation_deviation": 0.0, "max_deviation": 0.0, "exact_share": 1.0,
                   "moves": 0.0, "stages_done": 0.0}  # fmt: skip


def test_sum_of_costs_counts_arrivals_that_stay():
    def one_agent_detours(maps, tables):
        go = POLICY_MAKERS["shortest"](maps, tables)

        def act(pos, t, stage):
            a = go(pos, t, stage)
            if t < 2:  # agent 0 steps left and back first: it arrives 2 steps late
                a[:, 0] = 2 if t == 0 else 3
            return a

        return act

    m = open_map()
    (row,) = run_episodes(one_agent_detours, [m], 200)
    d = m.world.roi[0]
    assert row["makespan"] == d + 2 and row["sum_of_costs"] == 4 * d + 2
    assert row["max_deviation"] == 2 and row["exact_share"] < 1  # 2 cells behind, then back


def test_map_sets_are_seeded_solvable_and_refuse_bad_names():
    a, b = move_maps("move-50-9", 2, MoveConfig()), move_maps("move-50-9", 2, MoveConfig())
    assert all(np.array_equal(x.world.obstacles, y.world.obstacles) for x, y in zip(a, b))
    assert a[0].world.n_agents == 9 and move_maps("rooms", 1, MoveConfig())[0].world.n_agents == 16
    for spec, match in (("nowhere", "no map set of the moving task"), ("move-50-9:x", "split")):
        with pytest.raises(ConfigError, match=f"maps: .*{match}"):
            move_maps(spec, 1, MoveConfig())


def test_leader_keeps_the_formation_closer_than_independent_paths():
    maps = move_maps("move-50-9:validation", 4, MoveConfig())
    rows = {p: run_episodes(POLICY_MAKERS[p], maps, 1000, move=policy_move(p, MoveConfig()))
            for p in POLICY_MAKERS}  # fmt: skip
    for p in rows:
        assert all(r["success_rate"] == 1.0 for r in rows[p])
    mean = {p: sum(r["formation_deviation"] for r in rows[p]) / 4 for p in rows}
    assert mean["leader"] < mean["shortest"]
    assert all(s["makespan"] <= r["makespan"] for s, r in zip(rows["shortest"], rows["leader"]))


def test_the_task_kind_move_has_an_env_and_refuses_the_tabular_methods(tmp_path):
    from swarmq_torch import TrainConfig
    from swarmq_torch.envs.formation import FormationEnv

    t = TaskConfig(kind="move", move={"goal_x": 0})
    assert t.move == MoveConfig(goal_x=0)
    with pytest.raises(ConfigError, match="move: a move table is for kind=move"):
        TaskConfig(move={"goal_x": 0})
    with pytest.raises(ConfigError, match="task.kind: the tabular methods learn kind=form"):
        TrainConfig(task=t, trials=1, episodes=1)
    with pytest.raises(ConfigError, match="^obs: kind=move observes the local view"):
        TaskConfig(kind="move", obs="coords")
    with pytest.raises(ConfigError, match="^roi_border: kind=move"):
        TaskConfig(kind="move", roi_border="wall")
    assert type(FormationEnv.from_config(t)).__name__ == "MoveEnv"


def test_cli_evaluates_the_moving_baselines(tmp_path, capsys):
    from swarmq_torch.cli import main

    out = tmp_path / "leader.json"
    assert main(["evaluate", "--task", "move", "--policy", "leader", "--maps", "move-50-9",
                 "--n-maps", "2", "--out", str(out)]) == 0  # fmt: skip
    rep = json.loads(out.read_text())
    for k in ("success_rate", "makespan", "sum_of_costs", "formation_deviation"):
        assert set(rep[k]) == {"mean", "std", "n"} and rep[k]["n"] == 2
    assert rep["task"] == "move" and len(rep["per_map"]) == 2
    with pytest.raises(ConfigError, match="policy: 'planner' is no policy of the move task"):
        evaluate_policy("planner", task="move")
    assert main(["evaluate", "--task", "move", "--policy", "planner", "--out", str(out)]) == 2
    assert "policy:" in capsys.readouterr().err


# --------------------------------------------------------------------------- the env
LEFT = 2


def move_env(m=None, **kw):
    from swarmq_torch.envs.moving import MoveEnv

    return MoveEnv(m or open_map(), **kw)


@pytest.mark.parametrize("blocking", [False, True])
@pytest.mark.parametrize("categorical", [True, False])
def test_the_move_env_passes_torchrls_spec_check(blocking, categorical):
    from torchrl.envs.utils import check_env_specs

    from swarmq_torch.envs.formation import FormationEnv

    maps = move_maps("move-50-9:validation", 3, MoveConfig())
    env = move_env(maps, batch_size=3, agent_blocking=blocking, categorical_actions=categorical,
                   resample_maps=True, max_steps=40, seed=2)  # fmt: skip
    check_env_specs(env)
    td = env.rollout(50, break_when_any_done=False)
    assert td["agents", "observation"].shape == (3, 50, 9, 614)
    assert td["agents", "action_mask"].shape[-1] == 5 and td["agents", "action_mask"][..., 4].all()
    check_env_specs(FormationEnv.from_config(TaskConfig(kind="move"), batch_size=2))


def test_the_move_env_rules_by_hand():
    m = open_map()
    env = move_env(m, max_steps=100)
    env.reset()
    d = m.world.roi[0]
    with pytest.raises(ValueError, match=r"action: got 5, allowed values are .*4 \(stay\)"):
        env.advance(torch.full((1, 4), 5))
    start = env.pos.clone()
    _, r, _ = env.advance(torch.full((1, 4), STAY))
    assert torch.equal(env.pos, start) and torch.allclose(r, torch.full((1, 4), -1.0))
    # One agent steps left alone: the formation is off by one, its slot is one to the right.
    a = torch.full((1, 4), STAY)
    a[0, 0] = LEFT
    td = env.step(env.rand_action().set(("agents", "action"), a))["next"]
    assert int(td["deviation"]) == 1
    slot = td["agents", "slot_offset"][0] * torch.tensor([20.0, 20.0])
    assert slot[0].tolist() == [1.0, 0.0] and (slot[1:] == 0).all()
    assert torch.allclose(td["agents", "reward"][0, :, 0], torch.full((4,), -1.0 - 0.1 / 4))
    assert not td["terminated"].any() and not td["agents", "terminated"].any()
    env.advance(torch.tensor([[STAY, LEFT, LEFT, LEFT]]))  # whole again, one cell on
    for _ in range(d - 2):
        _, r, _ = env.advance(torch.full((1, 4), LEFT))
    assert not env.finished.all()
    _, r, _ = env.advance(torch.full((1, 4), LEFT))
    term, trunc, a_term, _ = env.flags()
    assert env.finished.all() and term.all() and a_term.all() and not trunc.any()
    assert torch.allclose(r, torch.full((1, 4), 10.0))  # home: no step cost, the success reward
    assert int(env.steps[0]) == d + 2


def test_the_move_env_truncates_and_renders_the_slots():
    from swarmq_torch.envs.moving import SLOT_COLOUR

    env = move_env(max_steps=3)
    env.reset()
    a = torch.full((1, 4), STAY)
    a[0, 0] = LEFT
    for _ in range(3):
        env.advance(a)
    term, trunc, _, a_trunc = env.flags()
    assert trunc.all() and a_trunc.all() and not term.any() and bool(env.over.all())
    img = env.render("rgb_array")[0]
    assert (img == torch.tensor(SLOT_COLOUR, dtype=torch.uint8)).all(-1).any()
    assert "0" in env.render("ansi")


def test_the_move_env_under_pettingzoos_api_test():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from swarmq_torch.envs.pettingzoo import FormationParallelEnv

    pz = FormationParallelEnv(env=move_env(max_steps=30, render_mode="ansi"))
    assert pz.action_space("agent_0").n == 5
    obs, _ = pz.reset(seed=0)
    assert all(pz.observation_space(a).contains(o) for a, o in obs.items())  # F + 4 features
    parallel_api_test(pz, num_cycles=100)
    with pytest.raises(ValueError, match="env: give one env of batch_size=1"):
        FormationParallelEnv(env=move_env(batch_size=2))


# --------------------------------------------------------------------------- the learned route
def route_inputs(spec="move-50-9:validation", n=3):
    from swarmq_torch.sim import move_policies as mp
    from swarmq_torch.sim.dynamics import build_tables
    from swarmq_torch.sim.move_route import route_costs

    maps = move_maps(spec, n, MoveConfig())
    tables = build_tables([m.world for m in maps])
    B, H = len(maps), tables.height
    L, _, clash = mp.leader_frame(maps, H)
    goal = torch.as_tensor([int(m.goal[int(L[i]), 0]) * H + int(m.goal[int(L[i]), 1])
                            for i, m in enumerate(maps)])  # fmt: skip
    start = tables.starts[torch.arange(B), L]
    optimal = mp.planned_field(maps, tables, L, clash)[:, -1]  # one stage: the goal
    return (tables.next_state, route_costs(clash, mp.CLEARANCE), start, goal,
            tables.starts.shape[1], L), optimal  # fmt: skip


@pytest.mark.parametrize("sharing", ["sie", "none"])
def test_the_route_kernel_learns_the_torch_references_tables(sharing):
    from swarmq_torch.sim import route_kernel
    from swarmq_torch.sim.move_route import RouteConfig, learn_routes

    if not route_kernel.AVAILABLE:
        pytest.skip("numba is not installed")
    args, _ = route_inputs(n=2)
    cfg = RouteConfig(episodes=3, epsilon=0.6, episode_steps=700, sharing=sharing, seed=5)
    a = learn_routes(*args, cfg, backend="numba")
    b = learn_routes(*args, cfg, backend="torch")
    assert torch.equal(a["Q"], b["Q"]) and a["steps"] == b["steps"]
    assert torch.equal(a["found_at"], b["found_at"])
    with pytest.raises(ValueError, match="backend: got 'gpu'"):
        learn_routes(*args, cfg, backend="gpu")


def test_the_learned_route_is_never_optimistic_and_sharing_reaches_the_optimum():
    from swarmq_torch.sim.move_route import UNKNOWN, RouteConfig, as_field, learn_routes

    args, optimal = route_inputs(n=4)
    nxt, tau, start, goal, K, L = args
    b = torch.arange(4)
    shared = learn_routes(*args, RouteConfig())  # the defaults: 100 episodes, epsilon 0.9
    alone = learn_routes(*args, RouteConfig(sharing="none", episodes=50))
    for out in (shared, alone):
        Q = out["Q"]
        # Every known estimate is the cost of a walked path: never below the optimum's Q.
        q_opt = tau[b[:, None, None], nxt] + optimal[b[:, None, None], nxt]
        known = Q < UNKNOWN
        assert (Q[known] >= q_opt[known]).all()
    f_shared = as_field(shared["Q"], goal)[b, start]
    f_alone = as_field(alone["Q"], goal)[b, start]
    assert torch.equal(f_shared, optimal[b, start])  # the route found is an optimal one
    assert (f_alone >= f_shared).all()


def test_sql_move_evaluates_from_the_command_line_and_repeats(tmp_path):
    from swarmq_torch.cli import main

    outs = []
    for i in range(2):
        out = tmp_path / f"sql-move-{i}.json"
        assert main(["evaluate", "--task", "move", "--policy", "sql-move", "--maps",
                     "move-50-9:validation", "--n-maps", "2", "--seed", "3", "--out", str(out)]) == 0  # fmt: skip
        outs.append(json.loads(out.read_text()))
    assert outs[0]["per_map"] == outs[1]["per_map"]
    assert outs[0]["route"] == {"episodes": 100, "epsilon": 0.9, "episode_steps": None,
                                "sharing": "sie", "seed": 3}  # fmt: skip
    assert outs[0]["success_rate"]["mean"] == 1.0 and outs[0]["wall_s"] > 0
    with pytest.raises(ConfigError, match="route.episodes"):
        evaluate_policy("sql-move", "move-50-9", 1, task="move", route={"episodes": 0})
    with pytest.raises(ConfigError, match="route: applies to --task move"):
        evaluate_policy("planner", None, 1, route={"seed": 1})


# --------------------------------------------------------------------------- stages
def test_waypoints_and_a_start_in_the_base_are_stages_in_order():
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    m = move_map(w, MoveConfig(start="base", waypoints=[[6, 2]]))
    x0, y0 = w.roi[:2]
    assert m.stages.shape == (3, 4, 2) and np.array_equal(m.stages[0], w.targets)
    assert np.array_equal(m.stages[1] - w.targets, np.tile([6 - x0, 2 - y0], (4, 1)))
    assert np.array_equal(m.goal, m.stages[-1]) and np.array_equal(m.world.starts, w.starts)
    with pytest.raises(ConfigError, match=r"move.waypoints\[0\]: waypoint 0 .* leaves the 20x20"):
        move_map(w, MoveConfig(waypoints=[[19, 0]]))
    with pytest.raises(ConfigError, match="waypoints: expected a list of"):
        MoveConfig(waypoints=[[1.5, 2]])
    with pytest.raises(ConfigError, match="move.waypoints: expected a list of"):
        TaskConfig(kind="move", move={"waypoints": "3,4"})


@pytest.mark.parametrize("policy", ["shortest", "leader", "sql-move", "guided"])
def test_every_policy_completes_every_stage_in_order(policy):
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    mv = policy_move(policy, MoveConfig(start="base", waypoints=[[6, 2]]))
    m = move_map(w, mv)
    (row,) = run_episodes(POLICY_MAKERS[policy], [m], 400, move=mv)
    assert row["success_rate"] == 1.0 and row["stages_done"] == 3.0
    (short,) = run_episodes(POLICY_MAKERS[policy], [m], 10, move=mv)
    assert short["success_rate"] == 0.0 and short["stages_done"] < 3.0


def test_the_env_goes_stage_by_stage_and_keeps_the_stage_in_its_state():
    w = make_world(WorldConfig(width=20, height=20, agents=4, obstacle_density=0.0))
    m = move_map(w, MoveConfig(waypoints=[[6, 12]]))
    env = move_env(m, max_steps=200)
    env.reset()
    assert env.n_stages == 2 and int(env.stage) == 0
    H = env.tables.height
    assert env.goal()[0].tolist() == (m.stages[0][:, 0] * H + m.stages[0][:, 1]).tolist()
    go = POLICY_MAKERS["shortest"]([m], env.tables)
    rewards = []
    while int(env.stage) == 0:
        _, r, _ = env.advance(go(env.pos.clone(), 0, env.stage.clone()))
        rewards.append(r)
    assert torch.allclose(rewards[-1], torch.full((1, 4), 10.0))  # the waypoint completed
    assert not env.flags()[0].any() and not env.finished.any()  # on to the goal's slots
    saved = env.get_state()
    assert int(saved["stage"]) == 1
    env.reset()
    assert int(env.stage) == 0
    env.set_state(saved)
    assert int(env.stage) == 1
    with pytest.raises(ValueError, match="env state stage: outside 0..1"):
        env.set_state({**saved, "stage": torch.tensor([2])})
    while not bool(env.over.all()):
        env.advance(go(env.pos.clone(), 0, env.stage.clone()))
    assert env.flags()[0].all()


def test_the_command_line_takes_waypoints_and_a_start_in_the_base(tmp_path):
    from swarmq_torch.cli import main

    out = tmp_path / "st.json"
    assert main(["evaluate", "--task", "move", "--policy", "shortest", "--maps",
                 "move-50-9:validation", "--n-maps", "1", "--move-start", "base",
                 "--waypoints", "20,10", "--out", str(out)]) == 0  # fmt: skip
    rep = json.loads(out.read_text())
    assert rep["move"]["waypoints"] == [[20, 10]] and rep["stages_done"]["mean"] == 3.0
    for bad in (["--waypoints", "1;2"], ["--task", "form", "--move-start", "base"]):
        args = [
            "evaluate",
            "--task",
            "move",
            "--policy",
            "shortest",
            *bad,
            "--out",
            str(tmp_path / "x.json"),
        ]
        assert main(args) != 0


def test_swarmq_render_draws_a_moving_task_policy(tmp_path):
    from PIL import Image

    from swarmq_torch.cli import main

    gif, png = tmp_path / "leader.gif", tmp_path / "leader.png"
    for out in (gif, png):
        assert main(["render", "--task", "move", "--policy", "leader", "--maps",
                     "move-50-9:validation", "--frames", "10", "--out", str(out)]) == 0  # fmt: skip
    assert 2 <= Image.open(gif).n_frames <= 11 and Image.open(png).size == (300, 300)
    assert (
        main(["render", "--task", "move", "--policy", "leader", "--out", str(tmp_path / "x.txt")])
        != 0
    )
    assert (
        main(["render", "--policy", "leader", "--out", str(tmp_path / "x.gif")]) != 0
    )  # no --task


@pytest.mark.filterwarnings("ignore:The env passed to Collector is missing:FutureWarning")
@pytest.mark.parametrize("name", ["iql", "qmix", "mappo"])
def test_torchrls_multiagent_scripts_train_on_the_move_env_unchanged(name):
    import math

    import torchrl_paths as paths

    env = move_env(
        open_map(width=12, agents=4), batch_size=4, max_steps=15, seed=0, agent_flags=False
    )
    run = {"iql": lambda: paths.iql(env), "qmix": lambda: paths.qmix_vdn(env, "qmix", state_key="state"),
           "mappo": lambda: paths.mappo_ippo(env, centralised=True)}[name]  # fmt: skip
    losses = run()
    assert len(losses) == 6 and all(math.isfinite(x) for x in losses)
