"""swarmq-torch: swarm Q-learning (SQL, SQL-SAE, SQL-D, SQL-SIE) for multi-agent formation control.

Quick start::

    from swarmq_torch import TrainConfig, WorldConfig, train

    result = train(TrainConfig(method="sql-sie", trials=2, episodes=2000))
    print(result.summary()["team_steps_after"])

``FormationEnv`` is imported on first use: TorchRL (and TensorDict) load only for the env, so the
command line and tabular training start faster.
"""

from swarmq_torch.learn.tabular.config import METHODS, TrainConfig
from swarmq_torch.learn.tabular.train import TrainResult, evaluate, load_run, save_run, train
from swarmq_torch.sim.world import World, WorldConfig, make_world

__version__ = "0.1.0"

__all__ = [
    "FormationEnv",
    "METHODS",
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
