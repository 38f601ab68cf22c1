"""``swarmq`` command line: ``train``, ``evaluate``, ``render``, ``reproduce``, ``bench``, ``world``.

Only argument handling lives here; the work is in :mod:`.train`, :mod:`.experiments` and :mod:`.bench`.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

from swarmq_torch.config import apply_overrides, flatten, parse_assignment
from swarmq_torch.learn.deep.dqn import DQN_METHODS, DQNConfig
from swarmq_torch.learn.tabular.config import METHODS, TrainConfig, load_config
from swarmq_torch.runs.folder import RESUME_FREE, RUN_FILES
from swarmq_torch.sim.world import WorldConfig
from swarmq_torch.study import presets


def _int_ge(lo):
    def f(s):
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    return f


def _add_common(p):
    p.add_argument("--trials", type=_int_ge(1), help="independent trials (default 10)")
    p.add_argument("--episodes", type=_int_ge(1), help="episodes per trial (default 10000)")
    p.add_argument("--seed", type=_int_ge(0), help="run seed (default 0)")
    p.add_argument("--device", help="cpu | cuda[:N] (default cpu)")
    p.add_argument(
        "--backend", choices=["auto", "torch", "numba"], help="training backend (default auto)"
    )
    p.add_argument(
        "--threads", type=_int_ge(1), help="CPU threads (default: all cores for numba, 1 for torch)"
    )
    p.add_argument(
        "--config", help="JSON or TOML file of TrainConfig fields (a [world] table for the map)"
    )
    p.add_argument(
        "--preset",
        help="a named set of config fields laid over --config, before --set ("
        + presets.describe().replace("%", "%%")
        + "; docs/reproduction.md)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config field (JSON value), e.g. --set world.width=20 --set bonus=none",
    )


def _int_list(s):
    try:
        vals = [int(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers such as 1,10,100, got {s!r}"
        ) from None
    if any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError(f"every number of worlds must be >= 1, got {s!r}")
    return ",".join(map(str, vals))


def _sets(args) -> list[tuple[str, object]]:
    return [parse_assignment(item) for item in (getattr(args, "set", None) or [])]


def build_config(args, base: dict | None = None, **fixed) -> TrainConfig:
    """The config of a command: ``base`` (a resumed run's config), then the ``--config`` file, the
    ``--preset``, the explicit options, ``fixed`` (dotted keys) and the ``--set`` overrides, in that
    order."""
    d: dict = copy.deepcopy(base) if base else {}
    if getattr(args, "config", None):
        apply_overrides(d, flatten(load_config(args.config)))
    presets.apply_preset(d, getattr(args, "preset", None))
    for name in ("trials", "episodes", "seed", "device", "backend", "threads"):
        v = getattr(args, name, None)
        if v is not None:
            d[name] = v
    apply_overrides(d, {k: v for k, v in fixed.items() if v is not None})
    apply_overrides(d, _sets(args))
    return TrainConfig.from_dict(d)


def _is_deep_run(args) -> bool:
    """Whether ``train`` runs a deep method: ``--method``, else the resumed run's or the config
    file's method."""
    if args.method is not None:
        return args.method in DQN_METHODS
    cfg_file = Path(args.out) / "config.json"
    if args.resume and cfg_file.is_file():
        return load_config(cfg_file).get("method") in DQN_METHODS
    if getattr(args, "config", None):
        return load_config(args.config).get("method") in DQN_METHODS
    return False


def build_dqn_config(args, base: dict | None = None) -> DQNConfig:
    """A deep run's config: ``base`` (a resumed run's), the ``--config`` file, the options, then
    ``--set`` (dotted keys, e.g. ``maps.width=20``)."""
    if getattr(args, "preset", None):
        raise ValueError("preset: the presets hold tabular readings of the paper; a deep method "
                         "takes --config and --set")  # fmt: skip
    for name in ("trials", "episodes", "backend"):
        if getattr(args, name, None) is not None:
            raise ValueError(f"{name}: a tabular option; a deep run is sized by --frames "
                             "(and --set num_envs=...)")  # fmt: skip
    d: dict = copy.deepcopy(base) if base else {}
    if getattr(args, "config", None):
        apply_overrides(d, flatten(load_config(args.config)))
    for name in ("method", "frames", "seed", "device", "threads"):
        v = getattr(args, name, None)
        if v is not None:
            d[name] = v
    if getattr(args, "agents", None) is not None:
        d.setdefault("maps", {})
        apply_overrides(d, {"maps.agents": args.agents})
    apply_overrides(d, _sets(args))
    return DQNConfig.from_dict(d)


def cmd_train_deep(args) -> int:
    from swarmq_torch.learn.deep.dqn import read_dqn_checkpoint, train_dqn
    from swarmq_torch.runs.folder import RunFolder, RunInterrupted

    out = Path(args.out)
    base = None
    if args.resume:
        if not out.is_dir():
            raise FileNotFoundError(f"resume: no run folder {out}")
        with RunFolder(out) as folder:  # refuse a folder another run holds
            base, _ = read_dqn_checkpoint(folder)
        base = base["config"]
    cfg = build_dqn_config(args, base)
    try:
        res = train_dqn(cfg, out=out, resume=args.resume, force=args.force, progress=not args.quiet)
    except RunInterrupted as e:
        print(f"\ninterrupted: checkpoint saved in {e.checkpoint} (frame {e.episode}); "
              f"continue with: swarmq train --resume --out {out}", file=sys.stderr)  # fmt: skip
        return 130
    s = res.summary
    h = s.get("heldout") or {}
    line = f"{s['method']}: {s['frames']} frames, {s['updates']} updates, {s['train_episodes']} episodes"
    if h:
        line += (f"; held-out ({h['n_maps']} maps): success {h['success_rate']['mean']:.3f}, "
                 f"team steps {h['team_steps']['mean']:.1f} (lower bound "
                 f"{h['lower_bound']['mean']:.1f})")  # fmt: skip
    print(line)
    print(f"wrote {out}/config.json, maps.json, episodes.csv, summary.json, learning_curve.png, "
          "checkpoint.pt")  # fmt: skip
    return 0


def cmd_evaluate(args) -> int:
    from swarmq_torch.io import atomic_write_text
    from swarmq_torch.runs.evaluation import evaluate_run

    out = Path(args.out)
    if out.name in RUN_FILES and (out.parent / "run.json").is_file():
        raise ValueError(
            f"out: {out} is a file of the run in {out.parent}; write the report elsewhere"
        )
    rep = evaluate_run(args.run, args.maps, args.n_maps, args.episodes,
                       True if args.agent_blocking else None, args.epsilon, args.seed)  # fmt: skip
    atomic_write_text(args.out, json.dumps(rep, indent=2))

    def m(k):
        d = rep[k]
        return f"{d['mean']:.3f}" + ("" if d["std"] is None else f" +- {d['std']:.3f}")

    print(
        f"{rep['method']} on {rep['maps']} ({rep['success_rate']['n']} maps): success {m('success_rate')}, "
        f"team steps {m('team_steps')}, lower bound {m('lower_bound')}, gap {m('optimality_gap')}"
    )
    print(f"wrote {args.out}")
    return 0


def cmd_train(args) -> int:
    from swarmq_torch.learn.tabular.train import train
    from swarmq_torch.runs.folder import RunFolder, RunInterrupted

    out = Path(args.out)
    if args.resume and args.force:
        raise ValueError("--resume and --force: give one (continue the run, or start it over)")
    if _is_deep_run(args):
        return cmd_train_deep(args)
    if getattr(args, "frames", None) is not None:
        raise ValueError("frames: a deep-method option (--method dqn, dqn-shared, dqn-sie); a "
                         "tabular run is sized by --episodes")  # fmt: skip
    # On resume the options are laid over the run's own config; check_resume refuses any change
    # that is not allowed, naming each field.
    base = None
    if args.resume:
        if not out.is_dir():
            raise FileNotFoundError(f"resume: no run folder {out}")
        folder = RunFolder(out)
        with folder:  # refuse a folder another run holds before reading its checkpoint
            base = folder.checkpoint().config.to_dict()
    cfg = build_config(args, base, **{"method": args.method, "world.agents": args.agents})
    try:
        res = train(
            cfg,
            out=out,
            resume=args.resume,
            force=args.force,
            progress=not args.quiet,
            logger=args.logger,
        )
    except RunInterrupted as e:
        if e.checkpoint is not None:
            msg = (
                f"interrupted: checkpoint saved in {e.checkpoint} (episode {e.episode}); "
                f"continue with: swarmq train --resume --out {out}"
            )
        else:
            msg = (
                "interrupted before the first checkpoint: nothing to resume; "
                f"start over with: swarmq train --force --out {out} ..."
            )
        print(f"\n{msg}", file=sys.stderr)
        return 130
    print(format_summary(res.summary()))
    print(f"wrote {out}/config.json, episodes.csv, summary.json, learning_curve.png, checkpoint.pt")
    return 0


def format_summary(s: dict) -> str:
    def ms(d):
        if d is None or d.get("mean") is None:
            return "n/a"
        return (
            f"{d['mean']:.1f} ± {d['std']:.1f}" if d.get("std") is not None else f"{d['mean']:.1f}"
        )

    def ms3(d):
        return "n/a" if d is None or d.get("mean") is None else f"{d['mean']:.3f}"

    lines = [
        f"method {s['method']}  agents {s['agents']}  trials {s['trials']}  episodes {s['episodes']}",
        f"  team steps after episode {s['window_start']}: {ms(s['team_steps_after'])}   first-to-last gap: {ms(s['gap_after'])}",
        f"  success after: {ms3(s['success_after'])}   greedy team steps: {ms(s.get('greedy_team_steps'))}   lower bound: {ms(s['lower_bound'])}",
        f"  wall {s['wall_seconds']:.1f} s   agent-steps {s['agent_steps']:,}   ({s['agent_steps_per_second'] / 1e6:.1f} M/s, backend {s['timings'].get('backend')})",
    ]
    return "\n".join(lines)


def cmd_sweep(args) -> int:
    from swarmq_torch.study.sweep import sweep

    base = build_config(args).to_dict()
    rows = sweep(
        base,
        args.grid,
        args.zip,
        args.out,
        engine=args.engine,
        address=args.address,
        max_parallel=args.max_parallel,
        logger=args.logger,
        quiet=args.quiet,
    )
    failed = [r for r in rows if r["status"] == "failed"]
    print(
        f"wrote {args.out}/results.csv, results.json, report.md ({len(rows)} cells, {len(failed)} failed)"
    )
    return 1 if failed else 0


def cmd_render(args) -> int:
    from swarmq_torch.envs.render import render_run

    path = render_run(args.run, args.out, trial=args.trial, max_frames=args.frames)
    print(f"wrote {path}")
    return 0


def cmd_world(args) -> int:
    from swarmq_torch.sim.world import make_world

    d = apply_overrides(load_config(args.config) if args.config else {}, _sets(args))
    out = Path(args.out) if args.out else None
    if out is not None and out.is_dir():
        raise ValueError(f"out: {out} is a folder; give a file name such as {out / 'world.json'}")
    w = make_world(WorldConfig.from_dict(d, prefix=""))
    print(w.to_ascii(mark_areas=True))
    print(f"lower bound (bottleneck assignment of BFS distances): {w.lower_bound()} steps")
    if out is not None:
        try:
            w.save(out)
        except OSError as e:
            raise ValueError(f"out: cannot write {out} ({e.strerror or e})") from None
        print(f"wrote {out}")
    return 0


def cmd_reproduce(args) -> int:
    from swarmq_torch.study.experiments import reproduce

    cfg_base = build_config(args)
    reproduce(
        args.what, cfg_base, args.out, quiet=args.quiet, engine=args.engine, fidelity=args.fidelity
    )
    return 0


def cmd_bench(args) -> int:
    from swarmq_torch.bench import run_bench

    run_bench(
        args.out,
        quick=args.quick,
        exp1=args.exp1,
        device=args.device or "cpu",
        worlds=args.worlds,
        smoke=args.smoke,
        only=args.only,
    )
    return 0


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmq",
        description="Swarm Q-learning for formation control (SQL, SQL-SAE, SQL-D, SQL-SIE).",
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser(
        "train",
        help="train one method; writes config.json, episodes.csv, summary.json, learning_curve.png, checkpoint.pt",
    )
    t.add_argument(
        "--method",
        choices=[*METHODS, *DQN_METHODS],
        help="default sql-sie (or the --config file's); dqn, dqn-shared, dqn-sie are the deep "
        "methods (docs/dqn.md)",
    )
    t.add_argument("--agents", type=_int_ge(1), help="K agents (default 16)")
    t.add_argument(
        "--frames", type=_int_ge(1), help="deep methods: world steps to collect (default 1000000)"
    )
    _add_common(t)
    t.add_argument("--out", required=True, help="run folder")
    t.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its checkpoint (options may change only: "
        + ", ".join(RESUME_FREE)
        + ")",
    )
    t.add_argument(
        "--force",
        action="store_true",
        help="start over in a non-empty --out (removes the earlier run's files)",
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument(
        "--logger",
        choices=["csv", "tensorboard", "wandb"],
        help="also log every trial's episodes through TorchRL's loggers under DIR/logs (wandb offline)",
    )
    t.set_defaults(func=cmd_train)

    ev = sub.add_parser(
        "evaluate",
        help="greedy episodes of a trained run on maps: success, team steps, sum of costs, gap",
    )
    ev.add_argument("--run", required=True, help="run folder written by swarmq train")
    ev.add_argument(
        "--maps",
        help="heldout (deep default) | train (the run's own maps; tabular default) | paper | PATH "
        "(a folder of ASCII maps or a JSON list of maps)",
    )
    ev.add_argument("--n-maps", type=_int_ge(1), help="the first N maps (heldout default 100)")
    ev.add_argument("--episodes", type=_int_ge(1), default=1, help="greedy episodes per map")
    ev.add_argument(
        "--agent-blocking",
        action="store_true",
        help="deep runs: evaluate with agents blocking each other (POGEMA's rule), whatever the "
        "run was trained with",
    )
    ev.add_argument(
        "--epsilon",
        type=float,
        default=0.0,
        help="deep runs: act at random with this probability (0: greedy, the default); breaks the "
        "deterministic loops of a greedy network (docs/dqn.md)",
    )
    ev.add_argument("--seed", type=_int_ge(0), default=0, help="seed of those random actions")
    ev.add_argument("--out", required=True, help="FILE.json")
    ev.set_defaults(func=cmd_evaluate)

    sw = sub.add_parser(
        "sweep",
        help="a grid of training runs (cells) on Ray or locally: results.csv, results.json, report.md",
    )
    sw.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a swept config field (dotted), e.g. --grid world.agents=4,9,16; cells are the product",
    )
    sw.add_argument(
        "--zip",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="fields swept together (paired value by value) instead of crossed",
    )
    _add_common(sw)
    sw.add_argument(
        "--engine", choices=["ray", "local"], help="default ray when installed, else local"
    )
    sw.add_argument(
        "--address", help="join a running Ray cluster (ray start --head) at this address"
    )
    sw.add_argument(
        "--max-parallel",
        type=_int_ge(0),
        default=0,
        help="cells at once (0: as many as Ray's CPUs allow; local: 0 or 1 runs them one by one)",
    )
    sw.add_argument("--logger", choices=["csv", "tensorboard", "wandb"])
    sw.add_argument("--out", required=True, help="the sweep folder")
    sw.add_argument("--quiet", action="store_true")
    sw.set_defaults(func=cmd_sweep)

    r = sub.add_parser("render", help="animate the greedy policy of a trained run (.gif or .png)")
    r.add_argument("--run", required=True, help="run folder written by swarmq train")
    r.add_argument("--out", required=True, help="FILE.gif or FILE.png")
    r.add_argument("--trial", type=_int_ge(0), default=0)
    r.add_argument("--frames", type=_int_ge(2), default=120, help="at most this many GIF frames")
    r.set_defaults(func=cmd_render)

    w = sub.add_parser("world", help="print (and save) a world as ASCII with its lower bound")
    w.add_argument("--config", help="JSON/TOML of WorldConfig fields")
    w.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    w.add_argument("--out", help="save the world as JSON")
    w.set_defaults(func=cmd_world)

    rp = sub.add_parser("reproduce", help="the paper's experiments: tables, figures, statistics")
    rp.add_argument("what", choices=["roi", "exp1", "exp2", "exp3", "sensitivity", "all"])
    _add_common(rp)
    rp.add_argument("--out", required=True)
    rp.add_argument("--quiet", action="store_true")
    rp.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="where the sensitivity study's cells run (default local, one after another)",
    )
    rp.add_argument(
        "--fidelity",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with sensitivity: also run the fidelity sweeps (every open choice over a range, "
        "scored against Tables II and III; docs/reproduction.md). --no-fidelity: the table alone",
    )
    rp.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="throughput against a plain numpy/Python baseline")
    b.add_argument("--out", required=True)
    b.add_argument("--quick", action="store_true", help="fewer points, shorter measurements")
    b.add_argument("--exp1", action="store_true", help="also time a full default Experiment 1")
    b.add_argument("--device", help="cpu | cuda")
    b.add_argument(
        "--worlds", type=_int_list, help="comma-separated list of B (default 1,10,100,1000)"
    )
    b.add_argument(
        "--only",
        choices=["startup", "env", "dqn"],
        help="one part alone: startup (the README's main job, cold and warm), env (FormationEnv) "
        "or dqn (the deep loop, eager against compiled)",
    )
    b.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)
    b.set_defaults(func=cmd_bench)
    return p


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        return f"{e.strerror}: {e.filename}" if e.filename else e.strerror
    if isinstance(e, MemoryError):
        return "out of memory (reduce trials, episodes or the map size)"
    return " ".join(str(e).split()) or type(e).__name__


def main(argv=None) -> int:
    p = make_parser()
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"\nswarmq {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, OSError, MemoryError) as e:
        print(f"swarmq {args.cmd}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if "alloc" not in str(e).lower():
            raise
        print(f"swarmq {args.cmd}: error: out of memory ({_one_line(e)})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
