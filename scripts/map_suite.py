"""The map-family suite's baseline table: the planner and the lower bound on the held-out maps of
every family, with and without agent blocking (docs/maps.md quotes its output).

    python3 scripts/map_suite.py --n-maps 100 --out runs/suite

writes ``runs/suite/planner-<family>[-blocking].json`` (the reports of ``swarmq evaluate --policy
planner``) and ``runs/suite/planner.md`` (the table).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from swarmq_torch.runs.evaluation import evaluate_policy
from swarmq_torch.sim.families import FAMILIES


def fmt(d) -> str:
    return f"{d['mean']:.3f}" if d["std"] is None else f"{d['mean']:.3f} ± {d['std']:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-maps", type=int, default=100, help="held-out maps per family")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated names")
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| family | blocking | success | team steps | lower bound | team steps / bound | "
             "sum of costs | seconds |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name in args.families.split(","):
        for blocking in (False, True):
            t0 = time.perf_counter()
            rep = evaluate_policy("planner", name, args.n_maps, agent_blocking=blocking)
            dt = time.perf_counter() - t0
            tag = f"planner-{name}" + ("-blocking" if blocking else "")
            (out / f"{tag}.json").write_text(json.dumps(rep, indent=2))
            ratio = [r["team_steps"] / r["lower_bound"] for r in rep["per_map"]]
            lines.append(f"| {name} | {'yes' if blocking else 'no'} | {fmt(rep['success_rate'])} | "
                         f"{fmt(rep['team_steps'])} | {fmt(rep['lower_bound'])} | "
                         f"{sum(ratio) / len(ratio):.3f} (max {max(ratio):.3f}) | "
                         f"{fmt(rep['sum_of_costs'])} | {dt:.1f} |")  # fmt: skip
            print(lines[-1], flush=True)
    (out / "planner.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'planner.md'}")


if __name__ == "__main__":
    main()
