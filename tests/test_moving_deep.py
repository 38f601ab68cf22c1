"""The deep methods on the moving task (``task.kind = "move"``): the run lifecycle, both loops, the
compact replay with the stage, resume, evaluation and rendering of a run folder."""

from __future__ import annotations

import json

import pytest
import torch

from swarmq_torch import DQNConfig, train
from swarmq_torch.config import ConfigError
from swarmq_torch.learn.deep.run import DeepRun

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")

#: A tiny moving task: 8 x 8, 2 agents, a waypoint before the goal (two stages).
MOVE_TASK = dict(kind="move", max_steps=40, view_radius=2, world=dict(width=8, height=8, agents=2),
                 maps=dict(density_min=0.0, density_max=0.1, n_train=16),
                 move=dict(waypoints=[[2, 0]]))  # fmt: skip


def tiny_move(**kw) -> DQNConfig:
    base = dict(frames=1024, num_envs=8, steps_per_batch=8, eval_max_steps=40, learning_starts=128,
                batch_size=16, buffer_size=2000, eps_frames=1000, hidden=32, eval_maps=3,
                threads=1, log_seconds=1e9, checkpoint_frames=10**9)  # fmt: skip
    return DQNConfig.from_dict({**base, **kw, "task": MOVE_TASK})


def _weights(res) -> dict:
    return {k: v.detach().clone() for k, v in res.value.state_dict().items()}


def test_a_moving_task_pool_holds_moving_maps_and_the_env_stay_action():
    run = DeepRun(tiny_move())
    assert type(run.env).__name__ == "MoveEnv" and run.env.n_actions == 5
    assert run.env.obs_size == run.env.observer.size + 4
    assert run.value.module.n_agent_outputs == 5
    assert {"stage", "next_stage"} <= set(run.replay.fields)
    run.close()


@pytest.mark.parametrize("method", ["dqn", "dqn-shared", "dqn-sie-distill"])
def test_the_fused_loop_is_the_torchrl_loop_on_the_moving_task(method):
    """The compact replay stores the stage with the cells: the fused run is the plain TorchRL run,
    bit for bit, on the moving task too."""
    kw = dict(method=method, distill_every=8, distill_steps=2)
    a, b = train(tiny_move(loop="torchrl", **kw)), train(tiny_move(loop="fused", **kw))
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes
    ha, hb = ({k: v for k, v in r.summary()["heldout"].items() if k != "seconds"} for r in (a, b))
    assert ha == hb and set(ha) >= {"success_rate", "makespan", "formation_deviation"}


def test_the_moving_observation_is_a_function_of_the_stored_state():
    """What the compact replay stores (cells, slots held, step, stage) rebuilds the observation,
    at every stage."""
    run = DeepRun(tiny_move())
    env, g = run.env, torch.Generator().manual_seed(0)
    for t in range(30):
        if t % 10 == 9:  # put some worlds on the next stage by hand
            env.stage = torch.where(torch.arange(env.batch_size[0]) % 2 == 0, 1, env.stage)
        state = {k: v.clone() for k, v in env.obs_state().items()}
        rebuilt = env.observe_state(env.map_idx.clone(), state)["observation"]
        assert torch.equal(rebuilt, env.observe())
        env.advance(torch.randint(0, 5, env.pos.shape, generator=g))
        env.reset_worlds(env.over)
    run.close()


def test_a_moving_run_resumes_exactly(tmp_path):
    cfg = tiny_move(learning_starts=64)
    whole = train(cfg, out=tmp_path / "whole")
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * 64)
    resumed = train(cfg, out=part, resume=True)
    a, b = _weights(whole), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (part / "episodes.csv").read_text()
    maps = json.loads((part / "maps.json").read_text())
    assert maps["move"]["waypoints"] == [[2, 0]] and len(maps["train_seeds"]) == 16


def test_swarmq_trains_evaluates_and_renders_a_moving_run(tmp_path):
    from swarmq_torch.cli import main

    run = tmp_path / "run"
    assert main(["train", "--task", "move", "--method", "dqn-shared", "--frames", "512",
                 "--set", "learning_starts=128", "--set", "task.maps.n_train=8",
                 "--set", "task.world.width=8", "--set", "task.world.height=8",
                 "--agents", "2", "--set", "eval_maps=2", "--set", "threads=1",
                 "--out", str(run), "--quiet"]) == 0  # fmt: skip
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["task"]["kind"] == "move"
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--run", str(run), "--n-maps", "3", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["task"] == "move" and len(rep["per_map"]) == 3
    for k in ("success_rate", "makespan", "sum_of_costs", "formation_deviation"):
        assert set(rep[k]) == {"mean", "std", "n"} and rep[k]["n"] == 3
        assert all(k in row for row in rep["per_map"])
    assert main(["render", "--run", str(run), "--out", str(tmp_path / "a.png")]) == 0
    assert (tmp_path / "a.png").stat().st_size > 0
    # The recipe that scores the baselines on a run's held-out maps, and its refusals.
    import subprocess
    import sys
    from pathlib import Path

    script = str(Path(__file__).parents[1] / "scripts" / "move_deep_ladder.py")
    done = subprocess.run([sys.executable, script, "--baselines-of", str(run), "--n-maps", "2"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    base = json.loads(done.stdout[done.stdout.index("{") :])
    assert set(base) == {"leader", "shortest"} and base["leader"]["success_rate"] >= 0
    done = subprocess.run([sys.executable, script, "--compare", f"{run}={out}"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    row = json.loads(done.stdout.splitlines()[0])
    assert row["success"] == rep["success_rate"]["mean"] and "leader makespan" in row
    assert "guided formation_deviation" in row and 0 <= row["leader success"] <= 1
    bad = subprocess.run([sys.executable, script, "--rungs", "12:4", "--out", str(tmp_path / "l")],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "--rungs: each rung is SIDE:K:FRAMES" in bad.stderr


def test_the_tabular_methods_refuse_the_moving_task_naming_the_field():
    from swarmq_torch import TrainConfig

    with pytest.raises(ConfigError, match="^task.kind: the tabular methods learn kind=form"):
        TrainConfig.from_dict({"method": "sql-sie", "task": {"kind": "move"}})


def test_the_moving_shaping_is_the_distance_to_the_agents_own_slot_of_the_stage():
    """On open ground the potential is minus coef times the Manhattan distance of agent k to its
    own slot of the world's stage (not the nearest free one: slots are fixed)."""
    from swarmq_torch.learn.deep.shaping import Shaping

    cfg = tiny_move()
    task = {**MOVE_TASK, "maps": dict(density_min=0.0, density_max=0.0, n_train=4)}
    run = DeepRun(DQNConfig.from_dict({**cfg.to_dict(), "task": task}))
    env = run.env
    sh = Shaping(env, 0.5, 0.9, "cpu")
    g = torch.Generator().manual_seed(1)
    for _ in range(12):
        env.advance(torch.randint(0, 5, env.pos.shape, generator=g))
        state = {k: v.clone() for k, v in env.obs_state().items()}
        slot = env.xy(env.goal())  # [B, K, 2] of each world's stage
        manhattan = (env.xy(env.pos) - slot).abs().sum(-1).float()
        assert torch.equal(sh.potential(env.map_idx, state), -0.5 * manhattan)
        env.stage = 1 - env.stage  # both stages
    run.close()
