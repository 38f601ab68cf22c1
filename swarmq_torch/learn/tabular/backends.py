"""Training backends. Every backend advances the same :class:`RunState` under the same rules and the
same counter-based draws, so they are interchangeable (tested equal step for step).

* ``torch`` -- the reference: one batched step per call of eager torch ops, on CPU or CUDA; the only
  one that records transitions (a replay of an episode).
* ``numba`` -- a fused CPU kernel running many steps per call over the tensors' memory (extra ``[fast]``).
"""

from __future__ import annotations

import time

from swarmq_torch.learn.tabular import numba_cpu, torch_ref
from swarmq_torch.learn.tabular.state import Context, RunState, new_state, reset_worlds

__all__ = ["Context", "RunState", "new_state", "reset_worlds", "available", "resolve", "advance"]


def available(device: str = "cpu") -> list[str]:
    out = ["torch"]
    if device == "cpu" and numba_cpu.AVAILABLE:
        out.append("numba")
    return out


def resolve(name: str, device: str = "cpu") -> str:
    """The backend to use: ``auto`` picks numba on CPU for tables when installed (it is the fastest
    there, see docs/benchmarks.md), else torch."""
    if name == "auto":
        return "numba" if "numba" in available(device) else "torch"
    if name == "numba":
        if device != "cpu":
            raise ValueError(f"backend: 'numba' runs on cpu only, not on device {device!r}")
        if not numba_cpu.AVAILABLE:
            raise ValueError("backend: 'numba' needs numba (pip install 'swarmq-torch[fast]')")
    elif name != "torch":
        raise ValueError(f"backend: got {name!r}, allowed values are 'auto', 'torch', 'numba'")
    return name


def advance(
    ctx: Context,
    st: RunState,
    backend: str,
    n: int,
    threads: int | None = None,
) -> None:
    """Advance every world of ``st`` by ``n`` steps with ``backend``."""
    global first_advance_epoch
    if backend == "numba":
        numba_cpu.run_steps(ctx, st, n, threads)
    else:
        for _ in range(n):
            torch_ref.step_once(ctx, st)
    if first_advance_epoch is None:
        first_advance_epoch = time.time()


#: Wall-clock time (``time.time()``) when this process finished its first call of :func:`advance`:
#: the benchmark's "time to first step".
first_advance_epoch: float | None = None
