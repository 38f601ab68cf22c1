"""CUDA checks (skipped without a CUDA device)."""

import pytest
import torch

from conftest import SMALL
from swarmq_torch.methods import TrainConfig
from swarmq_torch.train import train
from swarmq_torch.world import WorldConfig


@pytest.mark.gpu
@pytest.mark.parametrize("method", ["sql", "sql-sie", "sql-sae"])
def test_cuda_matches_cpu(method):
    kw = dict(
        method=method,
        trials=3,
        episodes=30,
        max_steps=80,
        eps_decay=0.05,
        roi_episodes=50,
        sae_worlds=2,
        backend="torch",
        world=WorldConfig(**SMALL),
    )
    cpu = train(TrainConfig(**kw))
    gpu = train(TrainConfig(device="cuda", **kw))
    # Trajectories are integer-exact; tables may differ by float rounding only.
    assert torch.equal(cpu.metrics["team_steps"], gpu.metrics["team_steps"].cpu())
    assert torch.allclose(cpu.q1, gpu.q1.cpu(), atol=1e-5)
