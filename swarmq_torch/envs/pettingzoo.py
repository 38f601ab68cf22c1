"""A PettingZoo ``ParallelEnv`` over one world of :class:`~swarmq_torch.envs.formation.FormationEnv` (extra
``[pettingzoo]``).

``FormationParallelEnv(world_config, obs="local", ...)``: agents ``agent_0 .. agent_{K-1}``, each with a
``Box`` observation (the env's ``("agents", "observation")``, float32) and ``Discrete(4)`` actions (0 up,
1 down, 2 left, 3 right). An agent that takes a target is *terminated* and leaves ``env.agents`` (it
stays on its target in the world); when every target is taken the rest terminate too, and at the step
limit the agents still walking are *truncated*. Rewards are the env's step rewards plus, at the
episode's end, the team bonus when the reward scheme applies one (``bonus`` not ``"none"``).
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.sim.world import N_ACTIONS, World, WorldConfig


class FormationParallelEnv(ParallelEnv):
    metadata = {"render_modes": ["ansi", "rgb_array", "human"], "name": "swarmq_formation_v0"}

    def __init__(
        self, world: WorldConfig | World | None = None, render_mode: str | None = None, **kw
    ):
        self._env = FormationEnv(world, batch_size=1, render_mode=render_mode or "ansi", **kw)
        self.render_mode = render_mode
        self.possible_agents = list(self._env.agent_names)
        self.agents: list[str] = []
        F = self._env.observer.size
        high = float(max(self._env.n_agents, 1))
        self._obs_space = spaces.Box(low=-1.0, high=high, shape=(F,), dtype=np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self._last = None

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs(self, td) -> dict:
        o = td["agents", "observation"][0].cpu().numpy().astype(np.float32)
        return {a: o[k] for k, a in enumerate(self.possible_agents) if a in self.agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._env.set_seed(int(seed))
            self._act_space.seed(int(seed))
        self.agents = list(self.possible_agents)
        td = self._env.reset()
        self._last = td
        return self._obs(td), {a: {} for a in self.agents}

    def step(self, actions: dict):
        K = self._env.n_agents
        act = torch.zeros(1, K, dtype=torch.int64)
        for k, a in enumerate(self.possible_agents):
            if a in actions and a in self.agents:
                act[0, k] = int(actions[a])
        td = self._last.clone()
        td.set(("agents", "action"), act.to(self._env.device))
        nxt = self._env.step(td)["next"]
        self._last = nxt
        live = list(self.agents)
        rew = nxt["agents", "reward"][0, :, 0] + nxt["agents", "team_bonus"][0, :, 0]
        term = nxt["agents", "terminated"][0, :, 0] | nxt["terminated"][0, 0]
        trunc = nxt["agents", "truncated"][0, :, 0]
        obs = self._obs(nxt)
        idx = {a: k for k, a in enumerate(self.possible_agents)}
        rewards = {a: float(rew[idx[a]]) for a in live}
        terminations = {a: bool(term[idx[a]]) for a in live}
        truncations = {a: bool(trunc[idx[a]]) for a in live}
        infos = {a: {"cell": int(nxt["agents", "cell"][0, idx[a]])} for a in live}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode is None:
            return None
        if self.render_mode == "rgb_array":
            return self._env.render("rgb_array")[0].cpu().numpy()
        return self._env.render(self.render_mode)

    def close(self):
        pass

    def state(self) -> np.ndarray:
        """The global state: every agent's cell and which targets are taken."""
        cells = self._env.pos[0].cpu().numpy().astype(np.float32)
        return np.concatenate([cells, self._env.taken[0].cpu().numpy().astype(np.float32)])
