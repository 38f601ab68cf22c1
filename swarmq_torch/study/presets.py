"""Presets: named sets of config fields (dotted keys), laid over the defaults before ``--set``.

Each field of a preset says where the paper allows it (its sentence) or that the paper leaves it
unstated. The defaults themselves stay the plain reading (docs/methods.md).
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
    #: ``{dotted field: the paper's sentence that allows the value, or "unstated"}``
    cites: dict


PRESETS: dict[str, Preset] = {}


def register(p: Preset) -> Preset:
    missing = set(p.fields) ^ set(p.cites)
    if missing:
        raise AssertionError(f"preset {p.name}: fields and citations differ on {sorted(missing)}")
    PRESETS[p.name] = p
    return p


def apply_preset(d: dict, name: str | None) -> dict:
    """``d`` (a config dict) with preset ``name`` laid over it (in place; returned)."""
    if name is None:
        return d
    if name not in PRESETS:
        raise err("--preset", f"got {name!r}, allowed values are {', '.join(map(repr, PRESETS))}")
    return apply_overrides(d, copy.deepcopy(PRESETS[name].fields))


def describe() -> str:
    return "; ".join(f"{p.name}: {p.summary}" for p in PRESETS.values())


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
