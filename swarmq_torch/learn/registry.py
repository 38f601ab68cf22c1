"""The method registry: every method, tabular and deep, in one table.

A :class:`Family` is what the run lifecycle, the CLI, the sweeps and the evaluation need to know of a
kind of learner: its config class, its trainer and evaluator (imported when first used, so the command
line starts without TorchRL), the config fields that may change on resume, the unit a run is sized in,
and the command-line options that set its fields. A :class:`Method` is a name in a family with its
line of documentation. Adding a method is one :func:`register` call; nothing else tells methods apart.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from swarmq_torch.config import err
from swarmq_torch.learn.deep.config import DEEP_SPECS, DQN_METHODS, SIE_RULE, DQNConfig
from swarmq_torch.learn.tabular.config import METHODS as TABULAR_SPECS
from swarmq_torch.learn.tabular.config import TrainConfig


@dataclass(frozen=True)
class Option:
    """A command-line option of a family: ``--flag`` sets the config field ``field`` (dotted), its
    help is the field's docstring."""

    flag: str
    field: str
    type: str = "int"  # int | str


@dataclass(frozen=True)
class Family:
    name: str
    config: type
    #: ``"module:attr"`` of the trainer class (built as ``Trainer(cfg)``).
    trainer: str
    #: ``"module:attr"`` of the evaluator: ``(config, payload, request) -> (worlds, rows)``, the rows
    #: of ``swarmq evaluate`` (runs/evaluation.py).
    evaluator: str
    #: ``"module:attr"``: ``(config, payload, run_id, where) -> result``, what ``load_run`` returns.
    loader: str
    #: ``"module:attr"``: ``(checkpoint, index, seed) -> (world, trajectory [T, K], title)``, one
    #: greedy episode for ``swarmq render``.
    trajectory: str
    #: Config fields (top-level names) that may change when a run resumes: they change nothing that
    #: is learned.
    resume_free: tuple[str, ...]
    #: What a run counts: episodes (per world) or frames (world steps).
    unit: str
    #: The config field that sizes a run in ``unit``.
    size_field: str
    #: The config field of the units between two checkpoints.
    checkpoint_field: str
    #: Its own command-line options (``swarmq train --help`` groups them by family).
    options: tuple[Option, ...] = ()
    #: The map set ``swarmq evaluate`` uses when none is named.
    default_maps: str = "train"
    #: ``"module:attr"``: ``(config) -> {file name: text}``, files the run folder gets at the start
    #: (and that are checked when the run is read back), or None.
    start_files: str | None = None
    #: ``"module:attr"``: ``(name, saved text, text) -> bool``, whether a start file read back is
    #: the one the config gives (None: the same text).
    start_check: str | None = None
    #: ``"module:attr"``: ``(saved config dict) -> dict``, a run folder's saved config in today's
    #: names (None: as it is).
    saved: str | None = None

    def files_at_start(self, cfg) -> dict[str, str]:
        return self.load("start_files")(cfg) if self.start_files else {}

    def same_start_file(self, name: str, saved: str, text: str) -> bool:
        return self.load("start_check")(name, saved, text) if self.start_check else saved == text

    def load(self, what: str):
        mod, attr = getattr(self, what).split(":")
        obj = importlib.import_module(mod)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj


@dataclass(frozen=True)
class Method:
    name: str
    family: Family
    summary: str
    paper: bool = False
    traits: dict = field(default_factory=dict)


TABULAR = Family(
    name="tabular",
    config=TrainConfig,
    trainer="swarmq_torch.learn.tabular.trainer:TabularTrainer",
    evaluator="swarmq_torch.learn.tabular.trainer:evaluate_payload",
    loader="swarmq_torch.learn.tabular.trainer:result_from_payload",
    trajectory="swarmq_torch.learn.tabular.trainer:greedy_trajectory",
    resume_free=(
        "episodes",
        "backend",
        "device",
        "threads",
        "chunk_steps",
        "checkpoint_every",
        "eval_episodes",
        "floor_episode",
        "metric_unfinished",
        "metric_failed",
        "metric_success",
    ),  # fmt: skip
    unit="episodes",
    size_field="episodes",
    checkpoint_field="checkpoint_every",
    options=(
        Option("--trials", "trials"),
        Option("--episodes", "episodes"),
        Option("--backend", "backend", "str"),
    ),
)
DEEP = Family(
    name="deep",
    config=DQNConfig,
    trainer="swarmq_torch.learn.deep.trainer:DeepTrainer",
    evaluator="swarmq_torch.learn.deep.trainer:evaluate_payload",
    loader="swarmq_torch.learn.deep.trainer:LoadedPolicy.from_payload",
    trajectory="swarmq_torch.learn.deep.trainer:greedy_trajectory",
    resume_free=("frames", "device", "threads", "checkpoint_frames", "eval_maps", "log_seconds"),
    unit="frames",
    size_field="frames",
    checkpoint_field="checkpoint_frames",
    options=(Option("--frames", "frames"),),
    default_maps="heldout",
    start_files="swarmq_torch.learn.deep.trainer:start_files",
    start_check="swarmq_torch.learn.deep.trainer:same_start_file",
    saved="swarmq_torch.learn.deep.config:read_saved",
)
FAMILIES = {f.name: f for f in (TABULAR, DEEP)}

METHODS: dict[str, Method] = {}


def register(m: Method) -> Method:
    if m.name in METHODS:
        raise AssertionError(f"method {m.name!r} is registered twice")
    choices = m.family.config.__dataclass_fields__["method"].metadata["check"].choices
    if m.name not in choices:
        raise AssertionError(f"method {m.name!r} is not a choice of {m.family.config.__name__}")
    METHODS[m.name] = m
    return m


_TABULAR_DOCS = {
    "sql": "SQL (Algorithm 1): one Q-table per agent over the whole grid, team bonus",
    "sql-sae": "SQL with Iima and Kuroe's sharing across W learning worlds (SAE)",
    "sql-d": "SQL-D: the search space decomposed at the ROI, pre-trained ROI tables (Eq. 5)",
    "sql-sie": "SQL-SIE (Algorithm 2): SQL-D with sharing within a world (Eq. 6)",
    "sql-d-sae": "SQL-D with SAE sharing across W learning worlds",
}
for _name, _spec in TABULAR_SPECS.items():
    register(Method(_name, TABULAR, _TABULAR_DOCS[_name], _spec.paper, vars(_spec)))
_DEEP_DOCS = {
    "dqn": "one Q-network per agent, no sharing (the deep SQL)",
    "dqn-shared": "one Q-network for every agent (parameter sharing)",
    "dqn-sie": "one Q-network per agent with knowledge sharing: the sharing study's rule "
    f"({SIE_RULE}, docs/dqn.md)",
    "dqn-sie-distill": "one Q-network per agent and deep Eq. 6 by periodic distillation toward the "
    "max (dqn-sie before 2026-12-21)",
    "dqn-sie-target": "one Q-network per agent, deep Eq. 6 in the TD target: the max over the agents' "
    "target networks",
    "dqn-se": "one Q-network per agent, each learning from every agent's transitions (SEAC's shared "
    "experience)",
    "dqn-se-max": "dqn-se with dqn-sie-target's max in the TD target",
    "dqn-se-max-late": "dqn-se-max with the max in the TD target only once epsilon is at its floor "
    "(dqn-se before)",
}
for _name in DQN_METHODS:
    register(Method(_name, DEEP, _DEEP_DOCS[_name], traits=vars(DEEP_SPECS[_name])))


def method(name: str, field_name: str = "method") -> Method:
    """The registered method ``name``, or an error naming ``field_name`` with the choices."""
    if not isinstance(name, str) or name not in METHODS:
        raise err(field_name, f"got {name!r}, allowed values are {', '.join(map(repr, METHODS))}")
    return METHODS[name]


def family_of(cfg) -> Family:
    for f in FAMILIES.values():
        if type(cfg) is f.config:
            return f
    raise TypeError(f"config: {type(cfg).__name__} is not the config of a registered family")


def saved_config_from_dict(d: dict):
    """The config of a run folder's saved ``d`` (its config.json, a checkpoint's config), in the
    names of today (``Family.saved``: a method renamed since the run was written)."""
    m = METHODS.get(d.get("method")) if isinstance(d, dict) else None
    if m is not None and m.family.saved:
        d = m.family.load("saved")(d)
    return config_from_dict(d)


def config_from_dict(d: dict, default_method: str = "sql-sie"):
    """The config of ``d`` in its method's family (``d["method"]``, default ``default_method``)."""
    if not isinstance(d, dict):
        raise err("config", f"expected a table of config fields, got {type(d).__name__}")
    m = method(d.get("method", default_method))
    return m.family.config.from_dict({**d, "method": m.name})
