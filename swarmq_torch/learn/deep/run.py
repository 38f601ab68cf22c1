"""Everything a deep run holds, built from its config in one place: the env over the training pool,
the networks, TorchRL's loss, target updater, optimisers, replay buffer and collector, and the run's
counters; plus the three things the loop does besides collecting (learn, book, share).

Seeding is in one place (:meth:`DeepRun.seed`): ``torch.manual_seed(seed)`` (network initialisation,
exploration, replay sampling) and the env's generator (``seed``; map draws). Same seed, same device,
same thread count: the same weights, bit for bit on CPU.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import torch

from swarmq_torch.learn.deep.config import DQNConfig
from swarmq_torch.learn.deep.networks import policy_modules, share_max, value_network
from swarmq_torch.learn.deep.shaping import Shaping

#: Replay keys: what DQNLoss reads, and the per-agent flags that mask the frozen agents.
REPLAY_KEYS = (
    ("agents", "observation"),
    ("agents", "action"),
    ("agents", "terminated"),
    ("next", "agents", "observation"),
    ("next", "agents", "reward"),
    ("next", "agents", "terminated"),
    ("next", "agents", "done"),
)
#: The run's TorchRL parts whose ``state_dict`` a checkpoint holds, by attribute.
PARTS = ("loss", "egreedy", "opt", "share_opt", "buffer")


@dataclass
class Counters:
    """The run's own bookkeeping (checkpointed whole, as JSON)."""

    frames: int = 0
    updates: int = 0
    #: Episodes (all worlds) after which the next distillation is due.
    next_share: int = 0
    collect_seconds: float = 0.0
    learn_seconds: float = 0.0
    #: ``[frames, world, team_steps, success, on_targets]`` of every training episode, in order.
    episodes: list = field(default_factory=list)
    losses: list = field(default_factory=list)
    shares: list = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> Counters:
        d = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) != names:
            raise ValueError("counters: not the run's counters")
        return cls(**d)


def deep_threads(cfg: DQNConfig) -> int:
    """The run's torch threads: ``threads``, or 2 (the deep family's default)."""
    import os

    cores = os.cpu_count() or 1
    if cfg.threads is not None and cfg.threads > cores:
        from swarmq_torch.config import err

        raise err("threads", f"{cfg.threads} exceeds the {cores} cores of this machine")
    return cfg.threads if cfg.threads is not None else min(2, cores)


class DeepRun:
    """One deep run's parts (see the module docstring)."""

    def __init__(self, cfg: DQNConfig, worlds=None):
        from swarmq_torch.envs.formation import FormationEnv

        self.cfg = cfg
        self.device = torch.device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(deep_threads(cfg))
        self.seed()
        task = cfg.env_task()
        self.worlds = worlds if worlds is not None else task.train_pool()
        self.env = FormationEnv.from_config(
            task, batch_size=cfg.num_envs, worlds=self.worlds, resample_maps=True,
            device=self.device, seed=cfg.seed,
        )  # fmt: skip
        self.K = self.env.n_agents
        self.shaper = (
            Shaping(self.worlds, cfg.shaping, cfg.gamma, self.device) if cfg.shaping else None
        )
        self._build_learner()
        self.counters = Counters(next_share=cfg.distill_every)
        self.collector = self._collector()

    def seed(self) -> None:
        """The run's seeding, in one place."""
        torch.manual_seed(self.cfg.seed)

    def _build_learner(self) -> None:
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        cfg, env = self.cfg, self.env
        spec = env.full_action_spec_unbatched
        self.value = value_network(env.observer.size, self.K, cfg.spec.shared, cfg.hidden,
                                   cfg.depth, self.device)  # fmt: skip
        self.policy, self.explorer, self.egreedy = policy_modules(
            self.value, spec, cfg.eps0, cfg.eps_min, cfg.eps_frames
        )
        self.policy.to(self.device)
        self.explorer.to(self.device)
        self.loss, self.target = make_loss(self.policy, spec, cfg)
        self.opt = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.share_opt = torch.optim.Adam(self.value.parameters(), lr=cfg.distill_lr)
        sampler = None
        if cfg.prioritized:
            from torchrl.data import PrioritizedSampler

            sampler = PrioritizedSampler(cfg.buffer_size, alpha=0.6, beta=0.4)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
            sampler=sampler, batch_size=cfg.batch_size, priority_key="td_error",
        )  # fmt: skip

    def _collector(self):
        from torchrl.collectors import Collector

        cfg = self.cfg
        return Collector(self.env, self.explorer, frames_per_batch=cfg.num_envs * cfg.steps_per_batch,
                         total_frames=-1, device=self.device, auto_register_policy_transforms=False,
                         compile_policy=True if cfg.compile else None)  # fmt: skip

    # ----------------------------------------------------------------- what the loop calls
    def learn(self, batch) -> float:
        """One gradient step on a sampled batch: the per-agent TD losses averaged over the agents
        still active (an agent on its target is frozen; its transitions hold nothing to learn)."""
        td = self.loss(batch)["loss"]  # [N, K] per-agent TD losses
        active = ~batch["agents", "terminated"].squeeze(-1)
        w = active.float()
        if self.cfg.prioritized:
            w = w * _importance_weights(batch).to(w.dtype)[:, None]
        loss = (td * w).sum() / active.sum().clamp(min=1)
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.target.step()
        if self.cfg.prioritized:
            err = batch["td_error"].squeeze(-1).masked_fill(~active, 0).amax(-1)
            self.buffer.update_tensordict_priority(batch.set("td_error", err))
        self.counters.updates += 1
        return float(loss.detach())

    def book(self, data) -> int:
        """Record the episodes that ended in a collected batch ``data [B, T]``; returns how many."""
        nxt = data["next"]
        done = nxt["done"][..., 0]  # [B, T]
        if not done.any():
            return 0
        B = done.shape[0]
        b, t = done.nonzero(as_tuple=True)
        steps = nxt["step_index"][..., 0][b, t]
        success = nxt["terminated"][..., 0][b, t]
        on = nxt["taken"].sum(-1)[b, t]
        frames = self.counters.frames + (t + 1) * B
        order = torch.argsort(frames * B + b)
        for i in order.tolist():
            self.counters.episodes.append(
                [int(frames[i]), int(b[i]), int(steps[i]), int(bool(success[i])), int(on[i])]
            )
        return int(b.numel())

    def share_due(self) -> bool:
        c = self.counters
        return (
            self.cfg.spec.sharing == "distill"
            and len(c.episodes) >= c.next_share
            and len(self.buffer) > 0
        )

    def share(self) -> dict:
        """Deep SIE: distil every network toward the max over the networks, on the most recent
        active agent observations in replay."""
        cfg, c = self.cfg, self.counters
        c.next_share += cfg.distill_every
        n = len(self.buffer)
        take = min(n, max(1, -(-cfg.distill_batch // self.K)))
        cursor = self.buffer.write_count % cfg.buffer_size
        idx = (torch.arange(cursor - take, cursor) % max(n, 1)).to(self.device)
        items = self.buffer.storage[idx]
        obs = items["agents", "observation"]  # [take, K, F]
        active = ~items["agents", "terminated"].squeeze(-1)
        flat = obs[active][-cfg.distill_batch :]
        if flat.shape[0] == 0:  # every recent agent was already on its target
            return {"frames": c.frames, "observations": 0, "skipped": True}
        out = share_max(self.value, self.share_opt, flat, self.K, cfg.distill_steps)
        out["frames"] = c.frames
        out["observations"] = int(flat.shape[0])
        c.shares.append(out)
        return out

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            **{name: getattr(self, name).state_dict() for name in PARTS},
            # The trained network alone, for evaluation (its weights are also in the loss's state).
            "value": self.value.state_dict(),
            "value_agents": self.K,
            "counters": self.counters.to_json(),
            "env": self.env.get_state(),
            # TorchRL's Collector keeps the observation of the next step in a private carrier,
            # and has no public way to restart from one: it is saved and restored as it is.
            "carrier": self.collector._carrier.to_dict(),
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore a checkpoint's parts; anything that does not fit this run's networks, replay or
        env raises ``ValueError``."""
        try:
            for name in PARTS:
                getattr(self, name).load_state_dict(d[name])
            self.env.set_state(d["env"])
            self.collector._carrier.update(d["carrier"])
            self.counters = Counters.from_json(d["counters"])
            torch.set_rng_state(d["torch_rng"])
        except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"does not match this run's networks, replay or env ({e})") from None


def _importance_weights(batch) -> torch.Tensor:
    """``[N]`` the prioritised sampler's importance weights (its key moved across TorchRL versions)."""
    for key in ("priority_weight", "_weight"):
        w = batch.get(key, None)
        if w is not None:
            return w.reshape(-1)
    raise RuntimeError("prioritized: the sampled batch holds no importance weights")


def make_loss(policy, action_spec, cfg: DQNConfig):
    """``(DQNLoss, target updater)`` of ``cfg`` on the per-agent keys: per-agent losses
    (``reduction="none"``), double DQN by ``cfg.double_dqn``, Soft- or HardUpdate."""
    from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

    loss = DQNLoss(policy, action_space=action_spec["agents", "action"], delay_value=True,
                   double_dqn=cfg.double_dqn, loss_function=cfg.loss_function,
                   reduction="none", use_prioritized_weights=False)  # fmt: skip
    loss.set_keys(
        action_value=("agents", "action_value"),
        action=("agents", "action"),
        value=("agents", "chosen_action_value"),
        reward=("agents", "reward"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    if cfg.target_update == "soft":
        return loss, SoftUpdate(loss, tau=cfg.tau)
    return loss, HardUpdate(loss, value_network_update_interval=cfg.hard_update_every)
