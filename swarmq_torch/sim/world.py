"""The formation world: grid, base area, region of interest (ROI), formations, obstacles.

Conventions (fixed once, used everywhere)
-----------------------------------------
* The grid is ``M1 x M2`` = ``width x height``. ``x`` runs over the width (``0 .. M1-1``, left to right),
  ``y`` over the height (``0 .. M2-1``, bottom to top).
* A cell's state index is ``s = x * M2 + y`` (so ``S = M1 * M2`` states).
* Actions (the paper's ``L = 4``): ``UP = 0`` (y+1), ``DOWN = 1`` (y-1), ``LEFT = 2`` (x-1), ``RIGHT = 3`` (x+1).
* Rectangles are ``(x0, y0, w, h)`` in 0-indexed cells, covering ``x0 <= x < x0+w`` and ``y0 <= y < y0+h``.
  The paper's ROI "from [43, 43] to [50, 50]" (1-indexed) is ``(42, 42, 8, 8)`` on the 50 x 50 grid.
* ASCII maps are printed top row first (``y = M2-1``), column ``c`` is ``x = c``: ``.`` free, ``#`` obstacle,
  ``A`` a start, ``T`` a target, ``*`` a start that is also a target. ``World.to_ascii`` can also mark the
  base (``b``) and the ROI (``r``) on free cells.

A :class:`World` is a value: the same :class:`WorldConfig` (seed included) always gives the same map,
and a world can be saved to and loaded from JSON.

Example::

    >>> w = make_world(WorldConfig(width=12, height=12, agents=4, roi_size=4, base_size=4, seed=1))
    >>> print(w.to_ascii())  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from swarmq_torch.config import (
    SEED_MAX,
    Choice,
    FilePath,
    Float,
    Int,
    Points,
    RectCheck,
    Rows,
    checked,
    from_dict,
    validate_fields,
)
from swarmq_torch.config import err as _err
from swarmq_torch.sim.bounds import (  # noqa: F401 - bfs is part of this module's API
    bfs,
    bfs_fields,
    bottleneck_assignment,
)

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
#: (dx, dy) per action, in action order.
ACTION_DELTAS = ((0, 1), (0, -1), (-1, 0), (1, 0))
N_ACTIONS = 4

FORMATIONS = ("box", "line", "wedge", "ring", "explicit")

Rect = tuple[int, int, int, int]


#: Largest grid side; a larger map is refused before any memory is allocated for it.
MAX_SIDE = 4096


@dataclass
class WorldConfig:
    """Everything that defines one environment. Defaults are the paper's Section V.A setting."""

    width: int = checked(50, Int(2, MAX_SIDE))
    """M1, the number of columns (x extent)."""
    height: int = checked(50, Int(2, MAX_SIDE))
    """M2, the number of rows (y extent)."""
    agents: int = checked(16, Int(1, MAX_SIDE))
    """K, the number of agents (and targets). Ignored (taken from the map) when an ASCII map has A/T cells."""
    formation: str = checked("box", Choice(choices=FORMATIONS))
    """Target template inside the ROI: box | line | wedge | ring | explicit (use ``targets``)."""
    spacing: int = checked(2, Int(1, MAX_SIDE))
    """Lattice spacing of the box and line templates (cells between neighbouring targets)."""
    targets: list | None = checked(None, Points(optional=True))
    """Explicit target cells [[x, y], ...] (formation='explicit')."""
    starts: list | None = checked(None, Points(optional=True))
    """Explicit start cells [[x, y], ...]; default: the box lattice anchored at the base's bottom-left."""
    start_spacing: int = checked(2, Int(1, MAX_SIDE))
    """Lattice spacing of the default start layout."""
    roi_size: int | None = checked(None, Int(1, MAX_SIDE, optional=True))
    """Side of the square ROI at the top-right corner (used when ``roi`` is not given); default
    ``min(8, min(M1, M2) // 2)``: the paper's 8 on its 50 x 50 grid, and an ROI that never overlaps
    the base on small grids."""
    base_size: int | None = checked(None, Int(1, MAX_SIDE, optional=True))
    """Side of the square base area at the bottom-left corner (used when ``base`` is not given);
    default as ``roi_size``."""
    roi: list | None = checked(None, RectCheck(optional=True))
    """Explicit ROI rectangle [x0, y0, w, h]."""
    base: list | None = checked(None, RectCheck(optional=True))
    """Explicit base rectangle [x0, y0, w, h]."""
    obstacle_density: float = checked(0.05, Float(0.0, 1.0, hi_open=True))
    """Fraction of the whole grid covered by obstacles, round(density * M1 * M2) cells, drawn uniformly
    on cells outside the base and the ROI."""
    obstacle_map: str | None = checked(None, FilePath(optional=True))
    """Path of an ASCII map file (see the module docstring); replaces the random obstacles. Stored as an
    absolute path (a relative one is taken from the current folder, or from the config file's folder
    when it comes from a config file)."""
    ascii_map: list | None = checked(None, Rows(optional=True))
    """The same as ``obstacle_map`` but inline, one string per row (top row first)."""
    seed: int = checked(0, Int(0, SEED_MAX))
    """Seed of the obstacle draw, in [0, 2**32)."""
    max_tries: int = checked(1000, Int(1, 10**6))
    """Redraws allowed until every target is reachable from every start."""

    def __post_init__(self) -> None:
        validate_fields(self)
        if self.formation == "explicit" and self.targets is None and self._map_rows() is None:
            raise _err("targets", "formation='explicit' needs a list of target cells")
        if self.obstacle_map is not None and self.ascii_map is not None:
            raise _err(
                "obstacle_map", "give either obstacle_map (a file) or ascii_map (inline), not both"
            )

    def _map_rows(self) -> list[str] | None:
        if self.ascii_map is not None:
            return [str(r) for r in self.ascii_map]
        if self.obstacle_map is not None:
            p = Path(self.obstacle_map)
            if not p.is_file():
                raise _err("obstacle_map", f"no such file: {p}")
            try:
                text = p.read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise _err("obstacle_map", f"cannot read {p}: {e}") from None
            return [ln.rstrip("\n") for ln in text.splitlines() if ln.strip()]
        return None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, prefix: str = "world") -> WorldConfig:
        return from_dict(cls, d, prefix)


@dataclass(frozen=True, eq=False)
class World:
    """One concrete map. ``obstacles`` is ``[M1, M2]`` bool indexed ``[x, y]``; ``starts`` and
    ``targets`` are ``[K, 2]`` int64 ``(x, y)``; agent ``k`` starts at ``starts[k]``, target ``j`` is
    ``targets[j]`` (any agent may take any target)."""

    width: int
    height: int
    obstacles: np.ndarray
    starts: np.ndarray
    targets: np.ndarray
    base: Rect
    roi: Rect
    seed: int = 0
    meta: dict = field(default_factory=dict)

    # ----------------------------------------------------------------- geometry
    @property
    def n_agents(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_states(self) -> int:
        return self.width * self.height

    @property
    def n_roi_states(self) -> int:
        return self.roi[2] * self.roi[3]

    def state(self, x, y):
        """``s = x * M2 + y`` (works on ints and arrays)."""
        return x * self.height + y

    def xy(self, s):
        return s // self.height, s % self.height

    def in_rect(self, rect: Rect, x, y):
        x0, y0, w, h = rect
        return (x >= x0) & (x < x0 + w) & (y >= y0) & (y < y0 + h)

    def roi_local(self, x, y):
        """ROI-local state ``(x - x0) * h_roi + (y - y0)``."""
        x0, y0, _, h = self.roi
        return (x - x0) * h + (y - y0)

    def start_states(self) -> np.ndarray:
        return self.state(self.starts[:, 0], self.starts[:, 1])

    def target_states(self) -> np.ndarray:
        return self.state(self.targets[:, 0], self.targets[:, 1])

    def __eq__(self, other) -> bool:
        return isinstance(other, World) and self.to_dict() == other.to_dict()

    __hash__ = None

    # ----------------------------------------------------------------- BFS and bounds
    def distances_from(self, x: int, y: int) -> np.ndarray:
        """BFS step distances ``[M1, M2]`` from cell (x, y) over free cells (-1: unreachable)."""
        return bfs(self.obstacles, (x, y))

    def distance_matrix(self) -> np.ndarray:
        """``[K, K]`` BFS distance from start ``k`` to target ``j`` (-1: unreachable)."""
        # One field per target (the grid is undirected): K BFS in one call instead of one per start.
        f = bfs_fields(self.obstacles[None], self.targets[None])[0].astype(np.int64)  # [K, S]
        out = f[:, self.starts[:, 0] * self.height + self.starts[:, 1]].T
        out[out == self.width * self.height] = -1
        out[self.obstacles[self.starts[:, 0], self.starts[:, 1]]] = -1
        out[:, self.obstacles[self.targets[:, 0], self.targets[:, 1]]] = -1
        return np.ascontiguousarray(out)

    def lower_bound(self) -> int:
        """A lower bound on the team steps (Eq. 1) of any policy: the bottleneck assignment of agents
        to targets on BFS distances, where a target under its agent's start still costs one step
        (targets are taken by a move, never at reset).

        It relaxes the rules (agents ignore each other and any agent may take any target along its
        shortest path), so it is exact when some optimal assignment's shortest paths cross no other
        free target and no two agents need one cell at one time; it is loose when a path must cross
        another free target (the crossing agent would take it and stop), e.g. ``['.T', '.T', 'AA']``
        (bound 2, optimum 3), and, with ``agent_blocking``, when agents queue. ``optimum.exact_optimum``
        gives the true optimum of small maps by search."""
        d = self.distance_matrix()
        return bottleneck_assignment(np.where(d == 0, 1, d))[0]

    # ----------------------------------------------------------------- text and files
    def to_ascii(self, mark_areas: bool = False, agents=None) -> str:
        grid = [["." for _ in range(self.width)] for _ in range(self.height)]
        if mark_areas:
            for x in range(self.width):
                for y in range(self.height):
                    if self.in_rect(self.base, x, y):
                        grid[self.height - 1 - y][x] = "b"
                    if self.in_rect(self.roi, x, y):
                        grid[self.height - 1 - y][x] = "r"
        xs, ys = np.nonzero(self.obstacles)
        for x, y in zip(xs, ys):
            grid[self.height - 1 - y][x] = "#"
        tset = {(int(x), int(y)) for x, y in self.targets}
        for x, y in self.starts:
            grid[self.height - 1 - int(y)][int(x)] = "*" if (int(x), int(y)) in tset else "A"
        for x, y in tset:
            if grid[self.height - 1 - y][x] != "*":
                grid[self.height - 1 - y][x] = "T"
        if agents is not None:
            for k, (x, y) in enumerate(agents):
                grid[self.height - 1 - int(y)][int(x)] = str(k % 10)
        return "\n".join("".join(r) for r in grid)

    def to_dict(self) -> dict:
        rows = []
        for r in range(self.height):
            y = self.height - 1 - r
            rows.append("".join("#" if self.obstacles[x, y] else "." for x in range(self.width)))
        return {
            "format": "swarmq-world-v1",
            "width": self.width,
            "height": self.height,
            "obstacles": rows,
            "starts": self.starts.tolist(),
            "targets": self.targets.tolist(),
            "base": list(self.base),
            "roi": list(self.roi),
            "seed": self.seed,
        }

    def to_config(self) -> dict:
        """The :class:`WorldConfig` fields (a dict) that build this world again: its grid inline, its
        starts, targets, base and ROI explicit (``make_world`` of it equals ``self``)."""
        return {
            "width": self.width, "height": self.height, "agents": self.n_agents,
            "formation": "explicit", "targets": self.targets.tolist(),
            "starts": self.starts.tolist(), "base": list(self.base), "roi": list(self.roi),
            "ascii_map": self.to_dict()["obstacles"], "seed": int(self.seed),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> World:
        """A world from :meth:`to_dict`'s form, every entry checked first (integers that are
        integers, rows of ``.`` and ``#`` only, cells on the grid): ``ValueError`` naming it."""
        if not isinstance(d, dict) or d.get("format") != "swarmq-world-v1":
            raise ValueError("world file: not a swarmq world (missing format 'swarmq-world-v1')")
        for key in ("width", "height", "obstacles", "starts", "targets", "base", "roi"):
            if key not in d:
                raise ValueError(f"world file: entry {key!r} is missing")
        W = _whole(d["width"], "width", 2, MAX_SIDE)
        H = _whole(d["height"], "height", 2, MAX_SIDE)
        rows = d["obstacles"]
        if (
            not isinstance(rows, list)
            or len(rows) != H
            or any(not isinstance(r, str) or len(r) != W for r in rows)
        ):
            raise ValueError("world file: obstacles must be height rows of width characters")
        bad = {ch for r in rows for ch in r} - {".", "#"}
        if bad:
            raise ValueError(f"world file: obstacles hold {sorted(bad)[0]!r}; allowed: . #")
        obst = np.zeros((W, H), dtype=bool)
        for r, line in enumerate(rows):
            for x, ch in enumerate(line):
                obst[x, H - 1 - r] = ch == "#"
        w = cls(
            width=W,
            height=H,
            obstacles=obst,
            starts=_cells(d["starts"], "starts"),
            targets=_cells(d["targets"], "targets"),
            base=_rect(d["base"], "base"),
            roi=_rect(d["roi"], "roi"),
            seed=_whole(d.get("seed", 0), "seed", 0, SEED_MAX),
        )
        validate_world(w)
        return w

    def save(self, path) -> None:
        from swarmq_torch.io import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path) -> World:
        return cls.from_dict(json.loads(Path(path).read_text()))

    # ----------------------------------------------------------------- tensors
    def obstacle_tensor(self, device=None) -> torch.Tensor:
        return torch.as_tensor(self.obstacles, device=device)


def worlds_json(worlds: list[World]) -> str:
    """The maps, starts and targets of a list of worlds, as canonical JSON."""
    return json.dumps([w.to_dict() for w in worlds], sort_keys=True)


def worlds_hash(worlds: list[World]) -> str:
    """Content hash of the maps, starts and targets of a list of worlds."""
    import hashlib

    return hashlib.sha256(worlds_json(worlds).encode()).hexdigest()


def _whole(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        shown = (
            f"an integer of {len(str(v))} digits"
            if isinstance(v, int) and abs(v) > 10**30
            else repr(v)
        )
        raise ValueError(f"world file: {name} must be an integer in [{lo}, {hi}], got {shown}")
    return v


def _cells(v, name: str) -> np.ndarray:
    if not isinstance(v, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(c, int) and not isinstance(c, bool)
                                                    and abs(c) <= MAX_SIDE for c in p)
        for p in v
    ):  # fmt: skip
        raise ValueError(f"world file: {name} must be a list of [x, y] integer pairs")
    return np.asarray(v, dtype=np.int64).reshape(-1, 2)


def _rect(v, name: str) -> tuple:
    if (
        not isinstance(v, list)
        or len(v) != 4
        or not all(isinstance(c, int) and not isinstance(c, bool) and abs(c) <= MAX_SIDE for c in v)
    ):
        raise ValueError(f"world file: {name} must be [x0, y0, w, h] integers")
    return tuple(v)


# --------------------------------------------------------------------------- templates
def _lattice(n: int, spacing: int, anchor: tuple[int, int], sign: int) -> list[tuple[int, int]]:
    """``n`` points of a ceil(sqrt(n))-wide lattice from ``anchor``; ``sign`` -1 grows left/down."""
    cols = math.ceil(math.sqrt(n))
    pts = []
    for i in range(n):
        r, c = divmod(i, cols)
        pts.append((anchor[0] + sign * spacing * c, anchor[1] + sign * spacing * r))
    return pts


def formation_targets(cfg: WorldConfig, roi: Rect, K: int) -> list[tuple[int, int]]:
    x0, y0, w, h = roi
    x1, y1 = x0 + w - 1, y0 + h - 1
    f = cfg.formation
    if f == "explicit":
        return list(cfg.targets)
    if f == "box":
        return _lattice(K, cfg.spacing, (x1, y1), -1)
    if f == "line":
        return [(x1 - cfg.spacing * i, y1) for i in range(K)]
    if f == "wedge":
        # A V: apex at the bottom middle of the ROI, arms rising one cell per cell outwards.
        xc = x0 + w // 2
        pts = [(xc, y0)]
        j = 1
        while len(pts) < K:
            pts.append((xc - j, y0 + j))
            if len(pts) < K:
                pts.append((xc + j, y0 + j))
            j += 1
        return pts
    if f == "ring":
        # Perimeter of the ROI, clockwise from its top-right corner; K points evenly spaced on it.
        per = []
        per += [(x1, y) for y in range(y1, y0 - 1, -1)]
        per += [(x, y0) for x in range(x1 - 1, x0 - 1, -1)]
        per += [(x0, y) for y in range(y0 + 1, y1 + 1)]
        per += [(x, y1) for x in range(x0 + 1, x1)]
        if K > len(per):
            raise _err(
                "agents", f"a ring in a {w}x{h} ROI holds at most {len(per)} targets, got {K}"
            )
        return [per[(i * len(per)) // K] for i in range(K)]
    raise AssertionError(f)


def parse_ascii(rows: list[str]):
    """Parse an ASCII map (top row first). Returns (obstacles [W, H], starts, targets)."""
    H = len(rows)
    if H < 2:
        raise _err("obstacle_map", f"a map needs at least 2 rows, got {H}")
    W = len(rows[0])
    if W < 2 or any(len(r) != W for r in rows):
        raise _err("obstacle_map", "every row must have the same length (>= 2)")
    if W > MAX_SIDE or H > MAX_SIDE:
        raise _err("obstacle_map", f"a map is at most {MAX_SIDE} x {MAX_SIDE} cells, got {W} x {H}")
    obst = np.zeros((W, H), dtype=bool)
    starts, targets = [], []
    for r, line in enumerate(rows):
        y = H - 1 - r
        for x, ch in enumerate(line):
            if ch == "#":
                obst[x, y] = True
            elif ch in "AT*":
                if ch in "A*":
                    starts.append((x, y))
                if ch in "T*":
                    targets.append((x, y))
            elif ch not in ".br":
                raise _err(
                    "obstacle_map",
                    f"unknown character {ch!r} at row {r}, column {x}; allowed: . # A T *",
                )
    # Index order: by state index s = x * M2 + y.
    starts.sort()
    targets.sort()
    return obst, starts, targets


def validate_world(w: World) -> None:
    W, H = w.width, w.height
    for name, rect in (("base", w.base), ("roi", w.roi)):
        x0, y0, rw, rh = rect
        if rw < 1 or rh < 1 or x0 < 0 or y0 < 0 or x0 + rw > W or y0 + rh > H:
            raise _err(name, f"rectangle {rect} lies outside the {W}x{H} grid")
    bx0, by0, bw, bh = w.base
    rx0, ry0, rw, rh = w.roi
    if bx0 < rx0 + rw and rx0 < bx0 + bw and by0 < ry0 + rh and ry0 < by0 + bh:
        raise _err("roi", f"the ROI {w.roi} overlaps the base {w.base}")
    K = w.starts.shape[0]
    if w.targets.shape[0] != K:
        raise _err(
            "targets", f"{w.targets.shape[0]} targets for {K} starts; there must be one per agent"
        )
    if K < 1:
        raise _err("agents", "at least one agent is needed")
    for name, pts in (("starts", w.starts), ("targets", w.targets)):
        for x, y in pts:
            if not (0 <= x < W and 0 <= y < H):
                raise _err(name, f"cell ({x}, {y}) lies outside the {W}x{H} grid")
            if w.obstacles[x, y]:
                raise _err(name, f"cell ({x}, {y}) is an obstacle")
        if len({(int(x), int(y)) for x, y in pts}) != len(pts):
            raise _err(name, "cells must be distinct")
    d = w.distances_from(int(w.starts[0, 0]), int(w.starts[0, 1]))
    for name, pts in (("starts", w.starts), ("targets", w.targets)):
        for x, y in pts:
            if d[x, y] < 0:
                raise _err(
                    name,
                    f"cell ({x}, {y}) cannot be reached from start ({w.starts[0, 0]}, {w.starts[0, 1]})",
                )


def default_area_side(W: int, H: int) -> int:
    """The default side of the ROI and of the base: 8 (the paper's) where it fits twice."""
    return max(1, min(8, min(W, H) // 2))


def make_world(cfg: WorldConfig, seed: int | None = None) -> World:
    """Build the world of ``cfg`` (``seed`` overrides ``cfg.seed``). Raises ``ValueError`` naming the
    offending field on a bad configuration."""
    seed = cfg.seed if seed is None else int(seed)
    rows = cfg._map_rows()
    map_starts = map_targets = None
    if rows is not None:
        obst_fixed, map_starts, map_targets = parse_ascii(rows)
        W, H = obst_fixed.shape
    else:
        W, H = cfg.width, cfg.height
        obst_fixed = None
    base, roi = _areas(cfg, W, H)
    starts, targets = _starts_and_targets(cfg, base, roi, map_starts, map_targets)
    starts_a = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    targets_a = np.asarray(targets, dtype=np.int64).reshape(-1, 2)
    if obst_fixed is not None:
        w = World(W, H, obst_fixed, starts_a, targets_a, tuple(base), tuple(roi), seed)
        validate_world(w)
        return w
    return _random_obstacles(cfg, W, H, base, roi, starts_a, targets_a, seed)


def layout_on(cfg: WorldConfig, obstacles: np.ndarray, clear: str = "areas", seed: int = 0,
              meta: dict | None = None) -> World:  # fmt: skip
    """The layout of ``cfg`` (base, ROI, formation, starts) laid on the grid ``obstacles`` ``[W,
    H]`` (from a generator or a file): ``clear="areas"`` frees the base and the ROI, ``"cells"``
    only the start and target cells. Raises ``ValueError`` naming the field when a cell cannot be
    reached (a generator redraws)."""
    obst = np.array(obstacles, dtype=bool)
    W, H = obst.shape
    base, roi = _areas(cfg, W, H)
    starts, targets = _starts_and_targets(cfg, base, roi, None, None)
    starts_a = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
    targets_a = np.asarray(targets, dtype=np.int64).reshape(-1, 2)
    if clear == "areas":
        for x0, y0, rw, rh in (base, roi):
            obst[x0 : x0 + rw, y0 : y0 + rh] = False
    obst[starts_a[:, 0], starts_a[:, 1]] = False
    obst[targets_a[:, 0], targets_a[:, 1]] = False
    w = World(W, H, obst, starts_a, targets_a, tuple(base), tuple(roi), int(seed), dict(meta or {}))
    validate_world(w)
    return w


def _areas(cfg: WorldConfig, W: int, H: int) -> tuple:
    """The base and ROI rectangles ``(x0, y0, w, h)``, checked against the grid."""
    rs = cfg.roi_size if cfg.roi_size is not None else default_area_side(W, H)
    bs = cfg.base_size if cfg.base_size is not None else default_area_side(W, H)
    roi = cfg.roi or (W - rs, H - rs, rs, rs)
    base = cfg.base or (0, 0, bs, bs)
    for name, rect in (("base", base), ("roi", roi)):
        x0, y0, rw, rh = rect
        if rw < 1 or rh < 1 or x0 < 0 or y0 < 0 or x0 + rw > W or y0 + rh > H:
            raise _err(
                name,
                f"rectangle {rect} lies outside the {W}x{H} grid (roi_size/base_size too large?)",
            )
    return base, roi


def _inside(rect, pts, field_name: str, what: str) -> None:
    for x, y in pts:
        x0, y0, rw, rh = rect
        if not (x0 <= x < x0 + rw and y0 <= y < y0 + rh):
            raise _err(field_name, f"{what} ({x}, {y}) does not fit in {rect}")


def _starts_and_targets(cfg: WorldConfig, base, roi, map_starts, map_targets) -> tuple:
    """The map's A and T cells, or the formation's targets in the ROI and the start lattice (or the
    explicit starts) in the base."""
    if map_targets and not map_starts:
        raise _err(
            "obstacle_map",
            f"the map marks {len(map_targets)} targets (T) but no starts (A): mark the starts with A "
            "(or * for a start on a target), or remove the T cells to use the formation's targets",
        )
    if map_starts:
        if len(map_starts) != len(map_targets):
            raise _err(
                "obstacle_map", f"{len(map_starts)} starts (A) but {len(map_targets)} targets (T)"
            )
        return map_starts, map_targets
    K = cfg.agents
    targets = formation_targets(cfg, roi, K)
    if cfg.formation != "explicit":
        _inside(
            roi,
            targets,
            "formation",
            f"the {cfg.formation} formation of {K} agents (spacing {cfg.spacing}) does not fit "
            "the ROI (set a larger roi_size or roi, a smaller spacing, or fewer agents): target",
        )
    if len(targets) != K:
        raise _err("targets", f"{len(targets)} targets for agents={K}")
    if cfg.starts is not None:
        starts = list(cfg.starts)
    else:
        if K > base[2] * base[3]:
            raise _err(
                "agents", f"{K} agents but the base has only {base[2] * base[3]} start cells"
            )
        starts = _lattice(K, cfg.start_spacing, (base[0], base[1]), +1)
        _inside(base, starts, "start_spacing", f"the start lattice of {K} agents needs cell")
    if len(starts) != K:
        raise _err("starts", f"{len(starts)} starts for agents={K}")
    return starts, targets


def _random_obstacles(cfg: WorldConfig, W, H, base, roi, starts_a, targets_a, seed) -> World:
    """Draw obstacles outside the base, the ROI, the starts and the targets from ``seed`` until every
    target is reachable (at most ``max_tries`` draws)."""
    free = np.ones((W, H), dtype=bool)
    xs, ys = np.meshgrid(np.arange(W), np.arange(H), indexing="ij")
    for rect in (base, roi):
        free &= ~(
            (xs >= rect[0]) & (xs < rect[0] + rect[2]) & (ys >= rect[1]) & (ys < rect[1] + rect[3])
        )
    for x, y in list(starts_a.tolist()) + list(targets_a.tolist()):
        if 0 <= x < W and 0 <= y < H:
            free[x, y] = False
    cand = np.flatnonzero(free.reshape(-1))  # flat index x * H + y == state index
    n_obst = int(round(cfg.obstacle_density * W * H))
    if n_obst > cand.size:
        raise _err(
            "obstacle_density",
            f"{n_obst} obstacles do not fit in {cand.size} free cells outside base and ROI",
        )
    gen = torch.Generator().manual_seed(seed)
    last_err = None
    for attempt in range(cfg.max_tries):
        perm = torch.randperm(cand.size, generator=gen).numpy()[:n_obst]
        obst = np.zeros(W * H, dtype=bool)
        obst[cand[perm]] = True
        w = World(W, H, obst.reshape(W, H), starts_a, targets_a, tuple(base), tuple(roi), seed,
                  {"tries": attempt + 1})  # fmt: skip
        try:
            validate_world(w)
            return w
        except ValueError as e:
            if "cannot be reached" not in str(e):
                raise
            last_err = e
    raise _err(
        "max_tries",
        f"no map with every target reachable after {cfg.max_tries} draws at density {cfg.obstacle_density} ({last_err})",
    )
