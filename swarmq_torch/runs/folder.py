"""Run results, run folders, checkpoints and resume.

A run folder holds one run. Its rules (the CLI and the Python API follow the same ones):

* a folder that holds anything is refused unless the run resumes (``resume``) or starts over
  (``force``, which removes the files of the earlier run and leaves any other file alone);
* a run holds an exclusive lock (``.lock``, ``flock``) while it writes, so two runs can never mix;
* ``run.json`` names the run (a random ``run_id``) and is written, with ``config.json``, when the run
  starts; every checkpoint carries the same ``run_id``, so a checkpoint copied from another run is
  refused;
* a checkpoint is validated before any of it reaches a kernel: its content hash, its config, the
  worlds it was trained on (hashed and compared with the ones the config builds now), and every tensor's
  shape, dtype and range.
"""

from __future__ import annotations

import csv
import errno
import hashlib
import io
import json
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from swarmq_torch.config import changed_fields
from swarmq_torch.config import err as _err
from swarmq_torch.io import CHECKPOINT_FORMAT, atomic_torch_save, atomic_write_text, load_checkpoint
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.state import RunState, state_spec
from swarmq_torch.sim.metrics import SCALARS, mean_std, optimality_gap, per_trial, read_episodes
from swarmq_torch.sim.world import N_ACTIONS, World

RUN_FORMAT = "swarmq-run-v1"

#: The files a run writes; ``force`` removes exactly these (and leftover temporaries).
RUN_FILES = (
    "run.json",
    "config.json",
    "checkpoint.pt",
    "episodes.csv",
    "summary.json",
    "roi_steps.csv",
    "learning_curve.png",
    "maps.json",
)
LOCK_FILE = ".lock"

#: Config fields that may change when a run resumes: they do not change what is learned (``episodes``
#: extends or shortens a run; the episodes already done must fit in it).
RESUME_FREE = (
    "episodes",
    "backend",
    "device",
    "threads",
    "chunk_steps",
    "checkpoint_every",
    "eval_episodes",
    "floor_episode",
    "metric_unfinished",
    "metric_failed",
    "metric_success",
)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a run; ``checkpoint`` is the file to resume from (None if none was
    written) and ``episode`` the episodes every world had finished in it."""

    def __init__(self, checkpoint: Path | None, episode: int | None):
        super().__init__()
        self.checkpoint, self.episode = checkpoint, episode


# --------------------------------------------------------------------------- results
@dataclass
class TrainResult:
    """Metrics are ``[trials * W, episodes]`` tensors (W = SAE worlds per trial, else 1)."""

    config: TrainConfig
    metrics: dict
    q1: torch.Tensor
    qroi: torch.Tensor | None
    roi_steps: torch.Tensor | None
    lower_bound: list
    timings: dict
    agent_steps: int
    evaluation: dict = field(default_factory=dict)
    worlds: list = field(default_factory=list)
    run_id: str | None = None

    def read(self) -> dict:
        """Team steps, gap and success ``[B, T]`` under the config's reading of Table II/III
        (``metrics.read_episodes``; excluded episodes are NaN)."""
        cfg = self.config
        return read_episodes(
            self.metrics, int(self.q1.shape[1]), cfg.max_steps, cfg.metric_unfinished,
            cfg.metric_failed, cfg.metric_success,
        )  # fmt: skip

    def summary(self) -> dict:
        cfg = self.config
        n, ws = cfg.trials, cfg.window_start()
        m = self.metrics
        r = self.read()
        out = {
            "method": cfg.method,
            "agents": int(self.q1.shape[1]),
            "trials": n,
            "episodes": cfg.episodes,
            "window_start": ws,
            "floor_reached_episode": cfg.floor_reached_episode(),
            "wall_seconds": self.timings.get("total_seconds"),
            "agent_steps": self.agent_steps,
            "agent_steps_per_second": self.agent_steps
            / max(self.timings.get("train_seconds", 0.0), 1e-9),
            "metric_reading": {
                "unfinished": cfg.metric_unfinished,
                "failed": cfg.metric_failed,
                "success": cfg.metric_success,
            },
            "team_steps_after": mean_std(per_trial(r["team_steps"], n, ws)),
            "gap_after": mean_std(per_trial(r["gap"], n, ws)),
            "first_step_after": mean_std(per_trial(m["first_step"], n, ws)),
            "success_after": mean_std(per_trial(r["success"], n, ws)),
            "collisions_after": mean_std(per_trial(m["collisions"], n, ws)),
            "lower_bound": mean_std(torch.tensor(self.lower_bound, dtype=torch.float64)),
            "timings": self.timings,
        }
        if self.evaluation:
            ev = self.evaluation
            out["greedy_team_steps"] = mean_std(per_trial(ev["team_steps"], n, 0))
            out["greedy_success"] = mean_std(per_trial(ev["success"], n, 0))
            lb = torch.tensor(self.lower_bound, dtype=torch.float64)
            gts = per_trial(ev["team_steps"], n, 0)
            out["optimality_gap"] = mean_std(optimality_gap(gts, lb))
        return out


def metrics_from_state(st: RunState) -> dict:
    """The finished episodes' metrics ``[B, done]`` of a run state."""
    from swarmq_torch.sim.metrics import episode_scalars

    T = st.out_team.shape[1]
    done = int(st.ep.min())
    d = episode_scalars(st, 0, max(done, 0) if done < T else T)
    return {k: d[k] for k in (*SCALARS, "return")}


def lower_bounds(cfg: TrainConfig, worlds: list[World]) -> list[int]:
    """The lower bound of each trial's map."""
    lbs = [w.lower_bound() for w in worlds]
    return [lbs[i if cfg.map_per_trial else 0] for i in range(cfg.trials)]


# --------------------------------------------------------------------------- hashes
def worlds_json(worlds: list[World]) -> str:
    return json.dumps([w.to_dict() for w in worlds], sort_keys=True)


def worlds_hash(worlds: list[World]) -> str:
    """Content hash of the maps, starts and targets of a run."""
    return hashlib.sha256(worlds_json(worlds).encode()).hexdigest()


def _digest(ck: dict) -> str:
    """Content hash of a checkpoint (every entry but the digest itself)."""
    h = hashlib.sha256()
    for key in sorted(ck):
        if key == "digest":
            continue
        v = ck[key]
        h.update(key.encode())
        if key == "state":
            for name in sorted(v):
                t = v[name]
                h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
                h.update(t.contiguous().numpy().tobytes())
        elif isinstance(v, torch.Tensor):
            h.update(f"{v.dtype}:{tuple(v.shape)}".encode())
            h.update(v.contiguous().numpy().tobytes())
        else:
            h.update(json.dumps(v, sort_keys=True).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- checkpoints
def make_checkpoint(
    cfg: TrainConfig, st: RunState, worlds, run_id: str, roi_steps, timings: dict
) -> dict:
    ck = {
        "format": CHECKPOINT_FORMAT,
        "run_id": run_id,
        "config": cfg.to_dict(),
        # Saved at once, so CPU tensors need no copy.
        "state": {k: v.detach().cpu() for k, v in st.state_dict().items()},
        "roi_steps": None if roi_steps is None else roi_steps.detach().cpu(),
        "timings": json.dumps(timings),
        "worlds": worlds_json(worlds),
        "world_hash": worlds_hash(worlds),
    }
    ck["digest"] = _digest(ck)
    return ck


@dataclass
class Checkpoint:
    """A validated checkpoint: everything in it has been checked against its own config."""

    path: Path
    run_id: str
    config: TrainConfig
    state: RunState
    worlds: list[World]
    roi_steps: torch.Tensor | None
    timings: dict


def read_checkpoint(path) -> Checkpoint:
    """Load and validate a checkpoint on its own terms (format, hash, config, worlds, every tensor).
    Raises ``ValueError`` naming the checkpoint and what is wrong; nothing in the file is executed."""
    path = Path(path)
    raw = load_checkpoint(path, CHECKPOINT_FORMAT)
    where = f"checkpoint {path}"
    kinds = {
        "run_id": str,
        "config": dict,
        "state": dict,
        "timings": str,
        "worlds": str,
        "world_hash": str,
        "digest": str,
    }
    for key, kind in kinds.items():
        if not isinstance(raw.get(key), kind):
            raise ValueError(f"{where}: entry {key!r} is missing or not a {kind.__name__}")
    if not all(isinstance(v, torch.Tensor) for v in raw["state"].values()):
        raise ValueError(f"{where}: the run state holds something that is not a tensor")
    rs = raw.get("roi_steps")
    if rs is not None and not isinstance(rs, torch.Tensor):
        raise ValueError(f"{where}: entry 'roi_steps' is not a tensor")
    if _digest(raw) != raw["digest"]:
        raise ValueError(
            f"{where}: its content hash does not match (the file is corrupt or was edited)"
        )
    try:
        cfg = TrainConfig.from_dict(raw["config"])
        worlds = [World.from_dict(d) for d in json.loads(raw["worlds"])]
        timings = json.loads(raw["timings"])
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{where}: invalid content ({e})") from None
    if not isinstance(timings, dict):
        raise ValueError(f"{where}: its timings are not a table")
    if not worlds or worlds_hash(worlds) != raw["world_hash"]:
        raise ValueError(f"{where}: its worlds do not match their content hash")
    state = dict(raw["state"])
    if "out_last" not in state and isinstance(state.get("out_team"), torch.Tensor):
        # Saved before the last_arrival metric: unknown (-1) for the episodes already done.
        state["out_last"] = torch.full_like(state["out_team"], -1)
    st = validate_state(state, cfg, worlds, where)
    validate_roi_steps(rs, cfg, worlds[0].n_agents, where)
    return Checkpoint(path, raw["run_id"], cfg, st, worlds, rs, timings)


def validate_state(d: dict, cfg: TrainConfig, worlds: list[World], where: str) -> RunState:
    """Check every tensor of a saved run state against ``cfg`` and ``worlds``: names, shapes, dtypes,
    and every index and counter against its range, so no value can send a kernel out of bounds."""
    w0 = worlds[0]
    K, S = w0.n_agents, w0.n_states
    n_maps = cfg.trials if cfg.map_per_trial else 1
    if len(worlds) != n_maps or any(
        (w.width, w.height, w.n_agents, w.roi[2:]) != (w0.width, w0.height, K, w0.roi[2:])
        for w in worlds
    ):
        raise ValueError(f"{where}: its worlds do not match its config")
    R = w0.n_roi_states if cfg.spec.decompose else 1
    Kt = K if cfg.spec.decompose else 1
    spec = state_spec(cfg.batch, K, S, N_ACTIONS, Kt, R, cfg.episodes)
    if set(d) != set(spec):
        raise ValueError(f"{where}: run state entries {sorted(set(d) ^ set(spec))} are wrong")
    for name, (shape, dtype) in spec.items():
        t = d[name]
        if tuple(t.shape) != shape or t.dtype != dtype:
            raise ValueError(
                f"{where}: run state {name!r} is {t.dtype} {tuple(t.shape)}, expected {dtype} {shape}"
            )
    st = RunState.from_state_dict({k: v.contiguous() for k, v in d.items()})
    T, L, B = cfg.episodes, cfg.max_steps, cfg.batch

    def rng(name, lo, hi):
        t = d[name]
        if t.numel() and (int(t.min()) < lo or int(t.max()) > hi):
            raise ValueError(
                f"{where}: run state {name!r} holds values outside [{lo}, {hi}] "
                f"({int(t.min())} .. {int(t.max())})"
            )

    for name in ("q1", "qroi", "ret", "out_return"):
        if not torch.isfinite(d[name]).all():
            raise ValueError(f"{where}: run state {name!r} holds inf or NaN")
    rng("pos", 0, S - 1)
    rng("last_s", 0, S - 1)
    rng("last_a", -1, N_ACTIONS - 1)
    rng("chosen", -1, Kt - 1)
    rng("finish_step", 0, L)
    rng("coll", 0, L)
    rng("step", 0, L - 1)
    rng("ep", 0, T)
    rng("ep_agent_steps", 0, L * K)
    rng("period_score", 0, L * T)
    for name in ("out_team", "out_first"):
        rng(name, 0, L)
    rng("out_last", -1, L)
    rng("out_on_targets", 0, K)
    rng("out_collisions", 0, L * K)
    rng("out_agent_steps", 0, L * K)
    want_map = torch.as_tensor(cfg.map_indices())
    if not torch.equal(d["map_idx"], want_map) or not torch.equal(d["world_id"], torch.arange(B)):
        raise ValueError(f"{where}: run state 'map_idx' or 'world_id' does not match its config")
    free = torch.stack([torch.as_tensor(~w.obstacles.reshape(-1)) for w in worlds])
    if not free[d["map_idx"][:, None], d["pos"]].all():
        raise ValueError(f"{where}: run state 'pos' puts an agent on an obstacle")
    return st


def validate_roi_steps(rs, cfg: TrainConfig, K: int, where: str) -> None:
    if not cfg.spec.decompose:
        if rs is not None:
            raise ValueError(f"{where}: 'roi_steps' given for a method without ROI tables")
        return
    want = (cfg.trials, K, cfg.roi_episodes)
    if rs is None or tuple(rs.shape) != want or rs.dtype != torch.int64:
        raise ValueError(f"{where}: 'roi_steps' must be int64 {want}")
    if rs.numel() and (int(rs.min()) < 0 or int(rs.max()) > cfg.roi_max_steps):
        raise ValueError(f"{where}: 'roi_steps' holds values outside [0, {cfg.roi_max_steps}]")


def learning_changes(saved: dict, now: dict) -> list[str]:
    """Dotted names of the fields that differ between two config dicts and change what is learned
    (every field but ``RESUME_FREE``)."""
    return [f for f in changed_fields(saved, now) if f.split(".")[0] not in RESUME_FREE]


def check_resume(cfg: TrainConfig, saved: TrainConfig, done: int) -> None:
    """Refuse to resume under a config that changes what is learned, naming every changed field."""
    changed = learning_changes(saved.to_dict(), cfg.to_dict())
    if changed:
        a, b = saved.to_dict(), cfg.to_dict()

        def val(d, f):
            for p in f.split("."):
                d = d.get(p) if isinstance(d, dict) else None
            return d

        parts = [f"{f} ({val(a, f)!r} in the run, {val(b, f)!r} now)" for f in changed]
        raise _err(
            "resume",
            "these fields differ from the run being resumed: "
            + "; ".join(parts)
            + f". Only {', '.join(RESUME_FREE)} may change on resume",
        )
    if cfg.episodes < done:
        raise _err(
            "episodes",
            f"{cfg.episodes} is below the {done} episodes the run being resumed has done",
        )


def resize_episodes(st: RunState, T: int) -> RunState:
    """The same state with room for ``T`` episodes (extending a run, or trimming unused room)."""
    d = st.state_dict()
    for name in [n for n in d if n.startswith("out_")]:
        t = d[name]
        if t.shape[1] >= T:
            d[name] = t[:, :T].clone()
        else:
            pad = torch.zeros((t.shape[0], T - t.shape[1], *t.shape[2:]), dtype=t.dtype)
            d[name] = torch.cat([t, pad.to(t.device)], dim=1)
    return RunState(**d)


# --------------------------------------------------------------------------- run folders
class RunFolder:
    """A run folder, locked for the lifetime of this object (use it as a context manager)."""

    def __init__(self, path):
        self.path = Path(path)
        self._fd: int | None = None

    # ----------------------------------------------------------------- lock
    def __enter__(self) -> RunFolder:
        self.lock()
        return self

    def __exit__(self, *exc) -> None:
        self.unlock()

    def lock(self) -> None:
        import fcntl

        p = self.path
        if p.exists() and not p.is_dir():
            raise _err("out", f"{p} is a file, not a folder")
        try:
            p.mkdir(parents=True, exist_ok=True)
            fd = os.open(p / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except (FileExistsError, NotADirectoryError):
            raise _err(
                "out", f"cannot create the folder {p}: a part of its path is a file"
            ) from None
        except PermissionError:
            raise _err("out", f"cannot write to {p} (permission denied)") from None
        except OSError as e:
            raise _err("out", f"cannot use {p} as a run folder ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                holder = (p / LOCK_FILE).read_text().strip() or "?"
                raise _err(
                    "out", f"{p} is in use by another swarmq run (pid {holder}); wait for it to end"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        self.remove_temporaries()

    def unlock(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    # ----------------------------------------------------------------- contents
    def remove_temporaries(self) -> None:
        """Temporaries of killed atomic writes (``.NAME.*.tmp``): safe to remove under the lock."""
        for f in self.path.glob(".*.tmp"):
            f.unlink(missing_ok=True)

    def entries(self) -> list[str]:
        return sorted(e.name for e in self.path.iterdir() if e.name != LOCK_FILE)

    def run_info(self) -> dict | None:
        p = self.path / "run.json"
        if not p.is_file():
            return None
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            return None
        return d if isinstance(d, dict) and d.get("format") == RUN_FORMAT else None

    def describe(self) -> str:
        info = self.run_info()
        ck = self.path / "checkpoint.pt"
        if info is None:
            return f"it holds {', '.join(self.entries()[:5])}"
        if info.get("status") == "finished":
            return "it holds a finished run"
        if ck.is_file():
            return "it holds an unfinished run (continue it with --resume)"
        return "it holds a run that was interrupted before its first checkpoint"

    def start(self, cfg: TrainConfig, force: bool) -> str:
        """Claim the folder for a new run: refuse a non-empty folder unless ``force``, which removes the
        earlier run's files. Writes ``run.json`` and ``config.json``; returns the new ``run_id``."""
        if self.entries():
            if not force:
                raise _err(
                    "out",
                    f"{self.path} is not empty: {self.describe()}. Use --resume to continue it, "
                    "--force (force=True) to start over, or another folder",
                )
            for name in RUN_FILES:
                (self.path / name).unlink(missing_ok=True)
        run_id = uuid.uuid4().hex
        self.write_info(run_id, "running", cfg)
        cfg.save(self.path / "config.json")
        return run_id

    def write_info(self, run_id: str, status: str, cfg: TrainConfig, **extra) -> None:
        info = {
            "format": RUN_FORMAT,
            "run_id": run_id,
            "status": status,
            "method": cfg.method,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            **extra,
        }
        atomic_write_text(self.path / "run.json", json.dumps(info, indent=2))

    def checkpoint(self) -> Checkpoint:
        """The folder's checkpoint, validated, and checked to belong to the folder's run."""
        ck_path = self.path / "checkpoint.pt"
        if not ck_path.is_file():
            extra = (
                " (the run was interrupted before its first checkpoint; start over with --force)"
                if self.run_info()
                else ""
            )
            raise FileNotFoundError(f"resume: no checkpoint in {self.path}{extra}")
        ck = read_checkpoint(ck_path)
        info = self.run_info()
        if info is None:
            raise ValueError(f"resume: {self.path} has no valid run.json naming its run")
        if info["run_id"] != ck.run_id:
            raise ValueError(
                f"checkpoint {ck_path}: it belongs to run {ck.run_id[:8]}, not to this folder's "
                f"run {str(info['run_id'])[:8]} (copied from another folder?)"
            )
        return ck

    def save_checkpoint(self, ck: dict) -> Path:
        path = self.path / "checkpoint.pt"
        atomic_torch_save(path, ck)
        return path


# --------------------------------------------------------------------------- outputs
def write_outputs(res: TrainResult, out) -> dict:
    """``episodes.csv``, ``summary.json``, ``roi_steps.csv`` (decomposed methods) and
    ``learning_curve.png`` (with matplotlib); stale outputs of the run are replaced. Returns the
    summary."""
    out = Path(out)
    _write_episodes(res, out / "episodes.csv")
    summ = res.summary()
    atomic_write_text(out / "summary.json", json.dumps(summ, indent=2))
    if res.roi_steps is not None:
        _write_roi_steps(res.roi_steps, out / "roi_steps.csv")
    else:
        (out / "roi_steps.csv").unlink(missing_ok=True)
    try:
        from swarmq_torch.envs.render import learning_curve
    except ImportError:
        return summ
    cfg = res.config
    curves = res.metrics["team_steps"].reshape(cfg.trials, -1, res.metrics["team_steps"].shape[1])
    learning_curve(
        out / "learning_curve.png",
        {cfg.method: curves.double().mean(1)},
        title=f"{cfg.method}, K={res.q1.shape[1]}, {cfg.trials} trials (mean, min-max band)",
        window_start=cfg.window_start(),
    )
    return summ


def _write_episodes(res: TrainResult, path: Path) -> None:
    m = res.metrics
    B, T = m["team_steps"].shape
    W = res.config.worlds_per_trial
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial", "world", "episode", *SCALARS, "mean_return"])
    cols = [m[k].tolist() for k in SCALARS]
    mr = m["return"].double().mean(-1).tolist()
    for b in range(B):
        for e in range(T):
            w.writerow([b // W, b % W, e, *(int(c[b][e]) for c in cols), f"{mr[b][e]:.4f}"])
    atomic_write_text(path, buf.getvalue())


def _write_roi_steps(rs: torch.Tensor, path: Path) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial", "target", "episode", "steps"])
    arr = rs.numpy()
    for i, j, e in np.ndindex(*arr.shape):
        w.writerow([i, j, e, int(arr[i, j, e])])
    atomic_write_text(path, buf.getvalue())


def save_run(res: TrainResult, out, force: bool = False) -> dict:
    """Write a result's run folder (config, episodes, summary, curve). The folder must be empty, hold
    this same run (``res.run_id``), or ``force`` must be given; returns the summary."""
    with RunFolder(out) as folder:
        info = folder.run_info()
        if info is None or res.run_id is None or info.get("run_id") != res.run_id:
            res.run_id = folder.start(res.config, force)
        else:
            res.config.save(folder.path / "config.json")
        summ = write_outputs(res, folder.path)
        folder.write_info(res.run_id, "finished", res.config)
    return summ


def load_run(out) -> TrainResult:
    """Rebuild a :class:`TrainResult` from a run folder's checkpoint (validated). The worlds come from
    the checkpoint, so the map files are not read again."""
    folder = RunFolder(out)
    if not folder.path.is_dir():
        raise FileNotFoundError(f"run: no such folder {folder.path}")
    ck = folder.checkpoint()
    cfg, st = ck.config, ck.state
    return TrainResult(
        config=cfg,
        metrics=metrics_from_state(st),
        q1=st.q1,
        qroi=st.qroi if cfg.spec.decompose else None,
        roi_steps=ck.roi_steps,
        lower_bound=lower_bounds(cfg, ck.worlds),
        timings=ck.timings,
        agent_steps=int(st.out_agent_steps.sum()) + int(st.ep_agent_steps.sum()),
        worlds=ck.worlds,
        run_id=ck.run_id,
    )


__all__ = [
    "RESUME_FREE",
    "RunFolder",
    "RunInterrupted",
    "TrainResult",
    "check_resume",
    "load_run",
    "read_checkpoint",
    "save_run",
    "write_outputs",
]
