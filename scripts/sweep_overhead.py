"""The overhead of running a cell as a Ray task against a direct ``train`` call (docs/sweeps.md).

    python3 scripts/sweep_overhead.py --out runs/overhead

For a small cell and a paper-scale cell: the wall time of ``train(cfg, out=...)`` in this process, and of
the same cell as a one-cell sweep on a local Ray cluster (``ray.init`` timed apart).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import ray

from swarmq_torch import TrainConfig, train
from swarmq_torch.study.sweep import execute, make_cells

CELLS = {
    "small (12 x 12, 4 agents, sql-sie, 2 trials x 200 episodes)": {
        "method": "sql-sie", "trials": 2, "episodes": 200, "max_steps": 120, "roi_episodes": 100,
        "world": {"width": 12, "height": 12, "agents": 4, "roi_size": 4, "base_size": 4},
    },
    "paper scale (50 x 50, 16 agents, sql-sie, 10 trials x 10 000 episodes)": {"method": "sql-sie"},
}  # fmt: skip


def main(out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    result = {"ray_init_s": time.perf_counter() - t0, "cells": {}}
    for name, d in CELLS.items():
        d = {**d, "threads": 1}
        train(TrainConfig.from_dict({**d, "episodes": 2}))  # the kernel loaded, in both cases
        shutil.rmtree(out / "direct", ignore_errors=True)
        t = time.perf_counter()
        train(TrainConfig.from_dict(d), out=out / "direct")
        direct = time.perf_counter() - t
        shutil.rmtree(out / "ray", ignore_errors=True)
        cells = make_cells(TrainConfig.from_dict(d).to_dict(), [{}], out / "ray")
        t = time.perf_counter()
        rows = execute(cells, out / "ray", [], engine="ray", quiet=True)
        on_ray = time.perf_counter() - t
        assert rows[0]["status"] == "done", rows[0]
        result["cells"][name] = {"direct_s": direct, "ray_s": on_ray, "overhead_s": on_ray - direct}
        print(name, json.dumps(result["cells"][name]), flush=True)
    ray.shutdown()
    (out / "overhead.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/overhead")
    print(json.dumps(main(Path(p.parse_args().out)), indent=2))
