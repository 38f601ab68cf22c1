"""Bounds on team steps: BFS distances and the bottleneck-assignment lower bound (the exact optimum
of small maps by search is :mod:`swarmq_torch.sim.optimum`)."""

from __future__ import annotations

from collections import deque

import numpy as np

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
