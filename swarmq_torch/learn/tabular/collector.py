"""A TorchRL-style collector over a batched training run.

Iterating an :class:`EpisodeCollector` advances every world and yields a TensorDict each time all
worlds have finished another ``episodes_per_batch`` episodes (or the run ends): batch size
``[B, E]`` with the per-world, per-episode metrics of :mod:`swarmq_torch.sim.metrics`. With
``record_transitions=True`` (torch backend) it yields instead a TensorDict with two entries,
``"episodes"`` (``[B, E]``) and ``"transitions"`` (``[N, B, K]``: cell, action, reward, next_cell,
terminated, mask of the N steps made since the last yield), for off-policy learners such as a DQN.
"""

from __future__ import annotations

import torch

from swarmq_torch.learn.tabular import backends
from swarmq_torch.sim.metrics import episode_metrics


class EpisodeCollector:
    def __init__(
        self,
        ctx: backends.Context,
        state: backends.RunState,
        backend: str = "torch",
        episodes_per_batch: int = 100,
        chunk_steps: int = 256,
        qf=None,
        threads: int | None = None,
        record_transitions: bool = False,
        eps: torch.Tensor | None = None,
        switch=None,
    ):
        if episodes_per_batch < 1:
            raise ValueError(f"episodes_per_batch: must be >= 1, got {episodes_per_batch}")
        if record_transitions and backend != "torch":
            raise ValueError("record_transitions: only the torch backend records transitions")
        self.ctx, self.state, self.backend = ctx, state, backend
        self.E, self.chunk, self.qf, self.threads = episodes_per_batch, chunk_steps, qf, threads
        self.record = record_transitions
        self.eps = eps
        self.switch = switch  # a backends.warmup.BackendSwitch: move to the kernel once compiled
        self.switch_chunk = chunk_steps
        if switch is not None:
            self.backend = switch.current
            self.chunk = chunk_steps if switch.current == "numba" else 1
        self.yielded = int(state.ep.min())

    @property
    def done(self) -> bool:
        return int(self.state.ep.min()) >= self.ctx.episodes

    def agent_steps(self) -> int:
        st = self.state
        return int(st.out_agent_steps.sum()) + int(st.ep_agent_steps.sum())

    def batches(self):
        """Advance batch by batch; yields ``(lo, hi, transitions)``: every world has finished episodes
        ``lo .. hi-1`` since the last batch (``transitions`` is a list of step records, or None). The
        backend may be changed between batches (the backends are equal step for step)."""
        T = self.ctx.episodes
        while self.yielded < T:
            goal = min(T, (self.yielded // self.E + 1) * self.E)
            rec = [] if self.record else None
            while int(self.state.ep.min()) < goal:
                if self.switch is not None:
                    self.switch.maybe_switch(self, self.switch_chunk)
                n = self.chunk if rec is None else 1
                backends.advance(self.ctx, self.state, self.backend, n, self.threads, self.qf, rec)
            hi = int(self.state.ep.min())
            hi = hi if hi >= T else (hi // self.E) * self.E
            lo, self.yielded = self.yielded, hi
            yield lo, hi, rec

    def __iter__(self):
        from tensordict import TensorDict

        for lo, hi, rec in self.batches():
            td = episode_metrics(self.state, lo, hi, self.eps)
            if rec is None:
                yield td
                continue
            tr = TensorDict(
                {
                    k: torch.stack([getattr(t, k) for t in rec])
                    for k in ("cell", "action", "reward", "next_cell", "terminated", "mask")
                },
                batch_size=[len(rec), *self.state.pos.shape],
            )
            yield TensorDict({"episodes": td, "transitions": tr}, batch_size=[])
