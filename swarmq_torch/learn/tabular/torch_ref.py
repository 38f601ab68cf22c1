"""The reference backend: one batched step at a time in plain torch ops (CPU or CUDA).

This is the specification the fused kernels are tested against, step for step. Decisions within a step
are synchronous (every agent decides from the state at the start of the step, Section II); moves,
target taking and updates to shared tables are then resolved in agent index order.
"""

from __future__ import annotations

import torch

from swarmq_torch import rng
from swarmq_torch.learn.seam import table_values
from swarmq_torch.learn.tabular.rules import (
    Transitions,
    egreedy,
    learn,
    share_across_groups,
    share_within_worlds,
)
from swarmq_torch.learn.tabular.state import Context, RunState, reset_worlds, steps_so_far
from swarmq_torch.sim import dynamics
from swarmq_torch.sim.episode import close_step, episode_bonus


def _select_targets(ctx: Context, st: RunState, need: torch.Tensor, roi_mode: torch.Tensor) -> None:
    """Eq. 5 for the agents in ``need``: ``k* = argmax_k max_a Q^k(s, a)`` over free targets (ties to
    the lowest k); with ``roi_reserve`` targets chosen by other ROI agents are skipped when possible."""
    tb = ctx.tables
    B, K = st.pos.shape
    loc = tb.roi_local[st.map_idx[:, None], st.pos].clamp(min=0)  # [B, K]
    Kt = st.qroi.shape[1]
    bb = torch.arange(B, device=st.pos.device)[:, None, None]
    kt = torch.arange(Kt, device=st.pos.device)[None, None, :]
    score = st.qroi[bb, kt, loc[:, :, None]].amax(-1)  # [B, K, Kt]
    ninf = torch.tensor(float("-inf"), device=score.device)
    score = torch.where(st.taken[:, None, :], ninf, score)
    if not ctx.roi_reserve:
        st.chosen.copy_(torch.where(need, score.argmax(-1), st.chosen))
        return
    # Sequential by index: agent k sees the choices that agents < k made this step.
    for k in range(K):
        nk = need[:, k]
        if not nk.any():
            continue
        others = roi_mode.clone()
        others[:, k] = False
        ch = st.chosen.clamp(min=0)
        res = torch.zeros((B, Kt), dtype=torch.int64, device=score.device)
        res = res.scatter_reduce(1, ch, (others & (st.chosen >= 0)).long(), reduce="amax").bool()
        free_sc = torch.where(res, ninf, score[:, k])
        pick = torch.where(torch.isinf(free_sc).all(-1), score[:, k].argmax(-1), free_sc.argmax(-1))
        st.chosen[:, k] = torch.where(nk, pick, st.chosen[:, k])


def step_once(ctx: Context, st: RunState, record: list | None = None) -> None:
    """Advance every running world of ``st`` by one step (in place); ``record`` (a list) gets the
    step's :class:`~swarmq_torch.learn.tabular.rules.Transitions`."""
    tb = ctx.tables
    B, K = st.pos.shape
    dev = st.pos.device
    T = ctx.episodes
    running = (st.ep < T) & ~st.waiting
    if not bool(running.any()):
        return
    m = st.map_idx[:, None].expand(B, K)
    kk = torch.arange(K, device=dev)
    active = running[:, None] & ~st.finished

    ekey = rng.episode_key(rng.world_key(ctx.seed, st.world_id), st.ep)
    u, v = rng.draws(ekey[:, None], st.step[:, None] * K + kk[None, :])
    thr = explore_thresholds(ctx, st)[:, None]

    # Mode: decomposed agents inside the ROI follow the ROI tables.
    if ctx.decompose:
        roi_mode = tb.in_roi[m, st.pos] & active
        st.chosen.copy_(torch.where(roi_mode, st.chosen, torch.full_like(st.chosen, -1)))
        ch = st.chosen.clamp(min=0)
        need = roi_mode & ((st.chosen < 0) | torch.gather(st.taken, 1, ch) | ctx.reselect_every)
        if bool(need.any()):
            _select_targets(ctx, st, need, roi_mode)
    else:
        roi_mode = torch.zeros_like(active)

    qrow = table_values(st.q1, st.pos)
    if ctx.decompose:
        loc = tb.roi_local[m, st.pos].clamp(min=0)
        bb = torch.arange(B, device=dev)[:, None]
        q_roi = st.qroi[bb, st.chosen.clamp(min=0), loc]
        qrow = torch.where(roi_mode[..., None], q_roi, qrow)
    can_explore = ~roi_mode | ctx.roi_explore
    action = egreedy(qrow, u, v, thr, "first" if ctx.tie_first else "random", can_explore)

    out = dynamics.step(tb, st.map_idx, st.pos, action, st.finished, st.taken, running)
    r = dynamics.step_rewards(ctx.scheme, out)

    upd = out.active & ~roi_mode
    if record is not None or ctx.learn:
        term = out.took | (out.entered_roi if ctx.decompose else torch.zeros_like(out.took))
        tr = Transitions(st.pos, action, r, out.pos, term, upd)
    if record is not None:
        record.append(tr)
    if ctx.learn:
        learn(st.q1, tr, ctx.alpha, ctx.gamma)
        if ctx.share_within:
            _mark_dirty(st, st.pos, upd)
        st.last_s.copy_(torch.where(upd, st.pos, st.last_s))
        st.last_a.copy_(torch.where(upd, action, st.last_a))
        st.last_term.copy_(torch.where(upd, term, st.last_term))
        if ctx.decompose and ctx.roi_learn:
            _roi_learn(ctx, st, out, action, roi_mode)

    success, end = close_step(st, out, r, running, ctx.max_steps)
    if bool(end.any()):
        end_episodes(ctx, st, end, success)


def explore_thresholds(ctx: Context, st: RunState) -> torch.Tensor:
    """``[B]`` the epsilon threshold of each world's current step (by episode, or by step)."""
    if not ctx.eps_per_step:
        return ctx.eps_thr[st.ep.clamp(max=ctx.episodes - 1)]
    n = steps_so_far(st) + st.step
    return ctx.eps_thr[n.clamp(max=ctx.eps_thr.shape[0] - 1)]


def _mark_dirty(st: RunState, cells: torch.Tensor, mask: torch.Tensor) -> None:
    b, k = mask.nonzero(as_tuple=True)
    st.dirty[b, cells[b, k]] = True


def _roi_learn(ctx: Context, st: RunState, out, action, roi_mode) -> None:
    """Sub-task-2 learning (option): Q^k* learns +roi_target_reward on reaching target k*, the
    collision penalty otherwise; reaching a target or leaving the ROI ends it. Agents share the ROI
    tables, so updates run in index order."""
    tb = ctx.tables
    B, K = st.pos.shape
    m = st.map_idx
    al = torch.tensor(ctx.alpha, dtype=torch.float32)
    g = torch.tensor(ctx.gamma, dtype=torch.float32)
    bidx = torch.arange(B, device=st.pos.device)
    for k in range(K):
        mk = roi_mode[:, k] & out.active[:, k]
        if not bool(mk.any()):
            continue
        c = st.chosen[:, k].clamp(min=0)
        ls = tb.roi_local[m, st.pos[:, k]].clamp(min=0)
        s2 = out.pos[:, k]
        ls2 = tb.roi_local[m, s2]
        hit = out.took[:, k] & (out.took_target[:, k] == c)
        r = out.collided[:, k].float() * ctx.scheme.collision + hit.float() * ctx.roi_target_reward
        term = out.took[:, k] | (ls2 < 0)
        q = st.qroi[bidx, c, ls, action[:, k]]
        qn = st.qroi[bidx, c, ls2.clamp(min=0)].amax(-1)
        tgt = torch.where(term, r, r + g * qn)
        new = q + al * (tgt - q)
        st.qroi[bidx, c, ls, action[:, k]] = torch.where(mk, new, q)


def end_episodes(ctx: Context, st: RunState, end: torch.Tensor, success: torch.Tensor) -> None:
    sch = ctx.scheme
    if sch.bonus != "none":
        rb = episode_bonus(sch, st, end, success)
        if ctx.learn:
            mask = end[:, None] & (st.last_a >= 0)
            tr = Transitions(st.last_s, st.last_a.clamp(min=0), rb, st.pos, st.last_term, mask)
            learn(st.q1, tr, ctx.alpha, ctx.gamma, additive=sch.bonus == "add")
            if ctx.share_within:
                _mark_dirty(st, st.last_s, mask)
        st.ret.add_(rb)

    fs = torch.where(st.finished, st.finish_step, torch.full_like(st.finish_step, ctx.max_steps))
    team = fs.amax(1)
    b = end.nonzero(as_tuple=True)[0]
    e = st.ep[b]
    st.out_team[b, e] = team[b]
    st.out_first[b, e] = fs.amin(1)[b]
    st.out_last[b, e] = torch.where(st.finished, st.finish_step, 0).amax(1)[b]
    st.out_success[b, e] = success[b]
    st.out_on_targets[b, e] = st.finished.long().sum(1)[b]
    st.out_collisions[b, e] = st.coll.sum(1)[b]
    st.out_agent_steps[b, e] = st.ep_agent_steps[b]
    st.out_return[b, e] = st.ret[b]

    due = end & (((st.ep + 1) % ctx.share_period) == 0)
    if ctx.learn and ctx.share_within and bool(due.any()):
        share_within_worlds(st.q1, due)  # the full Eq. 6; the kernel reduces only dirty cells
        st.dirty[due] = False
    if ctx.learn and ctx.share_across:
        st.period_score.add_(torch.where(end, team, torch.zeros_like(team)))
        st.waiting.copy_(st.waiting | due)
    st.ep.add_(end.long())
    reset_worlds(ctx, st, end)
    if ctx.learn and ctx.share_across:
        W = ctx.group
        wg = st.waiting.view(-1, W)
        ready = wg.all(1)
        if bool(ready.any()):
            strategy = "average" if ctx.sae_average else "best"
            share_across_groups(st.q1, ready, W, strategy, st.period_score)
            wg[ready] = False
            st.period_score.view(-1, W)[ready] = 0


def run_steps(ctx: Context, st: RunState, n: int) -> None:
    for _ in range(n):
        step_once(ctx, st)


__all__ = ["step_once", "run_steps", "end_episodes"]
