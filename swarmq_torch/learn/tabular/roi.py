"""ROI pre-training (Section V.B): the ROI as one-agent worlds, one per target, their entry cells, and
the per-target Q-matrices that the decomposed methods follow inside the ROI (Eq. 5)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from swarmq_torch.learn.config import Stopped
from swarmq_torch.learn.tabular import backends
from swarmq_torch.learn.tabular.config import TrainConfig, epsilon_schedule
from swarmq_torch.learn.tabular.state import Context, new_state
from swarmq_torch.rng import eps_thresholds, mix32
from swarmq_torch.sim.dynamics import RewardScheme, build_tables
from swarmq_torch.sim.world import N_ACTIONS, World

#: Keys the ROI pre-training's random stream apart from training's (same run seed).
ROI_SEED_SALT = 0x5A17


#: Steps per backend call in pre-training: no effect on results.
AUX_CHUNK = {"numba": 4096, "torch": 64}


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


def pretrain_roi(
    cfg: TrainConfig, worlds: list[World], device="cpu", switch=None, should_stop=None
) -> RoiResult:
    """Section V.B: K per-target Q-matrices learned inside the ROI (one agent, +10 on its target,
    -1 on a wall, start drawn from the ROI's entry cells each episode), epsilon decay 0.5 %.

    One pre-training per trial (worlds ``trial * Kt + j``), on the trial's map. ``should_stop`` (a
    callable) is polled between chunks; when it says so, :class:`~swarmq_torch.learn.config.Stopped`
    is raised (the pre-training is deterministic: a run that resumes pre-trains again)."""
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
        seed=int(mix32((cfg.seed ^ ROI_SEED_SALT) & 0xFFFFFFFF)),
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
    q = cfg.initial_q((B, 1, R, N_ACTIONS), ctx.seed).to(device)
    st = new_state(
        ctx, B, q, torch.zeros(B, 1, 1, N_ACTIONS, device=device), maps, torch.arange(B), device
    )
    backend = backends.resolve(cfg.backend, str(device))
    while int(st.ep.min()) < T:
        if should_stop is not None and should_stop():
            raise Stopped
        if switch is not None:
            backend = switch.poll()
        backends.advance(ctx, st, backend, AUX_CHUNK[backend], cfg.threads)
    qroi = st.q1[:, 0].reshape(cfg.trials, Kt, R, N_ACTIONS)
    steps = st.out_team.reshape(cfg.trials, Kt, T)
    return RoiResult(
        qroi=qroi,
        steps=steps,
        seconds=time.perf_counter() - t0,
        agent_steps=int(st.out_agent_steps.sum()),
    )
