"""The task: what the agents must do and under which rules, the same for every method.

A :class:`TaskConfig` is everything an environment needs (and nothing a learner needs): the world (one
map, or the layout every map of a distribution shares), the distribution of maps when there is one,
the rewards, the step limit, the blocking and ROI-border rules, and the observation. Every method
nests one (``TrainConfig.task``, ``DQNConfig.task``), and :meth:`FormationEnv.from_config
<swarmq_torch.envs.formation.FormationEnv.from_config>` builds an env from one and nothing else.

A method may leave two things to itself: the reward scheme that ``rewards`` overrides (the paper's
schemes differ between SQL and the decomposed methods) and the ROI border (``None``: the method's
default). :meth:`TaskConfig.resolved` fills them in, so the task a run writes down is complete.

Kinds: ``form`` (phase 1 of formation control, the paper's task: every agent takes a target of the
formation in the region of interest) and ``move`` (phase 2: the formed formation travels to a goal
region and arrives formed, :mod:`swarmq_torch.sim.moving`). A ``move`` task's maps are moving-task
maps (:class:`~swarmq_torch.sim.moving.MoveMap`): with ``maps`` the distribution draws the worlds (the
training pool, the held-out set) and each is made a moving-task map with its goal region cleared
(a world whose slots cannot be reached is skipped and the next seed taken); the named sets of
:data:`~swarmq_torch.sim.moving.MOVE_SETS` and the map families serve as evaluation sets. Its rewards
are ``move``'s weights (``rewards`` is not read), its observation is the local view plus the slot
and goal offsets, and its actions add stay. The deep methods learn it (``swarmq train --task
move``); the tabular ones are refused, naming ``task.kind`` (its tabular learner is ``sql-move``,
``swarmq evaluate --task move --policy sql-move``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from swarmq_torch.config import (
    Bool,
    Choice,
    ConfigBase,
    ConfigError,
    Int,
    Nested,
    Table,
    checked,
    from_dict,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.sim.dynamics import ROI_BORDERS, RewardScheme, sql_rewards
from swarmq_torch.sim.families import FAMILIES
from swarmq_torch.sim.maps import MapDistribution, family_names
from swarmq_torch.sim.metrics import EVAL_METRICS
from swarmq_torch.sim.moving import MOVE_METRICS, N_MOVE_ACTIONS, MoveConfig, move_features
from swarmq_torch.sim.observations import OBS_KINDS, observation_size
from swarmq_torch.sim.paths import MAX_GIVE_WAY
from swarmq_torch.sim.world import N_ACTIONS, World, WorldConfig, make_world

TASK_KINDS = ("form", "move")
#: Which target ``task.target_path`` and the shaping lead an agent to (``TaskConfig.path_to``).
PATH_TARGETS = ("nearest", "assigned")
#: What the target path's BFS treats as walls besides the obstacles (``TaskConfig.path_walls``).
PATH_WALLS = ("none", "finished", "planner")
#: Named map sets of ``swarmq evaluate --maps`` (besides a PATH of map files).
MAP_SETS = ("heldout", "train", "paper")


@dataclass
class TaskConfig(ConfigBase):
    """One task. Defaults: the paper's Section V (50 x 50, 16 agents in a box, 5 % obstacles, 1000
    steps)."""

    kind: str = checked("form", Choice(choices=TASK_KINDS))
    """form: every agent takes a target of the formation in the ROI (the paper's task) | move: the
    formed formation travels to the goal region of ``move`` (deep methods; docs/moving.md)."""
    world: WorldConfig = checked(check=Nested(WorldConfig, "world fields"), factory=WorldConfig)
    """The map (grid, base, ROI, formation, obstacles); with ``maps``, the layout every map shares
    (its obstacles are drawn by the distribution)."""
    maps: MapDistribution | None = checked(
        None, Nested(MapDistribution, "map-distribution fields", optional=True)
    )
    """A distribution of maps (a seeded generator with a training pool and a held-out set, maps.py),
    or None: the one world of ``world``."""
    move: MoveConfig | None = checked(None, Nested(MoveConfig, "move fields", optional=True))
    """kind=move: where the formation goes (None: MoveConfig's defaults, the grid's left edge)."""
    rewards: dict | None = checked(None, Table(optional=True))
    """Overrides of the method's reward scheme (keys of RewardScheme: collision, target, roi, step,
    team_success, team_fail_on_target, team_fail_off_target, bonus)."""
    max_steps: int = checked(1000, Int(1))
    """phi, the step limit of an episode (Algorithm 1's ``while phi < phi_max`` read as 1000 steps)."""
    agent_blocking: bool = checked(False, Bool())
    """Agents block each other (a move onto a cell held by another agent is a collision; the paper
    names no agent-agent collisions)."""
    roi_border: str | None = checked(None, Choice(optional=True, choices=ROI_BORDERS))
    """free | wall: may an agent inside the ROI step out (None: the method's default, wall for the
    decomposed methods, free otherwise)."""
    obs: str = checked("local", Choice(choices=OBS_KINDS))
    """The observation of the env, for networks: local | coords | cell (docs/world.md). The tabular
    methods read the cell index whatever it is."""
    view_radius: int = checked(5, Int(1, 64))
    """r of the local view, (2r+1) x (2r+1) cells."""
    target_path: bool = checked(False, Bool())
    """kind=form: append to the observation 4 numbers, one per move, 1 where the move lowers the
    BFS distance to the nearest free target (a planner feature, the direction of a shortest path,
    as POGEMA's Follower uses; ``("agents", "target_step")``; docs/dqn.md)."""
    last_move: bool = checked(False, Bool())
    """kind=form: append to the observation the agent's move of the last step (one-hot of 4, all 0
    at an episode's start; ``("agents", "last_move")``): a one-step memory, against greedy loops."""
    revisit_window: int = checked(0, Int(0, 1024))
    """kind=form: the env keeps the cells each agent left in its last N moves and reports how many
    of them are its current cell (``("agents", "revisits")``, not part of the observation; a step
    without a move adds nothing; 0: off). A loop detector: the deep runs' loop escape (``swarmq
    evaluate --loop-escape``) reads it."""
    give_way: int = checked(0, Int(0, MAX_GIVE_WAY))
    """kind=form, with ``agent_blocking``: an acting rule (``swarmq evaluate --give-way P``; a deep
    run with ``action_mask`` may also train with it, where it shapes the behaviour, not the TD
    target; tabular training refuses it): an agent that chose a move onto a cell another agent held
    P steps in a row has those moves masked out of its ``action_mask`` (so it steps aside: the
    planner's patience, ``sim.paths``). 0: off. A run's evaluation acts with the rules its request
    gives only, whatever the run trained with."""
    path_to: str = checked("nearest", Choice(choices=PATH_TARGETS))
    """kind=form: the target the target path and the deep methods' shaping lead an agent to:
    nearest (its nearest free target) | assigned (its target in the bottleneck assignment of the
    unfinished agents to the free targets on BFS distances, the planner's rule, recomputed whenever
    a target is taken; part of the env state, ``("agents", "assigned")``; docs/dqn.md)."""
    path_walls: str = checked("none", Choice(choices=PATH_WALLS))
    """kind=form: what the BFS of the target path, the shaping and the assignment (``path_to``)
    treats as walls besides the obstacles: none | finished (the agents on their targets, which
    never move again: with ``agent_blocking`` they block for good, so the path goes round them)
    | planner (the planner's distances: the finished agents, and the other free targets where a
    path can avoid them, since a path over one takes it). Except with none, the path's moves and
    distance are part of the env state, computed as targets are taken (docs/dqn.md)."""

    def __post_init__(self) -> None:
        validate_fields(self)
        self.reward_scheme()  # validates the keys and values of rewards
        if self.move is not None and self.kind != "move":
            raise _err("move", f"a move table is for kind=move, not kind={self.kind}")
        if self.kind == "move" and self.obs != "local":
            raise _err("obs", f"kind=move observes the local view and the slot and goal offsets; "
                              f"got obs={self.obs!r}")  # fmt: skip
        if self.kind == "move" and self.target_path:
            raise _err("target_path", "kind=move has its own path feature (move.guide_path)")
        if self.kind == "move" and self.last_move:
            raise _err("last_move", "is for kind=form (the moving task's env keeps no last move)")
        if self.kind == "move" and self.revisit_window:
            raise _err(
                "revisit_window", "is for kind=form (the moving task's env keeps no history)"
            )
        if self.kind == "move" and self.give_way:
            raise _err("give_way", "is for kind=form (the moving task's env has no give-way rule)")
        if self.give_way and not self.agent_blocking:
            raise _err("give_way", "without agent_blocking no agent holds a cell against another")
        if self.kind == "move" and self.path_to != "nearest":
            raise _err("path_to", "is for kind=form (the moving task leads each agent to its slot)")
        if self.kind == "move" and self.path_walls != "none":
            raise _err("path_walls", "is for kind=form (the moving task has its own guide)")
        if self.kind == "move" and self.roi_border == "wall":
            raise _err("roi_border", "kind=move: the formation leaves the ROI; wall cannot hold")
        if self.maps is not None and self.maps.families:
            self._check_families()
        if self.maps is not None and self.world._map_rows() is not None:
            raise _err(
                "maps",
                "a distribution draws its own obstacles; give world without obstacle_map or "
                "ascii_map (or maps = None for that one map)",
            )

    def _check_families(self) -> None:
        """The families trained on have the task's layout (their maps are the task's worlds)."""
        if self.kind != "form":
            raise _err("maps.families", f"kind={self.kind} draws its own maps; a mixture of "
                                        "families is for kind=form")  # fmt: skip
        shape = lambda w: (w.width, w.height, w.agents)  # noqa: E731
        for name in family_names(self.maps):
            if shape(FAMILIES[name].layout) != shape(self.world):
                w, h, k = shape(FAMILIES[name].layout)
                raise _err("maps.families", f"{name!r} has {w} x {h} maps with {k} agents; the "
                                            f"task's world is {self.world.width} x "
                                            f"{self.world.height} with {self.world.agents}")  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict, prefix: str = "task") -> TaskConfig:
        return from_dict(cls, d, prefix)

    def reward_scheme(self, base: RewardScheme | None = None) -> RewardScheme:
        """``base`` (default: SQL's scheme) with ``rewards`` laid over it."""
        d = dataclasses.asdict(base or sql_rewards())
        d.update(self.rewards or {})
        return from_dict(RewardScheme, d, "rewards")

    def resolved(self, base: RewardScheme, roi_border: str) -> TaskConfig:
        """The same task with every reward written out (``base`` under the overrides) and the ROI
        border decided (``roi_border`` where the task leaves it to the method)."""
        return dataclasses.replace(
            self,
            rewards=dataclasses.asdict(self.reward_scheme(base)),
            roi_border=self.roi_border or roi_border,
        )

    def make_world(self, seed: int | None = None) -> World:
        """The world of ``world`` (``seed`` replaces ``world.seed``); errors name the ``world.``
        field."""
        try:
            return make_world(self.world, seed=seed)
        except ConfigError as e:
            raise e.within("world") from None

    @property
    def n_actions(self) -> int:
        """Actions per agent: the four moves, and stay for kind=move."""
        return N_MOVE_ACTIONS if self.kind == "move" else N_ACTIONS

    @property
    def metrics(self) -> tuple[str, ...]:
        """The per-map metrics of an episode of this task."""
        return MOVE_METRICS if self.kind == "move" else EVAL_METRICS

    def observation_size(self, world: World) -> int:
        """F, the features of one agent's observation on maps of ``world``'s shape."""
        F = observation_size(self.obs, world.n_states, world.n_agents, self.view_radius)
        if self.kind == "move":
            return F + move_features(self.move)
        return F + N_ACTIONS * (int(self.target_path) + int(self.last_move))

    def train_pool(self) -> list:
        """The distribution's training pool, ``World``s (kind=form) or ``MoveMap``s (kind=move;
        errors name the ``task.`` field)."""
        from swarmq_torch.sim import maps

        try:
            if self.kind == "move":
                return self._move_split("train", self.maps.n_train)
            return maps.train_maps(self.world, self.maps)
        except ConfigError as e:
            raise e.within("task") from None

    def _move_split(self, split: str, n: int) -> list:
        """The first ``n`` worlds of the distribution's ``split`` (train or heldout) that the
        formation can move across, as moving-task maps (goal region cleared)."""
        from swarmq_torch.sim import maps, moving

        d = self.maps
        if d is None:
            raise _err("maps", f"{split!r} needs a distribution of maps (task.maps)")
        if split == "train":
            rng = (d.density_min, d.density_max)
            seed = lambda i: maps.train_seed(d.seed, i)  # noqa: E731
        else:
            rng, seed = d.heldout_range(), maps.heldout_seed
        draw = lambda i: maps.make_map(self.world, seed(i), rng, False)  # noqa: E731
        return moving.first_movable(draw, n, self.move or MoveConfig(), "areas", f"{split} maps")

    def _move_set(self, name: str, n: int | None) -> list:
        from swarmq_torch.sim import families, maps, moving

        move = self.move or MoveConfig()
        if name in ("heldout", "train"):
            default = 100 if name == "heldout" or self.maps is None else self.maps.n_train
            return self._move_split(name, default if n is None else n)
        if name.partition(":")[0] in (*moving.MOVE_SETS, *families.FAMILIES):
            return moving.move_maps(name, 100 if n is None else n, move)
        found = [maps.paper_map()] if name == "paper" else maps.load_maps(name)
        return [moving.move_map(w, move, "areas") for w in found[:n]]

    def map_set(self, name: str, n: int | None = None) -> list[World]:
        """The maps of ``name``: ``heldout`` (the distribution's held-out set, 100 by default),
        ``train`` (its training pool), ``paper`` (the paper's map), a map family ``NAME[:SPLIT]``
        (:mod:`~swarmq_torch.sim.families`, 100 by default), or a PATH of map files
        (:func:`~swarmq_torch.sim.maps.load_maps`); the first ``n``. For kind=move, the same names
        give moving-task maps, and the sets of :data:`~swarmq_torch.sim.moving.MOVE_SETS` too."""
        from swarmq_torch.sim import families, maps

        if self.kind == "move":
            return self._move_set(name, n)

        if families.parse_set(name) is not None:
            return families.family_maps(name, n)
        if name in ("heldout", "train") and self.maps is None:
            raise _err("maps", f"{name!r} needs a distribution of maps (task.maps)")
        try:
            if name == "heldout":
                return maps.heldout_maps(self.world, self.maps, 100 if n is None else n)
            if name == "train":
                m = self.maps.n_train
                return maps.train_maps(self.world, self.maps, m if n is None else min(n, m))
        except ConfigError as e:
            raise e.within("task") from None
        if name == "paper":
            return [maps.paper_map()]
        found = maps.load_maps(name)
        return found if n is None else found[:n]
