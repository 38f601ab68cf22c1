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
from swarmq_torch.sim.move_policies import POLICY_MAKERS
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

    with pytest.raises(ConfigError, match="move: goal slot"):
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
        return lambda pos, t: torch.full_like(pos, STAY)

    (row,) = run_episodes(stay, [open_map()], 30)
    assert row == {"success_rate": 0.0, "makespan": 30.0, "sum_of_costs": 120.0,
                   "formation_deviation": 0.0, "max_deviation": 0.0, "exact_share": 1.0,
                   "moves": 0.0}  # fmt: skip


def test_sum_of_costs_counts_arrivals_that_stay():
    def one_agent_detours(maps, tables):
        go = POLICY_MAKERS["shortest"](maps, tables)

        def act(pos, t):
            a = go(pos, t)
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
    rows = {p: run_episodes(POLICY_MAKERS[p], maps, 1000) for p in POLICY_MAKERS}
    for p in rows:
        assert all(r["success_rate"] == 1.0 for r in rows[p])
    mean = {p: sum(r["formation_deviation"] for r in rows[p]) / 4 for p in rows}
    assert mean["leader"] < mean["shortest"]
    assert all(s["makespan"] <= r["makespan"] for s, r in zip(rows["shortest"], rows["leader"]))


def test_the_task_kind_move_has_an_env_and_no_learner_yet(tmp_path):
    from swarmq_torch import TrainConfig, train
    from swarmq_torch.envs.formation import FormationEnv

    t = TaskConfig(kind="move", move={"goal_x": 0})
    assert t.move == MoveConfig(goal_x=0)
    with pytest.raises(ConfigError, match="move: a move table is for kind=move"):
        TaskConfig(move={"goal_x": 0})
    with pytest.raises(ConfigError, match="task.kind: no learner takes kind=move"):
        train(TrainConfig(task=t, trials=1, episodes=1))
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
    parallel_api_test(pz, num_cycles=100)
    with pytest.raises(ValueError, match="env: give one env of batch_size=1"):
        FormationParallelEnv(env=move_env(batch_size=2))
