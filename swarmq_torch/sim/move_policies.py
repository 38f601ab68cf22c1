"""Baselines of the moving task (``swarmq evaluate --task move --policy shortest|leader``), each a
``make(maps, tables) -> policy(pos, t)`` for :func:`swarmq_torch.envs.moving.run_episodes`.

* ``shortest``: every agent follows a shortest path to its own goal slot and waits there; the
  formation is ignored, so its makespan is the floor (without blocking, exactly the largest BFS
  distance from a slot to its goal slot) and its deviation is what ignoring the formation costs.
* ``leader``: leader-follower in the spirit of SWARM-MAPF's first phase (Li et al., AAMAS 2020). The
  leader is the agent whose slot is nearest the slots' centroid (L1; the lowest index on ties). Its
  path is the cheapest where a step costs 1 plus ``CLEARANCE`` per slot that would be a wall (or
  off the grid) with the leader there: the formation passes whole where it can, and squeezes
  through where it must. Each step every follower descends the BFS field of its slot around the
  leader's next cell (a slot in a wall is a field's source all the same, so the follower comes next
  to it; once the leader is home those slots are the goal slots). The leader waits while a follower
  is more than ``SLACK`` steps from the slot it aimed at, at most ``WAIT_MAX`` steps in a row and
  then ``WAIT_MAX`` moves before it waits again.

Moves are chosen by :func:`swarmq_torch.sim.paths.choose` (lowest cost, lowest action on ties, the
blocking rule's patience); standing still costs more than any move along the path except on the goal.
The leader's own step is :func:`leader_move`, the cheapest step of its weighted path (entry cost plus
cost-to-go; before 2026-12-16 it took the lowest cost-to-go alone, which is not the cheapest path
where a neighbour's entry costs differ).
"""

from __future__ import annotations

import heapq

import numpy as np
import torch

from swarmq_torch.sim import paths
from swarmq_torch.sim.bounds import bfs_fields
from swarmq_torch.sim.move_route import RouteConfig, as_field, learn_routes, route_costs
from swarmq_torch.sim.moving import STAY, stage_distances

SLACK = 2
WAIT_MAX = 3
#: The weight of a slot that would be a wall, against one step, on the leader's path.
CLEARANCE = 4
MOVE_POLICIES = ("shortest", "leader", "sql-move", "guided")


def moves5(tables) -> torch.Tensor:
    """``[M, S, 5]`` the cell after each action, stay (4) included."""
    M, S, _ = tables.next_state.shape
    stay = torch.arange(S).expand(M, S)[..., None]
    return torch.cat([tables.next_state.cpu(), stay], -1)


def _stage_fields(maps) -> torch.Tensor:
    """``[B, n, K, S]`` the BFS distance of every cell to agent ``k``'s slot of stage ``i``."""
    return torch.from_numpy(stage_distances(maps)).long()


def _field_cost(field, nxt, pos, home) -> tuple[torch.Tensor, torch.Tensor]:
    """Costs ``[B, K, 5]`` of descending ``field`` ``[B, K, S]``, and the distance now ``[B, K]``:
    twice the distance after a move; a move that collides costs more than waiting; waiting costs
    nothing on the goal and more than a step aside elsewhere."""
    here = torch.gather(field, 2, pos[..., None])[..., 0]
    cost = 2 * torch.gather(field, 2, nxt)
    collide = nxt[..., :4] == pos[..., None]
    cost[..., :4] = torch.where(collide, 2 * here[..., None] + 4, cost[..., :4])
    cost[..., STAY] = torch.where(home, 0, 2 * here + 3)
    return cost, here


class _Descent:
    """Shared state of a policy that walks distance fields: moves, blocking, wait counters."""

    def __init__(self, maps, tables):
        self.tables = tables
        self.moves5 = moves5(tables)
        self.G = _stage_fields(maps)  # [B, n, K, S]
        B, K = tables.starts.shape
        self.b = torch.arange(B)
        self.mi = self.b[:, None].expand(B, K)
        H = tables.height
        self.goals = torch.as_tensor(np.stack([m.stages[..., 0] * H + m.stages[..., 1]
                                               for m in maps]))  # fmt: skip  # [B, n, K]
        self.waited = torch.zeros(B, K, dtype=torch.int64)

    def now(self, stage) -> tuple[torch.Tensor, torch.Tensor]:
        """The fields ``[B, K, S]`` and slots ``[B, K]`` of each world's current stage."""
        return self.G[self.b, stage], self.goals[self.b, stage]

    def pick(self, cost, here, nxt, pos) -> torch.Tensor:
        held = paths.held_cells(nxt, pos) if self.tables.agent_blocking else None
        action, self.waited = paths.choose(cost, here, held, self.waited)
        return action


def shortest(maps, tables):
    d = _Descent(maps, tables)

    def act(pos, t, stage):
        nxt = d.moves5[d.mi, pos]
        G, goal = d.now(stage)
        cost, here = _field_cost(G, nxt, pos, pos == goal)
        return d.pick(cost, here, nxt, pos)

    return act


def leader_frame(maps, H):
    """Per map: the leader, the slots relative to it ``[B, K, 2]``, and ``clash`` ``[B, S]``: the
    slots that would be walls (or off the grid) with the leader on each cell."""
    leaders, rels, clashes = [], [], []
    for m in maps:
        off = m.offsets
        L = int(np.argmin(np.abs(off - off.mean(0)).sum(1)))
        rel = off - off[L]
        w = m.world
        W = w.width
        clash = np.zeros((W, H), dtype=np.int64)
        for dx, dy in rel:
            xs, ys = np.arange(W) + dx, np.arange(H) + dy
            okx, oky = (xs >= 0) & (xs < W), (ys >= 0) & (ys < H)
            bad = np.ones((W, H), dtype=bool)
            bad[np.ix_(okx, oky)] = w.obstacles[np.ix_(xs[okx], ys[oky])]
            clash += bad
        leaders.append(L)
        rels.append(rel)
        clashes.append(torch.from_numpy(clash.reshape(-1)))
    return torch.tensor(leaders), torch.as_tensor(np.stack(rels)), torch.stack(clashes)


def planned_field(maps, tables, L, clash) -> torch.Tensor:
    """``[B, n, S]`` the leader's distance field to its slot of each stage: the cheapest path where
    a step onto cell ``c`` costs ``1 + CLEARANCE * clash(c)``, so the path keeps the formation clear
    where it can."""
    W, H = tables.width, tables.height
    return torch.stack([torch.stack([
        torch.from_numpy(_dijkstra(m.world.obstacles, (1 + CLEARANCE * clash[i]).reshape(W, H).numpy(),
                                   tuple(cells[int(L[i])])))
        for cells in m.stages]) for i, m in enumerate(maps)])  # fmt: skip


def _dijkstra(obst: np.ndarray, cost: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """``[S]`` the cheapest cost from every cell to ``goal`` when entering cell ``c`` costs
    ``cost[c]`` (walls never entered; unreachable: a cost above every path)."""
    W, H = obst.shape
    big = int(cost.sum()) + 1
    dist = np.full((W, H), big, dtype=np.int64)
    dist[goal] = 0
    heap = [(0, goal)]
    while heap:
        d, (x, y) = heapq.heappop(heap)
        if d > dist[x, y]:
            continue
        for nx, ny in ((x, y + 1), (x, y - 1), (x - 1, y), (x + 1, y)):
            # Walking from (nx, ny) to (x, y) enters (x, y): the cost of the cell stepped onto.
            if 0 <= nx < W and 0 <= ny < H and not obst[nx, ny]:
                nd = d + int(cost[x, y])
                if nd < dist[nx, ny]:
                    dist[nx, ny] = nd
                    heapq.heappush(heap, (nd, (nx, ny)))
    return dist.reshape(-1)


def leader(maps, tables):
    return follow_leader(maps, tables, planned_field)


def follow_leader(maps, tables, leader_field):
    """The leader-follower rule (module docstring) with the leader descending ``leader_field(maps,
    tables, L, clash) -> [B, n, S]``, a field per stage (``planned_field``: the ``leader``
    baseline)."""
    d = _Descent(maps, tables)
    H, W = tables.height, tables.width
    L, rel, clash = leader_frame(maps, H)
    FL = leader_field(maps, tables, L, clash)
    tau = 1 + CLEARANCE * clash  # [B, S] what entering each cell costs the leader's path
    B, K = tables.starts.shape
    b = torch.arange(B)
    obst = np.stack([m.world.obstacles for m in maps])
    lwait = torch.zeros(B, dtype=torch.int64)  # > 0: waits in a row; < 0: moves left before a wait
    is_l = torch.zeros(B, K, dtype=torch.bool)
    is_l[b, L] = True
    aimed = [None]  # the fields the followers descended at the last step

    def act(pos, t, stage):
        nonlocal lwait
        nxt = d.moves5[d.mi, pos]  # [B, K, 5]
        # The leader descends its field, and waits while a follower lags behind the slot it aimed
        # at (its distance from it now).
        pl, nl5 = pos[b, L], nxt[b, L]
        _, goal = d.now(stage)
        lhome = (pos == goal)[b, L]
        aL = leader_move(FL[b, stage], tau, nl5, pl, lhome)
        if aimed[0] is not None:
            lag = torch.gather(aimed[0], 2, pos[..., None])[..., 0]
            wait = (lag.amax(1) > SLACK) & (lwait >= 0) & ~lhome
            aL = torch.where(wait, STAY, aL)
            lwait = torch.where(wait, lwait + 1, torch.clamp(lwait + 1, max=0))
            lwait = torch.where(lwait >= WAIT_MAX, -WAIT_MAX, lwait)
        # Followers descend the field of their slot around the leader's next cell.
        slot = slots_around(nl5[b, aL], rel, H, W)  # [B, K, 2]
        field = torch.from_numpy(bfs_fields(obst, slot.numpy())).long()  # [B, K, S]
        aimed[0] = field
        cost, here = _field_cost(field, nxt, pos, pos == slot[..., 0] * H + slot[..., 1])
        lead = torch.full((B, K, 5), paths.RULED_OUT, dtype=torch.int64)
        lead[b, L, aL] = 0
        cost = torch.where(is_l[..., None], lead, cost)
        return d.pick(cost, here, nxt, pos)

    return act


def leader_move(field, tau, nxt5, pos, home) -> torch.Tensor:
    """``[B]`` the leader's action: down ``field`` ``[B, S]`` (a cost-to-go under the entry costs
    ``tau`` ``[B, S]``), the move whose entry cost plus cost-to-go after it is lowest, the lowest
    action on ties (on a path that the field's costs make cheapest, every step is such a move);
    ``nxt5`` ``[B, 5]`` the cells after each action from ``pos`` ``[B]``; stay at ``home``."""
    after = torch.gather(field, 1, nxt5) + torch.gather(tau, 1, nxt5)
    top = int(after.max()) + 1
    after[:, :4] = torch.where(nxt5[:, :4] == pos[:, None], top, after[:, :4])
    after[:, STAY] = torch.where(home, -1, top + 1)
    return after.argmin(-1)


def slots_around(cell: torch.Tensor, rel: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``[B, K, 2]`` the slots around the leader at ``cell`` ``[B]``, clamped into the grid."""
    xy = torch.stack([cell // H, cell % H], -1)[:, None] + rel
    return torch.stack([xy[..., 0].clamp(0, W - 1), xy[..., 1].clamp(0, H - 1)], -1)


class GuidedFollower:
    """``guided``: every agent descends the BFS field of its guided slot (``move.guide="route"``,
    :mod:`~swarmq_torch.sim.move_guide`), the leader too: the guide's reference with the planner's
    follower rule, so what a learner that follows the guide can reach. ``bind(env)`` reads the
    env's guide."""

    def bind(self, env):
        if not getattr(env, "guided", False):
            raise ValueError("policy guided: the env needs move.guide='route'")
        d = _Descent(env.maps, env.tables)
        obst = np.stack([m.world.obstacles for m in env.maps])
        H = env.tables.height

        def act(pos, t, stage):
            nxt = d.moves5[d.mi, pos]
            slot = env.guided_slots(env.map_idx, env.obs_state()).cpu()  # [B, K, 2]
            field = torch.from_numpy(bfs_fields(obst, slot.numpy())).long()
            cost, here = _field_cost(field, nxt, pos, pos == slot[..., 0] * H + slot[..., 1])
            return d.pick(cost, here, nxt, pos)

        return act


def learned_field(cfg):
    """``leader_field`` of ``sql-move``: the route learned on every map by
    :func:`~swarmq_torch.sim.move_route.learn_routes` (``cfg``, a ``RouteConfig``)."""

    def field(maps, tables, L, clash):
        B, K = tables.starts.shape
        H = tables.height
        b = torch.arange(B)
        cells = torch.as_tensor(np.stack([m.stages[..., 0] * H + m.stages[..., 1] for m in maps]))
        lead = cells[b, :, L]  # [B, n] the leader's slot of each stage
        start = tables.starts[b, L].cpu()
        tau = route_costs(clash, CLEARANCE)
        fields = []
        for i in range(lead.shape[1]):  # stage i's route runs from the leader's slot of stage i-1
            out = learn_routes(tables.next_state.cpu(), tau, start, lead[:, i], K, L, cfg, stream=i)
            fields.append(as_field(out["Q"], lead[:, i]))
            start = lead[:, i]
        return torch.stack(fields, 1)

    return field


def sql_move(cfg=None):
    """The ``sql-move`` policy maker: the leader-follower rule on a route learned per map."""
    cfg = cfg or RouteConfig()
    return lambda maps, tables: follow_leader(maps, tables, learned_field(cfg))


POLICY_MAKERS = {"shortest": shortest, "leader": leader, "sql-move": sql_move(),
                 "guided": GuidedFollower()}  # fmt: skip


def policy_move(name: str, move):
    """The ``MoveConfig`` policy ``name`` runs under: ``move``, with the guide on for ``guided``
    (it follows the guide's reference)."""
    import dataclasses

    return dataclasses.replace(move, guide="route") if name == "guided" else move


def policy_maker(name: str, route: dict | None = None):
    """``(make, route)``: the maker of policy ``name`` (``POLICY_MAKERS``; ``sql-move`` built from
    ``route``, fields of :class:`~swarmq_torch.sim.move_route.RouteConfig` over its defaults) and
    the route config used as a dict (None for the other policies). Errors name ``policy`` or
    ``route``."""
    import dataclasses

    from swarmq_torch.config import err, from_dict

    if name not in POLICY_MAKERS:
        raise err("policy", f"{name!r} is no policy of the move task; policies: "
                            f"{', '.join(POLICY_MAKERS)}")  # fmt: skip
    if name != "sql-move":
        if route is not None and set(route) - {"seed", "sharing"}:
            raise err("route", f"applies to sql-move only, not to {name}")
        return POLICY_MAKERS[name], None
    cfg = from_dict(RouteConfig, {**dataclasses.asdict(RouteConfig()), **(route or {})}, "route")
    return sql_move(cfg), dataclasses.asdict(cfg)
