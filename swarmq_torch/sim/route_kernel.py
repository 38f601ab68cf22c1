"""The numba form of :func:`swarmq_torch.sim.move_route.learn_routes`: one explorer at a time,
scalar loops, the same counter-based draws and the same integer arithmetic, so the tables are the
torch reference's exactly (tested). Explorers are independent within an episode (they share only
between episodes), so walking them one after another is the reference's batched step."""

from __future__ import annotations

import numpy as np
import torch

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False

from swarmq_torch.rng import GOLDEN, MASK32, numba_twins

UNKNOWN = 2**40  # the same as move_route.UNKNOWN (imported there from here would be a cycle)
_KERNEL = None
_mix = _draws = None  # rng's numba twins, bound when the kernel is first compiled


def _routes_py(nxt, tau, start, goal, keys, leader, episodes, T, thr, sie, Q, V, found_at):
    B, E, S, A = Q.shape
    rows = np.empty(T, np.int64)
    acts = np.empty(T, np.int64)
    nexts = np.empty(T, np.int64)
    steps = 0
    for ep in range(episodes):
        for b in range(B):
            for e in range(E):
                ekey = _mix(keys[b, e] ^ _mix((ep + GOLDEN) & MASK32))
                pos, n = start[b], 0
                while pos != goal[b] and n < T:
                    u, v = _draws(ekey, 2 * n)
                    w, _ = _draws(ekey, 2 * n + 1)
                    best, ties = Q[b, e, pos, 0], 1
                    for a in range(1, A):
                        q = Q[b, e, pos, a]
                        if q < best:
                            best, ties = q, 1
                        elif q == best:
                            ties += 1
                    k = (w * ties) >> 24
                    act = 0
                    for a in range(A):
                        if Q[b, e, pos, a] == best:
                            if k == 0:
                                act = a
                                break
                            k -= 1
                    if u < thr:
                        act = (v * A) >> 24
                    rows[n], acts[n] = pos, act
                    nexts[n] = nxt[b, pos, act]
                    pos = nexts[n]
                    n += 1
                steps += n
                for i in range(n - 1, -1, -1):
                    s2 = nexts[i]
                    after = 0 if s2 == goal[b] else V[b, e, s2]
                    target = min(tau[b, s2] + after, UNKNOWN)
                    Q[b, e, rows[i], acts[i]] = target
                    if target < V[b, e, rows[i]]:
                        V[b, e, rows[i]] = target
        if sie:
            for b in range(B):
                for s in range(S):
                    for a in range(A):
                        m = Q[b, 0, s, a]
                        for e in range(1, E):
                            m = min(m, Q[b, e, s, a])
                        for e in range(E):
                            Q[b, e, s, a] = m
                    m = V[b, 0, s]
                    for e in range(1, E):
                        m = min(m, V[b, e, s])
                    for e in range(E):
                        V[b, e, s] = m
        for b in range(B):
            if found_at[b] < 0 and V[b, leader[b], start[b]] < UNKNOWN:
                found_at[b] = ep
    return steps


def run(x):
    """``(Q [B, E, S, A], steps, found_at [B])`` of ``move_route._Inputs`` ``x``."""
    global _KERNEL, _mix, _draws
    if _KERNEL is None:
        _mix, _draws = numba_twins()
        _KERNEL = njit(cache=True, nogil=True)(_routes_py)
    B, S, A = x.nxt.shape
    Q = np.full((B, x.E, S, A), UNKNOWN, dtype=np.int64)
    V = np.full((B, x.E, S), UNKNOWN, dtype=np.int64)
    found_at = np.full(B, -1, dtype=np.int64)
    n = lambda t: t.numpy().astype(np.int64)  # noqa: E731
    steps = _KERNEL(n(x.nxt), n(x.tau), n(x.start), n(x.goal), n(x.keys()), n(x.leader),
                    int(x.cfg.episodes), int(x.T), int(x.threshold()), x.cfg.sharing == "sie",
                    Q, V, found_at)  # fmt: skip
    return torch.from_numpy(Q), int(steps), torch.from_numpy(found_at)
