"""swarmq-torch: swarm Q-learning (SQL, SQL-SAE, SQL-D, SQL-SIE) for multi-agent formation control.

Quick start::

    from swarmq_torch import TrainConfig, WorldConfig, train

    result = train(TrainConfig(method="sql-sie", trials=2, episodes=2000))
    print(result.summary()["team_steps_after"])
"""

from .env import FormationEnv
from .methods import METHODS, TrainConfig
from .train import TrainResult, evaluate, load_run, save_run, train
from .world import World, WorldConfig, make_world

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
