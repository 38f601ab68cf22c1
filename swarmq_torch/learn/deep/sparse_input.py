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
* ``every=False``: ``[R, 1, U]``, row ``r`` through network ``r % G`` (its own agent's, or the shared
  one); ``every=True``: ``[R, G, U]``, every row through every network.
"""

from __future__ import annotations

import threading

import numpy as np
import torch

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised on machines without the [fast] extra
    AVAILABLE = False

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


def _forward_py(idx, val, start, wt, every, out):
    # Network by network, so that one network's weights stay in cache over its rows (row by row,
    # 16 networks' weights cycled through it); each output's sum is in the same order either way.
    # Indices are unsigned and the sum is kept in a local buffer: numba checks signed indices for
    # wrap-around, and an output that may alias the weights keeps the inner loop from vectorising
    # (each measured 2-3x slower).
    u = np.uint64
    R = start.shape[0] - 1
    G, U = u(wt.shape[0]), u(wt.shape[2])
    acc = np.empty(wt.shape[2], np.float32)
    for g in range(G):
        j = g if every else u(0)
        for r in range(u(0) if every else g, u(R), u(1) if every else G):
            acc[:] = np.float32(0.0)
            for i in range(u(start[r]), u(start[r + u(1)])):
                f, v = u(idx[i]), val[i]
                for o in range(U):
                    acc[o] += v * wt[g, f, o]
            for o in range(U):
                out[r, j, o] = acc[o]


def _weight_grad_py(idx, val, start, dy, every, gwt):
    u = np.uint64
    R = start.shape[0] - 1
    G, U = u(gwt.shape[0]), u(gwt.shape[2])
    d = np.empty(gwt.shape[2], np.float32)
    gwt[:] = np.float32(0.0)
    for g in range(G):
        j = g if every else u(0)
        for r in range(u(0) if every else g, u(R), u(1) if every else G):
            for o in range(U):
                d[o] = dy[r, j, o]
            for i in range(u(start[r]), u(start[r + u(1)])):
                f, v = u(idx[i]), val[i]
                for o in range(U):
                    gwt[g, f, o] += v * d[o]


if AVAILABLE:
    # Compiled on first use.
    _compact = njit(cache=True, nogil=True)(_compact_py)
    _forward = njit(cache=True, nogil=True)(_forward_py)
    _weight_grad = njit(cache=True, nogil=True)(_weight_grad_py)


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
    def forward(ctx, x, w, every):  # x [R, F], w [G, U, F] -> [R, J, U]
        wt = w.detach().transpose(-1, -2).contiguous()
        R, G, U = x.shape[0], wt.shape[0], wt.shape[2]
        ctx.every, ctx.wt_shape = every, wt.shape
        if not AVAILABLE:
            ctx.save_for_backward(x)
            return reference_forward(x, wt, every)
        ctx.rows = _compacted(x.numpy())  # the backward reuses the compacted rows
        out = np.empty((R, G if every else 1, U), np.float32)
        _forward(*ctx.rows, wt.numpy(), every, out)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, dy):
        dy = dy.contiguous()
        if not AVAILABLE:
            (x,) = ctx.saved_tensors
            gwt = reference_weight_grad(x, dy, ctx.wt_shape, ctx.every)
        else:
            gwt = np.empty(tuple(ctx.wt_shape), np.float32)
            _weight_grad(*ctx.rows, dy.numpy(), ctx.every, gwt)
            gwt = torch.from_numpy(gwt)
            del ctx.rows
        return None, gwt.transpose(-1, -2), None


def sparse_first_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, shared: bool,
                       every: bool = False) -> torch.Tensor:  # fmt: skip
    """The first linear layer of ``mlp_forward`` on the nonzero inputs of ``x``.

    ``shared``: ``x [..., F]``, ``w [U, F]``, ``b [U]`` -> ``[..., U]``. Per-agent networks: ``x [N,
    K, F]``, ``w [K, U, F]``, ``b [K, U]`` -> ``[N, K, U]`` (network ``k`` on agent ``k``), or with
    ``every`` ``[N * K, K, U]`` (network ``m`` on every agent's row, at ``[n * K + k, m]``: the
    layout ``mlp_forward`` gets from the expanded input).
    """
    if x.dtype != torch.float32 or x.device.type != "cpu":
        raise ValueError(
            f"first_layer='sparse': needs float32 CPU inputs, got {x.dtype} on {x.device}"
        )
    F = x.shape[-1]
    rows = x.detach().reshape(-1, F).contiguous()
    if shared:
        h = _SparseLinear.apply(rows, w[None], False)  # [R, 1, U]
        h = h.reshape(*x.shape[:-1], -1) + b
        if every:
            N, K = x.shape[:2]
            h = h[:, :, None, :].expand(N, K, K, h.shape[-1]).reshape(N * K, K, -1)
        return h
    N, K = x.shape[:2]
    h = _SparseLinear.apply(rows, w, every)  # [N * K, 1 or K, U]
    return h.reshape(N * K, K, -1) + b if every else h.reshape(N, K, -1) + b
