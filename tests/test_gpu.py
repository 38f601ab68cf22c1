"""CUDA checks (skipped without a CUDA device)."""

import pytest
import torch

from conftest import SMALL, tabular
from swarmq_torch.runs.lifecycle import train
from swarmq_torch.sim.world import WorldConfig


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
    cpu = train(tabular(**kw))
    gpu = train(tabular(device="cuda", **kw))
    # Trajectories are integer-exact; tables may differ by float rounding only.
    assert torch.equal(cpu.metrics["team_steps"], gpu.metrics["team_steps"].cpu())
    assert torch.allclose(cpu.q1, gpu.q1.cpu(), atol=1e-5)


@pytest.mark.gpu
@pytest.mark.parametrize("method", ["dqn-shared", "dqn-sie"])
def test_deep_methods_train_and_evaluate_on_cuda(tmp_path, method):
    from swarmq_torch.learn.deep.dqn import DQNConfig, train_dqn
    from swarmq_torch.runs.evaluation import evaluate_run

    cfg = DQNConfig(method=method, device="cuda", frames=2048, num_envs=8, max_steps=40,
                    eval_max_steps=40, learning_starts=256, batch_size=16, hidden=32,
                    view_radius=2, eval_maps=4, share_period=1, log_seconds=1e9,
                    maps=dict(width=8, height=8, agents=2, n_train=16))  # fmt: skip
    res = train_dqn(cfg, out=tmp_path / "run", progress=False)
    assert next(res.value.parameters()).device.type == "cuda"
    rep = evaluate_run(tmp_path / "run", "heldout", 4)
    assert rep["team_steps"]["n"] == 4
