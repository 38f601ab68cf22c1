"""The moving task's learner, ``sql-move``, against the leader-follower planner on held-out maps: a
route learned per map by K explorers, with SIE sharing and without, over several seeds
(docs/moving.md, "The learner").

    python3 scripts/move_learners.py --n-maps 100 --seeds 0,1,2,3,4 --out runs/move-learners

For every set, sharing rule and seed it writes ``<out>/sql-move-<sharing>-<set>-s<seed>.json`` (the
report of ``swarmq evaluate --task move --policy sql-move --seed S --route-sharing R``) and the
leader's ``<out>/leader-<set>.json``; ``<out>/table.md`` holds one row per set and rule: the mean
over seeds of each seed's mean (± the std over seeds), the leader's, and Welch's test of the
per-seed success and deviation of ``sie`` against ``none``.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from swarmq_torch.runs.evaluation import evaluate_policy
from swarmq_torch.sim.metrics import welch_t

METRICS = ("success_rate", "makespan", "formation_deviation", "sum_of_costs")
COLUMNS = ("| set | policy | seeds | success | makespan | x leader's makespan | deviation per step | "
           "sum of costs | seconds per seed |")  # fmt: skip


def over_seeds(reps: list[dict], key: str) -> tuple[float, float]:
    vals = [r[key]["mean"] for r in reps]
    return statistics.fmean(vals), (statistics.stdev(vals) if len(vals) > 1 else 0.0)


def row(name: str, policy: str, reps: list[dict], leader: dict) -> str:
    cells = {k: over_seeds(reps, k) for k in METRICS}
    ratio = [r["makespan"]["mean"] / leader["makespan"]["mean"] for r in reps]
    f = lambda k: f"{cells[k][0]:.3f} ± {cells[k][1]:.3f}"  # noqa: E731
    secs = statistics.fmean(r["wall_s"] for r in reps)
    return (f"| {name} | {policy} | {len(reps)} | {f('success_rate')} | {f('makespan')} | "
            f"{statistics.fmean(ratio):.3f} | {f('formation_deviation')} | {f('sum_of_costs')} | "
            f"{secs:.1f} |")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-maps", type=int, default=100, help="held-out maps per set")
    ap.add_argument("--sets", default="move-50-9,move-50-16,move-100-16")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--sharing", default="sie,none", help="comma-separated: sie, none")
    ap.add_argument("--episodes", type=int, help="route episodes per map (default: RouteConfig's)")
    ap.add_argument("--out", required=True, help="output folder (must not hold reports yet)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.glob("*.json")):
        ap.error(f"--out: {out} already holds reports; give a new folder")
    seeds = [int(s) for s in args.seeds.split(",")]
    lines = [COLUMNS, "|" + "---|" * (COLUMNS.count("|") - 1)]
    tests = []
    for name in args.sets.split(","):
        leader = evaluate_policy("leader", name, args.n_maps, task="move")
        (out / f"leader-{name}.json").write_text(json.dumps(leader, indent=2))
        lines.append(row(name, "leader", [leader], leader))
        print(lines[-1], flush=True)
        by_rule = {}
        for sharing in args.sharing.split(","):
            reps = []
            for s in seeds:
                rep = evaluate_policy("sql-move", name, args.n_maps, task="move",
                                      route={"seed": s, "sharing": sharing,
                                             **({"episodes": args.episodes} if args.episodes else {})})  # fmt: skip
                (out / f"sql-move-{sharing}-{name}-s{s}.json").write_text(json.dumps(rep, indent=2))
                reps.append(rep)
            by_rule[sharing] = reps
            lines.append(row(name, f"sql-move ({sharing})", reps, leader))
            print(lines[-1], flush=True)
        if {"sie", "none"} <= set(by_rule) and len(seeds) > 1:
            for k in ("success_rate", "formation_deviation", "makespan"):
                a = [r[k]["mean"] for r in by_rule["sie"]]
                b = [r[k]["mean"] for r in by_rule["none"]]
                tests.append(f"- {name}, {k}: sie {statistics.fmean(a):.3f} against none "
                             f"{statistics.fmean(b):.3f}, Welch p = {welch_t(a, b)['p']}")  # fmt: skip
    text = "\n".join(lines) + "\n\n" + "\n".join(tests) + "\n"
    (out / "table.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
