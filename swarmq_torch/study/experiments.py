"""The paper's experiments (ROI learning, Experiments 1-3), the sensitivity to its open choices and
their statistics. Training itself is :func:`swarmq_torch.runs.lifecycle.train`; the Markdown, CSV and
figures are :mod:`swarmq_torch.study.report`'s, the fidelity sweeps :mod:`swarmq_torch.study.fidelity`'s."""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import torch

from swarmq_torch.io import atomic_write_text
from swarmq_torch.learn.tabular.build import trial_worlds
from swarmq_torch.learn.tabular.config import METHODS, TrainConfig
from swarmq_torch.learn.tabular.result import TrainResult
from swarmq_torch.learn.tabular.roi import pretrain_roi
from swarmq_torch.runs.lifecycle import train
from swarmq_torch.runs.results import load_run
from swarmq_torch.sim.metrics import area_under_curve, mean_std, per_trial, welch_t
from swarmq_torch.study import report
from swarmq_torch.study.paper import PAPER
from swarmq_torch.study.report import figure, fmt


def _log(quiet, *a):
    if not quiet:
        print(*a, flush=True)


# --------------------------------------------------------------------------- helpers


def _cfg(base: TrainConfig, overrides: dict | None = None, **kw) -> TrainConfig:
    """``base`` with fields replaced: ``overrides`` (dotted keys, e.g. ``task.world.spacing``),
    then ``kw``."""
    return base.replace({**(overrides or {}), **kw})


def _trial_curves(res: TrainResult) -> torch.Tensor:
    c = res.config
    return res.metrics["team_steps"].reshape(c.trials, -1, c.episodes).double().mean(1)


def _row(name: str, res: TrainResult, paper_key: str | None = None) -> dict:
    s = res.summary()
    row = {
        "method": name,
        "team_steps_after": s["team_steps_after"],
        "gap_after": s["gap_after"],
        "success_after": s["success_after"],
        "greedy_team_steps": s.get("greedy_team_steps"),
        "lower_bound": s["lower_bound"],
        "optimality_gap": s.get("optimality_gap"),
        "wall_seconds": s["wall_seconds"],
        "agent_steps": s["agent_steps"],
        "ours_only": not res.config.spec.paper or name != res.config.method,
    }
    if paper_key in PAPER["team_steps_after"]:
        row["paper_team_steps_after"] = PAPER["team_steps_after"][paper_key]
        row["paper_gap_after"] = PAPER["gap_after"][paper_key]
    return row


def _tests(results: dict, a: str, b: str, window: int) -> dict:
    """Welch tests of ``a`` against ``b`` on team steps and gap: over the per-trial means (n = trials)
    and over every episode of the window (n = trials * episodes, as large samples as the paper's
    p-values suggest it used)."""
    ra, rb = results[a], results[b]
    xa, xb = ra.read(), rb.read()  # the values Table II and III report, under the run's reading
    out = {}
    for key in ("team_steps", "gap"):
        na, nb = ra.config.trials, rb.config.trials
        ta, tb = per_trial(xa[key], na, window), per_trial(xb[key], nb, window)
        out[f"{key}_trials"] = welch_t(ta[~ta.isnan()], tb[~tb.isnan()])
        ea = xa[key][:, window:].reshape(-1)
        eb = xb[key][:, window:].reshape(-1)
        out[f"{key}_episodes"] = welch_t(ea[~ea.isnan()], eb[~eb.isnan()])
    return out


# --------------------------------------------------------------------------- parts
def run_roi(base: TrainConfig, out: Path, quiet=False) -> dict:
    t0 = time.perf_counter()
    cfg = _cfg(base, method="sql-sie")
    worlds = trial_worlds(cfg)
    roi = pretrain_roi(cfg, worlds)
    steps = roi.steps.double()  # [trials, Kt, E]
    mean = steps.mean(0)
    last = max(1, cfg.roi_episodes // 10)
    from swarmq_torch.learn.tabular.roi import roi_worlds
    from swarmq_torch.sim.world import bfs

    rws, cells = roi_worlds(worlds[0])
    opt = []
    for w, c in zip(rws, cells):
        tx, ty = int(w.targets[0, 0]), int(w.targets[0, 1])
        d = bfs(w.obstacles, (tx, ty))
        opt.append(float(sum(d[int(x) // w.height, int(x) % w.height] for x in c) / len(c)))
    per_target = [
        {
            "target": j + 1,
            "cell": [int(v) for v in worlds[0].targets[j]],
            "steps_last_10pct": mean_std(steps[:, j, -last:].mean(1)),
            "best_mean_curve": float(mean[j].min()),
            "optimal_mean_from_entry": opt[j],
        }
        for j in range(steps.shape[1])
    ]
    figs = [
        figure(
            out,
            "fig3_roi.png",
            {f"target {j + 1}": steps[:, j] for j in range(min(4, steps.shape[1]))},
            f"ROI learning, {cfg.trials} trials (Fig. 3)",
            ylabel="steps to the target",
        )
    ]
    res = {
        "per_target": per_target,
        "roi_agent_steps": int(roi.agent_steps),
        "seconds": time.perf_counter() - t0,
        "figures": figs,
        "paper_best_steps_targets_1_4": PAPER["roi_best_steps"],
        "config": {
            "roi_episodes": cfg.roi_episodes,
            "roi_max_steps": cfg.roi_max_steps,
            "roi_eps_decay": cfg.roi_eps_decay,
            "trials": cfg.trials,
        },
    }
    _log(quiet, f"roi: {steps.shape[1]} targets, {res['seconds']:.1f} s")
    return res


def run_exp1(base: TrainConfig, out: Path, quiet=False) -> tuple[dict, dict]:
    results = {}
    for name, kw in (
        ("sql", {"method": "sql"}),
        ("sql-sae", {"method": "sql-sae"}),
        ("sql-d", {"method": "sql-d"}),
        ("sql-sie", {"method": "sql-sie"}),
        ("sql-sie+reserve", {"method": "sql-sie", "roi_assign": "reserve"}),
    ):
        cfg = _cfg(base, **kw)
        results[name] = train(cfg, progress=not quiet)
        _log(
            quiet,
            f"exp1 {name}: team steps after {fmt(results[name].summary()['team_steps_after'])} ({results[name].timings['total_seconds']:.1f} s)",
        )
    ws = base.window_start()
    rows = [_row(n, r, n) for n, r in results.items()]
    for r in rows:
        r["experiment"] = "exp1"
    tests = {
        f"sql-sie vs {o}": _tests(results, "sql-sie", o, ws) for o in ("sql", "sql-d", "sql-sae")
    }
    figs = [
        figure(
            out,
            "fig4_methods.png",
            {n: _trial_curves(r) for n, r in results.items() if n != "sql-sie+reserve"},
            f"Team steps per episode, {base.trials} trials (Fig. 4)",
            ws,
        )
    ]
    return {
        "rows": rows,
        "tests": tests,
        "paper_p": {"team_steps": PAPER["p_team_steps"], "gap": PAPER["p_gap"]},
        "figures": figs,
    }, results


def run_exp2(
    base: TrainConfig, out: Path, quiet=False, exp1_sie: TrainResult | None = None
) -> dict:
    results = {}
    for P in (1, 20, 50):
        if P == 1 and exp1_sie is not None and exp1_sie.config.share_period == 1:
            results[P] = exp1_sie
        else:
            results[P] = train(_cfg(base, method="sql-sie", share_period=P), progress=not quiet)
        _log(quiet, f"exp2 P={P}: team steps after {fmt(results[P].summary()['team_steps_after'])}")
    rows = []
    for P, r in results.items():
        row = _row(f"sql-sie P={P}", r)
        row["experiment"] = "exp2"
        curves = _trial_curves(r)
        row["auc"] = mean_std(torch.tensor([area_under_curve(c) for c in curves]))
        rows.append(row)
    figs = [
        figure(
            out,
            "fig5_sharing_period.png",
            {
                f"P = {P} (AUC {rows[i]['auc']['mean']:.3g})": _trial_curves(r)
                for i, (P, r) in enumerate(results.items())
            },
            "SQL-SIE by sharing period (Fig. 5)",
            base.window_start(),
        )
    ]
    return {"rows": rows, "figures": figs}


def run_exp3(
    base: TrainConfig, out: Path, quiet=False, exp1_sie: TrainResult | None = None
) -> dict:
    results, skipped = {}, {}
    for K in (4, 9, 16):
        if K == base.task.world.agents and exp1_sie is not None:
            results[K] = exp1_sie
        else:
            try:
                cfg = _cfg(base, {"task.world.agents": K}, method="sql-sie")
                trial_worlds(cfg)
            except ValueError as e:  # K does not fit this (user-chosen) world
                skipped[K] = str(e)
                _log(quiet, f"exp3 K={K}: skipped ({e})")
                continue
            results[K] = train(cfg, progress=not quiet)
        _log(quiet, f"exp3 K={K}: team steps after {fmt(results[K].summary()['team_steps_after'])}")
    rows = []
    for K, r in results.items():
        row = _row(f"sql-sie K={K}", r)
        row["experiment"] = "exp3"
        rows.append(row)
    T = base.episodes
    inset = (2000, 4000) if T >= 4000 else None
    figs = [
        figure(
            out,
            "fig6_agents.png",
            {f"K = {K}": _trial_curves(r) for K, r in results.items()},
            "SQL-SIE by number of agents (Fig. 6)",
            base.window_start(),
            inset=inset,
        )
    ]
    return {"rows": rows, "figures": figs, "skipped": skipped}


#: The paper's open choices: (name, what it changes, config overrides). The first of each group is
#: our default reading.
SENSITIVITY = [
    ("default", "our default reading", {}),
    ("bonus=none", "no end-of-episode team bonus", {"task.rewards.bonus": "none"}),
    (
        "bonus=td",
        "team bonus as a terminal TD update of the last pair",
        {"task.rewards.bonus": "td"},
    ),
    ("bonus=add", "team bonus added as alpha * r to the last pair", {"task.rewards.bonus": "add"}),
    ("q_init=10", "optimistic Q-table initialisation (10)", {"q_init": 10.0}),
    ("tie_break=first", "greedy ties to the first action (up)", {"tie_break": "first"}),
    (
        "roi explore+learn",
        "explore and learn inside the ROI during sub-task 2",
        {"roi_explore": True, "roi_learn": True},
    ),
    ("roi_border=free", "agents may leave the ROI", {"task.roi_border": "free"}),
    ("reselect=every_step", "Eq. 5 choice re-made every step", {"reselect": "every_step"}),
    ("roi_assign=reserve", "coordinated target choice (ours)", {"roi_assign": "reserve"}),
    ("map_per_trial", "one obstacle map per trial", {"map_per_trial": True}),
    (
        "max_steps-1",
        "Algorithm 1's literal 'while phi < phi_max' (999 of 1000 steps)",
        lambda b: {"task.max_steps": b.task.max_steps - 1},
    ),
    ("compact starts", "start lattice spacing 1", {"task.world.start_spacing": 1}),
    ("compact box", "box formation spacing 1", {"task.world.spacing": 1}),
]


def run_sensitivity(
    base: TrainConfig,
    out: Path,
    quiet=False,
    methods=("sql", "sql-d", "sql-sie"),
    trials: int | None = None,
    engine: str = "local",
) -> dict:
    """Every reading of SENSITIVITY for each method, through the sweep executor (one run folder per
    distinct config under ``out/sensitivity/cells``, so a rerun skips what is done)."""
    from swarmq_torch.study.sweep import Cell, config_hash, execute

    trials = trials or min(base.trials, 3)
    t0 = time.perf_counter()
    plan, cells = [], {}
    for name, what, kw in SENSITIVITY:
        kw = kw(base) if callable(kw) else kw
        for m in methods:
            if not METHODS[m].decompose and any(
                k in kw for k in ("roi_explore", "task.roi_border", "reselect", "roi_assign")
            ):
                continue
            cfg = _cfg(base, copy.deepcopy(kw), method=m, trials=trials)
            # A choice that resolves to the default reading reuses the default's run.
            key = json.dumps(
                {
                    **cfg.to_dict(),
                    "resolved_rewards": cfg.env_task().rewards,
                    "resolved_roi_border": cfg.resolved_roi_border(),
                },
                sort_keys=True,
            )
            same = key in cells
            if not same:
                values = {"choice": name, "method": m}
                # Named by method and config alone: the fidelity sweeps share these runs.
                folder = out / "sensitivity" / "cells" / f"{m}-{config_hash(cfg.to_dict())}"
                cells[key] = Cell(values, cfg.to_dict(), folder)
            plan.append((name, what, m, cfg, key, same))
    results = execute(
        list(cells.values()), out / "sensitivity", ["choice", "method"], engine, quiet=quiet
    )
    failed = [r for r in results if r["status"] == "failed"]
    if failed:
        raise RuntimeError(f"sensitivity: cell {failed[0]['cell']} failed: {failed[0]['error']}")
    rows = []
    for name, what, m, cfg, key, same in plan:
        folder = cells[key].folder
        s = json.loads((folder / "summary.json").read_text())
        metrics = load_run(folder).metrics
        ws = cfg.window_start()
        succ = metrics["success"][:, ws:]
        ts = metrics["team_steps"][:, ws:].double()
        ok_mean = float(ts[succ].mean()) if bool(succ.any()) else None
        rows.append(
            {
                "choice": name + (" (= default)" if same else ""),
                "what": what,
                "method": m,
                "team_steps_after": s["team_steps_after"],
                "team_steps_successful_only": ok_mean,
                "gap_after": s["gap_after"],
                "success_after": s["success_after"],
                "greedy_team_steps": s.get("greedy_team_steps"),
                "lower_bound": s["lower_bound"],
                "wall_seconds": s["wall_seconds"],
                "agent_steps": 0 if same else s["agent_steps"],
            }
        )
        _log(
            quiet,
            f"sensitivity {name:22s} {m:8s} team steps after {fmt(s['team_steps_after'])}  success {fmt(s['success_after'], 3)}",
        )
    return {"rows": rows, "trials": trials, "seconds": time.perf_counter() - t0}


def reproduce(
    what: str,
    base: TrainConfig,
    out,
    quiet: bool = False,
    engine: str = "local",
    fidelity: bool = True,
) -> dict:
    """Run ``what`` (roi | exp1 | exp2 | exp3 | sensitivity | all) and write tables.md, tables.csv,
    results.json and figures/ into ``out``. With ``fidelity`` the sensitivity part also runs the
    fidelity sweeps (:mod:`swarmq_torch.study.fidelity`)."""
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    parts = list(PARTS) if what == "all" else [what]
    if any(p not in PARTS for p in parts):
        raise ValueError(f"what: got {what!r}, allowed values are {', '.join(PARTS)}, all")
    results: dict = {"machine": report.machine(), "base_config": base.to_dict(), "parts": {}}
    rows: list[dict] = []
    md = [f"# swarmq reproduce {what}", "", f"Machine: {results['machine']}", ""]
    exp1_res = None
    for part in parts:
        t0 = time.perf_counter()
        sie = exp1_res.get("sql-sie") if exp1_res else None
        if part == "roi":
            r = run_roi(base, out, quiet)
        elif part == "exp1":
            r, exp1_res = run_exp1(base, out, quiet)
        elif part == "exp2":
            r = run_exp2(base, out, quiet, sie)
        elif part == "exp3":
            r = run_exp3(base, out, quiet, sie)
        else:
            r = run_sensitivity(base, out, quiet, engine=engine)
            if fidelity:
                from swarmq_torch.study.fidelity import run_fidelity

                fid = run_fidelity(base, out / "sensitivity", engine=engine, quiet=quiet)
                r["fidelity"] = {k: fid[k] for k in ("final", "seconds", "figures")}
        rows += r.get("rows", []) if part != "sensitivity" else []
        md += report.part_md(part, r)
        if "fidelity" in r:
            md += ["## Fidelity sweeps", "", (out / "sensitivity" / "fidelity.md").read_text()]
        r["wall_seconds"] = time.perf_counter() - t0
        r["agent_steps"] = int(sum(x.get("agent_steps", 0) for x in r.get("rows", []))) + int(
            r.get("roi_agent_steps", 0)
        )
        results["parts"][part] = r
        md += [f"_{part}: wall {r['wall_seconds']:.1f} s, {r['agent_steps']:,} agent-steps._", ""]
        # Write after every part: an interrupted run keeps what it finished.
        atomic_write_text(out / "results.json", json.dumps(results, indent=1, default=str))
        atomic_write_text(out / "tables.md", "\n".join(md))
        atomic_write_text(out / "tables.csv", report.rows_csv(rows))
    _log(quiet, f"wrote {out}/tables.md, tables.csv, results.json, figures/")
    return results


PARTS = ("roi", "exp1", "exp2", "exp3", "sensitivity")


__all__ = ["reproduce", "PAPER", "SENSITIVITY", "PARTS"]
