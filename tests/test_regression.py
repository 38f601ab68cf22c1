"""Pinned outputs of small runs (tabular and deep): any change of behaviour (a rule, a draw, an order of float operations)
changes these hashes and must be deliberate. The hashes cover every per-episode metric, the final
tables and the greedy evaluation; both backends give the same ones."""

import hashlib

import pytest
import torch

from conftest import SMALL
from swarmq_torch import TrainConfig, WorldConfig, train
from swarmq_torch.sim.task import TaskConfig

PINNED = {
    "sql": "84d81e2150956b5f",
    "sql-sae": "2b802286195e1238",
    "sql-d": "3bdffe028e1459fc",
    "sql-sie": "15c6a84c0917c4c9",
    "sql-d-sae": "0dcf6772b8db03a9",
}


#: The metrics the pins were taken over (metrics added later are pinned on their own).
PINNED_METRICS = (
    "agent_steps",
    "collisions",
    "first_step",
    "gap",
    "on_targets",
    "return",
    "success",
    "team_steps",
)


def run_hash(res) -> str:
    h = hashlib.sha256()
    for k in PINNED_METRICS:
        h.update(res.metrics[k].contiguous().numpy().tobytes())
    h.update(res.q1.numpy().tobytes())
    if res.qroi is not None:
        h.update(res.qroi.numpy().tobytes())
    for k in sorted(set(res.evaluation) & set(PINNED_METRICS)):
        h.update(res.evaluation[k].contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize(
    "method,backend",
    [(m, "numba") for m in PINNED] + [("sql-sie", "torch"), ("sql-d-sae", "torch")],
)
def test_pinned_small_runs(method, backend):
    cfg = TrainConfig(
        method=method,
        trials=2,
        episodes=40,
        roi_episodes=50,
        backend=backend,
        sae_worlds=2,
        task=TaskConfig(max_steps=120, world=WorldConfig(**SMALL)),
    )
    torch.set_num_threads(1)
    assert run_hash(train(cfg)) == PINNED[method]


#: Final weights, updates, training episodes and held-out evaluation of small deep runs, pinned on
#: the code before the one run lifecycle (``dqn.py``) and unchanged by it. The weights are bit-exact
#: on one CPU, not across CPUs: torch's float matrix kernels differ between processors, so each
#: kind of machine this project runs on has its own pin, and a run must equal one of them (a code
#: change moves both). The tabular pins above are integer arithmetic and the same everywhere.
DEEP_PINNED = {
    # the machines of 2026-12-16 to 2026-12-20 (the first pins)
    "earlier machines": {
        "dqn": ("00c37e876d46c233", 180, 72),
        "dqn-shared": ("4f0f4928f6f3d1c9", 180, 73),
        "dqn-sie-distill": ("984ac3a57dedab8e", 180, 72),
    },
    # AMD EPYC, torch's CPU capability AVX512 (2026-12-21; the code of 8f07a3b gave the same)
    "AMD EPYC, AVX512": {
        "dqn": ("92a901f1442c85d7", 180, 72),
        "dqn-shared": ("75ef7eded9201608", 180, 73),
        "dqn-sie-distill": ("5089241612efd6d2", 180, 72),
    },
}


@pytest.mark.parametrize("method", list(DEEP_PINNED["earlier machines"]))
def test_pinned_small_deep_runs(method):
    from swarmq_torch import DQNConfig

    cfg = DQNConfig.from_dict(dict(
        method=method, frames=3072, num_envs=8, steps_per_batch=8, eval_max_steps=40,
        learning_starts=256, batch_size=16, buffer_size=2000, eps_frames=1000, hidden=32,
        eval_maps=8, threads=1, log_seconds=1e9, checkpoint_frames=10**9, distill_every=16,
        distill_batch=64, distill_steps=3,
        task=dict(max_steps=40, view_radius=2, world=dict(width=8, height=8, agents=2),
                  maps=dict(density_min=0.0, density_max=0.1, n_train=32)),
    ))  # fmt: skip
    torch.set_num_threads(1)
    res = train(cfg)
    h = hashlib.sha256()
    for k, v in sorted(res.value.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().contiguous().numpy().tobytes())
    s = res.summary()
    got = (h.hexdigest()[:16], s["updates"], s["train_episodes"])
    pins = {kind: p[method] for kind, p in DEEP_PINNED.items()}
    assert got in pins.values(), f"{got} is none of the pins {pins}"
    ev = s["heldout"]
    assert (ev["success_rate"]["mean"], ev["team_steps"]["mean"], ev["sum_of_costs"]["mean"]) == (
        0.0, 40.0, 80.0,
    )  # fmt: skip
