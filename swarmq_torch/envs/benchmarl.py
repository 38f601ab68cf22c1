"""A BenchMARL task for :class:`~swarmq_torch.envs.formation.FormationEnv`, as a plain class.

BenchMARL's tasks are subclasses of ``benchmarl.environments.common.TaskClass``, built as
``TaskClass(name, config)``. No released BenchMARL installs beside this package's pins (docs/world.md,
"Ecosystems": 1.5.2 requires ``torchrl<0.12``; 1.5.1 accepts torchrl 0.15 but fails on import), so this
module does not import BenchMARL: :class:`FormationTaskClass` implements every method of that API and
is mixed in where BenchMARL is present::

    from benchmarl.environments.common import TaskClass
    class FormationTask(FormationTaskClass, TaskClass):
        pass
    task = FormationTask("formation", {"world": {"width": 10, "height": 10, "agents": 4},
                                       "max_steps": 100, "obs": "local"})

``config`` holds a :class:`~swarmq_torch.sim.task.TaskConfig` as a dict (``world``, ``max_steps``,
``obs``, ``rewards``, ...), checked on construction. The specs are the unbatched ones BenchMARL wants;
the observation spec holds ``("agents", "observation")`` alone (the other per-agent entries are not
model inputs), the state spec the env's global ``"state"``, the mask spec ``("agents",
"action_mask")``. Actions are categorical (BenchMARL's convention for discrete actions).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torchrl.data import Composite

from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.sim.task import TaskConfig


class FormationTaskClass:
    def __init__(self, name: str, config: dict[str, Any]):
        self.name = name
        self.config = config
        self.task = TaskConfig.from_dict(dict(config))

    # ------------------------------------------------------------------ building
    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device) -> Callable[[], FormationEnv]:  # fmt: skip
        if continuous_actions:
            raise ValueError("continuous_actions: FormationEnv's actions are discrete (4 moves)")
        task = self.task
        return lambda: FormationEnv.from_config(task, batch_size=num_envs, seed=seed, device=device)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def max_steps(self, env: FormationEnv) -> int:
        return env.max_steps

    def has_render(self, env: FormationEnv) -> bool:
        return True

    def group_map(self, env: FormationEnv) -> dict[str, list[str]]:
        return env.group_map

    # ------------------------------------------------------------------ specs (unbatched)
    def _agents(self, env: FormationEnv, name: str) -> Composite:
        spec = env.full_observation_spec_unbatched
        return Composite(agents=Composite({name: spec["agents", name]}, shape=spec["agents"].shape))

    def observation_spec(self, env: FormationEnv) -> Composite:
        return self._agents(env, "observation")

    def action_mask_spec(self, env: FormationEnv) -> Composite:
        return self._agents(env, "action_mask")

    def state_spec(self, env: FormationEnv) -> Composite:
        return Composite(state=env.full_observation_spec_unbatched["state"])

    def info_spec(self, env: FormationEnv) -> None:
        return None

    def action_spec(self, env: FormationEnv) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return "swarmq_formation"

    @staticmethod
    def log_info(batch) -> dict[str, float]:
        return {}

    def get_env_transforms(self, env: FormationEnv) -> list:
        return []

    def get_replay_buffer_transforms(self, env: FormationEnv, group: str) -> list:
        return []

    def get_reward_sum_transform(self, env: FormationEnv):
        from torchrl.envs import RewardSum

        return RewardSum(reset_keys=env.reset_keys)

    @staticmethod
    def render_callback(experiment, env: FormationEnv, data):
        return env.render(mode="rgb_array")

    def __repr__(self):
        return f"{type(self).__name__}.{self.name}: (config={self.config})"
