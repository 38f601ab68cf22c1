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
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from .dynamics import ROI_BORDERS, RewardScheme, sql_rewards, subtask1_rewards
from .world import WorldConfig, _check_choice, _err, from_dict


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


@dataclass
class TrainConfig:
    """One training run: a method on a world, ``trials`` independent repetitions batched together.

    Defaults are the paper's Table I and Section V (16 agents, box formation, 50 x 50, 5 % obstacles).
    """

    method: str = "sql-sie"
    """sql | sql-sae | sql-d | sql-sie | sql-d-sae."""
    trials: int = 10
    """Independent repetitions (worlds in one batch)."""
    episodes: int = 10000
    """T, episodes per trial."""
    max_steps: int = 1000
    """phi, the step limit of an episode (Algorithm 1's ``while phi < phi_max`` read as 1000 steps)."""
    seed: int = 0
    """Run seed: keys the random stream of every world."""
    alpha: float = 0.1
    """Learning rate, in (0, 1]."""
    gamma: float = 0.9
    """Discount factor, in [0, 1]."""
    eps0: float = 1.0
    """Initial epsilon."""
    eps_decay: float = 0.001
    """Per-episode relative decay: eps_t = max(eps_min, eps0 * (1 - eps_decay) ** t)."""
    eps_min: float = 0.05
    """Epsilon floor."""
    q_init: float = 0.0
    """Initial value of every Q entry (0: the paper's reading; > 0: optimistic)."""
    tie_break: str = "random"
    """Greedy ties: random (uniform over the tied actions) | first (lowest action index)."""
    share_period: int = 1
    """P: share (SIE or SAE) after every P-th episode of a world."""
    sae_worlds: int = 4
    """W, learning worlds per trial for the SAE methods."""
    sae_strategy: str = "best"
    """SAE exchange: best (copy the tables of the world with the fewest team steps over the period) |
    average (element-wise mean)."""
    rewards: dict | None = None
    """Overrides of the method's reward scheme (keys of RewardScheme)."""
    bonus: str | None = None
    """Shortcut for rewards.bonus: none | td | add (default: td for SQL, none for decomposed methods)."""
    roi_border: str | None = None
    """free | wall (default: wall for decomposed methods, free for SQL): may an agent inside the ROI step out."""
    roi_explore: bool = False
    """Decomposed: explore (epsilon-greedy) inside the ROI instead of following Q^k* greedily."""
    roi_learn: bool = False
    """Decomposed: keep learning the ROI tables during sub-task 2."""
    reselect: str = "on_taken"
    """Decomposed: choose k* (Eq. 5) on entry and again when k* is taken | every_step."""
    roi_assign: str = "eq5"
    """Decomposed: eq5 (the paper's per-agent choice over free targets) | reserve (ours, coordinated:
    Eq. 5 over the free targets that no other agent in the ROI has chosen, falling back to eq5)."""
    agent_blocking: bool = False
    """Agents block each other (the paper names no agent-agent collisions)."""
    map_per_trial: bool = False
    """One obstacle map per trial (seed world.seed + trial) instead of one map for all."""
    roi_episodes: int = 1000
    """ROI pre-training episodes (Section V.B)."""
    roi_max_steps: int = 100
    """ROI pre-training step limit."""
    roi_eps_decay: float = 0.005
    """ROI pre-training epsilon decay (0.5 %)."""
    floor_episode: int = 3000
    """Summaries average the episodes from this one on (the paper's 'after episode 3000')."""
    eval_episodes: int = 1
    """Greedy evaluation episodes after training (epsilon 0, no learning)."""
    backend: str = "auto"
    """auto | torch | numba (auto: numba on CPU when installed, else torch)."""
    device: str = "cpu"
    """cpu | cuda[:i]."""
    threads: int | None = None
    """torch/numba threads (default: 1 for torch, all cores for numba)."""
    chunk_steps: int = 4096
    """Steps per kernel call (does not change results)."""
    checkpoint_every: int = 1000
    """Write a checkpoint every this many episodes (per world) when training with an out dir."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """The environment."""

    def __post_init__(self) -> None:
        if isinstance(self.world, dict):
            self.world = WorldConfig.from_dict(self.world)
        _check_choice("method", self.method, tuple(METHODS))
        for name in (
            "trials",
            "episodes",
            "max_steps",
            "share_period",
            "sae_worlds",
            "roi_episodes",
            "roi_max_steps",
            "eval_episodes",
            "chunk_steps",
            "checkpoint_every",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise _err(name, f"must be an integer >= 1, got {v!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise _err("seed", f"must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.floor_episode, int) or self.floor_episode < 0:
            raise _err("floor_episode", f"must be an integer >= 0, got {self.floor_episode!r}")

        def num(name, lo, hi, lo_open=False, hi_open=False):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v == v
            if ok:
                ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                lb = "(" if lo_open else "["
                rb = ")" if hi_open else "]"
                raise _err(name, f"must be in {lb}{lo}, {hi}{rb}, got {v!r}")
            setattr(self, name, float(v))

        num("alpha", 0.0, 1.0, lo_open=True)
        num("gamma", 0.0, 1.0)
        num("eps0", 0.0, 1.0)
        num("eps_decay", 0.0, 1.0, hi_open=True)
        num("roi_eps_decay", 0.0, 1.0, hi_open=True)
        num("eps_min", 0.0, 1.0)
        num("q_init", -1e6, 1e6)
        _check_choice("tie_break", self.tie_break, TIE_BREAKS)
        _check_choice("sae_strategy", self.sae_strategy, SAE_STRATEGIES)
        _check_choice("reselect", self.reselect, RESELECT)
        _check_choice("roi_assign", self.roi_assign, ROI_ASSIGN)
        _check_choice("backend", self.backend, BACKENDS)
        if self.roi_border is not None:
            _check_choice("roi_border", self.roi_border, ROI_BORDERS)
        if self.bonus is not None:
            _check_choice("bonus", self.bonus, ("none", "td", "add"))
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise _err("threads", f"must be an integer >= 1, got {self.threads!r}")
        if not isinstance(self.device, str) or not (
            self.device == "cpu" or self.device.startswith("cuda")
        ):
            raise _err("device", f"got {self.device!r}, allowed values are 'cpu', 'cuda', 'cuda:N'")
        if self.rewards is not None:
            self.reward_scheme()  # validates keys and values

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

    def reward_scheme(self) -> RewardScheme:
        base = subtask1_rewards() if self.spec.decompose else sql_rewards()
        d = dataclasses.asdict(base)
        if self.rewards:
            names = list(d)
            for k in self.rewards:
                if k not in names:
                    raise _err(f"rewards.{k}", f"unknown key; allowed keys are {', '.join(names)}")
            d.update(self.rewards)
        if self.bonus is not None:
            d["bonus"] = self.bonus
        return RewardScheme(**d)

    def resolved_roi_border(self) -> str:
        if self.roi_border is not None:
            return self.roi_border
        return "wall" if self.spec.decompose else "free"

    def floor_reached_episode(self) -> int:
        """First episode index t with eps_t at the floor."""
        if self.eps0 <= self.eps_min:
            return 0
        if self.eps_decay == 0:
            return self.episodes
        return max(
            0, math.ceil(math.log(self.eps_min / self.eps0) / math.log(1 - self.eps_decay) - 1e-12)
        )

    def window_start(self) -> int:
        """First episode of the summary window: ``floor_episode``, or the last quarter of a shorter run."""
        if self.floor_episode < self.episodes:
            return self.floor_episode
        return (3 * self.episodes) // 4

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        if "world" in d:
            d["world"] = WorldConfig.from_dict(d["world"])
        return from_dict(cls, d, "config")

    def save(self, path) -> None:
        from .io import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


def load_config(path) -> dict:
    """Read a JSON or TOML config file into a dict (validated by ``TrainConfig.from_dict``)."""
    p = Path(path)
    if not p.is_file():
        raise _err("config", f"no such file: {p}")
    text = p.read_text()
    if p.suffix == ".toml":
        import tomllib

        return tomllib.loads(text)
    return json.loads(text)


def epsilon_schedule(eps0: float, decay: float, eps_min: float, episodes: int):
    """``eps_t = max(eps_min, eps0 * (1 - decay) ** t)`` for ``t = 0 .. episodes-1`` (float64)."""
    import torch

    t = torch.arange(episodes, dtype=torch.float64)
    return torch.clamp(eps0 * (1.0 - decay) ** t, min=eps_min)
