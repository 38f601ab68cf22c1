"""The moving task's route, learned: tabular Q-learning of the formation's path, by ``K`` explorers
that share what they find as SQL-SIE does (``swarmq evaluate --task move --policy sql-move``).

**The decomposition** (in SQL-D's spirit). The formation's position is its leader's cell ``v`` (the
leader of :mod:`~swarmq_torch.sim.move_policies`); the route is a policy over ``v``, learned per
map; keeping the slots around the leader is the leader-follower rule of that module, unchanged. So
``sql-move`` is the ``leader`` baseline with its planned path replaced by a learned one, and the
comparison of the two says what learning the route costs.

**The route's MDP.** States: the leader's cell (``S = M1 * M2``). Actions: the four moves (a move
into a wall or off the grid stays). Entering cell ``c`` costs ``tau(c) = 1 + CLEARANCE * clash(c)``,
``clash(c)`` the slots that would be walls with the leader on ``c``: the leader planner's cost, so
an optimal route is a path of that planner. The episode ends at the leader's goal slot.

**Learning.** ``Q[e, v, a]`` is explorer ``e``'s estimate of the cost to the goal (a value of
``-Q``), held as integers, every entry starting at ``UNKNOWN`` (pessimistic: no path known). An
episode walks every explorer from the leader's start, epsilon-greedy on ``Q`` (ties broken at
random, so an explorer that knows nothing walks at random; the draws are :mod:`swarmq_torch.rng`'s
counter-based ones, keyed by the seed, the map's place in the batch and the explorer), for at most ``episode_steps`` steps or
until it reaches the goal. The update is Q-learning's with ``alpha = 1`` and no discount (the
moves are deterministic and the costs are the whole objective): ``Q[v, a] = tau(v') + min_a'
Q[v', a']`` (0 past the goal). It is applied to the episode's transitions in reverse order when the
episode ends, so a path found propagates back to the start in that episode (a choice, written down;
forward updates propagate one step per episode). Every estimate is then an upper bound of the true
cost, reached by some path, and never rises.

**Sharing** (``sharing="sie"``): after every episode, every explorer's table becomes the
element-wise best over the explorers, ``Q[e] = min over e' of Q[e']`` (Eq. 6's max of values, here
over costs). Since each estimate is the cost of a path some explorer walked, the shared table is
never optimistic. ``sharing="none"``: the explorers learn alone, and the route is the leader's own
table (the one explorer that would learn it without sharing).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from swarmq_torch import rng
from swarmq_torch.config import Choice, Float, Int, checked, validate_fields
from swarmq_torch.sim import route_kernel

#: The cost of a state-action pair no explorer has found a path from.
UNKNOWN = 2**40
ROUTE_SHARING = ("sie", "none")


@dataclass
class RouteConfig:
    """How ``sql-move`` learns its route on every map."""

    episodes: int = checked(100, Int(1, 10**6))
    """Episodes per map (each explorer walks one per episode)."""
    epsilon: float = checked(0.9, Float(0.0, 1.0))
    """Probability of a random move at each step of an episode."""
    episode_steps: int | None = checked(None, Int(1, 10**7, optional=True))
    """Step limit of an episode; None: twice the number of cells."""
    sharing: str = checked("sie", Choice(choices=ROUTE_SHARING))
    """sie: every explorer's table becomes the best of all after each episode | none: no sharing."""
    seed: int = checked(0, Int(0, 2**63 - 1))
    """Seed of the explorers' random moves and tie-breaks."""

    def __post_init__(self) -> None:
        validate_fields(self)


def route_costs(clash: torch.Tensor, clearance: int) -> torch.Tensor:
    """``[B, S]`` int64 the cost of entering each cell: ``1 + clearance * clash``."""
    return 1 + clearance * clash


@torch.no_grad()
def learn_routes(nxt: torch.Tensor, tau: torch.Tensor, start: torch.Tensor, goal: torch.Tensor,
                 explorers: int, leader: torch.Tensor, cfg: RouteConfig,
                 backend: str = "auto", stream: int = 0) -> dict:  # fmt: skip
    """Learn the route of ``B`` maps at once: ``nxt`` ``[B, S, 4]`` the leader's move table,
    ``tau`` ``[B, S]`` entry costs, ``start``/``goal`` ``[B]`` cells, ``explorers`` ``E``, ``leader``
    ``[B]`` the explorer whose table is the route without sharing; ``stream`` numbers the learning
    (the route of stage ``i`` is stream ``i``: its explorers draw their own numbers). ``backend``: ``torch`` (the
    reference), ``numba`` (the same numbers, tested; far faster) or ``auto`` (numba if installed).
    Returns ``{"Q": [B, S, 4]`` the route's table, ``"steps"``: explorer steps walked,
    ``"found_at"`` ``[B]``: the first episode whose shared table reached the start (-1: never)}."""
    B, S, A = nxt.shape
    args = _Inputs(nxt.cpu().contiguous(), tau.cpu().contiguous(), start.cpu(), goal.cpu(),
                   int(explorers), leader.cpu(), cfg, int(stream))  # fmt: skip
    if backend == "auto":
        backend = "numba" if route_kernel.AVAILABLE else "torch"
    if backend == "numba":
        Q, steps, found_at = route_kernel.run(args)
    elif backend == "torch":
        Q, steps, found_at = _learn_torch(args)
    else:
        raise ValueError(f"backend: got {backend!r}, allowed values are 'auto', 'torch', 'numba'")
    return {"Q": Q[torch.arange(B), leader], "steps": steps, "found_at": found_at}


@dataclass
class _Inputs:
    nxt: torch.Tensor  # [B, S, A]
    tau: torch.Tensor  # [B, S]
    start: torch.Tensor  # [B]
    goal: torch.Tensor  # [B]
    E: int
    leader: torch.Tensor  # [B]
    cfg: RouteConfig
    stream: int = 0

    @property
    def T(self) -> int:
        S = self.nxt.shape[1]
        return 2 * S if self.cfg.episode_steps is None else int(self.cfg.episode_steps)

    def keys(self) -> torch.Tensor:
        """``[B, E]`` the explorers' world keys (:mod:`swarmq_torch.rng`)."""
        n = self.nxt.shape[0] * self.E
        ids = torch.arange(n, dtype=torch.int64) + self.stream * n
        return rng.world_key(self.cfg.seed, ids).view(-1, self.E)

    def threshold(self) -> int:
        return int(rng.eps_thresholds(torch.tensor(self.cfg.epsilon)))


def _learn_torch(x: _Inputs):
    """The reference: every explorer of every map stepped together, as tensors."""
    B, S, A = x.nxt.shape
    E, T, thr = x.E, x.T, x.threshold()
    Q = torch.full((B, E, S, A), UNKNOWN, dtype=torch.int64)
    V = torch.full((B, E, S), UNKNOWN, dtype=torch.int64)
    bi, ei = torch.arange(B)[:, None].expand(B, E), torch.arange(E)[None, :].expand(B, E)
    keys = x.keys()
    goal = x.goal[:, None].expand(B, E)
    found_at = torch.full((B,), -1, dtype=torch.int64)
    steps = 0
    for ep in range(x.cfg.episodes):
        ekey = rng.episode_key(keys, ep)
        pos = x.start[:, None].expand(B, E).clone()
        moving = pos != goal
        walked = []
        for t in range(T):
            if not bool(moving.any()):
                break
            a = _decide(Q[bi, ei, pos], ekey, t, thr)
            s2 = x.nxt[bi, pos, a]
            walked.append((pos, a, s2, moving.clone()))
            pos = torch.where(moving, s2, pos)
            moving = moving & (pos != goal)
        for pos, a, s2, mv in reversed(walked):  # the backups, in reverse order
            steps += int(mv.sum())
            after = torch.where(s2 == goal, 0, V[bi, ei, s2])
            target = torch.clamp(x.tau[bi, s2] + after, max=UNKNOWN)
            Q[bi, ei, pos, a] = torch.where(mv, target, Q[bi, ei, pos, a])
            V[bi, ei, pos] = torch.where(mv, torch.minimum(V[bi, ei, pos], target), V[bi, ei, pos])
        if x.cfg.sharing == "sie":
            Q[:], V[:] = Q.amin(1, keepdim=True), V.amin(1, keepdim=True)
        known = V[torch.arange(B), x.leader, x.start] < UNKNOWN
        found_at = torch.where((found_at < 0) & known, ep, found_at)
    return Q, steps, found_at


def _decide(q: torch.Tensor, ekey: torch.Tensor, t: int, thr: int) -> torch.Tensor:
    """``[B, E]`` epsilon-greedy actions on costs ``q`` ``[B, E, A]``: draws ``2t`` (explore, random
    action) and ``2t + 1`` (which of the tied best actions)."""
    u, v = rng.draws(ekey, 2 * t)
    w, _ = rng.draws(ekey, 2 * t + 1)
    best = q == q.amin(-1, keepdim=True)
    k = rng.pick(w, best.sum(-1))  # the k-th of the tied actions
    greedy = (best & (best.cumsum(-1) - 1 == k[..., None])).long().argmax(-1)
    return torch.where(u < thr, rng.pick(v, q.shape[-1]), greedy)


def greedy_route_cost(Q: torch.Tensor, nxt: torch.Tensor, tau: torch.Tensor, start: torch.Tensor,
                      goal: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """``[B]`` the cost of the route's greedy path from ``start`` (lowest action on ties; ``UNKNOWN``
    if it does not reach the goal within ``S`` steps)."""
    B, S, _ = nxt.shape
    b = torch.arange(B)
    pos, cost = start.clone(), torch.zeros(B, dtype=torch.int64)
    moving = pos != goal
    for _ in range(S):
        a = Q[b, pos].argmin(-1)
        s2 = nxt[b, pos, a]
        cost = cost + torch.where(moving, tau[b, s2], 0)
        pos = torch.where(moving, s2, pos)
        moving = moving & (pos != goal)
        if not bool(moving.any()):
            break
    return torch.where(moving, UNKNOWN, cost)


def as_field(Q: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``[B, S]`` the route's cost-to-go ``min_a Q`` (0 on the goal, ``UNKNOWN`` where nothing is
    known): the distance field the leader descends."""
    field = Q.amin(-1)
    field[torch.arange(len(goal)), goal] = 0
    return field
