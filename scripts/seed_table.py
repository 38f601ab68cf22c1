"""One table over seeds from ``scripts/map_suite.py --run`` folders (one folder per seed).

    python3 scripts/seed_table.py runs/suite-haq1-s0 runs/suite-haq1-s1 ... [--blocking]

Per family: the success of every seed, their mean ± std (over seeds), and per seed the mean ratio of
team steps to the lower bound over the maps it solved (docs/dqn.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from swarmq_torch.sim.families import FAMILIES


def family_reports(folder: Path, blocking: bool) -> dict[str, dict]:
    """``{family: report}`` of one suite folder (its ``<method>-<family>[-blocking].json``)."""
    out = {}
    for f in sorted(folder.glob("*.json")):
        rep = json.loads(f.read_text())
        if bool(rep.get("agent_blocking")) != blocking:
            continue
        out[str(rep["maps"])] = rep
    return out


def ratio(rep: dict) -> str:
    r = [m["team_steps"] / m["lower_bound"] for m in rep["per_map"] if m["success_rate"] == 1]
    return f"{sum(r) / len(r):.2f}" if r else "-"


def table(folders: list[Path], blocking: bool) -> str:
    reps = [family_reports(f, blocking) for f in folders]
    lines = ["| family | success per seed | mean ± std | team steps / bound on solved maps, per seed |",
             "|---|---|---|---|"]  # fmt: skip
    order = {name: i for i, name in enumerate(FAMILIES)}
    for name in sorted(reps[0], key=lambda n: (order.get(n.split(":")[0], len(order)), n)):
        got = [r[name] for r in reps if name in r]
        succ = [g["success_rate"]["mean"] for g in got]
        sd = statistics.stdev(succ) if len(succ) > 1 else 0.0
        lines.append(f"| {name} | {', '.join(f'{s:.2f}' for s in succ)} | "
                     f"{statistics.mean(succ):.3f} ± {sd:.3f} | "
                     f"{', '.join(ratio(g) for g in got)} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--blocking", action="store_true", help="the agent-blocking reports")
    a = p.parse_args()
    print(table(a.folders, a.blocking))


if __name__ == "__main__":
    main()
