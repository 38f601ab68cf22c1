"""Map distributions for the deep methods: seeded generators, the held-out set, and maps from files.

A :class:`MapDistribution` describes a family of maps of one layout, the task's ``world`` (its grid,
agents, formation in the ROI, base), whose obstacles it draws: map ``i`` of a set is
``make_map(world, dist, seed, ...)`` for a seed fixed by the set's name and ``i``:

* ``train``: ``train_seed(dist.seed, i)``, in ``[0, 2**31)``;
* ``heldout``: ``heldout_seed(i)``, in ``[2**31, 2**32)``: disjoint from every training seed by
  construction, and the same for every run, so runs are compared on the same maps.

One map: the obstacle density is drawn uniformly in ``[density_min, density_max]`` (``heldout_density``
for held-out maps), obstacles are drawn as in :func:`~swarmq_torch.sim.world.make_world` (outside the base
and the ROI, redrawn until every target is reachable). With ``starts="anywhere"`` the agents start on
distinct free cells drawn over the whole grid (in the targets' connected component, never on a
target); ``"mixed"`` does so on a fraction ``anywhere_fraction`` of the training maps. Held-out maps
always start in the base (the paper's layout).

``load_maps(PATH)`` reads a folder of ASCII map files (``*.txt``/``*.map``, the format of
:mod:`swarmq_torch.sim.world`, with ``A`` starts and ``T`` targets) or a JSON file holding a list of maps,
each a ``swarmq-world-v1`` dict, a list of rows, or ``{"rows": [...]}``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmq_torch.config import (
    SEED_MAX,
    Check,
    Choice,
    ConfigError,
    Float,
    Int,
    checked,
    from_dict,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.rng import mix32
from swarmq_torch.sim.bounds import bfs_fields
from swarmq_torch.sim.families import FAMILIES, family_map, family_seed
from swarmq_torch.sim.world import (
    MAX_SIDE,
    World,
    WorldConfig,
    layout_on,
    make_world,
    parse_ascii,
    validate_world,
)

START_MODES = ("base", "anywhere", "mixed")
#: Held-out seeds live in the upper half of the seed range, training seeds in the lower half.
HELDOUT_BASE = 2**31
#: Keys the density and start draws apart from the obstacle draw of the same map seed.
MAP_SALT = 0x3A9


@dataclass(frozen=True)
class FamilyNames(Check):
    """A comma-separated list of map-family names (sim/families.py), or "" for none."""

    def describe(self) -> str:
        return "comma-separated names of map families, or ''"

    def check(self, name, v):
        if not isinstance(v, str):
            raise _err(name, f"expected {self.describe()}, got {v!r}")
        names = [x.strip() for x in v.split(",") if x.strip()]
        bad = [x for x in names if x not in FAMILIES]
        if bad:
            raise _err(name, f"{', '.join(map(repr, bad))} is no map family; families: "
                             f"{', '.join(FAMILIES)}")  # fmt: skip
        if len(set(names)) != len(names):
            raise _err(name, f"a family is named twice in {v!r}")
        return ",".join(names)

    def bad_values(self) -> list:
        return [*super().bad_values(), 5, "no-such-family", "maze,maze"]


@dataclass
class MapDistribution:
    """A family of random maps of the task's layout. Defaults: 0-10 % obstacles, half the training
    maps with agents starting anywhere."""

    density_min: float = checked(0.0, Float(0.0, 0.9))
    """Lowest obstacle density of a training map."""
    density_max: float = checked(0.10, Float(0.0, 0.9))
    """Highest obstacle density of a training map (drawn uniformly per map)."""
    heldout_density_min: float | None = checked(0.05, Float(0.0, 0.9, optional=True))
    """Lowest density of a held-out map (None: density_min)."""
    heldout_density_max: float | None = checked(0.05, Float(0.0, 0.9, optional=True))
    """Highest density of a held-out map (None: density_max)."""
    starts: str = checked("mixed", Choice(choices=START_MODES))
    """Where agents start on training maps: base (the layout) | anywhere | mixed."""
    anywhere_fraction: float = checked(0.5, Float(0.0, 1.0))
    """With starts=mixed: the fraction of training maps whose agents start anywhere."""
    n_train: int = checked(512, Int(1, 100_000))
    """Training maps in the pool (each world draws one per episode)."""
    seed: int = checked(0, Int(0, SEED_MAX))
    """Seed of the training set (held-out maps do not depend on it)."""
    families: str = checked("", FamilyNames())
    """Train on a mixture of the suite's map families (comma-separated names, docs/maps.md): map
    ``i`` is map ``i // n`` of the training split of family ``i mod n``, its obstacles the family's
    (density_min/max and seed then do not apply; starts does). "": the paper's generator."""

    def __post_init__(self) -> None:
        validate_fields(self)
        for lo, hi in (("density_min", "density_max"),
                       ("heldout_density_min", "heldout_density_max")):  # fmt: skip
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and a > b:
                raise _err(lo, f"{lo}={a} is above {hi}={b}")

    def heldout_range(self) -> tuple[float, float]:
        lo = self.density_min if self.heldout_density_min is None else self.heldout_density_min
        hi = self.density_max if self.heldout_density_max is None else self.heldout_density_max
        return lo, hi

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, prefix: str = "maps") -> MapDistribution:
        return from_dict(cls, d, prefix)


def family_names(dist: MapDistribution) -> list[str]:
    """The families ``dist`` trains on, in order ([] for the paper's generator)."""
    return [x for x in dist.families.split(",") if x]


def pool_seed(dist: MapDistribution, i: int) -> int:
    """The seed of training map ``i`` of ``dist``'s pool."""
    names = family_names(dist)
    if not names:
        return train_seed(dist.seed, i)
    return family_seed(names[i % len(names)], "train", i // len(names))


def train_seed(set_seed: int, i: int) -> int:
    """Seed of training map ``i`` of the set ``set_seed``, in ``[0, 2**31)``."""
    return int(mix32((mix32(set_seed) + i) & 0xFFFFFFFF)) & (HELDOUT_BASE - 1)


def heldout_seed(i: int) -> int:
    """Seed of held-out map ``i``, in ``[2**31, 2**32)``."""
    return HELDOUT_BASE + (int(mix32(i ^ 0x5EED)) & (HELDOUT_BASE - 1))


def make_map(world: WorldConfig, seed: int, density: tuple[float, float], anywhere: bool) -> World:
    """One map of the layout ``world`` from ``seed``: obstacle density uniform in ``density``,
    starts in the base or anywhere."""
    g = np.random.default_rng([seed, MAP_SALT])
    d = float(g.uniform(*density)) if density[1] > density[0] else float(density[0])
    try:
        w = make_world(dataclasses.replace(world, obstacle_density=round(d, 6), seed=seed))
    except ConfigError as e:
        raise e.within("world") from None
    if anywhere:
        w = _anywhere_starts(w, g)
    return w


def _anywhere_starts(w: World, g: np.random.Generator) -> World:
    """``w`` with its agents on distinct free cells of the targets' component, off the targets."""
    reach = w.distances_from(int(w.targets[0, 0]), int(w.targets[0, 1])) >= 0
    reach[w.targets[:, 0], w.targets[:, 1]] = False
    cells = np.argwhere(reach)
    if cells.shape[0] < w.n_agents:
        raise _err("maps.starts", f"only {cells.shape[0]} free cells for {w.n_agents} agents")
    pick = cells[np.sort(g.choice(cells.shape[0], w.n_agents, replace=False))]
    out = dataclasses.replace(
        w, starts=pick.astype(np.int64), meta={**w.meta, "starts": "anywhere"}
    )
    validate_world(out)
    return out


def train_maps(world: WorldConfig, dist: MapDistribution, n: int | None = None) -> list[World]:
    """The training pool: ``n`` (default ``dist.n_train``) maps; with ``starts=mixed`` the maps that
    start anywhere are spread evenly (map ``i`` starts anywhere when ``floor((i + 1) * f) >
    floor(i * f)``)."""
    n = dist.n_train if n is None else n
    f = {"base": 0.0, "anywhere": 1.0, "mixed": dist.anywhere_fraction}[dist.starts]
    anywhere = lambda i: int((i + 1) * f) > int(i * f)  # noqa: E731
    names = family_names(dist)
    if not names:
        rng = (dist.density_min, dist.density_max)
        return [make_map(world, train_seed(dist.seed, i), rng, anywhere(i)) for i in range(n)]
    pool = []
    for i in range(n):  # map j of a family starts anywhere as map j of the generator would
        j = i // len(names)
        w = family_map(names[i % len(names)], "train", j)
        pool.append(_anywhere_starts(w, np.random.default_rng([w.seed, MAP_SALT])) if anywhere(j)
                    else w)  # fmt: skip
    return pool


def heldout_maps(world: WorldConfig, dist: MapDistribution, n: int) -> list[World]:
    """The first ``n`` held-out maps (starts in the base)."""
    return [make_map(world, heldout_seed(i), dist.heldout_range(), False) for i in range(n)]


def paper_map() -> World:
    """The paper's map (Section V.A: 50 x 50, 5 % obstacles, seed 0, 16 agents)."""
    return make_world(WorldConfig())


# --------------------------------------------------------------------------- maps from files
def _world_from_entry(entry, where: str) -> World:
    if isinstance(entry, dict) and entry.get("format") == "swarmq-world-v1":
        try:
            return World.from_dict(entry)
        except (KeyError, TypeError, ValueError) as e:
            raise _err("maps", f"{where}: {e}") from None
    rows = entry.get("rows") if isinstance(entry, dict) else entry
    if not isinstance(rows, list) or not rows or not all(isinstance(r, str) for r in rows):
        raise _err("maps", f"{where}: expected a swarmq-world-v1 dict, a list of rows or "
                           "{'rows': [...]}")  # fmt: skip
    return _world_from_rows(rows, where)


def _world_from_rows(rows: list[str], where: str) -> World:
    """A map from its rows: the ROI is the targets' bounding box, the base the starts' (or, where
    the two would overlap, the first start cell outside the ROI), so the observation's ROI offset
    points where the targets are."""
    try:
        obst, starts, targets = parse_ascii(rows)
    except ValueError as e:
        raise _err("maps", f"{where}: {e}") from None
    if not starts or len(starts) != len(targets):
        raise _err("maps", f"{where}: {len(starts)} starts (A) and {len(targets)} targets (T); "
                           "a map needs one target per start and at least one start")  # fmt: skip
    roi = _bbox(targets)
    base = _bbox(starts)
    if _overlap(base, roi):
        out = [p for p in starts if not _overlap((p[0], p[1], 1, 1), roi)]
        base = (*out[0], 1, 1) if out else _outside(obst.shape, roi)
    w = World(obst.shape[0], obst.shape[1], obst, np.asarray(starts, dtype=np.int64),
              np.asarray(targets, dtype=np.int64), tuple(base), tuple(roi))  # fmt: skip
    try:
        validate_world(w)
    except ValueError as e:
        raise _err("maps", f"{where}: {e}") from None
    return w


def _bbox(pts) -> tuple[int, int, int, int]:
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    return min(xs), min(ys), max(xs) - min(xs) + 1, max(ys) - min(ys) + 1


def _overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def _outside(shape, roi) -> tuple[int, int, int, int]:
    for x in range(shape[0]):
        for y in range(shape[1]):
            if not _overlap((x, y, 1, 1), roi):
                return x, y, 1, 1
    raise _err("maps", "the targets cover the whole grid")


#: MovingAI's terrain letters (https://movingai.com/benchmarks/formats.html): passable, then not.
MOVINGAI_FREE, MOVINGAI_BLOCKED = ".GS", "@OTW"


def load_maps(path) -> list[World]:
    """Maps from a folder of map files (sorted by name), one map file, or a JSON list; every map is
    validated. A map file is ASCII (``*.txt``/``*.map`` in the format of :mod:`~swarmq_torch.sim.world`)
    or MovingAI's ``.map`` (a ``type`` header, :func:`movingai_obstacles`)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix in (".txt", ".map"))
        if not files:
            raise _err("maps", f"{p} holds no *.txt or *.map files")
        return [_world_from_file(f) for f in files]
    if p.is_file() and p.suffix in (".txt", ".map"):
        return [_world_from_file(p)]
    if not p.is_file():
        raise _err(
            "maps", f"no such file or folder: {p} (or use heldout, train, paper or a family)"
        )
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err("maps", f"{p} is not a readable JSON file: {e}") from None
    if not isinstance(data, list) or not data:
        raise _err("maps", f"{p}: expected a non-empty JSON list of maps")
    return [_world_from_entry(e, f"{p.name}[{i}]") for i, e in enumerate(data)]


def _world_from_file(f: Path) -> World:
    try:
        lines = [ln.rstrip("\r\n") for ln in f.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as e:
        raise _err("maps", f"cannot read {f}: {e}") from None
    if lines and lines[0].startswith("type "):
        obst = movingai_obstacles(lines, f.name)
        W, H = obst.shape
        try:
            return layout_on(WorldConfig(width=W, height=H), obst, "areas", 0,
                             {"file": f.name, "format": "movingai"})  # fmt: skip
        except ConfigError as e:
            raise _err("maps", f"{f.name}: {e}") from None
    return _world_from_rows([ln for ln in lines if ln.strip()], f.name)


def movingai_obstacles(lines: list[str], where: str) -> np.ndarray:
    """``[W, H]`` obstacles of a MovingAI ``.map`` (``type``, ``height H``, ``width W``, ``map``,
    then ``H`` rows of ``W`` letters, top row first, as in our ASCII maps: the top row is ``y =
    H - 1``). The file has no agents: the default layout of its size is laid on it (16 agents, the
    base and the ROI in opposite corners, both cleared), as the map families do."""
    head = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "map":
        key, _, val = lines[i].partition(" ")
        head[key] = val.strip()
        i += 1
    try:
        W, H = int(head["width"]), int(head["height"])
    except (KeyError, ValueError):
        raise _err(
            "maps", f"{where}: a MovingAI map needs 'height H', 'width W' and 'map' lines"
        ) from None
    if not (2 <= W <= MAX_SIDE and 2 <= H <= MAX_SIDE):
        raise _err("maps", f"{where}: {W} x {H} is outside 2..{MAX_SIDE} cells a side")
    rows = lines[i + 1 : i + 1 + H]
    if len(rows) != H or any(len(r) != W for r in rows):
        raise _err("maps", f"{where}: expected {H} rows of {W} letters after 'map'")
    obst = np.zeros((W, H), dtype=bool)
    for r, row in enumerate(rows):
        bad = set(row) - set(MOVINGAI_FREE + MOVINGAI_BLOCKED)
        if bad:
            raise _err("maps", f"{where}: row {r + 1} has unknown letters {sorted(bad)}")
        obst[:, H - 1 - r] = [c in MOVINGAI_BLOCKED for c in row]
    return obst


def group_by_shape(worlds: list[World]) -> dict[tuple[int, int, int], list[int]]:
    """Indices of ``worlds`` by ``(width, height, agents)``: maps one env can batch together."""
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, w in enumerate(worlds):
        groups.setdefault((w.width, w.height, w.n_agents), []).append(i)
    return groups


# --------------------------------------------------------------------------- distance fields
def distance_fields(worlds: list[World]) -> np.ndarray:
    """``[M, K, S]`` int32 BFS distance from every cell ``s = x * M2 + y`` to target ``j`` of each map
    (one shape), ``S`` (more than any path) where unreachable (:func:`~swarmq_torch.sim.bounds.bfs_fields`;
    about 0.1 s for 512 50 x 50 maps of 16 targets with numba)."""
    obst = np.stack([w.obstacles for w in worlds])
    return bfs_fields(obst, np.stack([w.targets for w in worlds]))
