"""Reports of the experiments: Markdown tables, CSV rows and figures (no training here)."""

from __future__ import annotations

import csv
import io
import platform
from pathlib import Path

import torch

from swarmq_torch.study.paper import PAPER


def machine() -> str:
    import os

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, python {platform.python_version()}"


def fmt(d, digits=1):
    if d is None or d.get("mean") is None:
        return "n/a"
    if d.get("std") is None:
        return f"{d['mean']:.{digits}f}"
    # Never print a non-zero std as 0.0.
    sd = digits + 1 if 0 < d["std"] < 0.5 * 10**-digits else digits
    return f"{d['mean']:.{digits}f} ± {d['std']:.{sd}f}"


def paper_cell(p):
    return f"{p[0]} ± {p[1]}" if p else "—"


def table_md(rows: list[dict]) -> str:
    lines = [
        "| method | team steps after (ours) | paper Table II | first-to-last gap (ours) | paper Table III | success after | greedy team steps | lower bound | optimality gap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        name = r["method"] + (" (ours, not in the paper)" if r.get("ours_only") else "")
        og = r.get("optimality_gap")
        ogs = f"{100 * og['mean']:.1f} %" if og and og.get("mean") is not None else "n/a"
        lines.append(
            f"| {name} | {fmt(r['team_steps_after'])} | {paper_cell(r.get('paper_team_steps_after'))} | {fmt(r['gap_after'])} | "
            f"{paper_cell(r.get('paper_gap_after'))} | {fmt(r['success_after'], 3)} | {fmt(r['greedy_team_steps'])} | {fmt(r['lower_bound'], 0)} | {ogs} |"
        )
    return "\n".join(lines)


def rows_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        [
            "experiment",
            "method",
            "team_steps_mean",
            "team_steps_std",
            "paper_team_steps_mean",
            "paper_team_steps_std",
            "gap_mean",
            "gap_std",
            "paper_gap_mean",
            "paper_gap_std",
            "success_mean",
            "greedy_team_steps_mean",
            "lower_bound",
            "optimality_gap_mean",
            "wall_seconds",
            "agent_steps",
        ]
    )
    for r in rows:
        pt = r.get("paper_team_steps_after") or (None, None)
        pg = r.get("paper_gap_after") or (None, None)
        g = r.get("greedy_team_steps") or {}
        og = r.get("optimality_gap") or {}
        w.writerow(
            [
                r.get("experiment", ""),
                r["method"],
                r["team_steps_after"]["mean"],
                r["team_steps_after"]["std"],
                pt[0],
                pt[1],
                r["gap_after"]["mean"],
                r["gap_after"]["std"],
                pg[0],
                pg[1],
                r["success_after"]["mean"],
                g.get("mean"),
                r["lower_bound"]["mean"],
                og.get("mean"),
                r["wall_seconds"],
                r["agent_steps"],
            ]
        )
    return buf.getvalue()


def figure(
    out: Path, name: str, curves: dict, title: str, window=None, inset=None, ylabel="team steps"
):
    try:
        from swarmq_torch.envs.render import learning_curve
    except ImportError:
        return None
    learning_curve(out / "figures" / name, curves, title=title, window_start=window, ylabel=ylabel)
    if inset is not None:
        lo, hi = inset
        learning_curve(
            out / "figures" / name.replace(".png", f"_{lo}-{hi}.png"),
            {k: v[:, lo:hi] for k, v in curves.items()},
            title=title + f" (episodes {lo}-{hi})",
            smooth=20,
            x0=lo,
            ylabel=ylabel,
        )
    return f"figures/{name}"


def sensitivity_md(sens: dict) -> str:
    lines = [
        f"Sensitivity to the paper's open choices ({sens['trials']} trials each; team steps after the window, mean ± std over trials; "
        "'successful only' averages only the episodes in which every target was taken).",
        "",
        "| choice | method | team steps after | successful only | gap after | success after | greedy team steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in sens["rows"]:
        so = (
            f"{r['team_steps_successful_only']:.1f}"
            if r["team_steps_successful_only"] is not None
            else "n/a"
        )
        lines.append(
            f"| {r['choice']} | {r['method']} | {fmt(r['team_steps_after'])} | {so} | {fmt(r['gap_after'])} | {fmt(r['success_after'], 3)} | {fmt(r['greedy_team_steps'])} |"
        )
    return "\n".join(lines)


def p_value(t: dict) -> str:
    if t.get("p") is None:
        return "n/a"
    return "< 1e-300" if t["p"] == 0 else f"{t['p']:.3g}"


def part_md(part: str, r: dict) -> list[str]:
    """The Markdown lines of one part of ``swarmq reproduce`` from its results ``r``."""
    return {"roi": _roi_md, "exp1": _exp1_md, "exp2": _exp2_md, "exp3": _exp3_md,
            "sensitivity": _sensitivity_part_md}[part](r)  # fmt: skip


def _roi_md(r: dict) -> list[str]:
    return [
        "## ROI learning (Section V.B, Fig. 3)",
        "",
        "| target | cell | steps, last 10 % of episodes | best of the mean curve | optimal (mean over entry cells) |",
        "|---|---|---|---|---|",
        *[
            f"| {t['target']} | {tuple(t['cell'])} | {fmt(t['steps_last_10pct'])} | {t['best_mean_curve']:.1f} | {t['optimal_mean_from_entry']:.2f} |"
            for t in r["per_target"]
        ],
        "",
        f"Paper: best policies for targets 1-4 have {PAPER['roi_best_steps']} steps (from an unstated start).",
        "",
    ]


def _exp1_md(r: dict) -> list[str]:
    md = [
        "## Experiment 1 (Tables II and III, Fig. 4)",
        "",
        table_md(r["rows"]),
        "",
        "Welch's t-test p-values (two-sided):",
        "",
        "| comparison | team steps, n = trials | team steps, n = episodes | gap, n = trials | gap, n = episodes | paper (team steps / gap) |",
        "|---|---|---|---|---|---|",
    ]
    for k, t in r["tests"].items():
        pp = (PAPER["p_team_steps"].get(k), PAPER["p_gap"].get(k))
        md.append(
            f"| {k} | {p_value(t['team_steps_trials'])} | {p_value(t['team_steps_episodes'])} | {p_value(t['gap_trials'])} | {p_value(t['gap_episodes'])} | {pp[0] if pp[0] else '—'} / {pp[1] if pp[1] else '—'} |"
        )
    return [*md, ""]


def _exp2_md(r: dict) -> list[str]:
    return [
        "## Experiment 2 (sharing period, Fig. 5)",
        "",
        "| period | team steps after | gap after | area under the curve |",
        "|---|---|---|---|",
        *[
            f"| {x['method']} | {fmt(x['team_steps_after'])} | {fmt(x['gap_after'])} | {fmt(x['auc'], 0)} |"
            for x in r["rows"]
        ],
        "",
    ]


def _exp3_md(r: dict) -> list[str]:
    return [
        "## Experiment 3 (number of agents, Fig. 6)",
        "",
        "| agents | team steps after | gap after | greedy team steps | lower bound |",
        "|---|---|---|---|---|",
        *[
            f"| {x['method']} | {fmt(x['team_steps_after'])} | {fmt(x['gap_after'])} | {fmt(x['greedy_team_steps'])} | {fmt(x['lower_bound'], 0)} |"
            for x in r["rows"]
        ],
        "",
    ]


def _sensitivity_part_md(r: dict) -> list[str]:
    return ["## Sensitivity", "", sensitivity_md(r), ""]
