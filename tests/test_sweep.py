"""Sweeps on Ray and locally: the same results, reruns skip, interrupted cells resume, a bad cell is
reported while the others finish; the loggers write what TensorBoard reads."""

import json
import shutil

import pytest

from conftest import SMALL, tensorboard_scalars
from swarmq_torch.cli import main
from swarmq_torch.config import ConfigError
from swarmq_torch.study.sweep import METRICS, expand, sweep

BASE = {
    "trials": 2,
    "episodes": 30,
    "max_steps": 60,
    "roi_episodes": 30,
    "checkpoint_every": 10,
    "chunk_steps": 120,
    "threads": 1,
    "world": dict(SMALL),
}
GRID = ["method=sql,sql-sie", "seed=0,1"]


def strip(rows):
    """The rows without what depends on timing or the engine."""
    drop = ("seconds", "wall_seconds_mean")
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_grid_syntax_and_expansion():
    assert expand(["a=1,2", "b=x,y"], []) == [
        {"a": 1, "b": "x"}, {"a": 1, "b": "y"}, {"a": 2, "b": "x"}, {"a": 2, "b": "y"},
    ]  # fmt: skip
    assert expand(["a=1,2"], ["b=[1,2],[3,4]", "c=p,q"]) == [
        {"a": 1, "b": [1, 2], "c": "p"}, {"a": 1, "b": [3, 4], "c": "q"},
        {"a": 2, "b": [1, 2], "c": "p"}, {"a": 2, "b": [3, 4], "c": "q"},
    ]  # fmt: skip
    for grid, zipped, opt in [
        (["noequals"], [], "--grid"),
        (["a=1,,2"], [], "--grid"),
        (["a="], [], "--grid"),
        (["a=1", "a=2"], [], "--grid"),
        ([], ["a=1,2", "b=1"], "--zip"),
        ([], [], "--grid"),
    ]:
        with pytest.raises(ConfigError, match=f"^{opt}: "):
            expand(grid, zipped)


def test_local_and_ray_give_the_same_results_and_reruns_skip(tmp_path, ray_cluster, capsys):
    local = sweep(BASE, GRID, [], tmp_path / "local", engine="local", quiet=True)
    on_ray = sweep(BASE, GRID, [], tmp_path / "ray", engine="ray", quiet=True)
    assert [r["status"] for r in local] == ["done"] * 4 == [r["status"] for r in on_ray]
    assert strip(local) == strip(on_ray)
    cols = json.loads((tmp_path / "local" / "results.json").read_text())["rows"][0]
    for m in METRICS:
        assert {f"{m}_mean", f"{m}_std", f"{m}_n"} <= set(cols)
    assert {"method", "seed", "cell", "status"} <= set(cols)
    header = (tmp_path / "local" / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["method", "seed"] and "team_steps_after_mean" in header
    assert (tmp_path / "local" / "report.md").is_file()
    assert (tmp_path / "local" / "sweep_method.png").is_file()
    again = sweep(BASE, GRID, [], tmp_path / "ray", engine="ray")
    assert [r["status"] for r in again] == ["skipped"] * 4
    assert "already finished, skipped" in capsys.readouterr().out
    assert strip(again) == [{**r, "status": "skipped"} for r in strip(on_ray)]


def test_an_interrupted_cell_resumes_and_a_bad_cell_is_reported(tmp_path):
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.runs.lifecycle import train
    from swarmq_torch.study.sweep import make_cells

    grid = ["method=sql,sql-sie", "alpha=0.1,7"]  # alpha=7 is out of range: those cells fail
    cells = make_cells(BASE, expand(grid, []), tmp_path)
    first = cells[0]  # sql, alpha 0.1: leave it half done, as a killed worker would
    train(TrainConfig.from_dict(first.config), out=first.folder, stop_after=10)
    rows = sweep(BASE, grid, [], tmp_path, engine="local", quiet=True)
    status = {(r["method"], r["alpha"]): r["status"] for r in rows}
    assert status == {("sql", 0.1): "done", ("sql-sie", 0.1): "done",
                      ("sql", 7): "failed", ("sql-sie", 7): "failed"}  # fmt: skip
    bad = [r for r in rows if r["status"] == "failed"][0]
    assert "alpha: must be" in bad["error"]
    full = sweep(BASE, ["method=sql"], [], tmp_path / "fresh", engine="local", quiet=True)
    assert rows[0]["team_steps_after_mean"] == full[0]["team_steps_after_mean"]  # resumed exactly


def test_the_cli_sweep_and_its_bad_options(tmp_path, capsys):
    args = ["sweep", "--engine", "local", "--trials", "1", "--episodes", "10", "--quiet"]
    args += ["--set", "world.width=12", "--set", "world.height=12", "--set", "max_steps=60"]
    args += ["--set", "world.agents=4", "--set", "roi_episodes=20"]
    assert main([*args, "--grid", "method=sql,sql-d", "--out", str(tmp_path / "s")]) == 0
    assert len(json.loads((tmp_path / "s" / "results.json").read_text())["rows"]) == 2
    assert main([*args, "--grid", "method", "--out", str(tmp_path / "t")]) == 2
    assert "--grid: expected KEY=VALUE" in capsys.readouterr().err
    assert main([*args, "--grid", "nonsense=1,2", "--out", str(tmp_path / "u")]) == 1
    rows = json.loads((tmp_path / "u" / "results.json").read_text())["rows"]
    assert all(r["status"] == "failed" and "nonsense: unknown key" in r["error"] for r in rows)


def test_tensorboard_events_have_the_expected_tags(tmp_path):
    pytest.importorskip("tensorboard")
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.runs.lifecycle import train

    train(TrainConfig.from_dict({**BASE, "method": "sql"}), out=tmp_path, logger="tensorboard")
    acc = tensorboard_scalars(tmp_path)
    tags = set(acc.Tags()["scalars"])
    assert {
        f"trial_{i}/{m}" for i in (0, 1) for m in ("team_steps", "success", "gap", "epsilon")
    } <= tags
    assert len(acc.Scalars("trial_0/team_steps")) == 30


def test_csv_logger_and_a_missing_logger(tmp_path):
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.runs.lifecycle import train

    train(TrainConfig.from_dict({**BASE, "method": "sql"}), out=tmp_path / "a", logger="csv")
    assert list((tmp_path / "a" / "logs").rglob("*team_steps*"))
    with pytest.raises(ConfigError, match="^logger: "):
        train(TrainConfig.from_dict(BASE), out=tmp_path / "b", logger="visdom")
    shutil.rmtree(tmp_path / "a")


def test_a_cell_killed_mid_run_is_resumed(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from swarmq_torch.study.sweep import expand, make_cells, run_cell

    base = {**BASE, "episodes": 200000, "checkpoint_every": 50}
    cell = make_cells(base, expand(["method=sql"], []), tmp_path)[0]
    cfg = tmp_path / "cell.json"
    cfg.write_text(json.dumps(cell.config))
    p = subprocess.Popen(
        [sys.executable, "-m", "swarmq_torch", "train", "--config", str(cfg), "--quiet",
         "--out", str(cell.folder)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if json.loads((cell.folder / "run.json").read_text()).get("episodes_done", 0) >= 100:
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    p.send_signal(signal.SIGKILL)  # a lost worker: no handler runs, the lock goes with the process
    p.wait(timeout=60)
    done_before = json.loads((cell.folder / "run.json").read_text())["episodes_done"]
    assert 100 <= done_before < 200000
    # What a rerun of the sweep does for this cell (run_cell), with a shorter budget so the test is
    # quick: episodes may change on resume, down to the episodes done.
    r = run_cell({**cell.config, "episodes": done_before + 100}, str(cell.folder))
    assert r["status"] == "done" and r["resumed"]
    assert json.loads((cell.folder / "summary.json").read_text())["episodes"] == done_before + 100


def test_a_terminated_local_sweep_stops_its_workers(tmp_path):
    """SIGTERM to a parallel local sweep ends its worker processes as well (each checkpoints its
    cell), instead of leaving them running cells for nobody."""
    import os
    import signal
    import subprocess
    import sys
    import time

    base = tmp_path / "base.json"
    base.write_text(json.dumps({**BASE, "episodes": 500000, "checkpoint_every": 50}))
    out = tmp_path / "sweep"
    p = subprocess.Popen(
        [sys.executable, "-m", "swarmq_torch", "sweep", "--engine", "local", "--max-parallel", "2",
         "--config", str(base), "--grid", "seed=0,1", "--quiet", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip

    def children():
        kids = []
        for t in os.listdir(f"/proc/{p.pid}/task"):
            with open(f"/proc/{p.pid}/task/{t}/children") as f:
                kids += [int(x) for x in f.read().split()]
        return kids

    deadline = time.time() + 120
    running = []
    while time.time() < deadline:
        running = list((out / "cells").glob("*/checkpoint.pt")) if (out / "cells").is_dir() else []
        if len(running) == 2:
            break
        time.sleep(0.2)
    assert len(running) == 2, "the two cells did not start"
    workers = children()
    assert workers
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=120)

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"

    deadline = time.time() + 60
    while time.time() < deadline and any(alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(alive(w) for w in workers)
