"""How much faster are the value network's products in bfloat16 on this CPU?

    python3 scripts/bf16_products.py --threads 1 --repeats 100

One update's worth of the default MLP (410-128-128-4) through ``mlp_forward``, the fused loop's
forward: a forward and backward pass on the online network, and two forward passes without
gradients (the target network and the double-DQN pick), in float32 and with ``hidden=bfloat16``
(``DQNConfig.precision``). Two shapes: the shared network on 1024 agent rows (``dqn-shared``), and
16 per-agent networks each on every one of the 1024 rows (``dqn-sie``'s every-network pass).
Prints one JSON line per shape: milliseconds per update in each precision and their ratio, measured
alternately in one process after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from swarmq_torch.learn.deep.networks import mlp_forward

SIZES = (410, 128, 128, 4)


def _layers(n_networks: int | None) -> list:
    g = torch.Generator().manual_seed(0)
    lead = () if n_networks is None else (n_networks,)
    return [(torch.randn(*lead, o, i, generator=g).mul_(i**-0.5).requires_grad_(),
             torch.zeros(*lead, o).requires_grad_()) for i, o in zip(SIZES[:-1], SIZES[1:])]  # fmt: skip


def _update(layers, shared: bool, x: torch.Tensor, every: bool, hidden) -> None:
    mlp_forward(layers, shared, x, every=every, hidden=hidden).square().mean().backward()
    with torch.no_grad():
        mlp_forward(layers, shared, x, every=every, hidden=hidden)
        mlp_forward(layers, shared, x, every=every, hidden=hidden)


def measure(shape: str, repeats: int) -> dict:
    shared = shape == "shared"
    K = 16
    layers = _layers(None if shared else K)
    rows = 1024 if shared else 1024 // K  # every-network: 64 transitions x 16 agents, each net
    x = (torch.rand(rows, 1 if shared else K, SIZES[0]) < 0.05).float()
    kinds = {"float32": None, "bfloat16": torch.bfloat16}
    secs = dict.fromkeys(kinds, 0.0)
    for h in kinds.values():
        for _ in range(5):
            _update(layers, shared, x, not shared, h)
    for _ in range(repeats):
        for name, h in kinds.items():
            t = time.perf_counter()
            _update(layers, shared, x, not shared, h)
            secs[name] += time.perf_counter() - t
    ms = {k: 1e3 * v / repeats for k, v in secs.items()}
    return {"shape": shape, "threads": torch.get_num_threads(),
            "ms_per_update": {k: round(v, 3) for k, v in ms.items()},
            "float32_over_bfloat16": round(ms["float32"] / ms["bfloat16"], 2)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--repeats", type=int, default=100, help="timed updates per precision")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for shape in ("shared", "every-network"):
        print(json.dumps(measure(shape, args.repeats)), flush=True)


if __name__ == "__main__":
    main()
