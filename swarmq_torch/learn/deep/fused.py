"""The fused fast path of the deep loop: the same run as the plain TorchRL loop, bit for bit, without
TensorDicts on the hot path.

* **Collection** steps the env on tensors (``FormationEnv.advance``), acts with the value network and
  the epsilon-greedy rule of TorchRL's ``EGreedyModule`` (the same draws from torch's generator: a
  ``rand`` of ``[B, K]`` against epsilon, then a ``randint`` of ``[B, K]`` actions, or with
  ``action_mask`` a ``multinomial`` over the legal ones), and resets the worlds that are done, as the
  ``Collector``'s ``step_and_maybe_reset`` does.
* **Replay** is :class:`~swarmq_torch.learn.deep.replay.CompactReplay` (states, observations rebuilt
  when sampled).
* **Learning** computes ``DQNLoss``'s double-DQN target and smooth-L1 (or L2) loss on plain tensors:
  the online network picks the next action, the target network (TorchRL's target parameters, updated by
  TorchRL's ``SoftUpdate``/``HardUpdate``) values it, ``r + gamma * (1 - terminated') * Q'``.
* **The networks** run as plain tensor operations on their own parameters
  (:func:`~swarmq_torch.learn.deep.networks.mlp_forward`), with no parameter swapping; the path
  prior (``path_prior``) is added in acting, and in the loss's values with ``path_prior_in="values"``.

``test_dqn.py::test_the_fused_loop_is_the_torchrl_loop`` trains both and compares the weights.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from swarmq_torch.learn.deep.networks import by_network, mlp_forward
from swarmq_torch.learn.seam import agent_max


def burn_collector_draws(run) -> None:
    """Consume the draws TorchRL's ``Collector`` makes when it is built (one call of the policy on
    the first observation), so the fused run's generator is where the plain run's is."""
    B, K = run.cfg.num_envs, run.K
    torch.rand((B, K), device=run.device)
    _random_actions(run, B, K, _legal(run))


def _legal(run) -> torch.Tensor | None:
    """``[B, K, A]`` the env's action mask where the run acts masked (``action_mask``), else None."""
    return run.env.action_mask() if run.cfg.action_mask else None


def _random_actions(run, B: int, K: int, legal: torch.Tensor | None) -> torch.Tensor:
    """``[B, K]`` EGreedyModule's random actions: uniform over every action, or over the ``legal``
    ones (its spec's draw, ``torch.multinomial`` on the mask)."""
    A = run.env.n_actions
    if legal is None:
        return torch.randint(0, A, (B, K), device=run.device)
    return torch.multinomial(legal.reshape(B * K, A).float(), 1).reshape(B, K)


@torch.no_grad()
def collect(run) -> dict:
    """``steps_per_batch`` steps of every world: ``{field: [B, T, ...]}`` of the compact replay's
    fields and the episode ends (``done``, ``success``, ``on_targets``, ``next_step``)."""
    env, cfg, B, K = run.env, run.cfg, run.cfg.num_envs, run.K
    out: dict[str, list] = {}
    cur = _state(env)
    for _ in range(cfg.steps_per_batch):
        rec = dict(cur)
        rec.update(map=env.map_idx.clone(), terminated=env.flags()[2][..., 0].clone())
        q = _acting_values(run)
        legal = _legal(run)
        greedy = (q if legal is None else _masked(q, legal)).argmax(-1)
        explore = torch.rand((B, K), device=run.device) < run.egreedy.eps
        rand = _random_actions(run, B, K, legal)
        action = torch.where(explore, rand, greedy)
        _, reward, _ = env.advance(action)
        term_w, trunc_w, a_term, a_trunc = env.flags()
        done = (term_w | trunc_w)[:, 0]
        cur = _state(env)
        rec.update({f"next_{k}": v for k, v in cur.items()})
        rec.update(action=action, reward=reward,
                   next_terminated=a_term[..., 0].clone(), next_done=(a_term | a_trunc)[..., 0],
                   done=done, success=term_w[:, 0], on_targets=env.taken.sum(-1))  # fmt: skip
        if bool(done.any()):
            env.reset_worlds(done)
            cur = _state(env)
        # The observation is a function of the recorded state (env.observation's own path), so
        # the state (with the moving task's path bits, a BFS per agent) is computed once a step.
        run.obs = env.observe_state(env.map_idx, cur)["observation"]
        for k, v in rec.items():
            out.setdefault(k, []).append(v)
    return {k: torch.stack(v, 1) for k, v in out.items()}


def _acting_values(run) -> torch.Tensor:
    """``[B, K, A]`` the values the loop acts on: the network's, with the path prior (and its loop
    escape, ``DQNConfig.loop_escape``, on the env's revisit counts)."""
    q = _forward(run, run.online, run.obs)
    if run.escape_prior is not None:
        return run.escape_prior(q, run.obs, run.env.revisits()[..., None])
    return _with_prior(run.prior, q, run.obs)


def _masked(q: torch.Tensor, legal: torch.Tensor) -> torch.Tensor:
    """``q`` with its illegal actions at the dtype's lowest value (QValueModule's masking)."""
    return torch.where(legal, q, torch.finfo(q.dtype).min)


def _state(env) -> dict:
    """A copy of the env's :meth:`obs_state` (its tensors change in place as the env steps)."""
    return {k: v.clone() for k, v in env.obs_state().items()}


def anneal(egreedy, frames: int) -> None:
    """``EGreedyModule.step(frames)`` (epsilon down by ``(eps_init - eps_end) / annealing_num_steps``
    per frame, floored at ``eps_end``, in float32), as one loop over floats instead of ``frames``
    tensor operations: the same value, bit for bit."""
    eps, end = np.float32(egreedy.eps.item()), np.float32(egreedy.eps_end.item())
    if eps <= end:
        return
    d = (np.float32(egreedy.eps_init.item()) - end) / np.float32(egreedy.annealing_num_steps)
    for _ in range(frames):
        eps = max(end, np.float32(eps - d))
        if eps <= end:
            break
    egreedy.eps.data.copy_(torch.tensor(eps, dtype=torch.float32))


def td_loss(run, batch: dict) -> torch.Tensor:
    """``[N, K]`` per-agent TD losses of a sampled batch, as ``DQNLoss`` computes them; with the
    method's sharing in the loss (``DeepSpec.target``, ``DeepSpec.experience``), the max over the
    agents' target networks in the target (weighed against each network's own value by
    ``DQNConfig.max_weight``), and every network on every agent's transition (each agent's loss
    then the mean over the networks)."""
    cfg, spec = run.cfg, run.cfg.spec
    every = spec.experience == "all"
    q = _values(run, run.online, batch["observation"], every)  # [N, K, M, A]
    index = batch["action"][..., None, None].expand(*q.shape[:-1], 1)
    pred = q.gather(-1, index).squeeze(-1)  # [N, K, M]
    with torch.no_grad():
        nxt = batch["next_observation"]
        pooled = spec.pools(run.counters.frames, cfg.eps_frames)
        next_q = _values(run, run.target_layers, nxt, every or pooled)
        pick = _values(run, run.online, nxt, every or pooled) if cfg.double_dqn else next_q
        # The env's action_mask also pins an agent on its target to action 0; such an agent is
        # terminated, so its target never reads the next value, and the moves' legality is all
        # the target needs (the same target as TorchRL's loss on the stored masks, tested).
        legal = (run.env.legal_actions(batch["map"].long(), batch["next_pos"])
                 if cfg.action_mask else None)  # fmt: skip
        w = cfg.max_weight
        own = _next_value(next_q, pick, legal) if pooled and w < 1 else None  # [N, K, M]
        if pooled:  # Eq. 6 before the update: every network's best estimate, for every network
            next_q, pick = agent_max(next_q, dim=2), agent_max(pick, dim=2)
        next_value = _next_value(next_q, pick, legal)  # [N, K, M or 1]
        if own is not None:
            next_value = (1 - w) * own + w * next_value
        reward = batch["reward"][..., None]
        not_terminated = (~batch["next_terminated"][..., None]).int()
        target = reward + run.gamma * not_terminated * next_value
    target = target.expand_as(pred)
    if cfg.loss_function == "l2":
        td = F.mse_loss(pred, target, reduction="none")
    else:
        td = F.smooth_l1_loss(pred, target, reduction="none")
    return td.squeeze(-1) if td.shape[-1] == 1 else td.mean(-1)


def _next_value(next_q: torch.Tensor, pick: torch.Tensor, legal: torch.Tensor | None):
    """``[N, K, M]`` double DQN's next value: ``next_q [N, K, M, A]`` at the action ``pick``
    ranks first among the ``legal [N, K, A]`` ones (None: all)."""
    if legal is not None:
        pick = _masked(pick, legal[..., None, :])
    return next_q.gather(-1, pick.argmax(-1, keepdim=True)).squeeze(-1)


def _values(run, layers, obs: torch.Tensor, every: bool) -> torch.Tensor:
    """``obs [N, K, F]`` -> ``[N, K, M, A]``: each agent's own network on its observation
    (``M = 1``), or ``every`` network on every agent's observation (``M = K``, network ``m`` at
    ``[:, :, m]``)."""
    q = _forward(run, layers, obs, every)
    if not every:
        return _with_prior(run.value_prior, q, obs)[:, :, None, :]
    N, K = obs.shape[:2]
    return _with_prior(run.value_prior, q.reshape(N, K, run.n_networks, -1), obs[:, :, None, :])


def _forward(run, layers, obs: torch.Tensor, every: bool = False) -> torch.Tensor:
    """``mlp_forward`` of ``obs [*, K, F]``: ``[*, K, A]`` (``every``: ``[prod(*) * K, N, A]``),
    the run's ``N`` per-agent networks cycled over its ``K`` agents where ``N < K``
    (:func:`~swarmq_torch.learn.deep.networks.by_network`; the rows stay in agent order)."""
    if run.shared or run.n_networks == obs.shape[-2]:
        return mlp_forward(layers, run.shared, obs, run.sparse, every, run.hidden)
    q = mlp_forward(layers, False, by_network(obs, run.n_networks), run.sparse, every, run.hidden)
    return q if every else q.reshape(*obs.shape[:-1], -1)


def _with_prior(prior, q: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """The network's values ``q`` with the path prior ``prior`` (``DQNConfig.path_prior``; None:
    none) added."""
    return q if prior is None else prior(q, obs)
