"""Pinned outputs of small runs: any change of behaviour (a rule, a draw, an order of float operations)
changes these hashes and must be deliberate. The hashes cover every per-episode metric, the final
tables and the greedy evaluation; both backends give the same ones."""

import hashlib

import pytest
import torch

from conftest import SMALL
from swarmq_torch import TrainConfig, WorldConfig, train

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
        max_steps=120,
        roi_episodes=50,
        backend=backend,
        sae_worlds=2,
        world=WorldConfig(**SMALL),
    )
    torch.set_num_threads(1)
    assert run_hash(train(cfg)) == PINNED[method]
