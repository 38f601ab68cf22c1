"""Rule by rule: each scalar helper of the fused kernel against the vectorised torch function that is
its reference (docs/design.md, "One home per rule"), bit for bit on random inputs. Whole runs are
compared step for step in test_backends.py."""

import numpy as np
import pytest
import torch

from swarmq_torch import rng
from swarmq_torch.learn.tabular import numba_cpu as nb
from swarmq_torch.learn.tabular.rules import greedy_action, q_update_, share_within
from swarmq_torch.sim.task import TaskConfig

pytestmark = pytest.mark.skipif(not nb.AVAILABLE, reason="numba not installed")
G = torch.Generator().manual_seed(1234)


def test_draws_are_the_counter_based_hash():
    keys = torch.randint(0, 2**32, (200,), generator=G)
    ctrs = torch.randint(0, 2**32, (200,), generator=G)
    u, v = rng.draws(keys, ctrs)
    for i in range(200):
        assert nb._draws(int(keys[i]), int(ctrs[i])) == (int(u[i]), int(v[i]))


def test_q_max_is_amax():
    q = torch.randn(2, 3, 5, 4, generator=G)
    qn = q.numpy()
    for b, k, s in np.ndindex(2, 3, 5):
        assert np.float32(nb._qmax(qn, b, k, s)) == q[b, k, s].amax().item()


@pytest.mark.parametrize("terminal", [False, True])
def test_td_update_is_q_update(terminal):
    for _ in range(200):
        Q = torch.randn(1, 1, 2, 4, generator=G) * 10
        a = int(torch.randint(0, 4, (1,), generator=G))
        r = float(torch.randn(1, generator=G) * 5)
        alpha, gamma = 0.1, 0.9
        want = Q.clone()
        q_update_(want, torch.tensor([[0]]), torch.tensor([[a]]), torch.tensor([[r]]),
                  torch.tensor([[1]]), torch.tensor([[terminal]]), alpha, gamma)  # fmt: skip
        qn = Q.numpy()
        # Scalars cross the Python boundary as float64: hand them back as the kernel's float32.
        qmax = np.float32(nb._qmax(qn, 0, 0, 1))
        got = nb._td(qn[0, 0, 0, a], np.float32(r), qmax, terminal, np.float32(alpha),
                     np.float32(gamma))  # fmt: skip
        assert np.float32(got) == want[0, 0, 0, a].item()


@pytest.mark.parametrize("tie_break", ["random", "first"])
def test_greedy_choice_with_ties_is_greedy_action(tie_break):
    rows = torch.randint(0, 3, (500, 4), generator=G).float()  # many ties
    v = torch.randint(0, 2**24, (500,), generator=G)
    want = greedy_action(rows, v, tie_break)
    for i in range(500):
        got = nb._greedy(rows[i].numpy(), int(v[i]), tie_break == "first")
        assert got == int(want[i]), (rows[i], int(v[i]))


def test_share_at_a_cell_is_eq6():
    Q = torch.randn(1, 5, 7, 4, generator=G)
    Q[torch.rand(Q.shape, generator=G) < 0.4] = 0.0  # untouched entries
    Q[0, :, 3] = 0.0  # a cell no agent touched
    Q[0, :, 4] = -torch.rand(5, 4, generator=G)  # only negative values: a negative wins over 0
    want = share_within(Q)
    got = Q.clone().numpy()
    for s in range(7):
        nb._share_cell(got, 0, s)
    assert torch.equal(torch.from_numpy(got), want)


@pytest.mark.parametrize(
    "kw",
    [dict(method="sql"), dict(method="sql", bonus="add", rewards={"step": -0.1}),
     dict(method="sql-d"), dict(method="sql-sie", share_period=2)],
    ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()),
)  # fmt: skip
def test_the_plain_baseline_does_the_reference_work(kw):
    """The benchmark's plain loop follows the library's rules (sharing period included): the same
    tables and team steps as the torch reference, bit for bit."""
    from conftest import SMALL, tabular
    from swarmq_torch.bench.plain_baseline import PlainRun
    from swarmq_torch.learn.tabular import backends
    from swarmq_torch.learn.tabular.build import fresh_state, make_context, tables_for, trial_worlds
    from swarmq_torch.learn.tabular.roi import pretrain_roi
    from swarmq_torch.sim.world import WorldConfig

    cfg = tabular(trials=3, episodes=8, eps_decay=0.2, roi_episodes=40, max_steps=60,
                  world=WorldConfig(**SMALL), **kw)  # fmt: skip
    worlds = trial_worlds(cfg)
    ctx = make_context(cfg, tables_for(cfg, worlds, "cpu"))
    qroi = None
    if cfg.spec.decompose:
        one = pretrain_roi(cfg.replace(trials=1), worlds).qroi
        qroi_b = one.expand(cfg.batch, -1, -1, -1).contiguous()
        qroi = one[0].numpy()
    else:
        qroi_b = torch.zeros(cfg.batch, 1, 1, 4)
    st = fresh_state(cfg, ctx, qroi_b, "cpu")
    plain = PlainRun(ctx, cfg.batch, q1=st.q1.numpy(), qroi=qroi)
    while int(st.ep.min()) < cfg.episodes:
        backends.advance(ctx, st, "torch", 50)
    while min(plain.ep) < cfg.episodes:
        plain.step()
    assert torch.equal(torch.from_numpy(plain.Q), st.q1)
    assert plain.team == st.out_team.tolist()


def test_the_plain_baseline_refuses_options_it_does_not_cover():
    from conftest import SMALL
    from swarmq_torch.bench.plain_baseline import PlainRun
    from swarmq_torch.learn.tabular.build import make_context, tables_for, trial_worlds
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.sim.world import WorldConfig

    cfg = TrainConfig(trials=1, method="sql-sae", task=TaskConfig(world=WorldConfig(**SMALL)))
    ctx = make_context(cfg, tables_for(cfg, trial_worlds(cfg), "cpu"))
    with pytest.raises(ValueError, match="share_across"):
        PlainRun(ctx, 1)
