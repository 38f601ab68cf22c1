"""Run folders, checkpoints and resume: nothing can crash, mix or silently lose a run."""

import json
import os

import pytest
import torch

from conftest import SMALL
from swarmq_torch.config import ConfigError
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.runs.checkpoint import TABULAR_V2, _digest_v2, digest, read_checkpoint
from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.runs.lifecycle import RunInterrupted, train
from swarmq_torch.runs.results import load_run, save_run


def small(task=None, **kw):
    """A small tabular run; ``task`` overrides the task's fields."""
    base = dict(
        trials=2,
        episodes=40,
        roi_episodes=30,
        checkpoint_every=10,
        chunk_steps=120,  # small kernel calls, so that stop_after stops early (no effect on results)
        task={"max_steps": 60, "world": dict(SMALL), **(task or {})},
    )
    base.update(kw)
    return TrainConfig.from_dict(base)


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


def test_interrupted_before_the_first_checkpoint_starts_again_on_resume(tmp_path, monkeypatch):
    """A run stopped during ROI pre-training has no checkpoint: --resume starts it again under its
    own run id (the pre-training is deterministic, so it is the same run)."""
    from swarmq_torch.learn.tabular import roi

    real = roi.pretrain_roi

    def stop_at_once(cfg, worlds, device, switch, should_stop):
        return real(cfg, worlds, device, switch, lambda: True)

    monkeypatch.setattr("swarmq_torch.learn.tabular.trainer.pretrain_roi", stop_at_once)
    with pytest.raises(RunInterrupted) as e:
        train(small(method="sql-d"), out=tmp_path)
    assert e.value.checkpoint is None and not (tmp_path / "checkpoint.pt").exists()
    run_id = json.loads((tmp_path / "run.json").read_text())["run_id"]
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="stopped before its first checkpoint"):
        train(small(method="sql-d"), out=tmp_path)
    res = train(small(method="sql-d"), out=tmp_path, resume=True)
    assert json.loads((tmp_path / "run.json").read_text())["run_id"] == run_id
    same(res, train(small(method="sql-d")))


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
            small({"world": {**SMALL, "agents": 2}}, alpha=0.5, seed=7),
            out=tmp_path,
            resume=True,
        )
    msg = str(e.value)
    assert msg.startswith("resume: ") and all(
        f in msg for f in ("alpha", "seed", "task.world.agents")
    )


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
    wc = {"obstacle_map": str(m), "roi": [4, 4, 2, 2], "base": [0, 0, 3, 1]}
    cfg = small({"world": wc, "max_steps": 30}, method="sql")
    train(cfg, out=tmp_path / "run", stop_after=10)
    m.write_text("\n".join(["#...T."] + rows[1:]))
    with pytest.raises(ConfigError, match="^task.world: the maps this config builds differ"):
        train(cfg, out=tmp_path / "run", resume=True)
    m.unlink()
    monkeypatch.chdir("/")
    back = load_run(tmp_path / "run")
    assert not back.worlds[0].obstacles[0, 5] and back.worlds[0].obstacles[2, 3]


# --------------------------------------------------------------------------- crafted checkpoints
def _rewrite(path, edit, fix_digest=True):
    """Edit a checkpoint's payload and config (``edit`` sees both in one dict), and, unless told
    otherwise, give it a content hash that matches: what only a deliberate forgery would do."""
    raw = torch.load(path, weights_only=True)
    view = {**raw["payload"], "config": raw["config"]}
    edit(view)
    raw["config"] = view.pop("config")
    raw["payload"] = view
    if fix_digest:
        raw["digest"] = digest({k: v for k, v in raw.items() if k != "digest"})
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
    from swarmq_torch.learn.tabular.trainer import validated_payload

    ck = read_checkpoint(out / "checkpoint.pt")
    worlds, _ = validated_payload(ck.payload, ck.config, ck.where)
    x, y = (int(v[0]) for v in worlds[0].obstacles.nonzero())
    _rewrite(out / "checkpoint.pt", _state("pos", lambda t: t.fill_(x * SMALL["height"] + y)))
    with pytest.raises(ValueError, match="on an obstacle"):
        train(small(method="sql-d"), out=out, resume=True)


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
    w = {**SMALL, "agents": 2, "formation": "explicit", "targets": [[11, 11], [5, 5]]}
    with pytest.raises(
        ConfigError, match=r"^task.world.targets: target \(5, 5\) lies outside the ROI"
    ):
        train(small({"world": w}, method="sql-sie"))
    train(small({"world": w}, method="sql", episodes=5))  # fine without the decomposition


def test_an_interrupt_during_a_threaded_chunk_leaves_a_whole_chunk():
    import signal

    from swarmq_torch.learn.tabular import numba_cpu
    from swarmq_torch.learn.tabular.build import make_context, tables_for, trial_worlds
    from swarmq_torch.learn.tabular.state import new_state

    cfg = small({"max_steps": 1000}, method="sql", trials=4, episodes=100000)
    tables = tables_for(cfg, trial_worlds(cfg), "cpu")
    ctx = make_context(cfg, tables)

    def fresh():
        q1 = torch.zeros(4, tables.n_agents, tables.n_states, 4)
        return new_state(
            ctx, 4, q1, torch.zeros(4, 1, 1, 4), cfg.map_indices(), torch.arange(4), "cpu"
        )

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
        read_episodes(res.metrics, 4, cfg.task.max_steps, "ignored")


def test_a_run_folder_of_the_previous_version_resumes(unfinished, tmp_path):
    """A folder written by 0.1 (a flat config, checkpoint format v2) resumes under this version,
    bit for bit as if it had never stopped."""
    import shutil

    out = tmp_path / "run"
    shutil.copytree(unfinished, out)
    raw = torch.load(out / "checkpoint.pt", weights_only=True)
    cfg = raw["config"]
    task = cfg.pop("task")
    rewards = dict(task["rewards"] or {})
    flat = {**cfg, "world": task["world"], "max_steps": task["max_steps"],
            "bonus": rewards.pop("bonus", None), "rewards": rewards or None,
            "roi_border": task["roi_border"], "agent_blocking": task["agent_blocking"],
            "obs": task["obs"], "view_radius": task["view_radius"]}  # fmt: skip
    old = {"format": TABULAR_V2, "run_id": raw["run_id"], "config": flat, **raw["payload"]}
    old["digest"] = _digest_v2(old)
    torch.save(old, out / "checkpoint.pt")
    (out / "config.json").write_text(json.dumps(flat))
    res = train(small(method="sql-d"), out=out, resume=True)
    same(res, train(small(method="sql-d")))
