"""The measurements of docs/dqn.md: the deep methods on the paper's layout, the 20 x 20 study of sharing
(several seeds, Welch's test), and SQL-SIE retrained on held-out maps. Each part keeps its run folders
under OUT and writes OUT/PART.json; a finished run folder is reused, not retrained.

    python3 scripts/dqn_experiments.py paper --out runs/dqn    # 3 methods x 1 seed, default config
    python3 scripts/dqn_experiments.py small --out runs/dqn    # 20 x 20, 8 agents, every rule x 3 seeds
    python3 scripts/dqn_experiments.py tabular --out runs/dqn  # SQL-SIE retrained on 5 held-out maps (needs paper)
    python3 scripts/dqn_experiments.py ablation --out runs/dqn # dqn-shared without shaping (needs paper)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from swarmq_torch.config import load_file
from swarmq_torch.learn.deep.config import DQN_METHODS, DQNConfig
from swarmq_torch.learn.registry import saved_config_from_dict
from swarmq_torch.runs.evaluation import evaluate_run
from swarmq_torch.runs.lifecycle import train
from swarmq_torch.sim.maps import heldout_maps
from swarmq_torch.sim.metrics import mean_std, welch_t

#: The 20 x 20 setting of the issue: 10-20 % obstacles, 8 agents, held-out maps from the same range.
SMALL = {"task.world.width": 20, "task.world.height": 20, "task.world.agents": 8,
         "task.maps.density_min": 0.1, "task.maps.density_max": 0.2,
         "task.maps.heldout_density_min": None, "task.maps.heldout_density_max": None,
         "task.max_steps": 150, "frames": 250_000, "eps_frames": 125_000}  # fmt: skip
SEEDS = (0, 1, 2)
#: The methods of the sharing study (``--methods``; dqn-sie is one of the rules under its default
#: name, so it is left out), and how many runs train at a time (``--jobs``).
METHODS = tuple(m for m in DQN_METHODS if m != "dqn-sie")
#: The paper part's methods (1 000 000 frames each at K = 16).
PAPER_METHODS = ("dqn", "dqn-shared", "dqn-sie-distill")
JOBS = 1
#: Fields every run of this script sets (``--threads``): two parts can then run side by side.
COMMON: dict = {}


def _train(cfg: DQNConfig, out: Path) -> dict:
    """The run's summary, with ``wall_seconds``: training now, or the finished folder's (its
    collection and learning seconds, when it is reused)."""
    cfg = cfg.replace(COMMON)
    done = out / "summary.json"
    saved = out / "config.json"
    # Read as a run folder is read: a folder written before a field existed has its default.
    if done.is_file() and saved_config_from_dict(load_file(saved)).to_dict() == cfg.to_dict():
        s = json.loads(done.read_text())
        return {**s, "wall_seconds": s["collect_seconds"] + s["learn_seconds"]}
    t = time.perf_counter()
    s = train(cfg, out=out, force=True, progress=True).summary()
    return {**s, "wall_seconds": time.perf_counter() - t}


def _maps_file(path: Path, cfg: DQNConfig, n: int) -> str:
    path.write_text(
        json.dumps([w.to_dict() for w in heldout_maps(cfg.task.world, cfg.task.maps, n)])
    )
    return str(path)


def _short(rep: dict) -> dict:
    return {k: rep[k] for k in ("success_rate", "agent_success_rate", "team_steps", "sum_of_costs",
                                "lower_bound", "optimality_gap")}  # fmt: skip


def paper(out: Path) -> dict:
    res = {}
    base = DQNConfig()
    scale = {
        "K=4": base.replace({"task.world.agents": 4}),
        "K=9": base.replace({"task.world.agents": 9}),
        "30x30, K=16": base.replace({"task.world.width": 30, "task.world.height": 30}),
        "20x20, K=16": base.replace({"task.world.width": 20, "task.world.height": 20}),
    }
    files = {
        k: _maps_file(out / f"heldout_{i}.json", d, 50) for i, (k, d) in enumerate(scale.items())
    }
    for m in PAPER_METHODS:
        run = out / "paper" / m
        s = _train(base.replace(method=m), run)
        r = {"train": {k: s[k] for k in ("frames", "updates", "train_episodes", "collect_seconds",
                                         "learn_seconds", "wall_seconds")},
             "heldout": _short(evaluate_run(run, "heldout", 100)),
             "heldout_blocking": _short(evaluate_run(run, "heldout", 100, agent_blocking=True)),
             "paper_map": _short(evaluate_run(run, "paper")),
             "scaling": {}}  # fmt: skip
        for k, f in files.items():
            if m != "dqn-shared" and not k.endswith("K=16"):
                continue  # one network per agent: K is fixed
            r["scaling"][k] = _short(evaluate_run(run, f))
        res[m] = r
        print(m, json.dumps(r["heldout"]), flush=True)
    return res


def _frames_to(episodes, rate: float, window: int = 200) -> int | None:
    """Frames at which the rolling training success over ``window`` episodes first reaches ``rate``."""
    ok = torch.tensor([e[3] for e in episodes], dtype=torch.float64)
    if ok.numel() < window:
        return None
    roll = ok.unfold(0, window, 1).mean(1)
    hit = (roll >= rate).nonzero()
    return None if hit.numel() == 0 else int(episodes[int(hit[0]) + window - 1][0])


def _episodes(run: Path) -> list:
    import csv

    with open(run / "episodes.csv") as f:
        return [(int(r["frames"]), int(r["world"]), int(r["team_steps"]), int(r["success"]))
                for r in csv.DictReader(f)]  # fmt: skip


def run_name(method: str, seed: int) -> str:
    return f"{method}-seed{seed}"


def _small_run(m: str, seed: int, out: Path) -> dict:
    """One run of the 20 x 20 study (trained, or its finished folder reused) and its measures."""
    run = out / "small" / run_name(m, seed)
    s = _train(DQNConfig().replace(SMALL, method=m, seed=seed), run)
    ev = evaluate_run(run, "heldout", 100)
    ep = _episodes(run)
    return {"seed": seed, "heldout": _short(ev), "frames_to_success_0.9": _frames_to(ep, 0.9),
            "train_success_auc": sum(e[3] for e in ep) / max(len(ep), 1),
            "wall_seconds": s["wall_seconds"]}  # fmt: skip


def _small_job(args) -> dict:
    m, seed, out, common = args
    COMMON.update(common)  # a spawned worker starts with the module's defaults
    return _small_run(m, seed, out)


#: What every sharing rule is compared against (Welch's test).
REFERENCES = ("dqn", "dqn-shared")


def small(out: Path) -> dict:
    """The sharing study: METHODS x SEEDS runs (JOBS at a time), then every rule against the
    references by Welch's test."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(m, seed, out, dict(COMMON)) for m in METHODS for seed in SEEDS]
    with ProcessPoolExecutor(JOBS, mp_context=multiprocessing.get_context("spawn")) as pool:
        done = list(pool.map(_small_job, jobs))
    res: dict = {m: {"runs": []} for m in METHODS}
    for (m, seed, _, _), r in zip(jobs, done):
        res[m]["runs"].append(r)
        print(m, seed, json.dumps(r["heldout"]["success_rate"]), flush=True)
    for m in METHODS:
        rs = res[m]["runs"]
        res[m]["success_rate"] = mean_std([r["heldout"]["success_rate"]["mean"] for r in rs])
        res[m]["team_steps"] = mean_std([r["heldout"]["team_steps"]["mean"] for r in rs])
        res[m]["frames_to_success_0.9"] = [r["frames_to_success_0.9"] for r in rs]
        res[m]["train_success_auc"] = mean_std([r["train_success_auc"] for r in rs])
    pairs = [(a, b) for a in METHODS for b in REFERENCES if a not in REFERENCES and b in METHODS]
    if all(r in METHODS for r in REFERENCES):
        pairs.append(("dqn-shared", "dqn"))
    tests = {}
    for a, b in pairs:
        ra, rb = res[a]["runs"], res[b]["runs"]
        tests[f"{a} vs {b}"] = {
            k: welch_t([f(r) for r in ra], [f(r) for r in rb])
            for k, f in (("heldout_success", lambda r: r["heldout"]["success_rate"]["mean"]),
                         ("heldout_team_steps", lambda r: r["heldout"]["team_steps"]["mean"]),
                         ("train_success_auc", lambda r: r["train_success_auc"]))
        }  # fmt: skip
    res["welch"] = tests
    return res


#: Episodes of SQL-SIE training after which its greedy team steps are read (runs are prefixes of one
#: another: the random stream is counter-based, so an E-episode run is the first E episodes of a longer).
TABULAR_EPISODES = (100, 200, 500, 1000, 1500, 2000, 3000, 4000)


def tabular(out: Path, n_maps: int = 5) -> dict:
    """SQL-SIE trained on each of the first held-out paper maps (1 trial): after how many episodes its
    greedy team steps (mean of 10 greedy episodes) reach each network's zero-shot team steps there."""
    from swarmq_torch import TrainConfig, evaluate
    from swarmq_torch.sim.maps import heldout_seed

    zero_shot = {
        m: evaluate_run(out / "paper" / m, "heldout", n_maps)["per_map"] for m in PAPER_METHODS
    }
    res: dict = {"episodes": list(TABULAR_EPISODES), "maps": []}
    for i in range(n_maps):
        curve = []
        for E in TABULAR_EPISODES:
            cfg = TrainConfig.from_dict({"method": "sql-sie", "trials": 1, "episodes": E,
                                         "task": {"world": {"seed": heldout_seed(i)}}})  # fmt: skip
            t = time.perf_counter()
            r = train(cfg, progress=False)
            wall = time.perf_counter() - t
            greedy = float(evaluate(r, episodes=10)["team_steps"].double().mean())
            curve.append({"episodes": E, "wall_seconds": wall, "greedy_team_steps": greedy})
        entry = {"map": i, "seed": heldout_seed(i), "lower_bound": r.lower_bound[0], "curve": curve,
                 "match": {}}  # fmt: skip
        for m in PAPER_METHODS:
            target = zero_shot[m][i]["team_steps"]
            hit = [c for c in curve if c["greedy_team_steps"] <= target]
            entry["match"][m] = {"dqn_team_steps": target,
                                 "episodes": hit[0]["episodes"] if hit else None,
                                 "seconds": hit[0]["wall_seconds"] if hit else None}  # fmt: skip
        res["maps"].append(entry)
        print(json.dumps(entry), flush=True)
    return res


def ablation(out: Path, frames: int = 500_000) -> dict:
    """dqn-shared on the default config without the shaping, for ``frames`` frames: its training
    success next to the shaped run's at the same frame count (from the paper part's episodes)."""
    run = out / "ablation" / "dqn-shared-no-shaping"
    s = _train(DQNConfig().replace(method="dqn-shared", shaping=0.0, frames=frames, eval_maps=20),
               run)  # fmt: skip
    res = {
        "frames": frames,
        "no_shaping": {"heldout_20": _short(s["heldout"]) if s["heldout"] else None},
    }
    for name, path in (("no_shaping", run), ("shaping", out / "paper" / "dqn-shared")):
        ep = [e for e in _episodes(path) if e[0] <= frames]
        last = ep[-200:]
        res.setdefault(name, {})["train_last_200"] = {
            "success": sum(e[3] for e in last) / max(len(last), 1),
            "team_steps": sum(e[2] for e in last) / max(len(last), 1),
            "episodes": len(ep),
        }
    return res


def _ms(d: dict, digits: int = 2) -> str:
    if d is None or d.get("mean") is None:
        return "-"
    std = "" if d.get("std") is None else f" ± {d['std']:.{digits}f}"
    return f"{d['mean']:.{digits}f}{std}"


COLS = ("success_rate", "agent_success_rate", "team_steps", "sum_of_costs", "lower_bound",
        "optimality_gap")  # fmt: skip
HEAD = ["| method | maps | success rate | agent success | team steps | sum of costs | lower bound | gap |",
        "|---|---|---|---|---|---|---|---|"]  # fmt: skip


def _row(method: str, label: str, rep: dict) -> str:
    return f"| {method} | {label} | " + " | ".join(_ms(rep[c]) for c in COLS) + " |"


def _report_paper(p: dict, out: Path) -> list[str]:
    lines = ["### Paper layout, 100 held-out maps (50 x 50, 5 % obstacles, K = 16)", "", *HEAD]
    methods = [m for m in DQN_METHODS if m in p]
    for m in methods:
        for key, label in (("heldout", "held-out, greedy"), ("heldout_blocking", "held-out, greedy, blocking"),
                           ("paper_map", "the paper's map, greedy")):  # fmt: skip
            lines.append(_row(m, label, p[m][key]))
        for f in sorted((out / "eval" / m).glob("*.json")):  # swarmq evaluate's own files
            rep = json.loads(f.read_text())
            label = f"{rep['maps']} ({rep['success_rate']['n']}), epsilon {rep['epsilon']}"
            lines.append(_row(m, label + (", blocking" if rep["agent_blocking"] else ""), rep))
    lines += ["", "| method | frames | updates | episodes | collection (s) | learning (s) | wall (s) | "
              "frames to training success 0.5 | training success, last 200 | team steps, last 200 |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in methods:
        t = p[m]["train"]
        ep = _episodes(out / "paper" / m)
        last = ep[-200:]
        lines.append(f"| {m} | {t['frames']:,} | {t['updates']:,} | {t['train_episodes']:,} | "
                     f"{t['collect_seconds']:.0f} | {t['learn_seconds']:.0f} | {t['wall_seconds']:.0f} | "
                     f"{_frames_to(ep, 0.5) or 'never'} | {sum(e[3] for e in last) / len(last):.3f} | "
                     f"{sum(e[2] for e in last) / len(last):.1f} |")  # fmt: skip
    lines += ["", "### Zero-shot scaling (50 held-out maps each, greedy)", "", *HEAD]
    for m in methods:
        lines += [_row(m, k, v) for k, v in p[m]["scaling"].items()]
    return lines


def _report_small(sm: dict, out: Path) -> list[str]:
    methods = [m for m in DQN_METHODS if m in sm]
    n = len(sm[methods[0]]["runs"])
    lines = [f"### 20 x 20, 10-20 % obstacles, K = 8: 100 held-out maps, {n} seeds", "",
             "| method | seed | success rate | agent success | team steps | gap | frames to training success 0.5 | training success | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in methods:
        for r in sm[m]["runs"]:
            h = r["heldout"]
            to = _frames_to(_episodes(out / "small" / run_name(m, r["seed"])), 0.5)
            lines.append(f"| {m} | {r['seed']} | {_ms(h['success_rate'])} | {_ms(h['agent_success_rate'])} | "
                         f"{_ms(h['team_steps'], 1)} | {_ms(h['optimality_gap'])} | {to or 'never'} | "
                         f"{r['train_success_auc']:.3f} | {r['wall_seconds']:.0f} |")  # fmt: skip
    lines += ["", "| method | held-out success (mean ± std over seeds) | team steps | training success |",
              "|---|---|---|---|"]  # fmt: skip
    for m in methods:
        lines.append(f"| {m} | {_ms(sm[m]['success_rate'])} | {_ms(sm[m]['team_steps'], 1)} | "
                     f"{_ms(sm[m]['train_success_auc'], 3)} |")  # fmt: skip
    return lines + ["", *_report_welch(sm)]


def _report_welch(sm: dict) -> list[str]:
    lines = [
        "| comparison (a vs b) | measure | mean a | mean b | t | p (Welch) |",
        "|---|---|---|---|---|---|",
    ]
    get = {"heldout_success": lambda r: r["heldout"]["success_rate"]["mean"],
           "heldout_team_steps": lambda r: r["heldout"]["team_steps"]["mean"],
           "train_success_auc": lambda r: r["train_success_auc"]}  # fmt: skip

    def num(x, f):
        return "-" if x is None else format(x, f)

    for k, v in sm["welch"].items():
        a, b = k.split(" vs ")
        for meas, w in v.items():
            ma = sum(get[meas](r) for r in sm[a]["runs"]) / len(sm[a]["runs"])
            mb = sum(get[meas](r) for r in sm[b]["runs"]) / len(sm[b]["runs"])
            lines.append(f"| {k} | {meas} | {ma:.3f} | {mb:.3f} | {num(w['t'], '.2f')} | "
                         f"{num(w['p'], '.2g')} |")  # fmt: skip
    return lines


def _report_tabular(tb: dict) -> list[str]:
    eps = tb["episodes"]
    methods = list(tb["maps"][0]["match"]) if tb["maps"] else []
    lines = ["### SQL-SIE retrained on held-out maps (1 trial each): greedy team steps after E episodes", "",
             "| map | lower bound | " + " | ".join(f"E = {e}" for e in eps) + " | wall at E = "
             f"{eps[-1]} (s) |", "|---|---|" + "---|" * (len(eps) + 1)]  # fmt: skip
    for e in tb["maps"]:
        lines.append(f"| {e['map']} | {e['lower_bound']} | "
                     + " | ".join(f"{c['greedy_team_steps']:.1f}" for c in e["curve"])
                     + f" | {e['curve'][-1]['wall_seconds']:.2f} |")  # fmt: skip
    lines += ["", "| map | " + " | ".join(f"{m}: zero-shot team steps; SQL-SIE episodes (wall) to match"
                                          for m in methods) + " |",
              "|---|" + "---|" * len(methods)]  # fmt: skip
    for e in tb["maps"]:
        cells = []
        for m in methods:
            x = e["match"][m]
            if x["dqn_team_steps"] >= DQNConfig().eval_max_steps:
                to = "the network fails"
            elif x["episodes"] is None:
                to = f"not within {eps[-1]}"
            else:
                to = f"{x['episodes']} ({x['seconds']:.2f} s)"
            cells.append(f"{x['dqn_team_steps']:.0f}; {to}")
        lines.append(f"| {e['map']} | " + " | ".join(cells) + " |")
    return lines


def _report_ablation(ab: dict) -> list[str]:
    lines = [f"### Shaping ablation (dqn-shared, default config, first {ab['frames']:,} frames)", "",
             "| reward | training success (last 200 episodes) | team steps | episodes |", "|---|---|---|---|"]  # fmt: skip
    for k in ("shaping", "no_shaping"):
        t = ab[k]["train_last_200"]
        lines.append(f"| {k} | {t['success']:.3f} | {t['team_steps']:.1f} | {t['episodes']} |")
    return lines


def _curves_figure(sm: dict, out: Path, path: Path, window: int = 200) -> None:
    """The sharing study's learning curves: training success over the last ``window`` episodes
    against frames, the mean over seeds (a band from the lowest to the highest seed), per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.linspace(0, SMALL["frames"], 101)
    fig, ax = plt.subplots(figsize=(7, 4))
    for m in [m for m in DQN_METHODS if m in sm]:
        ys = []
        for r in sm[m]["runs"]:
            ep = _episodes(out / "small" / run_name(m, r["seed"]))
            frames = np.array([e[0] for e in ep], dtype=float)
            ok = np.array([e[3] for e in ep], dtype=float)
            roll = np.convolve(ok, np.ones(window) / window, "valid")
            ys.append(np.interp(grid, frames[window - 1 :], roll, left=np.nan))
        y = np.array(ys)
        keep = ~np.isnan(y).all(0)  # before the first window of episodes there is no curve
        y, x = y[:, keep], grid[keep]
        ax.plot(x, np.nanmean(y, 0), label=m)
        ax.fill_between(x, np.nanmin(y, 0), np.nanmax(y, 0), alpha=0.15)
    ax.set_xlabel("frames")
    ax.set_ylabel(f"training success (last {window} episodes)")
    ax.set_title("20 x 20, K = 8: mean over seeds, band = lowest to highest seed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(out: Path) -> dict:
    """The Markdown tables of docs/dqn.md, from the parts' JSON files (printed and returned); with
    the study's runs, its learning curves in OUT/sharing_curves.png."""
    parts = (("paper", lambda d: _report_paper(d, out)), ("small", lambda d: _report_small(d, out)),
             ("tabular", _report_tabular), ("ablation", _report_ablation))  # fmt: skip
    lines: list[str] = []
    for name, fn in parts:
        f = out / f"{name}.json"
        if f.is_file():
            lines += [*fn(json.loads(f.read_text())), ""]
    if (out / "small.json").is_file():
        _curves_figure(
            json.loads((out / "small.json").read_text()), out, out / "sharing_curves.png"
        )
    text = "\n".join(lines)
    print(text)
    return {"markdown": text}


def main() -> None:
    global SEEDS, METHODS, JOBS
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part", choices=["paper", "small", "tabular", "ablation", "report"])
    p.add_argument("--out", default="runs/dqn")
    p.add_argument("--threads", type=int, help="torch threads of every run (default: the config's)")
    p.add_argument("--seeds", default="0,1,2", help="small: the seeds, comma-separated")
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help="small: the methods, comma-separated (default: every sharing rule)",
    )
    p.add_argument("--jobs", type=int, default=1, help="small: runs trained at a time")
    a = p.parse_args()
    SEEDS = tuple(int(x) for x in a.seeds.split(","))
    METHODS = tuple(a.methods.split(","))
    unknown = [m for m in METHODS if m not in DQN_METHODS]
    if unknown:
        p.error(f"--methods: {', '.join(unknown)} not among {', '.join(DQN_METHODS)}")
    JOBS = a.jobs
    if a.threads:
        COMMON["threads"] = a.threads
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    parts = {"paper": paper, "small": small, "tabular": tabular, "ablation": ablation,
             "report": report}  # fmt: skip
    res = parts[a.part](out)
    res["seconds"] = time.perf_counter() - t
    (out / f"{a.part}.json").write_text(json.dumps(res, indent=1))
    print(f"wrote {out / (a.part + '.json')}")


if __name__ == "__main__":
    main()
