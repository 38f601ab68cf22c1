"""The first layer of the value network on its nonzero inputs only (``DQNConfig.first_layer="sparse"``).

The local view is counts and 0/1 flags, and 5-10 % of its 405 entries are nonzero (obstacles
and the border make most of them), yet the first layer's product is most of an update's arithmetic
(docs/benchmarks.md). Here each input row's nonzero entries are found once and only their weight
rows are summed, for the forward pass and for the weight gradient; the input never needs a gradient
(it is an observation).

The sum is the same maths as the dense product, not the same float32 rounding: it runs over the
nonzero inputs in increasing order, one product and one addition at a time (no fused
multiply-add). So the numba kernel equals :func:`reference_forward` and
:func:`reference_weight_grad`, plain torch in that order, bit for bit (tested), and a run is the
same on every CPU with either; it is not the dense loop's run. Training only: evaluation and
``swarmq evaluate`` run the trained weights through TorchRL's dense module.

Shapes (``U`` units, ``F`` inputs, ``G`` networks: 1 when the agents share one, else ``K``):

* ``x`` ``[R, F]`` input rows, agent-major (row ``n * K + k`` is agent ``k`` of transition ``n``);
* ``wt`` ``[G, F, U]`` the weights transposed, so that one input's weights are contiguous;
* the kernels' output (and the gradient they read) is network-major: ``every=False``: ``[G, R / G,
  U]``, row ``r`` through network ``r % G`` (its own agent's, or the shared one) at ``[r % G, r //
  G]``; ``every=True``: ``[G, R, U]``, every row through every network. The later layers'
  batched products then read each network's rows as one contiguous matrix, with no copy into
  that layout.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

try:
    import numba
    from numba import njit, prange

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False
    prange = range

_SCRATCH = threading.local()


def _compact_py(x, idx, val, start):
    # Two passes a row: a 0/1 byte per input (no dependency between inputs, so it vectorises),
    # then the nonzero inputs of the 8-byte blocks that hold any, in order. One pass writing the
    # compacted list directly waits on its count at every input (measured 1.7x slower).
    u = np.uint64
    R, F = x.shape
    blocks = (F + 7) // 8
    mask = np.zeros(blocks * 8, np.uint8)
    words = mask.view(np.uint64)
    zero = np.float32(0.0)
    c = u(0)
    for r in range(u(R)):
        start[r] = c
        xr = x[r]
        for f in range(u(F)):
            mask[f] = xr[f] != zero
        for w in range(u(blocks)):
            if words[w] != u(0):
                for f in range(w * u(8), min(w * u(8) + u(8), u(F))):
                    v = xr[f]
                    idx[c], val[c] = f, v
                    c += u(v != zero)  # branch-free: a zero is written, then overwritten
    start[R] = c


def _forward_py(idx, val, start, wt, every, chunks, out):
    # Network by network, so that one network's weights stay in cache over its rows (row by row,
    # 16 networks' weights cycled through it); each output's sum is in the same order either way.
    # Indices are unsigned and the sum is kept in a local buffer: numba checks signed indices for
    # wrap-around, and an output that may alias the weights keeps the inner loop from vectorising
    # (each measured 2-3x slower). ``out`` is network-major, [G, R / G or R, U]. The tasks, one
    # network's rows split in ``chunks``, write disjoint outputs: run in parallel, each output is
    # the same sum.
    u = np.uint64
    R = start.shape[0] - 1
    G, U, C = u(wt.shape[0]), u(wt.shape[2]), u(chunks)
    Rn = u(R) if every else u(R) // G
    for t in prange(G * C):
        g, c = u(t) // C, u(t) % C
        acc = np.empty(wt.shape[2], np.float32)
        for n in range(c * Rn // C, (c + u(1)) * Rn // C):
            r = n if every else n * G + g
            acc[:] = np.float32(0.0)
            for i in range(u(start[r]), u(start[r + u(1)])):
                f, v = u(idx[i]), val[i]
                for o in range(U):
                    acc[o] += v * wt[g, f, o]
            for o in range(U):
                out[g, n, o] = acc[o]


def _weight_grad_py(idx, val, start, dy, every, chunks, gwt):
    # ``dy`` network-major, as the forward's ``out``. A task is one network's gradient for a
    # slice of the units, summed over its rows in increasing order: the tasks write disjoint
    # entries, and each entry is the same sum whatever runs in parallel.
    u = np.uint64
    R = start.shape[0] - 1
    G, U, C = u(gwt.shape[0]), u(gwt.shape[2]), u(chunks)
    Rn = u(R) if every else u(R) // G
    for t in prange(G * C):
        g, c = u(t) // C, u(t) % C
        lo, hi = c * U // C, (c + u(1)) * U // C
        d = np.empty(hi - lo, np.float32)
        for f in range(u(gwt.shape[1])):
            for o in range(lo, hi):
                gwt[g, f, o] = np.float32(0.0)
        for n in range(Rn):
            r = n if every else n * G + g
            for o in range(lo, hi):
                d[o - lo] = dy[g, n, o]
            for i in range(u(start[r]), u(start[r + u(1)])):
                f, v = u(idx[i]), val[i]
                for o in range(lo, hi):
                    gwt[g, f, o] += v * d[o - lo]


if AVAILABLE:
    # Compiled on first use. Each kernel has a serial build (``prange`` runs as ``range``) and a
    # parallel one, the same loops and so the same sums: a run at 1 thread never starts numba's
    # thread pool, whose idle worker spins (measured: half a core taken beside a 1-thread run).
    # The parallel builds are not cached: numba's cache keys a function by its name and line,
    # not by its flags, so a cached parallel build could be loaded as the serial one.
    _compact = njit(cache=True, nogil=True)(_compact_py)
    _SERIAL = (njit(cache=True, nogil=True)(_forward_py),
               njit(cache=True, nogil=True)(_weight_grad_py))  # fmt: skip
    _PARALLEL = (njit(nogil=True, parallel=True)(_forward_py),
                 njit(nogil=True, parallel=True)(_weight_grad_py))  # fmt: skip


def _kernels(G: int):
    """``(forward, weight_grad, chunks)`` for ``G`` networks at torch's thread count: the serial
    kernels at 1 thread; else the parallel ones on that many threads, each network's work in
    ``chunks`` tasks (one is enough where there are as many networks as threads)."""
    n = min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)
    if n <= 1:
        return (*_SERIAL, 1)
    numba.set_num_threads(n)
    return (*_PARALLEL, 1 if G >= n else n)


def _nets(R: int, G: int, every: bool) -> torch.Tensor:
    """``[R, J]`` the network of each (row, output slot)."""
    if every:
        return torch.arange(G).expand(R, G)
    return (torch.arange(R) % G)[:, None]


def reference_forward(x: torch.Tensor, wt: torch.Tensor, every: bool) -> torch.Tensor:
    """The kernel's forward in torch, input by input in increasing order: the specification."""
    R, F = x.shape
    nets = _nets(R, wt.shape[0], every)
    acc = torch.zeros(*nets.shape, wt.shape[2], dtype=wt.dtype)
    for f in range(F):
        v = x[:, f, None, None]
        acc = torch.where(v != 0, acc + v * wt[nets, f], acc)  # a zero input is skipped
    return acc


def reference_weight_grad(x: torch.Tensor, dy: torch.Tensor, wt_shape, every: bool) -> torch.Tensor:
    """The kernel's weight gradient ``[G, F, U]`` in torch, row by row in increasing order."""
    gwt = torch.zeros(wt_shape, dtype=dy.dtype)
    nets = _nets(x.shape[0], wt_shape[0], every)
    for r in range(x.shape[0]):
        for j in range(nets.shape[1]):
            g = int(nets[r, j])
            v = x[r, :, None]
            gwt[g] = torch.where(v != 0, gwt[g] + v * dy[r, j, None, :], gwt[g])
    return gwt


def _compacted(x: np.ndarray):
    """``x [R, F]`` -> (``idx``, ``val``, ``start [R + 1]``): the nonzero inputs of row ``r``, in
    order, at ``start[r]:start[r + 1]`` (compressed sparse rows)."""
    R, F = x.shape
    # Written into a scratch of the dense size, kept between calls (fresh megabytes cost more in
    # page faults than the pass itself, measured), then copied out at their own size.
    scratch = getattr(_SCRATCH, "bufs", None)
    if scratch is None or scratch[0].size < R * F:
        scratch = _SCRATCH.bufs = (np.empty(R * F, np.uint32), np.empty(R * F, np.float32))
    start = np.empty(R + 1, np.int64)
    _compact(x, scratch[0], scratch[1], start)
    n = int(start[R])
    return scratch[0][:n].copy(), scratch[1][:n].copy(), start


class _SparseLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w, every):  # x [R, F], w [G, U, F] -> [G, R / G or R, U]
        wt = w.detach().transpose(-1, -2).contiguous()
        R, G, U = x.shape[0], wt.shape[0], wt.shape[2]
        ctx.every, ctx.wt_shape = every, wt.shape
        n = R if every else R // G
        if not AVAILABLE:
            ctx.save_for_backward(x)
            return reference_forward(x, wt, every).reshape(n, G, U).transpose(0, 1).contiguous()
        ctx.rows = _compacted(x.numpy())  # the backward reuses the compacted rows
        out = np.empty((G, n, U), np.float32)
        forward, _, chunks = _kernels(G)
        forward(*ctx.rows, wt.numpy(), every, chunks, out)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, dy):  # dy [G, R / G or R, U]
        if not AVAILABLE:
            (x,) = ctx.saved_tensors
            dy = dy.transpose(0, 1).reshape(x.shape[0], -1, dy.shape[-1])
            gwt = reference_weight_grad(x, dy, ctx.wt_shape, ctx.every)
        else:
            gwt = np.empty(tuple(ctx.wt_shape), np.float32)
            _, weight_grad, chunks = _kernels(gwt.shape[0])
            weight_grad(*ctx.rows, dy.contiguous().numpy(), ctx.every, chunks, gwt)
            gwt = torch.from_numpy(gwt)
            del ctx.rows
        return None, gwt.transpose(-1, -2), None


def sparse_first_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, shared: bool,
                       every: bool = False) -> torch.Tensor:  # fmt: skip
    """The first linear layer of ``mlp_forward`` on the nonzero inputs of ``x``.

    ``shared``: ``x [..., F]``, ``w [U, F]``, ``b [U]`` -> ``[..., U]``. Per-agent networks: ``x [N,
    K, F]``, ``w [K, U, F]``, ``b [K, U]`` -> ``[N, K, U]`` (network ``k`` on agent ``k``), or with
    ``every`` ``[N * K, K, U]`` (network ``m`` on every agent's row, at ``[n * K + k, m]``: the
    layout ``mlp_forward`` gets from the expanded input), views of
    :func:`network_major_first_layer`.
    """
    if not shared:
        return network_major_first_layer(x, w, b, every).transpose(0, 1)
    h = _SparseLinear.apply(_rows(x), w[None], False)[0]  # [R, U]
    h = h.reshape(*x.shape[:-1], -1) + b
    return every_network(h) if every else h


def every_network(t: torch.Tensor) -> torch.Tensor:
    """``t [N, K, D]`` -> ``[N * K, K, D]``: agent ``k``'s row of transition ``n`` once for every
    network ``m``, at ``[n * K + k, m]`` (a copy)."""
    N, K, D = t.shape
    return t[:, :, None, :].expand(N, K, K, D).reshape(N * K, K, D)


def network_major_first_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor,
                              every: bool = False) -> torch.Tensor:  # fmt: skip
    """Per-agent networks' first layer network-major: ``x [N, K, F]`` -> ``[K, N, U]``, or with
    ``every`` ``[K, N * K, U]`` (network ``m``'s rows at ``[m]``); the bias added in place."""
    return _SparseLinear.apply(_rows(x), w, every).add_(b[:, None, :])


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``x [..., F]`` -> ``[R, F]``, checked for the kernel."""
    if x.dtype != torch.float32 or x.device.type != "cpu":
        raise ValueError(
            f"first_layer='sparse': needs float32 CPU inputs, got {x.dtype} on {x.device}"
        )
    return x.detach().reshape(-1, x.shape[-1]).contiguous()
