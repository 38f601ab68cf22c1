"""``FormationEnv``: the formation world as a batched TorchRL environment over :mod:`.dynamics`.

``B`` independent worlds (``batch_size=[B]``; they may hold different maps of one shape) of ``K`` agents.
The specs (printed by ``print(env.full_observation_spec)`` and friends)::

    observation  ("agents", "cell")         Categorical(S)  [B, K]      s = x * M2 + y
                 ("agents", "coords")       Bounded [0, 1]  [B, K, 2]   (x / (M1-1), y / (M2-1))
                 ("agents", "took_target")  Binary          [B, K, 1]   took a target this step
                 ("agents", "entered_roi")  Binary          [B, K, 1]   entered the ROI this step
                 ("agents", "team_bonus")   Unbounded       [B, K, 1]   end-of-episode bonus, 0 before
                 "taken"                    Binary          [B, K]      targets taken
                 "step_index"               Unbounded int   [B, 1]      steps done this episode
    action       ("agents", "action")       Categorical(4)  [B, K]      0 up, 1 down, 2 left, 3 right
    reward       ("agents", "reward")       Unbounded       [B, K, 1]   the scheme's step reward
    done         ("agents", "terminated")   bool            [B, K, 1]   the agent is on a target
                 ("agents", "truncated")    bool            [B, K, 1]   step limit, agent not on a target
                 ("agents", "done")         bool            [B, K, 1]   terminated | truncated
                 "terminated"               bool            [B, 1]      every target taken
                 "truncated"                bool            [B, 1]      step limit, not terminated
                 "done"                     bool            [B, 1]      terminated | truncated

A world whose episode is over stays still until it is reset; partial resets take the root ``"_reset"``
mask ``[B, 1]`` (an ``("agents", "_reset")`` mask resets the worlds of the masked agents). The team
bonus is reported, not added to the reward: learners choose how to apply it (see ``RewardScheme.bonus``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from . import dynamics
from .dynamics import RewardScheme, build_tables
from .world import N_ACTIONS, World, WorldConfig, make_world


class FormationEnv(EnvBase):
    """Batched formation env. Give a ``World``, a list of ``World`` (one per batch entry, or one for all),
    or a ``WorldConfig``; ``rewards`` defaults to SQL's scheme."""

    batch_locked = True

    def __init__(
        self,
        world: World | list[World] | WorldConfig | None = None,
        batch_size: int = 1,
        rewards: RewardScheme | None = None,
        max_steps: int = 1000,
        roi_border: str = "free",
        agent_blocking: bool = False,
        device="cpu",
        seed: int | None = None,
    ):
        if world is None:
            world = WorldConfig()
        if isinstance(world, WorldConfig):
            world = make_world(world)
        worlds = [world] if isinstance(world, World) else list(world)
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: must be an integer >= 1, got {batch_size!r}")
        if len(worlds) not in (1, batch_size):
            raise ValueError(
                f"world: give one world or batch_size={batch_size} worlds, got {len(worlds)}"
            )
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps: must be an integer >= 1, got {max_steps!r}")
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.worlds = worlds
        self.scheme = rewards or dynamics.sql_rewards()
        self.max_steps = max_steps
        self.tables = build_tables(
            worlds, roi_border=roi_border, agent_blocking=agent_blocking, device=self.device
        )
        B, K = batch_size, self.tables.n_agents
        self.n_agents = K
        self.map_idx = (
            torch.arange(B, device=self.device)
            if len(worlds) > 1
            else torch.zeros(B, dtype=torch.int64, device=self.device)
        )
        self._make_spec()
        self.pos = self.tables.starts[self.map_idx].clone()
        self.finished = torch.zeros(B, K, dtype=torch.bool, device=self.device)
        self.taken = torch.zeros(B, K, dtype=torch.bool, device=self.device)
        self.steps = torch.zeros(B, dtype=torch.int64, device=self.device)
        self.over = torch.zeros(B, dtype=torch.bool, device=self.device)
        self.trajectory: list[torch.Tensor] = []
        self.rng = torch.Generator(device="cpu")
        self._set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        B, K, S = self.batch_size[0], self.n_agents, self.tables.n_states
        dev = self.device
        b1 = lambda *s: Binary(n=s[-1], shape=s, dtype=torch.bool, device=dev)  # noqa: E731
        self.observation_spec = Composite(
            agents=Composite(
                cell=Categorical(n=S, shape=(B, K), dtype=torch.int64, device=dev),
                coords=Bounded(low=0.0, high=1.0, shape=(B, K, 2), dtype=torch.float32, device=dev),
                took_target=b1(B, K, 1),
                entered_roi=b1(B, K, 1),
                team_bonus=Unbounded(shape=(B, K, 1), dtype=torch.float32, device=dev),
                shape=(B, K),
            ),
            taken=b1(B, K),
            step_index=Unbounded(shape=(B, 1), dtype=torch.int64, device=dev),
            shape=(B,),
        )
        self.action_spec = Composite(
            agents=Composite(
                action=Categorical(n=N_ACTIONS, shape=(B, K), dtype=torch.int64, device=dev),
                shape=(B, K),
            ),
            shape=(B,),
        )
        self.reward_spec = Composite(
            agents=Composite(
                reward=Unbounded(shape=(B, K, 1), dtype=torch.float32, device=dev), shape=(B, K)
            ),
            shape=(B,),
        )
        d = lambda *s: Categorical(n=2, shape=s, dtype=torch.bool, device=dev)  # noqa: E731
        self.done_spec = Composite(
            done=d(B, 1),
            terminated=d(B, 1),
            truncated=d(B, 1),
            agents=Composite(
                done=d(B, K, 1), terminated=d(B, K, 1), truncated=d(B, K, 1), shape=(B, K)
            ),
            shape=(B,),
        )

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else 0)
        return seed

    def rand_action(self, tensordict: TensorDictBase | None = None):
        """Uniform random actions from the env's own generator (reproducible under ``set_seed``)."""
        B, K = self.batch_size[0], self.n_agents
        a = torch.randint(0, N_ACTIONS, (B, K), generator=self.rng).to(self.device)
        if tensordict is None:
            tensordict = TensorDict({}, batch_size=self.batch_size, device=self.device)
        tensordict.set(("agents", "action"), a)
        return tensordict

    # ------------------------------------------------------------------ helpers
    def coords(self, cell: torch.Tensor) -> torch.Tensor:
        W, H = self.tables.width, self.tables.height
        return torch.stack(
            [(cell // H).float() / max(W - 1, 1), (cell % H).float() / max(H - 1, 1)], dim=-1
        )

    def _obs(self, took, entered, bonus, reward=None) -> TensorDict:
        B, K = self.pos.shape
        term_w = self.taken.all(1, keepdim=True)
        trunc_w = (self.steps[:, None] >= self.max_steps) & ~term_w
        a_term = self.finished[..., None]
        a_trunc = trunc_w[:, None, :].expand(B, K, 1) & ~a_term
        agents = {
            "cell": self.pos.clone(),
            "coords": self.coords(self.pos),
            "took_target": took[..., None],
            "entered_roi": entered[..., None],
            "team_bonus": bonus[..., None],
            "terminated": a_term.clone(),
            "truncated": a_trunc,
            "done": a_term | a_trunc,
        }
        if reward is not None:
            agents["reward"] = reward[..., None]
        return TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(B, K), device=self.device),
                "taken": self.taken.clone(),
                "step_index": self.steps[:, None].clone(),
                "terminated": term_w,
                "truncated": trunc_w,
                "done": term_w | trunc_w,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _zeros(self):
        B, K = self.pos.shape
        f = torch.zeros(B, K, dtype=torch.bool, device=self.device)
        return f, f.clone(), torch.zeros(B, K, dtype=torch.float32, device=self.device)

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None
        if tensordict is not None:
            r = tensordict.get("_reset", None)
            if r is not None:
                mask = r.reshape(B, -1).any(-1)
            ra = tensordict.get(("agents", "_reset"), None)
            if ra is not None:
                ma = ra.reshape(B, -1).any(-1)
                mask = ma if mask is None else (mask | ma)
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=self.device)
        mask = mask.to(self.device)
        w = mask[:, None]
        self.pos = torch.where(w, self.tables.starts[self.map_idx], self.pos)
        self.finished = self.finished & ~w
        self.taken = self.taken & ~w
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        self.over = self.over & ~mask
        self.trajectory = [self.pos.clone()]
        return self._obs(*self._zeros())

    def _check_action(self, a) -> torch.Tensor:
        B, K = self.pos.shape
        if a is None:
            raise ValueError("action: missing ('agents', 'action') in the input tensordict")
        if not isinstance(a, torch.Tensor):
            raise ValueError(f"action: expected a tensor, got {type(a).__name__}")
        if a.dtype.is_floating_point or a.dtype == torch.bool or a.dtype.is_complex:
            raise ValueError(f"action: expected an integer tensor, got dtype {a.dtype}")
        if a.shape == (B, K, 1):
            a = a.squeeze(-1)
        if tuple(a.shape) != (B, K):
            raise ValueError(f"action: expected shape [B, K] = [{B}, {K}], got {list(a.shape)}")
        if bool(((a < 0) | (a >= N_ACTIONS)).any()):
            bad = a[(a < 0) | (a >= N_ACTIONS)][0].item()
            raise ValueError(
                f"action: got {bad}, allowed values are 0 (up), 1 (down), 2 (left), 3 (right)"
            )
        return a.to(torch.int64)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = self._check_action(tensordict.get(("agents", "action"), None))
        running = ~self.over
        out = dynamics.step(
            self.tables, self.map_idx, self.pos, a, self.finished, self.taken, running
        )
        r = dynamics.step_rewards(self.scheme, out)
        self.pos, self.finished, self.taken = out.pos, out.finished, out.taken
        self.steps = self.steps + running.long()
        success = self.taken.all(1)
        end = running & (success | (self.steps >= self.max_steps))
        self.over = self.over | end
        bonus = (
            dynamics.team_bonus(self.scheme, self.finished, success)
            if self.scheme.bonus != "none"
            else torch.zeros_like(r)
        )
        bonus = torch.where(end[:, None], bonus, torch.zeros_like(bonus))
        self.trajectory.append(self.pos.clone())
        return self._obs(out.took, out.entered_roi, bonus, r)

    # ------------------------------------------------------------------ rendering
    def render(self, mode: str = "ascii", world: int = 0, trajectories: bool = False):
        """``ascii``: the map with agents as digits (k mod 10); ``rgb``: an ``[H, W, 3]`` uint8 picture."""
        w = self.worlds[int(self.map_idx[world])]
        H = self.tables.height
        xy = [(int(s) // H, int(s) % H) for s in self.pos[world]]
        if mode == "ascii":
            return w.to_ascii(mark_areas=True, agents=xy)
        if mode == "rgb":
            from .render import world_rgb

            traj = None
            if trajectories and self.trajectory:
                traj = torch.stack([t[world] for t in self.trajectory]).cpu()
            return world_rgb(w, agents=xy, trajectories=traj)
        raise ValueError(f"mode: got {mode!r}, allowed values are 'ascii', 'rgb'")
