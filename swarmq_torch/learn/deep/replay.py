"""The deep methods' replay of world transitions, in two forms with one interface.

``TorchRLReplay`` is TorchRL's ``TensorDictReplayBuffer`` over ``LazyTensorStorage``, holding what the
``Collector`` collected (both observations of every transition, float32): the plain loop.

``CompactReplay`` holds each world transition as the state it was made in: the map, the agents'
cells, the taken targets and the step (and the stage, in the moving task: the env's
``obs_state``) before and after, the actions, rewards and flags (about 300
bytes for 16 agents, against 52 kB for the two observations). The observations are rebuilt when a
batch is sampled, by the env's own observer: an observation is a pure function of that state, so the
rebuilt batch is the stored one, bit for bit (tested). It samples and writes as TorchRL's storage does
(the same ``torch.randint`` draw, the same ring), so both forms give one run the same batches.
"""

from __future__ import annotations

import torch

from swarmq_torch.sim.world import N_ACTIONS

#: Replay keys of the plain loop: what DQNLoss reads, and the per-agent flags that mask the agents
#: already on a target.
REPLAY_KEYS = (
    ("agents", "observation"),
    ("agents", "action"),
    ("agents", "terminated"),
    ("next", "agents", "observation"),
    ("next", "agents", "reward"),
    ("next", "agents", "terminated"),
    ("next", "agents", "done"),
)
#: ... and with ``DQNConfig.action_mask``, the legal actions that the loss's max is taken over.
MASK_KEYS = (("agents", "action_mask"), ("next", "agents", "action_mask"))


class TorchRLReplay:
    """TorchRL's replay buffer of collected TensorDicts (see the module docstring)."""

    def __init__(self, capacity: int, batch_size: int, device, prioritized: bool = False,
                 masked: bool = False):  # fmt: skip
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        self.keys = REPLAY_KEYS + (MASK_KEYS if masked else ())
        sampler = None
        if prioritized:
            from torchrl.data import PrioritizedSampler

            sampler = PrioritizedSampler(capacity, alpha=0.6, beta=0.4)
        self.capacity = capacity
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device),
            sampler=sampler, batch_size=batch_size, priority_key="td_error",
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def write_count(self) -> int:
        return self.buffer.write_count

    def extend(self, flat) -> None:
        self.buffer.extend(flat.select(*self.keys))

    def sample(self):
        return self.buffer.sample()

    def recent(self, take: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(observations [take, K, F], active [take, K])`` of the last ``take`` transitions."""
        n = len(self.buffer)
        cursor = self.buffer.write_count % self.capacity
        idx = torch.arange(cursor - take, cursor) % max(n, 1)
        items = self.buffer.storage[idx]
        return items["agents", "observation"], ~items["agents", "terminated"].squeeze(-1)

    def state_dict(self) -> dict:
        return self.buffer.state_dict()

    def load_state_dict(self, d: dict) -> None:
        self.buffer.load_state_dict(d)

    def check(self, K: int, F: int, where: str, n_actions: int = N_ACTIONS) -> None:
        """A loaded buffer must hold world transitions of this run's shape, with actions in range
        and finite observations and rewards, before a loss reads them."""
        n = len(self.buffer)
        if n == 0:
            return
        items = self.buffer.storage[torch.arange(n)]
        for key, shape in ((("agents", "observation"), (K, F)), (("next", "agents", "observation"), (K, F)),
                           (("agents", "action"), (K,)), (("next", "agents", "reward"), (K, 1))):  # fmt: skip
            t = items.get(key, None)
            if t is None or tuple(t.shape[1:]) != shape:
                raise ValueError(f"{where}: replay {'.'.join(key)}: expected [N, "
                                 f"{', '.join(map(str, shape))}]")  # fmt: skip
            if t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
                raise ValueError(
                    f"{where}: replay {'.'.join(key)}: holds a value that is not finite"
                )
        a = items["agents", "action"]
        if bool(((a < 0) | (a >= n_actions)).any()):
            raise ValueError(f"{where}: replay agents.action: an action outside 0..{n_actions - 1}")


def compact_fields(K: int, state: dict) -> dict[str, tuple[tuple, torch.dtype]]:
    """``{field: (shape of one transition, dtype)}`` of :class:`CompactReplay`: the map, the env's
    observation state (``state``, :meth:`~swarmq_torch.envs.formation.FormationEnv.obs_state_spec`)
    before and after (``next_``), the actions, rewards and flags."""
    b8 = torch.bool
    before = {k: (shape, dt) for k, (shape, dt, _hi) in state.items()}
    return {
        "map": ((), torch.int32),
        **before,
        "terminated": ((K,), b8),
        "action": ((K,), torch.uint8),
        "reward": ((K,), torch.float32),
        **{f"next_{k}": v for k, v in before.items()},
        "next_terminated": ((K,), b8),
        "next_done": ((K,), b8),
    }


class CompactReplay:
    """World transitions as states, observations rebuilt on sampling by ``env.observe_state`` (see
    the module docstring)."""

    def __init__(self, capacity: int, batch_size: int, env, n_maps: int, device):
        self.capacity, self.batch_size, self.env = capacity, batch_size, env
        self.n_maps, self.device = n_maps, device
        self.state = env.obs_state_spec()
        self.spec = compact_fields(env.n_agents, self.state)
        self.fields = {
            k: torch.zeros((capacity, *shape), dtype=dt, device=device)
            for k, (shape, dt) in self.spec.items()
        }
        self.size = 0
        self.write_count = 0

    def __len__(self) -> int:
        return self.size

    def bytes_per_transition(self) -> int:
        return sum(t[0].numel() * t.element_size() for t in self.fields.values())

    def extend(self, items: dict) -> None:
        """Write ``items`` (``{field: [N, ...]}``) at the ring's cursor, as TorchRL's round-robin
        writer does."""
        n = items["map"].shape[0]
        if n > self.capacity:  # only the newest fit: the older ones would be overwritten at once
            self.write_count += n - self.capacity
            items = {k: v[n - self.capacity :] for k, v in items.items()}
            n = self.capacity
        idx = (
            torch.arange(self.write_count, self.write_count + n, device=self.device) % self.capacity
        )
        for k, t in self.fields.items():
            t[idx] = items[k].to(t.dtype)
        self.write_count += n
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int | None = None) -> dict:
        """A batch drawn uniformly (TorchRL's ``RandomSampler`` draw), observations rebuilt."""
        bs = self.batch_size if batch_size is None else batch_size
        idx = torch.randint(0, self.size, (bs,), device=self.device)
        return self.items(idx)

    def items(self, idx: torch.Tensor) -> dict:
        """The transitions at ``idx`` with ``observation`` and ``next_observation`` ``[N, K, F]``."""
        d = {k: t[idx] for k, t in self.fields.items()}
        m = d["map"].long()
        obs = self.env.observe_state(m, {k: d[k] for k in self.state})
        nxt = self.env.observe_state(m, {k: d[f"next_{k}"] for k in self.state})
        d["observation"], d["next_observation"] = obs["observation"], nxt["observation"]
        d["action"] = d["action"].long()
        return d

    def recent(self, take: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(observations [take, K, F], active [take, K])`` of the last ``take`` transitions."""
        cursor = self.write_count % self.capacity
        idx = torch.arange(cursor - take, cursor, device=self.device) % max(self.size, 1)
        d = self.items(idx)
        return d["observation"], ~d["terminated"]

    def state_dict(self) -> dict:
        n = self.size
        return {"fields": {k: t[:n].cpu().clone() if n < self.capacity else t.cpu()
                           for k, t in self.fields.items()},
                "size": n, "write_count": self.write_count}  # fmt: skip

    def load_state_dict(self, d: dict) -> None:
        n, w = d.get("size"), d.get("write_count")
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= self.capacity:
            raise ValueError(f"replay size: expected an integer in [0, {self.capacity}], got {n!r}")
        if isinstance(w, bool) or not isinstance(w, int) or w < n:
            raise ValueError(f"replay write_count: expected an integer >= {n}, got {w!r}")
        fields = d.get("fields")
        spec = self.spec
        if not isinstance(fields, dict) or set(fields) != set(spec):
            raise ValueError("replay fields: not those of a compact replay")
        for k, (shape, dt) in spec.items():
            t = fields[k]
            if not isinstance(t, torch.Tensor) or t.dtype != dt or tuple(t.shape) != (n, *shape):
                raise ValueError(f"replay {k}: expected {dt} {(n, *shape)}")
        self._check_ranges(fields)
        for k, t in self.fields.items():
            t[:n] = fields[k].to(self.device)
        self.size, self.write_count = n, w

    def _check_ranges(self, f: dict) -> None:
        def within(name, lo, hi):
            t = f[name]
            if t.numel() and (int(t.min()) < lo or int(t.max()) > hi):
                raise ValueError(f"replay {name}: holds values outside [{lo}, {hi}]")

        within("map", 0, self.n_maps - 1)
        for k, (_shape, _dt, hi) in self.state.items():
            if hi is not None:
                within(k, 0, hi)
                within(f"next_{k}", 0, hi)
        within("action", 0, self.env.n_actions - 1)
        if not bool(torch.isfinite(f["reward"]).all()):
            raise ValueError("replay reward: holds a value that is not finite")

    def check(self, K: int, F: int, where: str, n_actions: int = N_ACTIONS) -> None:
        """(checked when loaded)"""
