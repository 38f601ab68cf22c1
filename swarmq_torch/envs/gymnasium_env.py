"""A single-agent ``gymnasium.Env`` over one world of :class:`~swarmq_torch.envs.formation.FormationEnv`
with one agent and one target (extra ``[pettingzoo]``, which brings Gymnasium).

Importing this module registers ``"swarmq/Formation-v0"``::

    import gymnasium as gym
    env = gym.make("swarmq_torch.envs.gymnasium_env:swarmq/Formation-v0", width=10, height=10)

Keyword arguments: the :class:`~swarmq_torch.sim.world.WorldConfig` fields (``agents`` must be 1),
or ``world=`` a ``WorldConfig``/``World``, and the env's own (``obs``, ``max_steps``, ``rewards``,
``roi_border``, ``view_radius``, ``render_mode``; ``seed`` is ``reset``'s). The defaults are a
10 x 10 grid with a 3 x 3 ROI and base, no obstacles, and ``max_steps=100``.

* observation: ``Box`` ``[F]`` float32, the agent's ``("agents", "observation")``;
* action: ``Discrete(4)``, 0 up, 1 down, 2 left, 3 right;
* reward: the scheme's step reward, plus the team bonus on the last step when it applies one;
* terminated: the agent took the target; truncated: the step limit;
* info: ``{"cell": the agent's cell, "action_mask": int8 [4] legal moves}``.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from swarmq_torch.envs.formation import FormationEnv, render_one
from swarmq_torch.sim.world import N_ACTIONS, World, WorldConfig

ENV_ID = "swarmq/Formation-v0"

#: The world of ``gym.make(ENV_ID)`` with no arguments.
DEFAULT_WORLD = dict(width=10, height=10, agents=1, roi_size=3, base_size=3)


def observation_box(env: FormationEnv) -> spaces.Box:
    """One agent's observation space: every observation kind lies in ``[-1, K]`` (local view
    counts agents per cell, relative offsets and scaled coordinates lie in [-1, 1])."""
    high = float(max(env.n_agents, 1))
    return spaces.Box(low=-1.0, high=high, shape=(env.obs_size,), dtype=np.float32)


def _world(world, fields: dict) -> WorldConfig | World:
    if world is not None and fields:
        raise ValueError(
            f"world: give a world or its fields ({', '.join(sorted(fields))}), not both"
        )
    if world is None:
        world = WorldConfig.from_dict({**DEFAULT_WORLD, **fields})
    agents = world.n_agents if isinstance(world, World) else world.agents
    if agents != 1:
        raise ValueError(f"world.agents: the single-agent env needs 1 agent, got {agents}")
    return world


class FormationGymEnv(gymnasium.Env):
    metadata = {"render_modes": ["ansi", "rgb_array", "human"], "render_fps": 8}

    def __init__(
        self,
        world: WorldConfig | World | None = None,
        render_mode: str | None = None,
        max_steps: int = 100,
        obs: str = "local",
        rewards=None,
        roi_border: str = "free",
        view_radius: int = 5,
        **world_fields,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected one of ansi, rgb_array, human; got {render_mode!r}"
            )
        self._env = FormationEnv(
            _world(world, world_fields), batch_size=1, max_steps=max_steps, obs=obs, rewards=rewards,
            roi_border=roi_border, view_radius=view_radius, render_mode=render_mode or "ansi",
        )  # fmt: skip
        self.render_mode = render_mode
        self.observation_space = observation_box(self._env)
        self.action_space = spaces.Discrete(N_ACTIONS)

    def _observe(self) -> tuple[np.ndarray, dict]:
        env = self._env
        obs = env.observe()[0, 0].cpu().numpy().astype(np.float32)
        mask = env.action_mask()[0, 0].cpu().numpy().astype(np.int8)
        return obs, {"cell": int(env.pos[0, 0]), "action_mask": mask}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(int(seed))
        self._env.reset_worlds(torch.ones(1, dtype=torch.bool))
        return self._observe()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action: expected an integer in 0..{N_ACTIONS - 1}, got {action!r}")
        a = torch.full((1, 1), int(action), dtype=torch.int64, device=self._env.device)
        out, r, bonus = self._env.advance(a)
        obs, info = self._observe()
        terminated = bool(self._env.finished[0, 0])
        truncated = bool(self._env.over[0]) and not terminated
        return obs, float(r[0, 0] + bonus[0, 0]), terminated, truncated, info

    def render(self):
        return render_one(self._env, self.render_mode)


gymnasium.register(ENV_ID, entry_point=FormationGymEnv, disable_env_checker=False)
