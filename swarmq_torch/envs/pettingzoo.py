"""A PettingZoo ``ParallelEnv`` over one world of :class:`~swarmq_torch.envs.formation.FormationEnv` (extra
``[pettingzoo]``).

``FormationParallelEnv(world_config, obs="local", inert_agents=False, ...)``: agents ``agent_0 ..
agent_{K-1}``, each with a ``Box`` observation (the env's ``("agents", "observation")``, float32) and
``Discrete(4)`` actions (0 up, 1 down, 2 left, 3 right); ``infos[agent]["action_mask"]`` holds the
env's ``("agents", "action_mask")`` (int8, PettingZoo's convention). Rewards are the env's step rewards
plus, at the episode's end, the team bonus when the reward scheme applies one (``bonus`` not
``"none"``).

Two ways an agent leaves, chosen by ``inert_agents``:

* ``False`` (PettingZoo's usual form): an agent that takes a target is *terminated* and leaves
  ``env.agents`` (it stays on its target in the world); when every target is taken the rest terminate
  too, and at the step limit the agents still walking are *truncated*.
* ``True`` (what vector wrappers such as SuperSuit's ``pettingzoo_env_to_vec_env_v1`` need: every agent
  present at every step): an agent on a target stays in ``env.agents``, inert (its actions are ignored,
  its reward is 0 but for the team bonus) until the episode ends for all: all terminated when every
  target is taken, all truncated at the step limit. No ``black_death`` wrapper is needed.

``env=`` wraps an env already built (batch size 1), e.g. the moving task's
``MoveEnv.from_config(TaskConfig(kind="move"))``: ``Discrete(env.n_actions)`` actions (5 there, 4 =
stay), and agents terminate as that env's per-agent ``terminated`` says (all together, in the
moving task).

``state()`` is the env's global ``"state"`` (every agent's ``(x, y)`` in [0, 1], then which targets are
taken), described by ``state_space``, so TorchRL's ``PettingZooWrapper`` carries a ``"state"`` key.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from swarmq_torch.envs.formation import FormationEnv, render_one
from swarmq_torch.sim.world import World, WorldConfig


class FormationParallelEnv(ParallelEnv):
    metadata = {"render_modes": ["ansi", "rgb_array", "human"], "name": "swarmq_formation_v0"}

    def __init__(
        self,
        world: WorldConfig | World | None = None,
        render_mode: str | None = None,
        inert_agents: bool = False,
        env: FormationEnv | None = None,
        **kw,
    ):
        if not isinstance(inert_agents, bool):
            raise ValueError(f"inert_agents: expected True or False, got {inert_agents!r}")
        if env is None:
            env = FormationEnv(world, batch_size=1, render_mode=render_mode or "ansi", **kw)
        elif not isinstance(env, FormationEnv) or env.batch_size[0] != 1 or world is not None or kw:
            raise ValueError("env: give one env of batch_size=1 (a FormationEnv or MoveEnv) and "
                             "no world or env options beside it")  # fmt: skip
        self._env = env
        self.render_mode = render_mode
        self.inert_agents = inert_agents
        self.possible_agents = list(self._env.agent_names)
        self.agents: list[str] = []
        F, K = self._env.obs_size, self._env.n_agents
        high = float(max(K, 1))
        self._obs_space = spaces.Box(low=-1.0, high=high, shape=(F,), dtype=np.float32)
        self._act_space = spaces.Discrete(env.n_actions)
        self.state_space = spaces.Box(low=0.0, high=1.0, shape=(3 * K,), dtype=np.float32)
        self._last = None

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _obs(self, td) -> dict:
        o = td["agents", "observation"][0].cpu().numpy().astype(np.float32)
        return {a: o[k] for k, a in enumerate(self.possible_agents) if a in self.agents}

    def _infos(self, td, agents) -> dict:
        mask = td["agents", "action_mask"][0].cpu().numpy().astype(np.int8)
        cell = td["agents", "cell"][0].cpu().numpy()
        idx = {a: k for k, a in enumerate(self.possible_agents)}
        return {a: {"cell": int(cell[idx[a]]), "action_mask": mask[idx[a]]} for a in agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._env.set_seed(int(seed))
            self._act_space.seed(int(seed))
        self.agents = list(self.possible_agents)
        td = self._env.reset()
        self._last = td
        return self._obs(td), self._infos(td, self.agents)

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
        term, trunc = self._flags(nxt)
        obs = self._obs(nxt)
        idx = {a: k for k, a in enumerate(self.possible_agents)}
        rewards = {a: float(rew[idx[a]]) for a in live}
        terminations = {a: bool(term[idx[a]]) for a in live}
        truncations = {a: bool(trunc[idx[a]]) for a in live}
        infos = self._infos(nxt, live)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def _flags(self, nxt) -> tuple[torch.Tensor, torch.Tensor]:
        """``[K]`` terminated and truncated of this step, in the form ``inert_agents`` picks."""
        world_term, world_trunc = nxt["terminated"][0, 0], nxt["truncated"][0, 0]
        if self.inert_agents:
            K = self._env.n_agents
            return world_term.expand(K), (world_trunc & ~world_term).expand(K)
        finished = self._env.flags()[2][0, :, 0]  # the env's own per-agent terminated
        term = finished | world_term
        return term, world_trunc & ~term

    def render(self):
        return render_one(self._env, self.render_mode)

    def close(self):
        pass

    def state(self) -> np.ndarray:
        """``[3K]`` the global state (see the module docstring)."""
        return self._env.state()[0].cpu().numpy().astype(np.float32)
