"""Exact numbers for every update rule, sharing rule and the epsilon schedule."""

import math

import pytest
import torch

from swarmq_torch import rng
from swarmq_torch.learn.tabular.config import TrainConfig, epsilon_schedule
from swarmq_torch.learn.tabular.rules import (
    egreedy,
    greedy_action,
    q_update,
    share_across_groups,
    share_average,
    share_best,
    share_within,
    share_within_worlds,
)

f32 = torch.float32


def table(B=1, K=1, S=3, A=4):
    return torch.zeros(B, K, S, A, dtype=f32)


def t(x, dt=torch.long):
    return torch.tensor([[x]], dtype=dt)


def test_td_update_exact_numbers():
    Q = table()
    Q[0, 0, 1] = torch.tensor([0.5, 2.0, -1.0, 0.0])
    Q[0, 0, 0, 3] = 1.0
    # Q(0,3) += 0.1 * (-1 + 0.9 * max Q(1) - Q(0,3)) = 1 + 0.1 * (-1 + 1.8 - 1) = 0.98
    Q2 = q_update(Q, t(0), t(3), t(-1.0, f32), t(1), t(False, torch.bool), alpha=0.1, gamma=0.9)
    assert Q2[0, 0, 0, 3].item() == pytest.approx(0.98, abs=1e-7)
    assert Q[0, 0, 0, 3].item() == 1.0  # functional
    # Only that entry changed.
    d = (Q2 != Q).nonzero().tolist()
    assert d == [[0, 0, 0, 3]]


def test_terminal_does_not_bootstrap_truncated_does():
    Q = table()
    Q[0, 0, 2] = 5.0
    term = q_update(Q, t(0), t(1), t(10.0, f32), t(2), t(True, torch.bool), alpha=0.5, gamma=0.9)
    assert term[0, 0, 0, 1].item() == pytest.approx(5.0)  # 0 + 0.5 * (10 - 0)
    boot = q_update(Q, t(0), t(1), t(10.0, f32), t(2), t(False, torch.bool), alpha=0.5, gamma=0.9)
    assert boot[0, 0, 0, 1].item() == pytest.approx(0.5 * (10 + 0.9 * 5.0))


def test_masked_agents_do_not_learn():
    Q = table(1, 2)
    s = torch.tensor([[0, 0]])
    Q2 = q_update(
        Q,
        s,
        s,
        torch.tensor([[1.0, 1.0]]),
        s,
        torch.tensor([[True, True]]),
        0.1,
        0.9,
        mask=torch.tensor([[True, False]]),
    )
    assert Q2[0, 0, 0, 0].item() == pytest.approx(0.1) and Q2[0, 1].abs().sum() == 0


def test_sie_sharing_nonzero_max_over_agents():
    Q = torch.zeros(1, 3, 1, 4)
    Q[0, :, 0, 0] = torch.tensor([0.0, -0.5, 0.0])  # a negative beats untouched zeros
    Q[0, :, 0, 1] = torch.tensor([-2.0, -0.5, 0.0])  # the larger negative
    Q[0, :, 0, 2] = torch.tensor([3.0, -1.0, 7.0])  # positives: the max
    # action 3 all zero: stays 0
    S = share_within(Q)
    for k in range(3):
        assert S[0, k, 0].tolist() == [-0.5, -0.5, 7.0, 0.0]


def test_sie_share_selected_worlds_only():
    q = torch.zeros(2, 2, 1, 4)
    q[:, 0, 0, 0] = 1.0
    share_within_worlds(q, torch.tensor([True, False]))
    assert q[0, 1, 0, 0] == 1.0 and q[1, 1, 0, 0] == 0.0


def test_sae_best_and_average():
    Q = torch.arange(2 * 3 * 2, dtype=f32).reshape(2, 3, 2)  # [G=2, W=3, ...]
    score = torch.tensor([[30, 10, 10], [5, 6, 7]])
    B = share_best(Q, score)
    assert torch.equal(B[0], Q[0, 1].expand(3, 2))  # first of the tied minima
    assert torch.equal(B[1], Q[1, 0].expand(3, 2))
    Avg = share_average(Q)
    assert torch.allclose(Avg[0], Q[0].mean(0).expand(3, 2))
    qt = Q.reshape(6, 1, 1, 2).clone()
    share_across_groups(qt, torch.tensor([False, True]), 3, "best", score.reshape(-1))
    assert torch.equal(qt.reshape(2, 3, 2)[0], Q[0]) and torch.equal(
        qt.reshape(2, 3, 2)[1], Q[1, 0].expand(3, 2)
    )


def test_epsilon_schedule_reaches_floor_near_3000():
    eps = epsilon_schedule(1.0, 0.001, 0.05, 10000)
    first = int((eps <= 0.05).nonzero()[0])
    assert first == math.ceil(math.log(0.05) / math.log(0.999)) == 2995
    assert eps[0] == 1.0 and eps[1] == pytest.approx(0.999) and eps[-1] == 0.05
    assert TrainConfig().floor_reached_episode() == 2995
    roi = epsilon_schedule(1.0, 0.005, 0.05, 1000)
    assert int((roi <= 0.05).nonzero()[0]) == math.ceil(math.log(0.05) / math.log(0.995))


def test_tie_breaking_spreads_over_all_tied_actions():
    q = torch.tensor([[1.0, 3.0, 3.0, 3.0]]).expand(4000, 4)
    key = rng.episode_key(rng.world_key(0, 0), 0)
    _, v = rng.draws(key, torch.arange(4000))
    a = greedy_action(q, v)
    counts = torch.bincount(a, minlength=4)
    assert counts[0] == 0
    assert (counts[1:] > 1200).all(), counts  # ~1333 each
    assert (greedy_action(q, v, "first") == 1).all()


def test_egreedy_explores_at_rate_eps():
    q = torch.zeros(20000, 4)
    q[:, 2] = 1.0
    key = rng.episode_key(rng.world_key(1, 0), 0)
    u, v = rng.draws(key, torch.arange(20000))
    thr = rng.eps_thresholds(torch.tensor(0.3))
    a = egreedy(q, u, v, thr)
    # greedy picks 2; exploring picks each action 1/4 of the time: P(a != 2) = 0.3 * 0.75
    frac = (a != 2).double().mean().item()
    assert abs(frac - 0.225) < 0.015
    assert (egreedy(q, u, v, rng.eps_thresholds(torch.tensor(0.0))) == 2).all()


def test_rng_is_a_pure_function_of_counters():
    k1 = rng.episode_key(rng.world_key(5, 3), 7)
    k2 = rng.episode_key(rng.world_key(5, torch.tensor([3])), torch.tensor([7]))
    assert int(k1) == int(k2[0])
    u, v = rng.draws(k1, 11)
    assert 0 <= u < 2**24 and 0 <= v < 2**24
    assert rng.draws(k1, 11) == (u, v)
