"""The episode layer: what happens around a step, for the env and the tabular loop alike.

:func:`~swarmq_torch.sim.dynamics.step` is the pure move; this module books its outcome into the
episode's counters (:func:`close_step`), gives the team bonus of an ending episode
(:func:`episode_bonus`) and starts new episodes in some or all worlds (:func:`reset_worlds`, one
reset path for both). The functions read and write the fields of :class:`EpisodeState` by name, so
the tabular run state (which holds the same fields and its tables besides) goes through them as well.

Shapes: ``B`` worlds, ``K`` agents.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from swarmq_torch.sim import dynamics
from swarmq_torch.sim.dynamics import RewardScheme

#: ``(field, value at reset)`` of the ``[B, K]`` fields a new episode clears.
AGENT_RESET = (("finished", False), ("taken", False), ("finish_step", 0), ("ret", 0.0), ("coll", 0))
#: The ``[B]`` counters a new episode clears.
WORLD_RESET = ("step", "ep_agent_steps")


@dataclass
class EpisodeState:
    """The state of ``B`` worlds in their current episode (tensors only)."""

    pos: torch.Tensor  # [B, K] int64 cell s = x * M2 + y
    finished: torch.Tensor  # [B, K] bool, on a target
    taken: torch.Tensor  # [B, K] bool, target taken
    finish_step: torch.Tensor  # [B, K] int64, step of taking a target
    ret: torch.Tensor  # [B, K] float32 return this episode
    coll: torch.Tensor  # [B, K] int64 collisions this episode
    step: torch.Tensor  # [B] int64 steps done this episode
    ep_agent_steps: torch.Tensor  # [B] int64 agent moves this episode
    map_idx: torch.Tensor  # [B] int64 the map each world holds

    @classmethod
    def zeros(cls, B: int, K: int, map_idx, device) -> EpisodeState:
        i64, b8 = torch.int64, torch.bool
        z = lambda *s, dt=i64: torch.zeros(s, dtype=dt, device=device)  # noqa: E731
        return cls(
            pos=z(B, K), finished=z(B, K, dt=b8), taken=z(B, K, dt=b8), finish_step=z(B, K),
            ret=z(B, K, dt=torch.float32), coll=z(B, K), step=z(B), ep_agent_steps=z(B),
            map_idx=torch.as_tensor(map_idx, dtype=i64, device=device).clone(),
        )  # fmt: skip

    def state_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_state_dict(cls, d: dict) -> EpisodeState:
        return cls(**{f.name: d[f.name] for f in fields(cls)})

    def to(self, device) -> EpisodeState:
        return EpisodeState(**{k: v.to(device) for k, v in self.state_dict().items()})


def reset_worlds(st, worlds: torch.Tensor, starts: torch.Tensor) -> None:
    """Start a new episode in the masked ``[B]`` worlds, their agents on ``starts`` ``[B, K]``."""
    w = worlds[:, None]
    st.pos.copy_(torch.where(w, starts, st.pos))
    for name, val in AGENT_RESET:
        t = getattr(st, name)
        t.copy_(torch.where(w, torch.full_like(t, val), t))
    for name in WORLD_RESET:
        t = getattr(st, name)
        t.copy_(torch.where(worlds, torch.zeros_like(t), t))


def close_step(st, out, r: torch.Tensor, running: torch.Tensor, max_steps: int):
    """Book one step's outcome ``out`` (a :class:`~swarmq_torch.sim.dynamics.StepOut`) with rewards
    ``r`` ``[B, K]`` into ``st``; returns ``(success, end)`` ``[B]``: every target taken, and the
    worlds whose episode ends with this step (success or the step limit)."""
    B, K = st.pos.shape
    st.ret.add_(r)
    st.coll.add_(out.collided.long())
    st.ep_agent_steps.add_(out.active.long().sum(1))
    st.finish_step.copy_(torch.where(out.took, (st.step + 1)[:, None].expand(B, K), st.finish_step))
    st.pos.copy_(out.pos)
    st.finished.copy_(out.finished)
    st.taken.copy_(out.taken)
    st.step.add_(running.long())
    success = st.taken.all(1)
    return success, running & (success | (st.step >= max_steps))


def episode_bonus(scheme: RewardScheme, st, end: torch.Tensor, success: torch.Tensor):
    """``[B, K]`` the team bonus of the worlds whose episode ends (``end``), 0 elsewhere and when the
    scheme has none."""
    if scheme.bonus == "none":
        return torch.zeros(st.finished.shape, dtype=torch.float32, device=st.pos.device)
    rb = dynamics.team_bonus(scheme, st.finished, success)
    return torch.where(end[:, None], rb, torch.zeros_like(rb))
