"""The fused fast path of the ``local`` observation: one numba loop writes every agent's view and
vector straight into the output, from the same padded maps the torch reference gathers from.

It computes what :meth:`~swarmq_torch.sim.observations.Observer._local` computes, bit for bit (tested
on random states): the view holds counts and 0/1 flags (exact in float32 whatever the order of
the sums), and the vector's offsets and step fraction are the same float32 operations in the same
order (a difference of two float32 values, then a division by the side). The torch reference stays
the specification and runs wherever numba is missing or the tensors are not on the CPU.
"""

from __future__ import annotations

import numpy as np

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False

_KERNEL = None


def _local_obs_py(map_idx, pos, taken, steps, static, targets, roi_centre, W, H, r, max_steps, out):
    # Indices are unsigned where they index: numba checks a signed index for wrap-around on every
    # access, which kept the view's copy loops from vectorising (3-5x slower, measured).
    u64 = np.uint64
    N, K = pos.shape
    side = u64(2 * r + 1)
    A = side * side
    Hp = u64(H + 2 * r)
    f0 = u64(5) * A
    fW, fH, fT = np.float32(W), np.float32(H), np.float32(max_steps)
    single = static.shape[0] == 1
    # Every cell split into (x, y) once per world, not once per pair of agents.
    ax, ay = np.empty(K, np.int64), np.empty(K, np.int64)
    tx, ty = np.empty(K, np.int64), np.empty(K, np.int64)
    for n in range(N):
        m = 0 if single else map_idx[n]
        obst, roi = static[m, 0], static[m, 1]
        for k in range(K):
            ax[k], ay[k] = pos[n, k] // H, pos[n, k] % H
            tx[k], ty[k] = targets[m, k] // H, targets[m, k] % H
        for k in range(K):
            o = out[n, k]
            for i in range(A, u64(4) * A):  # the moving channels; the static ones are written whole
                o[i] = np.float32(0.0)
            x, y = ax[k], ay[k]
            for u in range(side):
                row, b = u64(x + u) * Hp + u64(y), u * side
                for v in range(side):
                    o[b + v] = obst[row + v]  # obstacles, the outside included
                    o[u64(4) * A + b + v] = roi[row + v]
            for i in range(K):  # the other agents
                if i == k:
                    continue
                dx, dy = ax[i] - x, ay[i] - y
                if -r <= dx <= r and -r <= dy <= r:
                    o[A + u64(dx + r) * side + u64(dy + r)] += np.float32(1.0)
            best, jbest, free = np.inf, 0, False
            for j in range(K):  # free and taken targets, and the nearest free one
                dx, dy = tx[j] - x, ty[j] - y
                c = u64(3) if taken[n, j] else u64(2)
                if -r <= dx <= r and -r <= dy <= r:
                    o[c * A + u64(dx + r) * side + u64(dy + r)] += np.float32(1.0)
                if not taken[n, j]:
                    free = True
                    d = np.float32(abs(dx) + abs(dy))
                    if d < best:
                        best, jbest = d, j
            o[f0] = (roi_centre[m, 0] - np.float32(x)) / fW
            o[f0 + u64(1)] = (roi_centre[m, 1] - np.float32(y)) / fH
            if free:
                o[f0 + u64(2)] = np.float32(tx[jbest] - x) / fW
                o[f0 + u64(3)] = np.float32(ty[jbest] - y) / fH
            else:
                o[f0 + u64(2)] = np.float32(0.0) / fW
                o[f0 + u64(3)] = np.float32(0.0) / fH
            o[f0 + u64(4)] = np.float32(steps[n]) / fT


def local_obs(map_idx, pos, taken, steps, static, targets, roi_centre, W, H, r, max_steps, out):
    """Fill ``out`` ``[N, K, 5 * (2r+1)**2 + 5]`` (numpy float32) with the local observation of the
    agents at ``pos`` ``[N, K]`` (see :class:`~swarmq_torch.sim.observations.Observer`)."""
    global _KERNEL
    if _KERNEL is None:
        _KERNEL = njit(cache=True, nogil=True)(_local_obs_py)
    _KERNEL(map_idx, pos, taken, steps, static, targets, roi_centre, W, H, r, max_steps, out)
