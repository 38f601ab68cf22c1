"""A TorchRL-style collector over a batched tabular training run.

Iterating an :class:`EpisodeCollector` advances every world and yields a TensorDict each time all
worlds have finished another ``episodes_per_batch`` episodes (or the run ends): batch size ``[B, E]``
with the per-world, per-episode metrics of :mod:`swarmq_torch.sim.metrics`. :meth:`batches` yields the
episode ranges alone, for the training loop.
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
        threads: int | None = None,
        eps: torch.Tensor | None = None,
        switch=None,
    ):
        if episodes_per_batch < 1:
            raise ValueError(f"episodes_per_batch: must be >= 1, got {episodes_per_batch}")
        self.ctx, self.state, self.backend = ctx, state, backend
        self.E, self.chunk, self.threads = episodes_per_batch, chunk_steps, threads
        self.eps = eps
        self.switch = switch  # a warmup.BackendSwitch: move to the kernel once compiled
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
        """Advance batch by batch; yields ``(lo, hi)``: every world has finished episodes ``lo ..
        hi-1`` since the last batch. The backend may change between batches (the backends are equal
        step for step)."""
        T = self.ctx.episodes
        while self.yielded < T:
            goal = min(T, (self.yielded // self.E + 1) * self.E)
            while int(self.state.ep.min()) < goal:
                if self.switch is not None:
                    self.switch.maybe_switch(self, self.switch_chunk)
                backends.advance(self.ctx, self.state, self.backend, self.chunk, self.threads)
            hi = int(self.state.ep.min())
            hi = hi if hi >= T else (hi // self.E) * self.E
            lo, self.yielded = self.yielded, hi
            yield lo, hi

    def __iter__(self):
        for lo, hi in self.batches():
            yield episode_metrics(self.state, lo, hi, self.eps)
