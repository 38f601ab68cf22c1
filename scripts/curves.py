"""Learning curves of deep runs grouped by rule: training success per frame bin, mean ± std over
the rule's seeds (from each run's ``episodes.csv``).

    python3 scripts/curves.py --rule dqn=runs/a-s0,runs/a-s1 --rule dqn-sie=runs/b-s0,runs/b-s1 \\
        --bin 20000 --out docs/figures/curves.png   # --ranges: mean (min-max) over seeds

Prints a Markdown table (success per bin, per rule) and, with ``--out``, draws the figure.
An episode counts in the bin of the frame count at which it ended. A run given as a CSV file
instead of a folder is read as it is (``runs/a-s0/mix_episodes.csv``: the episodes of a run's
second pool, ``DQNConfig.mix``, in that pool's own frames).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path


def episodes_file(run: str | Path) -> Path:
    """The episodes table of ``run``: a run folder's ``episodes.csv``, or the CSV file given."""
    p = Path(run)
    return p if p.suffix == ".csv" else p / "episodes.csv"


def binned_success(run: str | Path, width: int) -> dict[int, float]:
    """``{bin end frame: success rate of the episodes that ended in that bin}`` of one run."""
    sums: dict[int, list[int]] = {}
    with open(episodes_file(run), newline="") as f:
        for row in csv.DictReader(f):
            end = -(-int(row["frames"]) // width) * width
            sums.setdefault(end, []).append(int(row["success"]))
    return {b: sum(v) / len(v) for b, v in sorted(sums.items())}


def rule_curves(rules: dict[str, list[str]], width: int) -> dict[str, dict[int, tuple]]:
    """``{rule: {bin: (mean, std, n seeds, min, max)}}`` over the bins every seed of the rule
    reached."""
    out = {}
    for rule, runs in rules.items():
        per = [binned_success(r, width) for r in runs]
        bins = sorted(set.intersection(*(set(p) for p in per)))
        out[rule] = {}
        for b in bins:
            v = [p[b] for p in per]
            sd = statistics.stdev(v) if len(v) > 1 else 0.0
            out[rule][b] = (statistics.mean(v), sd, len(v), min(v), max(v))
    return out


def table(curves: dict[str, dict[int, tuple]], every: int = 1, ranges: bool = False) -> str:
    """Markdown: per bin, each rule's mean ± std, or with ``ranges`` its mean (min-max) over seeds
    to 3 decimals."""
    bins = sorted({b for c in curves.values() for b in c})[::every]
    lines = ["| frames | " + " | ".join(f"`{r}`" for r in curves) + " |",
             "|---|" + "---|" * len(curves)]  # fmt: skip
    for b in bins:
        cells = [("-" if b not in c else f"{c[b][0]:.3f} ({c[b][3]:.3f}-{c[b][4]:.3f})" if ranges
                  else f"{c[b][0]:.2f} ± {c[b][1]:.2f}") for c in curves.values()]  # fmt: skip
        lines.append(f"| {b:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: ``summary.json`` readings of ``--summary``: (label, path of keys).
SUMMARY = (("held-out success", ("heldout", "success_rate", "mean")),
           ("held-out team steps", ("heldout", "team_steps", "mean")),
           ("training s", ("wall_seconds_this_session",)), ("learner s", ("learn_seconds",)))  # fmt: skip


def summary_table(rules: dict[str, list[str]]) -> str:
    """Markdown: each rule's per-seed values of :data:`SUMMARY` from its runs' ``summary.json``,
    their mean, and Welch's p against the first rule (needs scipy)."""
    from scipy.stats import ttest_ind

    vals = {}
    for rule, runs in rules.items():
        missing = [r for r in runs if not (Path(r) / "summary.json").is_file()]
        if missing:
            raise SystemExit(f"--summary: {', '.join(missing)} has no summary.json (unfinished?)")
        sums = [json.loads((Path(r) / "summary.json").read_text()) for r in runs]
        for label, keys in SUMMARY:
            vals[rule, label] = [_dig(x, keys) for x in sums]
    first = next(iter(rules))
    lines = ["| reading | rule | per seed | mean | Welch p against `" + first + "` |",
             "|---|---|---|---|---|"]  # fmt: skip
    for label, _ in SUMMARY:
        for rule in rules:
            v, ref = vals[rule, label], vals[first, label]
            p = "-" if rule == first or min(len(v), len(ref)) < 2 else (
                f"{ttest_ind(ref, v, equal_var=False).pvalue:.3f}")  # fmt: skip
            per = ", ".join(f"{x:.3f}" if x < 10 else f"{x:.0f}" for x in v)
            lines.append(f"| {label} | `{rule}` | {per} | {statistics.mean(v):.3f} | {p} |")
    return "\n".join(lines)


def pace(run: str | Path, width: int, threshold: float) -> tuple[float, int | None]:
    """``(area, first)`` of one run: its mean training success over the bins of its frames (a bin
    in which no episode ended counts 0: no world was solved there), and the end frame of the first
    bin at ``threshold`` or more (None: never)."""
    ends = range(width, _last_bin(run, width) + 1, width)
    got = binned_success(run, width)
    curve = [got.get(b, 0.0) for b in ends]
    first = next((b for b, v in zip(ends, curve) if v >= threshold), None)
    return statistics.mean(curve), first


def pace_table(rules: dict[str, list[str]], width: int, threshold: float) -> str:
    """Markdown: per rule, each seed's :func:`pace` (a run that never reaches ``threshold`` counts
    its last bin's end), the means, and Welch's p against the first rule (needs scipy)."""
    from scipy.stats import ttest_ind

    vals = {}
    for rule, runs in rules.items():
        per = [pace(r, width, threshold) for r in runs]
        never = [_last_bin(r, width) for r in runs]
        vals[rule] = ([a for a, _ in per], [f or e for (_, f), e in zip(per, never)])
    first = next(iter(rules))
    lines = [f"| rule | area per seed | mean | p | frames to {threshold} per seed | mean | p |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for rule, (area, frames) in vals.items():
        ps = ["-", "-"] if rule == first else [
            f"{ttest_ind(ref, v, equal_var=False).pvalue:.3f}"
            for ref, v in zip(vals[first], (area, frames))]  # fmt: skip
        lines.append(f"| `{rule}` | {', '.join(f'{a:.3f}' for a in area)} | "
                     f"{statistics.mean(area):.3f} | {ps[0]} | {', '.join(f'{f:,}' for f in frames)} | "
                     f"{statistics.mean(frames):,.0f} | {ps[1]} |")  # fmt: skip
    return "\n".join(lines)


def _last_bin(run: str | Path, width: int) -> int:
    """The end frame of the last bin of a run's ``frames`` (its ``config.json``)."""
    frames = int(json.loads((Path(run) / "config.json").read_text())["frames"])
    return -(-frames // width) * width


def _dig(d: dict, keys: tuple) -> float:
    for k in keys:
        d = d[k]
    return float(d)


def draw(curves: dict[str, dict[int, tuple]], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for rule, c in curves.items():
        x = list(c)
        m = [c[b][0] for b in x]
        s = [c[b][1] for b in x]
        n = max(v[2] for v in c.values())
        ax.plot(x, m, label=f"{rule} ({n} seeds)")
        ax.fill_between(x, [a - d for a, d in zip(m, s)], [a + d for a, d in zip(m, s)], alpha=0.2)
    ax.set_xlabel("frames (world steps)")
    ax.set_ylabel("training success (episodes ending in the bin)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _rule(text: str) -> tuple[str, list[str]]:
    name, sep, runs = text.partition("=")
    if not sep or not name or not runs:
        raise argparse.ArgumentTypeError(f"--rule: got {text!r}, expected NAME=RUN,RUN,...")
    return name, runs.split(",")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rule", action="append", type=_rule, required=True,
                   help="NAME=RUN,RUN,...: a rule's run folders (one per seed)")  # fmt: skip
    p.add_argument("--bin", type=int, default=20_000, help="frames per bin")
    p.add_argument("--every", type=int, default=1, help="print every N-th bin")
    p.add_argument("--ranges", action="store_true", help="mean (min-max) over seeds, not ± std")
    p.add_argument("--summary", action="store_true",
                   help="also: held-out success, team steps and seconds from each summary.json")  # fmt: skip
    p.add_argument("--pace", type=float, metavar="THRESHOLD",
                   help="also: per seed, the mean success over the run's bins and the frames to the "
                   "first bin at THRESHOLD, with Welch's p against the first rule")  # fmt: skip
    p.add_argument("--title", default="training success over frames")
    p.add_argument("--out", type=Path, help="PNG to draw")
    a = p.parse_args()
    if a.bin < 1 or a.every < 1:
        p.error("--bin and --every must be >= 1")
    missing = [r for _, runs in a.rule for r in runs if not episodes_file(r).is_file()]
    if missing:
        p.error(f"--rule: {', '.join(missing)} has no episodes table (not a run folder?)")
    if a.pace is not None:
        if not 0 < a.pace <= 1:
            p.error(f"--pace: a training success in (0, 1], got {a.pace}")
        missing = [r for _, runs in a.rule for r in runs if not (Path(r) / "config.json").is_file()]
        if missing:
            p.error(f"--pace: {', '.join(missing)} has no config.json (its frames)")
    curves = rule_curves(dict(a.rule), a.bin)
    print(table(curves, a.every, a.ranges))
    if a.summary:
        print()
        print(summary_table(dict(a.rule)))
    if a.pace is not None:
        print()
        print(pace_table(dict(a.rule), a.bin, a.pace))
    if a.out:
        draw(curves, a.out, a.title)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
