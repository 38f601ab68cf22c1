"""Would the deep loop be faster on the active agents' rows alone, and could it stay exact?

    python3 scripts/row_compaction.py --frames 1000000

An agent on its target is frozen: its rows of a sampled batch carry zero weight in the loss, and its
action is not used, so the learner and the policy could skip them. This measures (1) the share of
active rows in sampled batches along the default ``dqn-shared`` run (fused loop, 1 thread; the
run's own frames per second too), and (2) whether skipping rows keeps results bit for bit on this
machine: a linear layer's output rows on a subset of the rows against the same rows of the whole
batch (every subset size ``M`` from 1 to 1024), and a weight gradient ``g.T @ x`` with the zero
rows of ``g`` removed against the whole product. Prints one JSON line per part.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn.functional as F


def active_share(frames: int, every: int = 25_000) -> dict:
    from swarmq_torch.learn.deep.config import DQNConfig
    from swarmq_torch.learn.deep.loop import iterations
    from swarmq_torch.learn.deep.run import DeepRun

    run = DeepRun(DQNConfig(method="dqn-shared", threads=1, eval_maps=0, frames=frames))
    rows, due, t0 = [], every, time.perf_counter()
    for _ in iterations(run):
        if run.counters.frames >= due:
            due += every
            share = [float((~run.replay.sample()["terminated"]).float().mean()) for _ in range(20)]
            rows.append([run.counters.frames, round(sum(share) / len(share), 3)])
        if run.counters.frames >= frames:
            break
    wall = time.perf_counter() - t0
    return {"part": "active rows", "frames": run.counters.frames, "seconds": round(wall, 1),
            "frames_per_s": round(run.counters.frames / wall), "active_share": rows}  # fmt: skip


def invariance(threads: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    out = {"part": "row invariance", "threads": threads, "forward_mismatch_M": [],
           "weight_grad_equal": 0, "weight_grad_trials": 0}  # fmt: skip
    for fi, fo in ((410, 128), (128, 128), (128, 4)):
        w, b, x = torch.randn(fo, fi) * 0.05, torch.randn(fo), torch.randn(1024, fi)
        whole = F.linear(x, w, b)
        for M in range(1, 1025):
            idx = torch.randperm(1024)[:M].sort().values
            if not torch.equal(F.linear(x[idx], w, b), whole[idx]):
                out["forward_mismatch_M"].append(M)
    x = torch.randn(1024, 410)
    for trial in range(20):
        keep = torch.rand(1024) < 0.3 + 0.03 * trial
        g = torch.randn(1024, 128) * keep[:, None]
        out["weight_grad_trials"] += 1
        out["weight_grad_equal"] += int(torch.equal(g.t() @ x, g[keep].t() @ x[keep]))
    out["forward_mismatch_M"] = sorted(set(out["forward_mismatch_M"]))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_000_000)
    a = p.parse_args()
    for threads in (1, 2):
        print(json.dumps(invariance(threads)), flush=True)
    if a.frames > 0:
        print(json.dumps(active_share(a.frames)), flush=True)


if __name__ == "__main__":
    main()
