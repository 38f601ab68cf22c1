"""Potential-based shaping of the deep methods' training reward (``DQNConfig.shaping``)."""

from __future__ import annotations

import torch

from swarmq_torch.sim.maps import distance_fields


class Shaping:
    """Potential-based shaping of the per-agent rewards of collected transitions (see
    ``DQNConfig.shaping``), from the BFS distance fields of the training maps ``[M, K, S]``."""

    def __init__(self, worlds, coef: float, gamma: float, device):
        self.d = torch.from_numpy(distance_fields(worlds)).to(device)
        self.coef, self.gamma = coef, gamma

    def potential(self, m: torch.Tensor, cells: torch.Tensor, taken: torch.Tensor) -> torch.Tensor:
        """``[N, K]`` phi: minus ``coef`` times the distance to the nearest free target (0 if none)."""
        N, K = cells.shape
        j = torch.arange(self.d.shape[1], device=cells.device)
        d = self.d[m[:, None, None], j[None, None, :], cells[:, :, None]].float()  # [N, K, Kt]
        d = d.masked_fill(taken[:, None, :], float("inf")).amin(-1)
        return -self.coef * torch.where(torch.isinf(d), torch.zeros_like(d), d)

    def bonus_of(self, m, cells, taken, next_cells, next_taken, next_term) -> torch.Tensor:
        """``[N, K]`` ``gamma * phi(s') * (1 - terminated') - phi(s)``: maps ``m [N]``, cells and taken
        targets ``[N, K]`` before and after, agents on a target after ``[N, K]``."""
        phi = self.potential(m, cells, taken)
        phi2 = self.potential(m, next_cells, next_taken)
        return self.gamma * phi2 * (~next_term).float() - phi

    def bonus(self, td) -> torch.Tensor:
        """:meth:`bonus_of` the transitions ``td [N]`` (collected by TorchRL's Collector)."""
        return self.bonus_of(td["map_index"][:, 0], td["agents", "cell"], td["taken"],
                             td["next", "agents", "cell"], td["next", "taken"],
                             td["next", "agents", "terminated"][..., 0])  # fmt: skip

    def apply(self, td) -> None:
        r = td["next", "agents", "reward"]
        td.set_(("next", "agents", "reward"), r + self.bonus(td)[..., None].to(r.dtype))
