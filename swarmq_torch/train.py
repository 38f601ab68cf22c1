"""``train(config) -> TrainResult``, ROI pre-training, greedy evaluation, run folders, checkpoints, resume."""

from __future__ import annotations

import csv
import io
import json
import os
import resource
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import backends
from .backends.state import Context, RunState, new_state
from .dynamics import RewardScheme, Tables, build_tables
from .io import CHECKPOINT_FORMAT, atomic_torch_save, atomic_write_text, load_checkpoint
from .methods import TrainConfig, epsilon_schedule
from .metrics import SCALARS, mean_std, per_trial
from .rng import eps_thresholds, mix32
from .world import N_ACTIONS, World, make_world

#: Config fields that may differ between a checkpoint and the run resuming it (they do not change results).
RESUME_FREE = ("backend", "device", "threads", "chunk_steps", "checkpoint_every")


def set_threads(n: int | None) -> int:
    n = 1 if n is None else n
    torch.set_num_threads(n)
    return n


# --------------------------------------------------------------------------- worlds and contexts
def trial_worlds(cfg: TrainConfig) -> list[World]:
    """One world for all trials, or one per trial (seed ``world.seed + trial``)."""
    if cfg.map_per_trial:
        return [make_world(cfg.world, seed=cfg.world.seed + i) for i in range(cfg.trials)]
    w = make_world(cfg.world)
    if w.n_agents != cfg.world.agents and cfg.world._map_rows() is None:
        raise ValueError(f"world.agents: {cfg.world.agents} but the world has {w.n_agents}")
    return [w]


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
    if eps is None:
        eps = epsilon_schedule(cfg.eps0, cfg.eps_decay, cfg.eps_min, T)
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
def roi_worlds(world: World) -> tuple[list[World], list[np.ndarray]]:
    """The ROI of ``world`` as ``K`` one-agent worlds, one per target, and their entry cells: ROI cells
    next to a free cell outside the ROI, where agents arrive from sub-task 1 (minus the target)."""
    x0, y0, w, h = world.roi
    obst = world.obstacles[x0 : x0 + w, y0 : y0 + h].copy()
    entry = []
    for lx in range(w):
        for ly in range(h):
            x, y = x0 + lx, y0 + ly
            if obst[lx, ly]:
                continue
            for dx, dy in ((0, 1), (0, -1), (-1, 0), (1, 0)):
                nx, ny = x + dx, y + dy
                if (
                    0 <= nx < world.width
                    and 0 <= ny < world.height
                    and not world.in_rect(world.roi, nx, ny)
                    and not world.obstacles[nx, ny]
                ):
                    entry.append((lx, ly))
                    break
    worlds, cells = [], []
    for tx, ty in world.targets:
        lt = (int(tx) - x0, int(ty) - y0)
        e = [c for c in entry if c != lt]
        if not e:
            raise ValueError("roi: the ROI has no entry cell besides the target")
        ws = World(
            w, h, obst, np.asarray([e[0]]), np.asarray([lt]), (0, 0, w, h), (0, 0, w, h), world.seed
        )
        worlds.append(ws)
        cells.append(np.asarray([ex * h + ey for ex, ey in e], dtype=np.int64))
    return worlds, cells


@dataclass
class RoiResult:
    qroi: torch.Tensor  # [trials, Kt, R, A]
    steps: torch.Tensor  # [trials, Kt, roi_episodes] steps per episode
    seconds: float
    agent_steps: int = 0


def pretrain_roi(cfg: TrainConfig, worlds: list[World], device="cpu") -> RoiResult:
    """Section V.B: K per-target Q-matrices learned inside the ROI (one agent, +10 on its target,
    -1 on a wall, start drawn from the ROI's entry cells each episode), epsilon decay 0.5 %.

    One pre-training per trial (worlds ``trial * Kt + j``), on the trial's map."""
    t0 = time.perf_counter()
    per_map = [roi_worlds(w) for w in worlds]
    rws = [w for ws, _ in per_map for w in ws]
    Kt = len(per_map[0][0])
    tables = build_tables(rws, roi_border="free", device=device)
    flat = [c for _, cs in per_map for c in cs]
    E = max(len(c) for c in flat)
    entry = torch.stack(
        [torch.as_tensor(np.pad(c, (0, E - len(c)), constant_values=-1)) for c in flat]
    ).to(device)
    entry_count = torch.as_tensor([len(c) for c in flat], dtype=torch.int64, device=device)
    T = cfg.roi_episodes
    eps = epsilon_schedule(cfg.eps0, cfg.roi_eps_decay, cfg.eps_min, T)
    ctx = Context(
        tables=tables,
        scheme=RewardScheme(collision=-1.0, target=10.0, roi=0.0, bonus="none"),
        n_agents=1,
        episodes=T,
        max_steps=cfg.roi_max_steps,
        seed=int(mix32((cfg.seed ^ 0x5A17) & 0xFFFFFFFF)),
        group=1,
        alpha=cfg.alpha,
        gamma=cfg.gamma,
        eps_thr=eps_thresholds(eps).to(device),
        tie_first=cfg.tie_break == "first",
        entry_cells=entry,
        entry_count=entry_count,
    )
    B = cfg.trials * Kt
    R = tables.n_states
    maps = [(i if cfg.map_per_trial else 0) * Kt + j for i in range(cfg.trials) for j in range(Kt)]
    q = torch.full((B, 1, R, N_ACTIONS), cfg.q_init, dtype=torch.float32, device=device)
    st = new_state(
        ctx, B, q, torch.zeros(B, 1, 1, N_ACTIONS, device=device), maps, torch.arange(B), device
    )
    backend = backends.resolve(cfg.backend, str(device))
    while int(st.ep.min()) < T:
        backends.advance(ctx, st, backend, 4096 if backend == "numba" else 64, cfg.threads)
    qroi = st.q1[:, 0].reshape(cfg.trials, Kt, R, N_ACTIONS)
    steps = st.out_team.reshape(cfg.trials, Kt, T)
    return RoiResult(
        qroi=qroi,
        steps=steps,
        seconds=time.perf_counter() - t0,
        agent_steps=int(st.out_agent_steps.sum()),
    )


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

    def summary(self) -> dict:
        cfg = self.config
        n, ws = cfg.trials, cfg.window_start()
        m = self.metrics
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
            "team_steps_after": mean_std(per_trial(m["team_steps"], n, ws)),
            "gap_after": mean_std(per_trial(m["gap"], n, ws)),
            "first_step_after": mean_std(per_trial(m["first_step"], n, ws)),
            "success_after": mean_std(per_trial(m["success"], n, ws)),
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
            out["optimality_gap"] = mean_std((gts - lb) / lb.clamp(min=1))
        return out


def _tables_for(cfg: TrainConfig, worlds, device):
    return build_tables(
        worlds,
        roi_border=cfg.resolved_roi_border(),
        agent_blocking=cfg.agent_blocking,
        device=device,
    )


def _map_idx(cfg: TrainConfig) -> list[int]:
    W = cfg.worlds_per_trial
    return [(b // W) if cfg.map_per_trial else 0 for b in range(cfg.batch)]


def _lower_bounds(cfg: TrainConfig, worlds: list[World]) -> list[int]:
    lbs = [w.lower_bound() for w in worlds]
    return [lbs[i if cfg.map_per_trial else 0] for i in range(cfg.trials)]


def greedy_setup(result: TrainResult, episodes: int, seed: int, worlds=None):
    """A CPU context and fresh run state that replay the trained tables greedily (epsilon 0, no
    learning, no sharing) for ``episodes`` episodes; returns ``(ctx, state, worlds)``."""
    cfg = result.config
    worlds = worlds or trial_worlds(cfg)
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
    result: TrainResult, episodes: int | None = None, seed: int | None = None, worlds=None
) -> dict:
    """Greedy evaluation (epsilon 0, no learning, no sharing) of the trained tables; returns the metric
    tensors ``[B, episodes]``. Ties are still split at random (from an evaluation seed)."""
    cfg = result.config
    episodes = cfg.eval_episodes if episodes is None else episodes
    seed = int(mix32((cfg.seed ^ 0xE7A1) & 0xFFFFFFFF)) if seed is None else seed
    ctx, st, _ = greedy_setup(result, episodes, seed, worlds)
    backend = backends.resolve(cfg.backend, "cpu")
    while int(st.ep.min()) < episodes:
        backends.advance(ctx, st, backend, 1024 if backend == "numba" else 64, cfg.threads)
    from .metrics import episode_metrics

    td = episode_metrics(st, 0, episodes)
    return {k: td[k] for k in SCALARS}


def _check_resume(cfg: TrainConfig, saved: dict) -> None:
    now = cfg.to_dict()
    for k, v in saved.items():
        if k in RESUME_FREE:
            continue
        if now.get(k) != v:
            raise ValueError(
                f"resume: config field {k!r} differs from the checkpoint ({v!r} there, {now.get(k)!r} now)"
            )


def train(
    cfg: TrainConfig,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
    qf=None,
) -> TrainResult:
    """Train ``cfg``; with ``out`` write checkpoints there (atomically, every ``checkpoint_every``
    episodes) and resume from ``out/checkpoint.pt`` when ``resume``. ``stop_after`` stops (with a
    checkpoint) once every world has done that many episodes: the test hook for interrupted runs.
    Ctrl-C writes a checkpoint and re-raises ``KeyboardInterrupt``."""
    t_start = time.perf_counter()
    if cfg.device != "cpu" and not torch.cuda.is_available():
        raise ValueError(f"device: {cfg.device!r} requested but CUDA is not available")
    device = cfg.device
    backend = backends.resolve(cfg.backend, device, tabular=qf is None)
    threads = (
        cfg.threads if cfg.threads is not None else (1 if backend == "torch" else os.cpu_count())
    )
    set_threads(1 if backend == "numba" else threads)
    worlds = trial_worlds(cfg)
    tables = _tables_for(cfg, worlds, device)
    K, S, B = tables.n_agents, tables.n_states, cfg.batch
    ckpt_path = Path(out) / "checkpoint.pt" if out is not None else None
    ctx = make_context(cfg, tables)
    timings = {"roi_seconds": 0.0}
    roi = None
    if resume:
        if ckpt_path is None or not ckpt_path.is_file():
            raise FileNotFoundError(f"resume: no checkpoint at {ckpt_path}")
        ck = load_checkpoint(ckpt_path)
        _check_resume(cfg, ck["config"])
        st = RunState.from_state_dict(ck["state"]).to(device)
        roi_steps = ck.get("roi_steps")
        timings = dict(json.loads(ck["timings"]))
    else:
        roi_steps = None
        if cfg.spec.decompose:
            roi = pretrain_roi(cfg, worlds, device)
            qroi = roi.qroi.repeat_interleave(cfg.worlds_per_trial, dim=0)
            roi_steps = roi.steps
            timings["roi_seconds"] = roi.seconds
        else:
            qroi = torch.zeros(B, 1, 1, N_ACTIONS, device=device)
        q1 = torch.full((B, K, S, N_ACTIONS), cfg.q_init, dtype=torch.float32, device=device)
        st = new_state(ctx, B, q1, qroi, _map_idx(cfg), torch.arange(B), device)

    def save_ckpt():
        if ckpt_path is None:
            return
        atomic_torch_save(
            ckpt_path,
            {
                "format": CHECKPOINT_FORMAT,
                "config": cfg.to_dict(),
                "state": {k: v.cpu() for k, v in st.state_dict().items()},
                "roi_steps": roi_steps,
                "timings": json.dumps(timings),
            },
        )

    from .collector import EpisodeCollector

    eps = epsilon_schedule(cfg.eps0, cfg.eps_decay, cfg.eps_min, cfg.episodes)
    col = EpisodeCollector(
        ctx, st, backend, episodes_per_batch=min(100, cfg.checkpoint_every, cfg.episodes),
        chunk_steps=cfg.chunk_steps if backend == "numba" else 1, qf=qf, threads=threads, eps=eps,
    )  # fmt: skip
    bar = _progress(progress, cfg.episodes, int(st.ep.min()), f"{cfg.method} x{cfg.trials}")
    t_train = time.perf_counter()
    steps_before = col.agent_steps()
    first_chunk = None
    interrupted = False
    old_handler = signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    except ValueError:  # not in the main thread
        old_handler = None
    try:
        last_ckpt = int(st.ep.min())
        for td in col:
            if first_chunk is None:
                first_chunk = time.perf_counter() - t_train
            hi = int(td["episode"].max()) + 1 if td.numel() else int(st.ep.min())
            if bar is not None:
                bar.update(hi - bar.n)
                bar.set_postfix(team_steps=f"{td['team_steps'].float().mean():.0f}")
            # Progress every 100 episodes; a checkpoint each time a checkpoint_every boundary is crossed.
            if hi // cfg.checkpoint_every > last_ckpt // cfg.checkpoint_every:
                save_ckpt()
                last_ckpt = hi
            if stop_after is not None and hi >= stop_after and hi < cfg.episodes:
                interrupted = True
                break
    except KeyboardInterrupt:
        timings["train_seconds"] = timings.get("train_seconds", 0.0) + time.perf_counter() - t_train
        save_ckpt()
        raise
    finally:
        if bar is not None:
            bar.close()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    timings["train_seconds"] = timings.get("train_seconds", 0.0) + time.perf_counter() - t_train
    timings["first_chunk_seconds"] = first_chunk
    timings["agent_steps_this_call"] = col.agent_steps() - steps_before
    if interrupted:
        save_ckpt()
    metrics = _metrics_from_state(st)
    res = TrainResult(
        config=cfg,
        metrics=metrics,
        q1=st.q1.cpu(),
        qroi=st.qroi.cpu() if cfg.spec.decompose else None,
        roi_steps=roi_steps,
        lower_bound=_lower_bounds(cfg, worlds),
        timings=timings,
        agent_steps=col.agent_steps(),
    )
    if not interrupted and qf is None:
        t_eval = time.perf_counter()
        res.evaluation = evaluate(res, worlds=worlds)
        timings["eval_seconds"] = time.perf_counter() - t_eval
    timings["total_seconds"] = (
        timings.get("roi_seconds", 0.0)
        + timings["train_seconds"]
        + timings.get("eval_seconds", 0.0)
    )
    timings["wall_seconds_this_call"] = time.perf_counter() - t_start
    timings["backend"] = backend
    timings["threads"] = threads
    if ckpt_path is not None:
        save_ckpt()
    return res


def _metrics_from_state(st: RunState) -> dict:
    from .metrics import episode_metrics

    T = st.out_team.shape[1]
    done = int(st.ep.min())
    td = episode_metrics(st, 0, max(done, 0) if done < T else T)
    return {k: td[k] for k in (*SCALARS, "return")}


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


# --------------------------------------------------------------------------- run folders
def save_run(res: TrainResult, out) -> dict:
    """Write ``config.json``, ``episodes.csv``, ``summary.json`` (and ``roi_steps.csv``) into ``out``;
    returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res.config.save(out / "config.json")
    m = res.metrics
    B, T = m["team_steps"].shape
    W = res.config.worlds_per_trial
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        [
            "trial",
            "world",
            "episode",
            "team_steps",
            "first_step",
            "gap",
            "success",
            "on_targets",
            "collisions",
            "agent_steps",
            "mean_return",
        ]
    )
    cols = [m[k].tolist() for k in SCALARS]
    mr = m["return"].double().mean(-1).tolist()
    for b in range(B):
        for e in range(T):
            w.writerow([b // W, b % W, e, *(int(c[b][e]) for c in cols), f"{mr[b][e]:.4f}"])
    atomic_write_text(out / "episodes.csv", buf.getvalue())
    summ = res.summary()
    atomic_write_text(out / "summary.json", json.dumps(summ, indent=2))
    if res.roi_steps is not None:
        rs = res.roi_steps
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["trial", "target", "episode", "steps"])
        for i in range(rs.shape[0]):
            for j in range(rs.shape[1]):
                for e in range(rs.shape[2]):
                    w.writerow([i, j, e, int(rs[i, j, e])])
        atomic_write_text(out / "roi_steps.csv", buf.getvalue())
    return summ


def load_run(out) -> TrainResult:
    """Rebuild a :class:`TrainResult` from a run folder (its checkpoint and config)."""
    out = Path(out)
    ck = load_checkpoint(out / "checkpoint.pt")
    cfg = TrainConfig.from_dict(ck["config"])
    st = RunState.from_state_dict(ck["state"])
    worlds = trial_worlds(cfg)
    res = TrainResult(
        config=cfg,
        metrics=_metrics_from_state(st),
        q1=st.q1,
        qroi=st.qroi if cfg.spec.decompose else None,
        roi_steps=ck.get("roi_steps"),
        lower_bound=_lower_bounds(cfg, worlds),
        timings=json.loads(ck["timings"]),
        agent_steps=int(st.out_agent_steps.sum()) + int(st.ep_agent_steps.sum()),
    )
    return res
