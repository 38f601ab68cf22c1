"""Tables over seeds from ``scripts/map_suite.py --run`` folders (one seed per argument).

    python3 scripts/seed_table.py runs/suite-haq1-s0 runs/suite-haq1-s1 ... [--blocking]
    python3 scripts/seed_table.py --rule dqn=runs/suite-dqn-s0,runs/suite-dqn-s1+runs/more-s1 \\
        --rule dqn-shared=... --rule dqn-sie=...

One seed may be spread over several folders joined by ``+`` (a family in two of them is refused).
Without ``--rule``: per family, the success of every seed, their mean ± std (over seeds), and per
seed the mean ratio of team steps to the lower bound over the maps it solved. With ``--rule``
(``NAME=SEED,SEED,...``, repeated): per family, each rule's success (with ``--metric solvable``,
over the maps agent blocking leaves solvable; with ``--metric ratio``, its team steps / bound on the
maps it solved) as mean ± std and seed count, and Welch's test of
every rule against ``dqn`` and ``dqn-shared`` where those rules are given (docs/dqn.md); a last row
does the same for each seed's mean over the families that every seed of every rule has.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import warnings
from pathlib import Path

from swarmq_torch.sim.families import FAMILIES
from swarmq_torch.sim.metrics import welch_t

#: The rules every other rule is tested against, where given.
BASELINES = ("dqn", "dqn-shared")


def family_reports(seed: str | Path, blocking: bool) -> dict[str, dict]:
    """``{family: report}`` of one seed: its folders' ``<method>-<family>[-blocking].json``."""
    out: dict[str, dict] = {}
    for folder in str(seed).split("+"):
        for f in sorted(Path(folder).glob("*.json")):
            rep = json.loads(f.read_text())
            if bool(rep.get("agent_blocking")) != blocking:
                continue
            name = str(rep["maps"])
            if name in out:
                raise SystemExit(f"seed {seed}: {name} is reported twice (in {f})")
            out[name] = rep
    return out


def mean_ratio(rep: dict) -> float | None:
    """Team steps over the bound, the mean over the maps solved (None: none solved)."""
    r = [m["team_steps"] / m["lower_bound"] for m in rep["per_map"] if m["success_rate"] == 1]
    return sum(r) / len(r) if r else None


def ratio(rep: dict) -> str:
    v = mean_ratio(rep)
    return "-" if v is None else f"{v:.2f}"


def _ordered(names) -> list[str]:
    order = {name: i for i, name in enumerate(FAMILIES)}
    return sorted(names, key=lambda n: (order.get(n.split(":")[0], len(order)), n))


def _successes(reps: list[dict], name: str) -> list[float]:
    return [r[name]["success_rate"]["mean"] for r in reps if name in r]


def _ratios(reps: list[dict], name: str, decimals: int | None = None) -> list[float]:
    """Per seed, the mean ratio of team steps to the bound over the maps it solved (seeds that
    solved none are left out), at full precision; ``decimals``: rounded first, as this script did
    before 2026-12-25's twenty-third session (to 2), so the tables made then can be read again."""
    vals = [v for r in reps if name in r and (v := mean_ratio(r[name])) is not None]
    return vals if decimals is None else [round(v, decimals) for v in vals]


def _solvable(reps: list[dict], name: str) -> list[float]:
    """Per seed, the success rate over the maps the rules leave solvable (with agent blocking, the
    report's ``success_rate_solvable``; without, every map); seeds with no solvable map are left out."""
    out = []
    for r in reps:
        rep = r.get(name)
        if rep is None:
            continue
        s = rep["success_rate_solvable"] if "success_rate_solvable" in rep else rep["success_rate"]
        if s and s.get("n", 1):  # None or n = 0: every map of the seed's set is unsolvable
            out.append(s["mean"])
    return out


#: What ``rule_table`` compares: ``{--metric: (per-seed values, what the table's cells are)}``.
METRICS = {"success": (_successes, "success"),
           "solvable": (_solvable, "success on the maps solvable under the world's rules"),
           "ratio": (_ratios, "team steps / bound on solved maps")}  # fmt: skip


def _mean_sd(succ: list[float]) -> str:
    sd = statistics.stdev(succ) if len(succ) > 1 else 0.0
    return f"{statistics.mean(succ):.3f} ± {sd:.3f}"


def table(folders: list, blocking: bool) -> str:
    reps = [family_reports(f, blocking) for f in folders]
    lines = ["| family | success per seed | mean ± std | team steps / bound on solved maps, per seed |",
             "|---|---|---|---|"]  # fmt: skip
    for name in _ordered(reps[0]):
        succ = _successes(reps, name)
        ratios = ", ".join(ratio(r[name]) for r in reps if name in r)
        lines.append(f"| {name} | {', '.join(f'{s:.2f}' for s in succ)} | {_mean_sd(succ)} | "
                     f"{ratios} |")  # fmt: skip
    return "\n".join(lines)


def welch_p(a: list[float], b: list[float]) -> str:
    """Welch's two-sided p as text: ``equal`` where both are constant and equal, ``-`` where a side
    has under 2 seeds."""
    if len(a) < 2 or len(b) < 2:
        return "-"
    if len(set(a)) == 1 and set(a) == set(b):
        return "equal"
    with warnings.catch_warnings():  # scipy warns when a side is (nearly) constant
        warnings.simplefilter("ignore", RuntimeWarning)
        p = welch_t(a, b)["p"]
    return "-" if p is None else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def rule_table(rules: dict[str, list], blocking: bool, metric: str = "success",
               against: tuple[str, ...] = BASELINES, families: tuple[str, ...] = (),
               ratio_decimals: int | None = None) -> str:  # fmt: skip
    """Per family: each rule's ``metric`` (``METRICS``: mean ± std over its seeds, n), then Welch's
    p of every other rule against each baseline rule given (``against``, in order; two baselines
    are tested once, the earlier against the later). ``families``: only those (their sets, as
    ``maze`` for ``maze:validation``), in the rows and in the mean; () for all.
    ``ratio_decimals``: see :func:`_ratios`."""
    values = METRICS[metric][0]
    if metric == "ratio" and ratio_decimals is not None:
        values = functools.partial(_ratios, decimals=ratio_decimals)
    reps = {rule: [family_reports(s, blocking) for s in seeds] for rule, seeds in rules.items()}
    bases = [b for b in against if b in rules]
    later = lambda r, b: r in bases and bases.index(r) > bases.index(b)  # noqa: E731
    tests = [(r, b) for b in bases for r in rules if r != b and not later(r, b)]
    head = [f"`{r}`" for r in rules] + [f"p, `{r}` vs `{b}`" for r, b in tests]
    lines = ["| family | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    names = _ordered({n for rs in reps.values() for r in rs for n in r
                      if not families or n.split(":")[0] in families})  # fmt: skip
    for name in names:
        succ = {rule: values(rs, name) for rule, rs in reps.items()}
        cells = [f"{_mean_sd(s)} ({len(s)})" if s else "n/a" for s in succ.values()]
        cells += [welch_p(succ[r], succ[b]) for r, b in tests]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    common = [n for n in names if all(len(values(rs, n)) == len(rs) for rs in reps.values())]
    if len(common) > 1:
        # Per seed, the mean over the families every seed of every rule has.
        avg = {rule: [statistics.mean(values([r], n)[0] for n in common) for r in rs]
               for rule, rs in reps.items()}  # fmt: skip
        cells = [f"{_mean_sd(s)} ({len(s)})" for s in avg.values()]
        cells += [welch_p(avg[r], avg[b]) for r, b in tests]
        lines.append(f"| mean of {len(common)} families | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_map_table(rules: dict[str, list], blocking: bool) -> str:
    """Per family and map (its index in the family's set): each rule's seeds that solved it and
    their mean team steps / bound, with the range over those seeds."""
    reps = {rule: [family_reports(s, blocking) for s in seeds] for rule, seeds in rules.items()}
    lines = ["| family | map | " + " | ".join(f"`{r}`" for r in rules) + " |",
             "|---|---|" + "---|" * len(rules)]  # fmt: skip
    for name in _ordered({n for rs in reps.values() for r in rs for n in r}):
        rows = [m for rs in reps.values() for r in rs if name in r for m in r[name]["per_map"]]
        if any("map" not in m for m in rows):
            raise SystemExit(f"--per-map: a report of {name} has per-map rows without a map index")
        maps = sorted({m["map"] for m in rows})
        for i in maps:
            cells = []
            for rs in reps.values():
                rows = [m for r in rs if name in r for m in r[name]["per_map"] if m["map"] == i]
                got = [m["team_steps"] / m["lower_bound"] for m in rows if m["success_rate"] == 1]
                span = f" ({min(got):.2f}-{max(got):.2f})" if len(got) > 1 else ""
                cells.append(f"{len(got)}/{len(rows)}" +
                             (f", {statistics.mean(got):.2f} x{span}" if got else ""))  # fmt: skip
            lines.append(f"| {name} | {i} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _rule(text: str) -> tuple[str, list[str]]:
    name, sep, seeds = text.partition("=")
    if not sep or not name or not seeds:
        raise argparse.ArgumentTypeError(f"--rule: got {text!r}, expected NAME=SEED,SEED,...")
    return name, seeds.split(",")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="*", help="one seed each (FOLDER or FOLDER+FOLDER)")
    p.add_argument("--rule", action="append", type=_rule, default=[],
                   help="NAME=SEED,SEED,...: a method's seeds, for the comparison table")  # fmt: skip
    p.add_argument("--blocking", action="store_true", help="the agent-blocking reports")
    p.add_argument("--metric", choices=list(METRICS), default="success",
                   help="with --rule: what the rules are compared on")  # fmt: skip
    p.add_argument("--per-map", action="store_true",
                   help="with --rule: per map, the seeds that solved it and their team steps / "
                   "bound")  # fmt: skip
    p.add_argument("--families", type=lambda t: tuple(t.split(",")), default=(),
                   help="with --rule: only these families (comma-separated), in the rows and the "
                   "mean")  # fmt: skip
    p.add_argument("--against", action="append", metavar="RULE",
                   help="with --rule: a rule every other is tested against (repeatable; default: "
                   + " and ".join(BASELINES) + ")")  # fmt: skip
    p.add_argument("--ratio-decimals", type=int, choices=range(0, 7), default=None,
                   help="with --metric ratio: round each seed's ratio to this many decimals "
                   "before the mean and the test, as the script did (2) before 2026-12-25's "
                   "twenty-third session; default: full precision")  # fmt: skip
    a = p.parse_args()
    if bool(a.folders) == bool(a.rule):
        p.error("give seed folders or --rule, one of the two")
    if a.per_map and not a.rule:
        p.error("--per-map: a reading of --rule")
    if a.ratio_decimals is not None and (a.metric != "ratio" or a.per_map or not a.rule):
        p.error("--ratio-decimals: a reading of --rule with --metric ratio")
    if a.rule:
        missing = [r for r in a.against or () if r not in dict(a.rule)]
        if missing:
            p.error(f"--against: {', '.join(missing)} is not a --rule")
        if a.per_map:
            print(per_map_table(dict(a.rule), a.blocking))
        else:
            print(rule_table(dict(a.rule), a.blocking, a.metric, tuple(a.against or BASELINES),
                             a.families, a.ratio_decimals))  # fmt: skip
    else:
        print(table(a.folders, a.blocking))


if __name__ == "__main__":
    main()
