"""The baselines' tables on held-out maps, with and without agent blocking: the planner and the lower
bound on every map family (docs/maps.md), or the moving task's shortest paths and leader-follower on
its map sets (docs/moving.md).

    python3 scripts/map_suite.py --n-maps 100 --out runs/suite
    python3 scripts/map_suite.py --task move --n-maps 100 --out runs/move
    python3 scripts/map_suite.py --run runs/dqn-shared --n-maps 100 --out runs/suite-dqn-shared
    python3 scripts/map_suite.py --policy assigned-path --blocking no --n-maps 100 --out runs/suite-ap

write ``<out>/<policy>-<set>[-blocking].json`` (the reports of ``swarmq evaluate --policy``) and
``<out>/table.md``; with ``--run DIR`` the trained run is evaluated greedily on every family
(``swarmq evaluate --run DIR --maps FAMILY``) instead of the planner.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from swarmq_torch.runs.evaluation import AGENT_NETWORKS, LOOP_WINDOW, evaluate_policy, evaluate_run
from swarmq_torch.sim.families import FAMILIES
from swarmq_torch.sim.moving import MOVE_SETS


def fmt(d) -> str:
    return f"{d['mean']:.3f}" if d["std"] is None else f"{d['mean']:.3f} ± {d['std']:.3f}"


FORM_COLUMNS = "| family | blocking | success | team steps | lower bound | team steps / bound (solved maps) | sum of costs | seconds |"
MOVE_COLUMNS = "| set | policy | blocking | success | makespan | sum of costs | deviation per step | max deviation | exact share | seconds |"


def form_row(name, blocking, rep, dt) -> str:
    ratio = [r["team_steps"] / r["lower_bound"] for r in rep["per_map"] if r["success_rate"] == 1]
    solved = f"{sum(ratio) / len(ratio):.3f} (max {max(ratio):.3f})" if ratio else "none solved"
    return (f"| {name} | {'yes' if blocking else 'no'} | {fmt(rep['success_rate'])} | "
            f"{fmt(rep['team_steps'])} | {fmt(rep['lower_bound'])} | {solved} | "
            f"{fmt(rep['sum_of_costs'])} | {dt:.1f} |")  # fmt: skip


def move_row(name, policy, blocking, rep, dt) -> str:
    return (f"| {name} | {policy} | {'yes' if blocking else 'no'} | {fmt(rep['success_rate'])} | "
            f"{fmt(rep['makespan'])} | {fmt(rep['sum_of_costs'])} | "
            f"{fmt(rep['formation_deviation'])} | {fmt(rep['max_deviation'])} | "
            f"{fmt(rep['exact_share'])} | {dt:.1f} |")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=["form", "move"], default="form")
    ap.add_argument("--n-maps", type=int, default=100, help="held-out maps per set")
    ap.add_argument("--sets", help="comma-separated names (default: every family, or every "
                    "moving-task set)")  # fmt: skip
    ap.add_argument("--blocking", choices=["both", "no", "yes"], default="both",
                    help="evaluate without agent blocking, with it, or both")  # fmt: skip
    ap.add_argument("--run", help="a trained run to evaluate on every family (task form)")
    ap.add_argument("--policy", help="task form: the baseline to run instead of the planner "
                    "(target-path, assigned-path, walled-path, planner-path)")  # fmt: skip
    ap.add_argument("--agent-networks", choices=AGENT_NETWORKS, default="own",
                    help="--run with one network per agent, on maps of another K: own (refused) | "
                    "cycle (agent k acts with network k mod K; swarmq evaluate's option)")  # fmt: skip
    ap.add_argument("--loop-escape", type=float, default=0.0,
                    help="--run with a path prior: swarmq evaluate's loop escape (0: off)")  # fmt: skip
    ap.add_argument("--loop-window", type=int, default=LOOP_WINDOW, help="swarmq evaluate's")
    ap.add_argument("--give-way", type=int, default=0,
                    help="--run acting on the action mask, with blocking: swarmq evaluate's "
                    "give-way patience (0: off)")  # fmt: skip
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = (
        args.sets.split(",") if args.sets else list(FAMILIES if args.task == "form" else MOVE_SETS)
    )
    policies = [args.policy or "planner"] if args.task == "form" else ["shortest", "leader"]
    if args.policy and (args.run or args.task != "form"):
        ap.error("--policy: a baseline of the form task, instead of --run")
    if (args.agent_networks != "own" or args.loop_escape or args.give_way) and not args.run:
        ap.error("--agent-networks, --loop-escape, --give-way: options of --run")
    if args.run and args.task != "form":
        ap.error("--run: the map families are of the form task")
    policies = ["run"] if args.run else policies
    cols = FORM_COLUMNS if args.task == "form" else MOVE_COLUMNS
    lines = [cols, "|" + "---|" * (cols.count("|") - 1)]
    for name in names:
        for blocking in {"both": (False, True), "no": (False,), "yes": (True,)}[args.blocking]:
            for policy in policies:
                t0 = time.perf_counter()
                if args.run:
                    rep = evaluate_run(args.run, name, args.n_maps, agent_blocking=blocking,
                                       agent_networks=args.agent_networks,
                                       loop_escape=args.loop_escape,
                                       loop_window=args.loop_window,
                                       give_way=args.give_way)  # fmt: skip
                    policy = rep["method"]
                else:
                    rep = evaluate_policy(policy, name, args.n_maps, agent_blocking=blocking,
                                          task=args.task)  # fmt: skip
                dt = time.perf_counter() - t0
                tag = f"{policy}-{name}" + ("-blocking" if blocking else "")
                (out / f"{tag}.json").write_text(json.dumps(rep, indent=2))
                if args.task == "form":
                    lines.append(form_row(name, blocking, rep, dt))
                else:
                    lines.append(move_row(name, policy, blocking, rep, dt))
                print(lines[-1], flush=True)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'table.md'}")


if __name__ == "__main__":
    main()
