"""One run lifecycle for every method: :func:`train`.

The lifecycle owns everything around the learning: it checks the config again, claims and locks the
run folder (``run.json``, ``config.json``), resumes (one check of the fields that may change, from the
method's family), turns SIGINT and SIGTERM into a stop at the next consistent point, writes and reads
the checkpoints (:mod:`~swarmq_torch.runs.checkpoint`), logs (:mod:`~swarmq_torch.runs.logging`), shows
progress with the time left, and writes the outputs (:mod:`~swarmq_torch.runs.outputs`). A family
supplies only what differs, a trainer (``learn/tabular/trainer.py``, ``learn/deep/trainer.py``):

``Trainer(cfg)``            builds the run from its config (worlds or maps, tables or networks)
``unit``, ``total``, ``done()``  what the run counts (episodes per world, or frames), its size, how far
``start(should_stop)``      the state before the first unit (ROI pre-training polls ``should_stop``)
``start_files()``           optional: files the run folder gets at the start (``maps.json``)
``iterate()``               a generator that advances the run and yields at every consistent point;
                            it yields nothing once ``done()`` reaches ``total`` (a resume from the
                            checkpoint of a run killed while its outputs were written)
``state_dict()`` / ``load_state_dict(d, saved_cfg, where)``  the checkpoint payload, and its restore
                            (checked against the config it was saved under before any use)
``log_rows(lo, hi)``        ``(tag, value, step)`` scalars of the units ``(lo, hi]``
``status()``                a few words for the progress line
``finish(evaluate_now)``    the result (``summary()``, ``tables()``, ``curve()``)

A stop (a signal, ``stop_after``) checkpoints at a point where the loop yields, so a stopped and
resumed run is the same run, bit for bit, as one that never stopped; a run stopped before its first
checkpoint starts again from the beginning under its own run id (which is the same run too).
"""

from __future__ import annotations

import contextlib
import json
import signal
import time
from pathlib import Path

from swarmq_torch.config import changed_fields, load_file
from swarmq_torch.config import err as _err
from swarmq_torch.io import atomic_write_text
from swarmq_torch.learn import registry
from swarmq_torch.learn.config import Stopped
from swarmq_torch.runs.checkpoint import make_checkpoint
from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.runs.logging import LOGGERS, Progress, RunLogger
from swarmq_torch.runs.outputs import write_outputs


class RunInterrupted(KeyboardInterrupt):
    """A signal stopped a run; ``checkpoint`` is the file to resume from (None without a folder) and
    ``done`` how far the run got in its ``unit``."""

    def __init__(self, checkpoint: Path | None, done: int | None, unit: str = "episodes"):
        super().__init__()
        self.checkpoint, self.done, self.unit = checkpoint, done, unit

    @property
    def episode(self) -> int | None:  # the name of earlier versions
        return self.done


class StopSignals:
    """SIGINT and SIGTERM ask the run to stop at its next consistent point (calling the object says
    whether one was asked for); a second signal stops at once (the last checkpoint stays intact)."""

    def __init__(self):
        self.requested: int | None = None
        self._old: dict = {}

    def __call__(self) -> bool:
        return self.requested is not None

    def _handler(self, signum, frame):
        if self.requested is not None:
            raise KeyboardInterrupt
        self.requested = signum

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not in the main thread: leave signals alone
                break
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def check_resume(family: registry.Family, cfg, saved, done: int, what: str = "resume") -> None:
    """Refuse to resume (``what``: or to branch) under a config that changes what is learned,
    naming every changed field, or that is smaller than what the run has done."""
    a, b = saved.to_dict(), cfg.to_dict()
    being = "resumed" if what == "resume" else "continued"
    changed = [f for f in changed_fields(a, b) if f.split(".")[0] not in family.resume_free]
    if changed:

        def val(d, f):
            for p in f.split("."):
                d = d.get(p) if isinstance(d, dict) else None
            return d

        parts = [f"{f} ({val(a, f)!r} in the run, {val(b, f)!r} now)" for f in changed]
        raise _err(
            what,
            f"these fields differ from the run being {being}: " + "; ".join(parts)
            + f". Only {', '.join(family.resume_free)} may change on {what}",
        )  # fmt: skip
    size = getattr(cfg, family.size_field)
    if size < done:
        raise _err(family.size_field, f"{size} is below the {done} {family.unit} the run being "
                                      f"{being} has done")  # fmt: skip


def train(cfg, out=None, resume: bool = False, force: bool = False, progress: bool = False,
          logger: str | None = None, stop_after: int | None = None, branch_from=None):  # fmt: skip
    """Train ``cfg`` (any registered method's config). With ``out`` the run folder is locked, claimed
    and filled: a non-empty folder is refused unless ``resume`` (continue its run, under a config that
    differs only in the family's resume-free fields) or ``force`` (start over). ``stop_after`` stops,
    with a checkpoint, once the run has done that many units (episodes per world, or frames): as a
    signal would. SIGINT or SIGTERM writes a checkpoint at the next consistent point and raises
    :class:`RunInterrupted`. ``logger`` (``csv``, ``tensorboard`` or ``wandb``, offline) logs through
    TorchRL's loggers under ``out/logs``. ``branch_from`` (a run folder) continues that run from its
    checkpoint into the new folder ``out``, as ``resume`` would in its own folder, and leaves it as
    it is: the branch gets its own ``run_id`` and names its parent in ``run.json``
    (``branched_from``), so one run's checkpoint can seed several continuations (longer runs, other
    resume-free fields) without copying folders by hand. Returns the family's result."""
    cfg = cfg.checked()
    family = registry.family_of(cfg)
    if resume and force:
        raise _err("resume", "resume and force: give one (continue the run, or start it over)")
    if resume and out is None:
        raise _err("resume", "needs the run folder (out) to resume from")
    if branch_from is not None:
        _check_branch(branch_from, out, resume)
    if logger is not None and logger not in LOGGERS:
        raise _err("logger", f"got {logger!r}, allowed values are {', '.join(map(repr, LOGGERS))}")
    if logger is not None and out is None:
        raise _err("logger", "needs a run folder (out) to write its logs in")
    folder = RunFolder(out) if out is not None else None
    with folder or contextlib.nullcontext(), StopSignals() as stop:
        session = _Session(cfg, family, folder, stop, logger, branch_from)
        return session.run(resume, force, progress, stop_after)


def _check_branch(branch_from, out, resume: bool) -> None:
    if resume:
        raise _err("branch_from", "resume and branch_from: give one (continue the run in its own "
                                  "folder, or into a new one)")  # fmt: skip
    if out is None:
        raise _err("branch_from", "needs a new run folder (out) to continue the run into")
    if not isinstance(branch_from, (str, Path)) or str(branch_from).strip() == "":
        raise _err("branch_from", f"expected the path of a run folder, got {branch_from!r}")
    src = Path(branch_from)
    if not src.is_dir():
        raise FileNotFoundError(f"branch_from: no run folder {src}")
    if Path(out).exists() and src.resolve() == Path(out).resolve():
        raise _err("branch_from", f"{src} is the run's own folder: resume continues it there")


def initialise(trainer, path, family, own: Path | None = None) -> dict:
    """A fresh run's warm start (``init_from``): the checkpoint of the run in ``path`` read and
    checked as ``swarmq evaluate`` reads one, then handed to ``trainer.start_from``; returns what
    ``run.json`` records of it. Errors name ``init_from``; ``own`` is the run's own folder."""
    if not Path(path).is_dir():
        raise _err("init_from", f"no run folder {path}")
    if own is not None and Path(path).resolve() == own.resolve():
        raise _err("init_from", f"{path} is the run's own folder")
    try:
        with RunFolder(path, "init_from") as src:
            ck = src.checkpoint()
    except (FileNotFoundError, ValueError) as e:
        raise _err("init_from", f"{path}: {e}") from None
    if registry.family_of(ck.config) is not family:
        raise _err("init_from", f"{path} is a {ck.config.method} run, not a {family.name} one")
    trainer.start_from(ck.payload, ck.config, ck.where)
    return {"run_id": ck.run_id, "folder": str(src.path), "method": ck.config.method}


class _Session:
    """One call of :func:`train`."""

    def __init__(self, cfg, family, folder: RunFolder | None, stop: StopSignals, logger,
                 branch_from=None):  # fmt: skip
        self.cfg, self.family, self.folder, self.stop = cfg, family, folder, stop
        self.logger_kind = logger
        self.log: RunLogger | None = None
        self.run_id: str | None = None
        self.saved_at: int | None = None
        self.branch_from = None if branch_from is None else Path(branch_from)
        self.info: dict = {}  # what run.json carries beside the progress (``branched_from``)

    def run(self, resume, force, progress, stop_after):
        t0 = time.perf_counter()
        trainer = self._begin(resume, force)
        try:
            return self._loop(trainer, t0, progress, stop_after)
        finally:
            getattr(trainer, "close", lambda: None)()

    def _loop(self, trainer, t0, progress, stop_after):
        self.trainer = trainer
        trainer.parts.setdefault("checkpoints", 0.0)
        every = getattr(self.cfg, self.family.checkpoint_field)
        bar = None
        if progress:
            bar = Progress(trainer.unit, trainer.total, trainer.done(),
                           f"{self.cfg.method}", trainer.log_seconds)  # fmt: skip
        stopped = False
        try:
            last = trainer.done()
            for _ in trainer.iterate():
                done = trainer.done()
                if bar is not None:
                    bar.update(done, trainer.status())
                if done >= trainer.total:
                    break
                if self.stop() or (stop_after is not None and done >= stop_after):
                    stopped = True
                    break
                if done // every > last // every:
                    self._save()
                    last = done
        finally:
            if bar is not None:
                bar.close()
        if self.stop():
            self._save()
            raise RunInterrupted(self._ck_path(), trainer.done(), trainer.unit)
        result = trainer.finish(evaluate_now=not stopped)
        trainer.parts["lifecycle_seconds"] = time.perf_counter() - t0
        self._save()
        if self.folder is not None and not stopped:
            t = time.perf_counter()
            write_outputs(result, self.folder.path)
            self.folder.write_info(self.run_id, "finished", self.cfg, **self._done_info())
            trainer.parts["outputs"] = time.perf_counter() - t
            _rewrite_summary(result, self.folder.path)  # now with the time its outputs took
        if hasattr(result, "run_id"):
            result.run_id = self.run_id
        return result

    # ------------------------------------------------------------------ the start
    def _begin(self, resume: bool, force: bool):
        cfg, family, folder = self.cfg, self.family, self.folder
        ck = None
        if resume:
            ck, self.run_id, _done = self._continued(folder)
            info = folder.run_info() or {}
            kept = ("branched_from", "initialised_from")
            self.info = {k: info[k] for k in kept if k in info}  # kept on resume
        elif self.branch_from is not None:
            ck, parent = self._parent()
        trainer = family.load("trainer")(cfg)
        self.trainer = trainer
        if ck is not None and not resume:  # a branch: the parent's state in a new folder
            trainer.load_state_dict(ck.payload, ck.config, ck.where)
            self.run_id = folder.start(cfg, force)
            self.info = {"branched_from": parent}
            for name, text in family.files_at_start(cfg).items():
                atomic_write_text(folder.path / name, text)
            self._save()
        elif ck is not None:
            check_start_files(folder, ck.config)
            trainer.load_state_dict(ck.payload, ck.config, ck.where)
            folder.write_info(self.run_id, "running", cfg, **self._done_info(trainer))
            cfg.save(folder.path / "config.json")
            self.saved_at = trainer.done()
        else:
            if getattr(cfg, "init_from", None) is not None:  # read before the folder is claimed
                own = None if folder is None else folder.path
                self.info = {"initialised_from": initialise(trainer, cfg.init_from, family, own)}
            if folder is not None and not resume:
                self.run_id = folder.start(cfg, force)
            elif folder is not None:  # resumed before its first checkpoint: start it again
                cfg.save(folder.path / "config.json")
            if folder is not None:
                for name, text in family.files_at_start(cfg).items():
                    atomic_write_text(folder.path / name, text)
            self._start(trainer)
        if self.logger_kind is not None:
            self.log = RunLogger(self.logger_kind, folder, cfg.method, self.run_id)
            self._flush_logs(trainer)
        return trainer

    def _continued(self, folder: RunFolder, what: str = "resume"):
        """``(checkpoint or None, run_id, units done)`` of the run in ``folder``, refused (naming
        ``what``) unless this session's config may continue it (the same family, only resume-free
        fields changed)."""
        ck, run_id, saved = resume_point(folder)
        family = self.family
        if registry.family_of(saved) is not family:
            raise _err("method", f"the run in {folder.path} is a {saved.method} run, a "
                                 f"{registry.family_of(saved).name} method; got {self.cfg.method}")  # fmt: skip
        done = _saved_done(ck, saved, family)
        check_resume(family, self.cfg, saved, done, what)
        return ck, run_id, done

    def _parent(self):
        """``(checkpoint, parent)`` of the run ``branch_from`` holds, checked as a resume is (its
        folder locked while it is read, so no run writes it meanwhile)."""
        with RunFolder(self.branch_from, "branch_from") as src:
            ck, run_id, done = self._continued(src, "branch_from")
            if ck is None:
                raise _err("branch_from", f"{src.path} has no checkpoint to continue from "
                                          f"({src.describe()})")  # fmt: skip
            check_start_files(src, ck.config)
        return ck, {"run_id": run_id, "folder": str(src.path), f"{self.family.unit}_done": done}

    def _start(self, trainer) -> None:
        self.trainer = trainer
        try:
            trainer.start(self.stop)
        except Stopped:
            raise RunInterrupted(None, 0, trainer.unit) from None
        self._save()  # from here on a killed run resumes from its first unit

    # ------------------------------------------------------------------ checkpoints and logs
    def _done_info(self, trainer=None) -> dict:
        t = trainer or self.trainer
        return {**self.info, f"{t.unit}_done": t.done()}

    def _ck_path(self) -> Path | None:
        return None if self.folder is None else self.folder.path / "checkpoint.pt"

    def _save(self) -> None:
        t = self.trainer
        if self.folder is None:
            return
        t0 = time.perf_counter()
        self.folder.save_checkpoint(make_checkpoint(self.run_id, self.cfg, t.state_dict()))
        self.saved_at = t.done()
        self.folder.write_info(self.run_id, "running", self.cfg, **self._done_info())
        t.parts["checkpoints"] = t.parts.get("checkpoints", 0.0) + time.perf_counter() - t0
        self._flush_logs(t)

    def _flush_logs(self, trainer) -> None:
        """Log the units the checkpoint on disk covers and that are not logged yet."""
        if self.log is None or self.saved_at is None:
            return
        lo = self.log.upto()
        if self.saved_at > lo:
            self.log.log(trainer.log_rows(lo, self.saved_at), self.saved_at)


def check_start_files(folder: RunFolder, cfg) -> None:
    """The files a run got at its start (``maps.json``) must still be what its config gives."""
    family = registry.family_of(cfg)
    for name, text in family.files_at_start(cfg).items():
        p = folder.path / name
        try:
            ok = family.same_start_file(name, p.read_text(), text)
        except (OSError, UnicodeDecodeError):
            ok = False
        if not ok:
            raise ValueError(f"run: {p} is missing or differs from what the run's config gives "
                             "(edited?); the run cannot be read back")  # fmt: skip


def _rewrite_summary(result, out: Path) -> None:
    atomic_write_text(out / "summary.json", json.dumps(result.summary(), indent=2))


def resume_point(folder: RunFolder):
    """``(checkpoint or None, run_id, saved config)`` of the run in ``folder``: its checkpoint, or,
    for a run stopped before its first one, its ``run.json`` and ``config.json``."""
    if not folder.path.is_dir():
        raise FileNotFoundError(f"resume: no run folder {folder.path}")
    if (folder.path / "checkpoint.pt").is_file():
        ck = folder.checkpoint()
        return ck, ck.run_id, ck.config
    info = folder.run_info()
    if info is None or info.get("status") != "running":
        raise _err("resume", f"{folder.path} holds no run to resume ({folder.describe()})")
    try:
        saved = registry.saved_config_from_dict(load_file(folder.path / "config.json", "config"))
    except (ValueError, TypeError) as e:
        raise _err("resume", f"{folder.path}/config.json is not a valid config ({e})") from None
    return None, info["run_id"], saved


def _saved_done(ck, saved, family) -> int:
    """How far the checkpointed run got (0 before its first checkpoint)."""
    if ck is None:
        return 0
    return int(family.load("trainer").saved_done(ck.payload, ck.where))


__all__ = ["RunInterrupted", "StopSignals", "check_resume", "train"]
