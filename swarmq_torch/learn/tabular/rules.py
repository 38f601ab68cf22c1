"""The pure tabular rules, over tensors (seeds and worlds are just batch dims):

* :func:`q_update` -- the Q-learning update ``Q[s, a] += alpha * (r + gamma * max_a' Q[s2, a'] - Q[s, a])``,
  without bootstrap on terminal transitions;
* :func:`egreedy` -- epsilon-greedy with ties broken uniformly at random (or to the first action);
* :func:`share_within` -- Eq. 6, SIE: the largest *non-zero* value over the agents of a world (the
  seam's :func:`~swarmq_torch.learn.seam.agent_max`);
* :func:`share_best` / :func:`share_average` -- SAE across the learning worlds of a trial.

Arithmetic is written out element by element (``q + alpha * (target - q)`` in float32) so that the fused
kernel can reproduce it bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from swarmq_torch import rng
from swarmq_torch.learn.seam import agent_max, td_target
from swarmq_torch.sim.world import N_ACTIONS

# --------------------------------------------------------------------------- pure rules
#: Keys the initial-noise stream apart from the action draws of the same run seed.
INIT_SEED_SALT = 0x1417


def initial_table(
    shape, q_init: float, noise: float = 0.0, dist: str = "uniform", seed: int = 0, world_ids=None
) -> torch.Tensor:
    """``[B, ...]`` float32 initial Q-table: ``q_init + noise * U`` with ``U`` in [0, 1) (``uniform``)
    or [-1, 1) (``symmetric``), a counter-based draw per world (``world_ids [B]``, default 0..B-1) and
    entry, computed on the host in float64: the same table for every backend and device."""
    if noise == 0:
        return torch.full(tuple(shape), q_init, dtype=torch.float32)
    B, n = shape[0], 1
    for d in shape[1:]:
        n *= d
    ids = torch.arange(B) if world_ids is None else torch.as_tensor(world_ids, dtype=torch.int64)
    key = rng.world_key(int(rng.mix32((seed ^ INIT_SEED_SALT) & rng.MASK32)), ids)[:, None]
    u = rng.draws(key, torch.arange(n, dtype=torch.int64)[None, :])[0].double() / rng.U24
    if dist == "symmetric":
        u = 2.0 * u - 1.0
    return (q_init + noise * u).float().reshape(tuple(shape))


def greedy_action(qrow: torch.Tensor, v: torch.Tensor, tie_break: str = "random") -> torch.Tensor:
    """``qrow [..., A]`` -> ``[...]`` greedy action; among tied maxima pick ``rng.pick(v, n_tied)``-th."""
    maxv = qrow.amax(-1, keepdim=True)
    tied = qrow == maxv
    if tie_break == "first":
        idx = torch.zeros_like(v)
    else:
        idx = rng.pick(v, tied.sum(-1))
    c = tied.long().cumsum(-1)
    return ((c == (idx + 1)[..., None]) & tied).long().argmax(-1)


def egreedy(
    qrow: torch.Tensor,
    u: torch.Tensor,
    v: torch.Tensor,
    threshold,
    tie_break: str = "random",
    can_explore=None,
):
    """Epsilon-greedy from 24-bit draws: explore iff ``u < threshold`` (``floor(eps * 2**24)``), then
    a uniform action from ``v``; otherwise the greedy action with ties split by ``v``."""
    explore = u < threshold
    if can_explore is not None:
        explore = explore & can_explore
    return torch.where(explore, rng.pick(v, N_ACTIONS), greedy_action(qrow, v, tie_break))


def q_update(Q, s, a, r, s2, terminated, alpha: float, gamma: float, mask=None):
    """Functional tabular update of ``Q [B, K, S, A]`` by one transition per ``[B, K]`` agent.

    Returns the new table; ``mask [B, K]`` selects the agents that learn. Each (world, agent) owns its
    table row, so the writes never collide.
    """
    Q = Q.clone()
    q_update_(Q, s, a, r, s2, terminated, alpha, gamma, mask)
    return Q


def q_update_(
    Q, s, a, r, s2, terminated, alpha: float, gamma: float, mask=None, additive: bool = False
):
    """In-place :func:`q_update`. With ``additive`` the rule is ``Q[s, a] += alpha * r`` (a bonus mode)."""
    B, K = s.shape
    if mask is None:
        mask = torch.ones_like(s, dtype=torch.bool)
    b, k = torch.nonzero(mask, as_tuple=True)
    if b.numel() == 0:
        return Q
    s_, a_, r_ = s[b, k], a[b, k], r[b, k].to(Q.dtype)
    q = Q[b, k, s_, a_]
    al = torch.tensor(alpha, dtype=Q.dtype, device=Q.device)
    if additive:
        new = q + al * r_
    else:
        qn = Q[b, k, s2[b, k]].amax(-1)
        tgt = td_target(r_, qn, terminated[b, k], gamma)
        new = q + al * (tgt - q)
    Q[b, k, s_, a_] = new
    return Q


def share_within(Q: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Eq. 6 over the agent dim: ``Q*(s, a)`` = the largest non-zero value over agents, 0 where all are
    zero (a zero is taken as "never updated", so a negative value wins over it). Returns a tensor of
    ``Q``'s shape, every agent holding ``Q*``."""
    return agent_max(Q, dim, nonzero=True).expand_as(Q).clone()


def share_best(Q: torch.Tensor, score: torch.Tensor) -> torch.Tensor:
    """SAE "best": ``Q [G, W, ...]``, ``score [G, W]`` (team steps summed over the period; lower is
    better, ties to the lowest world index). Every world of a group gets its best world's tables."""
    best = score.argmin(dim=1)  # first minimum
    g = torch.arange(Q.shape[0], device=Q.device)
    return Q[g, best][:, None].expand_as(Q).clone()


def share_average(Q: torch.Tensor) -> torch.Tensor:
    """SAE "average": the element-wise mean over the ``W`` worlds of each group ``Q [G, W, ...]``,
    summed in world order (so the fused kernel can match it exactly)."""
    acc = Q[:, 0].clone()
    for w in range(1, Q.shape[1]):
        acc = acc + Q[:, w]
    acc = acc / torch.tensor(float(Q.shape[1]), dtype=Q.dtype)
    return acc[:, None].expand_as(Q).clone()


# --------------------------------------------------------------------------- transitions
@dataclass
class Transitions:
    """A batch of agent transitions, every field ``[B, K]``: what the reference step learns from,
    and what it records for a replay of an episode (``record``)."""

    cell: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_cell: torch.Tensor
    terminated: torch.Tensor
    mask: torch.Tensor


def learn(q: torch.Tensor, tr: Transitions, alpha: float, gamma: float, additive: bool = False):
    """The tabular update of ``q [B, K, S, A]`` by ``tr`` (in place)."""
    q_update_(q, tr.cell, tr.action, tr.reward, tr.next_cell, tr.terminated, alpha, gamma, tr.mask,
              additive)  # fmt: skip


def share_within_worlds(q: torch.Tensor, worlds: torch.Tensor) -> None:
    """Eq. 6 in the masked ``[B]`` worlds of ``q [B, K, S, A]`` (in place)."""
    if worlds.any():
        q[worlds] = share_within(q[worlds])


def share_across_groups(q: torch.Tensor, groups, n_per_group: int, strategy: str, score) -> None:
    """SAE in the groups of ``n_per_group`` worlds selected by ``groups`` ``[G]`` (in place)."""
    if not groups.any():
        return
    B = q.shape[0]
    qg = q.view(B // n_per_group, n_per_group, *q.shape[1:])
    sel = groups.nonzero(as_tuple=True)[0]
    if strategy == "best":
        qg[sel] = share_best(qg[sel], score.view(-1, n_per_group)[sel])
    else:
        qg[sel] = share_average(qg[sel])
