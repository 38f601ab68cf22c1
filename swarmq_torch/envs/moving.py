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

from swarmq_torch.envs.formation import TASK_ENVS, FormationEnv
from swarmq_torch.sim import dynamics
from swarmq_torch.sim.moving import (
    MOVE_FEATURES,
    N_MOVE_ACTIONS,
    STAY,
    MoveConfig,
    MoveMap,
    close_move_step,
    formation_fit,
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
        self.stage = torch.zeros(self.batch_size[0], dtype=torch.int64, device=self.device)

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
        return self

    def get_state(self) -> dict:
        return {**super().get_state(), "stage": self.stage.detach().cpu()}

    def set_state(self, d: dict) -> None:
        stage = d.get("stage") if isinstance(d, dict) else None
        B = self.batch_size[0]
        if not isinstance(stage, torch.Tensor) or stage.shape != (B,) or stage.dtype != torch.int64:
            raise ValueError(f"env state stage: expected ({B},) int64")
        if bool(((stage < 0) | (stage >= self.n_stages)).any()):
            raise ValueError(f"env state stage: outside 0..{self.n_stages - 1}")
        super().set_state({k: v for k, v in d.items() if k != "stage"})
        self.stage = stage.to(self.device)

    def reset_worlds(self, mask: torch.Tensor) -> None:
        super().reset_worlds(mask)
        if hasattr(self, "stage"):  # the parent's constructor resets before the stages exist
            self.stage = torch.where(mask.to(self.device), 0, self.stage)

    # ------------------------------------------------------------------ specs
    def _make_spec(self) -> None:
        super()._make_spec()
        B, K = self.batch_size[0], self.n_agents
        spec = self.observation_spec
        F = spec["agents", "observation"].shape[-1] + 4
        unb = lambda *s, dt=torch.float32: Unbounded(shape=s, dtype=dt, device=self.device)  # noqa: E731
        spec["agents", "observation"] = unb(B, K, F)
        spec["agents", "slot_offset"] = unb(B, K, 2)
        spec["agents", "goal_offset"] = unb(B, K, 2)
        spec["deviation"] = unb(B, 1, dt=torch.int64)
        spec["stage"] = unb(B, 1, dt=torch.int64)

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

    def action_mask(self) -> torch.Tensor:
        legal = ~self.tables.collide[self.map_idx[:, None], self.pos]  # [B, K, 4]
        return torch.cat([legal, torch.ones_like(legal[..., :1])], -1)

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
        r = move_rewards(self.move, home, D, home.all(1) & running, running)
        last = self.stage == self.n_stages - 1
        done, success, end = close_move_step(st, out, r, goal, running, self.max_steps, last)
        self.over = self.over | end
        self._next_stage(done & ~last & ~end)
        self.trajectory.append(self.pos.clone())
        return out, r, torch.zeros_like(r)

    def _next_stage(self, worlds: torch.Tensor) -> None:
        """Worlds whose formation completed a stage go on to the next: the slots held and their
        arrival steps are those of the new stage."""
        self.stage = torch.where(worlds, self.stage + 1, self.stage)
        st = self.st
        home = st.pos == self.goal()
        w = worlds[:, None]
        st.finished.copy_(torch.where(w, home, st.finished))
        st.taken.copy_(torch.where(w, home, st.taken))
        st.finish_step.copy_(torch.where(w, torch.where(home, st.step[:, None], 0), st.finish_step))

    @property
    def obs_size(self) -> int:
        return self.observer.size + MOVE_FEATURES

    def obs_state(self) -> dict[str, torch.Tensor]:
        return {**super().obs_state(), "stage": self.stage}

    def obs_state_spec(self) -> dict:
        return {**super().obs_state_spec(), "stage": ((), torch.int32, self.n_stages - 1)}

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
        d["observation"] = torch.cat([d["observation"], slot, goal], -1)
        d["slot_offset"], d["goal_offset"] = slot, goal
        return d

    def _obs(self, took, entered, bonus, reward=None):
        td = super()._obs(took, entered, bonus, reward)
        td["deviation"] = self.fit()[0][:, None]
        td["stage"] = self.stage[:, None].clone()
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
