"""The seam where a Q-table and a Q-network are interchangeable.

Both families learn action values of ``K`` agents and share them through the same three operations;
this module is their one home (docs/design.md, "The seam"):

* **values**: ``Q(o) -> [..., K, A]`` for a batch of observations of ``K`` agents: a table reads its
  rows at the agents' cells (:func:`table_values`, ``Q [B, K, S, A]`` and cells ``[B, K]``), a network
  maps the agents' observation vectors ``[..., K, F]`` (``learn.deep.networks.value_network``);
* **the TD target**: ``r + gamma * max_a' Q(s', a')``, with no bootstrap on a terminal transition
  (:func:`td_target`; the table's update, and the deep loss through TorchRL's ``DQNLoss``, which
  computes the same target);
* **SIE sharing**: the element-wise maximum over the agent dim (:func:`agent_max`), Eq. 6 for the
  table (over the non-zero entries: a zero is "never updated") and the target of the deep sharing
  rules for the networks.
"""

from __future__ import annotations

import torch


def table_values(q: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """``q [B, K, S, A]`` at the agents' cells ``[B, K]`` -> ``[B, K, A]``."""
    B, K = cell.shape
    b = torch.arange(B, device=cell.device)[:, None]
    k = torch.arange(K, device=cell.device)[None, :]
    return q[b, k, cell]


def td_target(r, q_next_max, terminated, gamma: float):
    """``r + gamma * q_next_max``, or ``r`` where ``terminated`` (in ``r``'s dtype)."""
    g = torch.tensor(gamma, dtype=r.dtype, device=r.device)
    return torch.where(terminated, r, r + g * q_next_max)


def agent_max(q: torch.Tensor, dim: int = 1, nonzero: bool = False) -> torch.Tensor:
    """SIE's share: the maximum over the agent dim ``dim`` of ``q``, kept as a size-1 dim. With
    ``nonzero`` (Eq. 6 for tables) zeros are left out, and an entry that is zero for every agent stays
    0 (a negative value wins over a zero)."""
    if not nonzero:
        return q.amax(dim=dim, keepdim=True)
    neg_inf = torch.tensor(float("-inf"), dtype=q.dtype, device=q.device)
    m = torch.where(q != 0, q, neg_inf).amax(dim=dim, keepdim=True)
    return torch.where(torch.isinf(m), torch.zeros_like(m), m)


#: The ways a team's per-agent networks can be pooled so that every agent acts on all of them
#: (``swarmq evaluate --agent-networks``): their mean (an ensemble) or SIE's max.
POOLS = ("mean", "max")


def pool_agents(q: torch.Tensor, dim: int, pool: str) -> torch.Tensor:
    """``q`` pooled over the agent dim ``dim`` (removed) by ``pool``, one of :data:`POOLS`:
    ``"max"`` is :func:`agent_max`, ``"mean"`` the mean."""
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {', '.join(POOLS)}, got {pool!r}")
    return agent_max(q, dim=dim).squeeze(dim) if pool == "max" else q.mean(dim=dim)
