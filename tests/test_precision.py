"""bfloat16 hidden layers (``DQNConfig.precision="bfloat16"``): the forward against its
specification, the gradients on the float32 weights, the refusals, and a run."""

from __future__ import annotations

import pytest
import torch
from test_dqn import _weights, tiny

from swarmq_torch.config import ConfigError
from swarmq_torch.learn.deep import sparse_input
from swarmq_torch.learn.deep.networks import mlp_forward
from swarmq_torch.runs.lifecycle import train

BF16 = torch.bfloat16
needs_numba = pytest.mark.skipif(not sparse_input.AVAILABLE, reason="needs numba ([fast] extra)")


def _net(shared: bool, K: int, sizes=(12, 16, 16, 4), seed=0):
    """``[(w, b)]`` of an MLP: ``[O, F]`` shared, ``[K, O, F]`` per agent; float32, with grads."""
    g = torch.Generator().manual_seed(seed)
    lead = () if shared else (K,)
    return [(torch.randn(*lead, o, i, generator=g).requires_grad_(),
             torch.randn(*lead, o, generator=g).requires_grad_())
            for i, o in zip(sizes[:-1], sizes[1:])]  # fmt: skip


def _spec_forward(layers, shared: bool, x: torch.Tensor) -> torch.Tensor:
    """The specification: every layer but the last on bfloat16 copies of its input, weight and
    bias, the last on the float32 ReLU of the one before."""
    h = x
    for i, (w, b) in enumerate(layers):
        last = i == len(layers) - 1
        if i:
            h = torch.relu(h)
        h, w, b = (h.float(), w, b) if last else (h.to(BF16), w.to(BF16), b.to(BF16))
        if shared:
            h = torch.nn.functional.linear(h, w, b)
        else:  # h [N, K, F] per agent k through w[k]
            h = torch.einsum("nkf,kof->nko", h, w) + b
    return h


@pytest.mark.parametrize("shared", [True, False])
def test_bfloat16_hidden_layers_are_their_specification_with_float32_values(shared):
    K = 3
    layers = _net(shared, K)
    x = torch.randint(0, 3, (5, K, 12)).float()
    out = mlp_forward(layers, shared, x, hidden=BF16)
    assert out.dtype == torch.float32 and out.shape == (5, K, 4)
    ref = _spec_forward(layers, shared, x)
    assert torch.allclose(out, ref, rtol=1e-2, atol=1e-2)
    full = mlp_forward(layers, shared, x)
    assert not torch.equal(out, full)  # the rounding is bfloat16's, not float32's
    assert torch.allclose(out, full, rtol=5e-2, atol=0.5)
    out.square().sum().backward()
    for w, b in layers:  # the master weights stay float32 and are reached by the gradient
        assert w.dtype == torch.float32 and w.grad.dtype == torch.float32
        assert w.grad.abs().sum() > 0 and b.grad.abs().sum() > 0


def test_the_output_layer_reads_float32():
    """Two actions whose values differ by less than bfloat16's step near them stay apart."""
    w1, b1 = torch.eye(2), torch.zeros(2)
    w2, b2 = torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([0.0, 1e-3])
    x = torch.tensor([[[10.0, 10.0]]])
    q = mlp_forward([(w1, b1), (w2, b2)], True, x, hidden=BF16)
    assert q[0, 0, 1] - q[0, 0, 0] == pytest.approx(1e-3, abs=1e-5)


def test_every_network_in_bfloat16_is_each_network_on_each_row():
    K = 3
    layers = _net(False, K)
    x = torch.randn(4, K, 12)
    every = mlp_forward(layers, False, x, every=True, hidden=BF16)  # [N * K, K, A]
    for m in range(K):
        own = [
            (w[m : m + 1].expand(K, *w.shape[1:]), b[m : m + 1].expand(K, -1)) for w, b in layers
        ]
        rows = mlp_forward(own, False, x, hidden=BF16)  # network m on every agent's row
        assert torch.allclose(every.reshape(4, K, K, -1)[:, :, m], rows, rtol=1e-2, atol=1e-2)


@needs_numba
@pytest.mark.parametrize("shared", [True, False])
def test_with_the_sparse_first_layer_the_layers_after_it_are_bfloat16(shared):
    """The sparse layer's float32 output, then the specification's bfloat16 and float32 layers."""
    K = 3
    layers = _net(shared, K)
    x = torch.randint(0, 3, (5, K, 12)).float() * (torch.rand(5, K, 12) < 0.3)
    out = mlp_forward(layers, shared, x, sparse=True, hidden=BF16)
    w, b = layers[0]
    first = (sparse_input.sparse_first_layer(x, w, b, True) if shared
             else sparse_input.network_major_first_layer(x, w, b).transpose(0, 1))  # fmt: skip
    (w2, b2), (w3, b3) = layers[1:]
    h = torch.relu(first).to(BF16)
    h = (torch.nn.functional.linear(h, w2.to(BF16), b2.to(BF16)) if shared
         else torch.einsum("nkf,kof->nko", h, w2.to(BF16)) + b2.to(BF16))  # fmt: skip
    h = torch.relu(h).float()
    ref = (torch.nn.functional.linear(h, w3, b3) if shared
           else torch.einsum("nkf,kof->nko", h, w3) + b3)  # fmt: skip
    assert out.dtype == torch.float32
    assert torch.allclose(out, ref, rtol=1e-2, atol=1e-2)
    assert not torch.equal(out, mlp_forward(layers, shared, x, sparse=True))
    out.sum().backward()
    assert all(w.grad.dtype == torch.float32 and w.grad.abs().sum() > 0 for w, _ in layers)


def test_bfloat16_is_refused_where_it_cannot_run():
    with pytest.raises(ConfigError, match="^precision: bfloat16 hidden layers run in the fused"):
        tiny(precision="bfloat16", loop="torchrl")
    with pytest.raises(ConfigError, match="^precision: got 'float16'"):
        tiny(precision="float16")


@pytest.mark.parametrize("method", ["dqn-shared", "dqn", "dqn-se-max", "sparse"])
def test_a_bfloat16_run_is_its_own_run_reproducibly(method):
    """Same seed, same weights; another rounding than the float32 run (the weights differ, close),
    the same episodes while acting is all random (epsilon 1: the rounding cannot flip an action)."""
    kw = dict(method=method, eval_maps=0, eps0=1.0, eps_min=1.0)
    if method == "sparse":
        kw.update(method="dqn-sie", first_layer="sparse")
    ra, rd = train(tiny(precision="bfloat16", **kw)), train(tiny(**kw))
    a, d = _weights(ra), _weights(rd)
    b = _weights(train(tiny(precision="bfloat16", **kw)))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(a[k].dtype == torch.float32 for k in a)
    assert ra.run.counters.episodes == rd.run.counters.episodes
    assert any(not torch.equal(a[k], d[k]) for k in a)
    assert all(torch.allclose(a[k], d[k], rtol=0.05, atol=0.02) for k in a)


def test_the_bench_measures_the_bfloat16_loop():
    from swarmq_torch.bench.deep import measure_loop

    r = measure_loop("dqn-shared", "bf16", 1, warmup=1, iterations=1,
                     overrides={"task.maps.n_train": 2})  # fmt: skip
    assert r["kind"] == "bf16" and r["frames"] == 256 and r["frames_per_s"] > 0
    assert r["phases"]["loss_update"]["seconds"] > 0
