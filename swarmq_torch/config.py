"""Validated configuration dataclasses: typed field checks, loading from dicts and files, dotted overrides.

Every field of a config dataclass declares its check in its metadata (``field(metadata=Int(1))``), so
one loop validates a whole config and the tests generate bad values for every field from the same
declarations (a new field is covered automatically). Checks are strict: a boolean is never taken as
an integer, a string never as a boolean, and every float is finite. This module knows nothing about
worlds or learning.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
from pathlib import Path
from typing import Any

#: Largest integer any count field accepts (keeps every counter inside int32 and the kernels' int64).
INT_MAX = 2**31 - 1
#: Seeds key 32-bit random streams: a seed is in ``[0, SEED_MAX]`` (2**32 would equal 0 otherwise).
SEED_MAX = 2**32 - 1


class ConfigError(ValueError):
    """A bad configuration value; ``field`` is its dotted name (e.g. ``world.seed``)."""

    def __init__(self, field: str, msg: str):
        self.field, self.msg = field, msg
        super().__init__(f"{field}: {msg}")

    def within(self, prefix: str) -> ConfigError:
        return ConfigError(f"{prefix}.{self.field}" if prefix else self.field, self.msg)


def err(field: str, msg: str) -> ConfigError:
    return ConfigError(field, msg)


def check_choice(name: str, value, allowed) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise err(name, f"got {value!r}, allowed values are {', '.join(map(repr, allowed))}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# --------------------------------------------------------------------------- field checks
@dataclasses.dataclass(frozen=True)
class Check:
    """Validates (and normalises) one field. ``optional``: ``None`` is allowed."""

    optional: bool = dataclasses.field(default=False, kw_only=True)

    def __call__(self, name: str, v):
        if v is None:
            if self.optional:
                return None
            raise err(name, f"is required, got None ({self.describe()})")
        return self.check(name, v)

    def check(self, name: str, v):  # pragma: no cover - overridden
        return v

    def describe(self) -> str:
        return "a value"

    def bad_values(self) -> list:
        """Values this check must refuse (used by the tests)."""
        return [] if self.optional else [None]


@dataclasses.dataclass(frozen=True)
class Int(Check):
    lo: int = 0
    hi: int = INT_MAX

    def describe(self) -> str:
        return f"an integer in [{self.lo}, {self.hi}]"

    def check(self, name, v):
        if not _is_int(v) or not (self.lo <= v <= self.hi):
            shown = (
                f"an integer of {len(str(v))} digits" if _is_int(v) and abs(v) > 10**30 else repr(v)
            )
            raise err(name, f"must be {self.describe()}, got {shown}")
        return v

    def bad_values(self) -> list:
        out = [*super().bad_values(), "3", 1.5, 2.0, True, float("nan"), [1]]
        out += [self.lo - 1, self.hi + 1]
        return out


@dataclasses.dataclass(frozen=True)
class Float(Check):
    lo: float = -1e6
    hi: float = 1e6
    lo_open: bool = False
    hi_open: bool = False

    def describe(self) -> str:
        lb, rb = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"a finite number in {lb}{self.lo}, {self.hi}{rb}"

    def check(self, name, v):
        try:
            ok = _is_real(v) and math.isfinite(v)
        except OverflowError:  # an integer too large for a float (e.g. 400 digits)
            raise err(
                name, f"must be {self.describe()}, got an integer of {len(str(v))} digits"
            ) from None
        if ok:
            ok = (v > self.lo if self.lo_open else v >= self.lo) and (
                v < self.hi if self.hi_open else v <= self.hi
            )
        if not ok:
            raise err(name, f"must be {self.describe()}, got {v!r}")
        return float(v)

    def bad_values(self) -> list:
        out = [*super().bad_values(), "0.5", True, float("nan"), float("inf"), -float("inf")]
        out += [1e39, -1e39, [0.5]]
        if self.lo_open:
            out.append(self.lo)
        if self.hi_open:
            out.append(self.hi)
        return out


@dataclasses.dataclass(frozen=True)
class Bool(Check):
    def describe(self) -> str:
        return "true or false"

    def check(self, name, v):
        if not isinstance(v, bool):
            raise err(name, f"must be {self.describe()} (a boolean), got {v!r}")
        return v

    def bad_values(self) -> list:
        return [*super().bad_values(), "false", "true", 0, 1, 1.0]


@dataclasses.dataclass(frozen=True)
class Choice(Check):
    choices: tuple = ()

    def describe(self) -> str:
        return "one of " + ", ".join(map(repr, self.choices))

    def check(self, name, v):
        check_choice(name, v, self.choices)
        return v

    def bad_values(self) -> list:
        return [*super().bad_values(), "no-such-choice", 5, True]


@dataclasses.dataclass(frozen=True)
class Device(Check):
    def describe(self) -> str:
        return "'cpu', 'cuda' or 'cuda:N'"

    def check(self, name, v):
        if not isinstance(v, str) or not re.fullmatch(r"cpu|cuda(:\d+)?", v):
            raise err(name, f"got {v!r}, allowed values are {self.describe()}")
        return v

    def bad_values(self) -> list:
        return [*super().bad_values(), "tpu", "cudax", 0, True]


@dataclasses.dataclass(frozen=True)
class Points(Check):
    """A list of ``[x, y]`` integer pairs (cells)."""

    def describe(self) -> str:
        return "a list of [x, y] integer pairs"

    def check(self, name, v):
        out = []
        if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__iter__"):
            raise err(name, f"expected {self.describe()}, got {v!r}")
        for p in v:
            if isinstance(p, (str, bytes, dict)) or not hasattr(p, "__len__") or len(p) != 2:
                raise err(name, f"expected {self.describe()}, got {v!r}")
            if not all(_is_int(c) and abs(c) <= INT_MAX for c in p):
                raise err(name, f"expected {self.describe()}, got {v!r}")
            out.append((int(p[0]), int(p[1])))
        return out

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, "x", [[1]], [[1.5, 2]], [[True, 1]], [["1", "2"]]]


@dataclasses.dataclass(frozen=True)
class RectCheck(Check):
    """``[x0, y0, w, h]`` integers with ``w, h >= 1``."""

    def describe(self) -> str:
        return "[x0, y0, w, h] integers with w, h >= 1"

    def check(self, name, v):
        if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__len__") or len(v) != 4:
            raise err(name, f"expected {self.describe()}, got {v!r}")
        if not all(_is_int(c) and abs(c) <= INT_MAX for c in v) or v[2] < 1 or v[3] < 1:
            raise err(name, f"expected {self.describe()}, got {v!r}")
        return tuple(int(c) for c in v)

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, [1, 2, 3], ["1", 2, 3, 4], [1.5, 0, 1, 1], [0, 0, 0, 1]]


@dataclasses.dataclass(frozen=True)
class Rows(Check):
    """A list of strings (an inline ASCII map, top row first)."""

    def describe(self) -> str:
        return "a list of strings, one per row"

    def check(self, name, v):
        if not isinstance(v, (list, tuple)) or not all(isinstance(r, str) for r in v):
            raise err(name, f"expected {self.describe()}, got {v!r}")
        return [str(r) for r in v]

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, "A.T", [1, 2], [["A", "T"]]]


@dataclasses.dataclass(frozen=True)
class FilePath(Check):
    """A file path, stored absolute so that a run never depends on the current folder (whether the
    file exists is checked where it is read)."""

    def describe(self) -> str:
        return "the path of a file"

    def check(self, name, v):
        if not isinstance(v, str) or not v.strip():
            raise err(name, f"expected {self.describe()}, got {v!r}")
        return str(Path(v).expanduser().resolve())

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, True, ["a"], ""]


@dataclasses.dataclass(frozen=True)
class Table(Check):
    """A dict (a nested table); its own keys are checked by whoever reads it."""

    def describe(self) -> str:
        return "a table (dict)"

    def check(self, name, v):
        if not isinstance(v, dict):
            raise err(name, f"expected {self.describe()}, got {v!r}")
        return dict(v)

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, "x", [1]]


@dataclasses.dataclass(frozen=True)
class Nested(Check):
    """A nested config: an instance of ``cls``, or a dict of its fields (``cls.from_dict(d, name)``,
    so errors name the dotted field). With ``default`` (a factory), a dict is laid over the default
    instance's fields, so a family that nests ``cls`` with other defaults keeps them for the keys a
    dict leaves out (``{"world": {"width": 20}}`` keeps the family's other task fields)."""

    cls: type = object
    what: str = "fields"
    default: Any = None

    def describe(self) -> str:
        return f"a table of {self.what}"

    def check(self, name, v):
        if isinstance(v, self.cls):
            return v
        if isinstance(v, dict):
            if self.default is not None:
                v = deep_merge(dataclasses.asdict(self.default()), v)
            return self.cls.from_dict(v, name)
        raise err(name, f"expected {self.describe()}, got {v!r}")

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, "x", [1]]


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` laid on ``base``: tables merge key by key, any other value replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = (
            deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        )
    return out


def checked(default=dataclasses.MISSING, check: Check | None = None, factory=dataclasses.MISSING):
    """A dataclass field with its check in the metadata."""
    return dataclasses.field(default=default, default_factory=factory, metadata={"check": check})


def field_checks(cls) -> dict[str, Check]:
    """``{name: check}`` of a config dataclass (fields without a check are left out)."""
    return {
        f.name: f.metadata["check"]
        for f in dataclasses.fields(cls)
        if f.metadata.get("check") is not None
    }


def validate_fields(obj) -> None:
    """Run every field's check on ``obj`` and store the normalised values."""
    for name, chk in field_checks(type(obj)).items():
        object.__setattr__(obj, name, chk(name, getattr(obj, name)))


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """``{name: docstring}`` of a dataclass's fields: the string literal written under each field
    (its attribute docstring), read from the source of ``cls`` and its bases, first line joined."""
    import ast
    import inspect
    import textwrap

    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for a, b in zip(body, body[1:]):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(getattr(b, "value", None), ast.Constant)
                and isinstance(b.value.value, str)
            ):
                out[a.target.id] = " ".join(b.value.value.split())
    return out


class ConfigBase:
    """The plumbing every config dataclass shares: dicts, files, dotted overrides, re-validation,
    and the renames of older versions (``RENAMED``: old dotted key -> new dotted key, applied when a
    dict is read, so old config files and run folders still load)."""

    #: ``{old dotted key: new dotted key}``: fields renamed since an earlier version.
    RENAMED: dict[str, str] = {}
    #: ``{old dotted key: what to write instead}``: fields whose meaning changed (refused).
    RETIRED: dict[str, str] = {}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, prefix: str = ""):
        if isinstance(d, dict):
            refuse_retired(flatten(d), cls.RETIRED)
            d = migrate(d, cls.RENAMED)
        return from_dict(cls, d, prefix)

    def replace(self, overrides: dict | None = None, **kw):
        """A copy with fields replaced; keys may be dotted (``{"task.world.width": 20}``). The one
        override path of the CLI, the experiments and the sweeps."""
        import copy

        d = copy.deepcopy(self.to_dict())
        over = {**(overrides or {}), **kw}
        refuse_retired(over, type(self).RETIRED)
        apply_overrides(d, migrate(over, type(self).RENAMED, flat=True))
        return type(self).from_dict(d)

    def checked(self):
        """The same config validated again (a field set after construction is checked here), or a
        :class:`ConfigError` naming the field: what every entry point runs first."""
        return type(self).from_dict(self.to_dict())

    def save(self, path) -> None:
        from swarmq_torch.io import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))


def refuse_retired(flat: dict, retired: dict[str, str]) -> None:
    for key in flat:
        for old, why in retired.items():
            if key == old or key.startswith(old + "."):
                raise err(old, f"no longer a field: {why}")


#: Renames applied so far in this process (old key -> new key), reported once each by the CLI.
RENAMES_SEEN: dict[str, str] = {}


def migrate(d: dict, renamed: dict[str, str], flat: bool = False) -> dict:
    """``d`` with every renamed key moved to its new place (``flat``: ``d`` holds dotted keys).
    A value given under both names is refused, naming both."""
    if not renamed:
        return d
    import copy

    if flat:
        out, late = {}, {}
        for k, v in d.items():
            new = _renamed_key(k, renamed)
            if new != k:
                RENAMES_SEEN[k] = new
            if new in out or new in late:
                raise err(new, f"given twice (also as {k!r}, its old name)")
            # An old key that now lies inside another given key's table (bonus ->
            # task.rewards.bonus beside rewards) is applied after that table, as it was before.
            inside = new != k and any(new.startswith(o + ".") for o in map(_new_of(renamed), d))
            (late if inside else out)[new] = v
        return {**out, **late}
    flat_d = flatten(d)
    if not any(_renamed_key(k, renamed) != k for k in flat_d):
        return d
    return apply_overrides({}, copy.deepcopy(migrate(flat_d, renamed, flat=True)))


def _new_of(renamed):
    return lambda key: _renamed_key(key, renamed)


def _renamed_key(key: str, renamed: dict[str, str]) -> str:
    for old in sorted(renamed, key=len, reverse=True):
        if key == old or key.startswith(old + "."):
            return renamed[old] + key[len(old) :]
    return key


def get_dotted(d: dict, key: str):
    """``d["a"]["b"]`` for ``key = "a.b"``; ``KeyError`` when a part is missing."""
    for part in key.split("."):
        if not isinstance(d, dict) or part not in d:
            raise KeyError(key)
        d = d[part]
    return d


# --------------------------------------------------------------------------- dicts and files
def from_dict(cls, d, prefix: str = ""):
    """Build dataclass ``cls`` from a dict, rejecting unknown keys with the allowed ones listed; errors
    name the field with ``prefix`` (e.g. ``world.seed``)."""
    if not isinstance(d, dict):
        raise err(prefix or "config", f"expected a table/dict, got {type(d).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in d if k not in names]
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else str(unknown[0])
        raise err(where, f"unknown key; allowed keys are {', '.join(names)}")
    try:
        return cls(**d)
    except ConfigError as e:
        raise e.within(prefix) from None


def load_file(path, what: str = "config") -> Any:
    """Read a JSON (or ``.toml``) file; a missing file or a parse error names the file and the place."""
    p = Path(path)
    if not p.exists():
        raise err(what, f"no such file: {p}")
    if not p.is_file():
        raise err(what, f"{p} is not a file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise err(what, f"cannot read {p}: {e}") from None
    if p.suffix == ".toml":
        import tomllib

        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise err(what, f"{p} is not valid TOML: {e}") from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except json.JSONDecodeError as e:
        raise err(what, f"{p} is not valid JSON: {e}") from None


def _no_duplicate_keys(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise err("config", f"key {k!r} is given twice in one table")
        d[k] = v
    return d


def parse_assignment(item: str, option: str = "--set") -> tuple[str, Any]:
    """``"key=value"`` -> ``(key, value)``; the value is JSON when it parses, else the string."""
    if not isinstance(item, str) or "=" not in item:
        raise err(option, f"expected KEY=VALUE, got {item!r}")
    key, val = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise err(option, f"bad key in {item!r}")
    try:
        return key, json.loads(val)
    except json.JSONDecodeError:
        return key, val
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise err(key, f"cannot read the value {val[:20]!r}... ({e})") from None


def set_dotted(d: dict, key: str, value) -> dict:
    """Set ``d["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way; refuse to index
    into a value that is not a table."""
    parts = key.split(".")
    tgt = d
    for i, p in enumerate(parts[:-1]):
        nxt = tgt.get(p)
        if nxt is None:
            nxt = tgt[p] = {}
        elif not isinstance(nxt, dict):
            where = ".".join(parts[: i + 1])
            raise err(where, f"is {nxt!r}, not a table, so {key!r} cannot be set")
        tgt = nxt
    tgt[parts[-1]] = value
    return d


def apply_overrides(d: dict, overrides) -> dict:
    """Apply ``{dotted_key: value}`` (or ``[(key, value), ...]``) to a config dict, in order."""
    items = overrides.items() if isinstance(overrides, dict) else overrides
    for k, v in items:
        set_dotted(d, k, v)
    return d


def flatten(d: dict, prefix: str = "", leaves: tuple = ("rewards",)) -> dict:
    """Nested tables as ``{dotted_key: value}`` (tables named in ``leaves`` are kept whole)."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and k not in leaves:
            out.update(flatten(v, name, leaves))
        else:
            out[name] = v
    return out


def changed_fields(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of the leaves that differ between two config dicts."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        va, vb = a.get(k), b.get(k)
        name = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(va, dict) and isinstance(vb, dict) and k != "rewards":
            out += changed_fields(va, vb, name)
        elif _norm(va) != _norm(vb):
            out.append(name)
    return out


def _norm(v):
    # JSON round trip: tuples and lists compare equal, as they do once saved.
    return json.loads(json.dumps(v))
