"""The pure tensor core: transition tables, one synchronous step over ``[B, K]`` agents, rewards.

Nothing here builds TensorDicts or draws random numbers; the env, the learners and every backend
call these same functions (or, for the fused kernel, are tested equal to them step for step).

Rules of one step (the paper's Section II and Algorithm 1's inner loop, in agent index order):

1. An *active* agent (its world running, the agent not yet on a target) moves by its action. A move
   off the grid or onto an obstacle leaves it in place and counts as a collision. With
   ``roi_border="wall"`` a move from inside the ROI to outside is a collision too.
2. With ``agent_blocking`` (off by default; the paper names no agent-agent collisions) a move onto a
   cell held by another agent (lower-index agents having already moved) is a collision as well.
3. An agent that lands on a *free* target takes it and stops for the rest of the episode. Two agents
   landing on the same free target in one step: the lower index takes it. A taken target can be
   walked over and stops nobody else.
4. The episode terminates when every target is taken and is truncated at ``max_steps`` steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from swarmq_torch.config import Choice, Float, checked, validate_fields
from swarmq_torch.config import check_choice as _check_choice
from swarmq_torch.sim.world import ACTION_DELTAS, N_ACTIONS, World

BONUS_MODES = ("none", "td", "add")
ROI_BORDERS = ("free", "wall")
#: Largest reward magnitude: a return over 1000 steps, or a Q-value r / (1 - gamma), stays far inside
#: float32's range, so no table or return overflows to inf or NaN.
REWARD_MAX = 1e6


@dataclass
class RewardScheme:
    """Rewards as data. SQL uses ``target=10, roi=0, bonus='td'``; the sub-task-1 scheme of SQL-D and
    SQL-SIE uses ``target=0, roi=10, bonus='none'`` (Section V.C.1)."""

    collision: float = checked(-1.0, Float(-REWARD_MAX, REWARD_MAX))
    """On a collision (off-grid, obstacle, ROI wall, or another agent when blocking)."""
    target: float = checked(10.0, Float(-REWARD_MAX, REWARD_MAX))
    """On taking a free target."""
    roi: float = checked(0.0, Float(-REWARD_MAX, REWARD_MAX))
    """On entering the ROI from outside."""
    step: float = checked(0.0, Float(-REWARD_MAX, REWARD_MAX))
    """On every move of an agent still active, added to the others (0 in the paper's schemes)."""
    team_success: float = checked(10.0, Float(-REWARD_MAX, REWARD_MAX))
    """End-of-episode bonus r+ to every agent when all targets are taken."""
    team_fail_on_target: float = checked(-1.0, Float(-REWARD_MAX, REWARD_MAX))
    """End-of-episode bonus to an agent on a target when some target is still free."""
    team_fail_off_target: float = checked(-2.0, Float(-REWARD_MAX, REWARD_MAX))
    """End-of-episode bonus to an agent on no target when some target is still free."""
    bonus: str = checked("td", Choice(choices=BONUS_MODES))
    """How the bonus reaches the Q-table: none | td (a terminal TD update of the agent's last
    state-action pair with the bonus as reward, bootstrapping from its final cell when that pair did
    not end it) | add (Q += alpha * bonus on that pair)."""

    def __post_init__(self) -> None:
        validate_fields(self)


def sql_rewards(**kw) -> RewardScheme:
    return RewardScheme(**{"target": 10.0, "roi": 0.0, "bonus": "td", **kw})


def subtask1_rewards(**kw) -> RewardScheme:
    return RewardScheme(**{"target": 0.0, "roi": 10.0, "bonus": "none", **kw})


@dataclass
class Tables:
    """Precomputed rules of ``M`` maps of one shape (``S`` cells, ``K`` agents, ``R`` ROI cells).

    ``next_state[m, s, a]`` already applies collisions (the agent stays), ``collide[m, s, a]`` flags them.
    """

    width: int
    height: int
    next_state: torch.Tensor  # [M, S, A] int64
    collide: torch.Tensor  # [M, S, A] bool
    target_of: torch.Tensor  # [M, S] int64, target index at the cell or -1
    in_roi: torch.Tensor  # [M, S] bool
    roi_local: torch.Tensor  # [M, S] int64, ROI-local index or -1
    roi_cells: torch.Tensor  # [M, R] int64, global cell of each ROI-local index
    starts: torch.Tensor  # [M, K] int64 cells
    targets: torch.Tensor  # [M, K] int64 cells
    roi_border: str = "free"
    agent_blocking: bool = False
    meta: dict = field(default_factory=dict)

    @property
    def n_maps(self) -> int:
        return self.next_state.shape[0]

    @property
    def n_states(self) -> int:
        return self.next_state.shape[1]

    @property
    def n_agents(self) -> int:
        return self.starts.shape[1]

    @property
    def n_roi_states(self) -> int:
        return self.roi_cells.shape[1]

    def to(self, device) -> Tables:
        kw = {
            k: (v.to(device) if isinstance(v, torch.Tensor) else v)
            for k, v in self.__dict__.items()
        }
        return Tables(**kw)


def build_tables(
    worlds: World | list[World], roi_border: str = "free", agent_blocking: bool = False, device=None
) -> Tables:
    _check_choice("roi_border", roi_border, ROI_BORDERS)
    if isinstance(worlds, World):
        worlds = [worlds]
    w0 = worlds[0]
    for w in worlds[1:]:
        if (w.width, w.height, w.n_agents, w.roi[2:]) != (
            w0.width,
            w0.height,
            w0.n_agents,
            w0.roi[2:],
        ):
            raise ValueError(
                "worlds: every map in one batch must share width, height, agents and ROI size"
            )
    W, H = w0.width, w0.height
    S = W * H
    xs, ys = np.meshgrid(np.arange(W), np.arange(H), indexing="ij")
    xs, ys = xs.reshape(-1), ys.reshape(-1)  # flat order is s = x * H + y
    ns, col, tgt, inr, loc, rcells, st, tg = [], [], [], [], [], [], [], []
    for w in worlds:
        obst = w.obstacles.reshape(-1)
        roi_mask = w.in_rect(w.roi, xs, ys)
        nxt = np.empty((S, N_ACTIONS), dtype=np.int64)
        hit = np.empty((S, N_ACTIONS), dtype=bool)
        for a, (dx, dy) in enumerate(ACTION_DELTAS):
            nx, ny = xs + dx, ys + dy
            off = (nx < 0) | (nx >= W) | (ny < 0) | (ny >= H)
            s2 = np.where(off, 0, nx * H + ny)
            bad = off | obst[s2]
            if roi_border == "wall":
                bad |= roi_mask & ~roi_mask[s2]
            nxt[:, a] = np.where(bad, np.arange(S), s2)
            hit[:, a] = bad
        t_of = np.full(S, -1, dtype=np.int64)
        t_of[w.target_states()] = np.arange(w.n_agents)
        lo = np.full(S, -1, dtype=np.int64)
        lo[roi_mask] = w.roi_local(xs[roi_mask], ys[roi_mask])
        rc = np.empty(w.n_roi_states, dtype=np.int64)
        rc[lo[roi_mask]] = np.flatnonzero(roi_mask)
        ns.append(nxt)
        col.append(hit)
        tgt.append(t_of)
        inr.append(roi_mask)
        loc.append(lo)
        rcells.append(rc)
        st.append(w.start_states())
        tg.append(w.target_states())

    def T(a, dt=None):
        return torch.as_tensor(np.stack(a), device=device, dtype=dt)

    return Tables(
        width=W,
        height=H,
        next_state=T(ns, torch.int64),
        collide=T(col, torch.bool),
        target_of=T(tgt, torch.int64),
        in_roi=T(inr, torch.bool),
        roi_local=T(loc, torch.int64),
        roi_cells=T(rcells, torch.int64),
        starts=T(st, torch.int64),
        targets=T(tg, torch.int64),
        roi_border=roi_border,
        agent_blocking=agent_blocking,
    )


@dataclass
class StepOut:
    """Result of :func:`step`; every tensor is ``[B, K]`` unless noted."""

    pos: torch.Tensor  # new cells
    active: torch.Tensor  # the agent moved (was active) this step
    collided: torch.Tensor
    took: torch.Tensor  # took a target this step
    took_target: torch.Tensor  # index of that target, -1 otherwise
    entered_roi: torch.Tensor  # moved from outside the ROI to inside
    finished: torch.Tensor  # on a target (after this step)
    taken: torch.Tensor  # [B, K(targets)] taken targets (after this step)


def step(
    tables: Tables,
    map_idx: torch.Tensor,
    pos: torch.Tensor,
    action: torch.Tensor,
    finished: torch.Tensor,
    taken: torch.Tensor,
    running: torch.Tensor | None = None,
) -> StepOut:
    """One synchronous step of ``B`` worlds of ``K`` agents.

    Args:
        map_idx: ``[B]`` the map of each world (index into ``tables``).
        pos, action: ``[B, K]`` int64 cells and actions (0 up, 1 down, 2 left, 3 right).
        finished: ``[B, K]`` bool, agents already on a target (they do not move).
        taken: ``[B, K]`` bool, targets already taken.
        running: ``[B]`` bool, worlds that step (others are left as they are); default all.
    """
    B, K = pos.shape
    if running is None:
        running = torch.ones(B, dtype=torch.bool, device=pos.device)
    active = running[:, None] & ~finished
    m = map_idx[:, None].expand(B, K)
    a = action.clamp(0, N_ACTIONS - 1)
    s2 = tables.next_state[m, pos, a]
    collided = tables.collide[m, pos, a] & active
    s2 = torch.where(active, s2, pos)
    if tables.agent_blocking:
        # Sequential by design: agent k sees the cells of lower-index agents after their moves.
        s2 = s2.clone()
        collided = collided.clone()
        cur = pos.clone()
        for k in range(K):
            others = torch.cat([cur[:, :k], cur[:, k + 1 :]], dim=1)
            blocked = (
                active[:, k] & (others == s2[:, k : k + 1]).any(dim=1) & (s2[:, k] != pos[:, k])
            )
            s2[:, k] = torch.where(blocked, pos[:, k], s2[:, k])
            collided[:, k] |= blocked
            cur[:, k] = s2[:, k]
    cand = tables.target_of[m, s2]  # [B, K]
    cand_c = cand.clamp(min=0)
    valid = active & (cand >= 0) & ~torch.gather(taken, 1, cand_c)
    # Index order within the step: the lowest agent index among claimants of a free target takes it.
    kk = torch.arange(K, device=pos.device).expand(B, K)
    claim = torch.where(valid, kk, torch.full_like(kk, K))
    first = torch.full((B, taken.shape[1]), K, dtype=torch.int64, device=pos.device)
    first = first.scatter_reduce(1, cand_c, claim, reduce="amin", include_self=True)
    took = valid & (torch.gather(first, 1, cand_c) == kk)
    took_target = torch.where(took, cand, torch.full_like(cand, -1))
    in_roi = tables.in_roi[m, pos]
    entered = active & ~in_roi & tables.in_roi[m, s2]
    # Only winners are True and a target has at most one winner; amax keeps a loser's False from
    # overwriting it.
    hit = (
        torch.zeros(taken.shape, dtype=torch.int64, device=pos.device)
        .scatter_reduce(1, cand_c, took.long(), reduce="amax", include_self=True)
        .bool()
    )
    new_taken = taken | hit
    return StepOut(
        pos=s2,
        active=active,
        collided=collided,
        took=took,
        took_target=took_target,
        entered_roi=entered,
        finished=finished | took,
        taken=new_taken,
    )


def step_rewards(scheme: RewardScheme, out: StepOut, dtype=torch.float32) -> torch.Tensor:
    """``[B, K]`` per-step rewards of ``out`` under ``scheme``."""
    r = out.collided.to(dtype) * scheme.collision
    if scheme.target:
        r = r + out.took.to(dtype) * scheme.target
    if scheme.roi:
        r = r + out.entered_roi.to(dtype) * scheme.roi
    if scheme.step:
        r = r + out.active.to(dtype) * scheme.step
    return r


def team_bonus(scheme: RewardScheme, finished: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """``[B, K]`` end-of-episode bonus (Section V.C.1): r+ to all on success, else r- for agents on a
    target and the larger r- for agents on none."""
    fail = torch.where(
        finished,
        torch.full(finished.shape, scheme.team_fail_on_target, device=finished.device),
        torch.full(finished.shape, scheme.team_fail_off_target, device=finished.device),
    )
    return torch.where(success[:, None], torch.full_like(fail, scheme.team_success), fail)
