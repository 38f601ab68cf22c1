"""Presets: named sets of config fields (dotted keys), laid over the defaults before ``--set``.

A preset belongs to one family of methods (learn/registry.py). Each field of a tabular preset says
where the paper allows it (its sentence) or that the paper leaves it unstated; each field of a deep
preset says which measurement chose it (docs/dqn.md). The defaults themselves stay the plain reading
(docs/methods.md), and the deep defaults stay the config the regression pins hold.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from swarmq_torch.config import apply_overrides, err


@dataclass(frozen=True)
class Preset:
    name: str
    summary: str
    #: ``{dotted field: value}``
    fields: dict
    #: ``{dotted field: why}``: the paper's sentence that allows the value, or "unstated" (tabular);
    #: the measurement that chose it (deep).
    cites: dict
    #: The family (``registry.FAMILIES``) whose methods take it.
    family: str = "tabular"


PRESETS: dict[str, Preset] = {}


def register(p: Preset) -> Preset:
    missing = set(p.fields) ^ set(p.cites)
    if missing:
        raise AssertionError(f"preset {p.name}: fields and citations differ on {sorted(missing)}")
    PRESETS[p.name] = p
    return p


def apply_preset(d: dict, name: str | None, family: str = "tabular", method: str = "") -> dict:
    """``d`` (a config dict of ``family``) with preset ``name`` laid over it (in place; returned).
    A preset of another family is refused, naming ``--preset`` and the method."""
    if name is None:
        return d
    if name not in PRESETS:
        raise err("--preset", f"got {name!r}, allowed values are {', '.join(map(repr, PRESETS))}")
    p = PRESETS[name]
    if p.family != family:
        ours = [q.name for q in PRESETS.values() if q.family == family]
        raise err("--preset", f"{name!r} is a preset of the {p.family} methods; {method or family} "
                  f"takes {', '.join(map(repr, ours)) or 'none'}")  # fmt: skip
    return apply_overrides(d, copy.deepcopy(p.fields))


def describe() -> str:
    return "; ".join(f"{p.name} ({p.family}): {p.summary}" for p in PRESETS.values())


#: Found by ``swarmq reproduce sensitivity`` (docs/reproduction.md, "Fidelity sweeps"): the finalist
#: closest to Tables II and III (10 trials x 10 000 episodes) among the readings that the text allows
#: and that count every trial.
register(
    Preset(
        "paper-closest",
        "q_init=0.001, metric_failed=excluded: the reading closest to Tables II and III",
        {"q_init": 0.001, "metric_failed": "excluded"},
        {
            "q_init": "unstated: Algorithms 1 and 2 say only 'Initialize the states and the Q-table "
            "for an agent'",
            "metric_failed": "unstated: Table II is 'the average number of steps after the minimum "
            "exploration rate has been reached'; Section V.A: 'A successful episode is the one with "
            "all targets occupied ... The number of actions of the last agent to finish the goal is "
            "considered as mission completion time for team' (a failed episode has no such time)",
        },
    )
)


#: The recipe of docs/dqn.md ("The assigned target path and the path prior"): chosen on validation
#: maps only (seed 0 pilots), then measured on 100 held-out maps per family over 5 seeds.
_SUITE_WHY = "docs/dqn.md, 'The assigned target path and the path prior': "
register(
    Preset(
        "suite",
        "the deep recipe that solves the map suite zero-shot: the target path to the assigned "
        "target, the last move, the action mask, path_prior=1.0, trained on mazes, 200 000 frames",
        {
            "frames": 200000,
            "task.target_path": True,
            "task.last_move": True,
            "task.path_to": "assigned",
            "path_prior": 1.0,
            "action_mask": True,
            "eps_frames": 100000,
            "task.maps.families": "maze",
            "task.max_steps": 600,
            "eval_maps": 20,
        },
        {
            "frames": _SUITE_WHY + "the 5-seed table is at 200 000 frames (2-4 minutes here)",
            "task.target_path": _SUITE_WHY + "a planner feature (a shortest path's moves); the "
            "action-mask recipe without it solved no maze or rooms map over 5 seeds",
            "task.last_move": _SUITE_WHY + "in every pilot's observation",
            "task.path_to": _SUITE_WHY + "the assigned target lifts mazes from 0.05 to 0.30-0.50",
            "path_prior": _SUITE_WHY + "HAQL xi 0.1 / 0.3 / 1.0 gave validation means 0.72 / 0.89 "
            "/ 0.99",
            "action_mask": _SUITE_WHY + "no move into a wall; alone it lifted the default "
            "network's held-out success to 0.98",
            "eps_frames": _SUITE_WHY + "epsilon reaches its floor at half the frames",
            "task.maps.families": _SUITE_WHY + "with the prior, mazes beat the mixture on "
            "validation (0.65 against 0.20 in the values form); HAQL was piloted on mazes only",
            "task.max_steps": _SUITE_WHY + "maze bounds average 249 team steps; 600 leaves room",
            "eval_maps": _SUITE_WHY + "the run's own held-out check, 20 maps",
        },
        family="deep",
    )
)

#: The same recipe for worlds where agents block each other (docs/dqn.md, "The walled target path"):
#: the path goes round the finished agents; chosen on validation maps over 5 seeds.
_WALLS_WHY = "docs/dqn.md, 'The walled target path': "
_suite = PRESETS["suite"]
register(
    Preset(
        "suite-blocking",
        "the suite recipe with agent blocking: the target path round the finished agents "
        "(task.path_walls=finished), path_prior=1.0, trained on mazes, 200 000 frames",
        {**_suite.fields, "task.agent_blocking": True, "task.path_walls": "finished"},
        {
            **_suite.cites,
            "task.agent_blocking": _WALLS_WHY + "POGEMA's rule: a move onto another agent fails",
            "task.path_walls": _WALLS_WHY + "on random maps 59 of 70 stuck agents had a path "
            "through a finished agent; validation mean over 6 families 0.855 against 0.649 for "
            "the plain path (xi = 1.0 against 0.754 at xi = 0.3)",
            "path_prior": _WALLS_WHY + "xi = 1.0 beat xi = 0.3 on validation (0.855 against "
            "0.754, p = 0.003)",
        },
        family="deep",
    )
)

#: The blocking recipe trained on a mixture of mazes and random maps, with the planner's distances
#: in the path (docs/dqn.md, "Random maps in training, on the walled path"): chosen on validation
#: maps over 5 seeds against ``suite-blocking``, which stays as it was measured.
_MIX_WHY = "docs/dqn.md, 'Random maps in training, on the walled path': "
_blocking = PRESETS["suite-blocking"]
register(
    Preset(
        "suite-blocking-mix",
        "suite-blocking trained on mazes and random maps (task.maps.families=maze,random-10,"
        "random-20), the target path on the planner's distances (task.path_walls=planner)",
        {
            **_blocking.fields,
            "task.maps.families": "maze,random-10,random-20",
            "task.path_walls": "planner",
        },
        {
            **_blocking.cites,
            "task.maps.families": _MIX_WHY + "with the path right on random maps, the mixture "
            "lifts them and no longer costs the mazes; validation mean over 6 families 0.883 "
            "against 0.855 (p = 0.017, 5 seeds)",
            "task.path_walls": _MIX_WHY + "round the finished agents and, where a path can, the "
            "other free targets; the mixture with the finished agents alone: 0.879 (p = 0.026)",
        },
        family="deep",
    )
)

#: The mixture recipe with a second training pool of 64 agents on ``large-64``'s maps, a quarter of
#: the 16-agent pool's share, in bfloat16 (docs/dqn.md, "A smaller share of the second pool"): chosen
#: on validation maps over 5 seeds against the recipe and the 64-agent runs, both kept as they were
#: measured; at 10 seeds its paths condition is not confirmed ("The preset at 10 seeds").
_BOTH_WHY = "docs/dqn.md, 'A smaller share of the second pool': "
_mixture = PRESETS["suite-blocking-mix"]
_second = {"mix.agents": 64, "mix.families": "large-64", "mix.width": 100, "mix.height": 100,
           "mix.roi_size": 16, "mix.base_size": 16}  # fmt: skip
_share = {"mix.num_envs": 2, "mix.batch_size": 4}
register(
    Preset(
        "suite-blocking-both",
        "suite-blocking-mix with a second training pool of 64 agents on large-64's 100 x 100 "
        "maps (mix.agents=64, the 16 networks cycled over them; 2 worlds, 4 world transitions "
        "per gradient step), in bfloat16",
        {**_mixture.fields, **_second, **_share, "precision": "bfloat16"},
        {
            **_mixture.cites,
            **{
                k: _BOTH_WHY + "trained on 16 agents alone the recipe collapses on some seeds' "
                "large-64 maps; trained on 64 alone it loses random maps and mazes"
                for k in _second
            },
            **{
                k: _BOTH_WHY + "a quarter of the first pool's agent transitions and rows per step "
                "kept the 16-agent paths level on every validation family at 5 seeds (at 10, 1 % "
                "longer on rooms and mazes, p <= 0.020: 'The preset at 10 seeds'); half of them "
                "or all lengthen them on six families of eight (10 seeds each)"
                for k in _share
            },
            "precision": _BOTH_WHY + "the study's runs; docs/benchmarks.md, 'bfloat16 hidden "
            "layers' (on a CPU without bfloat16 instructions torch emulates the type: give "
            "--set precision=float32)",
        },
        family="deep",
    )
)
