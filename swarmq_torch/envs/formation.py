"""``FormationEnv``: the formation world as a batched TorchRL multi-agent environment over :mod:`.dynamics`.

``B`` independent worlds (``batch_size=B``, ``[B]`` or ``torch.Size([B])``; they may hold different maps of
one shape) of ``K`` agents, in one group ``"agents"`` (``env.group_map == {"agents": ["agent_0", ...]}``).
The specs (``print(env.full_observation_spec)`` and friends)::

    observation  ("agents", "observation")  float           [B, K, F]   the ``obs`` kind (observations.py)
                 ("agents", "view")         float           [B, K, C, 2r+1, 2r+1]  (obs="local" only)
                 ("agents", "vector")       float           [B, K, 5]   (obs="local" only)
                 ("agents", "cell")         Categorical(S)  [B, K]      s = x * M2 + y
                 ("agents", "coords")       Bounded [0, 1]  [B, K, 2]   (x / (M1-1), y / (M2-1))
                 ("agents", "took_target")  Binary          [B, K, 1]   took a target this step
                 ("agents", "entered_roi")  Binary          [B, K, 1]   entered the ROI this step
                 ("agents", "team_bonus")   Unbounded       [B, K, 1]   end-of-episode bonus, 0 before
                 ("agents", "action_mask")  Binary          [B, K, 4]   legal moves (below)
                 ("agents", "target_step")  Bounded [0, 1]  [B, K, 4]   target_path=True: moves along a
                                                                        shortest path (path_to)
                 ("agents", "last_move")    Bounded [0, 1]  [B, K, 4]   last_move=True: the last move
                 ("agents", "assigned")     Categorical(K+1) [B, K]     path_to="assigned": the target
                                                                        assigned, K once finished
                 ("agents", "path_distance") Categorical(S+1) [B, K]    path_walls other than "none":
                                                                        the path's BFS distance round
                                                                        its walls (S: none)
                 ("agents", "revisits")     Bounded int     [B, K, 1]   revisit_window=N: how many of
                                                                        the cells the agent left in
                                                                        its last N moves are its cell
                                                                        now
                 "taken"                    Binary          [B, K]      targets taken
                 "state"                    Bounded [0, 1]  [B, 3K]     every agent's (x, y), then taken
                                                                        targets: a global state for
                                                                        centralised critics and mixers
                 "step_index"               Unbounded int   [B, 1]      steps done this episode
                 "map_index"                Unbounded int   [B, 1]      the map the world holds
    action       ("agents", "action")       Categorical(4)  [B, K]      0 up, 1 down, 2 left, 3 right
                                            (OneHot(4)      [B, K, 4]   with categorical_actions=False)
    reward       ("agents", "reward")       Unbounded       [B, K, 1]   the scheme's step reward
                 ("agents", "terminated")   Binary          [B, K, 1]   the agent is on a target
                 ("agents", "truncated")    Binary          [B, K, 1]   step limit, agent not on a target
                 ("agents", "done")         Binary          [B, K, 1]   terminated | truncated
    done         "terminated"               bool            [B, 1]      every target taken
                 "truncated"                bool            [B, 1]      step limit, not terminated
                 "done"                     bool            [B, 1]      terminated | truncated

With ``resample_maps=True`` the worlds are a pool of ``M`` maps of one shape (any ``M``), and every
reset gives each reset world a map drawn uniformly from the pool by the env's generator (the deep
methods' training distribution, :mod:`swarmq_torch.sim.maps`); ``env.map_idx`` says which map each
world holds.

A world whose episode is over stays still until it is reset. Resets follow the root ``done`` only (an
agent on its target waits for its world), so the per-agent flags are observations, as in VMAS, and the
env has one reset key, ``"_reset"`` ``[B, 1]``, which transforms such as ``TensorDictPrimer`` and
``RewardSum`` infer; an ``("agents", "_reset")`` mask is still accepted and resets the worlds of the
masked agents. Losses read the per-agent flags by key (``DQNLoss.set_keys(done=("agents", "done"),
terminated=("agents", "terminated"))``). The team bonus is reported, not added to
the reward: learners choose how to apply it (see ``RewardScheme.bonus``). The state (cells, flags,
counters) is held as tensors that follow ``env.to(device)``.

The action mask is True for the moves an agent may make: not into an obstacle, off the grid or (with
``roi_border="wall"``) out of the ROI; an agent already on a target moves no more, and its mask allows
action 0 alone (any action is ignored; one legal action keeps a masked distribution proper). With
``give_way=P`` (an acting rule of evaluation, ``swarmq evaluate --give-way P``; with
``agent_blocking``) an agent that chose a move onto a cell another agent held ``P`` steps in a row
has the moves onto held cells masked out too, unless no other move is legal (``sim.paths.give_way``,
the planner's patience): the agent steps aside, which breaks a head-on pair. With
``agent_flags=False`` the per-agent ``terminated``/``truncated``/``done`` entries are left out: the
form TorchRL's multi-agent example scripts expect, which write the root flags, expanded, there
(docs/world.md, "Ecosystems").

Rendering: ``render_mode="rgb_array"`` (the default) makes ``env.render()`` return every world's
picture as one ``uint8`` tensor ``[B, 8 * M2, 8 * M1, 3]`` (top row first), so ``PixelRenderTransform``
and ``VideoRecorder`` record all worlds; ``"ansi"`` returns world ``world``'s ASCII map with agents as
digits (``k mod 10``); ``"human"`` prints every world's map.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from swarmq_torch.sim import dynamics, paths
from swarmq_torch.sim.bounds import assign_free_targets, path_distance, walled_fields
from swarmq_torch.sim.dynamics import RewardScheme, build_tables
from swarmq_torch.sim.episode import EpisodeState, close_step, episode_bonus, reset_worlds
from swarmq_torch.sim.maps import distance_fields
from swarmq_torch.sim.observations import Observer
from swarmq_torch.sim.task import PATH_TARGETS, PATH_WALLS
from swarmq_torch.sim.world import N_ACTIONS, World, WorldConfig, make_world

RENDER_MODES = ("ansi", "rgb_array", "human")


def snapshot(t: torch.Tensor) -> torch.Tensor:
    """A CPU copy of a state tensor: on the CPU ``.cpu()`` is the tensor itself, which the env's
    next steps change in place, so a state handed out (``get_state``) would change with them."""
    return t.detach().to("cpu", copy=True)


#: Pixel colours of ``render("rgb_array")``.
COLOURS = {
    "free": (255, 255, 255),
    "obstacle": (40, 40, 40),
    "base": (214, 228, 250),
    "roi": (212, 240, 212),
    "free_target": (230, 80, 80),
    "taken_target": (150, 150, 150),
    "agent": (30, 90, 220),
}
CELL_PX = 8
#: The env class of each task kind but ``form`` (``swarmq_torch.envs`` imports every such module).
TASK_ENVS: dict[str, type] = {}


def _batch_dim(batch_size) -> int:
    """``B`` from an int, ``[B]`` or ``torch.Size([B])``."""
    b = batch_size
    if isinstance(b, (list, tuple, torch.Size)) and len(b) == 1:
        b = b[0]
    if isinstance(b, bool) or not isinstance(b, int) or b < 1:
        raise ValueError(
            f"batch_size: expected B >= 1 as an int, [B] or torch.Size([B]), got {batch_size!r}"
        )
    return b


def _check_device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device: got {device!r}, expected 'cpu' or 'cuda[:N]'") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available on this machine")
    return dev


class FormationEnv(EnvBase):
    """Batched formation env. Give a ``World``, a list of ``World`` (one per batch entry, or one for all),
    or a ``WorldConfig``; ``rewards`` defaults to SQL's scheme; ``obs`` is ``local`` (default),
    ``coords`` or ``cell`` (see :mod:`swarmq_torch.sim.observations`)."""

    batch_locked = True
    #: Actions per agent, and their names (an env of another task adds a stay action).
    n_actions = N_ACTIONS
    action_names = ("up", "down", "left", "right")

    def __init__(
        self,
        world: World | list[World] | WorldConfig | None = None,
        batch_size=1,
        rewards: RewardScheme | None = None,
        max_steps: int = 1000,
        roi_border: str = "free",
        agent_blocking: bool = False,
        device="cpu",
        seed: int | None = None,
        obs: str = "local",
        view_radius: int = 5,
        render_mode: str = "rgb_array",
        resample_maps: bool = False,
        categorical_actions: bool = True,
        agent_flags: bool = True,
        target_path: bool = False,
        last_move: bool = False,
        path_to: str = "nearest",
        path_walls: str = "none",
        revisit_window: int = 0,
        give_way: int = 0,
    ):
        if world is None:
            world = WorldConfig()
        if isinstance(world, WorldConfig):
            world = make_world(world)
        worlds = [world] if isinstance(world, World) else list(world)
        B = _batch_dim(batch_size)
        for name, v in (("resample_maps", resample_maps), ("categorical_actions", categorical_actions),
                        ("agent_flags", agent_flags), ("target_path", target_path),
                        ("last_move", last_move)):  # fmt: skip
            if not isinstance(v, bool):
                raise ValueError(f"{name}: expected True or False, got {v!r}")
        if (
            isinstance(revisit_window, bool)
            or not isinstance(revisit_window, int)
            or not (0 <= revisit_window <= 1024)
        ):
            raise ValueError(
                f"revisit_window: must be an integer in [0, 1024], got {revisit_window!r}"
            )
        top = paths.MAX_GIVE_WAY
        if isinstance(give_way, bool) or not isinstance(give_way, int) or not 0 <= give_way <= top:
            raise ValueError(f"give_way: must be an integer in [0, {top}], got {give_way!r}")
        if give_way and not agent_blocking:
            raise ValueError(
                "give_way: without agent_blocking no agent holds a cell against another"
            )
        if path_to not in PATH_TARGETS:
            raise ValueError(f"path_to: got {path_to!r}, allowed values are "
                             f"{', '.join(map(repr, PATH_TARGETS))}")  # fmt: skip
        if path_walls not in PATH_WALLS:
            raise ValueError(f"path_walls: got {path_walls!r}, allowed values are "
                             f"{', '.join(map(repr, PATH_WALLS))}")  # fmt: skip
        self.categorical_actions, self.agent_flags = categorical_actions, agent_flags
        if len(worlds) not in (1, B) and not resample_maps:
            raise ValueError(
                f"world: give one world or batch_size={B} worlds (or a pool of maps with "
                f"resample_maps=True), got {len(worlds)}"
            )
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps: must be an integer >= 1, got {max_steps!r}")
        if render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode: got {render_mode!r}, allowed values are {', '.join(map(repr, RENDER_MODES))}"
            )
        dev = _check_device(device)
        super().__init__(device=dev, batch_size=torch.Size([B]))
        self.worlds = worlds
        self.scheme = rewards or dynamics.sql_rewards()
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.resample_maps = resample_maps
        self.tables = build_tables(
            worlds, roi_border=roi_border, agent_blocking=agent_blocking, device=self.device
        )
        K = self.tables.n_agents
        self.n_agents = K
        self.agent_names = [f"agent_{k}" for k in range(K)]
        self.group_map = {"agents": list(self.agent_names)}
        self.observer = Observer(obs, self.tables, max_steps, view_radius)
        self.target_path, self.last_move = target_path, last_move
        self.revisit_window, self.give_way = revisit_window, give_way
        self.path_to, self.assigning = path_to, path_to == "assigned"
        self.path_walls, self.walled = path_walls, path_walls != "none"
        self._fields: torch.Tensor | None = None
        self._static_masks()
        map_idx = torch.arange(B) if len(worlds) == B else torch.zeros(B, dtype=torch.int64)
        self._make_spec()
        self.st = self._episode_layer(map_idx)
        #: [B, K, S] path_walls other than "none": each world's distance fields to its targets
        #: round its walls (recomputed as targets are taken; derived, never saved)
        self._walled: torch.Tensor | None = None
        self._refresh_walls(torch.ones(B, dtype=torch.bool))
        self.over = torch.zeros(B, dtype=torch.bool, device=self.device)
        #: [B, K] each agent's move of the last step, N_ACTIONS at an episode's start (last_move)
        self.last = torch.full((B, K), N_ACTIONS, dtype=torch.int64, device=self.device)
        #: [B, K, N] the cells each agent moved from in its last N moves, oldest first, -1 before
        #: its first (revisit_window = N)
        self.recent = torch.full((B, K, revisit_window), -1, dtype=torch.int64, device=self.device)
        #: [B, K] how many steps in a row each agent chose a move onto a cell another agent held
        #: (give_way)
        self.held_waits = torch.zeros((B, K), dtype=torch.int64, device=self.device)
        #: [B, K] each agent's assigned target, K once it is finished (path_to="assigned")
        self.assigned = torch.full((B, K), K, dtype=torch.int64, device=self.device)
        self._assign(torch.ones(B, dtype=torch.bool))
        self.trajectory: list[torch.Tensor] = []
        self.rng = torch.Generator(device="cpu")
        self._set_seed(0 if seed is None else seed)

    def _episode_layer(self, map_idx: torch.Tensor) -> EpisodeState:
        """The worlds' episode state, every world at its start (the episode layer of
        :mod:`swarmq_torch.sim.episode`, which the tabular loop runs too)."""
        B, K = self.batch_size[0], self.n_agents
        st = EpisodeState.zeros(B, K, map_idx, self.device)
        reset_worlds(st, torch.ones(B, dtype=torch.bool, device=self.device), self._starts(st))
        return st

    def _starts(self, st: EpisodeState) -> torch.Tensor:
        return self.tables.starts[st.map_idx]

    #: The world's state, as the env exposes it: views of the run state ``st``, and ``over``.
    STATE = ("pos", "finished", "taken", "steps", "over", "map_idx")

    # The world's state is the run state's (a view, not a copy).
    pos = property(lambda self: self.st.pos)
    finished = property(lambda self: self.st.finished)
    taken = property(lambda self: self.st.taken)
    steps = property(lambda self: self.st.step)
    map_idx = property(lambda self: self.st.map_idx)

    @classmethod
    def from_config(
        cls, task, batch_size=1, worlds: list[World] | None = None, resample_maps=None, **kw
    ) -> FormationEnv:
        """The env of a :class:`~swarmq_torch.sim.task.TaskConfig` (a method's resolved task,
        ``cfg.env_task()``, has its rewards and ROI border written out): its world, or with a
        distribution of maps its training pool, a map drawn per world at every reset. ``worlds``
        replaces them (a method's own maps: one per trial, a pool built once, maps to evaluate on);
        ``resample_maps`` defaults to drawing from the distribution's pool. ``kw``: ``device``,
        ``seed``, ``render_mode``."""
        from swarmq_torch.sim.maps import train_maps

        if task.kind != "form":  # another task's env (registered in TASK_ENVS by its module)
            return TASK_ENVS[task.kind].from_config(task, batch_size, worlds=worlds,
                                                    resample_maps=resample_maps, **kw)  # fmt: skip

        if resample_maps is None:
            resample_maps = worlds is None and task.maps is not None
        if worlds is None:
            pool = task.maps is not None
            worlds = train_maps(task.world, task.maps) if pool else [task.make_world()]
        return cls(
            worlds if len(worlds) > 1 else worlds[0],
            batch_size=batch_size,
            rewards=task.reward_scheme(),
            max_steps=task.max_steps,
            roi_border=task.roi_border or "free",
            agent_blocking=task.agent_blocking,
            obs=task.obs,
            view_radius=task.view_radius,
            resample_maps=resample_maps,
            target_path=task.target_path,
            last_move=task.last_move,
            path_to=task.path_to,
            path_walls=task.path_walls,
            revisit_window=task.revisit_window,
            give_way=task.give_way,
            **kw,
        )

    def get_state(self) -> dict:
        """The env's whole state: the worlds' episode state, which worlds are over, and the
        generator of map draws and random actions (what a checkpoint holds to continue exactly)."""
        d = {
            "episode": {k: snapshot(v) for k, v in self.st.state_dict().items()},
            "over": snapshot(self.over),
            "rng": self.rng.get_state(),
        }
        if self.last_move:
            d["last"] = snapshot(self.last)
        if self.assigning:
            d["assigned"] = snapshot(self.assigned)
        if self.revisit_window:
            d["recent"] = snapshot(self.recent)
        if self.give_way:
            d["held_waits"] = snapshot(self.held_waits)
        return d

    def set_state(self, d: dict) -> None:
        """Restore :meth:`get_state`'s dict, checked first (names, shapes, dtypes, cells and map
        indices in range); raises ``ValueError`` naming the entry."""
        fresh = self._episode_layer(torch.zeros(self.batch_size[0], dtype=torch.int64))
        ep = d.get("episode") if isinstance(d, dict) else None
        if not isinstance(ep, dict) or set(ep) != set(fresh.state_dict()):
            raise ValueError("env state: its entries are not those of the episode state")
        for name, ref in fresh.state_dict().items():
            t = ep[name]
            if not isinstance(t, torch.Tensor) or t.shape != ref.shape or t.dtype != ref.dtype:
                raise ValueError(f"env state {name}: expected {tuple(ref.shape)} {ref.dtype}")
        M, S = len(self.worlds), self.tables.n_states
        if bool(((ep["map_idx"] < 0) | (ep["map_idx"] >= M)).any()):
            raise ValueError(f"env state map_idx: outside the pool of {M} maps")
        if bool(((ep["pos"] < 0) | (ep["pos"] >= S)).any()):
            raise ValueError(f"env state pos: a cell outside 0..{S - 1}")
        if bool(((ep["step"] < 0) | (ep["step"] > self.max_steps)).any()):
            raise ValueError(f"env state step: outside 0..{self.max_steps}")
        if not torch.isfinite(ep["ret"]).all():
            raise ValueError("env state ret: holds inf or NaN")
        over = d.get("over")
        if (
            not isinstance(over, torch.Tensor)
            or over.shape != self.over.shape
            or over.dtype != torch.bool
        ):
            raise ValueError(f"env state over: expected {tuple(self.over.shape)} bool")
        rng = d.get("rng")
        if not isinstance(rng, torch.Tensor) or rng.dtype != torch.uint8:
            raise ValueError("env state rng: expected a generator state (uint8 tensor)")
        if self.last_move:
            self.last = _bounded_state(d, "last", self.last, N_ACTIONS, "moves").to(self.device)
        if self.assigning:
            got = _bounded_state(d, "assigned", self.assigned, self.n_agents, "targets")
            self.assigned = got.to(self.device)
        if self.revisit_window:
            got = _bounded_state(d, "recent", self.recent, S, "cells (-1: none)", shift=1)
            self.recent = got.to(self.device)
        if self.give_way:
            got = _bounded_state(d, "held_waits", self.held_waits, self.max_steps, "steps")
            self.held_waits = got.to(self.device)
        self.st = EpisodeState.from_state_dict(ep).to(self.device)
        self.over = over.to(self.device)
        self.rng.set_state(rng)
        self._refresh_walls(torch.ones(self.batch_size[0], dtype=torch.bool))

    def _static_masks(self) -> None:
        """``[M, S]`` obstacle and base masks of the maps, on the env's device."""
        W, H = self.tables.width, self.tables.height
        xs, ys = torch.meshgrid(torch.arange(W), torch.arange(H), indexing="ij")
        obst = torch.stack([torch.as_tensor(w.obstacles) for w in self.worlds])
        base = torch.stack([torch.as_tensor(w.in_rect(w.base, xs, ys)) for w in self.worlds])
        self.obstacle_mask = obst.reshape(len(self.worlds), -1).to(self.device)
        self.base_mask = base.reshape(len(self.worlds), -1).to(self.device)
        self.observer.set_obstacles(obst)

    def to(self, device) -> FormationEnv:
        dev = _check_device(device)
        super().to(dev)
        self.tables = self.tables.to(dev)
        self.observer.to(self.tables)
        self._static_masks()
        if self._fields is not None:
            self._fields = self._fields.to(dev)
        if self._walled is not None:
            self._walled = self._walled.to(dev)
        self.st = self.st.to(dev)
        self.over = self.over.to(dev)
        self.last = self.last.to(dev)
        self.assigned = self.assigned.to(dev)
        self.recent = self.recent.to(dev)
        self.held_waits = self.held_waits.to(dev)
        return self

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        """Every spec, built once unbatched (``[K, ...]``) and expanded to ``[B, K, ...]``."""
        B, K, S = self.batch_size[0], self.n_agents, self.tables.n_states
        b1 = lambda *s: Binary(n=s[-1], shape=s, dtype=torch.bool)  # noqa: E731
        agents = Composite(
            cell=Categorical(n=S, shape=(K,), dtype=torch.int64),
            coords=Bounded(low=0.0, high=1.0, shape=(K, 2), dtype=torch.float32),
            took_target=b1(K, 1),
            entered_roi=b1(K, 1),
            team_bonus=Unbounded(shape=(K, 1), dtype=torch.float32),
            action_mask=b1(K, self.n_actions),
            **self.observer.specs(),
            shape=(K,),
        )
        unit = lambda: Bounded(low=0.0, high=1.0, shape=(K, N_ACTIONS), dtype=torch.float32)  # noqa: E731
        for name, on in (("target_step", self.target_path), ("last_move", self.last_move)):
            if on:
                F = agents["observation"].shape[-1] + N_ACTIONS
                agents["observation"] = Unbounded(shape=(K, F), dtype=torch.float32)
                agents[name] = unit()
        if self.assigning:
            agents["assigned"] = Categorical(n=K + 1, shape=(K,), dtype=torch.int64)
        if self.walled:
            agents["path_distance"] = Categorical(n=S + 1, shape=(K,), dtype=torch.int64)
        if self.revisit_window:
            agents["revisits"] = Bounded(low=0, high=self.revisit_window, shape=(K, 1),
                                         dtype=torch.int64)  # fmt: skip
        if self.agent_flags:
            # Per-agent flags are observations (as in VMAS): worlds reset on the root done only, so
            # the env has one reset key, "_reset", that transforms infer.
            for name in ("terminated", "truncated", "done"):
                agents[name] = b1(K, 1)
        obs = Composite(
            agents=agents,
            taken=b1(K),
            state=Bounded(low=0.0, high=1.0, shape=(3 * K,), dtype=torch.float32),
            step_index=Unbounded(shape=(1,), dtype=torch.int64),
            map_index=Unbounded(shape=(1,), dtype=torch.int64),
            shape=(),
        )
        action = (
            Categorical(n=self.n_actions, shape=(K,), dtype=torch.int64)
            if self.categorical_actions
            else OneHot(n=self.n_actions, shape=(K, self.n_actions), dtype=torch.bool)
        )
        act = Composite(agents=Composite(action=action, shape=(K,)), shape=())
        rew = Composite(
            agents=Composite(reward=Unbounded(shape=(K, 1), dtype=torch.float32), shape=(K,)),
            shape=(),
        )
        d = lambda *s: Categorical(n=2, shape=s, dtype=torch.bool)  # noqa: E731
        done = Composite(done=d(1), terminated=d(1), truncated=d(1), shape=())
        dev = self.device
        self.observation_spec = obs.expand(B).to(dev)
        self.action_spec = act.expand(B).to(dev)
        self.reward_spec = rew.expand(B).to(dev)
        self.done_spec = done.expand(B).to(dev)

    def _set_seed(self, seed: int | None):
        self.rng.manual_seed(int(seed) if seed is not None else 0)
        return seed

    def rand_action(self, tensordict: TensorDictBase | None = None):
        """Uniform random actions from the env's own generator (reproducible under ``set_seed``)."""
        B, K = self.batch_size[0], self.n_agents
        a = torch.randint(0, self.n_actions, (B, K), generator=self.rng).to(self.device)
        if not self.categorical_actions:
            a = torch.nn.functional.one_hot(a, self.n_actions).bool()
        if tensordict is None:
            tensordict = TensorDict({}, batch_size=self.batch_size, device=self.device)
        tensordict.set(("agents", "action"), a)
        return tensordict

    def legal_actions(self, map_idx: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """``[N, K, A]`` the actions of agents at cells ``pos`` ``[N, K]`` of maps ``map_idx``
        ``[N]`` that do not move into a wall or off the grid."""
        return ~self.tables.collide[map_idx[:, None], pos.long()]

    def action_mask(self) -> torch.Tensor:
        """``[B, K, A]`` the legal moves of every agent (see the module docstring)."""
        legal = self.legal_actions(self.map_idx, self.pos)  # [B, K, A]
        if self.give_way:
            legal = paths.give_way(legal, self.held_moves(), self.held_waits, self.give_way)
        only_first = torch.zeros_like(legal)
        only_first[..., 0] = True
        return torch.where(self.finished[..., None], only_first, legal)

    def held_moves(self) -> torch.Tensor:
        """``[B, K, A]`` the moves of every agent onto a cell another agent holds now."""
        nxt = self.tables.next_state[self.map_idx[:, None], self.pos.long()]  # [B, K, A]
        return paths.held_cells(nxt, self.pos)

    def state(self) -> torch.Tensor:
        """``[B, 3K]`` the global state: every agent's ``(x, y)`` scaled to [0, 1], then which targets
        are taken (for centralised critics and mixers, e.g. QMIX)."""
        B = self.pos.shape[0]
        return torch.cat([self.coords(self.pos).reshape(B, -1), self.taken.float()], -1)

    # ------------------------------------------------------------------ helpers
    def coords(self, cell: torch.Tensor) -> torch.Tensor:
        W, H = self.tables.width, self.tables.height
        return torch.stack(
            [(cell // H).float() / max(W - 1, 1), (cell % H).float() / max(H - 1, 1)], dim=-1
        )

    def flags(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(terminated [B, 1], truncated [B, 1], agent terminated [B, K, 1], agent truncated
        [B, K, 1])`` of the current state (the done keys, one definition for every path)."""
        B, K = self.pos.shape
        term_w = self.taken.all(1, keepdim=True)
        trunc_w = (self.steps[:, None] >= self.max_steps) & ~term_w
        a_term = self.finished[..., None]
        a_trunc = trunc_w[:, None, :].expand(B, K, 1) & ~a_term
        return term_w, trunc_w, a_term, a_trunc

    def _obs(self, took, entered, bonus, reward=None) -> TensorDict:
        B, K = self.pos.shape
        term_w, trunc_w, a_term, a_trunc = self.flags()
        agents = {
            **self.observation(),
            "cell": self.pos.clone(),
            "coords": self.coords(self.pos),
            "took_target": took[..., None],
            "entered_roi": entered[..., None],
            "team_bonus": bonus[..., None],
            "action_mask": self.action_mask(),
        }
        if self.revisit_window:
            agents["revisits"] = self.revisits()[..., None]
        if self.agent_flags:
            agents.update(terminated=a_term.clone(), truncated=a_trunc, done=a_term | a_trunc)
        if reward is not None:
            agents["reward"] = reward[..., None]
        return TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(B, K), device=self.device),
                "taken": self.taken.clone(),
                "state": self.state(),
                "step_index": self.steps[:, None].clone(),
                "map_index": self.map_idx[:, None].clone(),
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
        self.reset_worlds(mask)
        return self._obs(*self._zeros())

    def _draw_maps(self, mask: torch.Tensor) -> None:
        """A fresh map from the pool for every masked world, drawn from the env's generator (one draw
        per world, masked or not, so the stream does not depend on which worlds reset)."""
        B, M = self.batch_size[0], len(self.worlds)
        draw = torch.randint(0, M, (B,), generator=self.rng).to(self.device)
        self.st.map_idx.copy_(torch.where(mask, draw, self.st.map_idx))

    def _check_action(self, a) -> torch.Tensor:
        B, K = self.pos.shape
        if a is None:
            raise ValueError("action: missing ('agents', 'action') in the input tensordict")
        if not isinstance(a, torch.Tensor):
            raise ValueError(f"action: expected a tensor, got {type(a).__name__}")
        if not self.categorical_actions:
            return self._one_hot_action(a)
        if a.dtype.is_floating_point or a.dtype == torch.bool or a.dtype.is_complex:
            raise ValueError(f"action: expected an integer tensor, got dtype {a.dtype}")
        if a.shape == (B, K, 1):
            a = a.squeeze(-1)
        if tuple(a.shape) != (B, K):
            raise ValueError(f"action: expected shape [B, K] = [{B}, {K}], got {list(a.shape)}")
        if bool(((a < 0) | (a >= self.n_actions)).any()):
            bad = a[(a < 0) | (a >= self.n_actions)][0].item()
            names = ", ".join(f"{i} ({n})" for i, n in enumerate(self.action_names))
            raise ValueError(f"action: got {bad}, allowed values are {names}")
        return a.to(torch.int64)

    def advance(self, action: torch.Tensor):
        """One step of every world by ``action`` ``[B, K]`` (checked), on tensors alone: returns
        ``(step outcome, rewards [B, K], team bonus [B, K])``. :meth:`_step` is this and the
        TensorDict; the deep methods' fused loop calls it directly."""
        a = self._check_action(action)
        running = ~self.over
        st = self.st
        taken = st.taken.clone() if self.assigning or self.walled else None
        before = st.pos.clone() if self.revisit_window else None
        if self.give_way:  # the choice against the cells held at the step's start, as the planner
            chose = self.held_moves().gather(-1, a[..., None])[..., 0]
            self.held_waits = paths.count_waits(
                chose & running[:, None] & ~st.finished, self.held_waits
            )
        out = dynamics.step(self.tables, st.map_idx, st.pos, a, st.finished, st.taken, running)
        r = dynamics.step_rewards(self.scheme, out)
        success, end = close_step(st, out, r, running, self.max_steps)
        if self.last_move:  # only a run that observes it pays for it
            self.last = torch.where(running[:, None], a, self.last)
        if before is not None:  # a stay (blocked, or finished) is no revisit: only moves count
            shifted = torch.cat([self.recent[..., 1:], before[..., None].long()], -1)
            moved = running[:, None] & (st.pos != before)
            self.recent = torch.where(moved[..., None], shifted, self.recent)
        if taken is not None:  # a taken target makes the walls and the assignment stale
            stale = (st.taken != taken).any(1)
            self._refresh_walls(stale)
            self._assign(stale)
        self.over = self.over | end
        bonus = episode_bonus(self.scheme, st, end, success)
        self.trajectory.append(self.pos.clone())
        return out, r, bonus

    @property
    def obs_size(self) -> int:
        """F, the features of one agent's ``("agents", "observation")``."""
        return self.observer.size + N_ACTIONS * (int(self.target_path) + int(self.last_move))

    def revisits(self) -> torch.Tensor:
        """``[B, K]`` int64: how many of the cells each agent moved from in its last
        ``revisit_window`` moves are its current cell (0 with no window): a loop among free cells
        counts up; a step without a move (blocked, or finished) adds nothing."""
        return (self.recent == self.pos[..., None].long()).sum(-1)

    def target_distances(self) -> torch.Tensor:
        """``[M, K, S]`` int32 BFS distance from every cell to target ``j`` of each map (``S``
        where unreachable), computed once (the target path and the shaping read it)."""
        if self._fields is None:
            self._fields = torch.from_numpy(distance_fields(self.worlds)).to(self.device)
        return self._fields

    def path_distance(
        self, map_idx: torch.Tensor, cells: torch.Tensor, state: dict
    ) -> torch.Tensor:
        """``[N, K, ...]`` float: the BFS distance from cells ``cells [N, K, ...]`` of maps
        ``map_idx [N]`` in states ``state`` (:meth:`obs_state`'s fields) to the target each agent is
        led to (``path_to``): :func:`path_distance` on the env's distance fields."""
        return path_distance(self.target_distances(), map_idx, cells, state["taken"],
                             state["assigned"] if self.assigning else None)  # fmt: skip

    def target_steps(self, map_idx: torch.Tensor, state: dict) -> torch.Tensor:
        """``[N, K, A]`` float: 1 for each move that takes the agent one step nearer (by BFS) to
        the target it is led to (``path_to``), a shortest path's directions (all 0 once there is
        none, or it is unreachable). With ``path_walls="finished"`` the state holds them (``path``,
        computed with that state's walls)."""
        if self.walled:
            if "path" not in state:
                raise ValueError(f"state: path_walls={self.path_walls!r} needs the state's own "
                                 "'path' (obs_state's), its walls are not in the cells alone")  # fmt: skip
            bit = torch.arange(N_ACTIONS, device=state["path"].device)
            return ((state["path"].long()[..., None] >> bit) & 1).float()
        pos = state["pos"].long()
        nxt = self.tables.next_state[map_idx[:, None], pos]  # [N, K, A]; a wall keeps the cell
        here = self.path_distance(map_idx, pos, state)
        there = self.path_distance(map_idx, nxt, state)
        return (there < here[..., None]).float()

    def _refresh_walls(self, worlds: torch.Tensor) -> None:
        """Recompute the walled distance fields (``path_walls``) of the worlds ``worlds`` ``[B]``
        bool: BFS from each target with the obstacles and the cells of the world's finished
        agents as walls (the static fields where none is finished), and with ``"planner"`` round
        the other free targets where a path can (:func:`~swarmq_torch.sim.bounds.walled_fields`)."""
        if not self.walled:
            return
        if self._walled is None:
            B, K, S = self.batch_size[0], self.n_agents, self.tables.n_states
            self._walled = torch.empty(B, K, S, dtype=torch.int32, device=self.device)
        avoid = self.path_walls == "planner"
        m, fin, taken = (t.cpu() for t in (self.map_idx, self.finished, self.taken))
        pos = self.pos.cpu()
        for b in torch.nonzero(worlds.cpu()).flatten().tolist():
            if not avoid and not bool(fin[b].any()):
                self._walled[b] = self.target_distances()[int(m[b])]
                continue
            w = self.worlds[int(m[b])]
            f = walled_fields(w.obstacles, w.targets, pos[b][fin[b]].numpy(),
                              taken[b].numpy() if avoid else None, often=True)  # fmt: skip
            self._walled[b] = torch.from_numpy(f).to(self.device)

    def _walled_path(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(path [B, K] uint8, path_d [B, K] int32)`` of the current state on the walled fields:
        the target path's moves as bits (move ``a`` at bit ``a``) and the distance to the target
        the agent is led to (``S``: none, or unreachable)."""
        B, S = self.batch_size[0], self.tables.n_states
        world = torch.arange(B, device=self.device)
        pos = self.pos.long()
        nxt = self.tables.next_state[self.map_idx[:, None], pos]  # [B, K, A]
        led = self.assigned if self.assigning else None
        here = path_distance(self._walled, world, pos, self.taken, led)
        there = path_distance(self._walled, world, nxt, self.taken, led)
        bit = 1 << torch.arange(N_ACTIONS, device=self.device)
        path = ((there < here[..., None]).long() * bit).sum(-1).to(torch.uint8)
        return path, torch.where(torch.isinf(here), S, here).to(torch.int32)

    def _assign(self, worlds: torch.Tensor) -> None:
        """Recompute the assignment (``path_to="assigned"``) of the worlds ``worlds`` ``[B]`` bool
        (``bounds.assign_free_targets`` on the plain BFS distances, one world at a time)."""
        if not self.assigning:
            return
        stale = torch.nonzero(worlds.cpu()).flatten().tolist()
        if not stale:
            return
        K, D = self.n_agents, self.target_distances()
        pos, fin, taken, m = (t.cpu() for t in (self.pos, self.finished, self.taken, self.map_idx))
        new = self.assigned.cpu().clone()  # a new tensor: observations handed out keep theirs
        for b in stale:
            field = self._walled[b] if self.walled else D[int(m[b])]
            new[b] = assign_free_targets(field.cpu(), pos[b].long(), fin[b], taken[b], none=K)
        self.assigned = new.to(self.device)

    def obs_state(self) -> dict[str, torch.Tensor]:
        """The world state an observation is a function of, besides the map (what the deep loop's
        compact replay stores, :meth:`observe_state` rebuilds the observation from it)."""
        state = {"pos": self.pos, "taken": self.taken, "step": self.steps}
        if self.last_move:
            state["last"] = self.last
        if self.assigning:
            state["assigned"] = self.assigned
        if self.walled:
            state["path"], state["path_d"] = self._walled_path()
        return state

    def obs_state_spec(self) -> dict[str, tuple[tuple, torch.dtype, int | None]]:
        """``{field: (shape of one world's, storage dtype, largest value or None)}`` of
        :meth:`obs_state`."""
        K = self.n_agents
        spec = {"pos": ((K,), torch.int32, self.tables.n_states - 1),
                "taken": ((K,), torch.bool, None),
                "step": ((), torch.int32, self.max_steps)}  # fmt: skip
        if self.last_move:
            spec["last"] = ((K,), torch.uint8, N_ACTIONS)
        if self.assigning:
            spec["assigned"] = ((K,), torch.uint8, K)
        if self.walled:
            spec["path"] = ((K,), torch.uint8, 2**N_ACTIONS - 1)
            spec["path_d"] = ((K,), torch.int32, self.tables.n_states)
        return spec

    def observe_state(self, map_idx: torch.Tensor, state: dict) -> dict:
        """The observation entries (``"observation"`` ``[N, K, F]``, and ``"view"``, ``"vector"``
        for the local view) of the states ``state`` (:meth:`obs_state`'s fields, ``[N, ...]``) on
        maps ``map_idx`` ``[N]``: a pure function of them."""
        d = self.observer(map_idx, state["pos"].long(), state["taken"], state["step"].long())
        if self.target_path:
            d["target_step"] = self.target_steps(map_idx, state)
            d["observation"] = torch.cat([d["observation"], d["target_step"]], -1)
        if self.last_move:  # one-hot; all 0 before the episode's first move
            hot = torch.nn.functional.one_hot(state["last"].long(), N_ACTIONS + 1)
            d["last_move"] = hot[..., :N_ACTIONS].float()
            d["observation"] = torch.cat([d["observation"], d["last_move"]], -1)
        if self.assigning:
            d["assigned"] = state["assigned"].long()
        if self.walled:
            d["path_distance"] = state["path_d"].long()
        return d

    def observation(self) -> dict:
        """The agents' observation entries of the current state."""
        return self.observe_state(self.map_idx, self.obs_state())

    def observe(self) -> torch.Tensor:
        """``[B, K, F]`` the agents' observation of the current state."""
        return self.observation()["observation"]

    def reset_worlds(self, mask: torch.Tensor) -> None:
        """Start new episodes in the masked ``[B]`` worlds (a map drawn for each with
        ``resample_maps``): what :meth:`reset` does, on tensors alone."""
        mask = mask.to(self.device)
        if self.resample_maps:
            self._draw_maps(mask)
        reset_worlds(self.st, mask, self._starts(self.st))
        self.over = self.over & ~mask
        if self.last_move:
            self.last = self.last.masked_fill(mask[:, None], N_ACTIONS)
        self.recent = self.recent.masked_fill(mask[:, None, None], -1)
        self.held_waits = self.held_waits.masked_fill(mask[:, None], 0)
        self._refresh_walls(mask)
        self._assign(mask)
        self.trajectory = [self.pos.clone()]

    def _one_hot_action(self, a: torch.Tensor) -> torch.Tensor:
        B, K = self.pos.shape
        A = self.n_actions
        if tuple(a.shape) != (B, K, A):
            raise ValueError(f"action: expected one-hot actions [B, K, {A}] = [{B}, {K}, {A}], "
                             f"got {list(a.shape)}")  # fmt: skip
        if not bool(((a == 0) | (a == 1)).all()) or not bool((a.sum(-1) == 1).all()):
            raise ValueError(f"action: each agent's one-hot action must hold one 1 and {A - 1} 0s")
        return a.to(torch.int64).argmax(-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out, r, bonus = self.advance(tensordict.get(("agents", "action"), None))
        return self._obs(out.took, out.entered_roi, bonus, r)

    # ------------------------------------------------------------------ rendering
    def render(self, mode: str | None = None, world: int = 0, trajectories: bool = False):
        """``rgb_array``: every world as a ``uint8`` tensor ``[B, 8 * M2, 8 * M1, 3]``; ``ansi`` (or
        ``ascii``): world ``world``'s map with agents as digits (k mod 10); ``human``: print every world;
        ``rgb``: a matplotlib picture ``[H, W, 3]`` of world ``world`` (with ``trajectories``)."""
        mode = self.render_mode if mode is None else mode
        if mode == "rgb_array":
            return self.pixels()
        if mode == "human":
            for b in range(self.batch_size[0]):
                print(f"world {b}, step {int(self.steps[b])}:\n{self._ascii(b)}\n")
            return None
        if mode in ("ansi", "ascii"):
            return self._ascii(world)
        if mode == "rgb":
            from swarmq_torch.envs.render import world_rgb

            w, xy = self.worlds[int(self.map_idx[world])], self._xy(world)
            traj = None
            if trajectories and self.trajectory:
                traj = torch.stack([t[world] for t in self.trajectory]).cpu()
            return world_rgb(w, agents=xy, trajectories=traj)
        raise ValueError(
            f"mode: got {mode!r}, allowed values are 'rgb_array', 'ansi', 'human', 'ascii', 'rgb'"
        )

    def _xy(self, b: int) -> list:
        H = self.tables.height
        return [(int(s) // H, int(s) % H) for s in self.pos[b]]

    def _ascii(self, b: int) -> str:
        return self.worlds[int(self.map_idx[b])].to_ascii(mark_areas=True, agents=self._xy(b))

    def pixels(self, cell_px: int = CELL_PX) -> torch.Tensor:
        """``[B, cell_px * M2, cell_px * M1, 3]`` uint8 pictures of every world, top row first."""
        B, K = self.pos.shape
        W, H, S = self.tables.width, self.tables.height, self.tables.n_states
        col = {
            k: torch.tensor(v, dtype=torch.uint8, device=self.device) for k, v in COLOURS.items()
        }
        m = self.map_idx
        img = col["free"].expand(B, S, 3).clone()
        img[self.base_mask[m]] = col["base"]
        img[self.tables.in_roi[m]] = col["roi"]
        img[self.obstacle_mask[m]] = col["obstacle"]
        rows = torch.arange(B, device=self.device)[:, None].expand(B, K)
        tg = self.tables.targets[m]
        img[rows[~self.taken], tg[~self.taken]] = col["free_target"]
        img[rows[self.taken], tg[self.taken]] = col["taken_target"]
        self._paint_extra(img, col)
        img[rows, self.pos] = col["agent"]
        img = img.reshape(B, W, H, 3).transpose(1, 2).flip(1)  # [B, H, W, 3], top row first
        return img.repeat_interleave(cell_px, 1).repeat_interleave(cell_px, 2).contiguous()

    def _paint_extra(self, img: torch.Tensor, col: dict) -> None:
        """Paint what a task adds (``img`` ``[B, S, 3]``) under the agents; nothing here."""


def _bounded_state(d: dict, name: str, ref: torch.Tensor, hi: int, what: str,
                   shift: int = 0) -> torch.Tensor:  # fmt: skip
    """Entry ``name`` of an env state dict, checked to be an int64 tensor of ``ref``'s shape with
    values in ``-shift..hi - shift``; raises ``ValueError`` naming the entry."""
    got = d.get(name)
    lo, top = -shift, hi - shift
    if (not isinstance(got, torch.Tensor) or got.shape != ref.shape or got.dtype != torch.int64
            or bool(((got < lo) | (got > top)).any())):  # fmt: skip
        raise ValueError(
            f"env state {name}: expected {tuple(ref.shape)} int64 {what} in {lo}..{top}"
        )
    return got


def render_one(env: FormationEnv, mode: str | None):
    """World 0 of ``env`` as a single-env API (Gymnasium, PettingZoo) renders it: None without a
    mode, an ``[H, W, 3]`` uint8 array for ``rgb_array``, else the env's own rendering."""
    if mode is None:
        return None
    if mode == "rgb_array":
        return env.render("rgb_array")[0].cpu().numpy()
    return env.render(mode)
