"""The fields every method's config has, and what a method adds to its task.

Each family's config (``TrainConfig`` for the tables, ``DQNConfig`` for the networks) is a
:class:`RunConfig`: the method, the run seed, the device and threads, and the task it learns
(:class:`~swarmq_torch.sim.task.TaskConfig`); the family adds its own learning fields. A concept has
one name in every family (docs/design.md, "One vocabulary").
"""

from __future__ import annotations

from dataclasses import dataclass

from swarmq_torch.config import (
    SEED_MAX,
    ConfigBase,
    Device,
    Int,
    Nested,
    checked,
)
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.task import TaskConfig


class Stopped(Exception):
    """A trainer was asked to stop (its ``should_stop``) before its first consistent point, e.g.
    during ROI pre-training: nothing is lost, since a run that resumes starts that part again."""


def task_field(factory=TaskConfig):
    """The ``task`` field of a family's config, whose defaults are ``factory()``'s (a dict given for
    it is laid over them)."""
    return checked(check=Nested(TaskConfig, "task fields", default=factory), factory=factory)


@dataclass
class RunConfig(ConfigBase):
    """What every method's config holds; a family's config adds its learning fields."""

    method: str = checked("", None)
    """The method (``swarmq train --help`` lists them); each family declares its own."""
    seed: int = checked(0, Int(0, SEED_MAX))
    """Run seed, in [0, 2**32): keys every random stream of the run (the maps have their own)."""
    device: str = checked("cpu", Device())
    """cpu | cuda[:N]."""
    threads: int | None = checked(None, Int(1, optional=True))
    """CPU threads (torch's intra-op threads, and the fused kernel's); None: the family's default
    (1 for torch, every core for the fused kernel); at most the machine's cores."""
    task: TaskConfig = task_field()
    """The task (world or map distribution, rewards, step limit, rules, observation; sim/task.py)."""

    # ------------------------------------------------------------------ what the method adds
    def base_rewards(self) -> RewardScheme:
        """The method's reward scheme, which ``task.rewards`` overrides."""
        raise NotImplementedError

    def default_roi_border(self) -> str:
        """The ROI border of the method where the task leaves it open."""
        return "free"

    def reward_scheme(self) -> RewardScheme:
        return self.task.reward_scheme(self.base_rewards())

    def env_task(self) -> TaskConfig:
        """The task as the env runs it: every reward and the ROI border written out."""
        return self.task.resolved(self.base_rewards(), self.default_roi_border())

    def resolved_roi_border(self) -> str:
        return self.task.roi_border or self.default_roi_border()
