"""swarmq-torch: swarm Q-learning (SQL, SQL-SAE, SQL-D, SQL-SIE) for multi-agent formation control,
and deep swarm Q-learning (dqn, dqn-shared, dqn-sie) on the same task.

Quick start::

    from swarmq_torch import TrainConfig, train

    result = train(TrainConfig(method="sql-sie", trials=2, episodes=2000))
    print(result.summary()["team_steps_after"])

Every method's config nests one :class:`TaskConfig` (the world or a distribution of maps, rewards,
step limit, rules, observation); :func:`train` runs any of them through one run lifecycle.
``FormationEnv`` is imported on first use: TorchRL (and TensorDict) load only for the env, so the
command line and tabular training start faster.
"""

from swarmq_torch.learn.deep.config import DQNConfig
from swarmq_torch.learn.registry import METHODS
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.result import TrainResult
from swarmq_torch.learn.tabular.trainer import evaluate
from swarmq_torch.runs.lifecycle import RunInterrupted, train
from swarmq_torch.runs.results import load_run, save_run
from swarmq_torch.sim.maps import MapDistribution
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import World, WorldConfig, make_world

__version__ = "0.3.0"

__all__ = [
    "DQNConfig",
    "FormationEnv",
    "METHODS",
    "MapDistribution",
    "RunInterrupted",
    "TaskConfig",
    "TrainConfig",
    "TrainResult",
    "World",
    "WorldConfig",
    "evaluate",
    "load_run",
    "make_world",
    "save_run",
    "train",
]


def __getattr__(name):
    if name == "FormationEnv":
        from swarmq_torch.envs.formation import FormationEnv

        return FormationEnv
    raise AttributeError(f"module 'swarmq_torch' has no attribute {name!r}")
