"""Checks of a tabular run state read from a checkpoint: every tensor's name, shape, dtype and range
against the config and worlds it was saved with, before any of it reaches a kernel."""

from __future__ import annotations

import torch

from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.state import RunState, state_spec
from swarmq_torch.sim.world import N_ACTIONS, World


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
    T, L, B = cfg.episodes, cfg.task.max_steps, cfg.batch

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
