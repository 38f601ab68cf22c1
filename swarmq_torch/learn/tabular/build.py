"""Building a tabular run from its config: the worlds, the transition tables, the constants and the
run state. Training, evaluation, the fused kernel's warm-up, the benchmark and the scripts all build
through :func:`build_run` (one home)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from swarmq_torch.config import ConfigError
from swarmq_torch.config import err as _err
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.state import Context, RunState, new_state
from swarmq_torch.rng import eps_thresholds
from swarmq_torch.sim.dynamics import Tables, build_tables
from swarmq_torch.sim.world import N_ACTIONS, World


def trial_worlds(cfg: TrainConfig) -> list[World]:
    """One world for all trials, or one per trial (seed ``world.seed + trial``); errors name the
    ``task.world.`` field. Decomposed methods need every target inside the ROI."""
    w = cfg.task.world
    try:
        seeds = [w.seed + i for i in range(cfg.trials)] if cfg.map_per_trial else [w.seed]
        ws = [cfg.task.make_world(seed=s) for s in seeds]
    except ConfigError as e:
        raise e.within("task") from None
    if cfg.spec.decompose:
        for w in ws:
            for x, y in w.targets:
                if not w.in_rect(w.roi, x, y):
                    raise _err(
                        "task.world.targets",
                        f"target ({x}, {y}) lies outside the ROI {w.roi}; {cfg.method} decomposes "
                        "the task at the ROI and needs every target inside it",
                    )
    return ws


def tables_for(cfg: TrainConfig, worlds: list[World], device) -> Tables:
    """The transition tables of ``worlds`` under the task's ROI border and blocking."""
    return build_tables(
        worlds,
        roi_border=cfg.resolved_roi_border(),
        agent_blocking=cfg.task.agent_blocking,
        device=device,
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
    """The constants of a run: ``episodes``, ``seed`` and the epsilon schedule ``eps`` (``[T]`` by
    episode) default to the config's."""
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
        max_steps=cfg.task.max_steps,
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


def no_roi_tables(B: int, device) -> torch.Tensor:
    """``[B, 1, 1, A]``: the ROI tables of a method without them."""
    return torch.zeros(B, 1, 1, N_ACTIONS, device=device)


def fresh_state(cfg: TrainConfig, ctx: Context, qroi: torch.Tensor, device, q1=None) -> RunState:
    """The run state before the first episode: the initial tables (or ``q1``), every world at its
    start."""
    B, K, S = cfg.batch, ctx.tables.n_agents, ctx.tables.n_states
    if q1 is None:
        q1 = cfg.initial_q((B, K, S, N_ACTIONS), cfg.seed).to(device)
    st = new_state(ctx, B, q1, qroi, cfg.map_indices(), torch.arange(B), device)
    if cfg.q_init_noise and ctx.learn:
        # Noisy entries differ across agents before anyone updates them: the kernel's first share
        # must reduce every cell, as the reference's full Eq. 6 does.
        st.dirty.fill_(True)
    return st


@dataclass
class TabularRun:
    """A run built from its config: worlds, tables, constants and state."""

    cfg: TrainConfig
    worlds: list[World]
    tables: Tables
    ctx: Context
    st: RunState


def build_run(
    cfg: TrainConfig,
    *,
    device=None,
    worlds: list[World] | None = None,
    q1: torch.Tensor | None = None,
    qroi: torch.Tensor | None = None,
    learn: bool = True,
    episodes: int | None = None,
    seed: int | None = None,
    eps=None,
) -> TabularRun:
    """Everything a run of ``cfg`` needs, from its config (``worlds``, ``q1`` and ``qroi`` replace the
    ones it would build or start from; the rest as in :func:`make_context`)."""
    device = cfg.device if device is None else device
    worlds = worlds or trial_worlds(cfg)
    tables = tables_for(cfg, worlds, device)
    ctx = make_context(cfg, tables, learn=learn, episodes=episodes, seed=seed, eps=eps)
    if qroi is None:
        qroi = no_roi_tables(cfg.batch, device)
    q1 = None if q1 is None else q1.to(device).clone()  # the caller keeps its tables
    st = fresh_state(cfg, ctx, qroi.to(device).clone(), device, q1)
    return TabularRun(cfg, worlds, tables, ctx, st)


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


def env_for(cfg: TrainConfig, batch_size: int | None = None, **kw):
    """The ``FormationEnv`` of a tabular config: its task as the method runs it, on the trials'
    worlds (one per trial with ``map_per_trial``); ``batch_size`` defaults to the trials."""
    from swarmq_torch.envs.formation import FormationEnv

    B = cfg.trials if batch_size is None else batch_size
    return FormationEnv.from_config(cfg.env_task(), B, worlds=trial_worlds(cfg),
                                    device=cfg.device, **kw)  # fmt: skip
