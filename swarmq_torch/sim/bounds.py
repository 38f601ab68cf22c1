"""Bounds on team steps: BFS distances and the bottleneck-assignment lower bound (the exact optimum
of small maps by search is :mod:`swarmq_torch.sim.optimum`)."""

from __future__ import annotations

import numpy as np
import torch

#: Fields (sources x cells) above which the compiled kernel runs, when numba is installed; below it
#: the vectorised NumPy form is as fast and keeps numba off the tabular start-up path.
COMPILED_ABOVE = 1 << 18


def bfs(obstacles: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """BFS distances ``[W, H]`` on the 4-neighbour grid; obstacle cells are never entered; -1 where
    unreachable (everywhere when ``src`` is an obstacle)."""
    W, H = obstacles.shape
    if obstacles[src[0], src[1]]:
        return np.full((W, H), -1, dtype=np.int64)
    d = bfs_fields(obstacles[None], np.asarray([[src]], dtype=np.int64))[0, 0].astype(np.int64)
    d[d == W * H] = -1
    return d.reshape(W, H)


def bfs_fields(obst: np.ndarray, src: np.ndarray, often: bool = False) -> np.ndarray:
    """``[M, K, S]`` int32 BFS distance from source ``src[m, k]`` to every cell ``s = x * H + y`` of
    map ``m`` (``obst`` ``[M, W, H]`` bool, ``src`` ``[M, K, 2]``), ``S`` (more than any path) where
    unreachable. A source is at distance 0 and expanded even on an obstacle (callers check). The
    graph is undirected, so a field from a target is every cell's distance to that target.
    ``often``: a caller that calls many times (the walled target path) takes the compiled kernel
    at any size, its compilation paid once (the same distances, tested)."""
    obst = np.ascontiguousarray(obst, dtype=np.bool_)
    src = np.ascontiguousarray(src, dtype=np.int64)
    M, W, H = obst.shape
    if often or M * src.shape[1] * W * H > COMPILED_ABOVE:
        kernel = _compiled()
        if kernel is not None:
            return kernel(obst, src)
    return _bfs_layers(obst, src)


def walled_fields(obst: np.ndarray, targets: np.ndarray, walls: np.ndarray,
                  taken: np.ndarray | None = None, often: bool = False) -> np.ndarray:  # fmt: skip
    """``[K, S]`` int32 BFS distance to each target ``targets`` ``[K, 2]`` of one map (``obst``
    ``[W, H]`` bool) with the cells ``walls`` (flat indices ``x * H + y``) blocked too; given
    ``taken`` ``[K]``, each field also avoids the other free targets (a path over one would take
    it) where such a path exists, and is the distance without that where none does (the planner's
    rule). ``S`` where unreachable; ``often`` as in :func:`bfs_fields`."""
    W, H = obst.shape
    base = np.array(obst, dtype=np.bool_)
    base.reshape(-1)[np.asarray(walls, dtype=np.int64)] = True
    plain = bfs_fields(base[None], targets[None], often)[0]
    if taken is None:
        return plain
    K = targets.shape[0]
    jj, ii = np.nonzero(~np.asarray(taken)[None, :] & ~np.eye(K, dtype=bool))  # j avoids free i
    grids = np.repeat(base[None], K, 0)
    grids[jj, targets[ii, 0], targets[ii, 1]] = True
    avoid = bfs_fields(grids, targets[:, None, :], often)[:, 0]
    return np.where(avoid >= W * H, plain, avoid)


def _bfs_layers(obst: np.ndarray, src: np.ndarray) -> np.ndarray:
    """:func:`bfs_fields` by frontier layers on whole arrays (the reference; no compiler)."""
    M, W, H = obst.shape
    K = src.shape[1]
    free = ~obst[:, None]  # [M, 1, W, H]
    front = np.zeros((M, K, W, H), dtype=np.bool_)
    front[np.arange(M)[:, None], np.arange(K)[None], src[..., 0], src[..., 1]] = True
    seen = front.copy()
    dist = np.full((M, K, W, H), W * H, dtype=np.int32)
    dist[front] = 0
    layer = 0
    while front.any():
        layer += 1
        nb = np.zeros_like(front)
        nb[:, :, 1:] |= front[:, :, :-1]
        nb[:, :, :-1] |= front[:, :, 1:]
        nb[:, :, :, 1:] |= front[:, :, :, :-1]
        nb[:, :, :, :-1] |= front[:, :, :, 1:]
        nb &= free & ~seen
        dist[nb] = layer
        seen |= nb
        front = nb
    return dist.reshape(M, K, W * H)


_KERNEL: list = []


def _compiled():
    """The numba form of :func:`_bfs_queue` (None without numba), compiled once per process."""
    if not _KERNEL:
        try:
            from numba import njit
        except ImportError:
            _KERNEL.append(None)
        else:
            _KERNEL.append(njit(cache=True, nogil=True)(_bfs_queue))
    return _KERNEL[0]


def _bfs_queue(obst, src):
    """:func:`bfs_fields` with a queue per field (compiled by numba)."""
    M, W, H = obst.shape
    K = src.shape[1]
    S = W * H
    out = np.full((M, K, S), S, dtype=np.int32)
    queue = np.empty(S, dtype=np.int64)
    dx = (0, 0, -1, 1)
    dy = (1, -1, 0, 0)
    for m in range(M):
        for j in range(K):
            d = out[m, j]
            s0 = src[m, j, 0] * H + src[m, j, 1]
            d[s0] = 0
            queue[0] = s0
            head, tail = 0, 1
            while head < tail:
                s = queue[head]
                head += 1
                x, y = s // H, s % H
                for a in range(4):
                    nx, ny = x + dx[a], y + dy[a]
                    if 0 <= nx < W and 0 <= ny < H and not obst[m, nx, ny]:
                        ns = nx * H + ny
                        if d[ns] == S:
                            d[ns] = d[s] + 1
                            queue[tail] = ns
                            tail += 1
    return out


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


def assign_free_targets(field, pos, finished, taken, none: int = 0):
    """``[K]`` int64 the target of every unfinished agent (``none`` for the finished ones): the
    bottleneck assignment of the unfinished agents at cells ``pos`` ``[K]`` to the free targets
    (``~taken`` ``[Kt]``) on the distances ``field`` ``[Kt, S]`` (``S`` or more: unreachable, a
    forbidden pair). Where no complete assignment exists (a target cut off), each agent gets its
    nearest free target. The rule the planner and ``task.path_to=assigned`` share."""
    field, pos = torch.as_tensor(field), torch.as_tensor(pos)
    S = field.shape[-1]
    out = torch.full((pos.shape[0],), none, dtype=torch.int64)
    agents = torch.nonzero(~torch.as_tensor(finished)).flatten()
    free = torch.nonzero(~torch.as_tensor(taken)).flatten()
    if agents.numel() == 0 or free.numel() == 0:
        return out
    cost = field[free][:, pos[agents]].T.numpy()  # [agents, free targets]
    cost = np.where(cost >= S, -1, cost)
    try:
        _, pick = bottleneck_assignment(cost)
    except ValueError:
        pick = np.argmin(np.where(cost < 0, S, cost), axis=1)
    out[agents] = free[torch.as_tensor(pick)]
    return out


def gather3(D: torch.Tensor, i: torch.Tensor, j: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``D[i, j, k]`` of a 3-d ``D`` on broadcast index tensors, as one gather on the flat storage:
    the same values, without torch's three-index advanced indexing, the slower path for the
    shaping of every collected transition (the note of 2026-12-25 has the measurement). The
    indices must be in range and not negative (as the env's cells, maps and targets are)."""
    if not D.is_contiguous():
        return D[i, j, k]
    _, J, K = D.shape
    return D.view(-1)[(i * J + j) * K + k]


def path_distance(D: torch.Tensor, map_idx: torch.Tensor, cells: torch.Tensor, taken: torch.Tensor,
                  assigned: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """``[N, K, ...]`` float: the BFS distance (fields ``D`` ``[M, Kt, S]``, ``S`` where
    unreachable) from cells ``cells`` ``[N, K, ...]`` of maps ``map_idx`` ``[N]`` to each agent's
    nearest target not ``taken`` ``[N, Kt]``, or, given ``assigned`` ``[N, K]`` (``Kt``: none), to
    its assigned target; ``inf`` where there is none or it is unreachable."""
    N, Kt = taken.shape
    S = D.shape[-1]
    if assigned is None:
        flat = cells.reshape(N, -1).long()  # [N, C]
        j = torch.arange(Kt, device=cells.device)
        d = gather3(D, map_idx[:, None, None], j[None, None, :], flat[:, :, None]).float()
        d = d.masked_fill(taken[:, None, :] | (d >= S), float("inf"))
        return d.amin(-1).reshape(N, *cells.shape[1:])
    tail = (1,) * (cells.dim() - 2)  # the cells' dims after [N, K]
    a = assigned.long().reshape(*assigned.shape, *tail)
    m = map_idx.reshape(N, 1, *tail)
    d = gather3(D, m, a.clamp(max=Kt - 1), cells.long()).float()
    return d.masked_fill((a >= Kt) | (d >= S), float("inf"))


def sealed_targets(obstacles: np.ndarray, starts: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``[K]`` the targets no agent can take when agents block each other: every path from every
    start to such a target crosses another target. (Stepping onto a free target takes it and stops
    the agent there; a taken target holds its agent, a wall under blocking; so that target is
    never reached.) A map with one is unsolvable under blocking, whatever the policy."""
    K = targets.shape[0]
    W, H = obstacles.shape
    obst = np.repeat(obstacles[None], K, 0)
    jj, ii = np.nonzero(~np.eye(K, dtype=bool))
    obst[jj, targets[ii, 0], targets[ii, 1]] = True  # field j: every other target a wall
    f = bfs_fields(obst, targets[:, None, :])[:, 0]
    return (f[:, starts[:, 0] * H + starts[:, 1]] >= W * H).all(1)
