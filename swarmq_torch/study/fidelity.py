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

from swarmq_torch.config import flatten
from swarmq_torch.io import atomic_write_text
from swarmq_torch.learn.tabular.config import (
    METRIC_FAILED,
    METRIC_SUCCESS,
    METRIC_UNFINISHED,
    TrainConfig,
)
from swarmq_torch.sim.metrics import mean_std, per_trial, read_episodes
from swarmq_torch.study.paper import PAPER as _PAPER

METHODS3 = ("sql", "sql-d", "sql-sie")
#: Tables II and III of the paper: (mean, std) over 10 trials, by the metric names of read_episodes.
PAPER = {"team_steps": _PAPER["team_steps_after"], "gap": _PAPER["gap_after"]}
#: The issue's targets for Table II: (low, high) per method.
TARGETS = {"sql": (274.8, 481.2), "sql-d": (108.8, 147.2), "sql-sie": (88.7, 108.4)}

#: Bumped when the values cached in a cell's fidelity_values.json change meaning.
CACHE_VERSION = "v2"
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
    #: Labels of the values the paper's text rules out (``("*",)``: all of them). They are swept and
    #: reported, but never paired, never finalists and never in a preset.
    outside: tuple = ()

    def allowed(self, label: str) -> bool:
        return "*" not in self.outside and label not in self.outside


def _scaled_bonus(f: float) -> dict:
    return {"task.rewards.team_success": 10.0 * f, "task.rewards.team_fail_on_target": -1.0 * f,
            "task.rewards.team_fail_off_target": -2.0 * f}  # fmt: skip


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
           {f"{-c:g}": {"task.rewards.step": -c} for c in LOG_GRID[:4]}, numeric=True,
           outside=("*",)),
    Screen("eps_schedule", "'drops by 0.1% of the current value after each episode' (Section V.A)",
           {"step": {"eps_schedule": "step"}, "linear": {"eps_schedule": "linear"}},
           outside=("*",)),
    Screen("bonus", "SQL: 'at the end of each episode ... a bonus reward' (Section III); SQL-D/SIE: "
           "Algorithm 2 line 'Each agent receives a bonus reward', Section V.C.1 lists none",
           {b: {"task.rewards.bonus": b} for b in ("none", "td", "add")},
           outside=("none",)),  # SQL without its bonus is not SQL
    Screen("bonus scale", "r+ = 10, r- = -1 / -2 (Section V.C.1; SQL's bonus, the others have none)",
           {"x0.1": _scaled_bonus(0.1), "x10": _scaled_bonus(10.0)}, methods=("sql",),
           outside=("*",)),
    Screen("tie_break", "unstated", {"first": {"tie_break": "first"}}),
    Screen("roi", "unstated (sub-task 2 uses 'four Q-matrices obtained from learning in ROI before')",
           {"explore+learn": {"roi_explore": True, "roi_learn": True},
            "border free": {"task.roi_border": "free"}, "reselect every step": {"reselect": "every_step"},
            "reserve": {"roi_assign": "reserve"}}, methods=("sql-d", "sql-sie")),
    Screen("max_steps", "'within 1000 steps' (Section V.A); Algorithm 1 'while phi < phi_max'",
           {f"{n}": {"task.max_steps": n} for n in (500, 999, 2000)},
           outside=("500", "2000")),
    Screen("layout", "Fig. 2 only (spacing of starts, formation, obstacle map per trial unstated)",
           {"map_per_trial": {"map_per_trial": True},
            "compact starts": {"task.world.start_spacing": 1},
            "compact box": {"task.world.spacing": 1}}),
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
    allowed: bool = True  # every value in it is one the paper's text allows
    cells: dict = field(default_factory=dict)  # method -> Cell

    @classmethod
    def of(cls, choice, label, overrides, methods=METHODS3, stage="screen", allowed=True):
        per = {m: (copy.deepcopy(overrides) if m in methods else {}) for m in METHODS3}
        return cls(choice, label, per, stage, allowed)

    @property
    def name(self) -> str:
        # A pair's label names both choices already.
        return self.label if " + " in self.choice else f"{self.choice}={self.label}"


def _config(
    base: TrainConfig, method: str, trials: int, overrides: dict, episodes: int
) -> TrainConfig:
    """``base`` for one method under ``overrides`` (nested tables are set field by field)."""
    dotted = flatten(copy.deepcopy(overrides), leaves=())
    return base.replace({**dotted, "method": method, "trials": trials, "episodes": episodes})


def attach_cells(readings, base: TrainConfig, trials: int, episodes: int, cells_dir: Path, pool):
    """Give each reading a cell per method; equal configs share one cell (and one run)."""
    from swarmq_torch.study.sweep import Cell, config_hash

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
    key = f"{CACHE_VERSION}:{reading_label(metric)}"
    saved = json.loads(cache.read_text()) if cache.is_file() else {}
    if key not in saved:
        saved = {**saved, **_all_readings(cell)}
        atomic_write_text(cache, json.dumps(saved))
    return saved[key]


def _all_readings(cell) -> dict:
    from swarmq_torch.runs.results import load_run

    res = load_run(cell.folder)
    cfg = res.config
    K, n, ws = int(res.q1.shape[1]), cfg.trials, cfg.window_start()
    out = {}
    for metric in METRIC_READINGS:
        r = read_episodes(res.metrics, K, cfg.task.max_steps, **metric)
        vals = {}
        for k in ("team_steps", "gap", "success"):
            t = per_trial(r[k], n, ws)
            vals[k] = mean_std(t)
            vals[f"{k}_trials"] = [None if math.isnan(x) else x for x in t.tolist()]
        out[f"{CACHE_VERSION}:{reading_label(metric)}"] = vals
    return out


def score(reading: Reading, metric: dict) -> dict:
    vals, table = {}, {}
    for m, cell in reading.cells.items():
        v = cell_values(cell, metric)
        table[m] = v
        vals[("team_steps", m)] = v["team_steps"]["mean"]
        vals[("gap", m)] = v["gap"]["mean"]
    return {
        **_score_head(reading, metric, vals, table),
        "ordering": _ordering(table),
        "welch": _welch(table),
    }


def _ordering(table: dict) -> bool | None:
    """The paper's ordering of Table II: SQL-SIE below SQL-D below SQL."""
    t = [table[m]["team_steps"]["mean"] for m in ("sql-sie", "sql-d", "sql")]
    return None if None in t else t[0] < t[1] < t[2]


def _welch(table: dict) -> dict:
    """Welch's p of SQL-SIE against SQL and SQL-D on the per-trial team steps (the paper's tests)."""
    from swarmq_torch.sim.metrics import welch_t

    out = {}
    for other in ("sql", "sql-d"):
        a = [x for x in table["sql-sie"]["team_steps_trials"] if x is not None]
        b = [x for x in table[other]["team_steps_trials"] if x is not None]
        out[f"sql-sie vs {other}"] = welch_t(a, b)["p"]
    return out


def _score_head(reading: Reading, metric: dict, vals: dict, table: dict) -> dict:
    trials = {m: c.config["trials"] for m, c in reading.cells.items()}
    return {
        # Every value averages every trial (a reading that leaves a trial without any episode
        # does not give a Table II value over all trials).
        "complete": all(
            table[m][k]["n"] == trials[m] for m in table for k in ("team_steps", "gap")
        ),
        "reading": reading.name,
        "choice": reading.choice,
        "label": reading.label,
        "stage": reading.stage,
        "allowed": reading.allowed,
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
        rs += [
            Reading.of(s.name, label, ov, s.methods, allowed=s.allowed(label))
            for label, ov in s.values.items()
        ]
    return rs


def pair_readings(scored: list[dict], top: int = 3, per_choice: int = 2) -> list[Reading]:
    """Pairs of the ``top`` most influential choices (by their best objective under any metric
    reading), each with its ``per_choice`` best values; only values the paper's text allows."""
    best: dict = {}
    for s in scored:
        if s["choice"] == "default" or not s["allowed"]:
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
                m: {**(_dotted(sa.values[x]) if m in sa.methods else {}),
                    **(_dotted(sb.values[y]) if m in sb.methods else {})}
                for m in METHODS3
            }  # fmt: skip
            out.append(Reading(f"{a} + {b}", f"{a}={x} + {b}={y}", ov, stage="pair"))
    return out


def _dotted(overrides: dict) -> dict:
    return flatten(copy.deepcopy(overrides), leaves=())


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

    from swarmq_torch.study.sweep import execute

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
    for s in (s for s in ranked if s["allowed"]):
        k = json.dumps(s["overrides"], sort_keys=True)
        if k in seen:
            continue
        seen.add(k)
        final_set.append(Reading(s["choice"], s["label"], s["overrides"], stage="final"))
        if len(final_set) == finalists:
            break
    final_set.append(Reading.of("default", "plain reading", {}, stage="final"))
    final = run(final_set, final_trials, base.episodes)
    complete = [s for s in final if s["complete"]]
    result = {
        # The preset candidate: the best finalist whose every value averages all its trials.
        "closest": min(complete, key=lambda s: s["objective"]) if complete else None,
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


def _row(s: dict, extra: bool = False) -> str:
    t = s["table"]
    ok = "".join("✓" if s["within_targets"][m] else "✗" for m in METHODS3)
    name = s["reading"] + ("" if s["allowed"] else " (outside the text)")
    cells = [name, reading_label(s["metric"]), f"{s['objective']:.3f}", ok]
    cells += [f"{_v(t[m]['team_steps'])} | {_v(t[m]['gap'])}" for m in METHODS3]
    if extra:
        p = s["welch"]
        cells += ["yes" if s["complete"] else "no", "yes" if s["ordering"] else "no",
                  " / ".join("n/a" if p[k] is None else f"{p[k]:.2g}" for k in sorted(p))]  # fmt: skip
    return "| " + " | ".join(cells) + " |"


def _head(extra: bool = False) -> str:
    cols = ["reading", "metric reading (unfinished/failed/success)", "objective",
            "within target SQL, SQL-D, SIE", "SQL team steps", "SQL gap", "SQL-D team steps",
            "SQL-D gap", "SQL-SIE team steps", "SQL-SIE gap"]  # fmt: skip
    if extra:
        cols += ["every trial counted", "ordering SIE < D < SQL", "Welch p, SIE vs SQL / vs SQL-D"]
    paper = ["**the paper**", "", "0", ""]
    paper += [
        f"{PAPER[k][m][0]} ± {PAPER[k][m][1]}" for m in METHODS3 for k in ("team_steps", "gap")
    ]
    if extra:
        pp = _PAPER["p_team_steps"]
        paper += ["yes", "yes", f"{pp['sql-sie vs sql']:.2g} / {pp['sql-sie vs sql-d']:.2g}"]
    return "\n".join(["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols),
                      "| " + " | ".join(paper) + " |"])  # fmt: skip


def report_md(res: dict, top: int = 15) -> str:
    ranked = sorted(res["screened"] + res["pairs"], key=lambda s: s["objective"])
    inside = [s for s in ranked if s["allowed"]]
    outside = [s for s in ranked if not s["allowed"]]
    final = sorted(res["final"], key=lambda s: s["objective"])
    best_final = []
    for s in final:
        if s["reading"] not in {x["reading"] for x in best_final}:
            best_final.append(s)
    plain_final = [s for s in final if s["metric"] == PLAIN]
    n = len(METRIC_READINGS)
    lines = [
        f"Fidelity sweeps: {len(res['screened']) // n} screened readings and "
        f"{len(res['pairs']) // n} pairs ({res['screen_trials']} trials x {res['episodes']} "
        f"episodes each), each under the {n} metric readings; objective = mean relative error of "
        "Table II and III's six values (0 = the paper). Targets (Table II): SQL within one paper std "
        "of 378, SQL-D within 15 % of 128, SQL-SIE within 10 % of 98.5.",
        "",
        f"### Finalists ({res['final_trials']} trials x {res['final_episodes']} episodes), each under "
        "its best metric reading and under the plain one",
        "",
        _head(True),
        *[_row(s, True) for s in best_final],
        *[_row(s, True) for s in plain_final if s not in best_final],
        "",
        _closest_line(res.get("closest")),
        "",
        f"### Top {top} readings the text allows (screening and pairs)",
        "",
        _head(),
        *[_row(s) for s in inside[:top]],
        "",
        "### Top 5 readings outside the text (for contrast)",
        "",
        _head(),
        *[_row(s) for s in outside[:5]],
        "",
        "### Every screened reading, plain metric reading",
        "",
        _head(),
        *[_row(s) for s in res["screened"] if s["metric"] == PLAIN],
        "",
    ]
    return "\n".join(lines)


def _closest_line(c: dict | None) -> str:
    if c is None:
        return "No finalist counts every trial under any metric reading: no preset candidate."
    m = c["metric"]
    return (
        f"Closest reading that counts every trial (the `paper-closest` preset): **{c['reading']}** "
        f"with metric_unfinished={m['unfinished']}, metric_failed={m['failed']}, "
        f"metric_success={m['success']} (objective {c['objective']:.3f})."
    )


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

    def find(choice, label, metric):
        return next(x for x in screened
                    if x["choice"] == choice and x["label"] == label and x["metric"] == metric)  # fmt: skip

    for sc in SCREENS:
        fig, ax = plt.subplots(figsize=(6.4, 3.8))
        # The default reading is the value 0 of a numeric choice, and the first of the others.
        points = [("default", "plain reading", "0" if sc.numeric else "default")]
        points += [(sc.name, lab, lab) for lab in sc.values]
        if sc.numeric:
            points.sort(key=lambda pt: float(pt[2]))
        labels = [pt[2] for pt in points]
        for m, color in zip(METHODS3, ("tab:red", "tab:blue", "tab:green")):
            for metric, style in ((PLAIN, "-"), (excluded, "--")):
                ys = [
                    find(c, lab, metric)["table"][m]["team_steps"]["mean"] for c, lab, _ in points
                ]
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
