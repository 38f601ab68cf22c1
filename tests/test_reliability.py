"""Trying to break the tools (issue #20): every case here failed on 0.1 and must stay fixed.

Deep runs keep the promises of tabular ones (exact resume after any signal, checked checkpoints),
and no command can overwrite, mix or lose a run folder, or end in a traceback."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from conftest import SMALL, tabular
from swarmq_torch.config import ConfigError
from swarmq_torch.runs.checkpoint import digest
from swarmq_torch.runs.folder import RunFolder, check_output_file
from swarmq_torch.runs.lifecycle import train

DEEP_SETS = ["--set", "task.world.width=8", "--set", "task.world.height=8", "--agents", "2",
             "--set", "task.maps.n_train=8", "--set", "num_envs=4", "--set", "task.max_steps=20",
             "--set", "eval_max_steps=20", "--set", "learning_starts=64", "--set", "batch_size=8",
             "--set", "hidden=16", "--set", "task.view_radius=2", "--set", "eval_maps=2",
             "--set", "threads=1", "--set", "checkpoint_frames=256", "--set", "distill_every=4",
             "--set", "buffer_size=500"]  # fmt: skip


def _swarmq(*args, **kw):
    return subprocess.run([sys.executable, "-m", "swarmq_torch", *map(str, args)],
                          capture_output=True, text=True, timeout=600, **kw)  # fmt: skip


def _final_weights(run) -> str:
    from swarmq_torch.runs.checkpoint import read_checkpoint

    ck = read_checkpoint(run / "checkpoint.pt")
    return digest(ck.payload["value"])


# --------------------------------------------------------------------------- 1, 11: deep resume
@pytest.fixture(scope="module")
def deep_whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("deep") / "whole"
    p = _swarmq("train", "--method", "dqn-sie-distill", "--frames", "2048", *DEEP_SETS, "--quiet",
                "--out", out)  # fmt: skip
    assert p.returncode == 0, p.stderr
    return out


# SIGTERM and kill -9 by default; SIGINT (which test_cli's Ctrl-C test also sends) and a second
# kill -9 moment under -m slow (the suite's time budget).
@pytest.mark.parametrize("sig,seed", [pytest.param(signal.SIGINT, 0, marks=pytest.mark.slow),
                                      (signal.SIGTERM, 1), (signal.SIGKILL, 2),
                                      pytest.param(signal.SIGKILL, 3, marks=pytest.mark.slow)])  # fmt: skip
def test_a_deep_run_stopped_by_any_signal_resumes_exactly(deep_whole, tmp_path, sig, seed):
    """A signal at a random moment (seeded), then --resume: the same final weights and episodes as
    the run that never stopped (SIGINT and SIGTERM checkpoint at the next consistent point; after
    kill -9 the last checkpoint, the one at the start included, is a consistent point too)."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "swarmq_torch", "train", "--method", "dqn-sie-distill", "--frames", "2048",
            *DEEP_SETS, "--quiet", "--out", str(out)]  # fmt: skip
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").is_file() and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(random.Random(seed).uniform(0.0, 1.5))
    p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    if p.returncode == 0:  # it finished first: nothing to interrupt at that moment
        pytest.skip("the run ended before the signal")
    expected = {signal.SIGKILL: -9}.get(sig, 130)
    assert p.returncode == expected, err
    r = _swarmq("train", "--resume", "--quiet", "--out", out)
    assert r.returncode == 0, r.stderr
    assert _final_weights(out) == _final_weights(deep_whole)
    assert (out / "episodes.csv").read_text() == (deep_whole / "episodes.csv").read_text()


# The kill -9 case above failed about once in two when its moment fell after the last checkpoint:
# the resume ran one more batch (2080 frames). These two are that moment, made without a signal.
@pytest.mark.parametrize("lost", [(), ("episodes.csv", "summary.json", "learning_curve.png")],
                         ids=["finished", "killed-while-writing-outputs"])  # fmt: skip
def test_a_deep_run_resumed_from_its_last_checkpoint_runs_no_frames(deep_whole, tmp_path, lost):
    out = tmp_path / "run"
    shutil.copytree(deep_whole, out, ignore=shutil.ignore_patterns(".lock", *lost))
    if lost:  # as the folder is between the last checkpoint and run.json's "finished"
        info = json.loads((out / "run.json").read_text())
        (out / "run.json").write_text(json.dumps({**info, "status": "running"}))
    r = _swarmq("train", "--resume", "--quiet", "--out", out)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "run.json").read_text())["frames_done"] == 2048
    assert _final_weights(out) == _final_weights(deep_whole)
    assert (out / "episodes.csv").read_text() == (deep_whole / "episodes.csv").read_text()


# --------------------------------------------------------------------------- 2, 3, 7: folders
def test_the_lock_survives_a_replaced_lock_file(tmp_path):
    with RunFolder(tmp_path):
        os.replace(tmp_path / ".lock", tmp_path / "moved")
        (tmp_path / ".lock").write_text("1")
        with pytest.raises(ConfigError, match="in use by another swarmq run"):
            train(tabular(trials=1, episodes=2), out=tmp_path, force=True)


def test_evaluate_and_render_never_write_a_runs_own_files(tmp_path, capsys):
    from swarmq_torch.cli import main

    run = tmp_path / "run"
    train(tabular(method="sql", trials=1, episodes=5, world=SMALL, max_steps=30), out=run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    for cmd in (["evaluate", "--run", run, "--out", run / ".lock"],
                ["evaluate", "--run", run, "--out", run / "summary.json"],
                ["render", "--run", run, "--out", run / "learning_curve.png"]):  # fmt: skip
        assert main([str(a) for a in cmd]) == 2
        err = capsys.readouterr().err
        assert "out:" in err and "a file of the run" in err, err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert (
        main(["evaluate", "--run", str(run), "--out", str(run / "report.json")]) == 0
    )  # a new file


def test_no_output_replaces_a_link_a_fifo_or_a_device(tmp_path):
    from swarmq_torch.io import atomic_write_text

    fifo, link, target = tmp_path / "fifo", tmp_path / "link", tmp_path / "target"
    os.mkfifo(fifo)
    target.write_text("keep")
    link.symlink_to(target)
    for p in (fifo, link):
        with pytest.raises(ValueError, match="not a regular file"):
            atomic_write_text(p, "x")
        with pytest.raises(ConfigError, match="^out: .*not a regular file"):
            check_output_file(p)
    with pytest.raises(ConfigError, match="^out: /dev/null is not a regular file"):
        check_output_file("/dev/null")  # only looked at: never written
    assert fifo.exists() and not fifo.is_file() and target.read_text() == "keep"
    with pytest.raises(ConfigError, match="^out: expected"):
        check_output_file("")
    with pytest.raises(ConfigError, match="^out: expected the path of a folder"):
        RunFolder("")


# --------------------------------------------------------------------------- 4: deep checkpoints
def _deep_cfg(**kw):
    from swarmq_torch import DQNConfig

    task = dict(max_steps=20, view_radius=2, world=dict(width=8, height=8, agents=2),
                maps=dict(n_train=8))  # fmt: skip
    base = dict(frames=256, num_envs=4, learning_starts=64, batch_size=8, hidden=16, eval_maps=0,
                threads=1, buffer_size=500, task=task)  # fmt: skip
    return DQNConfig.from_dict({**base, **kw})


def _forge(path, edit):
    ck = torch.load(path, weights_only=True)
    edit(ck)
    ck["digest"] = digest({k: v for k, v in ck.items() if k != "digest"})
    torch.save(ck, path)


def _nan_weights(ck):
    ck["payload"]["value"]["module.params.0.weight"].fill_(float("nan"))


def _wider_map(ck):
    ck["config"]["task"]["world"]["width"] = 9


@pytest.mark.parametrize("edit,maps_too,match", [
    (_nan_weights, False, "inf or NaN"),
    (_wider_map, False, "maps.json is missing or differs"),
    (_wider_map, True, "training maps differ from the ones its config builds"),
])  # fmt: skip
def test_a_forged_deep_checkpoint_is_refused(tmp_path, edit, maps_too, match):
    from swarmq_torch.learn.deep.trainer import start_files
    from swarmq_torch.runs.checkpoint import read_checkpoint

    train(_deep_cfg(), out=tmp_path)
    _forge(tmp_path / "checkpoint.pt", edit)
    ck = read_checkpoint(tmp_path / "checkpoint.pt")
    if maps_too:  # the forger rewrites maps.json for the edited config as well
        (tmp_path / "maps.json").write_text(start_files(ck.config)["maps.json"])
    with pytest.raises(ValueError, match=match):
        train(ck.config.replace(frames=512), out=tmp_path, resume=True)


def _wider_second_pool(ck):
    ck["config"]["mix"]["width"] = 9


def _second_pool_action_out_of_range(ck):
    ck["payload"]["mix"]["replay"]["fields"]["action"].fill_(200)


@pytest.mark.parametrize("edit,match", [
    (_wider_second_pool, "second pool's training maps \\(mix\\) differ"),
    (_second_pool_action_out_of_range, "replay action: holds values outside"),
])  # fmt: skip
def test_a_forged_second_pool_in_a_deep_checkpoint_is_refused(tmp_path, edit, match):
    """``DQNConfig.mix``: the second pool's maps are checked against its config on resume, and its
    replay is range-checked before a loss reads it."""
    from swarmq_torch.learn.deep.trainer import start_files
    from swarmq_torch.runs.checkpoint import read_checkpoint

    train(_deep_cfg(method="dqn-sie", mix={"agents": 4}), out=tmp_path)
    _forge(tmp_path / "checkpoint.pt", edit)
    ck = read_checkpoint(tmp_path / "checkpoint.pt")
    (tmp_path / "maps.json").write_text(start_files(ck.config)["maps.json"])
    with pytest.raises(ValueError, match=match):
        train(ck.config.replace(frames=512), out=tmp_path, resume=True)


def test_another_methods_checkpoint_with_the_run_id_pasted_in_is_refused(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    train(_deep_cfg(method="dqn"), out=a)
    train(_deep_cfg(method="dqn-sie-distill"), out=b)
    run_id = json.loads((a / "run.json").read_text())["run_id"]
    _forge(b / "checkpoint.pt", lambda ck: ck.__setitem__("run_id", run_id))
    (a / "checkpoint.pt").write_bytes((b / "checkpoint.pt").read_bytes())
    with pytest.raises(
        ValueError, match="a dqn-sie-distill checkpoint, but the folder's run is 'dqn'"
    ):
        train(_deep_cfg(method="dqn", frames=512), out=a, resume=True)


def test_an_edited_maps_json_is_refused(tmp_path):
    from swarmq_torch.runs.evaluation import evaluate_run

    train(_deep_cfg(), out=tmp_path)
    d = json.loads((tmp_path / "maps.json").read_text())
    d["heldout_seeds"][0] = 5
    (tmp_path / "maps.json").write_text(json.dumps(d))
    for call in (lambda: train(_deep_cfg(frames=512), out=tmp_path, resume=True),
                 lambda: evaluate_run(tmp_path)):  # fmt: skip
        with pytest.raises(ValueError, match="maps.json is missing or differs"):
            call()


# --------------------------------------------------------------------------- 5: the gap
def test_the_optimality_gap_is_never_negative():
    from swarmq_torch.sim.metrics import optimality_gap

    assert optimality_gap(10, 20).item() == 0.0  # cut by the step limit below the bound
    assert optimality_gap(30, 20).item() == 0.5
    w = {**SMALL, "agents": 4}
    res = train(tabular(method="sql", trials=2, episodes=3, world=w, max_steps=3))
    assert res.summary()["optimality_gap"]["mean"] == 0.0 and res.lower_bound[0] > 3


# --------------------------------------------------------------------------- 6: loggers
def _csv_steps(run) -> list[int]:
    f = next((run / "logs").rglob("trial_0/team_steps.csv"))
    return [int(line.split(",")[0]) for line in f.read_text().splitlines()]


def test_logs_hold_each_episode_once_across_a_stop_a_resume_and_force(tmp_path):
    cfg = tabular(method="sql", trials=1, episodes=30, world=SMALL, max_steps=30,
                  checkpoint_every=10, chunk_steps=30)  # small kernel calls: a stop at 10  # fmt: skip
    run = tmp_path / "run"
    train(cfg, out=run, logger="csv", stop_after=10)
    assert _csv_steps(run) == list(range(10))
    train(cfg, out=run, resume=True, logger="csv")
    assert _csv_steps(run) == list(range(30))
    train(cfg.replace(episodes=20), out=run, force=True, logger="csv")
    assert _csv_steps(run) == list(range(20))  # the earlier run's logs went with it


def test_logs_after_kill_minus_nine_and_resume_have_no_duplicate(tmp_path):
    run = tmp_path / "run"
    args = [sys.executable, "-m", "swarmq_torch", "train", "--method", "sql", "--trials", "2",
            "--episodes", "200000", "--backend", "torch", "--set", "task.world.width=12",
            "--set", "task.world.height=12", "--agents", "4", "--set", "task.world.roi_size=4",
            "--set", "task.world.base_size=4", "--set", "task.max_steps=30",
            "--set", "checkpoint_every=100", "--logger", "csv", "--quiet", "--out", str(run)]  # fmt: skip
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not list(run.rglob("trial_0/team_steps.csv")):
        time.sleep(0.1)
    time.sleep(1.5)
    p.kill()
    p.communicate()
    steps = _csv_steps(run)
    assert steps == list(range(len(steps))) and len(steps) >= 100
    r = _swarmq("train", "--resume", "--episodes", str(len(steps) + 150), "--quiet", "--out", run,
                "--logger", "csv")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert _csv_steps(run) == list(range(len(steps) + 150))


# --------------------------------------------------------------------------- 8, 9, 12, 13
@pytest.mark.parametrize("kw,field", [(dict(buffer_size=4, batch_size=8), "buffer_size"),
                                      (dict(learning_starts=300), "learning_starts")])  # fmt: skip
def test_a_deep_run_that_cannot_train_is_refused(kw, field):
    with pytest.raises(ConfigError, match=f"^{field}: .*no update would be made"):
        _deep_cfg(**kw)


def test_two_sweeps_cannot_share_a_folder(tmp_path):
    from swarmq_torch.study.sweep import SweepLock, sweep

    base = tabular(trials=1, episodes=2, world=SMALL).to_dict()
    with SweepLock(tmp_path):
        with pytest.raises(ConfigError, match="^--out: .*in use by another swarmq sweep"):
            sweep(base, ["seed=1,2"], [], tmp_path, engine="local")
    with pytest.raises(ConfigError, match="^--grid: value 1 of 'seed' is given twice"):
        sweep(base, ["seed=1,1"], [], tmp_path, engine="local")


def test_resume_and_force_together_leave_no_folder(tmp_path):
    with pytest.raises(ConfigError, match="^resume: resume and force"):
        train(tabular(trials=1, episodes=2), out=tmp_path / "new", resume=True, force=True)
    assert not (tmp_path / "new").exists()


def test_a_full_disk_at_the_first_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    from swarmq_torch.cli import main

    def full(*a, **k):
        raise RuntimeError("[enforce fail at inline_container.cc:778] . PytorchStreamWriter failed "
                           "writing file data/0: file write failed")  # fmt: skip

    monkeypatch.setattr(torch, "save", full)
    rc = main(["train", "--method", "sql", "--trials", "1", "--episodes", "2", "--quiet",
               "--out", str(tmp_path / "run")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "cannot write the checkpoint" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("entry,match", [
    ({"width": 1e309}, "width must be an integer"),
    ({"width": 2.9}, "width must be an integer"),
    ({"targets": [[1.7, 1.2]]}, "targets must be a list of"),
    ({"obstacles": ["XX", ".."]}, "obstacles hold 'X'"),
])  # fmt: skip
def test_a_json_map_is_checked_not_truncated(tmp_path, entry, match):
    from swarmq_torch.sim.maps import load_maps

    good = {"format": "swarmq-world-v1", "width": 2, "height": 2, "obstacles": ["..", ".."],
            "starts": [[0, 0]], "targets": [[1, 1]], "base": [0, 0, 1, 1], "roi": [1, 1, 1, 1]}  # fmt: skip
    p = tmp_path / "maps.json"
    p.write_text(json.dumps([{**good, **entry}]))
    with pytest.raises(ConfigError, match=match) as e:
        load_maps(p)
    assert e.value.field == "maps"
