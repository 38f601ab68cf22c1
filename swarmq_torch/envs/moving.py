"""``MoveEnv``: the moving-formation task (phase 2, :mod:`swarmq_torch.sim.moving`) as a batched
TorchRL multi-agent env, a :class:`~swarmq_torch.envs.formation.FormationEnv` with the task's rules.

``B`` worlds, each holding a :class:`~swarmq_torch.sim.moving.MoveMap` (one shape; a pool of maps
drawn per reset with ``resample_maps=True``). What differs from phase 1:

* **Actions**: ``Categorical(5)``, 0 up, 1 down, 2 left, 3 right, 4 stay; the action mask
  ``[B, K, 5]`` allows every move not into a wall or off the grid, and stay always.
* **The world as the observation sees it**: the goal slots are the targets and the goal region the
  ROI, so the local view's channels read "obstacles, agents, goal slots not held, goal slots held,
  goal region", and the vector's ROI and nearest-free-target offsets point at the goal region and
  the nearest goal slot not held.
* **Observation** ``[B, K, F + 4]``: the local view and vector, then ``("agents", "slot_offset")``
  (the agent's slot in the formation as it stands now, ``v + o_k - p_k``, with ``v`` the best-fit
  translation of the deviation) and ``("agents", "goal_offset")`` (its goal slot, ``g_k - p_k``),
  each divided by ``(M1, M2)``; the root ``"deviation"`` ``[B, 1]`` is the formation deviation ``D``
  after the step, and ``"stage"`` ``[B, 1]`` the world's stage.
* **Guide** (``move.guide="route"``, :mod:`swarmq_torch.sim.move_guide`): ``("agents",
  "guide_offset")`` after those, the agent's guided slot minus its cell in view radii, clipped to
  ``[-1, 1]``; with ``guide_path``, ``("agents", "guide_step")`` ``[B, K, 4]`` after it, 1 for
  each move that shortens the way to that slot inside the local view
  (:func:`~swarmq_torch.sim.move_guide.path_steps`); the root ``"guide"``
  ``[B, 1]`` is the reference's index on its route.
* **Stages** (waypoints, or the ROI first with ``start="base"``; ``env.stage`` ``[B]``, in the env's
  state): a stage completes when every agent stands on its slot of it at once, and the world goes on
  to the next; ``goal_offset`` points at the current stage's slot.
* **Flags**: an agent on its slot is not frozen (it may have to step aside); the world terminates
  when the last stage (the goal) completes, and every agent's ``terminated`` is the world's.
  ``taken`` says which slots of the current stage are held (``finished`` too).
* **Rewards**: :func:`~swarmq_torch.sim.moving.move_rewards` with the task's ``move`` weights; no
  team bonus (``team_bonus`` is 0).
* **Render**: goal slots as targets (held ones grey), the goal region as the ROI, and the slots the
  formation would fill now (``v + o_k``) in ``COLOURS["slot"]``, under the agents.

The baselines' episodes (``swarmq evaluate --task move``) are this env's steps:
:func:`run_episodes` runs them here, a policy per chunk of maps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from torchrl.data import Unbounded

from swarmq_torch.envs.formation import TASK_ENVS, FormationEnv, snapshot
from swarmq_torch.sim import dynamics
from swarmq_torch.sim import move_guide as guide
from swarmq_torch.sim.moving import (
    N_MOVE_ACTIONS,
    STAY,
    MoveConfig,
    MoveMap,
    close_move_step,
    formation_fit,
    move_features,
    move_map,
    move_rewards,
    stage_distances,
)

SLOT_COLOUR = (250, 200, 60)


def task_world(m: MoveMap):
    """The world of map ``m`` as the env holds it: starts on the formation's slots, the goal slots
    as targets and the goal region as the ROI."""
    x0, y0 = (int(v) for v in m.goal.min(0))
    x1, y1 = (int(v) for v in m.goal.max(0))
    roi = (x0, y0, x1 - x0 + 1, y1 - y0 + 1)
    return dataclasses.replace(m.world, targets=m.goal.copy(), roi=roi)


class MoveEnv(FormationEnv):
    """Batched env of the moving task over ``maps`` (a ``MoveMap`` or a list; see the module
    docstring). ``move`` holds the reward weights (``MoveConfig()`` by default)."""

    n_actions = N_MOVE_ACTIONS
    action_names = ("up", "down", "left", "right", "stay")

    def __init__(self, maps: MoveMap | list[MoveMap], batch_size=1, move: MoveConfig | None = None,
                 max_steps: int = 1000, agent_blocking: bool = False, device="cpu",
                 seed: int | None = None, view_radius: int = 5, render_mode: str = "rgb_array",
                 resample_maps: bool = False, categorical_actions: bool = True,
                 agent_flags: bool = True):  # fmt: skip
        maps = [maps] if isinstance(maps, MoveMap) else list(maps)
        if not maps or not all(isinstance(m, MoveMap) for m in maps):
            raise ValueError("maps: expected a MoveMap or a non-empty list of MoveMap")
        if len({m.offsets.tobytes() for m in maps}) != 1:
            raise ValueError("maps: every map of one env must hold the same formation (offsets)")
        if len({m.stages.shape[0] for m in maps}) != 1:
            raise ValueError("maps: every map of one env must hold the same number of stages")
        self.maps, self.move = maps, move or MoveConfig()
        self._offsets = torch.as_tensor(maps[0].offsets, dtype=torch.int64)  # [K, 2]
        super().__init__([task_world(m) for m in maps], batch_size=batch_size, max_steps=max_steps,
                         roi_border="free", agent_blocking=agent_blocking, device=device, seed=seed,
                         obs="local", view_radius=view_radius, render_mode=render_mode,
                         resample_maps=resample_maps, categorical_actions=categorical_actions,
                         agent_flags=agent_flags)  # fmt: skip
        H = self.tables.height
        st = torch.as_tensor(np.stack([m.stages for m in maps]), dtype=torch.int64)
        self._stage_cells = (st[..., 0] * H + st[..., 1]).to(self.device)  # [M, n, K]
        self.n_stages = int(self._stage_cells.shape[1])
        B = self.batch_size[0]
        self.stage = torch.zeros(B, dtype=torch.int64, device=self.device)
        self.guided = self.move.guide != "none"
        self._guide = guide.guide_routes(maps, self.tables).to(self.device) if self.guided else None
        self.path_hint = self.guided and self.move.guide_path
        self._lag = self.move.guide_lag if self.guided else "l1"
        if self.path_hint or self._lag != "l1":
            obst = torch.as_tensor(np.stack([m.world.obstacles for m in maps]))
            self._walls = guide.padded_walls(obst, self.observer.r).to(self.device)
        self.ref = torch.zeros(B, dtype=torch.int64, device=self.device)
        self.waited = torch.zeros(B, dtype=torch.int64, device=self.device)

    @classmethod
    def from_config(cls, task, batch_size=1, worlds=None, maps: list[MoveMap] | None = None,
                    resample_maps=None, **kw) -> MoveEnv:  # fmt: skip
        """The env of a ``kind="move"`` task: ``maps`` (or ``worlds``, moving-task maps too: a
        method's pool or evaluation maps), else with a distribution its training pool (a map drawn
        per world at every reset), else its world as a moving-task map (``move_map``)."""
        if worlds is not None and maps is not None:
            raise ValueError("maps: give maps or worlds, not both")
        maps = worlds if maps is None else maps
        if maps is not None and not all(isinstance(m, MoveMap) for m in maps):
            raise ValueError("worlds: a moving-task env takes moving-task maps (MoveMap), not "
                             "worlds: task.map_set and task.train_pool give them")  # fmt: skip
        move = task.move or MoveConfig()
        if resample_maps is None:
            resample_maps = maps is None and task.maps is not None
        if maps is None:
            maps = (
                task.train_pool() if task.maps is not None else [move_map(task.make_world(), move)]
            )
        return cls(maps, batch_size=batch_size, move=move, max_steps=task.max_steps,
                   agent_blocking=task.agent_blocking, view_radius=task.view_radius,
                   resample_maps=bool(resample_maps), **kw)  # fmt: skip

    def to(self, device) -> MoveEnv:
        super().to(device)
        self._offsets = self._offsets.to(self.device)
        self._stage_cells = self._stage_cells.to(self.device)
        self.stage = self.stage.to(self.device)
        self.ref, self.waited = self.ref.to(self.device), self.waited.to(self.device)
        if self._guide is not None:
            self._guide = self._guide.to(self.device)
        if self.path_hint or self._lag != "l1":
            self._walls = self._walls.to(self.device)
        return self

    def _own_state(self) -> dict[str, torch.Tensor]:
        """The task's state besides the world's: the stage, and the guide's reference."""
        return {
            "stage": self.stage,
            **({"ref": self.ref, "waited": self.waited} if self.guided else {}),
        }

    def get_state(self) -> dict:
        return {
            **super().get_state(),
            **{k: snapshot(v) for k, v in self._own_state().items()},
        }

    def set_state(self, d: dict) -> None:
        own = self._own_state()
        if not isinstance(d, dict):
            raise ValueError("env state: expected a dict")
        B = self.batch_size[0]
        longest = int(self._guide.length.amax()) - 1 if self.guided else 0
        top = {"stage": self.n_stages - 1, "ref": longest, "waited": self.move.guide_wait}
        for k in own:
            v = d.get(k)
            if not isinstance(v, torch.Tensor) or v.shape != (B,) or v.dtype != torch.int64:
                raise ValueError(f"env state {k}: expected ({B},) int64")
            if bool(((v < 0) | (v > top[k])).any()):
                raise ValueError(f"env state {k}: outside 0..{top[k]}")
        super().set_state({k: v for k, v in d.items() if k not in own})
        for k in own:
            setattr(self, k, d[k].to(self.device))

    def reset_worlds(self, mask: torch.Tensor) -> None:
        super().reset_worlds(mask)
        if hasattr(self, "stage"):  # the parent's constructor resets before the stages exist
            m = mask.to(self.device)
            self.stage = torch.where(m, 0, self.stage)
            self.ref, self.waited = torch.where(m, 0, self.ref), torch.where(m, 0, self.waited)

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        super()._make_spec()
        B, K = self.batch_size[0], self.n_agents
        spec = self.observation_spec
        F = spec["agents", "observation"].shape[-1] + move_features(self.move)
        unb = lambda *s, dt=torch.float32: Unbounded(shape=s, dtype=dt, device=self.device)  # noqa: E731
        spec["agents", "observation"] = unb(B, K, F)
        spec["agents", "slot_offset"] = unb(B, K, 2)
        spec["agents", "goal_offset"] = unb(B, K, 2)
        spec["deviation"] = unb(B, 1, dt=torch.int64)
        spec["stage"] = unb(B, 1, dt=torch.int64)
        if self.move.guide != "none":
            spec["agents", "guide_offset"] = unb(B, K, 2)
            if self.move.guide_path:
                spec["agents", "guide_step"] = unb(B, K, 4)
            spec["guide"] = unb(B, 1, dt=torch.int64)

    # ------------------------------------------------------------------ state
    def slot_distances(self) -> torch.Tensor:
        """``[M, n, K, S]`` int32 BFS distance from every cell to agent ``k``'s slot in stage ``i``
        of each map (``S`` where unreachable): the moving task's shaping potential."""
        return torch.from_numpy(stage_distances(self.maps)).to(self.device)

    def goal(self) -> torch.Tensor:
        """``[B, K]`` every agent's slot (cell) in the world's current stage (the goal slot in the
        last)."""
        return self._stage_cells[self.map_idx, self.stage]

    def xy(self, cell: torch.Tensor) -> torch.Tensor:
        H = self.tables.height
        return torch.stack([cell // H, cell % H], -1)

    def fit(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(D [B], slots [B, K, 2])``: the deviation now and the slots it fits."""
        return self._fit(self.pos)

    def _fit(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        D, v = formation_fit(self.xy(pos), self._offsets)
        return D, v + self._offsets

    def legal_actions(self, map_idx: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        legal = super().legal_actions(map_idx, pos)  # [N, K, 4]: the moves
        return torch.cat([legal, torch.ones_like(legal[..., :1])], -1)  # stay is always legal

    def action_mask(self) -> torch.Tensor:
        return self.legal_actions(self.map_idx, self.pos)

    def flags(self):
        B, K = self.pos.shape
        term_w = (self.finished.all(1) & (self.stage == self.n_stages - 1))[:, None]
        trunc_w = (self.steps[:, None] >= self.max_steps) & ~term_w
        a_term = term_w[:, None, :].expand(B, K, 1)
        return term_w, trunc_w, a_term.clone(), trunc_w[:, None, :].expand(B, K, 1).clone()

    # ------------------------------------------------------------------ stepping
    def advance(self, action: torch.Tensor):
        a = self._check_action(action)
        running = ~self.over
        st = self.st
        held = torch.ones_like(st.taken)  # no target is taken in this phase
        out = dynamics.step(self.tables, st.map_idx, st.pos, a.clamp(max=STAY - 1), a == STAY,
                            held, running)  # fmt: skip
        goal = self.goal()
        home = out.pos == goal
        D, _ = formation_fit(self.xy(out.pos), self._offsets)
        lag = None
        if self.guided:  # from the slots the agents were shown, before the reference moves
            lag = self.guide_lag(
                self.map_idx, {"pos": out.pos, "stage": self.stage, "ref": self.ref}
            )
        r = move_rewards(self.move, home, D, home.all(1) & running, running, lag)
        last = self.stage == self.n_stages - 1
        done, success, end = close_move_step(st, out, r, goal, running, self.max_steps, last)
        if self.guided:
            self._step_guide(lag.amax(1), running)
        self.over = self.over | end
        self._next_stage(done & ~last & ~end)
        self.trajectory.append(self.pos.clone())
        return out, r, torch.zeros_like(r)

    def _step_guide(self, behind: torch.Tensor, running: torch.Tensor) -> None:
        """The guide's reference after a step (:func:`~swarmq_torch.sim.move_guide.advance_ref`;
        ``behind`` ``[B]`` the largest lag)."""
        last = self._guide.length[self.map_idx, self.stage] - 1
        self.ref, self.waited = guide.advance_ref(self.ref, self.waited, behind, last,
                                                  self.move.guide_slack, self.move.guide_wait,
                                                  running)  # fmt: skip

    def guided_slots(self, map_idx: torch.Tensor, state: dict) -> torch.Tensor:
        """``[N, K, 2]`` every agent's slot around the guide's reference in states ``state``
        (``stage``, ``ref`` ``[N]``) on maps ``map_idx``."""
        return guide.guided_slots(self._guide, map_idx, state["stage"].long(), state["ref"].long(),
                                  self.tables.height, self.tables.width)  # fmt: skip

    def guide_lag(self, map_idx: torch.Tensor, state: dict) -> torch.Tensor:
        """``[N, K]`` every agent's lag from its guided slot (``move.guide_lag``: L1, the way
        inside the local view, or the way over the map): what the reference waits on,
        ``guide_reward`` pays and the guide's shaping potential is (over ``coef``)."""
        if self._lag == "way":
            return self._window_ways(map_idx, state, "window")[1]
        if self._lag == "map":
            xy, slots, step = self._guide_args(map_idx, state)
            N, K = xy.shape[:2]
            r = self.observer.r
            way = guide.map_ways(self._walls, map_idx.repeat_interleave(K), (xy + r).flatten(0, 1),
                                 (slots + r).flatten(0, 1), step.flatten(0, 1))[1]  # fmt: skip
            return way.view(N, K)
        return guide.lag(self.xy(state["pos"].long()), self.guided_slots(map_idx, state))

    def _next_stage(self, worlds: torch.Tensor) -> None:
        """Worlds whose formation completed a stage go on to the next: the slots held and their
        arrival steps are those of the new stage (and the guide's reference starts its route)."""
        self.stage = torch.where(worlds, self.stage + 1, self.stage)
        self.ref = torch.where(worlds, 0, self.ref)
        self.waited = torch.where(worlds, 0, self.waited)
        st = self.st
        home = st.pos == self.goal()
        w = worlds[:, None]
        st.finished.copy_(torch.where(w, home, st.finished))
        st.taken.copy_(torch.where(w, home, st.taken))
        st.finish_step.copy_(torch.where(w, torch.where(home, st.step[:, None], 0), st.finish_step))

    @property
    def obs_size(self) -> int:
        return self.observer.size + move_features(self.move)

    def obs_state(self) -> dict[str, torch.Tensor]:
        state = {
            **super().obs_state(),
            "stage": self.stage,
            **({"ref": self.ref} if self.guided else {}),
        }
        if self.path_hint:  # a function of the rest, kept so that a replay need not redo its BFS
            state["hint"] = self._path_bits(self.map_idx, state)
        return state

    def _path_bits(self, map_idx: torch.Tensor, state: dict) -> torch.Tensor:
        """``[N, K]`` uint8 the path bits of states ``state`` (:meth:`_window_ways`)."""
        return self._window_ways(map_idx, state, self.move.guide_reach)[0]

    def _window_ways(self, map_idx: torch.Tensor, state: dict,
                     reach: str) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """:func:`~swarmq_torch.sim.move_guide.window_ways` of states ``state`` on maps
        ``map_idx``: the path bits (looked for as far as ``reach``) and the way to the guided
        slot (inside the window whatever ``reach``)."""
        xy, slots, step = self._guide_args(map_idx, state)
        return guide.window_ways(
            self._walls, map_idx, xy, slots, step, self.observer.r, reach=reach
        )

    def _guide_args(self, map_idx: torch.Tensor, state: dict) -> tuple[torch.Tensor, ...]:
        """``(xy [N, K, 2], slots [N, K, 2], step_xy [N, K, 4, 2])``: the agents' cells, their
        guided slots and their moves' displacements (0 into a wall) in states ``state``."""
        pos = state["pos"].long()
        xy = self.xy(pos)
        nxt = self.tables.next_state[map_idx[:, None], pos]  # [N, K, 4]
        return xy, self.guided_slots(map_idx, state), self.xy(nxt) - xy[..., None, :]

    def obs_state_spec(self) -> dict:
        spec = {**super().obs_state_spec(), "stage": ((), torch.int32, self.n_stages - 1)}
        if self.guided:
            spec["ref"] = ((), torch.int32, int(self._guide.length.amax()) - 1)
        if self.path_hint:
            spec["hint"] = ((self.n_agents,), torch.uint8, 15)
        return spec

    def observe_state(self, map_idx: torch.Tensor, state: dict) -> dict:
        d = super().observe_state(map_idx, state)
        W, H = self.tables.width, self.tables.height
        scale = torch.tensor([W, H], dtype=torch.float32, device=self.device)
        pos = state["pos"].long()
        p = self.xy(pos)
        _, slots = self._fit(pos)
        slot = (slots - p).float() / scale
        goal_cells = self._stage_cells[map_idx, state["stage"].long()]
        goal = (self.xy(goal_cells) - p).float() / scale
        extra = [slot, goal]
        if self.guided:
            # In view radii, clipped: the guided slot is a few cells away, and 1 / M1 per cell
            # (the other offsets' scale) is too fine a signal to follow it by.
            off = (self.guided_slots(map_idx, state) - p).float() / self.observer.r
            d["guide_offset"] = off.clamp(-1.0, 1.0)
            extra.append(d["guide_offset"])
        if self.path_hint:
            d["guide_step"] = guide.unpack_steps(state["hint"])
            extra.append(d["guide_step"])
        d["observation"] = torch.cat([d["observation"], *extra], -1)
        d["slot_offset"], d["goal_offset"] = slot, goal
        return d

    def _obs(self, took, entered, bonus, reward=None):
        td = super()._obs(took, entered, bonus, reward)
        td["deviation"] = self.fit()[0][:, None]
        td["stage"] = self.stage[:, None].clone()
        if self.guided:
            td["guide"] = self.ref[:, None].clone()
        return td

    def _paint_extra(self, img: torch.Tensor, col: dict) -> None:
        W, H = self.tables.width, self.tables.height
        _, slots = self.fit()
        inside = (
            (slots[..., 0] >= 0) & (slots[..., 0] < W) & (slots[..., 1] >= 0) & (slots[..., 1] < H)
        )
        B, K = self.pos.shape
        rows = torch.arange(B, device=self.device)[:, None].expand(B, K)
        cell = slots[..., 0] * H + slots[..., 1]
        img[rows[inside], cell[inside]] = torch.tensor(SLOT_COLOUR, dtype=torch.uint8,
                                                       device=self.device)  # fmt: skip


TASK_ENVS["move"] = MoveEnv


# --------------------------------------------------------------------------- episodes
#: ``(pos [B, K], t, stage [B]) -> actions [B, K]`` in 0..4 (``stage``: each world's current stage).
Policy = Callable[[torch.Tensor, int, torch.Tensor], torch.Tensor]


@torch.no_grad()
def run_episodes(make_policy, maps: list[MoveMap], max_steps: int, agent_blocking: bool = False,
                 chunk: int = 100, on_step=None, **env_kw) -> list[dict]:  # fmt: skip
    """One episode of the policy ``make_policy(maps, tables) -> Policy`` (or of
    ``make_policy.bind(env)``, a policy that reads the env's observation) on every map (one shape),
    ``chunk`` maps at a time; one row of :data:`~swarmq_torch.sim.moving.MOVE_METRICS` per map.
    ``on_step(env)`` is called at the start and after every step (e.g. to draw frames); ``env_kw``
    go to the env (``view_radius``, ``move``, ``device``)."""
    rows: list[dict] = []
    for lo in range(0, len(maps), chunk):
        part = maps[lo : lo + chunk]
        rows += _run_chunk(make_policy, part, max_steps, agent_blocking, on_step, env_kw)
    return rows


def _run_chunk(make_policy, part: list[MoveMap], max_steps: int, blocking: bool,
               on_step, env_kw: dict) -> list[dict]:  # fmt: skip
    env = MoveEnv(part, batch_size=len(part), max_steps=max_steps, agent_blocking=blocking,
                  **env_kw)  # fmt: skip
    policy = (
        make_policy.bind(env) if hasattr(make_policy, "bind") else make_policy(part, env.tables)
    )
    watch = on_step or (lambda env: None)
    watch(env)
    B, K = env.pos.shape
    dev = env.device
    makespan = torch.full((B,), max_steps, dtype=torch.int64, device=dev)
    dev_sum, dev_max, exact, steps = (
        torch.zeros(B, dtype=torch.int64, device=dev) for _ in range(4)
    )
    for t in range(1, max_steps + 1):
        running = ~env.over
        env.advance(policy(env.pos.clone(), t - 1, env.stage.clone()))
        D, _ = env.fit()
        dev_sum += torch.where(running, D, 0)
        dev_max = torch.where(running, torch.maximum(dev_max, D), dev_max)
        exact += (running & (D == 0)).long()
        steps += running.long()
        ok = env.flags()[0][:, 0]
        makespan = torch.where(running & ok, t, makespan)
        watch(env)
        if bool(env.over.all()):
            break
    soc = torch.where(ok, env.st.finish_step.sum(1), K * max_steps)
    moves, stages = env.st.ep_agent_steps, env.stage + ok.long()
    return [{"success_rate": float(ok[b]), "makespan": float(makespan[b]),
             "sum_of_costs": float(soc[b]), "formation_deviation": float(dev_sum[b]) / max(1, int(steps[b])),
             "max_deviation": float(dev_max[b]), "exact_share": float(exact[b]) / max(1, int(steps[b])),
             "moves": float(moves[b]), "stages_done": float(stages[b])} for b in range(B)]  # fmt: skip
