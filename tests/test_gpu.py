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
@pytest.mark.parametrize("kind", ["form", "move"])
@pytest.mark.parametrize("method", ["dqn-shared", "dqn-sie"])
def test_deep_methods_train_and_evaluate_on_cuda(tmp_path, method, kind):
    from swarmq_torch import DQNConfig
    from swarmq_torch.runs.evaluation import evaluate_run

    task = dict(kind=kind, max_steps=40, view_radius=2, world=dict(width=8, height=8, agents=2),
                maps=dict(n_train=16))  # fmt: skip
    cfg = DQNConfig.from_dict(dict(method=method, device="cuda", frames=2048, num_envs=8,
                                   eval_max_steps=40, learning_starts=256, batch_size=16,
                                   hidden=32, eval_maps=4, distill_every=8, log_seconds=1e9,
                                   task=task))  # fmt: skip
    res = train(cfg, out=tmp_path / "run")
    assert next(res.value.parameters()).device.type == "cuda"
    rep = evaluate_run(tmp_path / "run", "heldout", 4)
    assert rep["success_rate"]["n"] == 4 and rep["task"] == kind


@pytest.mark.gpu
def test_the_fused_deep_loop_runs_on_one_cuda_device():
    """Env state, observations (the torch reference), replay and networks on the GPU: the loop runs
    and the env's trajectories equal the CPU's for the same actions."""
    from swarmq_torch import DQNConfig
    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.learn.deep.run import DeepRun
    from swarmq_torch.runs.lifecycle import train

    task = dict(max_steps=20, view_radius=2, world=dict(width=8, height=8, agents=2),
                maps=dict(n_train=8))  # fmt: skip
    cfg = DQNConfig.from_dict(dict(frames=512, num_envs=4, learning_starts=128, batch_size=8,
                                   hidden=16, eval_maps=2, device="cuda", task=task))  # fmt: skip
    res = train(cfg)
    assert res.summary()["updates"] > 0
    assert all(torch.isfinite(v).all() for v in res.value.state_dict().values())
    run = DeepRun(cfg)
    assert run.replay.fields["pos"].is_cuda and run.obs.is_cuda
    envs = [FormationEnv.from_config(cfg.env_task(), 4, device=d, seed=3) for d in ("cpu", "cuda")]
    for e in envs:
        e.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(30):
        a = torch.randint(0, 4, (4, 2), generator=g)
        for e in envs:
            e.advance(a.to(e.device))
        assert torch.equal(envs[0].pos, envs[1].pos.cpu())
        assert torch.equal(envs[0].observe(), envs[1].observe().cpu())


@pytest.mark.gpu
def test_the_move_env_on_cuda_matches_cpu():
    from swarmq_torch.envs.moving import MoveEnv
    from swarmq_torch.sim.moving import MoveConfig, move_maps

    maps = move_maps("move-50-9:validation", 3, MoveConfig(waypoints=[[20, 10]]))
    out = {}
    for dev in ("cpu", "cuda"):
        env = MoveEnv(maps, batch_size=3, max_steps=60, seed=4, device=dev)
        td = env.rollout(70, break_when_any_done=False)
        out[dev] = {k: td.get(k).cpu() for k in (("agents", "cell"), ("next", "deviation"),
                                                 ("next", "agents", "observation"))}  # fmt: skip
    for k in out["cpu"]:
        assert torch.equal(out["cpu"][k], out["cuda"][k]), k
