"""Scripted episodes through the learning loop (both backends): the team bonus and Eq. 5."""

import pytest
import torch

from conftest import tabular
from swarmq_torch.learn.tabular import backends
from swarmq_torch.learn.tabular.build import make_context, trial_worlds
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.state import new_state
from swarmq_torch.sim.dynamics import build_tables
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import DOWN, RIGHT, UP, WorldConfig

BACKENDS = backends.available("cpu")


def setup(method, rows, roi, base, max_steps=50, **kw):
    cfg = tabular(
        method=method, trials=1, episodes=1, eps0=0.0, eps_min=0.0, max_steps=max_steps,
        world=WorldConfig(ascii_map=rows, roi=roi, base=base, obstacle_density=0.0), **kw,
    )  # fmt: skip
    w = trial_worlds(cfg)[0]
    tb = build_tables(w, roi_border=cfg.resolved_roi_border())
    ctx = make_context(cfg, tb)
    K, S = tb.n_agents, tb.n_states
    return cfg, w, tb, ctx, K, S


@pytest.mark.parametrize("backend", BACKENDS)
def test_sql_team_bonus_success_exact(backend):
    cfg, w, tb, ctx, K, S = setup("sql", ["...", "A.T"], roi=[2, 0, 1, 1], base=[0, 0, 1, 1])
    q = torch.zeros(1, K, S, 4)
    q[..., RIGHT] = 1.0
    st = new_state(ctx, 1, q, torch.zeros(1, 1, 1, 4), [0], [0], "cpu")
    backends.advance(ctx, st, backend, 10)
    s00, s10 = w.state(0, 0), w.state(1, 0)
    # step 1: Q(s00, R) = 1 + 0.1 * (0 + 0.9 * 1 - 1) = 0.99
    assert st.q1[0, 0, s00, RIGHT].item() == pytest.approx(0.99, abs=1e-6)
    # step 2 takes the target: 1 + 0.1 * (10 - 1) = 1.9; success bonus (td, terminal): 1.9 + 0.1 * (10 - 1.9) = 2.71
    assert st.q1[0, 0, s10, RIGHT].item() == pytest.approx(2.71, abs=1e-6)
    assert st.out_team[0, 0] == 2 and st.out_success[0, 0]
    assert st.out_return[0, 0, 0].item() == pytest.approx(20.0)  # 10 for the target + 10 bonus


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "mode,expected",
    [("td", 0.99 + 0.1 * (-2 + 0.9 * 1.0 - 0.99)), ("add", 0.99 + 0.1 * -2), ("none", 0.99)],
)
def test_sql_team_bonus_failure_exact(backend, mode, expected):
    cfg, w, tb, ctx, K, S = setup(
        "sql", ["...", "A.T"], roi=[2, 0, 1, 1], base=[0, 0, 1, 1], max_steps=1, bonus=mode
    )
    q = torch.zeros(1, K, S, 4)
    q[..., RIGHT] = 1.0
    st = new_state(ctx, 1, q, torch.zeros(1, 1, 1, 4), [0], [0], "cpu")
    backends.advance(ctx, st, backend, 3)
    # truncated after one step on no target: bonus -2 on the last pair (s00, R), bootstrapping from (1,0)
    assert st.q1[0, 0, w.state(0, 0), RIGHT].item() == pytest.approx(expected, abs=1e-6)
    assert st.out_team[0, 0] == 1 and not st.out_success[0, 0]


# agent 0 starts at (0,0), agent 1 at (0,1) (index order is state order)
EQ5 = dict(roi=[2, 0, 2, 2], base=[0, 0, 1, 2])


def eq5_setup(backend, **kw):
    rows = ["A..T", "A..T"]  # target 0 = (3,0), target 1 = (3,1)
    cfg, w, tb, ctx, K, S = setup("sql-d", rows, **EQ5, **kw)
    q = torch.zeros(1, K, S, 4)
    q[..., RIGHT] = 1.0  # sub-task 1: go right into the ROI
    R = tb.n_roi_states
    qroi = torch.zeros(1, 2, R, 4)
    loc = lambda x, y: (x - 2) * 2 + y  # noqa: E731
    # Q^0 leads to (3,0), Q^1 to (3,1); Q^1 is worth more everywhere, so both agents want target 1.
    qroi[0, 0, loc(2, 1), DOWN] = 3.0
    qroi[0, 0, loc(2, 0), RIGHT] = 3.0
    qroi[0, 0, loc(3, 1), DOWN] = 3.0
    qroi[0, 1, loc(2, 0), UP] = 5.0
    qroi[0, 1, loc(2, 1), RIGHT] = 5.0
    qroi[0, 1, loc(3, 0), UP] = 5.0
    st = new_state(ctx, 1, q, qroi, [0], [0], "cpu")
    return w, ctx, st


@pytest.mark.parametrize("backend", BACKENDS)
def test_eq5_selection_and_reselection(backend):
    w, ctx, st = eq5_setup(backend)
    backends.advance(ctx, st, backend, 2)  # both enter the ROI at step 2: (2,0) and (2,1)
    assert st.pos[0].tolist() == [w.state(2, 0), w.state(2, 1)]
    backends.advance(ctx, st, backend, 1)  # both choose k* = 1; agent 1 takes it, agent 0 moves up
    assert st.chosen[0].tolist() == [1, 1]
    assert st.finished[0].tolist() == [False, True] and st.pos[0, 0] == w.state(2, 1)
    backends.advance(ctx, st, backend, 1)  # target 1 taken: agent 0 re-chooses k* = 0 and goes down
    assert st.chosen[0, 0] == 0 and st.pos[0, 0] == w.state(2, 0)
    backends.advance(ctx, st, backend, 5)
    assert st.out_team[0, 0] == 5 and st.out_first[0, 0] == 3 and st.out_success[0, 0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_reserve_assignment_coordinates(backend):
    w, ctx, st = eq5_setup(backend, roi_assign="reserve")
    backends.advance(ctx, st, backend, 3)
    # agent 0 (first in index order) keeps target 1; agent 1 skips the reserved target and heads for 0
    assert st.chosen[0].tolist() == [1, 0]
    backends.advance(ctx, st, backend, 3)
    assert st.out_team[0, 0] == 4 and st.out_first[0, 0] == 4  # Eq. 5 alone needs 5 (test above)


@pytest.mark.parametrize("backend", BACKENDS)
def test_decomposed_roi_entry_is_terminal_with_plus_10(backend):
    w, ctx, st = eq5_setup(backend)
    backends.advance(ctx, st, backend, 2)
    # entering pair: Q(1,y; R) = 1 + 0.1 * (10 - 1) = 1.9 (terminal); the first pair bootstraps: 1 + 0.1 * (0.9 - 1)
    for k, y in ((0, 0), (1, 1)):
        assert st.q1[0, k, w.state(1, y), RIGHT].item() == pytest.approx(1.9, abs=1e-6)
        assert st.q1[0, k, w.state(0, y), RIGHT].item() == pytest.approx(0.99, abs=1e-6)


@pytest.mark.parametrize("period", [1, 3])
def test_sie_shares_only_at_period_boundaries(period):
    """Eq. 6 runs after every ``share_period``-th episode of a world and at no other time: right after
    such an episode every agent holds the same table, in between the tables differ."""
    from conftest import SMALL
    from swarmq_torch.learn.tabular.build import fresh_state, tables_for
    from swarmq_torch.learn.tabular.roi import pretrain_roi
    from swarmq_torch.learn.tabular.torch_ref import step_once

    cfg = TrainConfig(method='sql-sie', trials=1, episodes=7, share_period=period, roi_episodes=30, task=TaskConfig(max_steps=40, world=WorldConfig(**SMALL)))  # fmt: skip
    worlds = trial_worlds(cfg)
    ctx = make_context(cfg, tables_for(cfg, worlds, "cpu"))
    st = fresh_state(cfg, ctx, pretrain_roi(cfg, worlds).qroi, "cpu")
    seen = []
    while int(st.ep[0]) < cfg.episodes:
        e = int(st.ep[0])
        step_once(ctx, st)
        if int(st.ep[0]) > e:  # episode e just ended
            same = bool((st.q1 == st.q1[:, :1]).all())
            seen.append(same)
            assert same == ((e + 1) % period == 0), (e, same)
    assert any(seen) and (period == 1 or not all(seen))


@pytest.mark.parametrize("family", ["tabular", "deep"])
def test_every_hook_of_every_family_resolves(family):
    """Each ``"module:attr"`` the registry names is importable: a renamed or deleted function is a
    failing test, not a traceback when a user first renders or evaluates a run."""
    from swarmq_torch.learn import registry

    fam = registry.FAMILIES[family]
    for hook in ("trainer", "evaluator", "loader", "trajectory", "start_files"):
        if getattr(fam, hook) is not None:
            assert callable(fam.load(hook)), hook
