"""The exact optimum of small maps, by breadth-first search over joint states: what the tests hold
the lower bound (:mod:`swarmq_torch.sim.bounds`) and the planners against."""

from __future__ import annotations

import itertools

import numpy as np
import torch

from swarmq_torch.sim.dynamics import build_tables, step


def exact_optimum(
    world, roi_border: str = "free", agent_blocking: bool = False, max_states=2_000_000
):
    """The smallest team steps any joint policy reaches on ``world`` under the library's step rules
    (:func:`swarmq_torch.sim.dynamics.step`), by breadth-first search over joint states (agent cells and
    which agents are on a target). ``None`` when no policy takes every target, or when the search
    would visit more than ``max_states`` states (keep ``K`` and the map small: each level tries all
    ``4 ** K`` joint actions)."""
    tb = build_tables(world, roi_border=roi_border, agent_blocking=agent_blocking)
    K, S = world.n_agents, world.n_states
    if S**K * 2**K >= 2**62:
        raise ValueError("exact_optimum: the joint state space is too large to search")
    acts = torch.tensor(list(itertools.product(range(4), repeat=K)), dtype=torch.int64)
    weights = torch.tensor([S**k for k in range(K)], dtype=torch.int64)
    bits = torch.tensor([2**k for k in range(K)], dtype=torch.int64)

    def code(pos, fin):
        return (pos * weights).sum(1) * 2**K + (fin.long() * bits).sum(1)

    pos = torch.as_tensor(world.start_states(), dtype=torch.int64)[None]
    fin = torch.zeros(1, K, dtype=torch.bool)
    seen = code(pos, fin)
    depth = 0
    while pos.shape[0]:
        depth += 1
        F, nA = pos.shape[0], acts.shape[0]
        P = pos.repeat_interleave(nA, 0)
        Fn = fin.repeat_interleave(nA, 0)
        # Finished agents sit on the targets they took, so they define the taken set.
        tgt = tb.target_of[0][P]
        taken = torch.zeros(F * nA, K, dtype=torch.bool)
        rows, cols = torch.nonzero(Fn & (tgt >= 0), as_tuple=True)
        taken[rows, tgt[rows, cols]] = True
        out = step(tb, torch.zeros(F * nA, dtype=torch.int64), P, acts.repeat(F, 1), Fn, taken)
        if bool(out.taken.all(1).any()):
            return depth
        c = code(out.pos, out.finished)
        c, idx = np.unique(c.numpy(), return_index=True)
        new = ~np.isin(c, seen.numpy())
        keep = torch.as_tensor(idx[new])
        seen = torch.cat([seen, torch.as_tensor(c[new])])
        if seen.numel() > max_states:
            return None
        pos, fin = out.pos[keep], out.finished[keep]
    return None
