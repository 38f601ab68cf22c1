"""Following a distance field one step at a time: the move rule every planner of the package uses
(the phase-1 planner, the moving task's baselines).

An agent picks, among its moves, the smallest cost; costs are built by the caller from the distance
after each move (twice it, so a half-step penalty can break ties), and with agent blocking a move onto
a cell held by another agent costs as much as waiting, for at most ``PATIENCE`` steps in a row, then it
is ruled out (the agent steps aside: that breaks a head-on standoff in a corridor). Ties go to the
lowest action index, so every planner is deterministic.

The same patience is the give-way rule of the networks' evaluation (``swarmq evaluate --give-way
P``, :func:`give_way`): an agent that chose a move onto a held cell ``P`` steps in a row has those
moves masked out, so it takes its best move onto a free cell.
"""

from __future__ import annotations

import torch

#: Steps an agent waits behind another (agent blocking) before it steps aside.
PATIENCE = 3
#: The longest give-way patience (steps) a task, an env or an evaluation request takes.
MAX_GIVE_WAY = 1000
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
    return action, count_waits(torch.gather(held, 2, action[..., None])[..., 0], waited)


def count_waits(waits: torch.Tensor, waited: torch.Tensor) -> torch.Tensor:
    """``[B, K]`` consecutive waits after a step in which the ``waits`` agents chose a move onto a
    held cell (any other choice starts the count again)."""
    return torch.where(waits, waited + 1, torch.zeros_like(waited))


def give_way(legal: torch.Tensor, held: torch.Tensor, waited: torch.Tensor,
             patience: int) -> torch.Tensor:  # fmt: skip
    """``[B, K, A]`` the moves ``legal`` with the ``held`` ones ruled out for agents that chose a
    held move ``patience`` steps in a row (``waited`` ``[B, K]``), unless no other move is legal:
    an agent walled in by walls and agents keeps its moves (it waits, by the collision)."""
    free = legal & ~held
    rule = (waited >= patience)[..., None] & free.any(-1, keepdim=True)
    return torch.where(rule, free, legal)
