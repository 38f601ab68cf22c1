"""Run folders, checkpoints and resume: nothing can crash, mix or silently lose a run."""

import json
import os

import pytest
import torch

from conftest import SMALL
from swarmq_torch.config import ConfigError
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.train import train
from swarmq_torch.runs.folder import (
    RunFolder,
    RunInterrupted,
    load_run,
    read_checkpoint,
    save_run,
)
from swarmq_torch.runs import folder as runs
from swarmq_torch.sim.world import WorldConfig


def small(**kw):
    base = dict(
        trials=2,
        episodes=40,
        max_steps=60,
        roi_episodes=30,
        checkpoint_every=10,
        chunk_steps=120,  # small kernel calls, so that stop_after stops early (no effect on results)
        world=WorldConfig(**SMALL),
    )
    base.update(kw)
    return TrainConfig(**base)


def same(a, b):
    assert torch.equal(a.q1, b.q1)
    for k in a.metrics:
        assert torch.equal(a.metrics[k], b.metrics[k]), k


# --------------------------------------------------------------------------- folders
def test_a_non_empty_folder_is_refused_and_force_starts_over(tmp_path):
    train(small(method="sql-d"), out=tmp_path)
    assert (tmp_path / "roi_steps.csv").is_file()
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="^out: .* not empty: it holds a finished run"):
        train(small(method="sql"), out=tmp_path)
    old_id = json.loads((tmp_path / "run.json").read_text())["run_id"]
    train(small(method="sql"), out=tmp_path, force=True)
    info = json.loads((tmp_path / "run.json").read_text())
    assert info["run_id"] != old_id and info["status"] == "finished"
    assert json.loads((tmp_path / "config.json").read_text())["method"] == "sql"
    assert not (tmp_path / "roi_steps.csv").exists()  # the earlier run's file is gone
    assert (tmp_path / "notes.txt").read_text() == "mine"  # a file that is not a run's stays


def test_two_runs_cannot_share_a_folder(tmp_path):
    with RunFolder(tmp_path):
        with pytest.raises(ConfigError, match=f"in use by another swarmq run \\(pid {os.getpid()}"):
            train(small(), out=tmp_path)
    train(small(), out=tmp_path)  # the lock is gone with its holder


def test_interrupted_before_the_first_checkpoint(tmp_path, monkeypatch):
    import importlib

    T = importlib.import_module("swarmq_torch.learn.tabular.train")

    def ctrl_c(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(T, "pretrain_roi", ctrl_c)
    with pytest.raises(RunInterrupted) as e:
        train(small(method="sql-d"), out=tmp_path)
    assert e.value.checkpoint is None and not (tmp_path / "checkpoint.pt").exists()
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="interrupted before its first checkpoint"):
        train(small(method="sql-d"), out=tmp_path)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(small(method="sql-d"), out=tmp_path, resume=True)
    train(small(method="sql-d"), out=tmp_path, force=True)


def test_an_unfinished_run_is_not_discarded_without_force(tmp_path):
    train(small(), out=tmp_path, stop_after=10)
    with pytest.raises(ConfigError, match="unfinished run \\(continue it with --resume\\)"):
        train(small(), out=tmp_path)


def test_leftover_temporaries_are_removed(tmp_path):
    train(small(), out=tmp_path, stop_after=10)
    junk = tmp_path / ".checkpoint.pt.x1y2.tmp"
    junk.write_bytes(b"half a file")
    train(small(), out=tmp_path, resume=True)
    assert not junk.exists()


def test_out_that_is_a_file_or_under_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for out in (f, f / "sub"):
        with pytest.raises(ConfigError, match="^out: "):
            train(small(), out=out)


def test_save_run_claims_only_an_empty_folder_or_its_own_run(tmp_path):
    r = train(small(episodes=20))
    save_run(r, tmp_path / "a")
    save_run(r, tmp_path / "a")  # the same run again
    other = train(small(episodes=20, seed=1))
    with pytest.raises(ConfigError, match="not empty"):
        save_run(other, tmp_path / "a")
    save_run(other, tmp_path / "a", force=True)
    assert json.loads((tmp_path / "a" / "config.json").read_text())["seed"] == 1


# --------------------------------------------------------------------------- resume
def test_resume_names_every_changed_field(tmp_path):
    train(small(), out=tmp_path, stop_after=10)
    with pytest.raises(ConfigError) as e:
        train(
            small(alpha=0.5, seed=7, world=WorldConfig(**{**SMALL, "agents": 2})),
            out=tmp_path,
            resume=True,
        )
    msg = str(e.value)
    assert msg.startswith("resume: ") and all(f in msg for f in ("alpha", "seed", "world.agents"))


@pytest.mark.parametrize("method", ["sql-sie", "sql-sae"])
def test_resume_may_extend_a_run_bit_for_bit(tmp_path, method):
    full = train(small(method=method, episodes=60, sae_worlds=2))
    train(small(method=method, episodes=30, sae_worlds=2), out=tmp_path)  # finished at 30
    res = train(small(method=method, episodes=60, sae_worlds=2), out=tmp_path, resume=True)
    same(full, res)
    with pytest.raises(ConfigError, match="^episodes: 20 is below the 60 episodes"):
        train(small(method=method, episodes=20, sae_worlds=2), out=tmp_path, resume=True)


def test_an_edited_map_file_is_refused_and_render_uses_the_saved_worlds(tmp_path, monkeypatch):
    m = tmp_path / "map.txt"
    rows = ["....T.", ".....T", "..#...", "......", "......", "A.A..."]
    m.write_text("\n".join(rows))
    wc = WorldConfig(obstacle_map=str(m), roi=[4, 4, 2, 2], base=[0, 0, 3, 1])
    cfg = small(method="sql", world=wc, max_steps=30)
    train(cfg, out=tmp_path / "run", stop_after=10)
    m.write_text("\n".join(["#...T."] + rows[1:]))
    with pytest.raises(ConfigError, match="^world: the maps this config builds differ"):
        train(cfg, out=tmp_path / "run", resume=True)
    m.unlink()
    monkeypatch.chdir("/")
    back = load_run(tmp_path / "run")
    assert not back.worlds[0].obstacles[0, 5] and back.worlds[0].obstacles[2, 3]


# --------------------------------------------------------------------------- crafted checkpoints
def _rewrite(path, edit, fix_digest=True):
    raw = torch.load(path, weights_only=True)
    edit(raw)
    if fix_digest and all(isinstance(v, torch.Tensor) for v in raw["state"].values()):
        raw["digest"] = runs._digest(raw)
    torch.save(raw, path)


def _state(name, fn):
    def edit(raw):
        raw["state"][name] = fn(raw["state"][name])

    return edit


S = SMALL["width"] * SMALL["height"]
CRAFTED = {
    "pos out of range": _state("pos", lambda t: t.fill_(S)),
    "pos negative": _state("pos", lambda t: t.fill_(-1)),
    "map_idx out of range": _state("map_idx", lambda t: t.fill_(7)),
    "episode counter past the budget": _state("ep", lambda t: t.fill_(10**9)),
    "episode counter negative": _state("ep", lambda t: t.fill_(-3)),
    "chosen target out of range": _state("chosen", lambda t: t.fill_(99)),
    "last action out of range": _state("last_a", lambda t: t.fill_(4)),
    "last cell out of range": _state("last_s", lambda t: t.fill_(S + 5)),
    "step past the limit": _state("step", lambda t: t.fill_(10**6)),
    "world id changed": _state("world_id", lambda t: t + 1),
    "table of the wrong shape": _state("q1", lambda t: t[:, :, :-1]),
    "table of the wrong dtype": _state("q1", lambda t: t.double()),
    "cells of the wrong dtype": _state("pos", lambda t: t.int()),
    "NaN in the table": _state("q1", lambda t: t.fill_(float("nan"))),
    "an entry missing": lambda raw: raw["state"].pop("taken"),
    "an entry too many": lambda raw: raw["state"].__setitem__("extra", torch.zeros(1)),
    "roi steps of the wrong shape": lambda raw: raw.__setitem__(
        "roi_steps", torch.zeros(1, dtype=torch.int64)
    ),
    "a non-tensor in the state": lambda raw: raw["state"].__setitem__("pos", [1, 2]),
    "timings that are not JSON": lambda raw: raw.__setitem__("timings", "{nope"),
    "worlds edited": lambda raw: raw.__setitem__("worlds", raw["worlds"].replace(".", "#", 3)),
    "config made invalid": lambda raw: raw["config"].__setitem__("alpha", 7.0),
    "config of another run": lambda raw: raw["config"].__setitem__("episodes", 41),
}


@pytest.fixture(scope="module")
def unfinished(tmp_path_factory):
    out = tmp_path_factory.mktemp("base")
    train(small(method="sql-d"), out=out, stop_after=10)
    return out


@pytest.mark.parametrize("case", list(CRAFTED))
def test_a_crafted_checkpoint_never_reaches_the_kernel(unfinished, tmp_path, case):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    _rewrite(out / "checkpoint.pt", CRAFTED[case])
    with pytest.raises((ValueError, FileNotFoundError)) as e:
        train(small(method="sql-d"), out=out, resume=True)
    assert "checkpoint" in str(e.value) or "resume" in str(e.value)


def test_pos_on_an_obstacle_is_refused(unfinished, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    ck = read_checkpoint(out / "checkpoint.pt")
    x, y = (int(v[0]) for v in ck.worlds[0].obstacles.nonzero())
    _rewrite(out / "checkpoint.pt", _state("pos", lambda t: t.fill_(x * SMALL["height"] + y)))
    with pytest.raises(ValueError, match="on an obstacle"):
        read_checkpoint(out / "checkpoint.pt")


def test_an_edited_checkpoint_fails_its_content_hash(unfinished, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    _rewrite(out / "checkpoint.pt", _state("q1", lambda t: t + 1), fix_digest=False)
    with pytest.raises(ValueError, match="content hash does not match"):
        train(small(method="sql-d"), out=out, resume=True)


def test_another_runs_checkpoint_is_refused(unfinished, tmp_path):
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(unfinished, a)
    train(small(method="sql-d"), out=b, stop_after=10)
    shutil.copy(b / "checkpoint.pt", a / "checkpoint.pt")
    with pytest.raises(ValueError, match="belongs to run .* not to this folder's run"):
        train(small(method="sql-d"), out=a, resume=True)


def test_a_crafted_checkpoint_via_the_cli_exits_2(unfinished, tmp_path, capsys):
    import shutil

    from swarmq_torch.cli import main

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    _rewrite(out / "checkpoint.pt", CRAFTED["pos out of range"])
    assert main(["train", "--resume", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "run state 'pos' holds values outside" in err and "Traceback" not in err


# --------------------------------------------------------------------------- other refusals
def test_threads_above_the_core_count_are_refused():
    with pytest.raises(ConfigError, match="^threads: 100000 exceeds the"):
        train(small(threads=100000, backend="torch"))


def test_a_run_too_large_for_memory_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match="^episodes: this run needs about"):
        train(small(trials=1000, episodes=2**31 - 1))


def test_targets_outside_the_roi_are_refused_for_decomposed_methods():
    w = WorldConfig(
        **{**SMALL, "agents": 2, "formation": "explicit", "targets": [[11, 11], [5, 5]]}
    )
    with pytest.raises(ConfigError, match=r"^world.targets: target \(5, 5\) lies outside the ROI"):
        train(small(method="sql-sie", world=w))
    train(small(method="sql", world=w, episodes=5))  # fine without the decomposition


def test_an_interrupt_during_a_threaded_chunk_leaves_a_whole_chunk():
    import signal

    from swarmq_torch.learn.tabular import numba_cpu
    from swarmq_torch.learn.tabular.state import new_state
    from swarmq_torch.learn.tabular.train import _map_idx, _tables_for, make_context, trial_worlds

    cfg = small(method="sql", trials=4, episodes=100000, max_steps=1000)
    tables = _tables_for(cfg, trial_worlds(cfg), "cpu")
    ctx = make_context(cfg, tables)

    def fresh():
        q1 = torch.zeros(4, tables.n_agents, tables.n_states, 4)
        return new_state(ctx, 4, q1, torch.zeros(4, 1, 1, 4), _map_idx(cfg), torch.arange(4), "cpu")

    a, b = fresh(), fresh()
    numba_cpu.run_steps(ctx, a, 1, threads=2)  # compiled or loaded before the clock
    numba_cpu.run_steps(ctx, b, 1, threads=2)

    def ctrl_c(*_):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, ctrl_c)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.05)
        with pytest.raises(KeyboardInterrupt):
            numba_cpu.run_steps(ctx, a, 400_000, threads=2)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    numba_cpu.run_steps(ctx, b, 400_000, threads=2)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k  # the interrupted chunk ran to its end


def test_a_checkpoint_from_before_the_last_arrival_metric_resumes(unfinished, tmp_path):
    """Checkpoints written before ``out_last`` and the fidelity fields existed still resume: the new
    fields take their defaults and the last arrival of the episodes already done is unknown (-1)."""
    import shutil

    from swarmq_torch.sim.metrics import read_episodes

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    new = ("q_init_noise", "q_init_dist", "eps_schedule", "metric_unfinished", "metric_failed",
           "metric_success")  # fmt: skip

    def old(raw):
        raw["state"].pop("out_last")
        for k in new:
            raw["config"].pop(k)

    _rewrite(out / "checkpoint.pt", old)
    cfg = TrainConfig.from_dict(json.loads((unfinished / "config.json").read_text()))
    res = train(cfg, out=out, resume=True)
    last = res.metrics["last_arrival"]
    assert bool((last[:, :10] == -1).all()) and bool((last[:, 10:] >= 0).all())
    with pytest.raises(ValueError, match="predates"):
        read_episodes(res.metrics, 4, cfg.max_steps, "ignored")
