"""The sparse first layer (``DQNConfig.first_layer="sparse"``): its kernel against its torch
specification, against the dense layer, and in a run."""

from __future__ import annotations

import pytest
import torch
from test_dqn import _weights, tiny

from swarmq_torch.config import ConfigError
from swarmq_torch.learn.deep import sparse_input
from swarmq_torch.learn.deep.networks import mlp_forward
from swarmq_torch.runs.lifecycle import train

needs_numba = pytest.mark.skipif(not sparse_input.AVAILABLE, reason="needs numba ([fast] extra)")


def _inputs(N, K, F, density, seed=0):
    """View-like rows: small counts where nonzero, and a dense float tail (the vector)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(1, 4, (N, K, F), generator=g).float()
    x = x * (torch.rand(N, K, F, generator=g) < density)
    x[..., -3:] = torch.randn(N, K, 3, generator=g)
    x[0, 0] = 0.0  # an all-zero row
    return x


def _layer(shared, K, F, U, seed=1):
    g = torch.Generator().manual_seed(seed)
    shape = (U, F) if shared else (K, U, F)
    w = torch.randn(shape, generator=g)
    b = torch.randn(shape[:-1], generator=g)
    return w, b


CASES = [(True, False), (False, False), (False, True), (True, True)]


def _dense(x, w, b, shared, every):
    """The first layer as mlp_forward computes it on the (expanded) input."""
    return mlp_forward([(w, b)], shared, x, sparse=False, every=every)


@needs_numba
@pytest.mark.parametrize("shared,every", CASES)
@pytest.mark.parametrize("density", [0.0, 0.07, 1.0])
@pytest.mark.parametrize("threads", [1, 2])
def test_the_kernel_is_its_torch_specification_bit_for_bit(shared, every, density, threads,
                                                           monkeypatch):  # fmt: skip
    """At 2 threads the kernels split their work in tasks (a shared network's rows and units in
    halves): each output is still the one sum of the specification."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    try:
        _kernel_against_specification(shared, every, density)
    finally:
        torch.set_num_threads(before)


def _kernel_against_specification(shared, every, density):
    N, K, F, U = 6, 3, 40, 24
    x = _inputs(N, K, F, density)
    w, _ = _layer(shared, K, F, U)
    wt = (w[None] if shared else w).transpose(-1, -2).contiguous()
    rows = x.reshape(-1, F)
    out = sparse_input._SparseLinear.apply(rows, w[None] if shared else w, every and not shared)
    ref = sparse_input.reference_forward(rows, wt, every and not shared)  # [R, 1 or K, U]
    G = out.shape[0]  # network-major: row r at [r % G, r // G] without every
    assert torch.equal(out, ref.reshape(-1, G, ref.shape[-1]).transpose(0, 1))
    dy = torch.randn(out.shape, generator=torch.Generator().manual_seed(2))
    wg = (w[None] if shared else w).clone().requires_grad_(True)
    sparse_input._SparseLinear.apply(rows, wg, every and not shared).backward(dy)
    ref = sparse_input.reference_weight_grad(rows, dy.transpose(0, 1).reshape(ref.shape),
                                             wt.shape, every and not shared)  # fmt: skip
    assert torch.equal(wg.grad, ref.transpose(-1, -2))


@needs_numba
def test_a_zero_input_is_skipped_not_multiplied():
    """An input that is 0 contributes nothing, whatever its weight (the dense product gives nan
    for 0 * inf): kernel and specification agree on it."""
    x = _inputs(4, 1, 20, 0.2).reshape(4, 20)
    x[:, 5] = 0.0
    w, _ = _layer(True, 1, 20, 8)
    w[:, 5] = float("inf")
    out = sparse_input._SparseLinear.apply(x, w[None], False)[0]
    assert torch.isfinite(out).all()
    ref = sparse_input.reference_forward(x, w[None].transpose(-1, -2), False)[:, 0]
    assert torch.equal(out, ref)


@pytest.mark.parametrize("shared,every", CASES)
def test_the_sparse_layer_is_the_dense_layer_up_to_rounding(shared, every):
    """Same values and weight and bias gradients as the dense product (float32 rounding apart),
    in the layout mlp_forward's later layers read."""
    N, K, F, U = 5, 4, 60, 16
    x = _inputs(N, K, F, 0.1)
    w, b = _layer(shared, K, F, U)
    ws, bs = w.clone().requires_grad_(True), b.clone().requires_grad_(True)
    wd, bd = w.clone().requires_grad_(True), b.clone().requires_grad_(True)
    hs = sparse_input.sparse_first_layer(x, ws, bs, shared, every)
    hd = _dense(x, wd, bd, shared, every)
    assert hs.shape == hd.shape
    torch.testing.assert_close(hs, hd, rtol=1e-5, atol=1e-5)
    dy = torch.randn(hs.shape, generator=torch.Generator().manual_seed(3))
    hs.backward(dy)
    hd.backward(dy)
    torch.testing.assert_close(ws.grad, wd.grad, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(bs.grad, bd.grad, rtol=1e-5, atol=1e-4)


@needs_numba
def test_without_numba_the_layer_computes_the_same_bits(monkeypatch):
    """The torch specification runs where numba is missing: a run does not depend on the extra."""
    x = _inputs(4, 3, 30, 0.1)
    w, b = _layer(False, 3, 30, 8)
    outs = []
    for available in (True, False):
        monkeypatch.setattr(sparse_input, "AVAILABLE", available)
        wg = w.clone().requires_grad_(True)
        h = sparse_input.sparse_first_layer(x, wg, b, False, True)
        h.backward(torch.ones_like(h))
        outs.append((h.detach(), wg.grad))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])


def test_the_sparse_layer_is_refused_where_it_cannot_run():
    with pytest.raises(ConfigError, match="^first_layer: the sparse first layer runs in the fused"):
        tiny(first_layer="sparse", loop="torchrl")
    with pytest.raises(ConfigError, match="^first_layer: got 'csr'"):
        tiny(first_layer="csr")
    with pytest.raises(ValueError, match="float32 CPU inputs"):
        w, b = _layer(True, 1, 8, 4)
        sparse_input.sparse_first_layer(torch.zeros(2, 1, 8, dtype=torch.float64), w, b, True)


@pytest.mark.parametrize("method", ["dqn-shared", "dqn", "dqn-se-max"])
def test_a_sparse_run_is_its_own_run_reproducibly(method):
    """Same seed, same weights; another rounding than the dense run (the weights differ), the
    same episodes while acting is all random (epsilon 1: the rounding cannot flip an action)."""
    kw = dict(method=method, eval_maps=0, eps0=1.0, eps_min=1.0)
    ra, rd = train(tiny(first_layer="sparse", **kw)), train(tiny(**kw))
    a, d = _weights(ra), _weights(rd)
    b = _weights(train(tiny(first_layer="sparse", **kw)))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert ra.run.counters.episodes == rd.run.counters.episodes
    assert any(not torch.equal(a[k], d[k]) for k in a)
    assert all(torch.allclose(a[k], d[k], rtol=1e-3, atol=1e-4) for k in a)


def test_the_bench_measures_the_sparse_loop():
    from swarmq_torch.bench.deep import measure_loop

    r = measure_loop("dqn-shared", "sparse", 1, warmup=1, iterations=1,
                     overrides={"task.maps.n_train": 2})  # fmt: skip
    assert r["kind"] == "sparse" and r["frames"] == 256 and r["frames_per_s"] > 0
    assert r["phases"]["loss_update"]["seconds"] > 0
