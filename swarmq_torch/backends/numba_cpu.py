"""The fused CPU backend: a numba kernel that runs many steps of every world over the tensors' memory.

It implements exactly the rules of :mod:`swarmq_torch.backends.torch_ref` (and is tested equal to it
step for step, bit for bit): the same counter-based draws, the same float32 arithmetic in the same
order. Worlds (SAE groups) are independent, so they run in parallel threads without changing results.

The kernel is serial and releases the GIL (``nogil``); :func:`run_steps` splits the groups of worlds over
a pool of Python threads. This compiles in less than half the time of numba's ``parallel=True`` (the
parfor passes dominate a cold compile; docs/benchmarks.md) at the same speed.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False

import torch

from .state import Context, RunState

MASK = 0xFFFFFFFF
MUL = 0x45D9F3B
GOLDEN = 0x9E3779B9

if AVAILABLE:

    @njit(inline="always")
    def _mix(x):
        x = x ^ (x >> 16)
        x = (x * MUL) & MASK
        x = x ^ (x >> 16)
        x = (x * MUL) & MASK
        x = x ^ (x >> 16)
        return x

    @njit(cache=True)
    def _end_episode(
        b, success, learn, bonus_mode, share_within, share_across, share_period, max_steps,
        al, g, sc_succ, sc_on, sc_off,
        q1, dirty, pos, finished, taken, chosen, last_s, last_a, last_term, finish_step, ret, coll,
        step, ep, waiting, ep_agent_steps, period_score, map_idx, starts,
        out_team, out_first, out_success, out_on, out_coll, out_steps, out_ret,
        wkey, has_entry, entry_cells, entry_count,
    ):  # fmt: skip
        K = pos.shape[1]
        S = q1.shape[2]
        A = q1.shape[3]
        if bonus_mode != 0:
            for k in range(K):
                if success:
                    rb = sc_succ
                elif finished[b, k]:
                    rb = sc_on
                else:
                    rb = sc_off
                if learn and last_a[b, k] >= 0:
                    s = last_s[b, k]
                    a = last_a[b, k]
                    q = q1[b, k, s, a]
                    if share_within:
                        dirty[b, s] = True
                    if bonus_mode == 2:
                        q1[b, k, s, a] = q + al * rb
                    else:
                        if last_term[b, k]:
                            tgt = rb
                        else:
                            p = pos[b, k]
                            qn = q1[b, k, p, 0]
                            for aa in range(1, A):
                                if q1[b, k, p, aa] > qn:
                                    qn = q1[b, k, p, aa]
                            tgt = rb + g * qn
                        q1[b, k, s, a] = q + al * (tgt - q)
                ret[b, k] += rb
        team = 0
        first = max_steps
        on = 0
        cs = 0
        for k in range(K):
            f = finish_step[b, k] if finished[b, k] else max_steps
            if f > team:
                team = f
            if f < first:
                first = f
            if finished[b, k]:
                on += 1
            cs += coll[b, k]
        e = ep[b]
        out_team[b, e] = team
        out_first[b, e] = first
        out_success[b, e] = success
        out_on[b, e] = on
        out_coll[b, e] = cs
        out_steps[b, e] = ep_agent_steps[b]
        for k in range(K):
            out_ret[b, e, k] = ret[b, k]
        due = ((e + 1) % share_period) == 0
        if learn and share_within and due:
            ninf = np.float32(-np.inf)
            # Entries no agent updated since the last share are equal across agents already.
            for s in range(S):
                if not dirty[b, s]:
                    continue
                dirty[b, s] = False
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
        if learn and share_across:
            period_score[b] += team
            if due:
                waiting[b] = True
        ep[b] = e + 1
        m = map_idx[b]
        if has_entry:
            ekey = _mix(wkey ^ _mix((e + 1 + GOLDEN) & MASK))
        for k in range(K):
            if has_entry:
                h1 = _mix(ekey ^ ((max_steps * K + k) & MASK))
                v = _mix(h1 ^ GOLDEN) >> 8
                pos[b, k] = entry_cells[m, (v * entry_count[m]) >> 24]
            else:
                pos[b, k] = starts[m, k]
            finished[b, k] = False
            taken[b, k] = False
            chosen[b, k] = -1
            last_s[b, k] = 0
            last_a[b, k] = -1
            last_term[b, k] = False
            finish_step[b, k] = 0
            ret[b, k] = 0.0
            coll[b, k] = 0
        step[b] = 0
        ep_agent_steps[b] = 0

    @njit(cache=True, nogil=True)
    def run_chunk(
        g0, g1, n_steps, seed, T, max_steps, W, al, g, eps_thr,
        tie_first, decompose, share_within, share_across, sae_average, share_period,
        roi_explore, roi_learn, reselect_every, roi_reserve, learn, blocking,
        r_coll, r_target, r_roi, bonus_mode, sc_succ, sc_on, sc_off, roi_target_reward,
        next_state, collide, target_of, in_roi, roi_local, starts,
        q1, dirty, qroi, pos, finished, taken, chosen, last_s, last_a, last_term, finish_step, ret, coll,
        step, ep, waiting, ep_agent_steps, period_score, map_idx, world_id,
        out_team, out_first, out_success, out_on, out_coll, out_steps, out_ret,
        has_entry, entry_cells, entry_count,
    ):  # fmt: skip
        B, K = pos.shape
        A = q1.shape[3]
        Kt = qroi.shape[1]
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
            done_steps = 0
            wkeys = np.empty(W, dtype=np.int64)
            for w in range(W):
                wkeys[w] = _mix(_mix(seed & MASK) ^ world_id[grp * W + w])
            for _t in range(n_steps):
                any_run = False
                for w in range(W):
                    b = grp * W + w
                    if ep[b] >= T or waiting[b]:
                        continue
                    any_run = True
                    m = map_idx[b]
                    e = ep[b]
                    ekey = _mix(wkeys[w] ^ _mix((e + GOLDEN) & MASK))
                    thr = eps_thr[e]
                    stp = step[b]
                    # ---- phase 1: synchronous decisions
                    if decompose:
                        for k in range(K):
                            rmode[k] = (not finished[b, k]) and in_roi[m, pos[b, k]]
                            if not rmode[k]:
                                chosen[b, k] = -1
                        for k in range(K):
                            c = chosen[b, k]
                            need[k] = rmode[k] and (c < 0 or taken[b, max(c, 0)] or reselect_every)
                        for k in range(K):
                            if not need[k]:
                                continue
                            loc = roi_local[m, pos[b, k]]
                            best = np.float32(-np.inf)
                            bi = -1
                            bestr = np.float32(-np.inf)
                            bir = -1
                            for j in range(Kt):
                                if taken[b, j]:
                                    continue
                                sc = qroi[b, j, loc, 0]
                                for aa in range(1, A):
                                    if qroi[b, j, loc, aa] > sc:
                                        sc = qroi[b, j, loc, aa]
                                if bi < 0 or sc > best:
                                    best = sc
                                    bi = j
                                if roi_reserve:
                                    res = False
                                    for i in range(K):
                                        if i != k and rmode[i] and chosen[b, i] == j:
                                            res = True
                                    if not res and (bir < 0 or sc > bestr):
                                        bestr = sc
                                        bir = j
                            if roi_reserve and bir >= 0:
                                chosen[b, k] = bir
                            else:
                                chosen[b, k] = bi
                    else:
                        for k in range(K):
                            rmode[k] = False
                    for k in range(K):
                        if finished[b, k]:
                            act[k] = -1
                            continue
                        s = pos[b, k]
                        if rmode[k]:
                            loc = roi_local[m, s]
                            for aa in range(A):
                                qrow[aa] = qroi[b, chosen[b, k], loc, aa]
                        else:
                            for aa in range(A):
                                qrow[aa] = q1[b, k, s, aa]
                        ctr = stp * K + k
                        h1 = _mix(ekey ^ (ctr & MASK))
                        h2 = _mix(h1 ^ GOLDEN)
                        u = h1 >> 8
                        v = h2 >> 8
                        if u < thr and ((not rmode[k]) or roi_explore):
                            act[k] = (v * A) >> 24
                        else:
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
                                        act[k] = aa
                                        break
                    # ---- phase 2: moves, collisions, target taking, in index order
                    for k in range(K):
                        cur[k] = pos[b, k]
                    for k in range(K):
                        tooka[k] = False
                        cola[k] = False
                        if act[k] < 0:
                            s2a[k] = pos[b, k]
                            continue
                        s = pos[b, k]
                        a = act[k]
                        s2 = next_state[m, s, a]
                        col = collide[m, s, a]
                        if blocking and s2 != s:
                            for i in range(K):
                                if i != k and cur[i] == s2:
                                    col = True
                                    s2 = s
                                    break
                        cur[k] = s2
                        s2a[k] = s2
                        cola[k] = col
                        c = target_of[m, s2]
                        ttg[k] = -1
                        if c >= 0 and not taken[b, c]:
                            taken[b, c] = True
                            tooka[k] = True
                            ttg[k] = c
                    # ---- phase 3: rewards and updates (own tables: order-free)
                    nact = 0
                    for k in range(K):
                        if act[k] < 0:
                            continue
                        nact += 1
                        s = pos[b, k]
                        a = act[k]
                        s2 = s2a[k]
                        entered = (not in_roi[m, s]) and in_roi[m, s2]
                        r = np.float32(cola[k]) * r_coll
                        if r_target != 0:
                            r = r + np.float32(tooka[k]) * r_target
                        if r_roi != 0:
                            r = r + np.float32(entered) * r_roi
                        if learn and not rmode[k]:
                            term = tooka[k] or (decompose and entered)
                            q = q1[b, k, s, a]
                            if term:
                                tgt = r
                            else:
                                qn = q1[b, k, s2, 0]
                                for aa in range(1, A):
                                    if q1[b, k, s2, aa] > qn:
                                        qn = q1[b, k, s2, aa]
                                tgt = r + g * qn
                            q1[b, k, s, a] = q + al * (tgt - q)
                            if share_within:
                                dirty[b, s] = True
                            last_s[b, k] = s
                            last_a[b, k] = a
                            last_term[b, k] = term
                        ret[b, k] += r
                        if cola[k]:
                            coll[b, k] += 1
                        if tooka[k]:
                            finish_step[b, k] = stp + 1
                    if learn and decompose and roi_learn:
                        for k in range(K):
                            if act[k] < 0 or not rmode[k]:
                                continue
                            c = chosen[b, k]
                            if c < 0:
                                c = 0
                            ls = roi_local[m, pos[b, k]]
                            if ls < 0:
                                ls = 0
                            s2 = s2a[k]
                            ls2 = roi_local[m, s2]
                            hit = tooka[k] and ttg[k] == c
                            r = np.float32(cola[k]) * r_coll + np.float32(hit) * roi_target_reward
                            term = tooka[k] or ls2 < 0
                            a = act[k]
                            q = qroi[b, c, ls, a]
                            if term:
                                tgt = r
                            else:
                                qn = qroi[b, c, ls2, 0]
                                for aa in range(1, A):
                                    if qroi[b, c, ls2, aa] > qn:
                                        qn = qroi[b, c, ls2, aa]
                                tgt = r + g * qn
                            qroi[b, c, ls, a] = q + al * (tgt - q)
                    for k in range(K):
                        if tooka[k]:
                            finished[b, k] = True
                        pos[b, k] = s2a[k]
                    ep_agent_steps[b] += nact
                    done_steps += nact
                    step[b] = stp + 1
                    success = True
                    for j in range(K):
                        if not taken[b, j]:
                            success = False
                            break
                    if success or step[b] >= max_steps:
                        _end_episode(
                            b, success, learn, bonus_mode, share_within, share_across, share_period, max_steps,
                            al, g, sc_succ, sc_on, sc_off,
                            q1, dirty, pos, finished, taken, chosen, last_s, last_a, last_term, finish_step, ret, coll,
                            step, ep, waiting, ep_agent_steps, period_score, map_idx, starts,
                            out_team, out_first, out_success, out_on, out_coll, out_steps, out_ret,
                            wkeys[w], has_entry, entry_cells, entry_count,
                        )  # fmt: skip
                if learn and share_across:
                    ready = True
                    for w in range(W):
                        if not waiting[grp * W + w]:
                            ready = False
                            break
                    if ready:
                        b0 = grp * W
                        if sae_average:
                            for k in range(K):
                                for s in range(q1.shape[2]):
                                    for a in range(A):
                                        acc = q1[b0, k, s, a]
                                        for w in range(1, W):
                                            acc = acc + q1[b0 + w, k, s, a]
                                        acc = acc / np.float32(W)
                                        for w in range(W):
                                            q1[b0 + w, k, s, a] = acc
                        else:
                            bw = 0
                            for w in range(1, W):
                                if period_score[b0 + w] < period_score[b0 + bw]:
                                    bw = w
                            for w in range(W):
                                if w != bw:
                                    q1[b0 + w] = q1[b0 + bw]
                        for w in range(W):
                            waiting[b0 + w] = False
                            period_score[b0 + w] = 0
                if not any_run:
                    break
            total += done_steps
        return total


BONUS_CODE = {"none": 0, "td": 1, "add": 2}


@functools.cache
def kernel_params() -> tuple[str, ...]:
    """``run_chunk``'s parameters after ``g0, g1``, in order (read from its definition, once)."""
    import inspect

    return tuple(inspect.signature(run_chunk.py_func).parameters)[2:]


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


def _kernel_value(v):
    """Tensors as numpy views of their memory, floats as float32 (the kernel's arithmetic)."""
    if isinstance(v, torch.Tensor):
        return v.numpy()
    if isinstance(v, float):
        return np.float32(v)
    return v


def pack(ctx: Context, st: RunState, n: int) -> tuple:
    """The kernel's arguments, by name, from the run state, the context and its tables (one place;
    no positional list to keep in step with the kernel's definition)."""
    sources = [_aliases(ctx, st, n), st.state_dict(), vars(ctx), vars(ctx.tables)]
    out = []
    for name in kernel_params():
        src = next((d for d in sources if name in d), None)
        if src is None:
            raise AssertionError(f"numba kernel: no value for its parameter {name!r}")
        out.append(_kernel_value(src[name]))
    return tuple(out)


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
