"""Map distributions, maps from files, the env's map pool, and greedy evaluation on known maps."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from swarmq_torch.config import ConfigError
from swarmq_torch.envs.rollout import greedy_episodes
from swarmq_torch.sim.maps import (
    MapDistribution,
    distance_fields,
    heldout_maps,
    heldout_seed,
    load_maps,
    train_maps,
    train_seed,
)
from swarmq_torch.sim.metrics import summarise
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig, bfs

LAYOUT = WorldConfig(width=12, height=12, agents=4)
SMALL = MapDistribution(density_min=0.1, density_max=0.2, n_train=8)


def test_train_and_heldout_seeds_are_disjoint_and_fixed():
    tr = {train_seed(s, i) for s in (0, 1, 7) for i in range(2000)}
    ho = {heldout_seed(i) for i in range(2000)}
    assert len(ho) == 2000 and not tr & ho
    assert max(tr) < 2**31 <= min(ho)
    a, b = (
        heldout_maps(LAYOUT, SMALL, 3),
        heldout_maps(LAYOUT, SMALL.__class__(**{**SMALL.to_dict(), "seed": 9}), 3),
    )
    assert a == b  # held-out maps do not depend on the training seed


def test_densities_and_starts_follow_the_distribution():
    d = MapDistribution(**{**SMALL.to_dict(), "starts": "mixed", "anywhere_fraction": 0.5})
    ws = train_maps(LAYOUT, d)
    free_cells = 12 * 12
    dens = [w.obstacles.sum() / free_cells for w in ws]
    assert all(0.1 - 1e-9 <= x <= 0.2 + 1e-9 for x in dens)
    anywhere = [w.meta.get("starts") == "anywhere" for w in ws]
    assert sum(anywhere) == 4
    for w in heldout_maps(LAYOUT, d, 4):  # held-out: the layout's starts, in the base
        x0, y0, bw, bh = w.base
        assert all(x0 <= x < x0 + bw and y0 <= y < y0 + bh for x, y in w.starts)


def test_distance_fields_are_bfs():
    ws = train_maps(LAYOUT, SMALL)
    f = distance_fields(ws)
    for m in (0, 5):
        w = ws[m]
        for j in range(w.n_agents):
            d = bfs(w.obstacles, tuple(int(v) for v in w.targets[j]))
            assert np.array_equal(np.where(d < 0, 144, d).reshape(-1), f[m, j])


def test_load_maps_from_a_folder_and_a_json_list(tmp_path):
    (tmp_path / "a.txt").write_text("A..T\n.#..\n")
    (tmp_path / "b.map").write_text("A.#T\nA..T\n")
    ws = load_maps(tmp_path)
    assert [w.n_agents for w in ws] == [1, 2]
    js = tmp_path / "maps.json"
    js.write_text(json.dumps([["A..T", "...."], {"rows": ["AT", ".."]}, ws[1].to_dict()]))
    got = load_maps(js)
    assert [w.n_agents for w in got] == [1, 1, 2] and got[2] == ws[1]


@pytest.mark.parametrize(
    "content,match",
    [
        ("[]", "non-empty"),
        ("{}", "non-empty"),
        ("[5]", r"maps\.json\[0\]"),
        ('[["A...", "...."]]', "1 starts"),
        ('[["A.#T", "..#."]]', "cannot be reached"),
        ('[["A.xT", "...."]]', "unknown character"),
        ("not json", "not a readable JSON"),
    ],
)
def test_bad_map_files_are_refused_naming_maps(tmp_path, content, match):
    p = tmp_path / "maps.json"
    p.write_text(content)
    with pytest.raises(ConfigError, match=match) as e:
        load_maps(p)
    assert e.value.field == "maps"


def test_missing_maps_path_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_maps(tmp_path / "nope")
    with pytest.raises(ConfigError, match=r"no \*\.txt"):
        load_maps(tmp_path)


def test_env_draws_a_map_from_the_pool_at_every_reset():
    from torchrl.envs.utils import check_env_specs

    from swarmq_torch.envs.formation import FormationEnv

    ws = train_maps(LAYOUT, SMALL)
    env = FormationEnv(ws, batch_size=3, resample_maps=True, seed=4, max_steps=5)
    check_env_specs(env)
    seen = set()
    for _ in range(6):
        td = env.reset()
        assert torch.equal(td["map_index"][:, 0], env.map_idx)
        seen |= set(env.map_idx.tolist())
        starts = env.tables.starts[env.map_idx]
        assert torch.equal(td["agents", "cell"], starts)
    assert len(seen) > 3 and max(seen) < len(ws)
    env2 = FormationEnv(ws, batch_size=3, resample_maps=True, seed=4, max_steps=5)
    env.set_seed(4), env2.set_seed(4)
    env.reset(), env2.reset()
    assert torch.equal(env.map_idx, env2.map_idx)
    with pytest.raises(ValueError, match="resample_maps"):
        FormationEnv(ws, batch_size=3)
    with pytest.raises(ValueError, match="resample_maps"):
        FormationEnv(ws, batch_size=3, resample_maps="yes")


class _Always(torch.nn.Module):
    """A scripted policy: every agent takes action ``a``."""

    def __init__(self, a):
        super().__init__()
        self.a = a

    def forward(self, cell):
        return torch.full_like(cell, self.a)


def _policy(a):
    return TensorDictModule(
        _Always(a), in_keys=[("agents", "cell")], out_keys=[("agents", "action")]
    )


def test_evaluation_on_a_map_with_a_known_answer():
    # Row 0 (top): agent 0 walks right 3 cells to T; row 1: agent 1 walks right 1 cell.
    ws = load_maps_rows(["A..T", "..AT"])
    task = TaskConfig(max_steps=20, view_radius=2)
    rows = greedy_episodes(_policy(3), ws, task)
    r = rows[0]
    assert r == {"success_rate": 1.0, "agent_success_rate": 1.0, "team_steps": 3.0,
                 "sum_of_costs": 4.0, "lower_bound": 3.0, "optimality_gap": 0.0}  # fmt: skip
    # Always up: nobody arrives; team steps is the limit, every agent costs the limit.
    r = greedy_episodes(_policy(0), ws, task)[0]
    assert r["success_rate"] == 0.0 and r["team_steps"] == 20.0 and r["sum_of_costs"] == 40.0
    s = summarise(rows + rows)
    assert s["team_steps"] == {"mean": 3.0, "std": 0.0, "n": 2}


def load_maps_rows(rows):
    from swarmq_torch.sim.maps import _world_from_rows

    return [_world_from_rows(rows, "test")]


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "swarmq_torch", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)  # fmt: skip


TINY_SETS = ["--set", "task.world.width=8", "--set", "task.world.height=8",
             "--set", "task.maps.n_train=8", "--set", "num_envs=4", "--set", "task.max_steps=20",
             "--set", "eval_max_steps=20", "--set", "learning_starts=64", "--set", "batch_size=8",
             "--set", "hidden=16", "--set", "task.view_radius=2", "--set", "eval_maps=2",
             "--set", "threads=1"]  # fmt: skip


def test_cli_train_and_evaluate_a_deep_run(tmp_path, capsys):
    from swarmq_torch.cli import main

    out = tmp_path / "run"
    p = _cli("train", "--method", "dqn-sie-distill", "--agents", "2", "--frames", "512", *TINY_SETS,
             "--set", "distill_every=4", "--out", str(out), "--quiet")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "held-out (2 maps)" in p.stdout
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "corridor.txt").write_text("A......T\n..A....T\n")
    rep = tmp_path / "ev.json"
    # One evaluation as a subprocess (the command's smoke run), the rest in-process (what the CLI
    # runs is main()).
    for i, (maps, extra) in enumerate((
        ("heldout", []),
        (str(tmp_path / "m"), ["--epsilon", "0.1", "--agent-blocking"]),
        ("heldout", ["--action-mask"]),
    )):  # fmt: skip
        argv = ["evaluate", "--run", str(out), "--maps", maps, "--n-maps", "3", *extra,
                "--out", str(rep)]  # fmt: skip
        if i == 0:
            p = _cli(*argv)
            assert p.returncode == 0, p.stderr
        else:
            assert main(argv) == 0
        d = json.loads(rep.read_text())
        for k in ("success_rate", "agent_success_rate", "team_steps", "sum_of_costs",
                  "lower_bound", "optimality_gap"):  # fmt: skip
            assert set(d[k]) == {"mean", "std", "n"}
        assert len(d["per_map"]) == d["team_steps"]["n"]
        assert d["action_mask"] is ("--action-mask" in extra)  # how the network acted
    # The report never replaces a file of a run folder.
    before = (out / "summary.json").read_text()
    capsys.readouterr()
    assert main(["evaluate", "--run", str(out), "--out", str(out / "summary.json")]) == 2
    assert "out:" in capsys.readouterr().err and (out / "summary.json").read_text() == before
    # The resumed run's method is read from its folder: no --method needed.
    assert main(["train", "--resume", "--frames", "1024", "--out", str(out), "--quiet"]) == 0
    assert "dqn-sie-distill: 1024 frames" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args,match",
    [
        (["train", "--method", "dqn", "--episodes", "5"], "episodes: an option of the tabular"),
        (["train", "--method", "dqn", "--preset", "paper-closest"], "preset"),
        (["train", "--method", "sql", "--frames", "5"], "frames: an option of the deep"),
        (["train", "--method", "dqn", "--set", "task.maps.density_max=2"], "task.maps.density_max"),
        (["train", "--method", "dqn", "--set", "maps.density_max=2"], "task.maps.density_max"),
        (["train", "--method", "dqn", "--set", "share_period=2"], "share_period: no longer"),
        (["train", "--method", "dqn", "--set", "gamma=-1"], "gamma"),
        (["evaluate", "--run", "NOPE", "--out", "x.json"], "run"),
    ],
)
def test_cli_bad_input_names_the_field(tmp_path, args, match):
    args = [a.replace("NOPE", str(tmp_path / "nope")) for a in args]
    if args[0] == "train":
        args += ["--out", str(tmp_path / "o")]
    p = _cli(*args, cwd=tmp_path)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert match in p.stderr and "Traceback" not in p.stderr


def test_evaluate_a_tabular_run_on_its_own_maps(tmp_path):
    from swarmq_torch import TrainConfig, train
    from swarmq_torch.runs.evaluation import evaluate_run

    # A corridor the greedy tables learn at once: the answer is 3 steps for the one agent.
    cfg = TrainConfig(method='sql', trials=2, episodes=300, backend='torch', task=TaskConfig(world={'ascii_map': ['A..T', '....'], 'roi': [3, 1, 1, 1], 'base': [0, 1, 1, 1]}))  # fmt: skip
    train(cfg, out=tmp_path / "run", progress=False)
    rep = evaluate_run(tmp_path / "run", episodes=3)
    assert rep["maps"] == "train" and len(rep["per_map"]) == 2
    assert rep["success_rate"]["mean"] == 1.0 and rep["team_steps"]["mean"] == 3.0
    assert rep["lower_bound"]["mean"] == 3.0 and rep["optimality_gap"]["mean"] == 0.0
    with pytest.raises(ConfigError, match="own maps") as e:
        evaluate_run(tmp_path / "run", "heldout")
    assert e.value.field == "maps"
    for kw, field in (({"n_maps": 0}, "n_maps"), ({"episodes": 0}, "episodes"),
                      ({"epsilon": 2.0}, "epsilon"), ({"epsilon": 0.1}, "epsilon"),
                      ({"agent_blocking": True}, "agent_blocking"),
                      ({"action_mask": True}, "action_mask"),
                      ({"action_mask": "yes"}, "action_mask"),
                      ({"agent_networks": "cycle"}, "agent_networks")):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            evaluate_run(tmp_path / "run", **kw)
        assert e.value.field == field
