"""The planner baseline (``swarmq evaluate --policy planner``): the bottleneck assignment of agents to
targets on BFS distances, each agent stepping along a shortest path to its target, executed in the
env under the world's rules.

With the lower bound it brackets the optimum: ``lower bound <= optimum <= planner`` on every map the
planner solves (the bound relaxes the rules; the planner is one feasible policy under them).

The rules make a plan go stale: an agent whose path crosses another free target takes it and stops
(targets are taken by a move). So distances avoid the other free targets where a path can (the plain
BFS distance where none can), the assignment of the unfinished agents to the free targets is
recomputed on those distances whenever a target is taken, and a move is chosen, among the four, by

1. the smallest distance to the agent's target after the move (a collision stays in place),
2. then a cell that is no other free target (so a path avoids taking the wrong one where it can),
3. then the lowest action index (deterministic);

with ``agent_blocking`` the finished agents are walls too, and a move onto a cell held by another agent costs as much as waiting, so an
agent waits (by that collision) rather than step back, for at most ``sim.paths.PATIENCE`` steps in a row; then
it takes the best move onto a free cell (which breaks a head-on standoff in a corridor). Agents of the planner never learn and never
explore: one episode per map is its whole result.
"""

from __future__ import annotations

import numpy as np
import torch

from swarmq_torch.sim import paths
from swarmq_torch.sim.bounds import assign_free_targets, walled_fields


class PathFollower:
    """``target-path``: every agent takes the first move its target path marks (the observation's
    ``("agents", "target_step")``: a shortest path to its nearest free target, re-read every step),
    or ``up`` where none is marked. What a network given the target path could do by copying it."""

    name = "target-path"
    #: The task fields the policy's env is built with.
    task = {"target_path": True}

    def bind(self, env):
        if not getattr(env, "target_path", False):
            raise ValueError(f"policy: {self.name} needs an env built with target_path=True")

        def act(td):
            bits = env.target_steps(env.map_idx, env.obs_state())  # [B, K, A]
            td.set(("agents", "action"), bits.argmax(-1))
            return td

        return act


class AssignedPathFollower(PathFollower):
    """``assigned-path``: the follower of the target path to each agent's assigned target
    (``task.path_to="assigned"``: the planner's bottleneck assignment on plain BFS distances,
    recomputed whenever a target is taken), what a network given that path could do by copying it."""

    name = "assigned-path"
    task = {"target_path": True, "path_to": "assigned"}


class Planner:
    """The planner as a policy factory: ``bind(env)`` gives the policy of that env's worlds."""

    name = "planner"
    task: dict = {}

    def bind(self, env) -> BoundPlanner:
        return BoundPlanner(env)


class BoundPlanner:
    """The planner on one env: ``policy(td)`` writes ``("agents", "action")`` from the env's state."""

    def __init__(self, env):
        if not getattr(env, "categorical_actions", True):
            raise ValueError(
                "policy: the planner writes categorical actions (categorical_actions=True)"
            )
        self.env = env
        B, K = env.pos.shape
        self.field = torch.zeros(B, K, env.tables.n_states, dtype=torch.int32)  # [B, K, S]
        self.waited = torch.zeros(B, K, dtype=torch.int64)
        self.assign: torch.Tensor | None = None  # [B, K] target of each agent
        self.seen: torch.Tensor | None = None  # [B, 2K] finished and taken at the last assignment

    def __call__(self, td):
        env = self.env
        pos, fin, taken = env.pos.cpu(), env.finished.cpu(), env.taken.cpu()
        m = env.map_idx.cpu()
        key = torch.cat([fin, taken], 1)
        if self.assign is None:
            self.assign = torch.zeros_like(pos)
            stale = torch.ones(pos.shape[0], dtype=torch.bool)
        else:
            stale = (key != self.seen).any(1)
        for b in torch.nonzero(stale).flatten().tolist():
            self.field[b] = self._fields_now(int(m[b]), pos[b], fin[b], taken[b])
            self.assign[b] = self._assignment(self.field[b], pos[b], fin[b], taken[b])
        self.seen = key
        action = self._moves(m, pos, fin, taken)
        td.set(("agents", "action"), action.to(env.device))
        return td

    def _fields_now(self, m: int, pos, fin, taken) -> torch.Tensor:
        """``[K, S]`` the distance to each target of map ``m`` avoiding the other free targets (a
        path over one would take it), and, with ``agent_blocking``, the finished agents; where no
        such path exists, the plain BFS distance."""
        w = self.env.worlds[m]
        walls = pos[fin].numpy() if self.env.tables.agent_blocking else np.zeros(0, np.int64)
        return torch.from_numpy(walled_fields(w.obstacles, w.targets, walls, taken.numpy()))

    def _assignment(self, field, pos, fin, taken) -> torch.Tensor:
        """``[K]`` the target of every unfinished agent (0 for finished ones): the bottleneck
        assignment on the distances ``field`` ``[K, S]`` (``bounds.assign_free_targets``)."""
        return assign_free_targets(field, pos, fin, taken)

    def _moves(self, m, pos, fin, taken) -> torch.Tensor:
        """``[B, K]`` the action of every agent (rules 1-3 of the module docstring)."""
        tables = self.env.tables
        B, K = pos.shape
        mm = m[:, None].expand(B, K)
        nxt = tables.next_state.cpu()[mm, pos]  # [B, K, A]
        bb = torch.arange(B)[:, None].expand(B, K)
        here = self.field[bb, self.assign, pos][..., None].long()  # [B, K, 1]
        after = self.field[bb[..., None], self.assign[..., None], nxt].long()  # [B, K, A]
        tgt = tables.target_of.cpu()[mm[..., None].expand_as(nxt), nxt]  # [B, K, A]
        other_free = (tgt >= 0) & (tgt != self.assign[..., None])
        other_free &= ~torch.gather(taken, 1, tgt.clamp(min=0).reshape(B, -1)).reshape(tgt.shape)
        cost = 2 * after + other_free.long()
        held = paths.held_cells(nxt, pos) if tables.agent_blocking else None
        action, self.waited = paths.choose(cost, here[..., 0], held, self.waited)
        return torch.where(fin, torch.zeros_like(action), action)


#: Policies ``swarmq evaluate --policy`` runs without a trained run on the phase-1 task, by name.
class WalledPathFollower(PathFollower):
    """``walled-path``: the assigned-path follower with the finished agents as walls
    (``task.path_walls="finished"``): under agent blocking its path goes round the agents on their
    targets, and it has no rule for the agents still moving (no waiting, no standoff breaking)."""

    name = "walled-path"
    task = {"target_path": True, "path_to": "assigned", "path_walls": "finished"}


class PlannerPathFollower(PathFollower):
    """``planner-path``: the follower of the planner's distances (``task.path_walls="planner"``:
    round the finished agents and, where a path can, the other free targets), the planner without
    its rule for the agents still moving."""

    name = "planner-path"
    task = {"target_path": True, "path_to": "assigned", "path_walls": "planner"}


POLICIES = {p.name: p for p in (Planner, PathFollower, AssignedPathFollower, WalledPathFollower,
                                PlannerPathFollower)}  # fmt: skip
