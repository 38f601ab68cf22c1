"""Fidelity sweeps: every open choice of the paper over a range, scored against Tables II and III.

A *learning reading* is a set of config overrides (one screened value, or a pair of them); a *metric
reading* is how Table II/III average the episodes (``TrainConfig.metric_*``: learning is unchanged, so
all eight are read from the same runs). Each learning reading trains SQL, SQL-D and SQL-SIE
(``screen_trials`` trials x ``base.episodes`` episodes) through the sweep executor, one run folder per
distinct config under ``out/cells`` (a rerun skips what is done). Then:

1. every (learning, metric) reading is scored by :func:`objective`;
2. the three most influential choices are crossed in pairs (their two best values each);
3. the best readings are trained again with ``final_trials`` trials: the finalists.

The objective is the mean relative error of the six values (Table II's team steps and Table III's gap
for the three methods), ``|ours - paper| / paper``. Relative, not in units of the paper's std: those
stds differ 500-fold (0.2 for SQL-SIE, 103 for SQL), so std units would rank readings by SQL-SIE's
first decimal alone, while the targets (within 15 % for SQL-D, 10 % for SQL-SIE) are relative.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from .io import atomic_write_text
from .methods import METRIC_FAILED, METRIC_SUCCESS, METRIC_UNFINISHED, TrainConfig
from .metrics import mean_std, per_trial, read_episodes
from .paper import PAPER as _PAPER

METHODS3 = ("sql", "sql-d", "sql-sie")
#: Tables II and III of the paper: (mean, std) over 10 trials, by the metric names of read_episodes.
PAPER = {"team_steps": _PAPER["team_steps_after"], "gap": _PAPER["gap_after"]}
#: The issue's targets for Table II: (low, high) per method.
TARGETS = {"sql": (274.8, 481.2), "sql-d": (108.8, 147.2), "sql-sie": (88.7, 108.4)}

#: Decades across the scale of the rewards (10, 1, -1 and the bonus): values from 1e-4 to 10 matter.
LOG_GRID = (1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0)


@dataclass
class Screen:
    """One open choice: its values (label -> overrides), what the paper says of it, and whether the
    values are numbers (plotted on a log axis)."""

    name: str
    paper: str
    values: dict
    numeric: bool = False
    #: The methods the choice changes (the others keep their default run).
    methods: tuple = METHODS3


def _scaled_bonus(f: float) -> dict:
    return {"rewards": {"team_success": 10.0 * f, "team_fail_on_target": -1.0 * f,
                        "team_fail_off_target": -2.0 * f}}  # fmt: skip


SCREENS = [
    Screen("q_init", "unstated ('Initialize ... the Q-table for an agent', Algorithms 1 and 2)",
           {f"{s * c:g}": {"q_init": s * c} for s in (-1, 1) for c in LOG_GRID}, numeric=True),
    Screen("q_init_noise uniform", "unstated",
           {f"{c:g}": {"q_init_noise": c, "q_init_dist": "uniform"} for c in LOG_GRID[::2]},
           numeric=True),
    Screen("q_init_noise symmetric", "unstated",
           {f"{c:g}": {"q_init_noise": c, "q_init_dist": "symmetric"} for c in LOG_GRID[::2]},
           numeric=True),
    Screen("step reward", "not in the text: Section V.C.1 lists every reward, and no per-step one",
           {f"{-c:g}": {"rewards": {"step": -c}} for c in LOG_GRID[:4]}, numeric=True),
    Screen("eps_schedule", "'drops by 0.1% of the current value after each episode' (Section V.A)",
           {"step": {"eps_schedule": "step"}, "linear": {"eps_schedule": "linear"}}),
    Screen("bonus", "SQL: 'at the end of each episode ... a bonus reward' (Section III); SQL-D/SIE: "
           "Algorithm 2 line 'Each agent receives a bonus reward', Section V.C.1 lists none",
           {"none": {"bonus": "none"}, "td": {"bonus": "td"}, "add": {"bonus": "add"}}),
    Screen("bonus scale", "r+ = 10, r- = -1 / -2 (Section V.C.1; SQL's bonus, the others have none)",
           {"x0.1": _scaled_bonus(0.1), "x10": _scaled_bonus(10.0)}, methods=("sql",)),
    Screen("tie_break", "unstated", {"first": {"tie_break": "first"}}),
    Screen("roi", "unstated (sub-task 2 uses 'four Q-matrices obtained from learning in ROI before')",
           {"explore+learn": {"roi_explore": True, "roi_learn": True},
            "border free": {"roi_border": "free"}, "reselect every step": {"reselect": "every_step"},
            "reserve": {"roi_assign": "reserve"}}, methods=("sql-d", "sql-sie")),
    Screen("max_steps", "'within 1000 steps' (Section V.A); Algorithm 1 'while phi < phi_max'",
           {"500": {"max_steps": 500}, "999": {"max_steps": 999}, "2000": {"max_steps": 2000}}),
    Screen("layout", "Fig. 2 only (spacing of starts, formation, obstacle map per trial unstated)",
           {"map_per_trial": {"map_per_trial": True},
            "compact starts": {"world": {"start_spacing": 1}},
            "compact box": {"world": {"spacing": 1}}}),
]  # fmt: skip

METRIC_READINGS = [
    {"unfinished": u, "failed": f, "success": s}
    for u, f, s in itertools.product(METRIC_UNFINISHED, METRIC_FAILED, METRIC_SUCCESS)
]
PLAIN = METRIC_READINGS[0]


def reading_label(metric: dict) -> str:
    return "/".join(metric[k] for k in ("unfinished", "failed", "success"))


def objective(values: dict) -> float:
    """Mean relative error of the six values: ``values[(kind, method)]`` is ours for ``kind`` in
    team_steps, gap (None or NaN: no episode left under the reading, counted as an error of 1)."""
    errs = []
    for kind, per in PAPER.items():
        for m, (p, _) in per.items():
            v = values.get((kind, m))
            errs.append(1.0 if v is None or math.isnan(v) else abs(v - p) / p)
    return sum(errs) / len(errs)


def within_targets(values: dict) -> dict:
    return {m: lo <= (values.get(("team_steps", m)) or -1) <= hi for m, (lo, hi) in TARGETS.items()}


# --------------------------------------------------------------------------- cells
@dataclass
class Reading:
    """A learning reading: a name and its overrides per method (``{}``: the method's default run),
    one run per method."""

    choice: str
    label: str
    overrides: dict  # method -> config overrides
    stage: str = "screen"
    cells: dict = field(default_factory=dict)  # method -> Cell

    @classmethod
    def of(cls, choice: str, label: str, overrides: dict, methods=METHODS3, stage="screen"):
        per = {m: (copy.deepcopy(overrides) if m in methods else {}) for m in METHODS3}
        return cls(choice, label, per, stage)

    @property
    def name(self) -> str:
        # A pair's label names both choices already.
        return self.label if " + " in self.choice else f"{self.choice}={self.label}"


def _config(
    base: TrainConfig, method: str, trials: int, overrides: dict, episodes: int
) -> TrainConfig:
    over = overrides
    d = base.replace(method=method, trials=trials, episodes=episodes).to_dict()
    for k, v in copy.deepcopy(over).items():
        if isinstance(v, dict) and isinstance(d.get(k), dict):
            d[k].update(v)
        else:
            d[k] = v
    return TrainConfig.from_dict(d)


def attach_cells(readings, base: TrainConfig, trials: int, episodes: int, cells_dir: Path, pool):
    """Give each reading a cell per method; equal configs share one cell (and one run)."""
    from .sweep import Cell, config_hash

    for r in readings:
        for m in METHODS3:
            cfg = _config(base, m, trials, r.overrides[m], episodes).canonical().to_dict()
            h = config_hash(cfg)
            if h not in pool:
                pool[h] = Cell({"method": m, "hash": h}, cfg, cells_dir / f"{m}-{h}")
            r.cells[m] = pool[h]


# --------------------------------------------------------------------------- reading the runs
def cell_values(cell, metric: dict) -> dict:
    """Team steps and gap after the window (means over trials) of one finished cell, per metric
    reading; cached in the cell's folder."""
    cache = cell.folder / "fidelity_values.json"
    key = reading_label(metric)
    saved = json.loads(cache.read_text()) if cache.is_file() else {}
    if key not in saved:
        saved = {**saved, **_all_readings(cell)}
        atomic_write_text(cache, json.dumps(saved))
    return saved[key]


def _all_readings(cell) -> dict:
    from .runs import load_run

    res = load_run(cell.folder)
    cfg = res.config
    K, n, ws = int(res.q1.shape[1]), cfg.trials, cfg.window_start()
    out = {}
    for metric in METRIC_READINGS:
        r = read_episodes(res.metrics, K, cfg.max_steps, **metric)
        vals = {k: mean_std(per_trial(r[k], n, ws)) for k in ("team_steps", "gap", "success")}
        out[reading_label(metric)] = vals
    return out


def score(reading: Reading, metric: dict) -> dict:
    vals, table = {}, {}
    for m, cell in reading.cells.items():
        v = cell_values(cell, metric)
        table[m] = v
        vals[("team_steps", m)] = v["team_steps"]["mean"]
        vals[("gap", m)] = v["gap"]["mean"]
    return {
        "reading": reading.name,
        "choice": reading.choice,
        "label": reading.label,
        "stage": reading.stage,
        "overrides": reading.overrides,
        "metric": metric,
        "objective": objective(vals),
        "within_targets": within_targets(vals),
        "table": table,
    }


# --------------------------------------------------------------------------- the whole study
def screen_readings() -> list[Reading]:
    rs = [Reading.of("default", "plain reading", {})]
    for s in SCREENS:
        rs += [Reading.of(s.name, label, ov, s.methods) for label, ov in s.values.items()]
    return rs


def pair_readings(scored: list[dict], top: int = 3, per_choice: int = 2) -> list[Reading]:
    """Pairs of the ``top`` most influential choices (by their best objective under any metric
    reading), each with its ``per_choice`` best values."""
    best: dict = {}
    for s in scored:
        if s["choice"] == "default":
            continue
        best.setdefault(s["choice"], {})
        lab = s["label"]
        best[s["choice"]][lab] = min(best[s["choice"]].get(lab, math.inf), s["objective"])
    ranked = sorted(best, key=lambda c: min(best[c].values()))[:top]
    out = []
    by_name = {sc.name: sc for sc in SCREENS}
    for a, b in itertools.combinations(ranked, 2):
        va = sorted(best[a], key=best[a].get)[:per_choice]
        vb = sorted(best[b], key=best[b].get)[:per_choice]
        for x, y in itertools.product(va, vb):
            sa, sb = by_name[a], by_name[b]
            ov = {
                m: _merge(sa.values[x] if m in sa.methods else {},
                          sb.values[y] if m in sb.methods else {})
                for m in METHODS3
            }  # fmt: skip
            out.append(Reading(f"{a} + {b}", f"{a}={x} + {b}={y}", ov, stage="pair"))
    return out


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = {**out[k], **v}
        else:
            out[k] = copy.deepcopy(v)
    return out


def run_fidelity(
    base: TrainConfig,
    out,
    screen_trials: int = 3,
    final_trials: int = 10,
    finalists: int = 3,
    engine: str = "local",
    quiet: bool = False,
    max_parallel: int | None = None,
    screen_episodes: int | None = None,
) -> dict:
    """The whole study into ``out`` (cells/, fidelity.json, fidelity.md, figures/). Screening and
    pairs train ``screen_episodes`` episodes (enough for the window from ``floor_episode`` on; None:
    ``base.episodes``), the finalists ``base.episodes``. Cells run ``max_parallel`` at a time (default:
    one per core, each on one thread; results do not depend on it)."""
    import os

    from .sweep import execute

    if max_parallel is None:
        max_parallel = os.cpu_count() or 1
    screen_episodes = min(screen_episodes or base.episodes, base.episodes)

    out = Path(out)
    t0 = time.perf_counter()
    pool: dict = {}
    cells_dir = out / "cells"

    def run(readings, trials, episodes):
        if not readings:
            return []
        attach_cells(readings, base, trials, episodes, cells_dir, pool)
        cells = list({id(c): c for r in readings for c in r.cells.values()}.values())
        stage = readings[0].stage
        rows = execute(cells, out / "stages" / stage, ["method", "hash"], engine, quiet=quiet,
                       max_parallel=max_parallel)  # fmt: skip
        failed = [r for r in rows if r["status"] == "failed"]
        if failed:
            raise RuntimeError(f"fidelity: cell {failed[0]['cell']} failed: {failed[0]['error']}")
        return [score(r, m) for r in readings for m in METRIC_READINGS]

    screened = run(screen_readings(), screen_trials, screen_episodes)
    pairs = run(pair_readings(screened), screen_trials, screen_episodes)
    ranked = sorted(screened + pairs, key=lambda s: s["objective"])
    final_set, seen = [], set()
    for s in ranked:
        k = json.dumps(s["overrides"], sort_keys=True)
        if k in seen:
            continue
        seen.add(k)
        final_set.append(Reading(s["choice"], s["label"], s["overrides"], stage="final"))
        if len(final_set) == finalists:
            break
    final_set.append(Reading.of("default", "plain reading", {}, stage="final"))
    final = run(final_set, final_trials, base.episodes)
    result = {
        "screen_trials": screen_trials,
        "final_trials": final_trials,
        "episodes": screen_episodes,
        "final_episodes": base.episodes,
        "screened": screened,
        "pairs": pairs,
        "final": sorted(final, key=lambda s: s["objective"]),
        "seconds": time.perf_counter() - t0,
    }
    result["figures"] = figures(out / "figures", screened)
    atomic_write_text(out / "fidelity.json", json.dumps(result, indent=1, default=str))
    atomic_write_text(out / "fidelity.md", report_md(result))
    return result


# --------------------------------------------------------------------------- report
def _v(x, digits=1) -> str:
    if x is None or x.get("mean") is None:
        return "n/a"
    m, s = x["mean"], x.get("std")
    return f"{m:.{digits}f}" + (f" ± {s:.{digits}f}" if s is not None else "")


def _row(s: dict) -> str:
    t = s["table"]
    ok = "".join("✓" if s["within_targets"][m] else "✗" for m in METHODS3)
    return (
        f"| {s['reading']} | {reading_label(s['metric'])} | {s['objective']:.3f} | {ok} | "
        + " | ".join(f"{_v(t[m]['team_steps'])} | {_v(t[m]['gap'])}" for m in METHODS3)
        + " |"
    )


HEAD = (
    "| reading | metric reading (unfinished/failed/success) | objective | targets SQL, SQL-D, SIE | "
    "SQL team steps | SQL gap | SQL-D team steps | SQL-D gap | SQL-SIE team steps | SQL-SIE gap |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def report_md(res: dict, top: int = 15) -> str:
    ranked = sorted(res["screened"] + res["pairs"], key=lambda s: s["objective"])
    plain = [s for s in res["screened"] if s["choice"] == "default" and s["metric"] == PLAIN]
    lines = [
        f"Fidelity sweeps: {len(res['screened']) // len(METRIC_READINGS)} screened readings and "
        f"{len(res['pairs']) // len(METRIC_READINGS)} pairs ({res['screen_trials']} trials x "
        f"{res['episodes']} episodes each), {len(METRIC_READINGS)} metric readings of each; objective "
        "= mean relative error of Table II and III's six values (0 = the paper).",
        "",
        f"### Finalists ({res['final_trials']} trials x {res['final_episodes']} episodes)",
        "",
        HEAD,
        *[_row(s) for s in res["final"] if s["metric"] == _best_metric(res, s)],
        "",
        f"### Top {top} readings (screening and pairs)",
        "",
        HEAD,
        *[_row(s) for s in ranked[:top]],
        "",
        "### Every screened reading, plain metric reading",
        "",
        HEAD,
        *[_row(s) for s in plain],
        *[_row(s) for s in res["screened"] if s["metric"] == PLAIN and s["choice"] != "default"],
        "",
    ]
    return "\n".join(lines)


def _best_metric(res: dict, s: dict) -> dict:
    same = [x for x in res["final"] if x["reading"] == s["reading"]]
    return min(same, key=lambda x: x["objective"])["metric"]


def figures(out: Path, screened: list[dict]) -> list[str]:
    """One figure per screened choice: team steps after the window against its values, per method,
    under the plain metric reading (solid) and the successful-episodes-only reading (dashed)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    out.mkdir(parents=True, exist_ok=True)
    excluded = {**PLAIN, "failed": "excluded"}
    paths = []
    for sc in SCREENS:
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        labels = list(sc.values)
        for m, color in zip(METHODS3, ("tab:red", "tab:blue", "tab:green")):
            for metric, style in ((PLAIN, "-"), (excluded, "--")):
                ys = []
                for lab in labels:
                    s = next(
                        x for x in screened
                        if x["choice"] == sc.name and x["label"] == lab and x["metric"] == metric
                    )  # fmt: skip
                    ys.append(s["table"][m]["team_steps"]["mean"])
                xs = [float(x) for x in labels] if sc.numeric else list(range(len(labels)))
                ax.plot(xs, [math.nan if y is None else y for y in ys], style, marker="o",
                        color=color, label=f"{m} ({'all' if style == '-' else 'successful'})")  # fmt: skip
            ax.axhline(PAPER["team_steps"][m][0], color=color, lw=0.8, ls=":")
        if sc.numeric:
            ax.set_xscale("symlog", linthresh=1e-4)
        else:
            ax.set_xticks(range(len(labels)), labels, rotation=15)
        ax.set_yscale("log")
        ax.set_xlabel(sc.name)
        ax.set_ylabel("team steps after episode 3000")
        ax.set_title(f"{sc.name} (dotted: the paper's Table II)")
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        p = out / f"fidelity_{sc.name.replace(' ', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(str(p))
    return paths


__all__ = ["SCREENS", "METRIC_READINGS", "objective", "run_fidelity", "PAPER", "TARGETS"]
