"""Every backend gives the same trajectories, tables and metrics, step for step, bit for bit."""

import pytest
import torch

from conftest import SMALL, tabular
from swarmq_torch.learn.tabular import backends
from swarmq_torch.learn.tabular.build import fresh_state, make_context, tables_for, trial_worlds
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.roi import pretrain_roi
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig

pytestmark = pytest.mark.skipif(
    "numba" not in backends.available("cpu"), reason="numba not installed"
)

CASES = [
    dict(method="sql"),
    dict(method="sql-sie"),
    dict(method="sql-d"),
    dict(method="sql-sae"),
    dict(method="sql-sae", sae_strategy="average", share_period=2),
    dict(method="sql-d-sae"),
    dict(method="sql", tie_break="first", bonus="add"),
    dict(method="sql-sie", share_period=3, q_init=0.5),
    dict(method="sql-sie", roi_explore=True, roi_learn=True),
    dict(method="sql-d", roi_border="free", reselect="every_step"),
    dict(method="sql-sie", roi_assign="reserve"),
    dict(method="sql", agent_blocking=True),
    dict(method="sql-sie", agent_blocking=True, map_per_trial=True, bonus="td"),
    # The fidelity options (issue 12): initial noise, a per-step reward, the epsilon schedules.
    dict(method="sql", q_init_noise=0.3),
    dict(method="sql-sie", q_init=-0.2, q_init_noise=0.4, q_init_dist="symmetric"),
    dict(method="sql-d-sae", q_init_noise=0.05),
    dict(method="sql", rewards={"step": -0.01}),
    dict(method="sql-sie", rewards={"step": -0.3}, roi_learn=True),
    dict(method="sql", eps_schedule="step", eps_decay=0.002),
    dict(method="sql-sae", eps_schedule="step", eps_decay=0.01, share_period=2),
    dict(method="sql-d", eps_schedule="linear"),
]


def make(kw, backend):
    cfg = tabular(
        **{
            "trials": 3,
            "episodes": 12,
            "max_steps": 60,
            "eps_decay": 0.1,
            "roi_episodes": 60,
            "sae_worlds": 2,
            "backend": backend,
            "world": WorldConfig(**SMALL),
            **kw,
        }
    )
    worlds = trial_worlds(cfg)
    tb = tables_for(cfg, worlds, "cpu")
    ctx = make_context(cfg, tb)
    B = cfg.batch
    if cfg.spec.decompose:
        qroi = pretrain_roi(cfg, worlds).qroi.repeat_interleave(cfg.worlds_per_trial, 0)
    else:
        qroi = torch.zeros(B, 1, 1, 4)
    return ctx, fresh_state(cfg, ctx, qroi, "cpu")


def assert_same(a, b, where):
    for k, v in a.state_dict().items():
        assert torch.equal(v, getattr(b, k)), f"{where}: state field {k} differs"


@pytest.mark.parametrize("kw", CASES, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_numba_equals_torch_step_for_step(kw):
    ctx_t, st_t = make(kw, "torch")
    ctx_n, st_n = make(kw, "numba")
    assert_same(st_t, st_n, "init")
    done = 0
    for n in [1] * 30 + [7, 50, 100, 400, 10000]:
        backends.advance(ctx_t, st_t, "torch", n)
        backends.advance(ctx_n, st_n, "numba", n)
        done += n
        assert_same(st_t, st_n, f"after {done} steps")
        if int(st_t.ep.min()) >= ctx_t.episodes:
            break
    assert int(st_n.ep.min()) == ctx_n.episodes


def test_roi_pretraining_equal_across_backends():
    cfg = TrainConfig(
        method="sql-sie", trials=2, roi_episodes=80, task=TaskConfig(world=WorldConfig(**SMALL))
    )
    a = pretrain_roi(cfg.replace(backend="torch"), trial_worlds(cfg))
    b = pretrain_roi(cfg.replace(backend="numba"), trial_worlds(cfg))
    assert torch.equal(a.qroi, b.qroi) and torch.equal(a.steps, b.steps)


def test_chunking_and_threads_do_not_change_results():
    ctx, s1 = make(dict(method="sql-sie"), "numba")
    _, s2 = make(dict(method="sql-sie"), "numba")
    backends.advance(ctx, s1, "numba", 100000, threads=1)
    for _ in range(400):
        backends.advance(ctx, s2, "numba", 3, threads=2)
    assert_same(s1, s2, "chunked")


def test_the_kernel_arguments_are_packed_by_name():
    """Each kernel parameter is found by its name (an alias, a run-state, context or table field), so
    reordering the kernel's parameters cannot silently feed it the wrong tensor."""
    import numpy as np

    from swarmq_torch.learn.tabular import numba_cpu

    if not numba_cpu.AVAILABLE:
        pytest.skip("numba is not installed")
    cfg = TrainConfig(
        method="sql-sie", trials=2, episodes=3, task=TaskConfig(world=WorldConfig(**SMALL))
    )
    worlds = trial_worlds(cfg)
    tables = tables_for(cfg, worlds, "cpu")
    ctx = make_context(cfg, tables)
    st = fresh_state(cfg, ctx, torch.zeros(2, 1, 1, 4), "cpu")
    names = numba_cpu.kernel_params()
    groups = numba_cpu.pack(ctx, st, 7)
    args = {k: v for grp in groups for k, v in grp._asdict().items()}
    assert len(args) == len(names) == len(set(names))
    # The kernel reads its inputs by field name only (no positional lists).
    import inspect

    assert list(inspect.signature(numba_cpu.run_chunk.py_func).parameters) == [
        "g0",
        "g1",
        "kc",
        "km",
        "ks",
    ]
    for field, t in st.state_dict().items():
        alias = {"out_on_targets": "out_on", "out_collisions": "out_coll",
                 "out_agent_steps": "out_steps", "out_return": "out_ret"}.get(field, field)  # fmt: skip
        assert np.shares_memory(args[alias], t.numpy()), field  # the kernel writes the state itself
    assert args["n_steps"] == 7 and args["W"] == 1 and args["al"] == np.float32(cfg.alpha)
    assert args["share_within"] is True and args["next_state"] is not None
