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
region and arrives formed, :mod:`swarmq_torch.sim.moving`; its baselines run through ``swarmq
evaluate --task move``, and no learner takes it yet: a run of it is refused, naming ``task.kind``).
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
from swarmq_torch.sim.maps import MapDistribution
from swarmq_torch.sim.moving import MoveConfig
from swarmq_torch.sim.observations import OBS_KINDS
from swarmq_torch.sim.world import World, WorldConfig, make_world

TASK_KINDS = ("form", "move")
#: Named map sets of ``swarmq evaluate --maps`` (besides a PATH of map files).
MAP_SETS = ("heldout", "train", "paper")


@dataclass
class TaskConfig(ConfigBase):
    """One task. Defaults: the paper's Section V (50 x 50, 16 agents in a box, 5 % obstacles, 1000
    steps)."""

    kind: str = checked("form", Choice(choices=TASK_KINDS))
    """form: every agent takes a target of the formation in the ROI (the paper's task) | move: the
    formed formation travels to the goal region of ``move`` (no learner yet; docs/moving.md)."""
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

    def __post_init__(self) -> None:
        validate_fields(self)
        self.reward_scheme()  # validates the keys and values of rewards
        if self.move is not None and self.kind != "move":
            raise _err("move", f"a move table is for kind=move, not kind={self.kind}")
        if self.maps is not None and self.world._map_rows() is not None:
            raise _err(
                "maps",
                "a distribution draws its own obstacles; give world without obstacle_map or "
                "ascii_map (or maps = None for that one map)",
            )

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

    def train_pool(self) -> list[World]:
        """The distribution's training pool (errors name the ``task.`` field)."""
        from swarmq_torch.sim import maps

        try:
            return maps.train_maps(self.world, self.maps)
        except ConfigError as e:
            raise e.within("task") from None

    def map_set(self, name: str, n: int | None = None) -> list[World]:
        """The maps of ``name``: ``heldout`` (the distribution's held-out set, 100 by default),
        ``train`` (its training pool), ``paper`` (the paper's map), a map family ``NAME[:SPLIT]``
        (:mod:`~swarmq_torch.sim.families`, 100 by default), or a PATH of map files
        (:func:`~swarmq_torch.sim.maps.load_maps`); the first ``n``."""
        from swarmq_torch.sim import families, maps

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
