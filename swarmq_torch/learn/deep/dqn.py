"""Deep swarm Q-learning: ``dqn``, ``dqn-shared`` and ``dqn-sie`` on a distribution of maps.

The loop is TorchRL's standard one (``scripts/torchrl_dqn.py`` is the same loop as a recipe): a
``Collector`` over a batched :class:`~swarmq_torch.envs.formation.FormationEnv` whose worlds draw a new map from
the training pool at every reset, a ``TensorDictReplayBuffer`` over ``LazyTensorStorage``,
``QValueModule`` + ``EGreedyModule`` (epsilon annealed linearly over frames), ``DQNLoss`` (double DQN)
on the per-agent entries, and ``SoftUpdate`` or ``HardUpdate`` for the target network. The networks
and the deep SIE rule are in :mod:`swarmq_torch.learn.deep.networks`.

One replay item is one world transition (every agent of a world at one step, ``[K, ...]``). The loss
is the per-agent TD loss (``reduction="none"``) averaged over the agents still active at that step:
an agent on its target is frozen until its world resets, so its transitions hold nothing to learn.
The team bonus is not used (``rewards.bonus`` is ``none``): a step cost gives the dense signal.

A frame is one step of one world (``K`` agent-steps). Seeding is in one place (:meth:`DQNRun.seed`):
``torch.manual_seed(seed)`` (network initialisation, exploration, replay sampling) and the env's
generator (``seed``; map draws). Same seed, same device, same thread count: the same weights, bit for
bit on CPU (tested), and a resumed run continues exactly where it stopped (tested).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from swarmq_torch.config import (
    SEED_MAX,
    Bool,
    Choice,
    Device,
    Float,
    Int,
    Nested,
    Table,
    apply_overrides,
    checked,
    from_dict,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.sim.dynamics import RewardScheme
from swarmq_torch.sim.maps import MapDistribution, heldout_seed, train_maps, train_seed

DQN_METHODS = ("dqn", "dqn-shared", "dqn-sie")
DQN_CHECKPOINT_FORMAT = "swarmq-dqn-checkpoint-v1"
#: The files a deep run writes besides the tabular ones (``force`` removes them too).
DQN_FILES = ("maps.json",)
#: Fields that may change on resume (they do not change what is learned).
DQN_RESUME_FREE = ("frames", "device", "threads", "checkpoint_every", "eval_maps", "log_seconds")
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
#: The reward scheme of the deep methods (fields of RewardScheme; ``rewards`` overrides them).
DQN_REWARDS = {"target": 10.0, "collision": -1.0, "roi": 0.0, "step": -0.1, "bonus": "none"}


@dataclass
class DQNConfig:
    """One deep run. Defaults: the paper's layout (50 x 50, 16 agents) on 0-10 % obstacles, sized to
    train in under 30 minutes on a 2-core CPU (docs/dqn.md)."""

    method: str = checked("dqn-shared", Choice(choices=DQN_METHODS))
    """dqn (independent networks) | dqn-shared (one network) | dqn-sie (independent + deep Eq. 6)."""
    seed: int = checked(0, Int(0, SEED_MAX))
    """Seeds torch (initialisation, exploration, replay sampling) and the env (map draws)."""
    frames: int = checked(1_000_000, Int(1))
    """World steps to collect (each holds K agent-steps)."""
    num_envs: int = checked(32, Int(1, 4096))
    """Worlds stepped together (the env's batch)."""
    steps_per_batch: int = checked(8, Int(1))
    """Env steps per collection; a batch holds num_envs * steps_per_batch frames."""
    updates_per_batch: int = checked(4, Int(0))
    """Gradient steps after each collection."""
    batch_size: int = checked(64, Int(1))
    """World transitions per gradient step (times K agent samples)."""
    buffer_size: int = checked(10_000, Int(1))
    """Replay capacity in world transitions."""
    learning_starts: int = checked(2_000, Int(0))
    """Frames collected before the first gradient step."""
    lr: float = checked(5e-4, Float(0.0, 1.0, lo_open=True))
    """Adam learning rate."""
    gamma: float = checked(0.98, Float(0.0, 1.0))
    """Discount (the tabular methods use the paper's 0.9; over 90-step paths it leaves a signal of
    0.9**90 ~ 1e-4, too small for a network to rank actions by)."""
    loss_function: str = checked("smooth_l1", Choice(choices=("l2", "smooth_l1")))
    """DQNLoss's distance between prediction and target."""
    double_dqn: bool = checked(True, Bool())
    """Double DQN: the online network picks the next action, the target network values it."""
    target_update: str = checked("soft", Choice(choices=("soft", "hard")))
    """SoftUpdate (every gradient step, rate tau) | HardUpdate (a copy every hard_update_every)."""
    tau: float = checked(0.005, Float(0.0, 1.0, lo_open=True))
    """Soft target update rate."""
    hard_update_every: int = checked(500, Int(1))
    """Gradient steps between hard target copies."""
    grad_clip: float = checked(10.0, Float(0.0, 1e9, lo_open=True))
    """Gradient norm clip."""
    eps_start: float = checked(1.0, Float(0.0, 1.0))
    """Initial exploration rate."""
    eps_end: float = checked(0.05, Float(0.0, 1.0))
    """Final exploration rate."""
    eps_frames: int = checked(400_000, Int(1))
    """Frames over which epsilon falls linearly from eps_start to eps_end."""
    hidden: int = checked(128, Int(1, 65536))
    """Units per hidden layer."""
    depth: int = checked(2, Int(1, 16))
    """Hidden layers."""
    view_radius: int = checked(4, Int(1, 64))
    """r of the egocentric (2r+1) x (2r+1) view (observations.py)."""
    max_steps: int = checked(300, Int(1))
    """Step limit of a training episode."""
    eval_max_steps: int = checked(1000, Int(1))
    """Step limit of a greedy evaluation episode (the paper's 1000)."""
    rewards: dict | None = checked(None, Table(optional=True))
    """Overrides of the reward scheme (default: target 10, collision -1, step -0.1, no bonus)."""
    shaping: float = checked(0.1, Float(0.0, 1e3))
    """Potential-based shaping (Ng et al. 1999) of the training reward: ``shaping * (gamma * phi(s')
    - phi(s))`` with ``phi`` minus the BFS distance of the agent to the nearest free target, 0 once
    on a target; it keeps the optimal policies. 0: none. Training only: evaluation never reads it."""
    agent_blocking: bool = checked(False, Bool())
    """Agents block each other (a move into an occupied cell is a collision)."""
    prioritized: bool = checked(False, Bool())
    """Prioritised replay (TorchRL's PrioritizedSampler; needs TorchRL's C++ segment trees)."""
    share_period: int = checked(10, Int(1))
    """dqn-sie: share every share_period episodes per world (counted over all worlds)."""
    share_batch: int = checked(1024, Int(1))
    """dqn-sie: agent observations of the shared batch (the most recent active ones in replay)."""
    share_steps: int = checked(20, Int(1))
    """dqn-sie: Adam steps of the regression toward the max."""
    share_lr: float = checked(1e-3, Float(0.0, 1.0, lo_open=True))
    """dqn-sie: the regression's learning rate."""
    compile: bool = checked(False, Bool())
    """torch.compile the value network (docs/dqn.md has the measurement)."""
    device: str = checked("cpu", Device())
    """cpu | cuda[:N]."""
    threads: int = checked(2, Int(1, 1024))
    """torch intra-op threads on CPU."""
    checkpoint_every: int = checked(100_000, Int(1))
    """Frames between checkpoints (and one at the end)."""
    eval_maps: int = checked(100, Int(0, 100_000))
    """Held-out maps evaluated greedily at the end of training (summary.json; 0: none)."""
    log_seconds: float = checked(30.0, Float(0.0, 1e9))
    """Seconds between progress lines."""
    maps: MapDistribution = checked(
        check=Nested(MapDistribution, "map-distribution fields"), factory=MapDistribution
    )
    """The training distribution and the held-out set (maps.py)."""

    def __post_init__(self) -> None:
        validate_fields(self)
        self.reward_scheme()
        if self.eps_end > self.eps_start:
            raise _err("eps_end", f"eps_end={self.eps_end} is above eps_start={self.eps_start}")
        if self.prioritized:
            _check_prioritized()

    def reward_scheme(self) -> RewardScheme:
        d = dataclasses.asdict(RewardScheme())
        d.update(DQN_REWARDS)
        d.update(self.rewards or {})
        return from_dict(RewardScheme, d, "rewards")

    def replace(self, overrides: dict | None = None, **kw) -> DQNConfig:
        d = copy.deepcopy(self.to_dict())
        apply_overrides(d, {**(overrides or {}), **kw})
        return DQNConfig.from_dict(d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DQNConfig:
        return from_dict(cls, d)

    def save(self, path) -> None:
        from swarmq_torch.io import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


def _check_prioritized() -> None:
    try:
        from torchrl.data import PrioritizedSampler

        PrioritizedSampler(8, 0.6, 0.4)
    except RuntimeError as e:
        raise _err(
            "prioritized", f"TorchRL's prioritised sampler is not usable here ({e})"
        ) from None


def is_deep(method) -> bool:
    return method in DQN_METHODS


# --------------------------------------------------------------------------- the run
class DQNRun:
    """Everything a deep run holds: env, networks, loss, optimisers, replay, collector, records."""

    def __init__(self, cfg: DQNConfig, worlds=None):
        from swarmq_torch.envs.formation import FormationEnv

        self.cfg = cfg
        self.device = torch.device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        self.seed()
        self.worlds = worlds if worlds is not None else train_maps(cfg.maps)
        self.env = FormationEnv(
            self.worlds, batch_size=cfg.num_envs, rewards=cfg.reward_scheme(),
            max_steps=cfg.max_steps, agent_blocking=cfg.agent_blocking, device=self.device,
            seed=cfg.seed, obs="local", view_radius=cfg.view_radius, resample_maps=True,
        )  # fmt: skip
        self.K = self.env.n_agents
        self.shaper = (
            Shaping(self.worlds, cfg.shaping, cfg.gamma, self.device) if cfg.shaping else None
        )
        self._build_learner()
        self.frames = 0
        self.updates = 0
        self.shares: list[dict] = []
        self.episodes: list[tuple] = []  # (frames, world, team_steps, success, on_targets)
        self.next_share = cfg.share_period * cfg.num_envs
        self.losses: list[float] = []
        self.collect_seconds = 0.0
        self.learn_seconds = 0.0

    def seed(self) -> None:
        """The run's seeding, in one place."""
        torch.manual_seed(self.cfg.seed)

    def _build_learner(self) -> None:
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        from swarmq_torch.learn.deep.networks import policy_modules, value_network

        cfg, env = self.cfg, self.env
        spec = env.full_action_spec_unbatched
        self.value = value_network(env.observer.size, self.K, cfg.method == "dqn-shared",
                                   cfg.hidden, cfg.depth, self.device)  # fmt: skip
        self.policy, self.explorer, self.egreedy = policy_modules(
            self.value, spec, cfg.eps_start, cfg.eps_end, cfg.eps_frames
        )
        self.policy.to(self.device)
        self.explorer.to(self.device)
        self.loss, self.target = make_loss(self.policy, spec, cfg)
        loss = self.loss
        self.opt = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
        self.share_opt = torch.optim.Adam(self.value.parameters(), lr=cfg.share_lr)
        sampler = None
        if cfg.prioritized:
            from torchrl.data import PrioritizedSampler

            sampler = PrioritizedSampler(cfg.buffer_size, alpha=0.6, beta=0.4)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size, device=self.device),
            sampler=sampler, batch_size=cfg.batch_size, priority_key="td_error",
        )  # fmt: skip

    # ----------------------------------------------------------------- one iteration
    def learn(self, batch) -> float:
        """One gradient step on a sampled batch; returns the loss."""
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
        self.updates += 1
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
        frames = self.frames + (t + 1) * B
        order = torch.argsort(frames * B + b)
        for i in order.tolist():
            self.episodes.append(
                (int(frames[i]), int(b[i]), int(steps[i]), bool(success[i]), int(on[i]))
            )
        return int(b.numel())

    def share(self) -> dict:
        """Deep SIE on the most recent active agent observations in replay."""
        from swarmq_torch.learn.deep.networks import share_max

        n = len(self.buffer)
        take = min(n, max(1, -(-self.cfg.share_batch // self.K)))
        cursor = int(self.buffer._writer._cursor) % self.cfg.buffer_size
        idx = (torch.arange(cursor - take, cursor) % max(n, 1)).to(self.device)
        items = self.buffer.storage[idx]
        obs = items["agents", "observation"]  # [take, K, F]
        active = ~items["agents", "terminated"].squeeze(-1)
        flat = obs[active][-self.cfg.share_batch :]
        if flat.shape[0] == 0:  # every recent agent was already on its target
            return {"frames": self.frames, "observations": 0, "skipped": True}
        out = share_max(self.value, self.share_opt, flat, self.K, self.cfg.share_steps)
        out["frames"] = self.frames
        out["observations"] = int(flat.shape[0])
        self.shares.append(out)
        return out

    # ----------------------------------------------------------------- state
    def state_dict(self, collector) -> dict:
        return {
            "format": DQN_CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "frames": self.frames,
            "updates": self.updates,
            "next_share": self.next_share,
            "loss_module": self.loss.state_dict(),
            "value": self.value.state_dict(),
            "value_agents": self.K,
            "egreedy": self.egreedy.state_dict(),
            "opt": self.opt.state_dict(),
            "share_opt": self.share_opt.state_dict(),
            "buffer": self.buffer.state_dict(),
            "env": {
                "state": self.env.st.state_dict(),
                "over": self.env.over,
                "rng": self.env.rng.get_state(),
            },  # fmt: skip
            "carrier": collector._carrier.to_dict(),
            "torch_rng": torch.get_rng_state(),
            "episodes": torch.tensor(
                [[f, w, s, int(ok), o] for f, w, s, ok, o in self.episodes], dtype=torch.int64
            ).reshape(-1, 5),
            "losses": torch.tensor(self.losses, dtype=torch.float64),
            "shares": json.dumps(self.shares),
            "seconds": torch.tensor(
                [self.collect_seconds, self.learn_seconds], dtype=torch.float64
            ),
        }

    def load_state_dict(self, d: dict, collector) -> None:
        from swarmq_torch.learn.tabular.state import RunState

        try:
            self.loss.load_state_dict(d["loss_module"])
            self.egreedy.load_state_dict(d["egreedy"])
            self.opt.load_state_dict(d["opt"])
            self.share_opt.load_state_dict(d["share_opt"])
            self.buffer.load_state_dict(d["buffer"])
            _check_replay(self.buffer, self.K, self.env.observer.size)
            st = RunState.from_state_dict(d["env"]["state"])
            _check_like(st, self.env.st, len(self.worlds), self.env.tables.n_states)
            self.env.st = st.to(self.device)
            self.env.over = d["env"]["over"].to(self.device)
            self.env.rng.set_state(d["env"]["rng"])
            collector._carrier.update(d["carrier"])
            ep = d["episodes"]
            self.episodes = [
                (int(a), int(b), int(c), bool(e), int(f)) for a, b, c, e, f in ep.tolist()
            ]
            self.losses = d["losses"].tolist()
            self.shares = json.loads(d["shares"])
            self.collect_seconds, self.learn_seconds = d["seconds"].tolist()
            self.frames, self.updates = int(d["frames"]), int(d["updates"])
            self.next_share = int(d["next_share"])
            torch.set_rng_state(d["torch_rng"])
        except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(
                f"checkpoint: does not match this run's networks or env ({e})"
            ) from None


class Shaping:
    """Potential-based shaping of the per-agent rewards of collected transitions (see
    ``DQNConfig.shaping``), from the BFS distance fields of the training maps ``[M, K, S]``."""

    def __init__(self, worlds, coef: float, gamma: float, device):
        from swarmq_torch.sim.maps import distance_fields

        self.d = torch.from_numpy(distance_fields(worlds)).to(device)
        self.coef, self.gamma = coef, gamma

    def potential(self, m: torch.Tensor, cells: torch.Tensor, taken: torch.Tensor) -> torch.Tensor:
        """``[N, K]`` phi: minus ``coef`` times the distance to the nearest free target (0 if none)."""
        N, K = cells.shape
        j = torch.arange(self.d.shape[1], device=cells.device)
        d = self.d[m[:, None, None], j[None, None, :], cells[:, :, None]].float()  # [N, K, Kt]
        d = d.masked_fill(taken[:, None, :], float("inf")).amin(-1)
        return -self.coef * torch.where(torch.isinf(d), torch.zeros_like(d), d)

    def bonus(self, td) -> torch.Tensor:
        """``[N, K]`` ``gamma * phi(s') * (1 - terminated') - phi(s)`` of the transitions ``td [N]``."""
        m = td["map_index"][:, 0]
        phi = self.potential(m, td["agents", "cell"], td["taken"])
        term = td["next", "agents", "terminated"][..., 0]
        phi2 = self.potential(m, td["next", "agents", "cell"], td["next", "taken"])
        return self.gamma * phi2 * (~term).float() - phi

    def apply(self, td) -> None:
        r = td["next", "agents", "reward"]
        td.set_(("next", "agents", "reward"), r + self.bonus(td)[..., None].to(r.dtype))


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


def _check_replay(buffer, K: int, F: int) -> None:
    """A loaded replay buffer must hold world transitions of this run's shape, with actions in
    0..3 and finite observations and rewards, before a loss reads them."""
    n = len(buffer)
    if n == 0:
        return
    items = buffer.storage[torch.arange(n)]
    for key, shape in ((("agents", "observation"), (K, F)), (("next", "agents", "observation"), (K, F)),
                       (("agents", "action"), (K,)), (("next", "agents", "reward"), (K, 1))):  # fmt: skip
        t = items.get(key, None)
        if t is None or tuple(t.shape[1:]) != shape:
            raise ValueError(f"replay {'.'.join(key)}: expected [N, {', '.join(map(str, shape))}]")
        if t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
            raise ValueError(f"replay {'.'.join(key)}: holds a value that is not finite")
    a = items["agents", "action"]
    if bool(((a < 0) | (a >= 4)).any()):
        raise ValueError("replay agents.action: an action outside 0..3")


def _check_like(st, ref, n_maps: int, n_states: int) -> None:
    """A loaded env state must have the shapes and dtypes of a fresh one, and its cells and map
    indices must lie in range, before the env reads it."""
    for name, t in st.state_dict().items():
        r = getattr(ref, name)
        if not isinstance(t, torch.Tensor) or t.shape != r.shape or t.dtype != r.dtype:
            raise ValueError(f"env state {name}: expected {tuple(r.shape)} {r.dtype}")
    if bool(((st.map_idx < 0) | (st.map_idx >= n_maps)).any()):
        raise ValueError(f"env state map_idx: outside the pool of {n_maps} maps")
    if bool(((st.pos < 0) | (st.pos >= n_states)).any()):
        raise ValueError(f"env state pos: a cell outside 0..{n_states - 1}")


# --------------------------------------------------------------------------- training
@dataclass
class DQNResult:
    """What a deep run returns: its config, summary and the trained value network."""

    config: DQNConfig
    summary: dict
    value: torch.nn.Module
    run: DQNRun


def _collector(run: DQNRun, frames_left: int):
    from torchrl.collectors import Collector

    fpb = run.cfg.num_envs * run.cfg.steps_per_batch
    total = max(fpb, -(-frames_left // fpb) * fpb)
    return Collector(run.env, run.explorer, frames_per_batch=fpb, total_frames=total,
                     device=run.device, auto_register_policy_transforms=False,
                     compile_policy=True if run.cfg.compile else None)  # fmt: skip


def train_dqn(cfg: DQNConfig, out=None, resume: bool = False, force: bool = False,
              progress: bool = True, stop_after: int | None = None) -> DQNResult:  # fmt: skip
    """Train a deep method; with ``out``, in a run folder (locked; ``resume`` continues its checkpoint,
    ``force`` starts over). ``stop_after`` stops after that many collections with a checkpoint, as an
    interruption would (for tests)."""
    from swarmq_torch.learn.tabular.train import _sigterm_as_interrupt
    from swarmq_torch.runs.folder import RunFolder, RunInterrupted

    folder = RunFolder(out) if out is not None else None
    if folder is not None:
        folder.lock()
    try:
        run_id = None
        saved = None
        if resume:
            if folder is None:
                raise _err("resume", "resume needs a run folder (out)")
            saved, run_id = read_dqn_checkpoint(folder)
            _check_resume(cfg, DQNConfig.from_dict(saved["config"]))
        run = DQNRun(cfg)
        collector = _collector(run, cfg.frames - (int(saved["frames"]) if saved else 0))
        if saved is not None:
            run.load_state_dict(saved, collector)
            folder.write_info(run_id, "running", cfg)
            cfg.save(folder.path / "config.json")
        elif folder is not None:
            run_id = folder.start(cfg, force)
            _write_maps(folder.path, cfg)
        t0 = time.perf_counter()
        interrupted = False
        with _sigterm_as_interrupt():
            try:
                _loop(run, collector, folder, run_id, progress, stop_after)
            except KeyboardInterrupt:
                interrupted = True
        try:
            if interrupted or run.frames < cfg.frames:  # stopped early: as an interruption
                path = None
                if folder is not None:
                    path = folder.save_checkpoint({**run.state_dict(collector), "run_id": run_id})
                if interrupted:
                    raise RunInterrupted(path, run.frames)
                return DQNResult(cfg, {}, run.value, run)
            summary = _finish(run, collector, folder, run_id, time.perf_counter() - t0)
        finally:
            collector.shutdown()
        return DQNResult(cfg, summary, run.value, run)
    finally:
        if folder is not None:
            folder.unlock()


def _iteration(run: DQNRun, it) -> None:
    """One collection and what follows it: book the episodes, shape, store, learn, share."""
    cfg = run.cfg
    t0 = time.perf_counter()
    data = next(it)
    t1 = time.perf_counter()
    run.book(data)
    flat = data.reshape(-1)
    if run.shaper is not None:
        run.shaper.apply(flat)
    run.buffer.extend(flat.select(*REPLAY_KEYS))
    run.frames += data.numel()
    run.egreedy.step(data.numel())
    t2 = time.perf_counter()
    if run.frames >= cfg.learning_starts and len(run.buffer) >= cfg.batch_size:
        for _ in range(cfg.updates_per_batch):
            run.losses.append(run.learn(run.buffer.sample()))
    t3 = time.perf_counter()
    if cfg.method == "dqn-sie" and len(run.episodes) >= run.next_share and len(run.buffer):
        run.share()
        run.next_share += cfg.share_period * cfg.num_envs
    # Collection counts the env, the policy and storing; learning counts sampling and the updates.
    run.collect_seconds += (t1 - t0) + (t2 - t1)
    run.learn_seconds += t3 - t2


def throughput(cfg: DQNConfig, warmup: int = 5, iterations: int = 40) -> dict:
    """Steady-state collection agent-steps/s and learner updates/s of ``cfg``'s loop (after
    ``warmup`` iterations, which also hold any compilation)."""
    run = DQNRun(cfg.replace(learning_starts=0, frames=2**31 - 1))
    col = _collector(run, 2**31 - 1)
    it = iter(col)
    t = time.perf_counter()
    for _ in range(warmup):
        _iteration(run, it)
    warm_s = time.perf_counter() - t
    run.collect_seconds = run.learn_seconds = 0.0
    f0, u0 = run.frames, run.updates
    for _ in range(iterations):
        _iteration(run, it)
    col.shutdown()
    return {
        "collection_agent_steps_per_s": (run.frames - f0) * run.K / run.collect_seconds,
        "updates_per_s": (run.updates - u0) / run.learn_seconds,
        "warmup_s": warm_s,
    }


def _loop(run: DQNRun, collector, folder, run_id, progress: bool, stop_after) -> None:
    cfg = run.cfg
    last_ck, last_log, n_iter = run.frames, time.perf_counter(), 0
    it = iter(collector)
    while run.frames < cfg.frames and (stop_after is None or n_iter < stop_after):
        _iteration(run, it)
        n_iter += 1
        if folder is not None and run.frames - last_ck >= cfg.checkpoint_every:
            folder.save_checkpoint({**run.state_dict(collector), "run_id": run_id})
            last_ck = run.frames
        if progress and time.perf_counter() - last_log >= cfg.log_seconds:
            print(_progress_line(run), flush=True)
            last_log = time.perf_counter()


def _recent(run: DQNRun, n: int = 200) -> dict:
    ep = run.episodes[-n:]
    if not ep:
        return {"episodes": 0, "team_steps": float("nan"), "success": float("nan"),
                "on_targets": float("nan")}  # fmt: skip
    return {"episodes": len(ep), "team_steps": sum(e[2] for e in ep) / len(ep),
            "success": sum(e[3] for e in ep) / len(ep),
            "on_targets": sum(e[4] for e in ep) / len(ep)}  # fmt: skip


def _progress_line(run: DQNRun) -> str:
    r = _recent(run)
    loss = sum(run.losses[-50:]) / max(len(run.losses[-50:]), 1)
    return (f"frames {run.frames:>9}/{run.cfg.frames}  episodes {len(run.episodes):>6}  "
            f"eps {float(run.egreedy.eps):.3f}  loss {loss:.4f}  recent team steps "
            f"{r['team_steps']:.1f}  on targets {r.get('on_targets', 0):.1f}  success "
            f"{r['success']:.2f}")  # fmt: skip


def _finish(run: DQNRun, collector, folder, run_id, wall: float) -> dict:
    from swarmq_torch.runs.evaluation import greedy_episodes, summarise
    from swarmq_torch.sim.maps import heldout_maps

    cfg = run.cfg
    ev = {}
    if cfg.eval_maps:
        t = time.perf_counter()
        rows = greedy_episodes(run.policy, heldout_maps(cfg.maps, cfg.eval_maps), cfg.eval_max_steps,
                               cfg.reward_scheme(), cfg.view_radius, cfg.agent_blocking, run.device)  # fmt: skip
        ev = {"maps": "heldout", "n_maps": cfg.eval_maps, **summarise(rows),
              "seconds": time.perf_counter() - t}  # fmt: skip
    K = run.K
    summary = {
        "method": cfg.method,
        "agents": K,
        "frames": run.frames,
        "agent_steps": run.frames * K,
        "updates": run.updates,
        "train_episodes": len(run.episodes),
        "recent_training": _recent(run),
        "collect_seconds": run.collect_seconds,
        "learn_seconds": run.learn_seconds,
        "collection_agent_steps_per_second": run.frames * K / max(run.collect_seconds, 1e-9),
        "updates_per_second": run.updates / max(run.learn_seconds, 1e-9),
        "wall_seconds_this_session": wall,
        "shares": len(run.shares),
        "last_share": run.shares[-1] if run.shares else None,
        "heldout": ev,
    }
    if folder is not None:
        folder.save_checkpoint({**run.state_dict(collector), "run_id": run_id})
        _write_outputs(run, folder.path, summary)
        folder.write_info(run_id, "finished", cfg)
    return summary


def _write_outputs(run: DQNRun, out: Path, summary: dict) -> None:
    from swarmq_torch.io import atomic_write_text

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["episode", "frames", "world", "team_steps", "success", "on_targets"])
    for i, (f, b, s, ok, on) in enumerate(run.episodes):
        w.writerow([i, f, b, s, int(ok), on])
    atomic_write_text(out / "episodes.csv", buf.getvalue())
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    if len(run.episodes) < 2:
        return
    try:
        from swarmq_torch.envs.render import learning_curve
    except ImportError:
        return
    ts = torch.tensor([e[2] for e in run.episodes], dtype=torch.float64)
    learning_curve(out / "learning_curve.png", {run.cfg.method: ts[None]}, smooth=200,
                   title=f"{run.cfg.method}, K={run.K}: training episodes (exploring), "
                         f"limit {run.cfg.max_steps}",
                   xlabel="training episode (all worlds, in order of ending)")  # fmt: skip


def _write_maps(out: Path, cfg: DQNConfig) -> None:
    """The training pool's seeds and the held-out seeds, listed in the run folder."""
    from swarmq_torch.io import atomic_write_text

    n_held = max(cfg.eval_maps, 100)
    d = {
        "distribution": cfg.maps.to_dict(),
        "train_seeds": [train_seed(cfg.maps.seed, i) for i in range(cfg.maps.n_train)],
        "heldout_seeds": [heldout_seed(i) for i in range(n_held)],
        "heldout_density": list(cfg.maps.heldout_range()),
        "rule": "train seeds lie in [0, 2**31), held-out seeds in [2**31, 2**32) (maps.py)",
    }
    atomic_write_text(out / "maps.json", json.dumps(d, indent=1))


def _check_resume(cfg: DQNConfig, saved: DQNConfig) -> None:
    from swarmq_torch.config import changed_fields

    bad = [f for f in changed_fields(saved.to_dict(), cfg.to_dict())
           if f.split(".")[0] not in DQN_RESUME_FREE]  # fmt: skip
    if bad:
        raise _err(bad[0], f"differs from the run being resumed ({', '.join(bad)}); only "
                           f"{', '.join(DQN_RESUME_FREE)} may change on resume")  # fmt: skip


def read_dqn_checkpoint(folder) -> tuple[dict, str]:
    """The folder's deep checkpoint, loaded without executing code and checked against its run."""
    from swarmq_torch.io import load_checkpoint

    path = folder.path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint in {folder.path} (interrupted before its first?)")
    d = load_checkpoint(path, DQN_CHECKPOINT_FORMAT)
    info = folder.run_info()
    if info is None or info.get("run_id") != d.get("run_id"):
        raise ValueError(f"checkpoint {path}: it does not belong to this folder's run")
    try:
        DQNConfig.from_dict(d["config"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"checkpoint {path}: invalid config ({e})") from None
    return d, d["run_id"]


# --------------------------------------------------------------------------- loading a policy
class LoadedPolicy:
    """A trained value network as a greedy policy for ``K`` agents (``for_agents``)."""

    def __init__(self, cfg: DQNConfig, value_state: dict, n_agents: int):
        self.cfg, self.state, self.n_agents = cfg, value_state, n_agents

    def for_agents(self, K: int, epsilon: float = 0.0):
        """The greedy policy for ``K`` agents, or with ``epsilon``, an epsilon-greedy one."""
        from torchrl.data import Categorical, Composite

        from swarmq_torch.learn.deep.networks import policy_modules, value_network

        cfg = self.cfg
        side = 2 * cfg.view_radius + 1
        value = value_network(5 * side * side + 5, K, cfg.method == "dqn-shared", cfg.hidden,
                              cfg.depth, cfg.device)  # fmt: skip
        try:
            value.load_state_dict(self.state)
        except RuntimeError as e:
            raise ValueError(f"checkpoint: the value network does not load ({e})") from None
        spec = Composite(agents=Composite(action=Categorical(4, shape=(K,)), shape=(K,)))
        mods = policy_modules(value, spec.to(cfg.device), epsilon, epsilon, 1)
        return mods[1] if epsilon > 0 else mods[0]


def load_policy(run) -> tuple[DQNConfig, LoadedPolicy]:
    """The config and the trained policy of a deep run folder (checkpoint validated)."""
    from swarmq_torch.runs.folder import RunFolder

    folder = RunFolder(run)
    d, _ = read_dqn_checkpoint(folder)
    cfg = DQNConfig.from_dict(d["config"])
    K = int(d["value_agents"])
    return cfg, LoadedPolicy(cfg, d["value"], K)
