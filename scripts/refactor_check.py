"""Does a change keep the deep loop's outputs identical? Save the state of short fused runs before
it, check them after: every floating tensor of the run's state (networks, target networks, Adam)
must be equal bit for bit.

    python3 scripts/refactor_check.py save --first-layer sparse --out /tmp/before.pt
    ... change the code ...
    python3 scripts/refactor_check.py check --first-layer sparse --out /tmp/before.pt

Each method's bench config (``swarmq_torch.bench.deep.deep_config``: the default task, 32 worlds,
4 updates of 64 world transitions per collection), 6 collections after 256 frames, at 1 and 2
torch threads: 24 updates on the shapes of a real run, which the tiny test configs do not reach.
Bit-exact on one machine only (torch's CPU kernels differ between processors).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

METHODS = ("dqn", "dqn-sie", "dqn-se", "dqn-sie-target", "dqn-shared")


def run_states(first_layer: str, methods=METHODS, collections: int = 6) -> dict:
    from swarmq_torch.bench.deep import deep_config
    from swarmq_torch.learn.deep.loop import iterations
    from swarmq_torch.learn.deep.run import DeepRun

    out = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for method in methods:
            cfg = deep_config(method, "fused", threads, {"first_layer": first_layer,
                              "learning_starts": 256, "task.maps.n_train": 4})  # fmt: skip
            run = DeepRun(cfg)
            it = iterations(run)
            for _ in range(collections):
                next(it)
            out[f"{method}@{threads}"] = _floats(run.state_dict())
            run.close()
    return out


def _floats(d, prefix: str = "") -> dict:
    if isinstance(d, dict):
        return {k: v for key, sub in d.items() for k, v in _floats(sub, f"{prefix}/{key}").items()}
    if isinstance(d, torch.Tensor) and d.is_floating_point():
        return {prefix: d.clone()}
    return {}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=["save", "check"])
    ap.add_argument("--first-layer", default="dense", choices=["dense", "sparse"])
    ap.add_argument("--out", required=True, help="the file of the states saved before the change")
    a = ap.parse_args(argv)
    if a.action == "check" and not Path(a.out).is_file():
        ap.error(f"--out: {a.out} is not a file of saved states (run 'save' on the code before)")
    if a.action == "save" and Path(a.out).exists():
        ap.error(f"--out: {a.out} exists; saving would overwrite the states of an earlier save")
    now = run_states(a.first_layer)
    if a.action == "save":
        torch.save(now, a.out)
        print(f"saved {len(now)} runs to {a.out}")
        return 0
    before = torch.load(a.out, weights_only=True)
    if not isinstance(before, dict) or set(before) != set(now):
        ap.error(f"--out: {a.out} holds other runs than these ({sorted(now)}); saved with "
                 "another --first-layer or another version of this script?")  # fmt: skip
    bad = 0
    for key, tensors in now.items():
        differ = [k for k in tensors
                  if k not in before[key] or not torch.equal(tensors[k], before[key][k])]  # fmt: skip
        bad += bool(differ)
        print(f"{key}: " + ("equal" if not differ else f"{len(differ)} of {len(tensors)} differ"))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
