"""Following a distance field one step at a time: the move rule every planner of the package uses
(the phase-1 planner, the moving task's baselines).

An agent picks, among its moves, the smallest cost; costs are built by the caller from the distance
after each move (twice it, so a half-step penalty can break ties), and with agent blocking a move onto
a cell held by another agent costs as much as waiting, for at most ``PATIENCE`` steps in a row, then it
is ruled out (the agent steps aside: that breaks a head-on standoff in a corridor). Ties go to the
lowest action index, so every planner is deterministic.
"""

from __future__ import annotations

import torch

#: Steps an agent waits behind another (agent blocking) before it steps aside.
PATIENCE = 3
#: A cost above every distance (distances are below the number of cells).
RULED_OUT = 1 << 40


def held_cells(nxt: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """``[B, K, A]`` the move leads onto a cell another agent holds now (``nxt`` ``[B, K, A]``
    cells after each move, ``pos`` ``[B, K]``)."""
    return (nxt[..., None] == pos[:, None, None, :]).any(-1) & (nxt != pos[..., None])


def choose(cost: torch.Tensor, here: torch.Tensor, held: torch.Tensor | None,
           waited: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The move of every agent and its new wait counter: ``cost`` ``[B, K, A]`` (twice the distance
    after the move, plus tie-break penalties), ``here`` ``[B, K]`` the distance now, ``held`` the
    moves onto held cells (None without blocking), ``waited`` ``[B, K]`` consecutive waits."""
    if held is not None:
        wait_cost = torch.where(waited < PATIENCE, 2 * here + 1, torch.full_like(here, RULED_OUT))
        cost = torch.where(held, wait_cost[..., None], cost)
    action = cost.argmin(-1)  # the first of equal costs: the lowest action index
    if held is None:
        return action, torch.zeros_like(waited)
    waits = torch.gather(held, 2, action[..., None])[..., 0]
    return action, torch.where(waits, waited + 1, torch.zeros_like(waited))
