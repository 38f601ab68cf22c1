"""A cold start that does not wait for the compiler.

On a machine whose numba cache is empty, compiling the fused kernel takes several seconds (see
docs/benchmarks.md). With ``backend="auto"`` a run then starts at once on the torch reference while a
child process compiles the kernel into numba's cache; at the next batch boundary after the compile has
finished, the run switches to the kernel (loaded from the cache). The backends are equal step for step
and share one run state, so the results are bit-identical to a run on either backend alone (tested).

A child holds an exclusive lock while it compiles, so runs started meanwhile wait for the same compile
instead of starting their own; a run that ends first leaves its compile to finish, so the next run
starts warm.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from swarmq_torch.learn.tabular import numba_cpu

#: The child's command (``python -m`` would import this module twice).
COMPILE_CMD = "from swarmq_torch.learn.tabular.warmup import compile_now; compile_now()"
#: Set to "0" to compile in the foreground as before (e.g. to time the compile itself).
ENV_FLAG = "SWARMQ_BACKGROUND_COMPILE"


def kernel_cached() -> bool:
    """Whether the kernel is compiled in this process or in numba's cache for this CPU."""
    k = numba_cpu.run_chunk
    if k.overloads:
        return True
    try:
        magic = k.targetctx.codegen().magic_tuple()
        return any(key[1] == magic for key in k._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - numba internals moved: behave as if warm (compile inline)
        return True


def _lock_path() -> Path:
    where = os.environ.get("NUMBA_CACHE_DIR") or str(Path(numba_cpu.__file__).parent)
    tag = hashlib.sha256(where.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"swarmq-numba-compile-{tag}.lock"


def compile_in_progress() -> bool:
    import fcntl

    try:
        fd = os.open(_lock_path(), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


class BackendSwitch:
    """The backend a run uses now: ``torch`` while the kernel compiles in the background, then
    ``numba``; or ``target`` from the start when no background compile is needed."""

    def __init__(self, target: str, auto: bool):
        self.target = self.current = self.started_on = target
        self.proc: subprocess.Popen | None = None
        self.waiting = False
        self.switched_at_episode: int | None = None
        enabled = os.environ.get(ENV_FLAG, "1") != "0"
        if target != "numba" or not auto or not enabled or kernel_cached():
            return
        self.current = self.started_on = "torch"
        if compile_in_progress():
            self.waiting = True
        else:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", COMPILE_CMD],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,  # a Ctrl-C of the run does not kill the compile
            )

    @property
    def background(self) -> bool:
        return self.current != self.target

    def poll(self) -> str:
        """The backend to use now."""
        if not self.background:
            return self.current
        done = self.proc.poll() is not None if self.proc is not None else not compile_in_progress()
        if done:
            self.current = self.target  # compiled: loads from the cache (or compiles inline)
        return self.current

    def maybe_switch(self, collector, chunk_steps: int) -> None:
        """Switch ``collector`` to the kernel once it is ready (between batches only)."""
        if self.background and self.poll() == self.target:
            collector.backend, collector.chunk = self.target, chunk_steps
            self.switched_at_episode = int(collector.state.ep.min())


def compile_now() -> None:
    """Compile (or load) the kernel by running it once on a tiny world, under the compile lock."""
    import fcntl

    fd = os.open(_lock_path(), os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        from swarmq_torch.learn.tabular.build import build_run
        from swarmq_torch.learn.tabular.config import TrainConfig

        tiny = {"max_steps": 2, "world": {"width": 4, "height": 4, "agents": 1}}
        run = build_run(
            TrainConfig.from_dict({"method": "sql", "trials": 1, "episodes": 1, "task": tiny})
        )
        numba_cpu.run_steps(run.ctx, run.st, 1, threads=1)
    finally:
        os.close(fd)


if __name__ == "__main__":
    compile_now()
