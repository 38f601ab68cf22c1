"""A benchmark suite of map families: seeded generators with training, validation and held-out maps
kept apart, each usable by name (``swarmq evaluate --maps maze``, ``--maps maze:validation``).

Every family lays one layout (a :class:`~swarmq_torch.sim.world.WorldConfig`: grid, agents, base,
ROI, formation) on the obstacles its generator draws, and checks every map solvable (every start
and target in one connected component; a draw that fails is redrawn):

======================  =====================================================================  =========
name                    obstacles                                                              cleared
======================  =====================================================================  =========
``paper-layout``        the paper's generator at a density uniform in 0-10 % (50 x 50, K 16)   areas
``random-10/20/30``     POGEMA-style i.i.d. obstacles anywhere, 10/20/30 % of the grid         cells
``maze``                a perfect maze of corridors 1 or 2 wide (drawn per map), walls 1 wide  areas
``rooms``               rooms of 10 x 10 cells, one door 1-2 wide in every wall between two     areas
``warehouse``           rows of shelves (5-9 long, 1 deep) with aisles 2 wide                   areas
``large-16/64``         the paper's generator on 100 x 100 with K = 16 or 64, 0-10 %           areas
======================  =====================================================================  =========

"areas" frees the base and the ROI (the paper's layout: the formation and the starts are open
ground), "cells" frees only the start and target cells, so obstacles lie anywhere else, between the
targets too. Map ``i`` of a split is drawn from ``family_seed(name, split, i)``:

* ``train``: in ``[0, 2**31)``; ``validation``: in ``[2**31, 2**31 + 2**30)``; ``heldout``: in
  ``[2**31 + 2**30, 2**32)``. The ranges are disjoint, so a held-out map is never a training or a
  validation map (choose models on ``validation``, report on ``heldout``).
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from swarmq_torch.config import ConfigError
from swarmq_torch.config import err as _err
from swarmq_torch.rng import mix32
from swarmq_torch.sim.world import World, WorldConfig, layout_on, make_world

SPLITS = ("train", "validation", "heldout")
#: First seed of each split (and the end of the last).
_SPLIT_RANGE = {"train": (0, 2**31), "validation": (2**31, 2**31 + 2**30),
                "heldout": (2**31 + 2**30, 2**32)}  # fmt: skip
#: Redraws of one map before its generator is declared unable to make a solvable map.
MAX_TRIES = 200
#: Maps of a named set when ``--n-maps`` is not given.
DEFAULT_N = 100


@dataclass(frozen=True)
class Family:
    """One map family: its layout, its obstacle generator ``draw(layout, rng) -> [W, H] bool`` and
    what is cleared for the layout (``areas`` or ``cells``)."""

    name: str
    summary: str
    layout: WorldConfig
    draw: Callable[[WorldConfig, np.random.Generator], np.ndarray]
    clear: str = "areas"


# --------------------------------------------------------------------------- generators
def paper_density(lo: float, hi: float):
    """The paper's generator (obstacles outside the base and the ROI) at a density uniform in
    ``[lo, hi]``; it draws its own obstacles, so it returns a World (see :func:`family_map`)."""

    def draw(layout: WorldConfig, g: np.random.Generator) -> World:
        d = round(float(g.uniform(lo, hi)), 6)
        return make_world(dataclasses.replace(layout, obstacle_density=d,
                                              seed=int(g.integers(2**31))))  # fmt: skip

    return draw


def random_anywhere(density: float):
    """``round(density * W * H)`` obstacle cells drawn uniformly over the whole grid."""

    def draw(layout: WorldConfig, g: np.random.Generator) -> np.ndarray:
        W, H = layout.width, layout.height
        obst = np.zeros(W * H, dtype=bool)
        obst[g.choice(W * H, int(round(density * W * H)), replace=False)] = True
        return obst.reshape(W, H)

    return draw


def maze(layout: WorldConfig, g: np.random.Generator) -> np.ndarray:
    """A perfect maze by a randomised depth-first search: corridors ``c`` wide (1 or 2, drawn),
    walls 1 wide, so node ``(i, j)`` covers ``[1 + i * (c + 1), 1 + i * (c + 1) + c)`` in x and y."""
    W, H = layout.width, layout.height
    c = int(g.integers(1, 3))
    p = c + 1
    nx, ny = max(1, (W - 1) // p), max(1, (H - 1) // p)
    obst = np.ones((W, H), dtype=bool)

    def open_node(i, j):
        obst[1 + i * p : 1 + i * p + c, 1 + j * p : 1 + j * p + c] = False

    seen = np.zeros((nx, ny), dtype=bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    open_node(0, 0)
    while stack:
        i, j = stack[-1]
        nbs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
               if 0 <= i + di < nx and 0 <= j + dj < ny and not seen[i + di, j + dj]]  # fmt: skip
        if not nbs:
            stack.pop()
            continue
        a, b = nbs[int(g.integers(len(nbs)))]
        open_node(a, b)
        # The wall strip between the two nodes.
        x0, y0 = 1 + min(i, a) * p, 1 + min(j, b) * p
        if a != i:
            obst[x0 + c, y0 : y0 + c] = False
        else:
            obst[x0 : x0 + c, y0 + c] = False
        seen[a, b] = True
        stack.append((a, b))
    return obst


def rooms(layout: WorldConfig, g: np.random.Generator, room: int = 10) -> np.ndarray:
    """Walls every ``room`` cells in x and y; each wall between two neighbouring rooms has one door
    1 or 2 cells wide at a random place."""
    W, H = layout.width, layout.height
    obst = np.zeros((W, H), dtype=bool)
    xs, ys = list(range(room, W, room)), list(range(room, H, room))
    for x in xs:
        obst[x, :] = True
    for y in ys:
        obst[:, y] = True
    edges_x, edges_y = [0, *[x + 1 for x in xs], W], [0, *[y + 1 for y in ys], H]
    for x in xs:  # doors in the vertical walls, one per room row
        for y0, y1 in zip(edges_y[:-1], edges_y[1:]):
            _door(obst, g, lambda t, x=x: (x, t), y0, min(y1, H) - (1 if y1 < H else 0))
    for y in ys:
        for x0, x1 in zip(edges_x[:-1], edges_x[1:]):
            _door(obst, g, lambda t, y=y: (t, y), x0, min(x1, W) - (1 if x1 < W else 0))
    return obst


def _door(obst, g, cell, lo: int, hi: int) -> None:
    """Open a door 1-2 cells wide at a random place of the wall cells ``cell(t)``, ``lo <= t < hi``."""
    if hi <= lo:
        return
    width = min(int(g.integers(1, 3)), hi - lo)
    t0 = int(g.integers(lo, hi - width + 1))
    for t in range(t0, t0 + width):
        obst[cell(t)] = False


def warehouse(layout: WorldConfig, g: np.random.Generator) -> np.ndarray:
    """Rows of shelves 1 deep and 5-9 long (drawn per shelf), 2-cell aisles between rows and between
    shelves, a 2-cell margin along the border; a shelf is left out with probability 0.1."""
    W, H = layout.width, layout.height
    obst = np.zeros((W, H), dtype=bool)
    for y in range(2, H - 2, 3):
        x = 2 + int(g.integers(0, 3))
        while x < W - 2:
            n = int(g.integers(5, 10))
            if g.random() >= 0.1:
                obst[x : min(x + n, W - 2), y] = True
            x += n + 2
    return obst


# --------------------------------------------------------------------------- the suite
PAPER = WorldConfig()
LARGE_16 = WorldConfig(width=100, height=100, agents=16)
LARGE_64 = WorldConfig(width=100, height=100, agents=64, roi_size=16, base_size=16)

FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("paper-layout", "the paper's layout, 0-10 % obstacles outside base and ROI", PAPER,
               paper_density(0.0, 0.10)),
        *[Family(f"random-{p}", f"{p} % obstacles anywhere (i.i.d., POGEMA's random maps)", PAPER,
                 random_anywhere(p / 100), clear="cells") for p in (10, 20, 30)],
        Family("maze", "a maze of corridors 1-2 wide, base and ROI cleared", PAPER, maze),
        Family("rooms", "10 x 10 rooms with a door 1-2 wide per wall, base and ROI cleared", PAPER,
               rooms),
        Family("warehouse", "rows of shelves with 2-cell aisles, base and ROI cleared", PAPER,
               warehouse),
        Family("large-16", "100 x 100, K = 16, 0-10 % obstacles outside base and ROI", LARGE_16,
               paper_density(0.0, 0.10)),
        Family("large-64", "100 x 100, K = 64, 0-10 % obstacles outside base and ROI", LARGE_64,
               paper_density(0.0, 0.10)),
    )
}  # fmt: skip


def family_seed(name: str, split: str, i: int) -> int:
    """The seed of map ``i`` of ``split`` of family ``name``, inside the split's range."""
    lo, hi = _SPLIT_RANGE[split]
    h = int(mix32((zlib.crc32(name.encode()) ^ mix32(i ^ 0x5F17)) & 0xFFFFFFFF))
    return lo + h % (hi - lo)


def family_map(name: str, split: str, i: int) -> World:
    """Map ``i`` of ``split`` of family ``name`` (redrawn until solvable)."""
    fam = FAMILIES[name]
    seed = family_seed(name, split, i)
    meta = {"family": name, "split": split, "index": i}

    def make(g, attempt):
        drawn = fam.draw(fam.layout, g)
        if isinstance(drawn, World):
            return dataclasses.replace(drawn, seed=seed, meta={**drawn.meta, **meta})
        return layout_on(fam.layout, drawn, fam.clear, seed, {**meta, "tries": attempt + 1})

    return first_solvable(seed, make, f"family {name}")


def first_solvable(seed: int, make, what: str):
    """``make(rng, attempt)`` for attempts 0, 1, ... (``rng`` seeded by ``[seed, attempt]``) until
    it returns without an unreachable cell; refused, naming ``maps``, after ``MAX_TRIES``."""
    last = None
    for attempt in range(MAX_TRIES):
        try:
            return make(np.random.default_rng([seed, attempt]), attempt)
        except ConfigError as e:
            if "cannot be reached" not in str(e):
                raise
            last = e
    raise _err("maps", f"{what}: no solvable map in {MAX_TRIES} draws ({last})")


def parse_set(spec: str) -> tuple[str, str] | None:
    """``"NAME"`` or ``"NAME:SPLIT"`` -> ``(name, split)`` for a family name, else None (a path)."""
    name, _, split = spec.partition(":")
    if name not in FAMILIES:
        return None
    split = split or "heldout"
    if split not in SPLITS:
        raise _err("maps", f"{spec!r}: the split must be one of {', '.join(SPLITS)}")
    return name, split


def family_maps(spec: str, n: int | None = None) -> list[World]:
    """The first ``n`` (default 100) maps of the set ``spec`` (``NAME[:SPLIT]``)."""
    parsed = parse_set(spec)
    if parsed is None:
        raise _err("maps", f"{spec!r} is no map family; families: {', '.join(FAMILIES)}")
    name, split = parsed
    return [family_map(name, split, i) for i in range(DEFAULT_N if n is None else n)]
