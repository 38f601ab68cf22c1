"""The tabular run state that every backend advances in place, and the constants it runs under.

The run state holds the fields of the episode layer (:class:`~swarmq_torch.sim.episode.EpisodeState`,
shared with the env) under the same names, so its bookkeeping goes through
:mod:`swarmq_torch.sim.episode`; :func:`reset_worlds` adds what the learning loop clears at a reset.

Everything a run needs to continue is in :class:`RunState` (tensors only), so a checkpoint is just its
``state_dict`` and a backend switch mid-run is legal.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from swarmq_torch.sim import episode
from swarmq_torch.sim.dynamics import RewardScheme, Tables


@dataclass
class Context:
    """Constants of a run (never changed by a step)."""

    tables: Tables
    scheme: RewardScheme
    n_agents: int
    episodes: int
    max_steps: int
    seed: int
    group: int  # W, worlds per SAE group (1 without SAE)
    alpha: float
    gamma: float
    eps_thr: torch.Tensor  # [T] int64 explore thresholds by episode, or [L] by step (eps_per_step)
    eps_per_step: bool = False  # eps_thr is indexed by the world's steps so far (capped at L - 1)
    tie_first: bool = False
    decompose: bool = False
    share_within: bool = False
    share_across: bool = False
    sae_average: bool = False
    share_period: int = 1
    roi_explore: bool = False
    roi_learn: bool = False
    reselect_every: bool = False
    roi_reserve: bool = False
    learn: bool = True
    entry_cells: torch.Tensor | None = (
        None  # [M, E] random start cells (ROI pre-training), -1 padded
    )
    entry_count: torch.Tensor | None = None  # [M] number of valid entry cells
    roi_target_reward: float = 10.0


@dataclass
class RunState:
    """Shapes: ``B`` worlds, ``K`` agents, ``S`` cells, ``A`` actions, ``R`` ROI cells, ``T`` episodes."""

    #: [B, K, S, A] float32: the SQL table, or the sub-task-1 table of the decomposed methods
    q1: torch.Tensor
    #: [B, S] bool: cells updated since the last SIE share (kept only with SIE)
    dirty: torch.Tensor
    #: [B, Kt, R, A] float32: per-target ROI tables (decomposed methods), else [B, 1, 1, A]
    qroi: torch.Tensor
    pos: torch.Tensor  # [B, K] int64 cell
    finished: torch.Tensor  # [B, K] bool, on a target
    taken: torch.Tensor  # [B, K] bool, target taken
    chosen: torch.Tensor  # [B, K] int64, Eq. 5 choice (-1 none)
    last_s: torch.Tensor  # [B, K] int64, last learning pair (for the bonus)
    last_a: torch.Tensor  # [B, K] int64 (-1: none this episode)
    last_term: torch.Tensor  # [B, K] bool, that pair ended the sub-task
    finish_step: torch.Tensor  # [B, K] int64, step of taking a target
    ret: torch.Tensor  # [B, K] float32 return this episode
    coll: torch.Tensor  # [B, K] int64 collisions this episode
    step: torch.Tensor  # [B] int64 steps done this episode
    ep: torch.Tensor  # [B] int64 episodes done
    waiting: torch.Tensor  # [B] bool, waiting for the SAE exchange
    ep_agent_steps: torch.Tensor  # [B] int64 agent moves this episode
    period_score: torch.Tensor  # [B] int64 team steps over the SAE period
    map_idx: torch.Tensor  # [B] int64
    world_id: torch.Tensor  # [B] int64, keys the random stream
    out_team: torch.Tensor  # [B, T] int64
    out_first: torch.Tensor  # [B, T] int64
    out_last: torch.Tensor  # [B, T] int64 last arrival among the agents that finished (0: none)
    out_success: torch.Tensor  # [B, T] bool
    out_on_targets: torch.Tensor  # [B, T] int64
    out_collisions: torch.Tensor  # [B, T] int64
    out_agent_steps: torch.Tensor  # [B, T] int64
    out_return: torch.Tensor  # [B, T, K] float32

    @property
    def batch(self) -> int:
        return self.pos.shape[0]

    def state_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_state_dict(cls, d: dict) -> RunState:
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in d]
        if missing:
            raise ValueError(f"checkpoint: run state lacks {missing}")
        return cls(**{n: d[n] for n in names})

    def clone(self) -> RunState:
        return RunState(**{k: v.clone() for k, v in self.state_dict().items()})

    def to(self, device) -> RunState:
        return RunState(**{k: v.to(device) for k, v in self.state_dict().items()})


def state_spec(B: int, K: int, S: int, A: int, Kt: int, R: int, T: int) -> dict:
    """``{name: (shape, dtype)}`` of every :class:`RunState` tensor (``Kt = R = 1`` without ROI
    tables): what a checkpoint's state must match before it reaches a backend."""
    i64, b8, f32 = torch.int64, torch.bool, torch.float32
    spec = {
        "q1": ((B, K, S, A), f32),
        "dirty": ((B, S), b8),
        "qroi": ((B, Kt, R, A), f32),
        "out_return": ((B, T, K), f32),
        "out_success": ((B, T), b8),
        "ret": ((B, K), f32),
    }
    for name in ("finished", "taken", "last_term"):
        spec[name] = ((B, K), b8)
    for name in ("pos", "chosen", "last_s", "last_a", "finish_step", "coll"):
        spec[name] = ((B, K), i64)
    for name in ("step", "ep", "ep_agent_steps", "period_score", "map_idx", "world_id"):
        spec[name] = ((B,), i64)
    spec["waiting"] = ((B,), b8)
    for name in (
        "out_team",
        "out_first",
        "out_last",
        "out_on_targets",
        "out_collisions",
        "out_agent_steps",
    ):
        spec[name] = ((B, T), i64)
    return spec


def new_state(
    ctx: Context, batch: int, q1: torch.Tensor, qroi: torch.Tensor, map_idx, world_id, device
) -> RunState:
    S, A = q1.shape[2], q1.shape[3]
    spec = state_spec(batch, ctx.n_agents, S, A, qroi.shape[1], qroi.shape[2], ctx.episodes)
    given = {
        "q1": q1,
        "qroi": qroi,
        "map_idx": torch.as_tensor(map_idx, dtype=torch.int64, device=device),
        "world_id": torch.as_tensor(world_id, dtype=torch.int64, device=device),
    }
    # Everything else starts at 0, but "no choice" and "no last action", which are -1.
    fill = {"chosen": -1, "last_a": -1}
    st = RunState(
        **{
            name: given[name]
            if name in given
            else torch.full(shape, fill.get(name, 0), dtype=dtype, device=device)
            for name, (shape, dtype) in spec.items()
        }
    )
    reset_worlds(ctx, st, torch.ones(batch, dtype=torch.bool, device=device))
    return st


def start_cells(ctx: Context, st: RunState, worlds: torch.Tensor) -> torch.Tensor:
    """``[B, K]`` start cells for a fresh episode (fixed starts, or a drawn entry cell)."""
    if ctx.entry_cells is None:
        return ctx.tables.starts[st.map_idx]
    from swarmq_torch import rng

    K = ctx.n_agents
    ekey = rng.episode_key(rng.world_key(ctx.seed, st.world_id), st.ep)
    ctr = ctx.max_steps * K + torch.arange(K, device=st.pos.device)
    _, v = rng.draws(ekey[:, None], ctr[None, :])
    n = ctx.entry_count[st.map_idx][:, None]
    return ctx.entry_cells[st.map_idx[:, None], rng.pick(v, n)]


def reset_worlds(ctx: Context, st: RunState, worlds: torch.Tensor) -> None:
    """Start a new episode in the masked ``[B]`` worlds (one reset path for all and for some): the
    episode layer's reset, and no choice and no last learning pair."""
    w = worlds[:, None]
    for name, val in (("chosen", -1), ("last_s", 0), ("last_a", -1), ("last_term", False)):
        t = getattr(st, name)
        t.copy_(torch.where(w, torch.full_like(t, val), t))
    episode.reset_worlds(st, worlds, start_cells(ctx, st, worlds))


def steps_so_far(st: RunState) -> torch.Tensor:
    """``[B]`` steps of each world's finished episodes (an episode lasts its team steps): where the
    step schedule of epsilon stands, with ``st.step`` added."""
    done = torch.arange(st.out_team.shape[1], device=st.ep.device)[None, :] < st.ep[:, None]
    return (st.out_team * done).sum(1)
