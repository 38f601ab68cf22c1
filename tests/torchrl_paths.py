"""The code paths of TorchRL's ``sota-implementations/multiagent`` scripts and of its multi-agent PPO
tutorial, written out for the tests (nothing vendored): the same TorchRL calls in the same order, with
the sizes shrunk and the VMAS env line replaced by a ``FormationEnv``. Each function returns the
collected batches' losses so that a test can check they were computed.

Where a script itself cannot run on a discrete-action env (``mappo_ippo.py`` and the tutorial build a
``TanhNormal`` head on ``space.low``/``space.high``), the function takes the discrete head documented
in docs/world.md ("Ecosystems") and says so.
"""

from __future__ import annotations

import torch
from tensordict import unravel_key
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical, OneHotCategorical
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.data.replay_buffers.storages import LazyTensorStorage
from torchrl.envs import RewardSum, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, ProbabilisticActor, QValueModule, SafeSequential
from torchrl.modules.models.multiagent import MultiAgentMLP, QMixer, VDNMixer
from torchrl.objectives import (
    ClipPPOLoss,
    DiscreteSACLoss,
    DQNLoss,
    QMixerLoss,
    SoftUpdate,
    ValueEstimators,
)
from torchrl.objectives.value import GAE


class ExpandRootFlags(Transform):
    """What the scripts' ``utils.DoneTransform`` does: writes every root done entry, expanded to the
    reward's shape, next to the reward (``("next", "agents", "done")`` and so on)."""

    def __init__(self, reward_key, done_keys):
        super().__init__()
        self.reward_key, self.done_keys = unravel_key(reward_key), done_keys

    def forward(self, td):
        shape = td.get(("next", self.reward_key)).shape
        for key in self.done_keys:
            key = unravel_key(key)
            leaf = key if isinstance(key, str) else key[-1]
            td.set(
                ("next", *self.reward_key[:-1], leaf),
                td.get(("next", key)).unsqueeze(-1).expand(shape),
            )
        return td


def with_episode_reward(env):
    return TransformedEnv(
        env, RewardSum(in_keys=[env.reward_key], out_keys=[("agents", "episode_reward")])
    )


def _mlp(env, n_out, centralised=False, n_in=None):
    return MultiAgentMLP(
        n_agent_inputs=n_in or env.observation_spec["agents", "observation"].shape[-1],
        n_agent_outputs=n_out, n_agents=env.n_agents, centralised=centralised, share_params=True,
        depth=2, num_cells=32, activation_class=nn.Tanh,
    )  # fmt: skip


def _qnet(env):
    """iql.py's and qmix_vdn.py's Q-network: ``(qnet, qnet_explore)``."""
    n = env.full_action_spec["agents", "action"].space.n
    module = TensorDictModule(
        _mlp(env, n), in_keys=[("agents", "observation")], out_keys=[("agents", "action_value")]
    )
    value = QValueModule(
        action_value_key=("agents", "action_value"),
        out_keys=[env.action_key, ("agents", "action_value"), ("agents", "chosen_action_value")],
        spec=env.full_action_spec_unbatched, action_space=None,
    )  # fmt: skip
    qnet = SafeSequential(module, value)
    explore = EGreedyModule(eps_init=0.3, eps_end=0, annealing_num_steps=500, action_key=env.action_key,
                            spec=env.full_action_spec_unbatched)  # fmt: skip
    return qnet, TensorDictSequential(qnet, explore)


def _train(collector, buffer, loss_module, terms, updates=2, explore=None, prepare=None, soft=True):
    """The scripts' loop: extend, sample, backward, clip, step, soft update, anneal, sync weights."""
    optim = torch.optim.Adam(loss_module.parameters(), 1e-3)
    target = SoftUpdate(loss_module, eps=0.995) if soft else None
    losses = []
    for data in collector:
        if prepare is not None:
            prepare(data)
        buffer.extend(data.reshape(-1))
        for _ in range(updates):
            vals = loss_module(buffer.sample())
            loss = sum(vals[t] for t in terms)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 2.0)
            optim.step()
            optim.zero_grad()
            if target is not None:
                target.step()
            losses.append(float(loss.detach()))
        if explore is not None:
            explore.step(frames=data.numel())
        collector.update_policy_weights_()
    collector.shutdown()
    return losses


def _collector(env, policy, frames, batches, postproc=True):
    pp = ExpandRootFlags(env.reward_key, env.done_keys) if postproc else None
    return Collector(
        env, policy, frames_per_batch=frames, total_frames=frames * batches, postproc=pp
    )


def _buffer(frames, batch):
    return TensorDictReplayBuffer(storage=LazyTensorStorage(frames), sampler=SamplerWithoutReplacement(),
                                  batch_size=batch)  # fmt: skip


def iql(env, frames=120, batches=3):
    """iql.py: QValueModule + EGreedy, DoneTransform postproc, DQNLoss on the per-agent keys, TD0."""
    env = with_episode_reward(env)
    qnet, qnet_explore = _qnet(env)
    loss = DQNLoss(qnet, delay_value=True)
    loss.set_keys(action_value=("agents", "action_value"), action=env.action_key,
                  value=("agents", "chosen_action_value"), reward=env.reward_key,
                  done=("agents", "done"), terminated=("agents", "terminated"))  # fmt: skip
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    losses = _train(_collector(env, qnet_explore, frames, batches), _buffer(frames, 30), loss, ["loss"],
                    explore=qnet_explore[1])  # fmt: skip
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        env.rollout(max_steps=20, policy=qnet, break_when_any_done=False, auto_cast_to_device=True)
    return losses


def qmix_vdn(env, mixer_type, state_key=("agents", "observation"), frames=120, batches=3):
    """qmix_vdn.py: the same Q-network, a QMIX or VDN mixer, QMixerLoss, no postproc. The script's
    QMIX state is the stacked observations; ``state_key="state"`` uses the env's global state."""
    env = with_episode_reward(env)
    qnet, qnet_explore = _qnet(env)
    if mixer_type == "qmix":
        shape = env.observation_spec_unbatched[state_key].shape
        mixer = TensorDictModule(QMixer(state_shape=shape, mixing_embed_dim=8, n_agents=env.n_agents, device="cpu"),
                                 in_keys=[("agents", "chosen_action_value"), state_key],
                                 out_keys=["chosen_action_value"])  # fmt: skip
    else:
        mixer = TensorDictModule(VDNMixer(n_agents=env.n_agents, device="cpu"),
                                 in_keys=[("agents", "chosen_action_value")], out_keys=["chosen_action_value"])  # fmt: skip
    loss = QMixerLoss(qnet, mixer, delay_value=True)
    loss.set_keys(action_value=("agents", "action_value"), local_value=("agents", "chosen_action_value"),
                  global_value="chosen_action_value", action=env.action_key)  # fmt: skip
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)

    def team_reward(data):  # the script's own step: the shared reward is the agents' mean
        data.set(("next", "reward"), data.get(("next", env.reward_key)).mean(-2))
        del data["next", env.reward_key]
        data.set(
            ("next", "episode_reward"), data.get(("next", "agents", "episode_reward")).mean(-2)
        )
        del data["next", "agents", "episode_reward"]

    col = _collector(env, qnet_explore, frames, batches, postproc=False)
    return _train(
        col, _buffer(frames, 30), loss, ["loss"], explore=qnet_explore[1], prepare=team_reward
    )


def discrete_head(env, categorical: bool):
    """The discrete policy of sac.py (and of the docs' PPO form): logits from a MultiAgentMLP into a
    ``Categorical`` (categorical actions) or ``OneHotCategorical`` (``categorical_actions=False``)."""
    n = env.full_action_spec_unbatched["agents", "action"].space.n
    module = TensorDictModule(
        _mlp(env, n), in_keys=[("agents", "observation")], out_keys=[("agents", "logits")]
    )
    return ProbabilisticActor(module=module, spec=env.full_action_spec_unbatched["agents", "action"],
                              in_keys=[("agents", "logits")], out_keys=[env.action_key],
                              distribution_class=Categorical if categorical else OneHotCategorical,
                              return_log_prob=True)  # fmt: skip


def discrete_sac(env, categorical: bool, frames=120, batches=3):
    """sac.py with ``continuous_actions=False``: DiscreteSACLoss, centralised Q critic."""
    env = with_episode_reward(env)
    policy = discrete_head(env, categorical)
    n = env.full_action_spec_unbatched["agents", "action"].space.n
    critic = TensorDictModule(_mlp(env, n, centralised=True), in_keys=[("agents", "observation")],
                              out_keys=[("agents", "action_value")])  # fmt: skip
    loss = DiscreteSACLoss(actor_network=policy, qvalue_network=critic, delay_qvalue=True, num_actions=n,
                           action_space=env.full_action_spec_unbatched)  # fmt: skip
    loss.set_keys(action_value=("agents", "action_value"), action=env.action_key, reward=env.reward_key,
                  done=("agents", "done"), terminated=("agents", "terminated"))  # fmt: skip
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    return _train(_collector(env, policy, frames, batches), _buffer(frames, 30), loss,
                  ["loss_actor", "loss_alpha", "loss_qvalue"])  # fmt: skip


def _ppo(env, categorical, centralised):
    policy = discrete_head(env, categorical)
    critic = TensorDictModule(_mlp(env, 1, centralised=centralised), in_keys=[("agents", "observation")],
                              out_keys=[("agents", "state_value")])  # fmt: skip
    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-4,
                       normalize_advantage=False)  # fmt: skip
    loss.set_keys(reward=env.reward_key, action=env.action_key, value=("agents", "state_value"),
                  done=("agents", "done"), terminated=("agents", "terminated"))  # fmt: skip
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.9, lmbda=0.9)
    return policy, loss


def mappo_ippo(env, centralised: bool, categorical=True, frames=120, batches=3):
    """mappo_ippo.py with the discrete head: DoneTransform postproc, GAE on the batch, ClipPPOLoss."""
    env = with_episode_reward(env)
    policy, loss = _ppo(env, categorical, centralised)

    @torch.no_grad()
    def estimate(data):
        loss.value_estimator(data, params=loss.critic_network_params,
                             target_params=loss.target_critic_network_params)  # fmt: skip

    col = _collector(env, policy, frames, batches)
    terms = ["loss_objective", "loss_critic", "loss_entropy"]
    return _train(col, _buffer(frames, 30), loss, terms, prepare=estimate, soft=False)


def ppo_tutorial_loop(env, frames_per_batch=120, n_iters=3, num_epochs=2, minibatch_size=40):
    """The multi-agent PPO tutorial from its env line on, with the discrete head: its training loop
    as written (root done and terminated expanded into the data by hand, GAE, minibatch epochs,
    the mean episode reward of finished episodes). Returns that reward per iteration."""
    env = with_episode_reward(env)
    policy, loss_module = _ppo(env, categorical=True, centralised=True)
    collector = Collector(env, policy, frames_per_batch=frames_per_batch,
                          total_frames=frames_per_batch * n_iters)  # fmt: skip
    replay_buffer = _buffer(frames_per_batch, minibatch_size)
    gae: GAE = loss_module.value_estimator
    optim = torch.optim.Adam(loss_module.parameters(), 3e-4)
    means = []
    for tensordict_data in collector:
        for flag in ("done", "terminated"):
            tensordict_data.set(
                ("next", "agents", flag),
                tensordict_data.get(("next", flag)).unsqueeze(-1)
                .expand(tensordict_data.get_item_shape(("next", env.reward_key))),
            )  # fmt: skip
        with torch.no_grad():
            gae(tensordict_data, params=loss_module.critic_network_params,
                target_params=loss_module.target_critic_network_params)  # fmt: skip
        replay_buffer.extend(tensordict_data.reshape(-1))
        for _ in range(num_epochs):
            for _ in range(frames_per_batch // minibatch_size):
                vals = loss_module(replay_buffer.sample())
                (vals["loss_objective"] + vals["loss_critic"] + vals["loss_entropy"]).backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
                optim.step()
                optim.zero_grad()
        collector.update_policy_weights_()
        done = tensordict_data.get(("next", "agents", "done"))
        means.append(tensordict_data.get(("next", "agents", "episode_reward"))[done].mean().item())
    collector.shutdown()
    return means
