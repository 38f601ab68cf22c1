"""``swarmq evaluate``: a trained run's greedy episodes on a set of maps, for every method, in the
metrics of :mod:`swarmq_torch.sim.metrics` (per map, then ``{"mean", "std", "n"}`` over maps).

A deep run is evaluated on ``heldout`` (default), ``train``, ``paper`` or maps from files
(:func:`swarmq_torch.sim.maps.load_maps`); a tabular run on its own maps (``train``, the default: its
tables hold one map each, so no other map is allowed). The run's family does the episodes (its
registered evaluator); this module checks the request and writes the report.

``evaluate_policy`` runs a policy that needs no training (the planner baseline,
:mod:`swarmq_torch.envs.planner`) on any map set, under the paper's rules and step limit (1000).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from swarmq_torch.config import err as _err
from swarmq_torch.learn.seam import POOLS
from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.runs.lifecycle import check_start_files
from swarmq_torch.sim.metrics import summarise
from swarmq_torch.sim.paths import MAX_GIVE_WAY

#: The most maps one evaluation takes (the held-out seeds are 2**31; this keeps a report finite).
MAX_MAPS = 100_000


@dataclass(frozen=True)
class EvalRequest:
    """What ``swarmq evaluate`` asks of a run (``where`` names the checkpoint in errors)."""

    maps: str | None = None
    n_maps: int | None = None
    episodes: int = 1
    agent_blocking: bool | None = None
    epsilon: float = 0.0
    seed: int = 0
    where: str = "checkpoint"
    action_mask: bool = False
    """Deep runs: act among the env's legal actions, whatever the run trained with."""
    agent_networks: str = "own"
    """Deep runs with one network per agent, on maps of another agent count: ``own`` refuses them;
    ``cycle`` lets agent ``k`` act with network ``k mod K`` (``K`` the run's agents). On any maps,
    ``mean`` and ``max`` let every agent act on all ``K`` networks' values, pooled by their mean
    or their element-wise max (``learn.seam.pool_agents``)."""
    loop_escape: float = 0.0
    """Deep runs with a path prior: its loop escape, the prior at ``beta * (1 + loop_escape * n)``
    for an agent back on a cell it left ``n`` times in its last ``loop_window`` moves (0: off)."""
    loop_window: int = 16
    """The moves the loop escape looks back over (``task.revisit_window``)."""
    give_way: int = 0
    """Deep runs acting on the action mask, with agent blocking: an agent that chose a move onto a
    cell another agent held this many steps in a row steps aside (``task.give_way``; 0: off)."""


#: ``EvalRequest.agent_networks``'s readings.
AGENT_NETWORKS = ("own", "cycle", *POOLS)
#: ``EvalRequest.loop_window``'s default: the moves the loop escape looks back over.
LOOP_WINDOW = EvalRequest.loop_window


def _bad_int(v, lo, hi) -> bool:
    return isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi


def _bad_number(v, lo, hi) -> bool:
    return isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi


def _check(n_maps, episodes, epsilon, seed, loop_escape=0.0, loop_window=LOOP_WINDOW,
           give_way=0) -> None:  # fmt: skip
    if n_maps is not None and _bad_int(n_maps, 1, MAX_MAPS):
        raise _err("n_maps", f"must be an integer in [1, {MAX_MAPS}], got {n_maps!r}")
    if _bad_int(episodes, 1, 10_000):
        raise _err("episodes", f"must be an integer in [1, 10000], got {episodes!r}")
    if _bad_number(epsilon, 0, 1):
        raise _err("epsilon", f"must be a number in [0, 1], got {epsilon!r}")
    if _bad_int(seed, 0, 2**32 - 1):
        raise _err("seed", f"must be an integer in [0, 2**32), got {seed!r}")
    check_loop_escape(loop_escape, loop_window)
    check_give_way(give_way)


def check_give_way(give_way) -> None:
    """``EvalRequest.give_way`` checked; the error names the field."""
    if _bad_int(give_way, 0, MAX_GIVE_WAY):
        raise _err("give_way", f"must be an integer in [0, {MAX_GIVE_WAY}] (steps), "
                               f"got {give_way!r}")  # fmt: skip


def check_loop_escape(loop_escape, loop_window=LOOP_WINDOW) -> None:
    """``EvalRequest.loop_escape`` and ``loop_window`` checked; errors name the field."""
    if _bad_number(loop_escape, 0, 1000):
        raise _err("loop_escape", f"must be a number in [0, 1000], got {loop_escape!r}")
    if _bad_int(loop_window, 1, 1024):
        raise _err("loop_window", f"must be an integer in [1, 1024], got {loop_window!r}")
    if loop_window != LOOP_WINDOW and not loop_escape:
        raise _err("loop_window", "is the window of the loop escape; give loop_escape > 0 too")


def evaluate_run(run: str | Path, maps: str | None = None, n_maps: int | None = None,
                 episodes: int = 1, agent_blocking: bool | None = None,
                 epsilon: float = 0.0, seed: int = 0, action_mask: bool = False,
                 agent_networks: str = "own", loop_escape: float = 0.0,
                 loop_window: int = LOOP_WINDOW, give_way: int = 0) -> dict:  # fmt: skip
    """Evaluate the run folder ``run`` (see the module docstring); returns the JSON-ready report.
    A run still training is evaluated at its last checkpoint, and the report says so."""
    _check(n_maps, episodes, epsilon, seed, loop_escape, loop_window, give_way)
    if not isinstance(action_mask, bool):
        raise _err("action_mask", f"must be true or false, got {action_mask!r}")
    if agent_networks not in AGENT_NETWORKS:
        raise _err("agent_networks", f"must be one of {', '.join(AGENT_NETWORKS)}, "
                                     f"got {agent_networks!r}")  # fmt: skip
    folder = RunFolder(run)
    if not (folder.path / "config.json").is_file():
        raise _err("run", f"{folder.path} holds no config.json (not a run folder)")
    ck = folder.checkpoint()
    check_start_files(folder, ck.config)
    info = folder.run_info() or {}
    req = EvalRequest(maps, n_maps, episodes, agent_blocking, epsilon, seed, ck.where, action_mask,
                      agent_networks, float(loop_escape), loop_window, give_way)  # fmt: skip
    worlds, rows, extra = ck.family.load("evaluator")(ck.config, ck.payload, req)
    task = ck.config.task
    per_map = [{"map": i, "seed": None if w is None else int(w.seed), **r}
               for i, (w, r) in enumerate(zip(worlds, rows))]  # fmt: skip
    rep = {"run": str(run), "method": ck.config.method, "task": task.kind,
           "maps": maps or ck.family.default_maps, "episodes": episodes,
           **summarise(rows, task.metrics), **extra, "per_map": per_map}  # fmt: skip
    if extra.get("agent_blocking") and task.kind == "form":
        rep.update(blocking_report(worlds, rows))
    if info.get("status") != "finished":
        unit = ck.family.unit
        rep["partial"] = (f"the run is not finished: evaluated at its last checkpoint "
                          f"({info.get(f'{unit}_done', '?')} {unit})")  # fmt: skip
    return rep


def evaluate_policy(policy: str, maps: str | None = None, n_maps: int | None = None,
                    agent_blocking: bool = False, max_steps: int = 1000,
                    task: str = "form", route: dict | None = None,
                    move: dict | None = None, retrain: dict | None = None) -> dict:  # fmt: skip
    """``swarmq evaluate --policy NAME``: one episode of a policy that needs no training on every
    map of ``maps``, each shape in its own env, under the paper's step limit (1000). ``task``
    ``form`` (the planner; maps default ``paper``: a family ``NAME[:SPLIT]``, ``paper`` or a PATH)
    or ``move`` (``shortest``, ``leader`` or ``sql-move``, which learns a route on every map first,
    with ``route`` the fields of its ``RouteConfig``; maps default ``move-50-16``, a moving-task set
    or a family, :mod:`swarmq_torch.sim.moving`; ``move``: the fields of its ``MoveConfig``, e.g.
    ``{"start": "base", "waypoints": [[20, 30]]}``). ``sql-sie`` (form) is SQL-SIE trained on
    every map first, ``retrain`` its ``{"episodes": E, "seed": S}`` (default 4000 and 0; every map's
    training seconds are its ``train_s``). ``wall_s``: the seconds it took, learning included."""
    import time

    t0 = time.perf_counter()
    from swarmq_torch.sim.task import TASK_KINDS

    if task not in TASK_KINDS:
        raise _err("task", f"unknown task {task!r}; tasks: {', '.join(TASK_KINDS)}")
    _check(n_maps, 1, 0.0, 0)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise _err("max_steps", f"must be an integer >= 1, got {max_steps!r}")
    run = _move_policy if task == "move" else _form_policy
    for name, v in (("route", route), ("move", move)):
        if v is not None and task != "move":
            raise _err(name, "applies to --task move only")
    if retrain is not None and task != "form":
        raise _err("retrain", "applies to --task form only")
    extra = {"route": route, "move": move} if task == "move" else {"retrain": retrain}
    worlds, rows, spec, metrics, info = run(policy, maps, n_maps, bool(agent_blocking), max_steps,
                                            **extra)  # fmt: skip
    per_map = [{"map": i, "seed": int(w.seed), **r} for i, (w, r) in enumerate(zip(worlds, rows))]
    rep = {"policy": policy, "method": policy, "task": task, "maps": spec, "episodes": 1,
           "agent_blocking": bool(agent_blocking), "max_steps": max_steps,
           **info, **summarise(rows, metrics), "per_map": per_map}  # fmt: skip
    if agent_blocking and task == "form":
        rep.update(blocking_report(worlds, rows))
    rep["wall_s"] = round(time.perf_counter() - t0, 3)
    return rep


def blocking_report(worlds, rows) -> dict:
    """With agent blocking: the maps no policy solves (``unsolvable_under_blocking``) and the
    success rate over the others (``success_rate_solvable``, ``{mean, std, n}``), the fair score
    where some maps are unsolvable by the rules (docs/maps.md)."""
    sealed = unsolvable_under_blocking(worlds)
    kept = [r for i, r in enumerate(rows) if i not in set(sealed)]
    solvable = summarise(kept, ("success_rate",))["success_rate"] if kept else None
    return {"unsolvable_under_blocking": sealed, "success_rate_solvable": solvable}


def unsolvable_under_blocking(worlds) -> list[int]:
    """The maps no policy solves when agents block each other (a target behind other targets,
    :func:`~swarmq_torch.sim.bounds.sealed_targets`)."""
    from swarmq_torch.sim.bounds import sealed_targets

    return [i for i, w in enumerate(worlds)
            if w is not None and sealed_targets(w.obstacles, w.starts, w.targets).any()]  # fmt: skip


#: The learned baselines of the form task: the tabular method retrained on every map (one trial)
#: before its greedy episode there (``swarmq evaluate --policy sql-sie``).
RETRAINED = ("sql-sie",)
#: Episodes of that training per map when none are given (the README's main job per trial).
RETRAIN_EPISODES = 4000
#: The observation of the env a policy without a network runs in (it reads the state only).
POLICY_OBS = "coords"


def _form_policy(policy, maps, n_maps, blocking, max_steps, retrain=None):
    from swarmq_torch.envs.planner import POLICIES
    from swarmq_torch.envs.rollout import greedy_episodes
    from swarmq_torch.sim.dynamics import sql_rewards
    from swarmq_torch.sim.maps import group_by_shape
    from swarmq_torch.sim.metrics import EVAL_METRICS
    from swarmq_torch.sim.task import TaskConfig

    if policy not in POLICIES and policy not in RETRAINED:
        raise _err("policy", f"{policy!r} is no policy of the form task; policies: "
                             f"{', '.join((*POLICIES, *RETRAINED))}")  # fmt: skip
    if retrain is not None and policy not in RETRAINED:
        raise _err("retrain", f"applies to {', '.join(RETRAINED)} only, not to {policy}")
    spec = maps or "paper"
    # The path followers read the env's target path, the planner its own BFS fields: none reads
    # the observation, so the env builds the smallest one (the one-hot cell was most of a step's
    # time on 100 x 100 maps).
    task = TaskConfig(max_steps=max_steps, agent_blocking=blocking, obs=POLICY_OBS,
                      **getattr(POLICIES.get(policy), "task", {}))  # fmt: skip
    task = task.resolved(sql_rewards(), "free")
    worlds = task.map_set(spec, n_maps)
    if policy in RETRAINED:
        unknown = sorted(set(retrain or {}) - {"episodes", "seed"})
        if unknown:
            raise _err("retrain", f"unknown field {unknown[0]!r}; fields: episodes, seed")
        info = {"retrain": {"method": policy, **(retrain or {})}}
        info["retrain"].setdefault("episodes", RETRAIN_EPISODES)
        info["retrain"].setdefault("seed", 0)
        rows = [_retrained_row(w, task, **info["retrain"]) for w in worlds]
        return worlds, rows, spec, (*EVAL_METRICS, "train_s"), info
    rows: list[dict] = [{}] * len(worlds)
    for _shape, idx in group_by_shape(worlds).items():
        part = [worlds[i] for i in idx]
        for i, r in zip(idx, greedy_episodes(POLICIES[policy](), part, task)):
            rows[i] = r
    return worlds, rows, spec, EVAL_METRICS, {}


def _retrained_row(world, task, method: str, episodes: int, seed: int) -> dict:
    """The metrics of ``method`` trained on ``world`` alone (1 trial of ``episodes``, under
    ``task``'s step limit and blocking rule), then one greedy episode there; ``train_s``: the
    seconds of that training."""
    import time

    from swarmq_torch.learn import registry
    from swarmq_torch.runs.lifecycle import train
    from swarmq_torch.sim.metrics import map_row

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise _err("retrain.episodes", f"must be an integer >= 1, got {episodes!r}")
    fam = registry.method(method, "policy").family
    cfg = fam.config.from_dict({
        "method": method, "trials": 1, "episodes": episodes, "seed": seed, "eval_episodes": 1,
        "task": {"world": world.to_config(), "max_steps": task.max_steps,
                 "agent_blocking": task.agent_blocking},
    })  # fmt: skip
    t0 = time.perf_counter()
    ev = train(cfg).evaluation
    row = map_row(world, float(ev["success"].double().mean()),
                  float(ev["on_targets"].double().mean()) / world.n_agents,
                  float(ev["team_steps"].double().mean()),
                  float(ev["agent_steps"].double().mean()))  # fmt: skip
    return {**row, "train_s": round(time.perf_counter() - t0, 3)}


def _move_policy(policy, maps, n_maps, blocking, max_steps, route=None, move=None):
    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.sim.move_policies import policy_maker, policy_move
    from swarmq_torch.sim.moving import MOVE_METRICS, MoveConfig, move_maps

    maker, used = policy_maker(policy, route)
    info = {} if used is None else {"route": used}
    spec = maps or "move-50-16"
    mc = policy_move(policy, MoveConfig.from_dict(move or {}))
    if move or mc.guide != "none":
        info["move"] = dataclasses.asdict(mc)
    mms = move_maps(spec, 100 if n_maps is None else n_maps, mc)
    rows = run_episodes(maker, mms, max_steps, blocking, move=mc)
    return [m.world for m in mms], rows, spec, MOVE_METRICS, info
