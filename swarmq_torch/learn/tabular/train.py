"""``train(config) -> TrainResult``, ROI pre-training, greedy evaluation, run folders, checkpoints, resume."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import time
import uuid

import torch

from swarmq_torch.config import ConfigError
from swarmq_torch.config import err as _err
from swarmq_torch.io import atomic_write_text
from swarmq_torch.learn.tabular import backends
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.roi import pretrain_roi
from swarmq_torch.learn.tabular.state import Context, RunState, new_state
from swarmq_torch.learn.tabular.warmup import BackendSwitch
from swarmq_torch.rng import eps_thresholds, mix32
from swarmq_torch.runs.folder import (
    RunFolder,
    RunInterrupted,
    TrainResult,
    check_resume,
    load_run,
    lower_bounds,
    make_checkpoint,
    metrics_from_state,
    resize_episodes,
    save_run,
    worlds_hash,
    write_outputs,
)
from swarmq_torch.sim.dynamics import Tables, build_tables
from swarmq_torch.sim.metrics import SCALARS
from swarmq_torch.sim.world import N_ACTIONS, World, make_world

#: Keys the greedy evaluation's random stream apart from training's (same run seed).
EVAL_SEED_SALT = 0xE7A1
LOGGERS = ("csv", "tensorboard", "wandb")

#: Steps per backend call in the greedy evaluation: no effect on results.
EVAL_CHUNK = {"numba": 1024, "torch": 64}
#: Episodes per world between two looks at a run (progress, logging, checkpoints): no effect on results.
PROGRESS_EVERY = 100


def set_threads(n: int | None) -> int:
    n = 1 if n is None else n
    torch.set_num_threads(n)
    return n


# --------------------------------------------------------------------------- worlds and contexts
def trial_worlds(cfg: TrainConfig) -> list[World]:
    """One world for all trials, or one per trial (seed ``world.seed + trial``); errors name the
    ``world.`` field. Decomposed methods need every target inside the ROI."""
    try:
        if cfg.map_per_trial:
            ws = [make_world(cfg.world, seed=cfg.world.seed + i) for i in range(cfg.trials)]
        else:
            ws = [make_world(cfg.world)]
    except ConfigError as e:
        raise e.within("world") from None
    if cfg.spec.decompose:
        for w in ws:
            for x, y in w.targets:
                if not w.in_rect(w.roi, x, y):
                    raise _err(
                        "world.targets",
                        f"target ({x}, {y}) lies outside the ROI {w.roi}; {cfg.method} decomposes "
                        "the task at the ROI and needs every target inside it",
                    )
    return ws


def resolve_threads(requested: int | None, backend: str) -> int:
    """Threads for ``backend``: at most the machine's cores (default 1 for torch, all for numba)."""
    cores = os.cpu_count() or 1
    if requested is not None and requested > cores:
        raise _err("threads", f"{requested} exceeds the {cores} cores of this machine")
    if requested is not None:
        return requested
    return 1 if backend == "torch" else cores


def check_memory(cfg: TrainConfig, worlds: list[World]) -> None:
    """Refuse, naming the field, a run whose tensors cannot fit in this machine's memory (a huge
    ``episodes`` or ``trials`` would otherwise fail deep inside an allocation)."""
    w = worlds[0]
    K, S, R, B = w.n_agents, w.n_states, w.n_roi_states, cfg.batch
    per_episode = 5 * 8 + 1 + 4 * K  # the out_* tensors of one world and episode
    parts = {
        "episodes": B * cfg.episodes * per_episode,
        "trials": B * K * (S + (R if cfg.spec.decompose else 0)) * N_ACTIONS * 4 + B * S,
        "roi_episodes": (cfg.trials * K * cfg.roi_episodes * per_episode)
        if cfg.spec.decompose
        else 0,
    }
    # A checkpoint and the greedy evaluation copy the state once more.
    need = 2 * sum(parts.values())
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > have:
        name = max(parts, key=parts.get)
        raise _err(
            name,
            f"this run needs about {need / 2**30:.1f} GiB of memory ({cfg.trials} trials x "
            f"{cfg.episodes} episodes, {K} agents on {S} cells) but this machine has "
            f"{have / 2**30:.1f} GiB",
        )


def make_context(
    cfg: TrainConfig,
    tables: Tables,
    *,
    learn: bool = True,
    episodes: int | None = None,
    seed: int | None = None,
    eps=None,
) -> Context:
    spec = cfg.spec
    T = cfg.episodes if episodes is None else episodes
    per_step = eps is None and cfg.eps_schedule == "step"
    if eps is None:
        eps = cfg.epsilon_per_step() if per_step else cfg.epsilon(T)
    return Context(
        tables=tables,
        scheme=cfg.reward_scheme(),
        n_agents=tables.n_agents,
        episodes=T,
        max_steps=cfg.max_steps,
        seed=cfg.seed if seed is None else seed,
        group=cfg.worlds_per_trial,
        alpha=cfg.alpha,
        gamma=cfg.gamma,
        eps_thr=eps_thresholds(eps).to(tables.next_state.device),
        eps_per_step=per_step,
        tie_first=cfg.tie_break == "first",
        decompose=spec.decompose,
        share_within=spec.share_within,
        share_across=spec.share_across,
        sae_average=cfg.sae_strategy == "average",
        share_period=cfg.share_period,
        roi_explore=cfg.roi_explore,
        roi_learn=cfg.roi_learn,
        reselect_every=cfg.reselect == "every_step",
        roi_reserve=cfg.roi_assign == "reserve",
        learn=learn,
    )


# --------------------------------------------------------------------------- ROI pre-training


def fresh_state(cfg: TrainConfig, ctx: Context, qroi: torch.Tensor, device) -> RunState:
    """The run state before the first episode: initial tables, every world at its start."""
    B, K, S = cfg.batch, ctx.tables.n_agents, ctx.tables.n_states
    q1 = cfg.initial_q((B, K, S, N_ACTIONS), cfg.seed).to(device)
    st = new_state(ctx, B, q1, qroi, _map_idx(cfg), torch.arange(B), device)
    if cfg.q_init_noise:
        # Noisy entries differ across agents before anyone updates them: the kernel's first share
        # must reduce every cell, as the reference's full Eq. 6 does.
        st.dirty.fill_(True)
    return st


def _tables_for(cfg: TrainConfig, worlds, device):
    return build_tables(
        worlds,
        roi_border=cfg.resolved_roi_border(),
        agent_blocking=cfg.agent_blocking,
        device=device,
    )


def _map_idx(cfg: TrainConfig) -> list[int]:
    return cfg.map_indices()


def greedy_setup(result: TrainResult, episodes: int, seed: int, worlds=None):
    """A CPU context and fresh run state that replay the trained tables greedily (epsilon 0, no
    learning, no sharing) for ``episodes`` episodes; returns ``(ctx, state, worlds)``."""
    cfg = result.config
    worlds = worlds or result.worlds or trial_worlds(cfg)
    tables = _tables_for(cfg, worlds, "cpu")
    ctx = make_context(
        cfg,
        tables,
        learn=False,
        episodes=episodes,
        seed=seed,
        eps=torch.zeros(episodes, dtype=torch.float64),
    )
    qroi = result.qroi if result.qroi is not None else torch.zeros(cfg.batch, 1, 1, N_ACTIONS)
    st = new_state(
        ctx,
        cfg.batch,
        result.q1.clone(),
        qroi.clone(),
        _map_idx(cfg),
        torch.arange(cfg.batch),
        "cpu",
    )
    return ctx, st, worlds


def evaluate(
    result: TrainResult,
    episodes: int | None = None,
    seed: int | None = None,
    worlds=None,
    backend: str | None = None,
) -> dict:
    """Greedy evaluation (epsilon 0, no learning, no sharing) of the trained tables; returns the metric
    tensors ``[B, episodes]``. Ties are still split at random (from an evaluation seed)."""
    cfg = result.config
    episodes = cfg.eval_episodes if episodes is None else episodes
    seed = int(mix32((cfg.seed ^ EVAL_SEED_SALT) & 0xFFFFFFFF)) if seed is None else seed
    ctx, st, _ = greedy_setup(result, episodes, seed, worlds)
    backend = backend or backends.resolve(cfg.backend, "cpu")
    while int(st.ep.min()) < episodes:
        backends.advance(ctx, st, backend, EVAL_CHUNK[backend], cfg.threads)
    from swarmq_torch.sim.metrics import episode_scalars

    d = episode_scalars(st, 0, episodes)
    return {k: d[k] for k in SCALARS}


def train(
    cfg: TrainConfig,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
    qf=None,
    force: bool = False,
    logger: str | None = None,
) -> TrainResult:
    """Train ``cfg``. With ``out`` the run folder is locked, claimed and filled (``config.json``,
    ``run.json``, ``checkpoint.pt`` every ``checkpoint_every`` episodes, and at the end
    ``episodes.csv``, ``summary.json``, ``learning_curve.png``): a non-empty folder is refused unless
    ``resume`` (continue its run, under an unchanged config but for ``runs.RESUME_FREE``) or ``force``
    (start over). ``stop_after`` stops (with a checkpoint) once every world has done that many
    episodes: the test hook for interrupted runs. Ctrl-C or SIGTERM writes a checkpoint and raises
    :class:`~swarmq_torch.runs.folder.RunInterrupted` (a ``KeyboardInterrupt``). ``logger`` (``csv``,
    ``tensorboard`` or ``wandb``, offline) logs every trial's episodes through TorchRL's loggers under
    ``out/logs``."""
    if resume and out is None:
        raise _err("resume", "needs the run folder (out) to resume from")
    if logger is not None and logger not in LOGGERS:
        raise _err("logger", f"got {logger!r}, allowed values are {', '.join(map(repr, LOGGERS))}")
    if logger is not None and out is None:
        raise _err("logger", "needs a run folder (out) to write its logs in")
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise _err("device", f"{cfg.device!r} requested but CUDA is not available")
    t0 = time.perf_counter()
    backend = backends.resolve(cfg.backend, cfg.device, tabular=qf is None)
    threads = resolve_threads(cfg.threads, backend)
    worlds = trial_worlds(cfg)
    check_memory(cfg, worlds)
    t_worlds = time.perf_counter() - t0
    folder = RunFolder(out) if out is not None else None
    with folder or contextlib.nullcontext(), _sigterm_as_interrupt():
        run = _Run(cfg, worlds, backend, threads, folder, qf)
        run.parts["worlds"] = t_worlds
        run.logger_kind = logger
        return run.execute(resume, force, progress, stop_after)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM behaves like Ctrl-C (a checkpoint, then ``RunInterrupted``) for the whole run, ROI
    pre-training included."""

    def handler(*_):
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


class _Run:
    """One call of :func:`train`: the state, its checkpoints and the loop."""

    def __init__(self, cfg, worlds, backend, threads, folder: RunFolder | None, qf):
        self.cfg, self.worlds, self.backend, self.threads = cfg, worlds, backend, threads
        self.folder, self.qf = folder, qf
        self.t_start = time.perf_counter()
        set_threads(1 if backend == "numba" else threads)
        self.tables = _tables_for(cfg, worlds, cfg.device)
        self.ctx = make_context(cfg, self.tables)
        self.timings: dict = {"roi_seconds": 0.0}
        self.st: RunState | None = None
        self.roi_steps = None
        self.run_id = uuid.uuid4().hex
        self.saved_episode: int | None = None
        self.logger_kind: str | None = None
        # On a cold numba cache, start on the torch reference and move to the kernel once compiled.
        self.switch = BackendSwitch(backend, auto=cfg.backend == "auto" and qf is None)
        #: Seconds per part of this call outside the learning itself (docs/benchmarks.md).
        self.parts: dict = {"tables": time.perf_counter() - self.t_start, "checkpoints": 0.0}

    def save(self) -> None:
        if self.folder is None or self.st is None:
            return
        t0 = time.perf_counter()
        ck = make_checkpoint(
            self.cfg, self.st, self.worlds, self.run_id, self.roi_steps, self.timings
        )
        self.folder.save_checkpoint(ck)
        self.saved_episode = int(self.st.ep.min())
        self.folder.write_info(self.run_id, "running", self.cfg, episodes_done=self.saved_episode)
        self.parts["checkpoints"] += time.perf_counter() - t0

    def start(self, resume: bool, force: bool) -> None:
        cfg, device = self.cfg, self.cfg.device
        if resume:
            ck = self.folder.checkpoint()
            check_resume(cfg, ck.config, int(ck.state.ep.max()))
            if worlds_hash(self.worlds) != worlds_hash(ck.worlds):
                raise _err(
                    "world",
                    "the maps this config builds differ from the ones the run was trained on "
                    "(was the obstacle_map file edited?)",
                )
            st = ck.state
            if cfg.episodes != ck.config.episodes:
                st = resize_episodes(st, cfg.episodes)
            self.st, self.roi_steps, self.run_id = st.to(device), ck.roi_steps, ck.run_id
            self.timings = dict(ck.timings)
            self.folder.write_info(self.run_id, "running", cfg)
            cfg.save(self.folder.path / "config.json")
            self.saved_episode = int(self.st.ep.min())
            return
        if self.folder is not None:
            self.run_id = self.folder.start(cfg, force)
        B = cfg.batch
        if cfg.spec.decompose:
            roi = pretrain_roi(cfg, self.worlds, device, self.switch)
            qroi = roi.qroi.repeat_interleave(cfg.worlds_per_trial, dim=0)
            self.roi_steps = roi.steps
            self.timings["roi_seconds"] = roi.seconds
        else:
            qroi = torch.zeros(B, 1, 1, N_ACTIONS, device=device)
        self.st = fresh_state(cfg, self.ctx, qroi, device)
        self.save()  # from here on a killed run can resume

    def execute(self, resume, force, progress, stop_after) -> TrainResult:
        cfg = self.cfg
        t_train = None
        try:
            self.start(resume, force)
            from swarmq_torch.learn.tabular.collector import EpisodeCollector

            st = self.st
            eps = cfg.epsilon()
            col = EpisodeCollector(
                self.ctx, st, self.backend, episodes_per_batch=min(PROGRESS_EVERY, cfg.checkpoint_every, cfg.episodes),
                chunk_steps=cfg.chunk_steps if self.backend == "numba" else 1, qf=self.qf,
                threads=self.threads, eps=eps, switch=self.switch if self.backend == "numba" else None,
            )  # fmt: skip
            bar = _progress(progress, cfg.episodes, int(st.ep.min()), f"{cfg.method} x{cfg.trials}")
            t_train = time.perf_counter()
            steps_before = col.agent_steps()
            interrupted, first_chunk = self._loop(col, bar, stop_after, t_train)
        except KeyboardInterrupt:
            if t_train is not None:
                self._add_train_time(t_train)
                self.save()
            raise RunInterrupted(
                self.folder.path / "checkpoint.pt" if self.saved_episode is not None else None,
                self.saved_episode,
            ) from None
        self._add_train_time(t_train)
        self.timings["first_chunk_seconds"] = first_chunk
        self.timings["agent_steps_this_call"] = col.agent_steps() - steps_before
        if interrupted:
            self.save()
        return self._finish(col, interrupted)

    def _loop(self, col, bar, stop_after, t_train):
        cfg, st = self.cfg, self.st
        first_chunk = None
        log = _EpisodeLogger(self.logger_kind, self.folder, cfg) if self.logger_kind else None
        last_ckpt = int(st.ep.min())
        try:
            for lo, hi, _ in col.batches():
                if first_chunk is None:
                    first_chunk = time.perf_counter() - t_train
                if log is not None:
                    log.episodes(st, lo, hi, col.eps)
                if bar is not None:
                    bar.update(hi - bar.n)
                    team = st.out_team[:, lo:hi].float().mean() if hi > lo else float("nan")
                    bar.set_postfix(team_steps=f"{team:.0f}")
                # Progress every PROGRESS_EVERY episodes; a checkpoint each time a checkpoint_every boundary
                # is crossed.
                if hi // cfg.checkpoint_every > last_ckpt // cfg.checkpoint_every:
                    self.save()
                    last_ckpt = hi
                if stop_after is not None and hi >= stop_after and hi < cfg.episodes:
                    return True, first_chunk
        finally:
            if bar is not None:
                bar.close()
        return False, first_chunk

    def _add_train_time(self, t_train: float) -> None:
        self.timings["train_seconds"] = (
            self.timings.get("train_seconds", 0.0) + time.perf_counter() - t_train
        )

    def _finish(self, col, interrupted: bool) -> TrainResult:
        cfg, st, timings = self.cfg, self.st, self.timings
        t0 = time.perf_counter()
        bounds = lower_bounds(cfg, self.worlds)
        self.parts["bound"] = time.perf_counter() - t0
        res = TrainResult(
            config=cfg,
            metrics=metrics_from_state(st),
            q1=st.q1.cpu(),
            qroi=st.qroi.cpu() if cfg.spec.decompose else None,
            roi_steps=self.roi_steps,
            lower_bound=bounds,
            timings=timings,
            agent_steps=col.agent_steps(),
            worlds=self.worlds,
            run_id=self.run_id,
        )
        if not interrupted and self.qf is None:
            t_eval = time.perf_counter()
            res.evaluation = evaluate(res, worlds=self.worlds, backend=self.switch.poll())
            timings["eval_seconds"] = time.perf_counter() - t_eval
        timings["total_seconds"] = (
            timings.get("roi_seconds", 0.0)
            + timings["train_seconds"]
            + timings.get("eval_seconds", 0.0)
        )
        timings["wall_seconds_this_call"] = time.perf_counter() - self.t_start
        timings["backend"] = self.backend
        timings["threads"] = self.threads
        if self.switch.started_on != self.switch.target:
            # Started on torch while the kernel compiled in the background (a cold numba cache).
            timings["background_compile"] = {
                "switched_at_episode": self.switch.switched_at_episode,
                "finished_on": self.switch.current,
            }
        timings["parts"] = self.parts
        timings["first_step_epoch"] = backends.first_advance_epoch
        if self.folder is not None:
            self.save()
            if not interrupted:
                t0 = time.perf_counter()
                write_outputs(res, self.folder.path)
                self.folder.write_info(self.run_id, "finished", cfg)
                self.parts["outputs"] = time.perf_counter() - t0
                # summary.json again, now with the time its outputs took (a small file).
                atomic_write_text(
                    self.folder.path / "summary.json", json.dumps(res.summary(), indent=2)
                )
        return res


class _EpisodeLogger:
    """Every trial's episodes through a TorchRL logger (``out/logs/<method>``): team steps, success,
    first-to-last gap and epsilon per episode, tagged ``trial_<i>/<metric>`` (SAE worlds of a trial
    averaged)."""

    def __init__(self, kind: str, folder, cfg: TrainConfig):
        from torchrl.record.loggers import get_logger

        kw = {"offline": True} if kind == "wandb" else {}
        if kind == "wandb":
            kw["save_dir"] = str(folder.path / "logs")
        try:
            self.logger = get_logger(
                kind, logger_name=str(folder.path / "logs"), experiment_name=cfg.method, **kw
            )
        except ImportError as e:
            raise _err("logger", f"{kind!r} needs a package that is not installed ({e})") from None
        self.trials, self.W = cfg.trials, cfg.worlds_per_trial

    def episodes(self, st, lo: int, hi: int, eps) -> None:
        from swarmq_torch.sim.metrics import episode_scalars

        d = episode_scalars(st, lo, hi, eps)
        per = {
            k: d[k].double().reshape(self.trials, self.W, -1).mean(1)
            for k in ("team_steps", "success", "gap", "epsilon")
        }
        for i in range(self.trials):
            for k, v in per.items():
                for e, x in zip(range(lo, hi), v[i].tolist()):
                    self.logger.log_scalar(f"trial_{i}/{k}", x, step=e)


def _progress(on: bool, total: int, initial: int, desc: str):
    if not on:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc=desc, unit="ep", mininterval=1.0)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


__all__ = [
    "TrainResult",
    "evaluate",
    "load_run",
    "pretrain_roi",
    "save_run",
    "train",
    "trial_worlds",
]
