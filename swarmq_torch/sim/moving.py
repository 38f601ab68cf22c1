"""The moving-formation task (phase 2 of formation control): a formed formation travels to a goal
region across obstacles and must arrive formed.

**The task.** Agent ``k`` holds slot ``k`` of the formation: at the start it stands on target ``k`` of
the ROI (the formation formed, ``start="formed"``), and it must reach its goal slot, target ``k``
moved by the shift that takes the ROI to the goal region (``goal_x``, ``goal_y``: the region's
lower-left corner; by default the grid's left edge at the ROI's height, across the whole map).
Slots are fixed (an agent never swaps slots). The episode succeeds when every agent is on its goal
slot at one step; it ends then or at the step limit. Moves follow the world's rules
(:func:`swarmq_torch.sim.dynamics.step`: a move into a wall or off the grid stays, agents block each
other with ``agent_blocking``), with a fifth action, 4 = stay, since waiting is part of keeping a
formation; no target is taken in this phase.

**Formation deviation** (after Li et al., AAMAS 2020, who measure how far the agents' locations are
from the desired formation placed where it fits them best): with ``p_k`` agent ``k``'s cell and
``o_k`` its slot's offset (target ``k`` minus target 0),

    D = min over translations v of  sum_k |p_k - (v + o_k)|_1,

which splits into x and y and is attained at the coordinate-wise median of ``p_k - o_k`` (any point
between the two middle values for an even K; the value is the same). ``D = 0`` exactly when the
agents are the formation, translated. It is computed after every step.

**Episode metrics** (per map): ``success_rate``; ``makespan``, the step at which the last agent
arrives (the step limit on a failure); ``sum_of_costs``, the agents' arrival times summed (the step
from which each stays on its goal slot, MAPF's convention; ``K`` times the limit on a failure);
``formation_deviation`` (its mean over the steps) and ``max_deviation``; ``exact_share``, the share of steps with
``D = 0``; ``moves``, cells changed summed over agents.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from swarmq_torch.config import (
    Bool,
    Choice,
    Float,
    Int,
    Points,
    checked,
    from_dict,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.sim.bounds import bfs_fields
from swarmq_torch.sim.world import MAX_SIDE, World, WorldConfig, layout_on

STAY = 4
N_MOVE_ACTIONS = 5
MOVE_STARTS = ("formed", "base")
MOVE_GUIDES = ("none", "route")
#: How the guide measures an agent's lag from its guided slot (``MoveConfig.guide_lag``).
GUIDE_LAGS = ("l1", "way", "map")
GUIDE_REACHES = ("window", "map")
#: MoveConfig's fields that decide the maps (the stages' regions and the starts).
MOVE_MAP_FIELDS = ("goal_x", "goal_y", "start", "waypoints")
#: Features the moving task's observation adds after the local view: slot_offset and goal_offset
#: (and guide_offset, 2 more, with ``guide="route"``: :func:`move_features`).
MOVE_FEATURES = 4
MOVE_METRICS = ("success_rate", "makespan", "sum_of_costs", "formation_deviation", "max_deviation",
                "exact_share", "moves", "stages_done")  # fmt: skip


@dataclass
class MoveConfig:
    """Where the formation goes (the task's ``move`` table)."""

    goal_x: int | None = checked(None, Int(0, MAX_SIDE, optional=True))
    """x of the goal region's lower-left corner (the region has the ROI's size); None: 0."""
    goal_y: int | None = checked(None, Int(0, MAX_SIDE, optional=True))
    """y of that corner; None: the ROI's own y."""
    start: str = checked("formed", Choice(choices=MOVE_STARTS))
    """formed: the agents start on their slots in the ROI (phase 2 alone) | base: they start in the
    base and form the formation in the ROI first (phase 1, agent k to target k), then move."""
    waypoints: list | None = checked(None, Points(optional=True))
    """Regions to pass through formed, in order, before the goal: each a lower-left corner [x, y]
    of a region of the ROI's size (None: none)."""
    step_reward: float = checked(-1.0, Float())
    """The env's reward, per agent and step, for an agent off its goal slot."""
    deviation_reward: float = checked(-0.1, Float())
    """Per agent and step, times the formation's deviation per agent (``D / K``)."""
    success_reward: float = checked(10.0, Float())
    """Per agent, on the step the formation completes a stage (a waypoint, the ROI with
    ``start="base"``, the goal)."""
    guide: str = checked("none", Choice(choices=MOVE_GUIDES))
    """none | route: the env carries a virtual leader along the ``leader`` planner's path
    (:mod:`swarmq_torch.sim.move_guide`), and every agent observes the offset to its slot around
    it (``guide_offset``); the task and its rewards are unchanged."""
    guide_slack: int = checked(2, Int(0, 10**4))
    """guide=route: the virtual leader waits while an agent lags more than this (``guide_lag``)
    behind its slot around it."""
    guide_wait: int = checked(3, Int(0, 10**4))
    """guide=route: ... but at most this many steps in a row (then it moves one cell)."""
    guide_reward: float = checked(0.0, Float())
    """guide=route: per agent and step, times its lag (``guide_lag``) from the guided slot it was
    shown (the reward for keeping the formation on the way; 0: none)."""
    guide_lag: str = checked("l1", Choice(choices=GUIDE_LAGS))
    """guide=route: an agent's lag from its guided slot, which the reference waits on, the
    ``guide_reward`` pays and the deep methods' shaping uses as potential: ``l1`` the L1 distance;
    ``way`` the BFS way inside the local view (:func:`~swarmq_torch.sim.move_guide.window_ways`),
    which does not punish a step back round an obstacle near the slot; ``map`` the BFS way over
    the whole map (:func:`~swarmq_torch.sim.move_guide.map_ways`), which does not punish one
    anywhere."""
    guide_path: bool = checked(False, Bool())
    """guide=route: also observe, per move, whether it shortens the way to the guided slot inside
    the local view (``guide_step``, a planner feature as in POGEMA's Follower)."""
    guide_reach: str = checked("window", Choice(choices=GUIDE_REACHES))
    """guide_path: where the path feature looks for the way: ``window`` inside the local view only
    (an agent whose window holds no way sees no bit); ``map`` also over the whole map for an agent
    whose guided slot lies outside its window or whose window holds no way to it
    (:func:`~swarmq_torch.sim.move_guide.window_ways`)."""

    def __post_init__(self) -> None:
        validate_fields(self)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def map_fields(self) -> dict:
        """The fields that make a world a moving-task map (:func:`move_map`): the rest (rewards,
        the guide) change the episodes, not the maps."""
        return {k: v for k, v in self.to_dict().items() if k in MOVE_MAP_FIELDS}

    @classmethod
    def from_dict(cls, d: dict, prefix: str = "move") -> MoveConfig:
        return from_dict(cls, d, prefix)

    def goal_rect(self, world: World) -> tuple[int, int, int, int]:
        x0, y0, rw, rh = world.roi
        gx = 0 if self.goal_x is None else self.goal_x
        gy = y0 if self.goal_y is None else self.goal_y
        return _region(world, gx, gy, "move.goal_x", "the goal region")

    def stage_rects(self, world: World) -> list[tuple[int, int, int, int]]:
        """The regions the formation must fill in order: the ROI (``start="base"``), the
        waypoints, the goal region."""
        ways = [_region(world, x, y, f"move.waypoints[{i}]", f"waypoint {i}")
                for i, (x, y) in enumerate(self.waypoints or [])]  # fmt: skip
        first = [tuple(world.roi)] if self.start == "base" else []
        return [*first, *ways, self.goal_rect(world)]


def move_features(move: MoveConfig | None) -> int:
    """Features the moving task's observation adds after the local view (``MOVE_FEATURES``, and 2
    for ``guide_offset`` with ``guide="route"``, 4 more for ``guide_step`` with ``guide_path``)."""
    if move is None or move.guide == "none":
        return MOVE_FEATURES
    return MOVE_FEATURES + 2 + (4 if move.guide_path else 0)


def _region(world: World, x: int, y: int, field: str, what: str) -> tuple[int, int, int, int]:
    _, _, rw, rh = world.roi
    if x < 0 or y < 0 or x + rw > world.width or y + rh > world.height:
        raise _err(field, f"{what} ({x}, {y}, {rw}, {rh}) leaves the {world.width}x{world.height} "
                          "grid")  # fmt: skip
    return x, y, rw, rh


@dataclass(frozen=True)
class MoveMap:
    """One map of the moving task: the world (its starts are where the agents begin) and the slots
    of every stage (the regions of :meth:`MoveConfig.stage_rects`, the goal last)."""

    world: World
    stages: np.ndarray  # [n, K, 2] agent k's slot in stage i
    offsets: np.ndarray  # [K, 2] slot offsets from slot 0

    @property
    def goal(self) -> np.ndarray:
        """``[K, 2]`` the goal slots (the last stage's)."""
        return self.stages[-1]


def move_map(world: World, move: MoveConfig, clear: str = "cells") -> MoveMap:
    """``world`` as a moving-task map: its agents start on the ROI's targets (or in the base, with
    ``start="base"``), their slots in each stage are the targets shifted to that stage's region;
    ``clear`` frees those regions (``areas``) or their slots (``cells``). Refused, naming ``move``,
    when a slot cannot be reached from its agent's start."""
    slots = world.targets.astype(np.int64)
    obst = world.obstacles.copy()
    stages = []
    for x, y, rw, rh in move.stage_rects(world):
        cells = slots + np.array([x - world.roi[0], y - world.roi[1]], dtype=np.int64)
        if clear == "areas":
            obst[x : x + rw, y : y + rh] = False
        obst[cells[:, 0], cells[:, 1]] = False
        stages.append(cells)
    starts = world.starts.copy() if move.start == "base" else slots.copy()
    w = dataclasses.replace(world, obstacles=obst, starts=starts)
    H, S = w.height, w.n_states
    every = np.concatenate([starts, *stages])
    one = bfs_fields(obst[None], every[None, :1])[0, 0]  # one flood from one cell: the usual case
    if (one[every[:, 0] * H + every[:, 1]] < S).all():
        return MoveMap(w, np.stack(stages), slots - slots[0])
    k = np.arange(len(slots))
    for cells in stages:
        far = bfs_fields(obst[None], cells[None])[0][k, starts[:, 0] * H + starts[:, 1]]
        if (far >= S).any():
            raise _err("move", f"slot {cells[int(np.argmax(far >= S))].tolist()} cannot be "
                               "reached from its agent's start")  # fmt: skip
    return MoveMap(w, np.stack(stages), slots - slots[0])


# --------------------------------------------------------------------------- map sets
#: Named map sets of the moving task: the layout, obstacles anywhere outside the base, the ROI and
#: the goal region at a density uniform in MOVE_DENSITY.
MOVE_SETS = {
    "move-50-9": WorldConfig(agents=9),
    "move-50-16": WorldConfig(),
    "move-100-16": WorldConfig(width=100, height=100, agents=16),
}
MOVE_DENSITY = (0.05, 0.20)


def move_maps(spec: str, n: int, move: MoveConfig) -> list[MoveMap]:
    """The first ``n`` maps of ``spec``: ``NAME[:SPLIT]`` of :data:`MOVE_SETS` (seeded as the map
    families are, :func:`~swarmq_torch.sim.families.family_seed`), or of a phase-1 family (its maps
    with the goal region cleared as that family clears its areas; a map whose goal slots cannot be
    reached is skipped and the next one taken)."""
    from swarmq_torch.sim import families

    name, _, split = spec.partition(":")
    split = split or "heldout"
    if split not in families.SPLITS:
        raise _err("maps", f"{spec!r}: the split must be one of {', '.join(families.SPLITS)}")
    if name in MOVE_SETS:
        return [_drawn_move_map(name, split, i, move) for i in range(n)]
    if name not in families.FAMILIES:
        raise _err("maps", f"{spec!r} is no map set of the moving task; sets: "
                           f"{', '.join([*MOVE_SETS, *families.FAMILIES])}")  # fmt: skip
    clear = families.FAMILIES[name].clear
    return first_movable(lambda i: families.family_map(name, split, i), n, move, clear, spec)


def first_movable(draw, n: int, move: MoveConfig, clear: str, spec: str) -> list[MoveMap]:
    """The first ``n`` of the maps ``draw(0), draw(1), ...`` made moving-task maps (``clear`` as in
    :func:`move_map`); a map whose slots cannot be reached from the starts is skipped and the next
    one taken, up to ``10 n + 10`` draws (then refused, naming ``maps``)."""
    out, i = [], 0
    while len(out) < n and i < 10 * n + 10:
        try:
            out.append(move_map(draw(i), move, clear))
        except ValueError as e:
            if not str(e).startswith("move:"):
                raise
        i += 1
    if len(out) < n:
        raise _err("maps", f"{spec}: only {len(out)} of the first {i} maps let the formation move")
    return out


def stage_distances(maps: list[MoveMap]) -> np.ndarray:
    """``[M, n, K, S]`` int32 BFS distance from every cell to agent ``k``'s slot of stage ``i`` of
    each map (one shape; ``S`` where unreachable)."""
    obst = np.stack([m.world.obstacles for m in maps])
    n = maps[0].stages.shape[0]
    return np.stack([bfs_fields(obst, np.stack([m.stages[i] for m in maps])) for i in range(n)], 1)


def pool_worlds(pool: list) -> list[World]:
    """The worlds of a pool of maps (``World`` or ``MoveMap``)."""
    return [m.world if isinstance(m, MoveMap) else m for m in pool]


def _drawn_move_map(name: str, split: str, i: int, move: MoveConfig) -> MoveMap:
    from swarmq_torch.sim.families import family_seed, first_solvable, random_anywhere

    layout = MOVE_SETS[name]
    seed = family_seed(name, split, i)

    def make(g, attempt):
        d = float(g.uniform(*MOVE_DENSITY))
        w = layout_on(layout, random_anywhere(d)(layout, g), "areas", seed,
                      {"set": name, "split": split, "index": i, "density": round(d, 6)})  # fmt: skip
        return move_map(w, move, "areas")

    return first_solvable(seed, make, f"{name} (the formation must cross it)")


# --------------------------------------------------------------------------- the deviation
def formation_fit(xy: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(D [...], v [..., 1, 2])``: the deviation (module docstring) of positions ``xy`` ``[..., K,
    2]`` from the formation ``offsets`` ``[..., K, 2]``, and the translation ``v`` that attains it (the
    lower median of each coordinate of ``xy - offsets``), so the slots it fits are ``v + offsets``."""
    rel = (xy - offsets).to(torch.int64)
    med = rel.median(dim=-2, keepdim=True).values
    return (rel - med).abs().sum((-1, -2)), med


def formation_deviation(xy: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """``[...]`` the deviation of positions ``xy`` ``[..., K, 2]`` from the formation ``offsets``:
    the L1 distance to the best translation (:func:`formation_fit`)."""
    return formation_fit(xy, offsets)[0]


def move_rewards(move: MoveConfig, home, deviation, success, running, lag=None) -> torch.Tensor:
    """``[B, K]`` float32 rewards of one step of the moving task (:class:`MoveConfig`'s
    ``*_reward`` fields): ``step_reward`` for an agent off its goal slot, ``deviation_reward`` times
    the deviation ``[B]`` per agent (``D / K``) for every agent, ``success_reward`` for every agent
    on the step the formation completes a stage (``success``), ``guide_reward`` times each agent's
    ``lag`` ``[B, K]`` from its guided slot (with the guide); 0 in worlds not running."""
    K = home.shape[1]
    r = torch.where(home, 0.0, move.step_reward)
    if lag is not None and move.guide_reward:
        r = r + move.guide_reward * lag.float()
    r = r + (move.deviation_reward * deviation.float() / K)[:, None]
    r = r + torch.where(success, move.success_reward, 0.0)[:, None]
    return torch.where(running[:, None], r, 0.0).to(torch.float32)


def close_move_step(st, out, r, goal, running, max_steps: int, last):
    """Book one step of the moving task into the episode state ``st`` (the fields of
    :class:`~swarmq_torch.sim.episode.EpisodeState`): positions, return, collisions, moves;
    ``finished`` (and ``taken``, the slots held) is "on its slot of the stage", ``finish_step`` the
    step from which it has been there (MAPF's arrival time, 0 while away). ``last`` ``[B]``: the
    stage is the goal. Returns ``(stage done, success, end)`` ``[B]``: every agent on its slot,
    that in the last stage, and the worlds whose episode ends with this step."""
    home = out.pos == goal
    st.ret.add_(r)
    st.coll.add_(out.collided.long())
    st.ep_agent_steps.add_((out.pos != st.pos).long().sum(1))
    arrived = torch.where(home & ~st.finished, (st.step + 1)[:, None], st.finish_step)
    st.finish_step.copy_(torch.where(home, arrived, 0))
    st.pos.copy_(out.pos)
    st.finished.copy_(home)
    st.taken.copy_(home)
    st.step.add_(running.long())
    done = home.all(1) & running
    success = done & last
    return done, success, running & (success | (st.step >= max_steps))
