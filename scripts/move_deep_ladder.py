"""Where the deep methods stop solving the moving task: ``dqn-shared`` trained on grids of growing
size (``kind=move``, the paper's layout scaled, 0-5 % obstacles), each evaluated greedily on the
run's held-out maps with the ``leader`` and ``shortest`` baselines on the same maps.

    python3 scripts/move_deep_ladder.py --rungs 12:4:60000,24:9:150000 --seeds 0,1,2 --out runs/move-ladder
    python3 scripts/move_deep_ladder.py --baselines-of runs/move-dqn-shared-near-s0 --n-maps 100
    python3 scripts/move_deep_ladder.py --compare runs/A=a.json --compare runs/B=b.json

A rung is ``SIDE:K:FRAMES``. Prints one row per rung (mean and std over seeds) and writes
``ladder.json`` with every run's numbers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def config(side: int, K: int, frames: int, seed: int):
    from swarmq_torch import DQNConfig

    dens = dict(density_min=0.0, density_max=0.05, heldout_density_min=0.0,
                heldout_density_max=0.05, n_train=64)  # fmt: skip
    task = dict(kind="move", max_steps=100 if side <= 12 else 300, view_radius=3 if side <= 12 else 4,
                world=dict(width=side, height=side, agents=K), maps=dens)  # fmt: skip
    return DQNConfig.from_dict(dict(method="dqn-shared", seed=seed, frames=frames, num_envs=16,
                                    eval_max_steps=1000, learning_starts=1000,
                                    eps_frames=frames // 2, eval_maps=50, threads=1,
                                    log_seconds=1e9, checkpoint_frames=10**9, task=task))  # fmt: skip


def baselines(cfg) -> dict:
    """``leader`` and ``shortest`` on the run's held-out maps (the same maps, the same rules)."""
    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.sim.move_policies import policy_maker
    from swarmq_torch.sim.moving import MOVE_METRICS

    maps = cfg.task.map_set("heldout", cfg.eval_maps)
    out = {}
    for name in ("leader", "shortest"):
        rows = run_episodes(policy_maker(name)[0], maps, cfg.eval_max_steps)
        out[name] = {k: sum(r[k] for r in rows) / len(rows) for k in MOVE_METRICS}
    return out


def compare(ap, pairs: list[str]) -> None:
    """``--compare``: one row per run (on the maps its report names), then the mean and std over
    the runs; the baselines run once per map set and rule (the report's ``agent_blocking``),
    ``guided`` under the run's move table with the guide on. Makespan and deviation are over the
    maps the run solves; ``success`` over all of them, the baselines' too."""
    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.learn.registry import config_from_dict
    from swarmq_torch.sim.move_policies import policy_maker, policy_move
    from swarmq_torch.sim.moving import MoveConfig

    rows, base = [], {}
    for pair in pairs:
        run, sep, ev = pair.partition("=")
        if not sep or not (Path(run) / "config.json").is_file() or not Path(ev).is_file():
            ap.error(f"--compare: {pair!r} is not RUN=EVAL.json of a run folder and its report")
        cfg = config_from_dict(json.loads((Path(run) / "config.json").read_text()))
        rep = json.loads(Path(ev).read_text())
        per_map, spec = rep["per_map"], rep.get("maps", "heldout")
        move = cfg.task.move or MoveConfig()
        blocking = bool(rep.get("agent_blocking", False))
        key = (spec, len(per_map), blocking, json.dumps(move.to_dict(), sort_keys=True))
        if key not in base:
            maps = cfg.task.map_set(spec, len(per_map))
            base[key] = {n: run_episodes(policy_maker(n)[0], maps, 1000, agent_blocking=blocking,
                                         move=policy_move(n, move))
                         for n in ("leader", "shortest", "guided")}  # fmt: skip
        ok = [i for i, r in enumerate(per_map) if r["success_rate"] == 1]
        row = {"run": run, "success": sum(r["success_rate"] for r in per_map) / len(per_map)}
        for name, rs in base[key].items():
            row[f"{name} success"] = sum(r["success_rate"] for r in rs) / len(rs)
        for name, rs in (("dqn", per_map), *base[key].items()):
            for k in ("makespan", "formation_deviation"):
                row[f"{name} {k}"] = statistics.mean(rs[i][k] for i in ok) if ok else float("nan")
        rows.append(row)
        print(json.dumps(row))
    for k in [k for k in rows[0] if k != "run"]:
        xs = [r[k] for r in rows]
        sd = statistics.stdev(xs) if len(xs) > 1 else 0.0
        print(f"{k}: {statistics.mean(xs):.3f} ± {sd:.3f}")


def main() -> None:
    from swarmq_torch import train

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rungs", default="12:4:60000,24:9:150000")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", help="the ladder's folder (new)")
    ap.add_argument("--baselines-of", metavar="RUN",
                    help="instead: leader and shortest on the held-out maps of a moving-task run "
                    "folder (its config.json; --n-maps of them)")  # fmt: skip
    ap.add_argument("--n-maps", type=int, default=100)
    ap.add_argument("--compare", action="append", default=[], metavar="RUN=EVAL.json",
                    help="instead: each run's held-out success, and its makespan and deviation on "
                    "the maps it solves against leader and shortest on those maps (EVAL.json: "
                    "swarmq evaluate --run RUN --maps heldout); repeat per seed")  # fmt: skip
    a = ap.parse_args()
    if a.compare:
        compare(ap, a.compare)
        return
    if a.baselines_of:
        from swarmq_torch.learn.registry import config_from_dict

        found = Path(a.baselines_of) / "config.json"
        if not found.is_file():
            ap.error(f"--baselines-of: {found} is missing (not a run folder)")
        cfg = config_from_dict(json.loads(found.read_text()))
        if cfg.task.kind != "move":
            ap.error(f"--baselines-of: {a.baselines_of} is a run of kind={cfg.task.kind}, not move")
        print(json.dumps(baselines(cfg.replace(eval_maps=a.n_maps)), indent=1))
        return
    if not a.out:
        ap.error("--out is required for a ladder")
    try:
        seeds = [int(s) for s in a.seeds.split(",")]
        rungs = [tuple(int(v) for v in r.split(":")) for r in a.rungs.split(",")]
    except ValueError:
        ap.error("--seeds: integers 'S,S,...'; --rungs: 'SIDE:K:FRAMES,...' of integers")
    if any(len(r) != 3 for r in rungs):
        ap.error("--rungs: each rung is SIDE:K:FRAMES")
    out = Path(a.out)
    if out.exists():
        ap.error(f"--out: {out} exists; a ladder writes a new folder (never mixed with another)")
    out.mkdir(parents=True)
    result = []
    for side, K, frames in rungs:
        runs = []
        for seed in seeds:
            cfg = config(side, K, frames, seed)
            t0 = time.perf_counter()
            s = train(cfg).summary()
            h = s["heldout"]
            runs.append({"seed": seed, "wall_s": round(time.perf_counter() - t0, 1),
                         **{k: h[k]["mean"] for k in ("success_rate", "makespan",
                                                       "formation_deviation")}})  # fmt: skip
        base = baselines(config(side, K, frames, seeds[0]))
        result.append(
            {"side": side, "agents": K, "frames": frames, "runs": runs, "baselines": base}
        )
        (out / "ladder.json").write_text(json.dumps(result, indent=1))

    def ms(xs):
        return f"{statistics.mean(xs):.3f} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:.3f}"

    print(
        "| grid | K | frames | seeds | dqn-shared success | makespan | deviation per step | "
        "leader success | makespan | deviation | shortest makespan | deviation | wall per seed |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in result:
        runs, b = r["runs"], r["baselines"]
        col = lambda k, runs=runs: ms([x[k] for x in runs])  # noqa: E731
        print(f"| {r['side']} x {r['side']} | {r['agents']} | {r['frames']} | {len(runs)} | "
              f"{col('success_rate')} | {col('makespan')} | {col('formation_deviation')} | "
              f"{b['leader']['success_rate']:.3f} | {b['leader']['makespan']:.2f} | "
              f"{b['leader']['formation_deviation']:.3f} | {b['shortest']['makespan']:.2f} | "
              f"{b['shortest']['formation_deviation']:.3f} | "
              f"{statistics.mean(x['wall_s'] for x in runs):.0f} s |")  # fmt: skip


if __name__ == "__main__":
    main()
