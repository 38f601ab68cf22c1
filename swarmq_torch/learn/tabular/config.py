"""The methods as configurations of one learning loop.

=============  ==========  =========================  ==================================
method         decomposed  sharing                    rewards (default)
=============  ==========  =========================  ==================================
sql            no          none                       SQL scheme + team bonus (td)
sql-sae        no          across W worlds (SAE)      SQL scheme + team bonus (td)
sql-d          yes         none                       sub-task-1 scheme, no bonus
sql-sie        yes         within a world (SIE, Eq6)  sub-task-1 scheme, no bonus
sql-d-sae      yes         across W worlds (SAE)      sub-task-1 scheme, no bonus
=============  ==========  =========================  ==================================

Decomposed methods learn one sub-task-1 table per agent (reach the ROI: +10 on entry, terminal) and,
inside the ROI, follow the pre-trained per-target ROI tables, choosing ``k* = argmax_k max_a Q^k(s, a)``
over the targets still free (Eq. 5) and choosing again when that target is taken.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from swarmq_torch.config import (
    SEED_MAX,
    Bool,
    Choice,
    Float,
    Int,
    checked,
    load_file,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.learn.config import RunConfig
from swarmq_torch.sim.dynamics import RewardScheme, sql_rewards, subtask1_rewards
from swarmq_torch.sim.metrics import METRIC_FAILED, METRIC_SUCCESS, METRIC_UNFINISHED


@dataclass(frozen=True)
class MethodSpec:
    name: str
    decompose: bool
    share_within: bool
    share_across: bool
    paper: bool = True


METHODS: dict[str, MethodSpec] = {
    "sql": MethodSpec("sql", False, False, False),
    "sql-sae": MethodSpec("sql-sae", False, False, True, paper=False),
    "sql-d": MethodSpec("sql-d", True, False, False),
    "sql-sie": MethodSpec("sql-sie", True, True, False),
    "sql-d-sae": MethodSpec("sql-d-sae", True, False, True, paper=False),
}

BACKENDS = ("auto", "torch", "numba")
TIE_BREAKS = ("random", "first")
RESELECT = ("on_taken", "every_step")
SAE_STRATEGIES = ("best", "average")
ROI_ASSIGN = ("eq5", "reserve")
Q_NOISE = ("uniform", "symmetric")
EPS_SCHEDULES = ("episode", "step", "linear")
#: Longest per-step epsilon table (steps until the floor); a longer one is refused naming eps_decay.
EPS_STEP_TABLE_MAX = 20_000_000


#: Fields renamed since the flat configs of earlier versions (old key -> new key).
TABULAR_RENAMED = {
    "world": "task.world",
    "max_steps": "task.max_steps",
    "rewards": "task.rewards",
    "bonus": "task.rewards.bonus",
    "roi_border": "task.roi_border",
    "agent_blocking": "task.agent_blocking",
    "obs": "task.obs",
    "view_radius": "task.view_radius",
}


@dataclass
class TrainConfig(RunConfig):
    """One tabular training run: a method on a task, ``trials`` independent repetitions batched
    together.

    Defaults are the paper's Table I and Section V (16 agents, box formation, 50 x 50, 5 % obstacles).
    """

    RENAMED = TABULAR_RENAMED

    method: str = checked("sql-sie", Choice(choices=tuple(METHODS)))
    """sql | sql-sae | sql-d | sql-sie | sql-d-sae."""
    trials: int = checked(10, Int(1))
    """Independent repetitions (worlds in one batch)."""
    episodes: int = checked(10000, Int(1))
    """T, episodes per trial."""
    alpha: float = checked(0.1, Float(0.0, 1.0, lo_open=True))
    """Learning rate, in (0, 1]."""
    gamma: float = checked(0.9, Float(0.0, 1.0))
    """Discount factor, in [0, 1]."""
    eps0: float = checked(1.0, Float(0.0, 1.0))
    """Initial epsilon."""
    eps_decay: float = checked(0.001, Float(0.0, 1.0, hi_open=True))
    """Per-episode relative decay: eps_t = max(eps_min, eps0 * (1 - eps_decay) ** t)."""
    eps_min: float = checked(0.05, Float(0.0, 1.0))
    """Epsilon floor."""
    eps_schedule: str = checked("episode", Choice(choices=EPS_SCHEDULES))
    """episode (Table I: eps drops by eps_decay of its value after each episode) | step (the same decay
    after each step of the world, counted over its episodes) | linear (from eps0 down to eps_min in a
    straight line, reaching it at the same episode as the episode schedule)."""
    q_init: float = checked(0.0, Float(-1e6, 1e6))
    """Initial value of every Q entry (0: the paper's reading; > 0: optimistic)."""
    q_init_noise: float = checked(0.0, Float(0.0, 1e6))
    """c >= 0: add random noise to the initial tables, c * U with U from ``q_init_dist`` (drawn from the
    run seed, per world, agent, cell and action; 0: none)."""
    q_init_dist: str = checked("uniform", Choice(choices=Q_NOISE))
    """The noise U: uniform in [0, 1) | symmetric, uniform in [-1, 1)."""
    tie_break: str = checked("random", Choice(choices=TIE_BREAKS))
    """Greedy ties: random (uniform over the tied actions) | first (lowest action index)."""
    share_period: int = checked(1, Int(1))
    """P: share (SIE or SAE) after every P-th episode of a world."""
    sae_worlds: int = checked(4, Int(1, 1024))
    """W, learning worlds per trial for the SAE methods."""
    sae_strategy: str = checked("best", Choice(choices=SAE_STRATEGIES))
    """SAE exchange: best (copy the tables of the world with the fewest team steps over the period) |
    average (element-wise mean)."""
    roi_explore: bool = checked(False, Bool())
    """Decomposed: explore (epsilon-greedy) inside the ROI instead of following Q^k* greedily."""
    roi_learn: bool = checked(False, Bool())
    """Decomposed: keep learning the ROI tables during sub-task 2."""
    reselect: str = checked("on_taken", Choice(choices=RESELECT))
    """Decomposed: choose k* (Eq. 5) on entry and again when k* is taken | every_step."""
    roi_assign: str = checked("eq5", Choice(choices=ROI_ASSIGN))
    """Decomposed: eq5 (the paper's per-agent choice over free targets) | reserve (ours, coordinated:
    Eq. 5 over the free targets that no other agent in the ROI has chosen, falling back to eq5)."""
    map_per_trial: bool = checked(False, Bool())
    """One obstacle map per trial (seed world.seed + trial) instead of one map for all."""
    roi_episodes: int = checked(1000, Int(1))
    """ROI pre-training episodes (Section V.B)."""
    roi_max_steps: int = checked(100, Int(1))
    """ROI pre-training step limit."""
    roi_eps_decay: float = checked(0.005, Float(0.0, 1.0, hi_open=True))
    """ROI pre-training epsilon decay (0.5 %)."""
    floor_episode: int = checked(3000, Int(0))
    """Summaries average the episodes from this one on (the paper's 'after episode 3000')."""
    metric_unfinished: str = checked("limit", Choice(choices=METRIC_UNFINISHED))
    """Team steps, how an agent that never takes a target counts: limit (as max_steps) | ignored (team
    steps are the last arrival among the agents that finished). Metrics only."""
    metric_failed: str = checked("counted", Choice(choices=METRIC_FAILED))
    """Summaries over the window: counted (every episode) | excluded (successful episodes only)."""
    metric_success: str = checked("all", Choice(choices=METRIC_SUCCESS))
    """What a successful episode is: all (every target taken) | all_but_one (at most one target free:
    the paper's 'more than one target not occupied ... is considered a failure'). Metrics only."""
    eval_episodes: int = checked(1, Int(1))
    """Greedy evaluation episodes after training (epsilon 0, no learning)."""
    backend: str = checked("auto", Choice(choices=BACKENDS))
    """auto | torch | numba (auto: numba on CPU when installed, else torch)."""
    chunk_steps: int = checked(4096, Int(1))
    """Steps per kernel call (does not change results)."""
    checkpoint_every: int = checked(1000, Int(1))
    """Write a checkpoint every this many episodes (per world) when training with an out dir."""

    @classmethod
    def from_dict(cls, d: dict, prefix: str = "") -> TrainConfig:
        if isinstance(d, dict) and "bonus" in d and d["bonus"] is None:
            # 0.1's flat configs wrote bonus=None for "the method's own bonus": no override.
            d = {k: v for k, v in d.items() if k != "bonus"}
        return super().from_dict(d, prefix)

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.task.kind != "form":
            raise _err("task.kind", f"the tabular methods learn kind=form; for kind={self.task.kind} "
                                    "the tabular learner is sql-move (swarmq evaluate --task move "
                                    "--policy sql-move) and the deep methods train on it (swarmq "
                                    "train --task move --method dqn-shared; docs/moving.md)")  # fmt: skip
        if self.task.give_way:
            raise _err("task.give_way", "is an acting rule of the deep runs (swarmq evaluate "
                                        "--give-way P, or a masked deep run's training); the "
                                        "tabular methods have none")  # fmt: skip
        seed = self.task.world.seed
        if self.map_per_trial and seed + self.trials - 1 > SEED_MAX:
            raise _err(
                "task.world.seed",
                f"with map_per_trial the seeds world.seed + trial must stay below 2**32, got {seed}",
            )
        if self.task.maps is not None:
            raise _err(
                "task.maps",
                "a tabular method learns tables of one map per world; give task.world (with "
                "map_per_trial for a map per trial), or use a deep method for a distribution",
            )
        if self.eps_schedule == "step":
            self._step_table_length()

    # ------------------------------------------------------------------ resolved views
    @property
    def spec(self) -> MethodSpec:
        return METHODS[self.method]

    @property
    def worlds_per_trial(self) -> int:
        return self.sae_worlds if self.spec.share_across else 1

    @property
    def batch(self) -> int:
        return self.trials * self.worlds_per_trial

    def map_indices(self) -> list[int]:
        """``[batch]`` the map of each world: its trial's map with ``map_per_trial``, else map 0."""
        W = self.worlds_per_trial
        return [(b // W) if self.map_per_trial else 0 for b in range(self.batch)]

    def base_rewards(self) -> RewardScheme:
        """SQL's scheme, or the sub-task-1 scheme of the decomposed methods (Section V.C.1)."""
        return subtask1_rewards() if self.spec.decompose else sql_rewards()

    def default_roi_border(self) -> str:
        return "wall" if self.spec.decompose else "free"

    def initial_q(self, shape, seed: int):
        """``[B, ...]`` float32 initial tables: ``q_init`` plus ``q_init_noise`` drawn from ``seed``."""
        from swarmq_torch.learn.tabular.rules import initial_table

        return initial_table(shape, self.q_init, self.q_init_noise, self.q_init_dist, seed)

    def canonical(self) -> TrainConfig:
        """The same run with the reward overrides and the ROI border that equal the method's own
        left out: equal runs get equal configs (one sweep cell)."""
        base = dataclasses.asdict(self.base_rewards())
        over = {k: v for k, v in (self.task.rewards or {}).items() if base.get(k) != v}
        border = self.task.roi_border
        if self.resolved_roi_border() == self.default_roi_border():
            border = None
        task = dataclasses.replace(self.task, rewards=over or None, roi_border=border)
        return dataclasses.replace(self, task=task)

    def epsilon(self, episodes: int | None = None):
        """``[T]`` float64 epsilon of each episode (NaN for the step schedule, where it changes within
        an episode: :meth:`epsilon_per_step`)."""
        import torch

        T = self.episodes if episodes is None else episodes
        if self.eps_schedule == "step":
            return torch.full((T,), float("nan"), dtype=torch.float64)
        if self.eps_schedule == "linear":
            return linear_schedule(self.eps0, self.eps_min, self.floor_reached_episode(), T)
        return epsilon_schedule(self.eps0, self.eps_decay, self.eps_min, T)

    def epsilon_per_step(self):
        """``[L]`` float64 epsilon after ``n`` steps of a world (the step schedule), up to the floor;
        step ``n >= L`` uses the last entry."""
        return epsilon_schedule(self.eps0, self.eps_decay, self.eps_min, self._step_table_length())

    def _step_table_length(self) -> int:
        L = 1 + _steps_to_floor(self.eps0, self.eps_decay, self.eps_min)
        L = min(L, self.episodes * self.task.max_steps)
        if L > EPS_STEP_TABLE_MAX:
            raise _err(
                "eps_decay",
                f"{self.eps_decay} takes {L:,} steps to reach eps_min with eps_schedule 'step'; at "
                f"most {EPS_STEP_TABLE_MAX:,} are supported",
            )
        return L

    def floor_reached_episode(self) -> int:
        """First episode index t with eps_t at the floor (the step schedule: the earliest it can be)."""
        n = _steps_to_floor(self.eps0, self.eps_decay, self.eps_min)
        if self.eps_decay == 0 and n:
            return self.episodes
        # The step schedule counts steps; an episode has at most max_steps of them.
        return -(-n // self.task.max_steps) if self.eps_schedule == "step" else n

    def window_start(self) -> int:
        """First episode of the summary window: ``floor_episode``, or the last quarter of a shorter run."""
        if self.floor_episode < self.episodes:
            return self.floor_episode
        return (3 * self.episodes) // 4


def load_config(path) -> dict:
    """Read a JSON or TOML config file into a dict (validated by the method's config). A relative
    ``task.world.obstacle_map`` (or, in an older file, ``world.obstacle_map``) is taken from the
    config file's folder."""
    d = load_file(path, "config")
    if not isinstance(d, dict):
        raise _err(
            "config", f"{path} holds a {type(d).__name__}, expected a table of config fields"
        )
    task = d.get("task")
    for world in (d.get("world"), task.get("world") if isinstance(task, dict) else None):
        if isinstance(world, dict) and isinstance(world.get("obstacle_map"), str):
            mp = Path(world["obstacle_map"]).expanduser()
            if not mp.is_absolute():
                world["obstacle_map"] = str(Path(path).resolve().parent / mp)
    return d


def _steps_to_floor(eps0: float, decay: float, eps_min: float) -> int:
    """First ``t`` with ``eps0 * (1 - decay) ** t <= eps_min`` (a huge number when decay is 0)."""
    if eps0 <= eps_min:
        return 0
    if decay == 0:
        return 2**62
    return max(0, math.ceil(math.log(eps_min / eps0) / math.log(1 - decay) - 1e-12))


def linear_schedule(eps0: float, eps_min: float, floor_episode: int, episodes: int):
    """``eps_t = eps0 - (eps0 - eps_min) * t / floor_episode`` down to ``eps_min`` (float64)."""
    import torch

    t = torch.arange(episodes, dtype=torch.float64)
    if floor_episode <= 0:
        return torch.full((episodes,), eps_min, dtype=torch.float64)
    return torch.clamp(eps0 - (eps0 - eps_min) * t / floor_episode, min=eps_min)


def epsilon_schedule(eps0: float, decay: float, eps_min: float, episodes: int):
    """``eps_t = max(eps_min, eps0 * (1 - decay) ** t)`` for ``t = 0 .. episodes-1`` (float64)."""
    import torch

    t = torch.arange(episodes, dtype=torch.float64)
    return torch.clamp(eps0 * (1.0 - decay) ** t, min=eps_min)
