"""Bounds on team steps: BFS distances, the bottleneck-assignment lower bound, and the exact optimum
of small maps by search over joint states (used by the tests to confirm ``bound <= optimum``)."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

#: (dx, dy) per action (0 up, 1 down, 2 left, 3 right), as in :mod:`swarmq_torch.sim.world`.
_DELTAS = ((0, 1), (0, -1), (-1, 0), (1, 0))


def bfs(obstacles: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """BFS distances on the 4-neighbour grid; obstacle cells are never entered."""
    W, H = obstacles.shape
    dist = np.full((W, H), -1, dtype=np.int64)
    sx, sy = src
    if obstacles[sx, sy]:
        return dist
    dist[sx, sy] = 0
    q = deque([(sx, sy)])
    while q:
        x, y = q.popleft()
        for dx, dy in _DELTAS:
            nx, ny = x + dx, y + dy
            if 0 <= nx < W and 0 <= ny < H and not obstacles[nx, ny] and dist[nx, ny] < 0:
                dist[nx, ny] = dist[x, y] + 1
                q.append((nx, ny))
    return dist


def _max_matching(ok: np.ndarray) -> list[int]:
    """Augmenting-path bipartite matching on the boolean ``[rows, cols]`` matrix ``ok``; returns
    ``match[col] = row`` (-1 unmatched)."""
    n_a, n_t = ok.shape
    match_t = [-1] * n_t

    def augment(a, seen):
        for t in np.nonzero(ok[a])[0]:
            if not seen[t]:
                seen[t] = True
                if match_t[t] < 0 or augment(match_t[t], seen):
                    match_t[t] = a
                    return True
        return False

    for a in range(n_a):
        augment(a, [False] * n_t)
    return match_t


def _has_perfect_matching(ok: np.ndarray) -> bool:
    return sum(m >= 0 for m in _max_matching(ok)) == ok.shape[0]


def bottleneck_assignment(dist: np.ndarray) -> tuple[int, np.ndarray]:
    """Minimise the largest cost of a perfect assignment of rows to columns.

    Returns ``(bottleneck, assignment)`` with ``assignment[row] = column``. Negative entries are
    forbidden pairs. Binary search over the distinct costs, each tested with an augmenting-path matching.
    """
    dist = np.asarray(dist)
    vals = np.unique(dist[dist >= 0])
    if dist.shape[0] > dist.shape[1] or vals.size == 0:
        raise ValueError("bottleneck_assignment: no perfect assignment exists")
    lo, hi = 0, vals.size - 1
    if not _has_perfect_matching((dist >= 0) & (dist <= vals[hi])):
        raise ValueError("bottleneck_assignment: no perfect assignment exists")
    while lo < hi:
        mid = (lo + hi) // 2
        if _has_perfect_matching((dist >= 0) & (dist <= vals[mid])):
            hi = mid
        else:
            lo = mid + 1
    ok = (dist >= 0) & (dist <= vals[lo])
    match_t = _max_matching(ok)
    n_a = ok.shape[0]
    assign = np.full(n_a, -1, dtype=np.int64)
    for t, a in enumerate(match_t):
        if a >= 0:
            assign[a] = t
    return int(vals[lo]), assign


def exact_optimum(
    world, roi_border: str = "free", agent_blocking: bool = False, max_states=2_000_000
):
    """The smallest team steps any joint policy reaches on ``world`` under the library's step rules
    (:func:`swarmq_torch.sim.dynamics.step`), by breadth-first search over joint states (agent cells and
    which agents are on a target). ``None`` when no policy takes every target, or when the search
    would visit more than ``max_states`` states (keep ``K`` and the map small: each level tries all
    ``4 ** K`` joint actions)."""
    import itertools

    from swarmq_torch.sim.dynamics import build_tables, step

    tb = build_tables(world, roi_border=roi_border, agent_blocking=agent_blocking)
    K, S = world.n_agents, world.n_states
    if S**K * 2**K >= 2**62:
        raise ValueError("exact_optimum: the joint state space is too large to search")
    acts = torch.tensor(list(itertools.product(range(4), repeat=K)), dtype=torch.int64)
    weights = torch.tensor([S**k for k in range(K)], dtype=torch.int64)
    bits = torch.tensor([2**k for k in range(K)], dtype=torch.int64)

    def code(pos, fin):
        return (pos * weights).sum(1) * 2**K + (fin.long() * bits).sum(1)

    pos = torch.as_tensor(world.start_states(), dtype=torch.int64)[None]
    fin = torch.zeros(1, K, dtype=torch.bool)
    seen = code(pos, fin)
    depth = 0
    while pos.shape[0]:
        depth += 1
        F, nA = pos.shape[0], acts.shape[0]
        P = pos.repeat_interleave(nA, 0)
        Fn = fin.repeat_interleave(nA, 0)
        # Finished agents sit on the targets they took, so they define the taken set.
        tgt = tb.target_of[0][P]
        taken = torch.zeros(F * nA, K, dtype=torch.bool)
        rows, cols = torch.nonzero(Fn & (tgt >= 0), as_tuple=True)
        taken[rows, tgt[rows, cols]] = True
        out = step(tb, torch.zeros(F * nA, dtype=torch.int64), P, acts.repeat(F, 1), Fn, taken)
        if bool(out.taken.all(1).any()):
            return depth
        c = code(out.pos, out.finished)
        c, idx = np.unique(c.numpy(), return_index=True)
        new = ~np.isin(c, seen.numpy())
        keep = torch.as_tensor(idx[new])
        seen = torch.cat([seen, torch.as_tensor(c[new])])
        if seen.numel() > max_states:
            return None
        pos, fin = out.pos[keep], out.finished[keep]
    return None
