"""Potential-based shaping of the deep methods' training reward (``DQNConfig.shaping``).

``phi`` is minus ``coef`` times a BFS distance: in the formation task (agents take any free target)
the agent's distance to the nearest free target, or with ``task.path_to="assigned"`` to its
assigned target (the assignment is part of the state), 0 once there is none (or it is
unreachable); with ``task.path_walls`` (finished, planner) the distance round those walls, which the
state holds (``path_d``); in the moving task (slots are fixed) the agent's distance to its own slot of the
world's current stage, or with the guide (``move.guide="route"``) its lag from its guided slot (``MoveEnv.guide_lag``: L1, or the way inside
the local view with ``move.guide_lag="way"``; the guide's
reference is part of the state). Each is a function of the state, so the shaping keeps the optimal
policies (Ng et al. 1999).
"""

from __future__ import annotations

import torch

from swarmq_torch.sim.bounds import path_distance


class Shaping:
    """Potential-based shaping of the per-agent rewards of collected transitions (see the module
    docstring), from the BFS distance fields of the env's maps: ``[M, K, S]`` to every target, or
    ``[M, n, K, S]`` to every agent's slot of every stage (``env.slot_distances``)."""

    def __init__(self, env, coef: float, gamma: float, device):
        self.own = hasattr(env, "slot_distances")
        self.assigned = getattr(env, "assigning", False)  # path_to="assigned": to that target
        self.guide = env.guide_lag if getattr(env, "guided", False) else None
        if self.guide is None:
            fields = env.slot_distances() if self.own else env.target_distances()
            self.d = fields.to(device)
        self.coef, self.gamma = coef, gamma

    def potential(self, m: torch.Tensor, state: dict) -> torch.Tensor:
        """``[N, K]`` phi of the states ``state`` (``pos``, ``taken``, and ``stage`` in the moving
        task, ``ref`` with its guide; ``[N, ...]``) on maps ``m`` ``[N]``."""
        if self.guide is not None:
            return -self.coef * self.guide(m, state).float()
        if "path_d" in state:  # path_walls: the distance of the state's own walls
            d = state["path_d"].long()
            return -self.coef * torch.where(d >= self.d.shape[-1], 0, d).float()
        cells = state["pos"].long()
        if self.own:
            k = torch.arange(cells.shape[1], device=cells.device)
            d = self.d[m[:, None], state["stage"].long()[:, None], k[None, :], cells].float()
            return -self.coef * d
        d = path_distance(self.d, m, cells, state["taken"], state.get("assigned"))
        return -self.coef * torch.where(torch.isinf(d), torch.zeros_like(d), d)

    def bonus_of(self, m, before: dict, after: dict, next_term) -> torch.Tensor:
        """``[N, K]`` ``gamma * phi(s') * (1 - terminated') - phi(s)``: maps ``m [N]``, the states
        before and after, agents terminated after ``[N, K]``."""
        phi, phi2 = self.potential(m, before), self.potential(m, after)
        return self.gamma * phi2 * (~next_term).float() - phi

    def bonus(self, td) -> torch.Tensor:
        """:meth:`bonus_of` the transitions ``td [N]`` (collected by TorchRL's Collector)."""

        def state(t) -> dict:
            d = {"pos": t["agents", "cell"], "taken": t["taken"]}
            if self.own:
                d["stage"] = t["stage"][:, 0]
            if self.guide is not None:
                d["ref"] = t["guide"][:, 0]
            if self.assigned:
                d["assigned"] = t["agents", "assigned"]
            if ("agents", "path_distance") in t.keys(True):
                d["path_d"] = t["agents", "path_distance"]
            return d

        return self.bonus_of(td["map_index"][:, 0], state(td), state(td["next"]),
                             td["next", "agents", "terminated"][..., 0])  # fmt: skip

    def apply(self, td) -> None:
        r = td["next", "agents", "reward"]
        td.set_(("next", "agents", "reward"), r + self.bonus(td)[..., None].to(r.dtype))
