"""Properties of the step rules (docs/world.md, "Rules of a step") over random small worlds, and of the
lower bound against the exact optimum found by search.

The step is checked against a plain scalar transcription of the written rules, agent by agent in index
order, plus the invariants they imply; at least 1e5 agent-steps per run (50 examples x 128 worlds x
16 steps x K >= 1 agents)."""

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmq_torch.sim.dynamics import build_tables, step
from swarmq_torch.sim.optimum import exact_optimum
from swarmq_torch.sim.world import ACTION_DELTAS, World, validate_world

B, STEPS = 128, 16


@st.composite
def small_worlds(draw, max_side=6, max_agents=4):
    W = draw(st.integers(2, max_side))
    H = draw(st.integers(2, max_side))
    cells = [(x, y) for x in range(W) for y in range(H)]
    K = draw(st.integers(1, min(max_agents, len(cells) // 3)))
    order = draw(st.permutations(cells))
    starts, targets, rest = order[:K], order[K : 2 * K], order[2 * K :]
    n_obst = draw(st.integers(0, len(rest) // 2))
    obst = np.zeros((W, H), dtype=bool)
    for x, y in rest[:n_obst]:
        obst[x, y] = True
    rx = draw(st.integers(0, W - 1))
    ry = draw(st.integers(0, H - 1))
    roi = (rx, ry, draw(st.integers(1, W - rx)), draw(st.integers(1, H - ry)))
    w = World(W, H, obst, np.asarray(starts), np.asarray(targets), (0, 0, 1, 1), roi)
    return w


def reference_step(w, tb, pos, act, fin, taken, blocking):
    """The rules as written, one world, agents in index order (plain Python)."""
    H = w.height
    K = len(pos)
    cur = list(pos)
    new, col, took = list(pos), [False] * K, [-1] * K
    taken = list(taken)
    for k in range(K):
        if fin[k]:
            continue
        x, y = divmod(pos[k], H)
        dx, dy = ACTION_DELTAS[act[k]]
        nx, ny = x + dx, y + dy
        bad = not (0 <= nx < w.width and 0 <= ny < H) or bool(w.obstacles[nx, ny])
        if not bad and tb.roi_border == "wall":
            bad = bool(w.in_rect(w.roi, x, y)) and not bool(w.in_rect(w.roi, nx, ny))
        s2 = pos[k] if bad else nx * H + ny
        if blocking and not bad and any(cur[i] == s2 for i in range(K) if i != k):
            bad, s2 = True, pos[k]
        cur[k] = new[k] = s2
        col[k] = bad
        j = int(tb.target_of[0, s2])
        if j >= 0 and not taken[j]:
            taken[j], took[k] = True, j
    return new, col, took, taken


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    w=small_worlds(),
    blocking=st.booleans(),
    border=st.sampled_from(["free", "wall"]),
    seed=st.integers(0, 2**31),
)
def test_the_step_follows_the_written_rules(w, blocking, border, seed):
    tb = build_tables(w, roi_border=border, agent_blocking=blocking)
    K, S = w.n_agents, w.n_states
    g = torch.Generator().manual_seed(seed)
    free = torch.as_tensor(np.flatnonzero(~w.obstacles.reshape(-1)))
    pos = free[torch.randint(len(free), (B, K), generator=g)]
    fin = torch.zeros(B, K, dtype=torch.bool)
    taken = torch.zeros(B, K, dtype=torch.bool)
    m = torch.zeros(B, dtype=torch.int64)
    in_roi = tb.in_roi[0]
    for _ in range(STEPS):
        act = torch.randint(4, (B, K), generator=g)
        out = step(tb, m, pos, act, fin, taken)
        for b in range(B):
            new, col, took, tk = reference_step(
                w,
                tb,
                pos[b].tolist(),
                act[b].tolist(),
                fin[b].tolist(),
                taken[b].tolist(),
                blocking,
            )
            assert out.pos[b].tolist() == new
            assert out.collided[b].tolist() == [c and not f for c, f in zip(col, fin[b].tolist())]
            assert out.took_target[b].tolist() == took
            assert out.taken[b].tolist() == tk
        # Invariants: finished agents stay put, taken targets stay taken, one agent per taken target.
        assert torch.equal(out.pos[fin], pos[fin]) and bool((out.taken | ~taken).all())
        assert torch.equal(out.finished.sum(1), out.taken.sum(1))
        assert torch.equal(out.entered_roi, out.active & ~in_roi[pos] & in_roi[out.pos])
        pos, fin, taken = out.pos, out.finished, out.taken
    assert S >= 4


@st.composite
def tiny_valid_worlds(draw):
    w = draw(small_worlds(max_side=4, max_agents=3))
    if w.n_states > 9 and w.n_agents == 3:
        w = World(w.width, w.height, w.obstacles, w.starts[:2], w.targets[:2], w.base, w.roi)
    w = World(
        w.width,
        w.height,
        w.obstacles,
        w.starts,
        w.targets,
        (0, 0, 1, 1),
        (w.width - 1, w.height - 1, 1, 1),
    )
    try:
        validate_world(w)
    except ValueError:
        return None
    return w


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(w=tiny_valid_worlds().filter(lambda w: w is not None))
def test_the_lower_bound_never_exceeds_the_exact_optimum(w):
    opt = exact_optimum(w)
    assert opt is not None  # every validated world is solvable without blocking
    assert w.lower_bound() <= opt
    if w.n_agents == 1 and not (w.starts == w.targets).all():
        assert w.lower_bound() == opt  # one agent: the bound is its BFS distance, exactly


def test_the_documented_loose_case():
    w = World(
        2, 3, np.zeros((2, 3), dtype=bool), np.asarray([[0, 0], [1, 0]]), np.asarray([[1, 2], [1, 1]]),
        (0, 0, 1, 1), (1, 2, 1, 1),
    )  # fmt: skip
    validate_world(w)  # ['.T', '.T', 'AA']
    assert (w.lower_bound(), exact_optimum(w)) == (2, 3)


def test_a_start_on_its_target_still_costs_a_step():
    """Targets are taken by a move, never at reset: one step when a move into a wall keeps the agent
    on its target, two when it must step off and back."""
    edge = World(2, 2, np.zeros((2, 2), dtype=bool), np.asarray([[0, 0]]), np.asarray([[0, 0]]),
                 (1, 1, 1, 1), (1, 0, 1, 1))  # fmt: skip
    validate_world(edge)
    assert (edge.lower_bound(), exact_optimum(edge)) == (1, 1)
    centre = World(3, 3, np.zeros((3, 3), dtype=bool), np.asarray([[1, 1]]), np.asarray([[1, 1]]),
                   (0, 0, 1, 1), (2, 2, 1, 1))  # fmt: skip
    validate_world(centre)
    assert (centre.lower_bound(), exact_optimum(centre)) == (1, 2)  # the bound is loose here
