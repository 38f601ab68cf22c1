"""The fused kernel now against the kernel of an earlier commit: cold compile time and throughput.

    python3 scripts/kernel_ab.py --rev 06222de      # the last commit with numba's parallel=True kernel

Each kernel's cold compile is timed in its own process with an empty numba cache (one step of a tiny
run). Throughput: both kernels in one process, alternating, on the paper's map (SQL, epsilon 1), for
B = 10 and 100 worlds and 1 and 2 threads, twice each; agent-steps per second. Used by
docs/benchmarks.md ("Start-up").
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_then(rev: str):
    """The kernel module of commit ``rev``, importable next to the current package."""
    path = "swarmq_torch/learn/tabular/numba_cpu.py"
    old = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{rev}:{path}"]).returncode
    if old:  # before the layered layout
        path = "swarmq_torch/backends/numba_cpu.py"
    src = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    src = src.replace("from .state import", "from swarmq_torch.learn.tabular.state import")
    folder = Path(tempfile.gettempdir()) / f"swarmq-kernel-{rev}"
    folder.mkdir(exist_ok=True)
    path = folder / "kernel_then.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("kernel_then", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def kernel(which: str, rev: str):
    if which == "now":
        from swarmq_torch.learn.tabular import numba_cpu

        return numba_cpu
    return load_then(rev)


def setup(B: int, episodes: int = 100_000):
    from swarmq_torch import TrainConfig
    from swarmq_torch.learn.tabular.build import build_run

    world = {} if B else {"width": 4, "height": 4, "agents": 1}
    cfg = TrainConfig.from_dict({"method": "sql", "trials": max(B, 1), "episodes": episodes,
                                 "eps_decay": 0.0, "task": {"world": world}})  # fmt: skip
    run = build_run(cfg, device="cpu")
    return run.ctx, run.st


def compile_seconds(which: str, rev: str) -> float:
    """(child) The first call of the kernel, with the cache this process was given (empty)."""
    mod = kernel(which, rev)
    ctx, st = setup(0, episodes=1)
    t0 = time.perf_counter()
    mod.run_steps(ctx, st, 1, 1)
    return time.perf_counter() - t0


def main(rev: str) -> dict:
    out = {"rev": rev, "compile_s": {}, "agent_steps_per_s": []}
    for which in ("then", "now"):
        env = {**os.environ, "NUMBA_CACHE_DIR": tempfile.mkdtemp(prefix="swarmq-ab-")}
        p = subprocess.run(
            [sys.executable, __file__, "--rev", rev, "--compile", which],
            env=env, capture_output=True, text=True, timeout=1800, check=True,
        )  # fmt: skip
        out["compile_s"][which] = float(p.stdout.strip().splitlines()[-1])
        print(f"cold compile, {which}: {out['compile_s'][which]:.1f} s", flush=True)
    mods = {w: kernel(w, rev) for w in ("then", "now")}
    for B in (10, 100):
        for _ in range(2):
            for which, mod in mods.items():
                for threads in (1, 2):
                    ctx, st = setup(B)
                    mod.run_steps(ctx, st, 100, threads)  # compiled (or loaded) before the clock
                    t0, n = time.perf_counter(), 0
                    while time.perf_counter() - t0 < 2.0:
                        n += mod.run_steps(ctx, st, 2048, threads)
                    rate = n / (time.perf_counter() - t0)
                    row = {
                        "kernel": which,
                        "worlds": B,
                        "threads": threads,
                        "agent_steps_per_s": rate,
                    }
                    out["agent_steps_per_s"].append(row)
                    print(f"{which} B={B} threads={threads}: {rate / 1e6:.1f} M/s", flush=True)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", required=True, help="the earlier commit")
    ap.add_argument("--compile", choices=["then", "now"], help=argparse.SUPPRESS)
    ap.add_argument("--out", help="also write the result as JSON here")
    a = ap.parse_args()
    if a.compile:
        print(compile_seconds(a.compile, a.rev))
    else:
        res = main(a.rev)
        if a.out:
            Path(a.out).write_text(json.dumps(res, indent=2))
