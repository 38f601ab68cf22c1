"""Everything a deep run holds, built from its config in one place: the env over the training pool,
the networks, TorchRL's loss, target updater and optimisers, the replay and the collection (TorchRL's
``Collector``, or the fused fast path, ``DQNConfig.loop``), and the run's counters; plus the things
the loop does besides collecting (book, store, learn, share).

Seeding is in one place (:meth:`DeepRun.seed`): ``torch.manual_seed(seed)`` (network initialisation,
exploration, replay sampling) and the env's generator (``seed``; map draws). Same seed, same device,
same thread count: the same weights, bit for bit on CPU, in either loop.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field

import torch

from swarmq_torch.learn.deep import fused
from swarmq_torch.learn.deep.config import DQNConfig
from swarmq_torch.learn.deep.networks import (
    mlp_layers,
    path_prior,
    policy_modules,
    share_max,
    value_network,
)
from swarmq_torch.learn.deep.replay import REPLAY_KEYS, CompactReplay, TorchRLReplay
from swarmq_torch.learn.deep.shaping import Shaping

__all__ = ["REPLAY_KEYS", "Counters", "DeepRun", "make_loss"]

#: The run's TorchRL parts whose ``state_dict`` a checkpoint holds, by attribute.
PARTS = ("loss", "egreedy", "opt", "share_opt", "replay")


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
    #: ``episodes``' rows of the second pool's worlds (``DQNConfig.mix``), their frames its own.
    mix_episodes: list = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> Counters:
        d = json.loads(text)
        names = {f.name for f in dataclasses.fields(cls)}
        # A checkpoint written before the second pool existed has no mix_episodes.
        if not isinstance(d, dict) or not names - {"mix_episodes"} <= set(d) <= names:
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
        self.fused = cfg.loop == "fused"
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
        #: The per-agent value networks (``DQNConfig.networks``; agent ``k`` on network ``k mod N``).
        self.n_networks = cfg.networks or self.K
        self.shaper = (
            Shaping(self.env, cfg.shaping, cfg.gamma, self.device) if cfg.shaping else None
        )
        self._build_learner()
        self.counters = Counters(next_share=cfg.distill_every)
        self._build_collection()
        #: The second pool (``DQNConfig.mix``; None: none), this run seen through another env.
        self.mix = self._build_mix() if cfg.mix.agents else None

    def seed(self) -> None:
        """The run's seeding, in one place."""
        torch.manual_seed(self.cfg.seed)

    def _build_learner(self) -> None:
        cfg, env = self.cfg, self.env
        spec = env.full_action_spec_unbatched
        self.value = value_network(env.obs_size, self.K, cfg.spec.shared, cfg.hidden,
                                   cfg.depth, self.device, env.n_actions, self.n_networks)  # fmt: skip
        self.prior = path_prior(cfg, env.obs_size)
        # The fused loop's acting prior with the loop escape (None: ``self.prior``); the policy
        # modules keep the plain prior, so the run's own held-out check acts without the escape.
        self.escape_prior = (
            path_prior(cfg, env.obs_size, cfg.loop_escape) if cfg.loop_escape else None
        )
        self.policy, self.explorer, self.egreedy = policy_modules(
            self.value, spec, cfg.eps0, cfg.eps_min, cfg.eps_frames, cfg.action_mask, self.prior
        )
        self.policy.to(self.device)
        self.explorer.to(self.device)
        self.value_prior = self.prior if cfg.path_prior_in == "values" else None
        if self.prior is not None and self.value_prior is None:  # HAQL: the loss sees Q alone
            scorer = policy_modules(self.value, spec, 1.0, 1.0, 1, cfg.action_mask)[0]
        else:
            scorer = self.policy
        self.loss, self.target = make_loss(scorer, spec, cfg)
        self.opt = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.share_opt = torch.optim.Adam(self.value.parameters(), lr=cfg.distill_lr)
        if self.fused:
            self.replay = CompactReplay(cfg.buffer_size, cfg.batch_size, env, len(self.worlds),
                                        self.device)  # fmt: skip
        else:
            self.replay = TorchRLReplay(
                cfg.buffer_size, cfg.batch_size, self.device, cfg.prioritized, cfg.action_mask
            )

    def _build_collection(self) -> None:
        cfg = self.cfg
        if self.fused:
            # What TorchRL's Collector does when it is built: reset every world, run the policy once.
            self.env.reset()
            fused.burn_collector_draws(self)
            self.obs = self.env.observe()
            self.gamma = self.loss.value_estimator.gamma
            self.shared = cfg.spec.shared
            self.sparse = cfg.first_layer == "sparse"
            self.hidden = {"float32": None, "bfloat16": torch.bfloat16}[cfg.precision]
            self.online = self.online_layers()
            self.target_layers = mlp_layers(self.loss.target_value_network_params)
            self.collector = None
            return
        if cfg.collector != "single":
            self.collector = _multi_collector(self)
            return
        from torchrl.collectors import Collector

        self.collector = Collector(
            self.env, self.explorer, frames_per_batch=cfg.num_envs * cfg.steps_per_batch,
            total_frames=-1, device=self.device, auto_register_policy_transforms=False,
            compile_policy=True if cfg.compile else None,
        )  # fmt: skip

    def _build_mix(self) -> DeepRun:
        """The second pool (``DQNConfig.mix``): a shallow copy of the run that shares its networks,
        optimiser, epsilon and counters, with its own env, replay and shaping, so the fused loop's
        collection and TD loss run on it unchanged."""
        from swarmq_torch.config import err
        from swarmq_torch.envs.formation import FormationEnv
        from swarmq_torch.rng import GOLDEN, mix32

        cfg = self.cfg
        n_envs, batch, buffer = cfg.mix_counts()
        part = copy.copy(self)
        part.cfg = dataclasses.replace(cfg, task=cfg.mix_task(), num_envs=n_envs, batch_size=batch,
                                       buffer_size=buffer, mix=type(cfg.mix)())  # fmt: skip
        task = part.cfg.env_task()
        try:
            part.worlds = task.train_pool()
        except ValueError as e:
            raise err("mix", f"its training maps do not build ({e})") from None
        part.env = FormationEnv.from_config(
            task, batch_size=n_envs, worlds=part.worlds, resample_maps=True, device=self.device,
            seed=int(mix32((cfg.seed ^ GOLDEN) & 0xFFFFFFFF)),  # its own stream of map draws
        )  # fmt: skip
        if part.env.obs_size != self.env.obs_size:
            raise err("mix", f"its observations have {part.env.obs_size} features, the task's "
                             f"{self.env.obs_size}: one network cannot read both")  # fmt: skip
        part.K = part.env.n_agents
        part.shaper = (
            Shaping(part.env, cfg.shaping, cfg.gamma, self.device) if cfg.shaping else None
        )
        part.replay = CompactReplay(buffer, batch, part.env, len(part.worlds), self.device)
        part.env.reset()
        part.obs = part.env.observe()
        part.mix = None
        return part

    def close(self) -> None:
        if self.collector is not None:
            self.collector.shutdown()

    # ----------------------------------------------------------------- what the loop calls
    def batches(self):
        """Collections, as they come: TorchRL's ``[B, T]`` TensorDicts, or the fused loop's dicts."""
        if self.collector is not None:
            for data in self.collector:
                # A multi-process collector stacks its workers' worlds: [workers, B, T] -> [W * B, T].
                yield data.reshape(-1, data.shape[-1]) if data.ndim > 2 else data
                if self.cfg.collector != "single" and getattr(self, "weights_changed", False):
                    self.collector.update_policy_weights_()  # the workers act with the new weights
                    self.weights_changed = False
            return
        while True:
            yield fused.collect(self)

    def book(self, data) -> int:
        """Record the episodes that ended in a collection ``[B, T]``; returns how many."""
        return self._book(data, self.counters.episodes, self.counters.frames)

    def mix_frames(self) -> int:
        """The second pool's world steps so far (collections x its ``num_envs`` x steps)."""
        return self.counters.frames // self.cfg.num_envs * self.mix.cfg.num_envs

    def collect_mix(self) -> None:
        """One collection of the second pool (``DQNConfig.mix``), booked (in its own frames) and
        stored."""
        part = self.mix
        data = fused.collect(part)
        part._book(data, self.counters.mix_episodes, self.mix_frames())
        part.store(data)

    def learning_due(self) -> bool:
        """Whether the run has collected enough for gradient steps (each replay fills a batch)."""
        ready = self.counters.frames >= self.cfg.learning_starts
        ready = ready and len(self.replay) >= self.cfg.batch_size
        return ready and (self.mix is None or len(self.mix.replay) >= self.mix.cfg.batch_size)

    def sample(self) -> tuple:
        """The batches of one gradient step: the replay's, and the second pool's where it has one."""
        if self.mix is None:
            return (self.replay.sample(),)
        return self.replay.sample(), self.mix.replay.sample()

    def _book(self, data, episodes: list, frames0: int) -> int:
        """:meth:`book` into ``episodes``, with frames counted from ``frames0``."""
        if self.fused:
            done, steps = data["done"], data["next_step"]
            success, on = data["success"], data["on_targets"]
        else:
            nxt = data["next"]
            done, steps = nxt["done"][..., 0], nxt["step_index"][..., 0]
            success, on = nxt["terminated"][..., 0], nxt["taken"].sum(-1)
        if not done.any():
            return 0
        B = done.shape[0]
        b, t = done.nonzero(as_tuple=True)
        steps, success, on = steps[b, t], success[b, t], on[b, t]
        frames = frames0 + (t + 1) * B
        order = torch.argsort(frames * B + b)
        for i in order.tolist():
            episodes.append(
                [int(frames[i]), int(b[i]), int(steps[i]), int(bool(success[i])), int(on[i])]
            )
        return int(b.numel())

    def store(self, data) -> None:
        """Shape the rewards (training only) and write the collection into replay."""
        if self.fused:
            flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in data.items()}
            if self.shaper is not None:
                names = self.env.obs_state_spec()  # the state's keys, without computing it
                before = {k: flat[k] for k in names}
                after = {k: flat[f"next_{k}"] for k in names}
                flat["reward"] = flat["reward"] + self.shaper.bonus_of(
                    flat["map"].long(), before, after, flat["next_terminated"]
                )
            self.replay.extend(flat)
            return
        flat = data.reshape(-1)
        if self.shaper is not None:
            self.shaper.apply(flat)
        self.replay.extend(flat)

    def learn(self, batch, mix_batch=None) -> float:
        """One gradient step on a sampled batch: the per-agent TD losses averaged over the agents
        still active (an agent on its target is frozen; its transitions hold nothing to learn),
        with ``mix_batch`` of the second pool's replay (``DQNConfig.mix``) those of both batches."""
        if self.fused:
            td, active = fused.td_loss(self, batch), ~batch["terminated"]
        else:
            td = self.loss(batch)["loss"]  # [N, K] per-agent TD losses
            active = ~batch["agents", "terminated"].squeeze(-1)
        w = active.float()
        if self.cfg.prioritized:
            w = w * _importance_weights(batch).to(w.dtype)[:, None]
        total, n = (td * w).sum(), active.sum()
        if mix_batch is not None:
            td2, active2 = fused.td_loss(self.mix, mix_batch), ~mix_batch["terminated"]
            total, n = total + (td2 * active2.float()).sum(), n + active2.sum()
        loss = total / n.clamp(min=1)
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.target.step()
        self.weights_changed = True
        if self.cfg.prioritized:
            err = batch["td_error"].squeeze(-1).masked_fill(~active, 0).amax(-1)
            self.replay.buffer.update_tensordict_priority(batch.set("td_error", err))
        self.counters.updates += 1
        return float(loss.detach())

    def anneal(self, frames: int) -> None:
        """Epsilon down by ``frames`` (TorchRL's ``EGreedyModule.step``, or the same in one loop)."""
        if self.fused:
            fused.anneal(self.egreedy, frames)
        else:
            self.egreedy.step(frames)

    def share_due(self) -> bool:
        c = self.counters
        return (
            self.cfg.spec.sharing == "distill"
            and len(c.episodes) >= c.next_share
            and len(self.replay) > 0
        )

    def share(self) -> dict:
        """Deep SIE: distil every network toward the max over the networks, on the most recent
        active agent observations in replay."""
        cfg, c = self.cfg, self.counters
        c.next_share += cfg.distill_every
        take = min(len(self.replay), max(1, -(-cfg.distill_batch // self.K)))
        obs, active = self.replay.recent(take)  # [take, K, F], [take, K]
        flat = obs[active][-cfg.distill_batch :]
        if flat.shape[0] == 0:  # every recent agent was already on its target
            return {"frames": c.frames, "observations": 0, "skipped": True}
        out = share_max(self.value, self.share_opt, flat, self.n_networks, cfg.distill_steps)
        out["frames"] = c.frames
        out["observations"] = int(flat.shape[0])
        c.shares.append(out)
        return out

    def start_from(self, weights: dict) -> None:
        """The online and the target network both take the value-network ``weights`` (a state
        dict of this run's ``value``); ``ValueError`` where they do not fit."""
        try:
            self.value.load_state_dict(weights)
        except RuntimeError as e:
            raise ValueError(f"its value network does not fit this run's ({e})") from None
        with torch.no_grad():
            for (w, b), (tw, tb) in zip(
                self.online_layers(), mlp_layers(self.loss.target_value_network_params)
            ):
                tw.copy_(w)
                tb.copy_(b)

    def online_layers(self) -> list:
        """``[(weight, bias)]`` of the online network (the tensors the optimiser updates)."""
        return mlp_layers(self.value.module.params)

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        d = {
            **{name: getattr(self, name).state_dict() for name in PARTS},
            # The trained network alone, for evaluation (its weights are also in the loss's state).
            "value": self.value.state_dict(),
            "value_agents": self.n_networks,
            "counters": self.counters.to_json(),
            "env": self.env.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        if self.mix is not None:
            d["mix"] = {"env": self.mix.env.get_state(), "replay": self.mix.replay.state_dict()}
        if self.collector is not None and self.cfg.collector == "single":
            # TorchRL's Collector keeps the observation of the next step in a private carrier,
            # and has no public way to restart from one: it is saved and restored as it is.
            d["carrier"] = self.collector._carrier.to_dict()
        return d

    def load_state_dict(self, d: dict) -> None:
        """Restore a checkpoint's parts; anything that does not fit this run's networks, replay or
        env raises ``ValueError``."""
        try:
            for name in PARTS:
                getattr(self, name).load_state_dict(d[name])
            self.env.set_state(d["env"])
            if self.fused:
                self.obs = self.env.observe()
            elif self.cfg.collector == "single":
                self.collector._carrier.update(d["carrier"])
            self.counters = Counters.from_json(d["counters"])
            if self.mix is not None:
                self.mix.replay.load_state_dict(d["mix"]["replay"])
                self.mix.env.set_state(d["mix"]["env"])
                self.mix.obs = self.mix.env.observe()
                self.mix.counters = self.counters
            torch.set_rng_state(d["torch_rng"])
        except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"does not match this run's networks, replay or env ({e})") from None


def worker_env(task_dict: dict, batch_size: int, seed: int, device: str):
    """The env of one collection worker (built in the worker: a picklable recipe)."""
    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.sim.task import TaskConfig

    task = TaskConfig.from_dict(task_dict)
    return FormationEnv.from_config(task, batch_size=batch_size, worlds=task.train_pool(),
                                    resample_maps=True, device=device, seed=seed)  # fmt: skip


def _multi_collector(run: DeepRun):
    """TorchRL's multi-process (or Ray) collector over ``collector_workers`` envs."""
    import functools

    from torchrl import collectors

    cfg = run.cfg
    n = cfg.collector_workers
    task = cfg.env_task().to_dict()
    makers = [functools.partial(worker_env, task, cfg.num_envs // n, cfg.seed + 1 + i, cfg.device)
              for i in range(n)]  # fmt: skip
    fpb = cfg.num_envs * cfg.steps_per_batch
    if cfg.collector == "ray":
        from torchrl.collectors.distributed import RayCollector

        # Ray's collector runs until total_frames: as many as the run can ever want.
        ray = RayCollector(makers, run.explorer, frames_per_batch=fpb, total_frames=2**62,
                           num_collectors=n, sync=True, device=cfg.device,
                           collector_kwargs={"auto_register_policy_transforms": False})  # fmt: skip
        ray.update_policy_weights_(run.explorer)  # the remote copies start from the run's weights
        return ray
    cls = (
        collectors.MultiSyncCollector
        if cfg.collector == "multi-sync"
        else collectors.MultiAsyncCollector
    )
    from torchrl.weight_update import SharedMemWeightSyncScheme

    # atomic: workers act with a private copy refreshed by update_policy_weights_ (after each
    # batch's updates), never with weights half-way through an optimizer step.
    schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
    return cls(makers, run.explorer, frames_per_batch=fpb, total_frames=-1, device=cfg.device,
               cat_results="stack" if cfg.collector == "multi-sync" else None,
               weight_sync_schemes=schemes)  # fmt: skip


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
