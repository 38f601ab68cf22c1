"""The deep methods: loss, target updates, the deep SIE rule, replay, determinism, resume, learning."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from conftest import load_script, tensorboard_scalars
from swarmq_torch.config import ConfigError, field_checks
from swarmq_torch.learn.deep.config import DQNConfig
from swarmq_torch.learn.deep.networks import (
    all_networks_on,
    policy_modules,
    share_max,
    value_network,
)
from swarmq_torch.learn.deep.run import REPLAY_KEYS, DeepRun, make_loss
from swarmq_torch.runs.lifecycle import train
from swarmq_torch.sim.maps import MapDistribution

#: 8 x 8, 2 agents: small enough to learn in seconds.
TINY_TASK = dict(max_steps=40, view_radius=2, world=dict(width=8, height=8, agents=2),
                 maps=dict(density_min=0.0, density_max=0.1, n_train=32))  # fmt: skip
#: Frames of one collection of ``tiny()``.
BATCH = 64


def tiny(task=None, **kw) -> DQNConfig:
    base = dict(frames=2048, num_envs=8, steps_per_batch=8, eval_max_steps=40,
                learning_starts=256, batch_size=16, buffer_size=2000, eps_frames=1000, hidden=32,
                eval_maps=4, threads=1, log_seconds=1e9, checkpoint_frames=10**9)  # fmt: skip
    t = {**TINY_TASK, **(task or {})}
    return DQNConfig.from_dict({**base, **kw, "task": t})


def _spec(K):
    from torchrl.data import Categorical, Composite

    return Composite(agents=Composite(action=Categorical(4, shape=(K,)), shape=(K,)))


def _batch(N, K, F, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    term = a(N, K, 1) < 0.3
    return TensorDict(
        {
            "agents": {"observation": a(N, K, F), "action": torch.randint(0, 4, (N, K), generator=g),
                       "terminated": torch.zeros(N, K, 1, dtype=torch.bool)},
            "next": {"agents": {"observation": a(N, K, F), "reward": a(N, K, 1) * 10 - 1,
                                "terminated": term, "done": term}},
        },
        batch_size=[N],
    )  # fmt: skip


@pytest.mark.parametrize("shared", [True, False])
def test_loss_is_the_hand_computed_double_dqn_td_error(shared):
    K, F, gamma = 3, 5, 0.9
    cfg = DQNConfig(gamma=gamma, loss_function="l2", double_dqn=True)
    value = value_network(F, K, shared, 8, 1)
    policy, _, _ = policy_modules(value, _spec(K), 0.0, 0.0, 1)
    loss, _ = make_loss(policy, _spec(K), cfg)
    with torch.no_grad():  # a target network unlike the online one, so double DQN shows
        for p in loss.target_value_network_params.values(True, True):
            p.mul_(-0.5).add_(0.1)
    batch = _batch(6, K, F)
    got = loss(batch.clone())["loss"]
    with torch.no_grad():
        online = value.module
        q = online(batch["agents", "observation"]).gather(-1, batch["agents", "action"][..., None])[
            ..., 0
        ]
        a_star = online(batch["next", "agents", "observation"]).argmax(-1, keepdim=True)
        nxt = TensorDict({"agents": {"observation": batch["next", "agents", "observation"]}}, [6])
        with loss.target_value_network_params.to_module(loss.value_network):
            q_next_all = loss.value_network(nxt)["agents", "action_value"]
        q_next = q_next_all.gather(-1, a_star)[..., 0]
        r = batch["next", "agents", "reward"][..., 0]
        term = batch["next", "agents", "terminated"][..., 0]
        target = r + gamma * q_next * (~term).float()
    assert got.shape == (6, K)
    torch.testing.assert_close(got, (q - target) ** 2, rtol=1e-5, atol=1e-6)


def _hand_loss(run, batch, every: bool, pooled: bool, weight: float = 1.0) -> torch.Tensor:
    """``[N, K]`` the loss of the sharing rules, one network and one agent at a time, from the
    TorchRL module (the online one, and a copy holding the target weights); ``weight``: the max's
    weight against each network's own value (``max_weight``)."""
    import copy

    from swarmq_torch.learn.deep.networks import mlp_layers

    online = run.value.module
    target = copy.deepcopy(online)
    with torch.no_grad():
        for (w, b), (tw, tb) in zip(mlp_layers(target.params), run.target_layers):
            w.copy_(tw)
            b.copy_(tb)
    obs, nxt = batch["observation"], batch["next_observation"]
    N, K, _ = obs.shape

    def net(module, x, m):  # network m on x [N, F]
        return module(x[:, None, :].expand(N, K, x.shape[-1]))[:, m]

    out = torch.zeros(N, K)
    with torch.no_grad():
        for j in range(K):
            if pooled:
                q_star = torch.stack([net(target, nxt[:, j], i) for i in range(K)]).amax(0)
                pick = torch.stack([net(online, nxt[:, j], i) for i in range(K)]).amax(0)
            losses = []
            for m in range(K) if every else [j]:
                q_m, pick_m = net(target, nxt[:, j], m), net(online, nxt[:, j], m)
                v_m = q_m.gather(-1, pick_m.argmax(-1, keepdim=True))[:, 0]
                v = q_star.gather(-1, pick.argmax(-1, keepdim=True))[:, 0] if pooled else v_m
                v = (1 - weight) * v_m + weight * v
                y = batch["reward"][:, j] + run.gamma * (~batch["next_terminated"][:, j]) * v
                pred = net(online, obs[:, j], m).gather(-1, batch["action"][:, j, None])[:, 0]
                losses.append(torch.nn.functional.smooth_l1_loss(pred, y, reduction="none"))
            out[:, j] = torch.stack(losses).mean(0)
    return out


def _loss_batch(N: int, K: int, F: int, seed: int) -> dict:
    """A sampled batch of ``N`` world transitions of ``K`` agents (``F`` inputs) for ``td_loss``."""
    g = torch.Generator().manual_seed(seed)
    return {"observation": torch.rand(N, K, F, generator=g),
            "next_observation": torch.rand(N, K, F, generator=g),
            "action": torch.randint(0, 4, (N, K), generator=g),
            "reward": torch.rand(N, K, generator=g) * 10 - 1,
            "next_terminated": torch.rand(N, K, generator=g) < 0.3}  # fmt: skip


@pytest.mark.parametrize("method", ["dqn", "dqn-sie-target", "dqn-se", "dqn-se-max"])
def test_the_loss_side_sharing_rules_are_their_hand_computed_targets(method):
    """dqn-sie-target: the next value is the max over every agent's target network (the action
    picked by the max over the online ones); dqn-se: every network learns every agent's transition,
    an agent's loss the mean over the networks."""
    from swarmq_torch.learn.deep import fused

    run = DeepRun(tiny(method=method, task={"world": {"width": 8, "height": 8, "agents": 3}}))
    with torch.no_grad():  # online and target networks that differ, so double DQN shows
        for w, _ in run.online:
            w.add_(torch.randn_like(w) * 0.3)
    N, K, F = 5, run.K, run.env.obs_size
    batch = _loss_batch(N, K, F, seed=1)
    spec = run.cfg.spec
    want = _hand_loss(run, batch, spec.experience == "all", spec.target == "max")
    got = fused.td_loss(run, batch)
    assert got.shape == (N, K)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    if method != "dqn":  # and the rule is not the plain loss
        plain = _hand_loss(run, batch, False, False)
        assert not torch.allclose(got, plain)
    loss = got.sum()
    loss.backward()  # the gradient reaches every network
    assert all(float(w.grad[k].abs().sum()) > 0 for w, _ in run.online for k in range(K))


@pytest.mark.parametrize("method", ["dqn-se-max", "dqn-se-max-late"])
def test_the_weight_of_the_max_blends_each_networks_own_value_with_the_max(method):
    """``max_weight`` lambda: network m's next value is ``(1 - lambda) v_m + lambda v_max`` (the
    hand-computed loss); 0 is dqn-se's loss, exactly, and 1 the max alone."""
    from swarmq_torch.learn.deep import fused

    task = {"world": {"width": 8, "height": 8, "agents": 3}}
    runs = {w: DeepRun(tiny(method=method, task=task, max_weight=w)) for w in (0.0, 0.3, 1.0)}
    se = DeepRun(tiny(method="dqn-se", task=task))
    for run in (*runs.values(), se):
        run.counters.frames = run.cfg.eps_frames  # the late max has started
        with torch.no_grad():  # online and target networks that differ, the same in every run
            torch.manual_seed(3)
            for w, _ in run.online:
                w.add_(torch.randn_like(w) * 0.3)
    batch = _loss_batch(5, se.K, se.env.obs_size, seed=4)
    got = {w: fused.td_loss(run, batch) for w, run in runs.items()}
    torch.testing.assert_close(got[0.3], _hand_loss(runs[0.3], batch, True, True, 0.3),
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    assert torch.equal(got[0.0], fused.td_loss(se, batch))
    assert not torch.allclose(got[0.3], got[0.0]) and not torch.allclose(got[0.3], got[1.0])


def test_a_weight_of_the_max_trains_dqn_se_bit_for_bit_at_zero():
    """A run's collections and updates: dqn-sie at max_weight 0 gives dqn-se's weights, tensor
    for tensor (and at 1, its own)."""
    task = {"world": {"width": 8, "height": 8, "agents": 3}}
    cfgs = [tiny(method="dqn-sie", max_weight=w, task=task) for w in (0.0, 1.0)]
    weights = []
    for cfg in [*cfgs, tiny(method="dqn-se", task=task)]:
        run = DeepRun(cfg)
        for _ in range(2):
            batch = next(run.batches())
            run.store(batch)
            run.learn(run.replay.sample())
        weights.append([w.detach().clone() for w, _ in run.online])
    zero, one, se = weights
    assert all(torch.equal(a, b) for a, b in zip(zero, se))
    assert not all(torch.equal(a, b) for a, b in zip(one, se))


@pytest.mark.parametrize("method", ["dqn", "dqn-shared", "dqn-se", "dqn-sie-target",
                                    "dqn-sie-distill"])  # fmt: skip
def test_a_weight_of_the_max_is_refused_where_there_is_no_max_to_weigh(method):
    with pytest.raises(ConfigError, match="^max_weight"):
        tiny(method=method, max_weight=0.5)
    with pytest.raises(ConfigError, match="^max_weight"):
        tiny(method="dqn-sie", max_weight=1.5)


def test_the_late_max_is_dqn_se_before_epsilons_floor_and_dqn_se_max_from_it():
    """dqn-se-max-late: the TD target is dqn-se's (each network's own target) until the frames
    reach eps_frames, and dqn-se-max's (the max over the agents' target networks) from then on; the
    switch reads the run's frame counter, which a checkpoint holds."""
    from swarmq_torch.learn.deep import fused

    task = {"world": {"width": 8, "height": 8, "agents": 3}}
    late, se, se_max = (DeepRun(tiny(method=m, task=task)) for m in
                        ("dqn-se-max-late", "dqn-se", "dqn-se-max"))  # fmt: skip
    with torch.no_grad():  # online and target networks that differ, the same in all three runs
        for run in (late, se, se_max):
            torch.manual_seed(3)
            for w, _ in run.online:
                w.add_(torch.randn_like(w) * 0.3)
    batch = _loss_batch(5, late.K, late.env.obs_size, seed=2)
    own, pooled = fused.td_loss(se, batch), fused.td_loss(se_max, batch)
    assert not torch.allclose(own, pooled)  # the two targets differ on this batch
    for frames, want in ((0, own), (late.cfg.eps_frames - 1, own), (late.cfg.eps_frames, pooled),
                         (10 * late.cfg.eps_frames, pooled)):  # fmt: skip
        late.counters.frames = frames
        assert torch.equal(fused.td_loss(late, batch), want), frames


@pytest.mark.parametrize("where", ["acting", "values"])
def test_the_path_prior_biases_acting_and_enters_the_loss_only_as_values(where):
    """``path_prior``: the agents act by ``argmax Q + xi * target_step``; with ``acting`` (HAQL)
    the TD loss is the plain one of the same network, with ``values`` it is the loss of ``Q + xi *
    target_step``; a prior without the target path is refused, naming the field."""
    from swarmq_torch.learn.deep import fused

    task = {"world": {"width": 8, "height": 8, "agents": 3}, "target_path": True}
    run = DeepRun(tiny(path_prior=100.0, path_prior_in=where, task=task))
    plain = DeepRun(tiny(task=task))
    N, K, F = 5, run.K, run.env.obs_size
    g = torch.Generator().manual_seed(1)
    bits = lambda: torch.nn.functional.one_hot(torch.randint(0, 4, (N, K), generator=g), 4)  # noqa: E731
    obs, nxt = torch.rand(N, K, F, generator=g), torch.rand(N, K, F, generator=g)
    obs[..., -4:], nxt[..., -4:] = bits(), bits()
    batch = {"observation": obs, "next_observation": nxt,
             "action": torch.randint(0, 4, (N, K), generator=g),
             "reward": torch.rand(N, K, generator=g) * 10 - 1,
             "next_terminated": torch.rand(N, K, generator=g) < 0.3}  # fmt: skip
    same = torch.allclose(fused.td_loss(run, batch), fused.td_loss(plain, batch))
    assert same == (where == "acting")
    td = TensorDict({"agents": {"observation": obs[0]}}, batch_size=[])
    acted = run.policy(td.clone())["agents", "action"]
    assert torch.equal(acted, obs[0, :, -4:].argmax(-1))  # the prior outweighs the values
    with pytest.raises(ConfigError, match="^path_prior"):
        tiny(path_prior=1.0)


def test_soft_and_hard_target_updates():
    K, F = 2, 4
    value = value_network(F, K, True, 8, 1)
    policy, _, _ = policy_modules(value, _spec(K), 0.0, 0.0, 1)
    loss, soft = make_loss(policy, _spec(K), DQNConfig(tau=0.25))
    online = loss.value_network_params.clone().detach()
    target0 = loss.target_value_network_params.clone().detach()
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(1.0)
    soft.step()
    for key, t in loss.target_value_network_params.items(True, True):
        torch.testing.assert_close(t.detach(), 0.75 * target0[key] + 0.25 * (online[key] + 1.0))
    loss, hard = make_loss(policy, _spec(K), DQNConfig(target_update="hard", hard_update_every=3))
    before = loss.target_value_network_params.clone().detach()
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(1.0)
    hard.step(), hard.step()
    for key, t in loss.target_value_network_params.items(True, True):
        assert torch.equal(t.detach(), before[key])  # not yet: 2 of 3 steps
    hard.step()
    for key, t in loss.target_value_network_params.items(True, True):
        assert torch.equal(t.detach(), loss.value_network_params[key].detach())


def test_sharing_lifts_every_network_to_the_max_on_the_shared_batch():
    torch.manual_seed(1)
    K, F = 3, 6
    value = value_network(F, K, False, 64, 1)
    obs = torch.rand(32, F)
    with torch.no_grad():
        before = all_networks_on(value, obs, K)
    q_star = before.amax(1, keepdim=True)
    assert bool((before < q_star - 0.05).any())  # the networks disagree before
    opt = torch.optim.Adam(value.parameters(), lr=1e-2)
    out = share_max(value, opt, obs, K, steps=500)
    with torch.no_grad():
        after = all_networks_on(value, obs, K)
    # The regression's tolerance: 5 % of the largest value; the mean shortfall falls 20-fold.
    tol = 0.05 * float(q_star.abs().max())
    assert bool((after >= q_star - tol).all()), float((q_star - after).max())
    assert out["gap_after"] < out["gap_before"] / 20 and out["max_gap_after"] <= tol


def test_sharing_uses_each_agents_own_network():
    """all_networks_on: network k on every observation is network k alone."""
    K, F = 3, 4
    value = value_network(F, K, False, 8, 1)
    obs = torch.rand(5, F)
    with torch.no_grad():
        every = all_networks_on(value, obs, K)
        x = torch.zeros(5, K, F)
        for k in range(K):
            x[:, k] = obs
            assert torch.allclose(every[:, k], value.module(x)[:, k])


def test_replay_holds_world_transitions_and_samples_what_was_written():
    run = DeepRun(tiny(loop="torchrl"))
    data = next(run.batches())
    run.close()
    flat = data.reshape(-1).select(*REPLAY_KEYS)
    run.replay.extend(flat)
    assert len(run.replay) == 64
    s = run.replay.sample()
    K, F = run.K, run.env.observer.size
    assert s["agents", "observation"].shape == (16, K, F)
    assert s["next", "agents", "reward"].shape == (16, K, 1)
    written = {tuple(o.flatten().tolist()) for o in flat["agents", "observation"][:, 0]}
    assert all(tuple(o.flatten().tolist()) in written for o in s["agents", "observation"][:, 0])
    # The buffer is a ring: writing past capacity keeps the newest items.
    other = DeepRun(tiny(buffer_size=50, loop="torchrl"))
    other.close()
    small = other.replay
    small.extend(flat)
    assert len(small) == 50


def _weights(res):
    return {k: v.clone() for k, v in res.value.state_dict().items()}


@pytest.mark.parametrize("method", ["dqn", "dqn-shared", "dqn-sie-distill", "dqn-se-max"])
def test_same_seed_same_weights(method):
    cfg = tiny(method=method, distill_every=8, distill_steps=2, eval_maps=0)
    a, b = _weights(train(cfg)), _weights(train(cfg))
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = _weights(train(cfg.replace(seed=1)))
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_sie_shares_and_dqn_does_not():
    sie = train(tiny(method="dqn-sie-distill", distill_every=8, distill_steps=2, eval_maps=0))
    plain = train(tiny(method="dqn", eval_maps=0))
    assert sie.summary()["shares"] > 0 and plain.summary()["shares"] == 0
    assert sie.summary()["last_share"]["observations"] > 0


@pytest.mark.parametrize("method", ["dqn-shared", "dqn-sie-distill", "dqn-se-max", "last-move",
                                    "assigned", "walled", "sparse", "bf16",
                                    "dqn-se-max-late"])  # fmt: skip
def test_resume_is_exact(tmp_path, method):
    """A run stopped and resumed is the run made whole (dqn-se-max-late: its target switches at
    eps_frames, after the stop)."""
    extra = {"last-move": {"task": {"last_move": True}}, "sparse": {"first_layer": "sparse"},
             "bf16": {"precision": "bfloat16"},
             "assigned": {"task": {"target_path": True, "path_to": "assigned"}},
             "walled": {"task": {"target_path": True, "path_to": "assigned",
                                 "path_walls": "finished", "agent_blocking": True}}}.get(method, {})  # fmt: skip
    shared = ("last-move", "assigned", "walled", "sparse", "bf16")
    method = "dqn-shared" if method in shared else method
    cfg = tiny(method=method, distill_every=8, distill_steps=2, eval_maps=2, learning_starts=64,
               **extra)  # fmt: skip
    whole = train(cfg, out=tmp_path / "whole")
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    with pytest.raises(ConfigError, match="lr"):
        train(cfg.replace(lr=1e-3), out=part, resume=True)
    with pytest.raises(ConfigError, match="^frames: 128 is below the 192 frames"):
        train(cfg.replace(frames=128), out=part, resume=True)
    resumed = train(cfg, out=part, resume=True)
    a, b = _weights(whole), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (part / "episodes.csv").read_text()
    assert whole.summary()["heldout"]["team_steps"] == resumed.summary()["heldout"]["team_steps"]


def test_a_branch_continues_its_parent_exactly_and_leaves_it_as_it_is(tmp_path):
    cfg = tiny(eval_maps=2, learning_starts=64)
    whole = train(cfg, out=tmp_path / "whole")
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    before = {p.name: p.read_bytes() for p in part.iterdir() if p.name != ".lock"}
    # a branch may stop short and be resumed in its own folder, like any run
    train(cfg, out=tmp_path / "branch", branch_from=part, stop_after=4 * BATCH)
    branched = train(cfg, out=tmp_path / "branch", resume=True)
    a, b = _weights(whole), _weights(branched)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (
        tmp_path / "branch" / "episodes.csv"
    ).read_text()
    assert {p.name: p.read_bytes() for p in part.iterdir() if p.name != ".lock"} == before
    info = json.loads((tmp_path / "branch" / "run.json").read_text())
    parent = json.loads((part / "run.json").read_text())
    assert info["status"] == "finished" and info["run_id"] != parent["run_id"]
    assert info["branched_from"] == {"run_id": parent["run_id"], "folder": str(part),
                                     "frames_done": 3 * BATCH}  # fmt: skip


def test_a_branch_is_refused_where_a_resume_would_be(tmp_path):
    cfg = tiny(eval_maps=0, learning_starts=64)
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    with pytest.raises(ConfigError, match="^branch_from: these fields differ.*lr"):
        train(cfg.replace(lr=1e-3), out=tmp_path / "b1", branch_from=part)
    with pytest.raises(ConfigError, match="^frames: 128 is below the 192 frames"):
        train(cfg.replace(frames=128), out=tmp_path / "b2", branch_from=part)
    with pytest.raises(ConfigError, match="^branch_from: .*own folder"):
        train(cfg, out=part, branch_from=part)
    with pytest.raises(ConfigError, match="^branch_from: resume and branch_from"):
        train(cfg, out=tmp_path / "b3", branch_from=part, resume=True)
    with pytest.raises(FileNotFoundError, match="branch_from: no run folder"):
        train(cfg, out=tmp_path / "b4", branch_from=tmp_path / "nowhere")
    for bad in ("", " ", 3):
        with pytest.raises(ConfigError, match="^branch_from: expected the path of a run folder"):
            train(cfg, out=tmp_path / "b5", branch_from=bad)
    from swarmq_torch.runs.folder import RunFolder

    with RunFolder(part), pytest.raises(ConfigError, match="^branch_from: .* is in use"):
        train(cfg, out=tmp_path / "b6", branch_from=part)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="^out: .* is not empty"):
        train(cfg, out=tmp_path / "full", branch_from=part)
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine"
    assert not any(
        (tmp_path / d / "checkpoint.pt").exists() for d in ("b1", "b2", "b3", "b4", "b5", "b6")
    )


def test_run_folder_is_never_overwritten(tmp_path):
    cfg = tiny(frames=256, eval_maps=1, learning_starts=128)
    train(cfg, out=tmp_path)
    assert {"config.json", "maps.json", "episodes.csv", "summary.json", "checkpoint.pt"} <= {
        p.name for p in tmp_path.iterdir()
    }
    with pytest.raises(ConfigError, match="not empty"):
        train(cfg, out=tmp_path)
    maps = json.loads((tmp_path / "maps.json").read_text())
    assert min(maps["heldout_seeds"]) >= 2**31 > max(maps["train_seeds"])


def _forge(path, edit):
    """Edit a checkpoint's payload and give it a matching content hash (a deliberate forgery)."""
    from swarmq_torch.runs.checkpoint import digest

    ck = torch.load(path, weights_only=True)
    edit(ck)
    ck["digest"] = digest({k: v for k, v in ck.items() if k != "digest"})
    torch.save(ck, path)


def test_a_tampered_checkpoint_is_refused(tmp_path):
    cfg = tiny(frames=256, eval_maps=0, learning_starts=128)
    train(cfg, out=tmp_path)

    def far(ck):
        ep = ck["payload"]["env"]["episode"]
        ep["pos"] = ep["pos"] + 10_000

    _forge(tmp_path / "checkpoint.pt", far)
    with pytest.raises(ValueError, match="pos"):
        train(cfg.replace(frames=512), out=tmp_path, resume=True)


def test_a_tampered_replay_buffer_is_refused(tmp_path):
    cfg = tiny(frames=256, eval_maps=0, learning_starts=128)
    train(cfg, out=tmp_path)

    def bad_action(ck):
        ck["payload"]["replay"]["fields"]["action"][0, 0] = 7

    _forge(tmp_path / "checkpoint.pt", bad_action)
    with pytest.raises(ValueError, match="action"):
        train(cfg.replace(frames=512), out=tmp_path, resume=True)


def test_tiny_map_is_learned():
    """8 x 8, 2 agents, held-out maps: greedy success >= 0.9 (about 20 s on 2 cores)."""
    cfg = tiny({"view_radius": 3, "max_steps": 50}, frames=50_000, num_envs=16, eps_frames=25_000,
               learning_starts=500, batch_size=32, updates_per_batch=4, hidden=128,
               eval_max_steps=50, eval_maps=50, threads=2)  # fmt: skip
    h = train(cfg).summary()["heldout"]
    assert h["success_rate"]["mean"] >= 0.9, h


# --------------------------------------------------------------------------- bad input
def _cases():
    for prefix, cls in (("config", DQNConfig), ("task.maps", MapDistribution)):
        for name, chk in field_checks(cls).items():
            for i, bad in enumerate(chk.bad_values()):
                yield pytest.param(prefix, name, bad, id=f"{prefix}.{name}-{i}")


@pytest.mark.parametrize("prefix,name,bad", list(_cases()))
def test_every_new_option_refuses_bad_values_naming_it(prefix, name, bad):
    if prefix == "config":
        build, where = (lambda v: DQNConfig.from_dict({name: v})), name
    else:
        build = lambda v: DQNConfig.from_dict({"task": {"maps": {name: v}}})  # noqa: E731
        where = f"task.maps.{name}"
    with pytest.raises(ConfigError) as e:
        build(bad)
    assert e.value.field == where and str(e.value).startswith(f"{where}: ")


@pytest.mark.parametrize(
    "d,field",
    [
        ({"eps0": 0.1, "eps_min": 0.5}, "eps_min"),
        ({"task": {"maps": {"density_min": 0.3, "density_max": 0.1}}}, "task.maps.density_min"),
        ({"task": {"rewards": {"target": "x"}}}, "task.rewards.target"),
        ({"task": {"rewards": {"nope": 1}}}, "task.rewards.nope"),
        ({"task": {"maps": {"nope": 1}}}, "task.maps.nope"),
        ({"task": {"maps": None}}, "task.maps"),
        ({"nope": 1}, "nope"),
        ({"method": "dqn-se", "loop": "torchrl"}, "loop"),
        ({"method": "dqn-sie-target", "loop": "torchrl"}, "loop"),
    ],
)
def test_inconsistent_options_name_the_field(d, field):
    with pytest.raises(ConfigError) as e:
        DQNConfig.from_dict(d)
    assert e.value.field == field


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_a_device_is_refused_naming_device(tmp_path):
    with pytest.raises(ValueError, match="device"):
        train(tiny(device="cuda"), out=tmp_path / "run")
    assert not (tmp_path / "run" / "config.json").exists()


def test_prioritized_replay_is_refused_where_torchrl_lacks_it():
    from swarmq_torch.learn.deep.config import _check_prioritized

    try:
        _check_prioritized()
    except ConfigError as e:
        assert e.field == "prioritized"
        with pytest.raises(ConfigError, match="prioritized"):
            tiny(prioritized=True)
    else:  # TorchRL's segment trees are there: prioritised replay runs
        train(tiny(prioritized=True, eval_maps=0))


# --------------------------------------------------------------------------- the fused fast path
@pytest.mark.parametrize("method", ["dqn", "dqn-shared", "dqn-sie-distill"])
def test_the_fused_loop_is_the_torchrl_loop(method):
    """The fast path (tensors, compact replay, the network as plain operations) trains the same
    weights as the plain TorchRL loop, bit for bit, and books the same episodes."""
    kw = dict(method=method, frames=1024, learning_starts=128, distill_every=8, distill_steps=2,
              eval_maps=2)  # fmt: skip
    a = train(tiny(loop="torchrl", **kw))
    b = train(tiny(loop="fused", **kw))
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes
    ha, hb = ({k: v for k, v in r.summary()["heldout"].items() if k != "seconds"} for r in (a, b))
    assert ha == hb


@pytest.mark.parametrize("path_to,prior,where,walls", [("nearest", 0.0, "acting", "none"),
                                                       ("assigned", 0.0, "acting", "none"),
                                                       ("assigned", 0.5, "acting", "none"),
                                                       ("assigned", 0.5, "values", "none"),
                                                       ("assigned", 0.3, "acting", "finished"),
                                                       ("assigned", 1.0, "acting", "planner")])  # fmt: skip
def test_with_the_target_path_the_fused_loop_is_the_torchrl_loop(path_to, prior, where, walls):
    """The compact replay rebuilds the target path (to the nearest or the assigned target, round
    the finished agents with ``path_walls``, under blocking), the last move and the shaping from
    the stored state, as the env built them; the path prior enters the fused loop's values as it
    enters DQNLoss's."""
    task = {"target_path": True, "last_move": True, "path_to": path_to, "path_walls": walls,
            "agent_blocking": walls != "none"}  # fmt: skip
    kw = dict(frames=1024, learning_starts=128, eval_maps=2, action_mask=True, path_prior=prior,
              path_prior_in=where, task=task)  # fmt: skip
    a, b = train(tiny(loop="torchrl", **kw)), train(tiny(loop="fused", **kw))
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes


@pytest.mark.parametrize("method", ["dqn-shared", "dqn-sie-distill"])
def test_with_the_action_mask_the_fused_loop_is_the_torchrl_loop_and_acts_legally(method):
    """Masked acting (greedy and exploring) and the masked TD target: the same run both ways; no
    action into a wall is ever taken, where without the mask some are."""
    kw = dict(method=method, frames=1024, learning_starts=128, distill_every=8, distill_steps=2,
              eval_maps=2, action_mask=True)  # fmt: skip
    task = {"maps": dict(density_min=0.2, density_max=0.3, n_train=32)}
    a = train(tiny(task, loop="torchrl", **kw))
    b = train(tiny(task, loop="fused", **kw))
    wa, wb = _weights(a), _weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes

    def into_walls(run) -> int:  # by agents still moving (one on its target is frozen)
        d = run.replay.items(torch.arange(len(run.replay)))
        legal = run.env.legal_actions(d["map"].long(), d["pos"])
        return int((~legal.gather(-1, d["action"][..., None])[..., 0] & ~d["terminated"]).sum())

    assert into_walls(b.run) == 0
    plain = DeepRun(tiny(task, loop="fused", method=method))
    plain.store(next(iter(plain.batches())))
    assert into_walls(plain) > 0  # unmasked, random moves hit the walls


def test_the_compact_replay_rebuilds_the_stored_observations():
    """A compact replay holds states; the observations it rebuilds are the ones the env made."""
    from swarmq_torch.learn.deep.replay import CompactReplay

    plain = DeepRun(tiny(loop="torchrl"))
    data = next(iter(plain.batches()))
    plain.close()
    flat = data.reshape(-1)
    n = flat.shape[0]
    compact = CompactReplay(1000, 16, plain.env, len(plain.worlds), "cpu")
    compact.extend({
        "map": flat["map_index"][:, 0], "pos": flat["agents", "cell"], "taken": flat["taken"],
        "step": flat["step_index"][:, 0], "terminated": flat["agents", "terminated"][..., 0],
        "action": flat["agents", "action"], "reward": flat["next", "agents", "reward"][..., 0],
        "next_pos": flat["next", "agents", "cell"], "next_taken": flat["next", "taken"],
        "next_step": flat["next", "step_index"][:, 0],
        "next_terminated": flat["next", "agents", "terminated"][..., 0],
        "next_done": flat["next", "agents", "done"][..., 0],
    })  # fmt: skip
    got = compact.items(torch.arange(n))
    assert torch.equal(got["observation"], flat["agents", "observation"])
    assert torch.equal(got["next_observation"], flat["next", "agents", "observation"])
    assert compact.bytes_per_transition() * 8 < flat[0].select(*REPLAY_KEYS).bytes()  # <= 1/8


def test_a_compact_replay_checkpoint_is_checked_and_the_ring_keeps_the_newest():
    from swarmq_torch.learn.deep.replay import CompactReplay

    run = DeepRun(tiny(buffer_size=50))
    for _ in range(2):  # 128 transitions into a ring of 50
        run.store(next(run.batches()))
    assert len(run.replay) == 50 and run.replay.write_count == 128
    d = run.replay.state_dict()
    other = CompactReplay(50, 16, run.env, len(run.worlds), "cpu")
    other.load_state_dict(d)
    assert all(torch.equal(a, b) for a, b in zip(other.fields.values(), run.replay.fields.values()))
    for name, bad in (("pos", 10**6), ("map", -1), ("action", 9), ("step", 10**4)):
        broken = {**d, "fields": {**d["fields"], name: d["fields"][name].clone().fill_(bad)}}
        with pytest.raises(ValueError, match=f"replay {name}: holds values outside"):
            other.load_state_dict(broken)


def test_epsilon_annealing_in_one_loop_is_egreedys():
    import copy

    from torchrl.data import Categorical
    from torchrl.modules import EGreedyModule

    from swarmq_torch.learn.deep.fused import anneal

    for e0, e1, n in ((1.0, 0.05, 400_000), (0.7, 0.1, 1000)):
        a = EGreedyModule(Categorical(4), e0, e1, n)
        b = copy.deepcopy(a)
        for _ in range(20):
            a.step(256)
            anneal(b, 256)
            assert torch.equal(a.eps, b.eps)


# multi-async under -m slow (the suite's time budget; both collectors share the code tested here)
@pytest.mark.parametrize(
    "collector", ["multi-sync", pytest.param("multi-async", marks=pytest.mark.slow)]
)
def test_multi_process_collection_trains(collector):
    """TorchRL's multi-process collectors (2 workers, each with its own worlds and seed) feed the
    same loop; the workers act with the weights of the last update."""
    res = train(tiny(loop="torchrl", collector=collector, collector_workers=2, frames=512,
                     learning_starts=128, eval_maps=0))  # fmt: skip
    s = res.summary()
    assert s["frames"] >= 512 and s["updates"] > 0 and s["train_episodes"] > 0
    with pytest.raises(ConfigError, match="^collector: .*torchrl loop"):
        tiny(collector=collector, loop="fused")  # the fused loop collects in this process


@pytest.mark.slow  # starts a local Ray cluster (about 30 s)
def test_collection_on_a_local_ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        res = train(tiny(loop="torchrl", collector="ray", collector_workers=2, frames=384,
                         learning_starts=128, eval_maps=0))  # fmt: skip
        assert res.summary()["frames"] >= 256 and res.summary()["updates"] > 0
    finally:
        ray.shutdown()


def test_a_deep_run_logs_tensorboard_events_as_tabular_runs_do(tmp_path):
    pytest.importorskip("tensorboard")
    train(tiny(frames=1024), out=tmp_path, logger="tensorboard")
    acc = tensorboard_scalars(tmp_path)
    tags = set(acc.Tags()["scalars"])
    assert {
        f"train/{m}" for m in ("team_steps", "success", "on_targets", "epsilon", "loss")
    } <= tags
    assert len(acc.Scalars("train/team_steps")) >= 1


def test_swarmq_renders_a_deep_run(tmp_path):
    """``swarmq render --run`` on a deep run: its greedy episode on a held-out map."""
    from swarmq_torch.runs.render import render_run

    cfg = tiny(frames=256, eval_maps=1, learning_starts=128)
    train(cfg, out=tmp_path / "run")
    png = render_run(tmp_path / "run", tmp_path / "ep.png", trial=1)
    gif = render_run(tmp_path / "run", tmp_path / "ep.gif", trial=0, max_frames=5)
    assert png.stat().st_size > 0 and gif.stat().st_size > 0
    with pytest.raises(ConfigError, match="^trial: "):
        render_run(tmp_path / "run", tmp_path / "x.png", trial=-1)


def test_a_dqn_sie_run_written_before_the_rename_reads_as_dqn_sie_distill(tmp_path):
    """Before 2026-12-21 dqn-sie was the distillation rule, and configs had no method_names: such
    a run folder reads back (evaluates, resumes) as dqn-sie-distill, never as today's dqn-sie."""
    from swarmq_torch.runs.checkpoint import read_checkpoint
    from swarmq_torch.runs.evaluation import evaluate_run

    cfg = tiny(method="dqn-sie-distill", distill_every=8, distill_steps=2, eval_maps=2,
               frames=512, learning_starts=128)  # fmt: skip
    whole = train(cfg.replace(frames=1024), out=tmp_path / "whole")
    run = tmp_path / "old"
    train(cfg, out=run)

    def old(d: dict) -> dict:
        d = {k: v for k, v in d.items() if k != "method_names"}
        return {**d, "method": "dqn-sie"}

    def edit(ck):
        ck["config"], ck["method"] = old(ck["config"]), "dqn-sie"

    _forge(run / "checkpoint.pt", edit)
    (run / "config.json").write_text(json.dumps(old(json.loads((run / "config.json").read_text()))))
    assert read_checkpoint(run / "checkpoint.pt").config.method == "dqn-sie-distill"
    assert evaluate_run(run, "heldout", 2)["method"] == "dqn-sie-distill"
    with pytest.raises(ConfigError, match="method"):
        train(cfg.replace(method="dqn-sie", frames=1024), out=run, resume=True)
    resumed = train(cfg.replace(frames=1024), out=run, resume=True)
    a, b = _weights(whole), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_path_agreement_sorts_the_agents_left_off_a_target_by_what_blocks_them(tmp_path):
    """``path_agreement.py --stuck``: a pair each moving onto the other's cell is ``head_on``, a move
    onto a finished agent ``finished``, onto another moving agent ``queued``, onto a free cell
    ``free``; finished agents are not listed, nor are maps that were solved."""
    _, agree = load_script("path_agreement")
    H = 5

    def c(x, y):
        return x * H + y

    cells = torch.tensor([c(1, 1), c(2, 1), c(3, 3), c(3, 4), c(0, 0), c(4, 0)])
    moves = torch.tensor([3, 2, 0, 1, 0, 2])  # +x, -x, +y, -y, +y, -x (ACTION_DELTAS)
    term = torch.tensor([False, False, False, True, False, False])
    got = agree._stuck({0: (cells, moves, term), 1: (cells, moves, term)}, H, [1])
    assert (got["head_on"], got["finished"], got["queued"], got["free"]) == (2, 1, 0, 2)
    assert [(a["map"], a["agent"], a["into"]) for a in got["agents"]] == [
        (1, 0, "head_on"), (1, 1, "head_on"), (1, 2, "finished"), (1, 4, "free"),
        (1, 5, "free")]  # fmt: skip
    cells[5] = c(3, 1)  # its -x now runs into agent 1 at (2, 1), whose own move is elsewhere
    got = agree._stuck({1: (cells, moves, term)}, H, [1])
    assert (got["head_on"], got["queued"]) == (2, 1)
    # On a run that fails (hardly trained, with blocking), every agent the evaluation leaves off a
    # target is listed once.
    from swarmq_torch.runs.evaluation import evaluate_run

    task = {"target_path": True, "path_to": "assigned", "agent_blocking": True}
    train(tiny(frames=256, learning_starts=128, eval_maps=0, task=task), out=tmp_path / "run")
    got = agree.agreement(str(tmp_path / "run"), "heldout", 6, stuck=True)["stuck"]
    rows = evaluate_run(tmp_path / "run", "heldout", 6)["per_map"]
    off = sum(round(2 * (1 - r["agent_success_rate"])) for r in rows if r["success_rate"] < 1)
    kinds = got["head_on"] + got["finished"] + got["queued"] + got["free"]
    assert off > 0 and kinds == len(got["agents"]) == off


def test_path_agreement_and_seed_table_scripts(tmp_path):
    """``scripts/path_agreement.py``: with a prior that outweighs the values every greedy move is
    one the target path marks; ``scripts/seed_table.py``: one row per family over the seeds' suites."""
    _, agree = load_script("path_agreement")
    cfg = tiny(path_prior=100.0, eval_maps=0, task={"target_path": True, "path_to": "assigned"})
    train(cfg, out=tmp_path / "run")
    got = agree.agreement(str(tmp_path / "run"), "heldout", 3, show_loop=True)
    assert got["moving"] > 0 and got["on_path"] == 1.0
    _, seeds = load_script("seed_table")
    for s, succ in enumerate((1.0, 0.5)):
        d = tmp_path / f"suite-s{s}"
        d.mkdir()
        rows = [
            {"success_rate": 1.0, "team_steps": 12, "lower_bound": 10},
            {"success_rate": float(succ == 1.0), "team_steps": 40, "lower_bound": 10},
        ]
        rep = {"maps": "maze", "agent_blocking": False, "success_rate": {"mean": (1 + succ) / 2},
               "per_map": rows}  # fmt: skip
        (d / "dqn-shared-maze.json").write_text(json.dumps(rep))
    table = seeds.table([tmp_path / "suite-s0", tmp_path / "suite-s1"], blocking=False)
    assert table.splitlines()[-1] == "| maze | 1.00, 0.75 | 0.875 ± 0.177 | 2.60, 1.20 |"
    # One seed over two folders; a family reported twice in one seed is refused.
    (tmp_path / "more").mkdir()
    rep["maps"] = "rooms"
    (tmp_path / "more" / "dqn-shared-rooms.json").write_text(json.dumps(rep))
    joined = seeds.family_reports(f"{tmp_path / 'suite-s1'}+{tmp_path / 'more'}", blocking=False)
    assert sorted(joined) == ["maze", "rooms"]
    with pytest.raises(SystemExit, match="maze is reported twice"):
        seeds.family_reports(f"{tmp_path / 'suite-s1'}+{tmp_path / 'suite-s1'}", blocking=False)
    s0, s1 = str(tmp_path / "suite-s0"), str(tmp_path / "suite-s1")
    rules = seeds.rule_table({"dqn": [s1, s1], "dqn-shared": [s0, s1], "dqn-sie": [s0, s0]}, False)
    head, _, maze = rules.splitlines()
    assert (
        head.count("p, ") == 3 and "`dqn-sie` vs `dqn`" in head and "`dqn` vs `dqn-shared`" in head
    )
    assert maze == (
        "| maze | 0.750 ± 0.000 (2) | 0.875 ± 0.177 (2) | 1.000 ± 0.000 (2) | < 0.001 "
        "| 0.500 | 0.500 |"
    )
    assert (
        seeds.welch_p([1.0, 1.0], [1.0, 1.0]) == "equal" and seeds.welch_p([1.0], [0.5, 1]) == "-"
    )
    custom = seeds.rule_table({"dqn-shared": [s0, s1], "dqn-sie": [s0, s0], "se": [s1, s1]}, False,
                              against=("dqn-shared", "dqn-sie")).splitlines()[0]  # fmt: skip
    assert custom.count("p, ") == 3 and "`se` vs `dqn-sie`" in custom
    assert "`dqn-shared` vs `dqn-sie`" in custom and "`dqn-sie` vs `dqn-shared`" not in custom
    by_ratio = seeds.rule_table({"dqn": [s0, s1], "dqn-sie": [s1, s1]}, False, metric="ratio")
    assert by_ratio.splitlines()[-1] == "| maze | 1.900 ± 0.990 (2) | 1.200 ± 0.000 (2) | 0.500 |"
    # Over two families, a last row: each seed's mean over the families every seed has.
    more = tmp_path / "more"
    two = seeds.rule_table({"dqn": [f"{s1}+{more}"] * 2, "dqn-shared": [f"{s0}+{more}", f"{s1}+{more}"]},
                           False)  # fmt: skip
    assert (
        two.splitlines()[-1]
        == "| mean of 2 families | 0.750 ± 0.000 (2) | 0.812 ± 0.088 (2) | 0.500 |"
    )
    assert "mean of" not in rules
    only = seeds.rule_table({"dqn": [f"{s1}+{more}"] * 2}, False, families=("rooms",))
    assert only.splitlines()[2:] == ["| rooms | 0.750 ± 0.000 (2) |"]  # one family, no mean row
    # With blocking, --metric solvable scores the maps the rules leave solvable only.
    blk = {"maps": "random-20", "agent_blocking": True, "success_rate": {"mean": 0.25, "n": 4},
           "success_rate_solvable": {"mean": 0.5, "n": 2}, "per_map": rows}  # fmt: skip
    (tmp_path / "suite-s0" / "dqn-random-20-blocking.json").write_text(json.dumps(blk))
    (tmp_path / "more" / "dqn-random-20-blocking.json").write_text(
        json.dumps({**blk, "success_rate_solvable": None})
    )
    solv = seeds.rule_table({"dqn": [s0, s0, str(more)]}, True, metric="solvable")
    assert solv.splitlines()[-1] == "| random-20 | 0.500 ± 0.000 (2) |"
    plain = seeds.rule_table({"dqn": [s0, s0, str(more)]}, True)
    assert plain.splitlines()[-1] == "| random-20 | 0.250 ± 0.000 (3) |"


def test_the_seed_table_reads_each_map_over_seeds(tmp_path):
    """``seed_table.py --per-map``: per map, how many of a rule's seeds solved it, and their mean
    team steps / bound with its range."""
    _, seeds = load_script("seed_table")
    for s, steps in enumerate((11, 13)):
        d = tmp_path / f"s{s}"
        d.mkdir()
        rows = [{"map": 0, "success_rate": 1.0, "team_steps": steps, "lower_bound": 10},
                {"map": 1, "success_rate": float(s == 0), "team_steps": 20, "lower_bound": 10}]  # fmt: skip
        rep = {"maps": "files", "agent_blocking": True, "per_map": rows}
        (d / "r.json").write_text(json.dumps(rep))
    got = seeds.per_map_table({"a": [str(tmp_path / "s0"), str(tmp_path / "s1")],
                               "b": [str(tmp_path / "s1")]}, True).splitlines()  # fmt: skip
    assert got[2] == "| files | 0 | 2/2, 1.20 x (1.10-1.30) | 1/1, 1.30 x |"
    assert got[3] == "| files | 1 | 1/2, 2.00 x | 0/1 |"


def test_the_seed_table_tests_ratios_at_full_precision(tmp_path, monkeypatch, capsys):
    """``seed_table.py --metric ratio`` takes each seed's mean ratio unrounded (a 1 % difference
    is what the path rules test); ``--ratio-decimals 2`` reads the tables made before it again."""
    _, seeds = load_script("seed_table")
    d = tmp_path / "s0"
    d.mkdir()
    rows = [{"success_rate": 1.0, "team_steps": 1004, "lower_bound": 1000}]
    (d / "r.json").write_text(json.dumps({"maps": "maze", "agent_blocking": True, "per_map": rows}))
    rules = {"a": [str(d), str(d)]}
    got = seeds.rule_table(rules, True, "ratio", against=("a",)).splitlines()[-1]
    assert got == "| maze | 1.004 ± 0.000 (2) |"
    old = seeds.rule_table(rules, True, "ratio", against=("a",), ratio_decimals=2)
    assert old.splitlines()[-1] == "| maze | 1.000 ± 0.000 (2) |"
    for metric in ("solvable", "ratio --per-map"):  # where it would round nothing: refused
        monkeypatch.setattr("sys.argv", ["seed_table.py", "--rule", f"a={d}", "--metric",
                                         *metric.split(), "--ratio-decimals", "2"])  # fmt: skip
        with pytest.raises(SystemExit) as e:
            seeds.main()
        assert e.value.code == 2 and "--ratio-decimals: a reading of" in capsys.readouterr().err


def _doc_recipe(out: str, seed: int, method: str = "dqn-shared", var: str = "$s") -> dict:
    """The config of docs/dqn.md's ``train --method METHOD ... --seed VAR ... --out runs/OUT-sVAR``
    command, with ``VAR`` (``$s``, or ``S``) = ``seed``."""
    import re
    import shlex
    from pathlib import Path

    from swarmq_torch.cli import build_config, make_parser

    doc = (Path(__file__).parents[1] / "docs" / "dqn.md").read_text()
    v, m = re.escape(var), re.escape(method)
    line = re.search(rf"`(python3 -m swarmq_torch train --method {m} [^`]*--seed {v} [^`]*"
                     rf"--out runs/{re.escape(out)}-s{v})`", doc).group(1)  # fmt: skip
    line = line.replace(f"--seed {var}", f"--seed {seed}").replace(f"-s{var}", f"-s{seed}")
    return build_config(make_parser().parse_args(shlex.split(line)[3:])).to_dict()


def _preset_config(preset: str, seed: int, *extra: str, method: str = "dqn-shared"):
    """The config of ``train --method METHOD --seed SEED --preset PRESET --threads 1 EXTRA``."""
    from swarmq_torch.cli import build_config, make_parser

    argv = ["train", "--method", method, "--seed", str(seed), "--preset", preset,
            "--threads", "1", *extra, "--out", "x"]  # fmt: skip
    return build_config(make_parser().parse_args(argv))


def test_the_suite_preset_is_the_recipe_docs_dqn_md_measured():
    """``--preset suite`` builds the config of the long ``--set`` command the 5-seed table of
    docs/dqn.md was trained with, field for field (threads aside: a machine setting)."""
    preset = _preset_config("suite", 3).to_dict()
    assert preset == _doc_recipe("haq1-maze", 3)
    assert preset != DQNConfig(seed=3, threads=1).to_dict()
    assert _preset_config("suite", 3, "--set", "path_prior=0.3").path_prior == 0.3


def test_the_blocking_preset_is_the_walled_recipe_docs_dqn_md_measured():
    """``--preset suite-blocking`` is the long command of the walled-path study in docs/dqn.md
    (``runs/walls1-blk-maze-s$s``), field for field but the run's own held-out check (the study
    evaluated its folders separately, ``eval_maps=0``)."""
    recipe = _doc_recipe("walls1-blk-maze", 2)
    assert _preset_config("suite-blocking", 2, "--set", "eval_maps=0").to_dict() == recipe
    assert recipe["task"]["path_walls"] == "finished" and recipe["task"]["agent_blocking"]


def test_the_mixture_preset_is_the_recipe_docs_dqn_md_measured():
    """``--preset suite-blocking-mix`` is the command of the mixture study in docs/dqn.md
    (``runs/wmixp-s$s``: ``suite-blocking`` and two ``--set``), field for field, and ``suite-blocking``
    is left as it was measured."""
    recipe = _doc_recipe("wmixp", 1)
    assert _preset_config("suite-blocking-mix", 1).to_dict() == recipe
    assert recipe["task"]["path_walls"] == "planner"
    assert recipe["task"]["maps"]["families"] == "maze,random-10,random-20"
    assert _preset_config("suite-blocking", 1).task.path_walls == "finished"


def test_the_both_counts_preset_is_the_command_docs_dqn_md_measured():
    """``--preset suite-blocking-both`` is the training command of "A smaller share of the second
    pool" (``runs/bquart-sie-sS``: ``suite-blocking-mix`` with a quarter-share second pool and
    bfloat16), field for field, and ``suite-blocking-mix`` is left as it was measured."""
    recipe = _doc_recipe("bquart-sie", 4, method="dqn-sie", var="S")
    both = _preset_config("suite-blocking-both", 4, "--set", "eval_maps=0", method="dqn-sie")
    assert both.to_dict() == recipe
    assert recipe["mix"]["agents"] == 64 and recipe["precision"] == "bfloat16"
    assert (recipe["mix"]["num_envs"], recipe["mix"]["batch_size"]) == (2, 4)
    assert _preset_config("suite-blocking-mix", 4).mix.agents == 0


def test_the_curves_script_bins_success_and_averages_over_seeds(tmp_path):
    """``scripts/curves.py``: per rule, the success of the episodes ending in each frame bin, mean
    and std over seeds, over the bins every seed reached; and its figure."""
    _, curves = load_script("curves")
    rows = {"a": [(10, 0), (15, 1), (30, 1)], "b": [(12, 0), (25, 0)]}
    for name, eps in rows.items():
        (tmp_path / name).mkdir()
        lines = ["episode,frames,world,team_steps,success,on_targets"]
        lines += [f"{i},{f},0,5,{s},1" for i, (f, s) in enumerate(eps)]
        (tmp_path / name / "episodes.csv").write_text("\n".join(lines) + "\n")
    got = curves.rule_curves({"r": [str(tmp_path / "a"), str(tmp_path / "b")]}, width=20)
    assert list(got["r"]) == [20, 40]
    assert got["r"][20] == pytest.approx((0.25, 0.3535534, 2, 0.0, 0.5))
    assert got["r"][40] == (0.5, pytest.approx(0.7071068), 2, 0.0, 1.0)
    assert curves.table(got).splitlines()[2] == "| 20 | 0.25 ± 0.35 |"
    assert curves.table(got, ranges=True).splitlines()[3] == "| 40 | 0.500 (0.000-1.000) |"
    (tmp_path / "b" / "episodes.csv").rename(tmp_path / "b" / "mix_episodes.csv")
    as_file = {"r": [str(tmp_path / "a"), str(tmp_path / "b" / "mix_episodes.csv")]}
    assert curves.rule_curves(as_file, width=20) == got  # a second pool's table, named as a file
    (tmp_path / "b" / "mix_episodes.csv").rename(tmp_path / "b" / "episodes.csv")
    curves.draw(got, tmp_path / "c.png", "t")
    assert (tmp_path / "c.png").stat().st_size > 0
    for name, (succ, secs) in {"a": (0.5, 100.0), "b": (1.0, 300.0)}.items():
        summary = {"heldout": {"success_rate": {"mean": succ}, "team_steps": {"mean": secs / 4}},
                   "wall_seconds_this_session": secs, "learn_seconds": secs / 2}  # fmt: skip
        (tmp_path / name / "summary.json").write_text(json.dumps(summary))
    rows = curves.summary_table({"x": [str(tmp_path / "a"), str(tmp_path / "b")],
                                 "y": [str(tmp_path / "b"), str(tmp_path / "a")]}).splitlines()  # fmt: skip
    assert rows[2] == "| held-out success | `x` | 0.500, 1.000 | 0.750 | - |"
    assert rows[3] == "| held-out success | `y` | 1.000, 0.500 | 0.750 | 1.000 |"
    assert rows[6] == "| training s | `x` | 100, 300 | 200.000 | - |"


def test_the_curves_script_paces_a_run_over_every_bin_of_its_frames(tmp_path):
    """``curves.py --pace``: the mean success over every bin of the run's frames, a bin in which no
    episode ended counting 0, and the first bin at the threshold (a run that never gets there
    counts its last bin)."""
    _, curves = load_script("curves")
    rows = {"a": [(10, 0), (15, 1), (50, 1)], "b": [(25, 0), (45, 1), (48, 0)]}
    for name, eps in rows.items():
        (tmp_path / name).mkdir()
        lines = ["episode,frames,world,team_steps,success,on_targets"]
        lines += [f"{i},{f},0,5,{s},1" for i, (f, s) in enumerate(eps)]
        (tmp_path / name / "episodes.csv").write_text("\n".join(lines) + "\n")
        (tmp_path / name / "config.json").write_text(json.dumps({"frames": 55}))
    # a: bins 20, 40, 60 -> 0.5, (none) 0, 1.0; b: 0, 0, 0.5 (45 and 48 end in the bin at 60)
    assert curves.pace(tmp_path / "a", 20, 0.5) == (pytest.approx(0.5), 20)
    assert curves.pace(tmp_path / "b", 20, 0.6) == (pytest.approx(1 / 6), None)
    rows = curves.pace_table({"x": [str(tmp_path / "a")] * 2, "y": [str(tmp_path / "b")] * 2},
                             20, 0.6).splitlines()  # fmt: skip
    assert rows[2] == "| `x` | 0.500, 0.500 | 0.500 | - | 60, 60 | 60 | - |"
    assert rows[3].startswith("| `y` | 0.167, 0.167 | 0.167 |")


def test_cycled_networks_give_agent_k_the_values_of_network_k_mod_K():
    """``cycle_networks``: a 5-agent stack from 2 trained networks, agent ``k`` acting as network
    ``k mod 2`` on the same observation; to its own K it is the identity; a stack of another K
    is refused."""
    from swarmq_torch.learn.deep.networks import cycle_networks

    torch.manual_seed(0)
    F, K0, K = 7, 2, 5
    small = value_network(F, K0, False, 16, 2)
    big = value_network(F, K, False, 16, 2)
    w = small.state_dict()
    big.load_state_dict(cycle_networks(w, K0, K))
    x = torch.randn(3, K0, F)
    q_small = small(TensorDict({"agents": {"observation": x}}, [3]))["agents", "action_value"]
    xb = x[:, torch.arange(K) % K0]  # agent k sees what agent k mod 2 saw
    q_big = big(TensorDict({"agents": {"observation": xb}}, [3]))["agents", "action_value"]
    assert torch.equal(q_big, q_small[:, torch.arange(K) % K0])
    same = cycle_networks(w, K0, K0)
    assert all(torch.equal(same[k], w[k]) for k in w)
    with pytest.raises(ValueError, match="not a stack of 3"):
        cycle_networks(w, 3, K)


def test_a_per_agent_run_acts_on_another_agent_count_only_when_asked(tmp_path):
    """``swarmq evaluate``: a ``dqn`` run of 2 agents on 3-agent maps is refused naming ``maps``
    (the message names the option); with ``agent_networks="cycle"`` it runs them, and on its own
    agent count ``cycle`` changes nothing."""
    from swarmq_torch.runs.evaluation import evaluate_run

    run = tmp_path / "run"
    train(tiny(method="dqn", frames=512, eval_maps=0), out=run)
    three = tmp_path / "three"
    three.mkdir()
    (three / "m.txt").write_text("A......T\nA......T\nA......T\n")
    with pytest.raises(ConfigError, match="--agent-networks cycle") as e:
        evaluate_run(run, str(three))
    assert e.value.field == "maps"
    rep = evaluate_run(run, str(three), agent_networks="cycle")
    assert rep["agent_networks"] == "cycle" and len(rep["per_map"]) == 1
    own, cyc = (evaluate_run(run, "heldout", 3, agent_networks=a) for a in ("own", "cycle"))
    assert own["per_map"] == cyc["per_map"] and own["agent_networks"] == "own"
    with pytest.raises(ConfigError) as e:
        evaluate_run(run, "heldout", 3, agent_networks="mod")
    assert e.value.field == "agent_networks"


@pytest.mark.parametrize("pool", ["mean", "max"])
def test_pooled_networks_give_every_agent_the_pool_of_all_networks_values(pool):
    """``PooledNetworks``: 5 agents acting on 2 trained networks get, each on its own
    observation, the mean or the element-wise max of both networks' values there (computed here
    network by network); with two equal networks the pool is that network."""
    from swarmq_torch.learn.deep.networks import PooledNetworks, cycle_networks

    torch.manual_seed(0)
    F, K0, K = 7, 2, 5
    small = value_network(F, K0, False, 16, 2)
    pooled = PooledNetworks(small, K0, pool)
    x = torch.randn(3, K, F)
    per_net = torch.stack([small.module(x[:, k, None].expand(3, K0, F)) for k in range(K)], 1)
    want = per_net.mean(2) if pool == "mean" else per_net.amax(2)  # [3, K, K0, A] -> [3, K, A]
    assert torch.allclose(pooled(x), want, atol=1e-6)
    same = value_network(F, K0, False, 16, 2)
    same.load_state_dict(cycle_networks(cycle_networks(small.state_dict(), K0, 1), 1, K0))
    one = value_network(F, 1, False, 16, 2)
    one.load_state_dict(cycle_networks(small.state_dict(), K0, 1))
    q_one = one.module(x.reshape(15, 1, F)).reshape(3, K, -1)
    assert torch.allclose(PooledNetworks(same, K0, pool)(x), q_one, atol=1e-6)


def test_a_run_acts_with_pooled_networks_on_any_agent_count_and_a_shared_run_is_refused(tmp_path):
    """``swarmq evaluate --agent-networks mean|max``: a ``dqn`` run of 2 agents acts on 3-agent
    maps, reports the pool it used, and each agent's values there are the pool's (not its own
    network's; the max at least the mean); a
    ``dqn-shared`` run (one network) is refused naming ``agent_networks``, writing nothing."""
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, eval_task
    from swarmq_torch.runs.evaluation import evaluate_run
    from swarmq_torch.runs.folder import RunFolder

    run, shared = tmp_path / "run", tmp_path / "shared"
    train(tiny(method="dqn", frames=512, eval_maps=0), out=run)
    train(tiny(method="dqn-shared", frames=512, eval_maps=0), out=shared)
    three = tmp_path / "three"
    three.mkdir()
    (three / "m.txt").write_text("A......T\nA......T\nA......T\n")
    for pool in ("mean", "max"):
        rep = evaluate_run(run, str(three), agent_networks=pool)
        assert rep["agent_networks"] == pool and len(rep["per_map"]) == 1
        with pytest.raises(ConfigError, match="one network for all") as e:
            evaluate_run(shared, "heldout", 2, agent_networks=pool)
        assert e.value.field == "agent_networks"
    ck = RunFolder(run).checkpoint()
    loaded = LoadedPolicy.from_payload(ck.config, ck.payload, None, "run")
    world = ck.config.task.map_set("heldout", 1)[0]
    obs = torch.rand(4, 2, eval_task(ck.config).observation_size(world))
    values = {a: loaded.policy(world, agent_networks=a)(
                  TensorDict({"agents": TensorDict({"observation": obs}, [4, 2])}, [4])
              )["agents", "action_value"] for a in ("own", "mean", "max")}  # fmt: skip
    assert not torch.equal(values["mean"], values["own"])  # each agent sees the other network
    assert torch.all(values["max"] >= values["mean"])
    assert not torch.equal(values["max"], values["mean"])


def test_the_loop_escape_grows_the_path_prior_with_the_revisits():
    """``PathPrior(escape=G)``: an agent back on a cell it left ``n`` times has the prior at ``beta *
    (1 + G * n)``, so it takes the path's move where the values lean elsewhere; with ``n = 0`` it
    is the plain prior."""
    from swarmq_torch.learn.deep.networks import OBS_KEY, REVISITS_KEY, PathPrior

    q = torch.tensor([[[0.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 3.0]]])  # [1, K, A]: move 3 best
    obs = torch.zeros(1, 2, 6)
    obs[..., 2] = 1.0  # the target path (at 2..5) marks move 0
    n = torch.tensor([[[0], [3]]])
    esc = PathPrior(2.0, 2, 4, escape=0.5)
    out = esc(q, obs, n)
    assert out.argmax(-1).tolist() == [[3, 0]]
    torch.testing.assert_close(out[0, 1, 0], torch.tensor(2.0 * (1 + 0.5 * 3)))
    assert torch.equal(esc(q, obs, torch.zeros_like(n)), PathPrior(2.0, 2, 4)(q, obs))
    assert PathPrior(2.0, 2, 4).reads == [OBS_KEY] and esc.reads == [OBS_KEY, REVISITS_KEY]


def _looping_policy(cfg, world, escape: float):
    """A shared network whose values ignore the observation (right 1.0, left 0.5, up and down 0):
    with the action mask, an agent whose target is to its left loops between the two cells by the
    right wall."""
    import dataclasses

    from swarmq_torch.learn.deep.networks import greedy_policy

    task = dataclasses.replace(cfg.env_task(), max_steps=cfg.eval_max_steps)
    F = task.observation_size(world)
    net = value_network(F, world.n_agents, True, cfg.hidden, cfg.depth, "cpu", 4)
    weights = {k: torch.zeros_like(v) for k, v in net.state_dict().items()}
    last_bias = [k for k in weights if k.endswith("bias")][-1]
    weights[last_bias][..., 2:] = torch.tensor([0.5, 1.0])
    return greedy_policy(weights, cfg, F, world.n_agents, 0.0, escape), task


def test_the_loop_escape_breaks_a_greedy_loop_and_changes_nothing_without_one(tmp_path):
    """On a corridor ``T.....A`` the values send the agent right, the wall sends it back: without
    the escape it loops to the step limit; with it (``task.revisit_window``) the path prior grows
    at each return until it walks to the target. An agent that never revisits a cell (target to
    its right) acts the same with and without it."""
    import dataclasses

    from swarmq_torch.envs.rollout import greedy_episodes

    cfg = tiny(method="dqn-shared", path_prior=0.1, action_mask=True, eval_max_steps=300,
               task={"target_path": True})  # fmt: skip
    for name, row, looped in (("left", "T.....A", True), ("right", "A.....T", False)):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "m.txt").write_text(row + "\n#######\n")
        world = cfg.task.map_set(str(folder), None)[0]
        rows = {}
        for escape in (0.0, 1.0):
            policy, task = _looping_policy(cfg, world, escape)
            if escape:
                task = dataclasses.replace(task, revisit_window=16)
            rows[escape] = greedy_episodes(policy, [world], task)[0]
        if looped:
            assert rows[0.0]["success_rate"] == 0 and rows[0.0]["team_steps"] == 300
            assert rows[1.0]["success_rate"] == 1 and rows[1.0]["team_steps"] < 300
        else:
            assert rows[0.0] == rows[1.0] and rows[0.0]["success_rate"] == 1


def test_the_loop_escape_is_an_evaluation_option_of_runs_with_a_path_prior(tmp_path):
    """``swarmq evaluate --loop-escape``: 0 is the plain evaluation; ``G > 0`` is reported with its
    window; a run without a path prior, bad values and a tabular run are refused naming the
    field (a baseline on the command line: tests/test_families.py)."""
    from swarmq_torch.runs.evaluation import evaluate_run

    run, plain_run = tmp_path / "run", tmp_path / "plain"
    train(tiny(method="dqn-shared", frames=512, eval_maps=0, path_prior=1.0,
               task={"target_path": True}), out=run)  # fmt: skip
    base = evaluate_run(run, "heldout", 3)
    zero = evaluate_run(run, "heldout", 3, loop_escape=0.0)
    assert base["per_map"] == zero["per_map"] and zero["loop_window"] is None
    rep = evaluate_run(run, "heldout", 3, loop_escape=2.0, loop_window=8)
    assert rep["loop_escape"] == 2.0 and rep["loop_window"] == 8
    for field, kw in (("loop_escape", {"loop_escape": -1.0}),
                      ("loop_escape", {"loop_escape": float("nan")}),
                      ("loop_escape", {"loop_escape": True}),
                      ("loop_window", {"loop_escape": 1.0, "loop_window": 0}),
                      ("loop_window", {"loop_window": 8})):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            evaluate_run(run, "heldout", 3, **kw)
        assert e.value.field == field
    train(tiny(method="dqn-shared", frames=512, eval_maps=0), out=plain_run)
    with pytest.raises(ConfigError, match="path_prior=0") as e:
        evaluate_run(plain_run, "heldout", 3, loop_escape=1.0)
    assert e.value.field == "loop_escape"
    _refused_by_a_tabular_run(tmp_path, loop_escape=1.0)


def _refused_by_a_tabular_run(tmp_path, **option) -> None:
    """A tabular run's evaluation refuses the deep runs' ``option`` (one), naming it."""
    from conftest import tabular
    from swarmq_torch.runs.evaluation import evaluate_run

    tab = tmp_path / "tab"
    train(tabular(episodes=5, trials=1, world={"width": 8, "height": 8, "agents": 2}), out=tab)
    (field,) = option
    with pytest.raises(ConfigError) as e:
        evaluate_run(tab, **option)
    assert e.value.field == field


def test_a_run_trained_with_the_give_way_rule_acts_under_it_and_resumes_exactly(tmp_path,
                                                                               monkeypatch):  # fmt: skip
    """``task.give_way`` in training (a masked run under blocking): every move the loop makes is
    legal under the env's mask with the rule in it, the rule engages (an agent waits out its
    patience) and changes the run, a stopped run resumes to the same weights and episodes, and its
    own held-out evaluation acts without the rule (evaluation takes its acting rules from the
    request only)."""
    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.learn.deep.trainer import eval_task
    from swarmq_torch.runs.evaluation import evaluate_run

    seen = {"steps": 0, "illegal": 0, "waited": 0}
    advance = FormationEnv.advance

    def checked(env, action):
        if env.give_way:
            legal = env.action_mask()
            seen["steps"] += 1
            seen["illegal"] += int((~legal.gather(-1, action[..., None])).sum())
            seen["waited"] += int((env.held_waits >= env.give_way).sum())
        return advance(env, action)

    monkeypatch.setattr(FormationEnv, "advance", checked)
    task = {"agent_blocking": True, "give_way": 1, "world": {"width": 8, "height": 8, "agents": 4}}
    cfg = tiny(method="dqn-shared", action_mask=True, task=task, eval_maps=2, learning_starts=64)
    whole = train(cfg, out=tmp_path / "whole")
    assert seen["steps"] > 0 and seen["illegal"] == 0 and seen["waited"] > 0
    plain = train(cfg.replace({"task.give_way": 0}))
    a, c = _weights(whole), _weights(plain)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    resumed = train(cfg, out=part, resume=True)
    b = _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (part / "episodes.csv").read_text()
    assert eval_task(cfg).give_way == 0
    rep = evaluate_run(tmp_path / "whole", "heldout", 2)
    assert rep["give_way"] is None
    assert whole.summary()["heldout"]["team_steps"] == rep["team_steps"]


def test_a_run_trained_with_the_loop_escape_grows_its_prior_on_revisits_and_resumes_exactly(
    tmp_path, monkeypatch
):
    """``loop_escape`` in training: the loop acts on the prior grown by the env's revisit counts,
    the rule engages (some agent acts on a revisit) and changes the run, a stopped run resumes to the
    same weights and episodes, its own held-out check acts without it, and a config without what it
    needs is refused naming the field."""
    from swarmq_torch.learn.deep.networks import PathPrior
    from swarmq_torch.learn.deep.trainer import eval_task
    from swarmq_torch.runs.evaluation import evaluate_run

    seen = {"calls": 0, "revisited": 0}
    forward = PathPrior.forward

    def counted(prior, q, obs, revisits=None):
        if prior.escape:
            seen["calls"] += 1
            seen["revisited"] += int((revisits > 0).sum())
        return forward(prior, q, obs, revisits)

    monkeypatch.setattr(PathPrior, "forward", counted)
    task = {"target_path": True, "revisit_window": 8}
    cfg = tiny(method="dqn-shared", action_mask=True, path_prior=0.01, loop_escape=100.0, task=task,
               eval_maps=2, learning_starts=64)  # fmt: skip
    whole = train(cfg, out=tmp_path / "whole")
    assert seen["calls"] > 0 and seen["revisited"] > 0
    a, c = _weights(whole), _weights(train(cfg.replace({"loop_escape": 0.0})))
    assert any(not torch.equal(a[k], c[k]) for k in a)
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    b = _weights(train(cfg, out=part, resume=True))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (part / "episodes.csv").read_text()
    assert eval_task(cfg).revisit_window == 0
    calls = seen["calls"]
    rep = evaluate_run(tmp_path / "whole", "heldout", 2)
    assert seen["calls"] == calls and rep["loop_escape"] == 0 and rep["loop_window"] is None
    assert whole.summary()["heldout"]["team_steps"] == rep["team_steps"]
    for bad, field in (({"path_prior": 0.0}, "loop_escape"),
                       ({"path_prior_in": "values"}, "loop_escape"),
                       ({"loop": "torchrl"}, "loop_escape"),
                       ({"task.revisit_window": 0}, "loop_escape"),
                       ({"loop_escape": -1.0}, "loop_escape")):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            cfg.replace(bad)
        assert field in str(e.value)


def test_the_give_way_rule_is_an_evaluation_option_of_masked_runs_under_blocking(tmp_path):
    """``swarmq evaluate --give-way P``: 0 is the plain evaluation; ``P > 0`` is reported; bad
    values, maps without blocking, a run that acts without the action mask (unless
    ``--action-mask`` is given), training with it without the mask or in the torchrl loop, and a
    tabular run are refused naming the field (a baseline on the command line:
    tests/test_families.py)."""
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.runs.evaluation import evaluate_run

    run, plain_run = tmp_path / "run", tmp_path / "plain"
    train(tiny(method="dqn-shared", frames=512, eval_maps=0, action_mask=True,
               task={"agent_blocking": True}), out=run)  # fmt: skip
    base = evaluate_run(run, "heldout", 3)
    zero = evaluate_run(run, "heldout", 3, give_way=0)
    assert base["per_map"] == zero["per_map"] and zero["give_way"] is None
    assert evaluate_run(run, "heldout", 3, give_way=3)["give_way"] == 3
    for bad in (-1, 1.5, True, 1001):
        with pytest.raises(ConfigError) as e:
            evaluate_run(run, "heldout", 3, give_way=bad)
        assert e.value.field == "give_way"
    train(tiny(method="dqn-shared", frames=512, eval_maps=0), out=plain_run)
    with pytest.raises(ConfigError, match="agent blocking") as e:
        evaluate_run(plain_run, "heldout", 3, give_way=3, action_mask=True)
    assert e.value.field == "give_way"
    with pytest.raises(ConfigError, match="--action-mask") as e:
        evaluate_run(plain_run, "heldout", 3, agent_blocking=True, give_way=3)
    assert e.value.field == "give_way"
    rep = evaluate_run(plain_run, "heldout", 3, agent_blocking=True, give_way=3, action_mask=True)
    assert rep["give_way"] == 3 and rep["action_mask"] is True
    for refused in ({}, {"action_mask": True, "loop": "torchrl"}):  # no mask; TorchRL's loss
        with pytest.raises(ConfigError) as e:
            tiny(task={"agent_blocking": True, "give_way": 3}, **refused)
        assert e.value.field == "task.give_way"
    with pytest.raises(ConfigError) as e:
        TrainConfig.from_dict({"task": {"agent_blocking": True, "give_way": 3}})
    assert e.value.field == "task.give_way"
    _refused_by_a_tabular_run(tmp_path, give_way=3)


# --------------------------------------------------------------------------- cycled networks
#: 4 agents on 2 networks: agents 0 and 2 on network 0, agents 1 and 3 on network 1.
CYCLED = dict(networks=2, task={"world": dict(width=8, height=8, agents=4)})


@pytest.mark.parametrize("method", ["dqn", "dqn-sie-distill"])
def test_cycled_networks_train_the_same_in_the_fused_and_the_torchrl_loop(method):
    """``networks=N`` below ``K``: TorchRL's ``MultiAgentMLP`` of N networks on the agents grouped
    by N (``CycledMLP``) and the fused loop's plain products train the same weights, bit for bit,
    and book the same episodes; the checkpoint holds N networks."""
    kw = dict(method=method, frames=1024, learning_starts=128, distill_every=8, distill_steps=2,
              eval_maps=2, **CYCLED)  # fmt: skip
    a, b = train(tiny(loop="torchrl", **kw)), train(tiny(loop="fused", **kw))
    wa, wb = _weights(a), _weights(b)
    assert all(v.shape[0] == 2 for v in wa.values())
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.run.counters.episodes == b.run.counters.episodes
    assert b.run.state_dict()["value_agents"] == 2


def test_as_many_networks_as_agents_is_the_run_with_one_per_agent():
    """``networks=K`` builds and trains what ``networks=0`` does, bit for bit."""
    kw = dict(method="dqn-se-max", frames=768, learning_starts=128, eval_maps=0,
              task={"world": dict(width=8, height=8, agents=4)})  # fmt: skip
    a, b = _weights(train(tiny(**kw))), _weights(train(tiny(networks=4, **kw)))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("method,every", [("dqn", False), ("dqn-se", True)])
def test_a_cycled_network_learns_from_its_own_agents_or_with_shared_experience_from_all(
    method, every
):
    """Agent ``k``'s values are network ``k mod N``'s on its own observation; its TD loss reaches
    that network alone (``dqn``), or every network (shared experience); the max of ``dqn-sie``'s
    target is over the N networks."""
    from swarmq_torch.learn.deep import fused

    run = DeepRun(tiny(method=method, frames=512, learning_starts=64, **CYCLED))
    for data in run.batches():
        run.store(data)
        break
    batch = run.replay.sample()
    obs = batch["observation"]  # [M, 4, F]
    q = fused._forward(run, run.online, obs)
    for k in range(4):
        own = [(w[k % 2 : k % 2 + 1], b[k % 2 : k % 2 + 1]) for w, b in run.online]
        alone = fused.mlp_forward(own, False, obs[:, k : k + 1])[:, 0]
        torch.testing.assert_close(q[:, k], alone, rtol=1e-5, atol=1e-6)
    for k in range(4):
        run.opt.zero_grad()
        fused.td_loss(run, batch)[:, k].sum().backward()
        w = run.online[0][0].grad  # [N, U, F]
        touched = [bool(w[m].abs().sum() > 0) for m in range(2)]
        assert touched == ([True, True] if every else [m == k % 2 for m in range(2)])
    sie = DeepRun(tiny(method="dqn-sie", frames=512, learning_starts=64, **CYCLED))
    q = fused._values(sie, sie.target_layers, batch["next_observation"], True)
    assert q.shape[2] == 2 and fused.agent_max(q, dim=2).shape[2] == 1


@pytest.mark.parametrize("kw,says", [(dict(method="dqn-shared", networks=2), "one network"),
                                     (dict(method="dqn", networks=3), "divisor of 4")])  # fmt: skip
def test_networks_that_cannot_cycle_are_refused_naming_the_field(kw, says):
    with pytest.raises(ConfigError, match=says) as e:
        tiny(task={"world": dict(width=8, height=8, agents=4)}, **kw)
    assert e.value.field == "networks"


def test_a_run_trained_on_cycled_networks_acts_cycled_on_any_agent_count(tmp_path):
    """``swarmq evaluate`` of a run trained with ``networks=2`` on 4 agents: on 3-agent maps it
    cycles without being asked (what ``--agent-networks cycle`` gives), on 2-agent maps it acts
    with the 2 networks as they are."""
    from swarmq_torch.runs.evaluation import evaluate_run

    run = tmp_path / "run"
    train(tiny(method="dqn-se", frames=512, eval_maps=0, **CYCLED), out=run)
    three = tmp_path / "three"
    three.mkdir()
    (three / "m.txt").write_text("A......T\nA......T\nA......T\n")
    plain, cyc = (evaluate_run(run, str(three), agent_networks=a) for a in ("own", "cycle"))
    assert plain["per_map"] == cyc["per_map"] and len(plain["per_map"]) == 1
    two = tmp_path / "two"
    two.mkdir()
    (two / "m.txt").write_text("A......T\nA......T\n")
    assert len(evaluate_run(run, str(two))["per_map"]) == 1


# --------------------------------------------------------------------------- warm starts
def test_a_run_started_from_another_run_takes_its_networks_and_resumes_exactly(tmp_path):
    """``init_from``: a 4-agent run on 2 cycled networks starts from a 2-agent run's 2 trained
    networks, online and target alike; ``run.json`` names the source, a resume keeps the name and
    ends where the whole run ends, and the run is not the one from a fresh network."""
    from swarmq_torch.learn import registry
    from swarmq_torch.learn.deep.networks import mlp_layers
    from swarmq_torch.learn.deep.trainer import DeepTrainer
    from swarmq_torch.runs.lifecycle import initialise

    src = tmp_path / "src"
    first = train(tiny(method="dqn-sie", frames=512, eval_maps=0), out=src)
    cfg = tiny(method="dqn-sie", frames=768, eval_maps=0, learning_starts=64, init_from=str(src),
               **CYCLED)  # fmt: skip
    t = DeepTrainer(cfg)
    info = initialise(t, cfg.init_from, registry.family_of(cfg))
    want = _weights(first)
    assert all(torch.equal(t.run.value.state_dict()[k], want[k]) for k in want)
    target = mlp_layers(t.run.loss.target_value_network_params)
    assert all(torch.equal(a, b) for pair, tpair in zip(t.run.online, target)
               for a, b in zip(pair, tpair))  # fmt: skip
    src_id = json.loads((src / "run.json").read_text())["run_id"]
    assert info["run_id"] == src_id and info["method"] == "dqn-sie"
    whole = train(cfg, out=tmp_path / "whole")
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    resumed = train(cfg, out=part, resume=True)
    assert json.loads((part / "run.json").read_text())["initialised_from"]["run_id"] == src_id
    a, b = _weights(whole), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = _weights(train(cfg.replace(init_from=None)))
    assert not all(torch.equal(a[k], fresh[k]) for k in a)


@pytest.mark.parametrize("case,says", [("missing", "no run folder"),
                                       ("shared", "one shared network"),
                                       ("networks", "2 per-agent networks"),
                                       ("hidden", "does not fit"),
                                       ("own", "own folder")])  # fmt: skip
def test_a_warm_start_that_does_not_fit_is_refused_naming_the_field(tmp_path, case, says):
    """``init_from`` names a run folder with a checkpoint of this run's networks; a missing
    folder, a shared network for per-agent ones, another number of networks, another width, or
    the run's own folder is refused before anything is written."""
    src = tmp_path / "src"
    train(tiny(method="dqn-shared" if case == "shared" else "dqn", frames=256, eval_maps=0,
               learning_starts=64), out=src)  # fmt: skip
    kw = {"missing": dict(init_from=str(tmp_path / "none")), "hidden": dict(hidden=16)}.get(
        case, {}
    )
    if case == "networks":
        kw = dict(networks=4, task={"world": dict(width=8, height=8, agents=4)})
    cfg = tiny(method="dqn", frames=256, eval_maps=0, learning_starts=64,
               **{"init_from": str(src), **kw})  # fmt: skip
    out = src if case == "own" else tmp_path / "dst"
    with pytest.raises(ConfigError, match=says) as e:
        train(cfg, out=out, force=case == "own")
    assert e.value.field == "init_from"
    left = [p.name for p in (tmp_path / "dst").glob("*") if p.name != ".lock"] if out != src else []
    assert left == [] and (src / "checkpoint.pt").is_file() and (src / "run.json").is_file()


def test_cycled_networks_pickle_for_collector_workers():
    """A value network of N networks cycled over K agents pickles and acts the same after."""
    import pickle

    from swarmq_torch.learn.deep.networks import value_network

    v = value_network(10, 4, False, 8, 2, networks=2)
    td = TensorDict({("agents", "observation"): torch.rand(3, 4, 10)}, batch_size=[3])
    w = pickle.loads(pickle.dumps(v))
    assert type(w.module).__name__ == "CycledMLP" and w.module.n_agents == 2
    assert torch.equal(
        v(td.clone())["agents", "action_value"], w(td.clone())["agents", "action_value"]
    )


@pytest.mark.parametrize("method", ["dqn-shared", "dqn-se"])
def test_value_scale_reads_the_networks_values_as_the_policy_computes_them(tmp_path, method):
    """``scripts/value_scale.py``: the mean value and the action spread of a run's network (one
    shared, or 2 networks cycled over 16 agents) on a family's first observations, as the run's
    TorchRL policy values them."""
    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, eval_task
    from swarmq_torch.runs.folder import RunFolder
    from swarmq_torch.sim.families import family_maps

    _, scale = load_script("value_scale")
    kw = {} if method == "dqn-shared" else CYCLED
    train(
        tiny(method=method, frames=256, learning_starts=128, eval_maps=0, **kw), out=tmp_path / "r"
    )
    got = scale.value_scale(str(tmp_path / "r"), "paper-layout:validation", 2)
    with RunFolder(tmp_path / "r", "run") as f:
        ck = f.checkpoint()
    worlds = family_maps("paper-layout:validation", 2)
    task = eval_task(ck.config, True)
    env = FormationEnv.from_config(task, batch_size=2, worlds=worlds, resample_maps=False)
    td = env.reset()
    pol = LoadedPolicy.from_payload(ck.config, ck.payload, None, "test").policy(
        worlds[0], task=task
    )
    q = pol(td)["agents", "action_value"]
    assert got["value_mean"] == round(float(q.mean()), 3)
    assert got["spread_max"] == round(float((q.amax(-1) - q.amin(-1)).max()), 3)


# --------------------------------------------------------------------------- a second pool
#: 2 agents in the task, a second pool of 4 (the 2 networks cycled over them), both 8 x 8.
MIXED = dict(method="dqn-sie", frames=768, learning_starts=64, eval_maps=0, mix={"agents": 4})


@pytest.mark.parametrize("recipe", [False, True])
def test_a_second_pool_trains_the_same_networks_on_both_agent_counts_and_resumes_exactly(
    tmp_path, recipe
):
    """``mix``: the run steps worlds of 4 agents beside its worlds of 2, books their episodes
    apart, writes their maps into ``maps.json``, is not the run without them, and stopped and
    resumed is the run made whole; also with the recipe's mask, blocking and walled path prior
    (the second pool's TD target takes its own env's legal moves)."""
    walled = {"target_path": True, "path_to": "assigned", "path_walls": "finished",
              "agent_blocking": True}  # fmt: skip
    kw = dict(action_mask=True, path_prior=1.0, task=walled) if recipe else {}
    cfg = tiny(**MIXED, **kw)
    whole = train(cfg, out=tmp_path / "whole")
    run = whole.run
    assert run.mix.K == 4 and run.K == 2 and run.mix.cfg.num_envs == 4  # 8 worlds x 2 / 4
    assert len(run.mix.replay) == 768 // 8 * 4 and run.counters.mix_episodes
    assert max(e[0] for e in run.counters.mix_episodes) <= 768 // 2
    s = whole.summary()["mix"]
    assert s["agents"] == 4 and s["frames"] == 384 and s["train_episodes"] > 0
    maps = json.loads((tmp_path / "whole" / "maps.json").read_text())
    assert maps["mix"]["world"]["agents"] == 4 and len(maps["mix"]["train_seeds"]) == 32
    alone = _weights(train(cfg.replace({"mix.agents": 0})))
    a = _weights(whole)
    assert not all(torch.equal(a[k], alone[k]) for k in a)
    part = tmp_path / "part"
    train(cfg, out=part, stop_after=3 * BATCH)
    resumed = train(cfg, out=part, resume=True)
    b = _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    for name in ("episodes.csv", "mix_episodes.csv"):
        assert (tmp_path / "whole" / name).read_text() == (part / name).read_text()
    train(cfg.replace({"mix.agents": 0}), out=part, force=True)  # the earlier run's file goes
    assert not (part / "mix_episodes.csv").exists()


def test_a_gradient_step_with_a_second_pool_averages_over_both_batches_active_agents():
    """One update's loss is the TD losses of the task's batch ``[N, 2]`` and of the second pool's
    ``[N / 2, 4]`` summed over their active agents, over the count of both."""
    from swarmq_torch.learn.deep import fused

    run = DeepRun(tiny(**MIXED))
    for data in run.batches():
        run.store(data)
        run.collect_mix()
        break
    torch.manual_seed(3)
    one, two = run.sample()
    assert one["observation"].shape[:2] == (16, 2) and two["observation"].shape[:2] == (8, 4)
    with torch.no_grad():
        td1, td2 = fused.td_loss(run, one), fused.td_loss(run.mix, two)
        a1, a2 = ~one["terminated"], ~two["terminated"]
        want = ((td1 * a1).sum() + (td2 * a2).sum()) / (a1.sum() + a2.sum())
    assert run.learn(one, two) == pytest.approx(float(want), rel=1e-6)


def test_a_run_with_a_second_pool_acts_cycled_on_its_agent_count(tmp_path):
    """``swarmq evaluate`` of a run trained with a second pool of 4 agents on 2 networks acts on
    maps of 4 agents without ``--agent-networks``."""
    from swarmq_torch.runs.evaluation import evaluate_run

    train(tiny(**{**MIXED, "frames": 256}), out=tmp_path / "run")
    four = tmp_path / "four"
    four.mkdir()
    (four / "m.txt").write_text("A......T\nA......T\nA......T\nA......T\n")
    got = evaluate_run(tmp_path / "run", str(four))
    cycled = evaluate_run(tmp_path / "run", str(four), agent_networks="cycle")
    assert got["per_map"] == cycled["per_map"] and len(got["per_map"]) == 1


@pytest.mark.parametrize("kw,field,says", [
    (dict(loop="torchrl", method="dqn"), "mix", "fused loop"),
    (dict(method="dqn-sie-distill"), "mix", "distils"),
    (dict(mix={"agents": 3}), "mix.agents", "cycle evenly"),
    (dict(mix={"agents": 32}), "mix.num_envs", "whole number"),
    (dict(mix={"agents": 4, "buffer_size": 2}), "mix.buffer_size", "cannot fill"),
    (dict(mix={"agents": 4, "families": "no-such"}), "mix.families", "no map family"),
])  # fmt: skip
def test_a_second_pool_that_cannot_run_is_refused_naming_the_field(kw, field, says):
    with pytest.raises(ConfigError, match=says) as e:
        tiny(**{**MIXED, **kw})
    assert e.value.field == field


def test_a_checkpoint_written_before_the_second_pool_reads_its_counters():
    """Counters saved without ``mix_episodes`` (before 2026-12-25's second pool) read back."""
    from swarmq_torch.learn.deep.run import Counters

    d = json.loads(Counters(frames=64).to_json())
    del d["mix_episodes"]
    assert Counters.from_json(json.dumps(d)).frames == 64
    with pytest.raises(ValueError, match="counters"):
        Counters.from_json(json.dumps({**d, "other": 1}))
