"""The fused CPU backend: a numba kernel that runs many steps of every world over the tensors' memory.

It implements exactly the rules of :mod:`swarmq_torch.learn.tabular.torch_ref` (and is tested equal to it
step for step, bit for bit): the same counter-based draws, the same float32 arithmetic in the same
order. Worlds (SAE groups) are independent, so they run in parallel threads without changing results.

The kernel is serial and releases the GIL (``nogil``); :func:`run_steps` splits the groups of worlds over
a pool of Python threads. This compiles in less than half the time of numba's ``parallel=True`` (the
parfor passes dominate a cold compile; docs/benchmarks.md) at the same speed.
"""

from __future__ import annotations

import os
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False

import torch

from swarmq_torch import rng
from swarmq_torch.learn.tabular.state import Context, RunState, steps_so_far
from swarmq_torch.rng import GOLDEN
from swarmq_torch.rng import MASK32 as MASK

if AVAILABLE:
    _mix, _draws = rng.numba_twins()  # rng.mix32 and rng.draws, compiled

    @njit(inline="always")
    def _qmax(q, b, k, s):
        """``max_a q[b, k, s, a]`` (first maximum; float32)."""
        mx = q[b, k, s, 0]
        for a in range(1, q.shape[3]):
            if q[b, k, s, a] > mx:
                mx = q[b, k, s, a]
        return mx

    @njit(inline="always")
    def _td(q, r, qn, term, al, g):
        """qfunction.q_update for one entry: ``q + alpha * (target - q)``, no bootstrap if terminal."""
        tgt = r if term else r + g * qn
        return q + al * (tgt - q)

    @njit(inline="always")
    def _greedy(qrow, v, tie_first):
        """qfunction.greedy_action: the greedy action, ties split by the draw ``v`` (or the first)."""
        A = qrow.shape[0]
        mx = qrow[0]
        for aa in range(1, A):
            if qrow[aa] > mx:
                mx = qrow[aa]
        nt = 0
        for aa in range(A):
            if qrow[aa] == mx:
                nt += 1
        idx = 0 if tie_first else (v * nt) >> 24
        c = -1
        for aa in range(A):
            if qrow[aa] == mx:
                c += 1
                if c == idx:
                    return aa
        return 0

    @njit(inline="always")
    def _share_cell(q1, b, s):
        """qfunction.share_within (Eq. 6) at one cell: the largest non-zero value over the agents."""
        K, A = q1.shape[1], q1.shape[3]
        ninf = np.float32(-np.inf)
        for a in range(A):
            mx = ninf
            for k in range(K):
                x = q1[b, k, s, a]
                if x != 0 and x > mx:
                    mx = x
            if mx == ninf:
                mx = np.float32(0.0)
            for k in range(K):
                q1[b, k, s, a] = mx

    @njit(inline="always")
    def _team_bonus(b, success, kc, ks):
        """dynamics.team_bonus, and (bonus td | add) one more update of each agent's last pair."""
        K = ks.pos.shape[1]
        for k in range(K):
            if success:
                rb = kc.sc_succ
            elif ks.finished[b, k]:
                rb = kc.sc_on
            else:
                rb = kc.sc_off
            if kc.learn and ks.last_a[b, k] >= 0:
                s = ks.last_s[b, k]
                a = ks.last_a[b, k]
                q = ks.q1[b, k, s, a]
                if kc.share_within:
                    ks.dirty[b, s] = True
                if kc.bonus_mode == 2:
                    ks.q1[b, k, s, a] = q + kc.al * rb
                else:
                    qn = _qmax(ks.q1, b, k, ks.pos[b, k])
                    ks.q1[b, k, s, a] = _td(q, rb, qn, ks.last_term[b, k], kc.al, kc.g)
            ks.ret[b, k] += rb

    @njit(inline="always")
    def _record(b, e, success, kc, ks):
        """The episode's metrics (metrics.py) into the out_* rows; returns its team steps."""
        K = ks.pos.shape[1]
        team = 0
        first = kc.max_steps
        last = 0
        on = 0
        csum = 0
        for k in range(K):
            f = ks.finish_step[b, k] if ks.finished[b, k] else kc.max_steps
            if f > team:
                team = f
            if f < first:
                first = f
            if ks.finished[b, k]:
                on += 1
                if f > last:
                    last = f
            csum += ks.coll[b, k]
        ks.out_team[b, e] = team
        ks.out_first[b, e] = first
        ks.out_last[b, e] = last
        ks.out_success[b, e] = success
        ks.out_on[b, e] = on
        ks.out_coll[b, e] = csum
        ks.out_steps[b, e] = ks.ep_agent_steps[b]
        for k in range(K):
            ks.out_ret[b, e, k] = ks.ret[b, k]
        return team

    @njit(inline="always")
    def _reset_world(b, e, wkey, kc, km, ks):
        """state.reset_worlds for world ``b``, whose episode ``e`` just ended."""
        K = ks.pos.shape[1]
        m = ks.map_idx[b]
        ekey = _mix(wkey ^ _mix((e + 1 + GOLDEN) & MASK))
        for k in range(K):
            if kc.has_entry:
                _, v = _draws(ekey, kc.max_steps * K + k)
                ks.pos[b, k] = km.entry_cells[m, (v * km.entry_count[m]) >> 24]
            else:
                ks.pos[b, k] = km.starts[m, k]
            ks.finished[b, k] = False
            ks.taken[b, k] = False
            ks.chosen[b, k] = -1
            ks.last_s[b, k] = 0
            ks.last_a[b, k] = -1
            ks.last_term[b, k] = False
            ks.finish_step[b, k] = 0
            ks.ret[b, k] = 0.0
            ks.coll[b, k] = 0
        ks.step[b] = 0
        ks.ep_agent_steps[b] = 0

    @njit(cache=True)
    def _end_episode(b, success, wkey, kc, km, ks):
        """torch_ref.end_episodes for world ``b``: bonus, metrics, shares, reset."""
        if kc.bonus_mode != 0:
            _team_bonus(b, success, kc, ks)
        e = ks.ep[b]
        team = _record(b, e, success, kc, ks)
        due = ((e + 1) % kc.share_period) == 0
        if kc.learn and kc.share_within and due:
            # Entries no agent updated since the last share are equal across agents already.
            for s in range(ks.q1.shape[2]):
                if ks.dirty[b, s]:
                    ks.dirty[b, s] = False
                    _share_cell(ks.q1, b, s)
        if kc.learn and kc.share_across:
            ks.period_score[b] += team
            if due:
                ks.waiting[b] = True
        ks.ep[b] = e + 1
        _reset_world(b, e, wkey, kc, km, ks)

    @njit(inline="always")
    def _choose_targets(b, m, kc, km, ks, rmode, need):
        """Eq. 5 for the agents inside the ROI that need a target (on entry, or theirs was taken)."""
        K, Kt = ks.pos.shape[1], ks.qroi.shape[1]
        for k in range(K):
            rmode[k] = (not ks.finished[b, k]) and km.in_roi[m, ks.pos[b, k]]
            if not rmode[k]:
                ks.chosen[b, k] = -1
        for k in range(K):
            c = ks.chosen[b, k]
            need[k] = rmode[k] and (c < 0 or ks.taken[b, max(c, 0)] or kc.reselect_every)
        for k in range(K):
            if not need[k]:
                continue
            loc = km.roi_local[m, ks.pos[b, k]]
            best = np.float32(-np.inf)
            bi = -1
            bestr = np.float32(-np.inf)
            bir = -1
            for j in range(Kt):
                if ks.taken[b, j]:
                    continue
                sc = _qmax(ks.qroi, b, j, loc)
                if bi < 0 or sc > best:
                    best = sc
                    bi = j
                if kc.roi_reserve:
                    res = False
                    for i in range(K):
                        if i != k and rmode[i] and ks.chosen[b, i] == j:
                            res = True
                    if not res and (bir < 0 or sc > bestr):
                        bestr = sc
                        bir = j
            if kc.roi_reserve and bir >= 0:
                ks.chosen[b, k] = bir
            else:
                ks.chosen[b, k] = bi

    @njit(inline="always")
    def _decide(b, m, ekey, thr, stp, kc, km, ks, rmode, act, qrow):
        """Phase 1: every agent's action from the state at the start of the step (epsilon-greedy on
        its table, or greedy on the chosen ROI table)."""
        K, A = ks.pos.shape[1], ks.q1.shape[3]
        for k in range(K):
            if ks.finished[b, k]:
                act[k] = -1
                continue
            s = ks.pos[b, k]
            if rmode[k]:
                loc = km.roi_local[m, s]
                for aa in range(A):
                    qrow[aa] = ks.qroi[b, ks.chosen[b, k], loc, aa]
            else:
                for aa in range(A):
                    qrow[aa] = ks.q1[b, k, s, aa]
            u, v = _draws(ekey, stp * K + k)
            if u < thr and ((not rmode[k]) or kc.roi_explore):
                act[k] = (v * A) >> 24
            else:
                act[k] = _greedy(qrow, v, kc.tie_first)

    @njit(inline="always")
    def _move(b, m, kc, km, ks, act, cur, s2a, cola, tooka, ttg):
        """Phase 2 (dynamics.step): moves, collisions and target taking, in agent index order."""
        K = ks.pos.shape[1]
        for k in range(K):
            cur[k] = ks.pos[b, k]
        for k in range(K):
            tooka[k] = False
            cola[k] = False
            if act[k] < 0:
                s2a[k] = ks.pos[b, k]
                continue
            s = ks.pos[b, k]
            a = act[k]
            s2 = km.next_state[m, s, a]
            col = km.collide[m, s, a]
            if kc.blocking and s2 != s:
                for i in range(K):
                    if i != k and cur[i] == s2:
                        col = True
                        s2 = s
                        break
            cur[k] = s2
            s2a[k] = s2
            cola[k] = col
            c = km.target_of[m, s2]
            ttg[k] = -1
            if c >= 0 and not ks.taken[b, c]:
                ks.taken[b, c] = True
                tooka[k] = True
                ttg[k] = c

    @njit(inline="always")
    def _learn(b, m, stp, kc, km, ks, act, rmode, s2a, cola, tooka):
        """Phase 3 (dynamics.step_rewards, the TD update): rewards and updates of the agents' own
        tables (order-free); returns the moves made."""
        K = ks.pos.shape[1]
        nact = 0
        for k in range(K):
            if act[k] < 0:
                continue
            nact += 1
            s = ks.pos[b, k]
            a = act[k]
            s2 = s2a[k]
            entered = (not km.in_roi[m, s]) and km.in_roi[m, s2]
            r = np.float32(cola[k]) * kc.r_coll
            if kc.r_target != 0:
                r = r + np.float32(tooka[k]) * kc.r_target
            if kc.r_roi != 0:
                r = r + np.float32(entered) * kc.r_roi
            if kc.r_step != 0:
                r = r + kc.r_step
            if kc.learn and not rmode[k]:
                term = tooka[k] or (kc.decompose and entered)
                ks.q1[b, k, s, a] = _td(
                    ks.q1[b, k, s, a], r, _qmax(ks.q1, b, k, s2), term, kc.al, kc.g
                )
                if kc.share_within:
                    ks.dirty[b, s] = True
                ks.last_s[b, k] = s
                ks.last_a[b, k] = a
                ks.last_term[b, k] = term
            ks.ret[b, k] += r
            if cola[k]:
                ks.coll[b, k] += 1
            if tooka[k]:
                ks.finish_step[b, k] = stp + 1
        return nact

    @njit(inline="always")
    def _roi_learn(b, m, kc, km, ks, act, rmode, s2a, cola, tooka, ttg):
        """Sub-task-2 learning (option roi_learn) of the shared ROI tables, in agent index order."""
        K = ks.pos.shape[1]
        for k in range(K):
            if act[k] < 0 or not rmode[k]:
                continue
            c = max(ks.chosen[b, k], 0)
            ls = max(km.roi_local[m, ks.pos[b, k]], 0)
            ls2 = km.roi_local[m, s2a[k]]
            hit = tooka[k] and ttg[k] == c
            r = np.float32(cola[k]) * kc.r_coll + np.float32(hit) * kc.roi_target_reward
            term = tooka[k] or ls2 < 0
            a = act[k]
            qn = _qmax(ks.qroi, b, c, max(ls2, 0))
            ks.qroi[b, c, ls, a] = _td(ks.qroi[b, c, ls, a], r, qn, term, kc.al, kc.g)

    @njit(inline="always")
    def _sae_exchange(grp, kc, ks):
        """SAE (qfunction.share_best / share_average) once every world of the group waits."""
        W = kc.W
        b0 = grp * W
        for w in range(W):
            if not ks.waiting[b0 + w]:
                return
        K, S, A = ks.q1.shape[1], ks.q1.shape[2], ks.q1.shape[3]
        if kc.sae_average:
            for k in range(K):
                for s in range(S):
                    for a in range(A):
                        acc = ks.q1[b0, k, s, a]
                        for w in range(1, W):
                            acc = acc + ks.q1[b0 + w, k, s, a]
                        acc = acc / np.float32(W)
                        for w in range(W):
                            ks.q1[b0 + w, k, s, a] = acc
        else:
            bw = 0
            for w in range(1, W):
                if ks.period_score[b0 + w] < ks.period_score[b0 + bw]:
                    bw = w
            for w in range(W):
                if w != bw:
                    ks.q1[b0 + w] = ks.q1[b0 + bw]
        for w in range(W):
            ks.waiting[b0 + w] = False
            ks.period_score[b0 + w] = 0

    @njit(cache=True, nogil=True)
    def run_chunk(g0, g1, kc, km, ks):
        """Advance the worlds of groups ``g0 .. g1-1`` by up to ``kc.n_steps`` steps; returns the
        agent moves made."""
        K = ks.pos.shape[1]
        A = ks.q1.shape[3]
        total = 0
        for grp in range(g0, g1):
            act = np.empty(K, dtype=np.int64)
            rmode = np.zeros(K, dtype=np.bool_)
            need = np.zeros(K, dtype=np.bool_)
            s2a = np.empty(K, dtype=np.int64)
            cola = np.zeros(K, dtype=np.bool_)
            tooka = np.zeros(K, dtype=np.bool_)
            ttg = np.empty(K, dtype=np.int64)
            cur = np.empty(K, dtype=np.int64)
            qrow = np.empty(A, dtype=np.float32)
            wkeys = np.empty(kc.W, dtype=np.int64)
            for w in range(kc.W):
                wkeys[w] = _mix(_mix(kc.seed & MASK) ^ ks.world_id[grp * kc.W + w])
            for _t in range(kc.n_steps):
                any_run = False
                for w in range(kc.W):
                    b = grp * kc.W + w
                    if ks.ep[b] >= kc.T or ks.waiting[b]:
                        continue
                    any_run = True
                    m = ks.map_idx[b]
                    e = ks.ep[b]
                    ekey = _mix(wkeys[w] ^ _mix((e + GOLDEN) & MASK))
                    stp = ks.step[b]
                    if kc.eps_per_step:
                        thr = km.eps_thr[min(ks.steps_before[b] + stp, km.eps_thr.shape[0] - 1)]
                    else:
                        thr = km.eps_thr[e]
                    if kc.decompose:
                        _choose_targets(b, m, kc, km, ks, rmode, need)
                    else:
                        for k in range(K):
                            rmode[k] = False
                    _decide(b, m, ekey, thr, stp, kc, km, ks, rmode, act, qrow)
                    _move(b, m, kc, km, ks, act, cur, s2a, cola, tooka, ttg)
                    nact = _learn(b, m, stp, kc, km, ks, act, rmode, s2a, cola, tooka)
                    if kc.learn and kc.decompose and kc.roi_learn:
                        _roi_learn(b, m, kc, km, ks, act, rmode, s2a, cola, tooka, ttg)
                    for k in range(K):
                        if tooka[k]:
                            ks.finished[b, k] = True
                        ks.pos[b, k] = s2a[k]
                    ks.ep_agent_steps[b] += nact
                    total += nact
                    ks.step[b] = stp + 1
                    success = True
                    for j in range(K):
                        if not ks.taken[b, j]:
                            success = False
                            break
                    if success or ks.step[b] >= kc.max_steps:
                        ks.steps_before[b] += stp + 1
                        _end_episode(b, success, wkeys[w], kc, km, ks)
                if kc.learn and kc.share_across:
                    _sae_exchange(grp, kc, ks)
                if not any_run:
                    break
        return total


BONUS_CODE = {"none": 0, "td": 1, "add": 2}


#: The kernel's inputs, by name, in three groups: constants of the run, the maps' tables, and the
#: arrays it advances in place. ``pack`` fills each field from the run state, the context and its
#: tables (or an alias), so no positional list has to be kept in step with the kernel.
Consts = namedtuple(
    "Consts",
    "n_steps seed T max_steps W al g eps_per_step tie_first decompose share_within share_across "
    "sae_average share_period roi_explore roi_learn reselect_every roi_reserve learn blocking "
    "r_coll r_target r_roi r_step bonus_mode sc_succ sc_on sc_off roi_target_reward has_entry",
)
Maps = namedtuple(
    "Maps", "eps_thr next_state collide target_of in_roi roi_local starts entry_cells entry_count"
)
Arrays = namedtuple(
    "Arrays",
    "steps_before q1 dirty qroi pos finished taken chosen last_s last_a last_term finish_step ret "
    "coll step ep waiting ep_agent_steps period_score map_idx world_id out_team out_first out_last "
    "out_success out_on out_coll out_steps out_ret",
)
GROUPS = (Consts, Maps, Arrays)


def kernel_params() -> tuple[str, ...]:
    """Every field the kernel reads, in group order."""
    return tuple(f for grp in GROUPS for f in grp._fields)


def _aliases(ctx: Context, st: RunState, n: int) -> dict:
    """The kernel parameters whose name is not the name of a run-state, context or table field."""
    sc = ctx.scheme
    has_entry = ctx.entry_cells is not None
    return {
        "n_steps": int(n),
        "T": int(ctx.episodes),
        "W": int(ctx.group),
        "al": ctx.alpha,
        "g": ctx.gamma,
        "blocking": ctx.tables.agent_blocking,
        "r_coll": sc.collision,
        "r_target": sc.target,
        "r_roi": sc.roi,
        "r_step": sc.step,
        "steps_before": steps_before(ctx, st),
        "bonus_mode": BONUS_CODE[sc.bonus],
        "sc_succ": sc.team_success,
        "sc_on": sc.team_fail_on_target,
        "sc_off": sc.team_fail_off_target,
        "out_on": st.out_on_targets,
        "out_coll": st.out_collisions,
        "out_steps": st.out_agent_steps,
        "out_ret": st.out_return,
        "has_entry": has_entry,
        "entry_cells": ctx.entry_cells if has_entry else st.pos.new_zeros((1, 1)),
        "entry_count": ctx.entry_count if has_entry else st.pos.new_ones((1,)),
    }


def steps_before(ctx: Context, st: RunState) -> torch.Tensor:
    """``[B]`` :func:`~.state.steps_so_far` for the step schedule of epsilon (scratch for the kernel,
    rebuilt at every call; zeros when unused)."""
    return steps_so_far(st) if ctx.eps_per_step else st.step.new_zeros(st.batch)


def _kernel_value(v):
    """Tensors as numpy views of their memory, floats as float32 (the kernel's arithmetic)."""
    if isinstance(v, torch.Tensor):
        return v.numpy()
    if isinstance(v, float):
        return np.float32(v)
    return v


def pack(ctx: Context, st: RunState, n: int) -> tuple:
    """``(Consts, Maps, Arrays)`` for the kernel, each field found by its name in the aliases, the run
    state, the context or its tables (one place)."""
    sources = [_aliases(ctx, st, n), st.state_dict(), vars(ctx), vars(ctx.tables)]
    groups = []
    for grp in GROUPS:
        vals = {}
        for name in grp._fields:
            src = next((d for d in sources if name in d), None)
            if src is None:
                raise AssertionError(f"numba kernel: no value for its input {name!r}")
            vals[name] = _kernel_value(src[name])
        groups.append(grp(**vals))
    return tuple(groups)


def run_steps(ctx: Context, st: RunState, n: int, threads: int | None = None) -> int:
    """Advance every world by ``n`` steps (in place, on CPU tensors). Returns agent-steps done."""
    if not AVAILABLE:
        raise RuntimeError(
            "backend 'numba': numba is not installed (pip install 'swarmq-torch[fast]')"
        )
    args = pack(ctx, st, n)
    G = st.batch // int(ctx.group)
    n_threads = max(1, min(threads or os.cpu_count() or 1, G))
    if n_threads == 1:
        return int(run_chunk(0, G, *args))
    # Contiguous ranges of groups, one per thread; the kernel releases the GIL.
    cuts = [G * i // n_threads for i in range(n_threads + 1)]
    futures = [_pool(n_threads).submit(run_chunk, a, b, *args) for a, b in zip(cuts, cuts[1:])]
    # A Ctrl-C (or SIGTERM) arrives here, in the waiting thread: the kernels cannot stop mid-chunk, so
    # wait for all of them and re-raise after, leaving a whole chunk's state for the checkpoint.
    interrupt = None
    while True:
        try:
            wait(futures)
            break
        except KeyboardInterrupt as e:
            interrupt = e
    if interrupt is not None:
        raise interrupt
    return int(sum(f.result() for f in futures))


_POOL: ThreadPoolExecutor | None = None


def _pool(n: int) -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None or _POOL._max_workers < n:
        _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="swarmq-kernel")
    return _POOL
