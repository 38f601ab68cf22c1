"""The moving task's guide (``MoveConfig.guide="route"``): a virtual leader that walks the
``leader`` planner's path, so that a learner can keep its slot around a reference that moves,
instead of finding a path across the whole map on its own.

**The route.** Per map and stage, the cells the ``leader`` baseline's leader walks when it never
waits (:mod:`~swarmq_torch.sim.move_policies`): from the leader's start (or its slot of the stage
before) to its slot of the stage, each step the leader's own
(:func:`~swarmq_torch.sim.move_policies.leader_move` on the clearance-weighted field of
:func:`~swarmq_torch.sim.move_policies.planned_field`): a cheapest path of the leader planner.

**The reference** ``ref`` ``[B]`` is an index into the route of the world's current stage; agent
``k``'s *guided slot* is its slot around the route's cell ``ref`` (offset ``o_k - o_L`` from the
leader's slot, clamped into the grid). After every step of a running world, the reference moves one
cell on (never past the route's end) unless an agent lags more than ``guide_slack`` (``guide_lag``: L1, or the way of
:func:`window_ways`) behind its
guided slot, and it waits at most ``guide_wait`` steps in a row (a slot in a wall, or an agent that
is stuck, cannot hold the formation back for ever). When the world completes a stage, the reference
starts the next stage's route (index 0, the leader's slot of the stage just done).

The guide is an observation and a shaping potential, not a rule: the task, its end and its rewards
are those without it, and any policy may ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from swarmq_torch.sim.move_policies import (
    CLEARANCE,
    leader_frame,
    leader_move,
    moves5,
    planned_field,
    slots_around,
)


@dataclass
class GuideRoutes:
    """The routes of ``M`` maps: ``cells`` ``[M, n, L]`` (padded with each route's last cell),
    ``length`` ``[M, n]``, and ``rel`` ``[K, 2]`` the slots' offsets from the leader's."""

    cells: torch.Tensor
    length: torch.Tensor
    rel: torch.Tensor

    def to(self, device) -> GuideRoutes:
        return GuideRoutes(self.cells.to(device), self.length.to(device), self.rel.to(device))


def guide_routes(maps, tables) -> GuideRoutes:
    """The guide's routes (module docstring) of ``maps`` (one shape) with their move ``tables``:
    :func:`~swarmq_torch.sim.move_policies.leader_move` repeated from the leader's start, stage by
    stage, every map at once."""
    H = tables.height
    L, rel, clash = leader_frame(maps, H)
    field = planned_field(maps, tables, L, clash)  # [M, n, S]
    tau = 1 + CLEARANCE * clash
    M, n, S = field.shape
    nxt = moves5(tables)  # [M, S, 5]
    b = torch.arange(M)
    at = tables.starts.cpu()[b, L]
    stages = []
    for i in range(n):
        goal = field[:, i].argmin(-1)  # the leader's slot: the field's only 0
        path = [at]
        for _ in range(S):  # a path down a field visits a cell at most once
            home = path[-1] == goal
            if bool(home.all()):
                break
            a = leader_move(field[:, i], tau, nxt[b, path[-1]], path[-1], home)
            path.append(nxt[b, path[-1], a])
        else:
            raise ValueError("route: the leader's descent did not reach its slot")
        cells = torch.stack(path, 1)  # [M, T], each map's route then its last cell repeated
        stages.append(cells)
        at = goal
    longest = max(c.shape[1] for c in stages)
    cells = torch.stack([torch.cat([c, c[:, -1:].expand(M, longest - c.shape[1])], 1)
                         for c in stages], 1)  # fmt: skip
    first_home = torch.stack([(c == c[:, -1:]).long().argmax(1) for c in stages], 1)
    return GuideRoutes(cells, first_home + 1, rel[0].clone())


def guided_slots(routes: GuideRoutes, map_idx, stage, ref, H: int, W: int) -> torch.Tensor:
    """``[N, K, 2]`` every agent's slot around the reference ``ref`` ``[N]`` on the route of stage
    ``stage`` ``[N]`` of maps ``map_idx`` ``[N]``."""
    cell = routes.cells[map_idx, stage, ref]
    return slots_around(cell, routes.rel, H, W)


def lag(xy: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """``[N, K]`` the L1 distance of the agents at ``xy`` ``[N, K, 2]`` from their guided slots."""
    return (xy - slots).abs().sum(-1)


def advance_ref(ref, waited, behind, last, slack: int, wait_max: int, running):
    """``(ref, waited)`` ``[B]`` after one step: the reference moves on (up to ``last`` ``[B]``, the
    route's last index) unless ``behind`` ``[B]`` (the largest lag) exceeds ``slack`` and it has
    waited fewer than ``wait_max`` steps in a row; worlds not ``running`` keep theirs."""
    go = (behind <= slack) | (waited >= wait_max)
    new_ref = torch.where(go, torch.minimum(ref + 1, last), ref)
    new_wait = torch.where(go, 0, waited + 1)
    return torch.where(running, new_ref, ref), torch.where(running, new_wait, waited)


# --------------------------------------------------------------------------- the path feature
def padded_walls(obstacles: torch.Tensor, r: int) -> torch.Tensor:
    """``[M, W + 2r, H + 2r]`` the maps' walls with a border of ``r`` walls (outside the grid is a
    wall, as in the local view)."""
    return torch.nn.functional.pad(obstacles.to(torch.uint8), (r, r, r, r), value=1).bool()


def path_steps(walls: torch.Tensor, map_idx, xy, slots, step_xy, r: int,
               backend: str = "auto", reach: str = "window") -> torch.Tensor:  # fmt: skip
    """``[N, K]`` uint8, bit ``a`` set where move ``a`` shortens the way to the guided slot
    (the bits of :func:`window_ways`, inside the local view or with ``reach="map"`` over the whole
    map where the view cannot vouch for the way). No bit is set on the slot, nor where no way to it
    is known."""
    return window_ways(walls, map_idx, xy, slots, step_xy, r, backend, reach)[0]


def window_ways(walls: torch.Tensor, map_idx, xy, slots, step_xy, r: int,
                backend: str = "auto", reach: str = "window") -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """``(bits [N, K] uint8, way [N, K] int64)`` from one BFS over the ``(2r + 1)^2`` window around
    each agent's cell ``xy`` ``[N, K, 2]`` (``walls`` from :func:`padded_walls`), from the slot
    ``slots`` ``[N, K, 2]`` clamped into the window (expanded even on a wall, as
    :func:`~swarmq_torch.sim.bounds.bfs_fields`), cut at ``2 (2r + 1)`` steps.

    * ``bits``: bit ``a`` set where move ``a`` (displacement ``step_xy`` ``[N, K, 4, 2]``, 0 into a
      wall) leads to a cell nearer the slot than the agent's. With ``reach="map"``, an agent whose
      slot lies outside its window, or whose window holds no way to it within the cut, has the
      bits of a BFS over the whole map instead (:func:`map_steps`): the window's clamped slot can
      lead into a pocket, and a window with no way says nothing.
    * ``way``: the agent's distance to the clamped slot, plus the L1 distance from it to the slot
      (0 when the slot is in the window); where the window holds no way within the cut, the cut
      plus 1 plus that rest (farther than any way found). It is never below the L1 distance, and
      ``reach`` does not change it.

    ``backend``: ``torch`` (relaxation, any device), ``numba`` (a queue per window, CPU) or
    ``auto`` (numba on CPU when installed); the same results (tested)."""
    D = 2 * r + 1
    ar = torch.arange(D, device=xy.device)
    xs, ys = xy[..., 0, None] + ar, xy[..., 1, None] + ar  # padded coordinates of the window
    free = ~walls[map_idx[:, None, None, None], xs[..., :, None], ys[..., None, :]]  # [N, K, D, D]
    aim = slots - xy + r
    t = aim.clamp(0, D - 1)
    backend = _backend(backend, xy)
    if backend == "numba":
        bits, here = _window_bfs_nb()(free.numpy(), t.numpy(), step_xy.numpy(), r, 2 * D)
        bits, here = torch.from_numpy(bits), torch.from_numpy(here)
    else:
        bits, here = _window_bfs_torch(free, t, step_xy, r, 2 * D)
    if reach == "map":
        blind = (aim != t).any(-1) | ((bits == 0) & (here > 0))  # [N, K]
        if bool(blind.any()):
            n, k = blind.nonzero(as_tuple=True)
            bits = bits.clone()
            bits[n, k] = map_steps(walls, map_idx[n], xy[n, k] + r, slots[n, k] + r,
                                   step_xy[n, k], backend)  # fmt: skip
    elif reach != "window":
        raise ValueError(f"reach: got {reach!r}, expected window or map")
    rest = (aim - t).abs().sum(-1)
    return bits, torch.clamp(here.long(), max=2 * D + 1) + rest


def _backend(backend: str, xy: torch.Tensor) -> str:
    if backend == "auto":
        return "numba" if _NUMBA and xy.device.type == "cpu" else "torch"
    if backend not in ("torch", "numba"):
        raise ValueError(f"backend: got {backend!r}, expected auto, torch or numba")
    return backend


def map_steps(walls: torch.Tensor, map_idx, src, dst, step_xy, backend: str = "auto") -> torch.Tensor:  # fmt: skip
    """``[N]`` uint8, the bits of :func:`map_ways`."""
    return map_ways(walls, map_idx, src, dst, step_xy, backend)[0]


def map_ways(walls: torch.Tensor, map_idx, src, dst, step_xy,
             backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """``(bits [N] uint8, way [N] int64)`` from a BFS over the whole map from ``dst`` ``[N, 2]``
    (expanded even on a wall) to the agent at ``src`` ``[N, 2]`` (both padded coordinates of
    ``walls``, from :func:`padded_walls`). ``bits``: bit ``a`` set where move ``a`` (``step_xy``
    ``[N, 4, 2]``) takes the agent nearer ``dst``; 0 on ``dst`` or where no way joins them.
    ``way``: the agent's BFS distance to ``dst``; where no way joins them, the number of cells of
    the padded map (farther than any way). The BFS stops once it reaches ``src``: by then every
    cell nearer ``dst`` than ``src`` is known."""
    if _backend(backend, src) == "numba":
        bits, way = _map_bfs_nb()(walls.numpy(), map_idx.numpy(), src.numpy(), dst.numpy(),
                                  step_xy.numpy())  # fmt: skip
        bits, way = torch.from_numpy(bits), torch.from_numpy(way)
    else:
        bits, way = _map_bfs_torch(walls, map_idx, src, dst, step_xy)
    return bits, torch.where(way < 0, walls.shape[1] * walls.shape[2], way)


def _window_bfs_torch(free, t, step_xy, r: int, cut: int) -> torch.Tensor:
    big = free.shape[-1] ** 2 + cut
    dev = free.device
    dist = torch.full(free.shape, big, dtype=torch.int32, device=dev)
    n, k = torch.meshgrid(torch.arange(free.shape[0], device=dev),
                          torch.arange(free.shape[1], device=dev), indexing="ij")  # fmt: skip
    dist[n, k, t[..., 0], t[..., 1]] = 0
    for _ in range(cut):  # after i rounds, exactly the cells within i steps are known
        near = _relax(dist, free)
        if torch.equal(near, dist):
            break
        dist = near
    here = dist[..., r, r]
    after = dist[n[..., None], k[..., None], r + step_xy[..., 0], r + step_xy[..., 1]]  # [N, K, 4]
    bits = (after < here[..., None]).to(torch.uint8)
    packed = (bits << torch.arange(4, dtype=torch.uint8, device=dev)).sum(-1).to(torch.uint8)
    return packed, here


def _relax(dist: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """One round of a BFS by relaxation over the last two dims: a free cell takes the smallest of
    its own distance and its neighbours' plus one."""
    near = dist.clone()
    near[..., 1:, :] = torch.minimum(near[..., 1:, :], dist[..., :-1, :] + 1)
    near[..., :-1, :] = torch.minimum(near[..., :-1, :], dist[..., 1:, :] + 1)
    near[..., :, 1:] = torch.minimum(near[..., :, 1:], dist[..., :, :-1] + 1)
    near[..., :, :-1] = torch.minimum(near[..., :, :-1], dist[..., :, 1:] + 1)
    return torch.where(free, near, dist)


def _map_bfs_torch(walls, map_idx, src, dst, step_xy) -> tuple[torch.Tensor, torch.Tensor]:
    free = ~walls[map_idx]  # [N, X, Y]
    N, X, Y = free.shape
    big = X * Y + 1
    n = torch.arange(N, device=free.device)
    dist = torch.full(free.shape, big, dtype=torch.int32, device=free.device)
    dist[n, dst[:, 0], dst[:, 1]] = 0
    for _ in range(X * Y):  # after i rounds, exactly the cells within i steps are known
        if bool((dist[n, src[:, 0], src[:, 1]] < big).all()):
            break
        near = _relax(dist, free)
        if torch.equal(near, dist):
            break
        dist = near
    here = dist[n, src[:, 0], src[:, 1]]
    to = src[:, None, :] + step_xy  # [N, 4, 2]
    after = dist[n[:, None], to[..., 0], to[..., 1]]
    found = here < big
    bits = ((after < here[:, None]) & found[:, None]).to(torch.uint8)
    packed = (bits << torch.arange(4, dtype=torch.uint8, device=free.device)).sum(-1)
    return packed.to(torch.uint8), torch.where(found, here.long(), -1)


def _map_bfs_py(walls, map_idx, src, dst, step_xy):
    N = map_idx.shape[0]
    X, Y = walls.shape[1], walls.shape[2]
    out = np.zeros(N, np.uint8)
    way = np.zeros(N, np.int64)
    dist = np.empty((X, Y), np.int64)
    qx = np.empty(X * Y, np.int64)
    qy = np.empty(X * Y, np.int64)
    for i in range(N):
        m = map_idx[i]
        sx, sy = src[i, 0], src[i, 1]
        dist[:, :] = -1
        dist[dst[i, 0], dst[i, 1]] = 0
        qx[0], qy[0] = dst[i, 0], dst[i, 1]
        head, tail = 0, 1
        while head < tail and dist[sx, sy] < 0:
            x, y = qx[head], qy[head]
            head += 1
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                u, v = x + dx, y + dy
                if 0 <= u < X and 0 <= v < Y and not walls[m, u, v] and dist[u, v] < 0:
                    dist[u, v] = dist[x, y] + 1
                    qx[tail], qy[tail] = u, v
                    tail += 1
        here = dist[sx, sy]
        b = 0
        for a in range(4):
            d = dist[sx + step_xy[i, a, 0], sy + step_xy[i, a, 1]]
            if here > 0 and 0 <= d < here:
                b |= 1 << a
        out[i] = b
        way[i] = here
    return out, way


def _window_bfs_py(free, t, step_xy, r, cut):
    N, K, D, _ = free.shape
    out = np.zeros((N, K), np.uint8)
    way = np.zeros((N, K), np.int64)
    dist = np.empty((D, D), np.int64)
    qx = np.empty(D * D, np.int64)
    qy = np.empty(D * D, np.int64)
    big = D * D + cut
    for n in range(N):
        for k in range(K):
            dist[:, :] = big
            dist[t[n, k, 0], t[n, k, 1]] = 0
            qx[0], qy[0] = t[n, k, 0], t[n, k, 1]
            head, tail = 0, 1
            while head < tail:
                x, y = qx[head], qy[head]
                head += 1
                d = dist[x, y]
                if d >= cut:
                    continue
                for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    u, v = x + dx, y + dy
                    if 0 <= u < D and 0 <= v < D and free[n, k, u, v] and dist[u, v] > d + 1:
                        dist[u, v] = d + 1
                        qx[tail], qy[tail] = u, v
                        tail += 1
            here = dist[r, r]
            b = 0
            for a in range(4):
                if dist[r + step_xy[n, k, a, 0], r + step_xy[n, k, a, 1]] < here:
                    b |= 1 << a
            out[n, k] = b
            way[n, k] = here
    return out, way


try:
    from numba import njit

    _NUMBA = True
except ImportError:  # pragma: no cover - machines without the [fast] extra
    _NUMBA = False
_KERNEL = None
_MAP_KERNEL = None


def _window_bfs_nb():
    global _KERNEL
    if _KERNEL is None:
        _KERNEL = njit(cache=True)(_window_bfs_py)
    return _KERNEL


def _map_bfs_nb():
    global _MAP_KERNEL
    if _MAP_KERNEL is None:
        _MAP_KERNEL = njit(cache=True)(_map_bfs_py)
    return _MAP_KERNEL


def unpack_steps(bits: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` float32 the moves' bits of :func:`path_steps`."""
    return ((bits[..., None].long() >> torch.arange(4, device=bits.device)) & 1).float()
