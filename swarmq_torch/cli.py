"""``swarmq`` command line: ``train``, ``evaluate``, ``render``, ``sweep``, ``reproduce``, ``bench``,
``world``.

Only argument handling lives here. The methods, their families and each family's options come from
the registry (:mod:`swarmq_torch.learn.registry`); every option's help is its config field's docstring;
one builder (:func:`build_config`) turns the arguments into a method's config; the work is in
:mod:`swarmq_torch.runs` and :mod:`swarmq_torch.study`.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

from swarmq_torch.config import (
    RENAMES_SEEN,
    apply_overrides,
    field_checks,
    field_docs,
    flatten,
    migrate,
    parse_assignment,
)
from swarmq_torch.learn import registry
from swarmq_torch.learn.tabular.config import load_config
from swarmq_torch.runs.evaluation import AGENT_NETWORKS, LOOP_WINDOW
from swarmq_torch.study import presets

DEFAULT_METHOD = "sql-sie"


def _int_ge(lo):
    """An integer option of at least ``lo`` (its upper bound is the field's, checked with its name)."""

    def f(s):
        try:
            v = int(s)
        except ValueError:
            shown = repr(s) if len(s) <= 40 else f"{s[:20]!r}... ({len(s)} characters)"
            raise argparse.ArgumentTypeError(f"expected an integer, got {shown}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    return f


def _help(cls, name: str) -> str:
    return field_docs(cls).get(name, "").replace("%", "%%")


def _add_common(p) -> None:
    """The options every command that builds a config takes."""
    rc = registry.TABULAR.config
    p.add_argument("--seed", type=_int_ge(0), help=_help(rc, "seed"))
    p.add_argument("--device", help=_help(rc, "device"))
    p.add_argument("--threads", type=_int_ge(1), help=_help(rc, "threads"))
    p.add_argument("--agents", type=_int_ge(1), help="K agents (sets task.world.agents)")
    p.add_argument(
        "--config", help="JSON or TOML file of config fields (a [task] table for the task)"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override one config field (JSON value, dotted key), e.g. --set task.world.width=20 "
        "--set task.rewards.bonus=none",
    )  # fmt: skip


def _add_family_options(p) -> None:
    """Each family's own options, in a group of its own (``--help`` shows which apply to which),
    and ``--preset`` (each preset names its family)."""
    p.add_argument(
        "--preset",
        help="a named set of config fields laid over --config, before --set ("
        + presets.describe().replace("%", "%%") + "; docs/reproduction.md, docs/dqn.md)",
    )  # fmt: skip
    for fam in registry.FAMILIES.values():
        names = ", ".join(m.name for m in registry.METHODS.values() if m.family is fam)
        g = p.add_argument_group(f"{fam.name} methods ({names})")
        checks = field_checks(fam.config)
        for opt in fam.options:
            kind = _int_ge(1) if opt.type == "int" else str
            choices = getattr(checks.get(opt.field), "choices", None)
            g.add_argument(opt.flag, type=kind, dest=_dest(opt), choices=choices,
                           help=_help(fam.config, opt.field))  # fmt: skip


def _dest(opt) -> str:
    return opt.flag.lstrip("-").replace("-", "_")


def _sets(args) -> list[tuple[str, object]]:
    return [parse_assignment(item) for item in (getattr(args, "set", None) or [])]


def _method_of(args, base: dict | None) -> str:
    """``--method``, else ``--set method=...``, else the resumed run's method, else the config
    file's, else the default."""
    if getattr(args, "method", None):
        return args.method
    given = [v for k, v in _sets(args) if k == "method"]
    if given:
        return given[-1]
    if base and isinstance(base.get("method"), str):
        return base["method"]
    if getattr(args, "config", None):
        m = load_config(args.config).get("method")
        if m is not None:
            return m
    return DEFAULT_METHOD


def build_config(args, base: dict | None = None, **fixed):
    """The config of a command: ``base`` (a resumed run's config), then the ``--config`` file, the
    ``--preset``, the explicit options, ``fixed`` (dotted keys) and the ``--set`` overrides, in that
    order; a key of an older version is moved to its new name first. An option of another family is
    refused, naming it."""
    m = registry.method(_method_of(args, base), "method")
    fam = m.family
    renamed = fam.config.RENAMED

    def lay(items) -> None:
        apply_overrides(d, migrate(dict(items), renamed, flat=True))

    d: dict = copy.deepcopy(base) if base else {}
    if getattr(args, "config", None):
        lay(flatten(load_config(args.config)).items())
    presets.apply_preset(d, getattr(args, "preset", None), fam.name, m.name)
    opts = {"seed": "seed", "device": "device", "threads": "threads", "agents": "task.world.agents",
            "train_task": "task.kind"}  # fmt: skip
    lay(
        (field, getattr(args, dest))
        for dest, field in opts.items()
        if getattr(args, dest, None) is not None
    )
    for other in registry.FAMILIES.values():
        for opt in other.options:
            v = getattr(args, _dest(opt), None)
            if v is None:
                continue
            if opt not in fam.options:
                sized = f"sized by {fam.options[0].flag}" if fam.options else "not sized that way"
                raise ValueError(f"{_dest(opt)}: an option of the {other.name} methods; "
                                 f"{m.name} is {sized}")  # fmt: skip
            lay([(opt.field, v)])
    lay({k: v for k, v in fixed.items() if v is not None}.items())
    lay(_sets(args))
    d["method"] = m.name
    return fam.config.from_dict(d)


def _note_renames() -> None:
    for old, new in sorted(RENAMES_SEEN.items()):
        print(f"note: {old!r} is now {new!r} (the old name still works)", file=sys.stderr)
    RENAMES_SEEN.clear()


# --------------------------------------------------------------------------- commands
def cmd_train(args) -> int:
    from swarmq_torch.runs.folder import RUN_FILES, RunFolder
    from swarmq_torch.runs.lifecycle import RunInterrupted, resume_point, train

    out = Path(args.out)
    if args.resume and args.force:
        raise ValueError("--resume and --force: give one (continue the run, or start it over)")
    if args.resume and args.branch_from is not None:
        raise ValueError("--resume and --branch-from: give one (continue the run in --out, or "
                         "the run in --branch-from into --out)")  # fmt: skip
    base = None
    if args.branch_from is not None and args.branch_from.strip() == "":
        raise ValueError("--branch-from: expected the path of a run folder, got ''")
    branch = args.branch_from is not None
    parent = Path(args.branch_from) if branch else (out if args.resume else None)
    if parent is not None:
        what = "branch_from" if branch else "resume"
        if not parent.is_dir():
            raise FileNotFoundError(f"{what}: no run folder {parent}")
        with RunFolder(
            parent, "branch_from" if branch else "out"
        ) as folder:  # refuse a folder another run holds before reading it
            base = resume_point(folder)[2].to_dict()
    cfg = build_config(args, base)
    _note_renames()
    try:
        res = train(cfg, out=out, resume=args.resume, force=args.force, progress=not args.quiet,
                    logger=args.logger, branch_from=args.branch_from)  # fmt: skip
    except RunInterrupted as e:
        if e.checkpoint is not None:
            msg = (f"interrupted: checkpoint saved in {e.checkpoint} ({e.unit} {e.done}); "
                   f"continue with: swarmq train --resume --out {out}")  # fmt: skip
        else:
            msg = ("interrupted before the first checkpoint: --resume starts the run again "
                   f"(swarmq train --resume --out {out})")  # fmt: skip
        print(f"\n{msg}", file=sys.stderr)
        return 130
    print("\n".join(res.summary_lines()))
    wrote = [n for n in RUN_FILES if n != "run.json" and (out / n).is_file()]
    print(f"wrote {out}/{', '.join(wrote)}")
    return 0


def _points(text: str | None, name: str) -> list | None:
    """``'x,y;x,y'`` as ``[[x, y], ...]`` (None stays None)."""
    if text is None:
        return None
    try:
        return [[int(c) for c in p.split(",")] for p in text.split(";") if p.strip()]
    except ValueError:
        raise ValueError(f"{name}: expected 'x,y;x,y' integer pairs, got {text!r}") from None


def cmd_evaluate(args) -> int:
    from swarmq_torch.io import atomic_write_text
    from swarmq_torch.runs.evaluation import evaluate_policy, evaluate_run
    from swarmq_torch.runs.folder import check_output_file

    if (args.run is None) == (args.policy is None):
        raise ValueError("run: give either --run DIR (a trained run) or --policy NAME (a baseline)")
    out = check_output_file(args.out)
    if args.policy is not None:
        if (args.epsilon or args.episodes != 1 or args.action_mask or args.agent_networks != "own"
                or args.loop_escape or args.loop_window != LOOP_WINDOW or args.give_way):  # fmt: skip
            raise ValueError("policy: --epsilon, --episodes, --action-mask, --agent-networks, "
                             "--loop-escape, --loop-window and --give-way apply to trained runs "
                             "only")  # fmt: skip
        route = move = None
        if args.task == "move":
            route = {"seed": args.seed, "sharing": args.route_sharing}
            if args.route_episodes is not None:
                route["episodes"] = args.route_episodes
            move = {"start": args.move_start, "waypoints": _points(args.waypoints, "waypoints")}
        elif args.move_start != "formed" or args.waypoints:
            raise ValueError("task: --move-start and --waypoints apply to --task move only")
        retrain = None
        if args.retrain_episodes is not None:
            retrain = {"episodes": args.retrain_episodes, "seed": args.seed}
        elif args.policy == "sql-sie":
            retrain = {"seed": args.seed}
        rep = evaluate_policy(args.policy, args.maps, args.n_maps, bool(args.agent_blocking),
                              task=args.task, route=route, move=move, retrain=retrain)  # fmt: skip
    else:
        rep = evaluate_run(args.run, args.maps, args.n_maps, args.episodes,
                           True if args.agent_blocking else None, args.epsilon, args.seed,
                           args.action_mask, args.agent_networks, args.loop_escape,
                           args.loop_window, args.give_way)  # fmt: skip
    atomic_write_text(out, json.dumps(rep, indent=2))

    def m(k):
        d = rep[k]
        return f"{d['mean']:.3f}" + ("" if d["std"] is None else f" +- {d['std']:.3f}")

    head = f"{rep['method']} on {rep['maps']} ({rep['success_rate']['n']} maps): success "
    if rep.get("task") == "move":
        print(head + f"{m('success_rate')}, makespan {m('makespan')}, sum of costs "
              f"{m('sum_of_costs')}, deviation {m('formation_deviation')}")  # fmt: skip
    else:
        print(head + f"{m('success_rate')}, team steps {m('team_steps')}, lower bound "
              f"{m('lower_bound')}, gap {m('optimality_gap')}")  # fmt: skip
    if rep.get("partial"):
        print(f"note: {rep['partial']}", file=sys.stderr)
    print(f"wrote {out}")
    return 0


def cmd_sweep(args) -> int:
    from swarmq_torch.study.sweep import sweep

    base = build_config(args).to_dict()
    _note_renames()
    rows = sweep(base, args.grid, args.zip, args.out, engine=args.engine, address=args.address,
                 max_parallel=args.max_parallel, logger=args.logger, quiet=args.quiet)  # fmt: skip
    failed = [r for r in rows if r["status"] == "failed"]
    print(f"wrote {args.out}/results.csv, results.json, report.md ({len(rows)} cells, "
          f"{len(failed)} failed)")  # fmt: skip
    return 1 if failed else 0


def cmd_render(args) -> int:
    from swarmq_torch.runs.render import render_move_policy, render_run

    if (args.run is None) == (args.policy is None):
        raise ValueError("run: give either --run DIR (a trained run) or --task move --policy NAME")
    if args.policy is not None:
        if args.task != "move":
            raise ValueError("policy: swarmq render --policy draws the moving task (--task move)")
        move = {"start": args.move_start, "waypoints": _points(args.waypoints, "waypoints")}
        path = render_move_policy(args.policy, args.out, args.maps, args.trial, args.frames, move,
                                  args.seed)  # fmt: skip
    else:
        path = render_run(args.run, args.out, trial=args.trial, max_frames=args.frames)
    print(f"wrote {path}")
    return 0


def cmd_world(args) -> int:
    from swarmq_torch.runs.folder import check_output_file
    from swarmq_torch.sim.world import WorldConfig, make_world

    d = apply_overrides(load_config(args.config) if args.config else {}, _sets(args))
    out = check_output_file(args.out) if args.out else None
    w = make_world(WorldConfig.from_dict(d, prefix=""))
    print(w.to_ascii(mark_areas=True))
    print(f"lower bound (bottleneck assignment of BFS distances): {w.lower_bound()} steps")
    if out is not None:
        w.save(out)
        print(f"wrote {out}")
    return 0


def cmd_reproduce(args) -> int:
    from swarmq_torch.study.experiments import reproduce

    cfg_base = build_config(args)
    if registry.family_of(cfg_base) is not registry.TABULAR:
        raise ValueError("method: the paper's experiments are tabular; give a tabular method")
    _note_renames()
    reproduce(args.what, cfg_base, args.out, quiet=args.quiet, engine=args.engine,
              fidelity=args.fidelity)  # fmt: skip
    return 0


def cmd_bench(args) -> int:
    from swarmq_torch.bench import run_bench

    run_bench(args.out, quick=args.quick, exp1=args.exp1, device=args.device or "cpu",
              worlds=args.worlds, smoke=args.smoke, only=args.only, rounds=args.rounds)  # fmt: skip
    return 0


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


def _rounds(s):
    try:
        n = int(s)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of rounds >= 1, got {s!r}")
    return n


# --------------------------------------------------------------------------- the parser
def _family_names() -> list[str]:
    from swarmq_torch.sim.families import FAMILIES

    return list(FAMILIES)


def _method_help() -> str:
    lines = [f"{m.name}: {m.summary}" for m in registry.METHODS.values()]
    return "; ".join(lines) + f" (default {DEFAULT_METHOD}, or the resumed run's or --config's)"


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmq",
        description="Swarm Q-learning for formation control: the tabular SQL, SQL-SAE, SQL-D, SQL-SIE "
        "and the deep dqn, dqn-shared, dqn-sie.",
    )
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train one method; writes config.json, episodes.csv, "
                       "summary.json, learning_curve.png, checkpoint.pt")  # fmt: skip
    t.add_argument(
        "--method", choices=list(registry.METHODS), metavar="METHOD", help=_method_help()
    )
    _add_common(t)
    t.add_argument("--task", dest="train_task", choices=["form", "move"],
                   help="task.kind: form (the paper's task, default) | move (the formed formation "
                   "travels to a goal region; the deep methods; docs/moving.md)")  # fmt: skip
    _add_family_options(t)
    t.add_argument("--out", required=True, help="run folder")
    resume_free = "; ".join(
        f"{f.name}: {', '.join(f.resume_free)}" for f in registry.FAMILIES.values()
    )
    t.add_argument("--resume", action="store_true",
                   help=f"continue the run in --out from its checkpoint (only these may change: "
                   f"{resume_free})")  # fmt: skip
    t.add_argument("--branch-from", metavar="RUN",
                   help="continue the run in folder RUN from its checkpoint into the new folder "
                   "--out, leaving RUN as it is (the same fields as --resume may change; the "
                   "branch names RUN in its run.json)")  # fmt: skip
    t.add_argument(
        "--force",
        action="store_true",
        help="start over in a non-empty --out (removes the earlier run's files and logs)",
    )
    t.add_argument("--quiet", action="store_true", help="no progress line")
    t.add_argument("--logger", choices=["csv", "tensorboard", "wandb"],
                   help="also log the run's scalars through TorchRL's loggers under DIR/logs "
                   "(wandb offline)")  # fmt: skip
    t.set_defaults(func=cmd_train)

    ev = sub.add_parser("evaluate", help="greedy episodes of a trained run on maps: success, team "
                        "steps, sum of costs, gap")  # fmt: skip
    ev.add_argument("--run", help="run folder written by swarmq train")
    ev.add_argument("--policy", choices=["planner", "target-path", "assigned-path", "walled-path",
                                         "planner-path", "sql-sie",
                                         "shortest", "leader", "sql-move", "guided"],
                    help="a policy that needs no run: planner (--task form: bottleneck "
                    "assignment + BFS paths in the env under the world's rules); target-path "
                    "(--task form: each agent along a shortest path to its nearest free target, "
                    "the task.target_path feature); assigned-path (--task form: the same to its "
                    "assigned target, task.path_to=assigned); walled-path (--task form: the same round the "
                    "finished agents, task.path_walls=finished); planner-path (--task form: the same on the "
                    "planner's distances, task.path_walls=planner); sql-sie (--task form: SQL-SIE "
                    "trained on each map first, 1 trial, --retrain-episodes); shortest, leader "
                    "(--task move: independent shortest paths; leader-follower); sql-move (--task "
                    "move: leader-follower on a route learned per map by K explorers with SIE "
                    "sharing; docs/moving.md); guided (--task move: every agent follows its slot "
                    "around the guide's reference, move.guide=route)")  # fmt: skip
    ev.add_argument("--task", choices=["form", "move"], default="form",
                    help="with --policy: form (phase 1, the paper's task) | move (the formed "
                    "formation travels to a goal region; maps default move-50-16)")  # fmt: skip
    ev.add_argument("--maps", help="heldout (deep default) | train (the run's own maps; tabular "
                    "default) | paper (--policy default) | a map family NAME[:train|validation|"
                    "heldout] (" + ", ".join(_family_names()) + ") | PATH (a folder of ASCII or "
                    "MovingAI maps, or a JSON list of maps)")  # fmt: skip
    ev.add_argument("--n-maps", type=_int_ge(1), help="the first N maps (heldout default 100)")
    ev.add_argument("--episodes", type=_int_ge(1), default=1, help="greedy episodes per map")
    ev.add_argument("--agent-blocking", action="store_true",
                    help="deep runs: evaluate with agents blocking each other (POGEMA's rule), "
                    "whatever the run was trained with")  # fmt: skip
    ev.add_argument("--epsilon", type=float, default=0.0,
                    help="deep runs: act at random with this probability (0: greedy, the default); "
                    "breaks the deterministic loops of a greedy network (docs/dqn.md)")  # fmt: skip
    ev.add_argument("--seed", type=_int_ge(0), default=0,
                    help="seed of those random actions, of sql-move's explorers and of sql-sie's "
                    "training")  # fmt: skip
    ev.add_argument("--action-mask", action="store_true",
                    help="deep runs: act only among the env's legal actions (no move into a wall), "
                    "whatever the run was trained with (DQNConfig.action_mask)")  # fmt: skip
    ev.add_argument("--agent-networks", choices=AGENT_NETWORKS, default="own",
                    help="deep runs with one network per agent (dqn, dqn-sie, ...), on maps of "
                    "another agent count: own (refused, the default) | cycle (agent k acts with "
                    "network k mod the run's K); on any maps: mean | max (every agent acts on "
                    "all the run's networks, their values pooled; docs/dqn.md)")  # fmt: skip
    ev.add_argument("--loop-escape", type=float, default=0.0, metavar="G",
                    help="deep runs with a path prior: an agent back on a cell it left n times in "
                    "its last --loop-window moves acts with the prior at path_prior * (1 + G * n), "
                    "so a greedy loop among free cells gives way to the target path (0: off; "
                    "docs/dqn.md)")  # fmt: skip
    ev.add_argument(
        "--loop-window",
        type=int,
        default=LOOP_WINDOW,
        metavar="N",
        help=f"the moves the loop escape looks back over (default {LOOP_WINDOW})",
    )
    ev.add_argument("--give-way", type=int, default=0, metavar="P",
                    help="deep runs acting on the action mask, with --agent-blocking: an agent that "
                    "chose a move onto a cell another agent held P steps in a row has those moves "
                    "masked out, so it steps aside (the planner's patience; 0: off; docs/dqn.md)")  # fmt: skip
    ev.add_argument("--move-start", choices=["formed", "base"], default="formed",
                    help="--task move: start formed in the ROI, or in the base (form, then move)")  # fmt: skip
    ev.add_argument("--waypoints", help="--task move: regions to pass formed before the goal, as "
                    "lower-left corners 'x,y;x,y' (each region the ROI's size)")  # fmt: skip
    ev.add_argument("--retrain-episodes", type=_int_ge(1),
                    help="--policy sql-sie: training episodes per map (default 4000)")  # fmt: skip
    ev.add_argument("--route-episodes", type=_int_ge(1),
                    help="sql-move: episodes of route learning per map (default 100)")  # fmt: skip
    ev.add_argument("--route-sharing", choices=["sie", "none"], default="sie",
                    help="sql-move: the explorers share their tables (sie, the default) or not")  # fmt: skip
    ev.add_argument("--out", required=True, help="FILE.json")
    ev.set_defaults(func=cmd_evaluate)

    sw = sub.add_parser("sweep", help="a grid of training runs (cells) on Ray or locally: "
                        "results.csv, results.json, report.md")  # fmt: skip
    sw.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a swept config field (dotted), e.g. --grid task.world.agents=4,9,16; "
                    "cells are the product")  # fmt: skip
    sw.add_argument(
        "--zip",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="fields swept together (paired value by value) instead of crossed",
    )
    sw.add_argument(
        "--method", choices=list(registry.METHODS), metavar="METHOD", help=_method_help()
    )
    _add_common(sw)
    _add_family_options(sw)
    sw.add_argument(
        "--engine", choices=["ray", "local"], help="default ray when installed, else local"
    )
    sw.add_argument(
        "--address", help="join a running Ray cluster (ray start --head) at this address"
    )
    sw.add_argument("--max-parallel", type=_int_ge(0), default=0,
                    help="cells at once (0: as many as Ray's CPUs allow; local: 0 or 1 runs them one "
                    "by one)")  # fmt: skip
    sw.add_argument("--logger", choices=["csv", "tensorboard", "wandb"])
    sw.add_argument("--out", required=True, help="the sweep folder")
    sw.add_argument("--quiet", action="store_true")
    sw.set_defaults(func=cmd_sweep)

    r = sub.add_parser("render", help="animate the greedy policy of a trained run, or a policy of "
                       "the moving task (.gif or .png)")  # fmt: skip
    r.add_argument("--run", help="run folder written by swarmq train")
    r.add_argument("--task", choices=["move"], help="with --policy: the moving task")
    r.add_argument("--policy", choices=["shortest", "leader", "sql-move", "guided"],
                   help="a moving-task policy to draw (no run needed)")  # fmt: skip
    r.add_argument("--maps", help="with --policy: a moving-task map set (default move-50-16)")
    r.add_argument("--move-start", choices=["formed", "base"], default="formed")
    r.add_argument("--waypoints", help="with --policy: 'x,y;x,y' (see swarmq evaluate)")
    r.add_argument("--seed", type=_int_ge(0), default=0, help="sql-move's explorers")
    r.add_argument("--out", required=True, help="FILE.gif or FILE.png")
    r.add_argument(
        "--trial",
        type=_int_ge(0),
        default=0,
        help="the trial's world (tabular), the held-out map (deep) or the map of --maps to show",
    )
    r.add_argument("--frames", type=_int_ge(2), default=120, help="at most this many GIF frames")
    r.set_defaults(func=cmd_render)

    w = sub.add_parser("world", help="print (and save) a world as ASCII with its lower bound")
    w.add_argument("--config", help="JSON/TOML of WorldConfig fields")
    w.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    w.add_argument("--out", help="save the world as JSON")
    w.set_defaults(func=cmd_world)

    rp = sub.add_parser("reproduce", help="the paper's experiments: tables, figures, statistics")
    rp.add_argument("what", choices=["roi", "exp1", "exp2", "exp3", "sensitivity", "all"])
    rp.add_argument("--method", help=argparse.SUPPRESS)
    _add_common(rp)
    _add_family_options(rp)
    rp.add_argument("--out", required=True)
    rp.add_argument("--quiet", action="store_true")
    rp.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="where the sensitivity study's cells run (default local, one after another)",
    )
    rp.add_argument("--fidelity", action=argparse.BooleanOptionalAction, default=True,
                    help="with sensitivity: also run the fidelity sweeps (every open choice over a "
                    "range, scored against Tables II and III; docs/reproduction.md). --no-fidelity: "
                    "the table alone")  # fmt: skip
    rp.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="throughput against a plain numpy/Python baseline")
    b.add_argument("--out", required=True)
    b.add_argument("--quick", action="store_true", help="fewer points, shorter measurements")
    b.add_argument("--exp1", action="store_true", help="also time a full default Experiment 1")
    b.add_argument("--device", help="cpu | cuda")
    b.add_argument(
        "--worlds", type=_int_list, help="comma-separated list of B (default 1,10,100,1000)"
    )
    b.add_argument("--only", choices=["startup", "env", "dqn"],
                   help="one part alone: startup (the README's main job, cold and warm), env "
                   "(FormationEnv) or dqn (the deep loop)")  # fmt: skip
    b.add_argument("--rounds", type=_rounds, default=1,
                   help="the deep loops measured this many times, in a rotated order each round "
                   "(the table reports medians and each round's ratio; default 1)")  # fmt: skip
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
    RENAMES_SEEN.clear()
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"\nswarmq {args.cmd}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, OSError, MemoryError, OverflowError) as e:
        print(f"swarmq {args.cmd}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if "alloc" not in str(e).lower():
            raise
        print(f"swarmq {args.cmd}: error: out of memory ({_one_line(e)})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
