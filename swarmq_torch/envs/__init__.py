"""The envs over the simulator. Importing the package imports every task's env, so
``FormationEnv.from_config`` finds the env of any ``task.kind`` (``TASK_ENVS``)."""

from swarmq_torch.envs import formation, moving  # noqa: F401
