"""Observations a network can learn from, built from the same state as the tabular cell index.

Every kind yields a float ``("agents", "observation")``; all are batched tensor code over ``[B, K]``
agents (no Python loop over agents or worlds).

``cell``    ``[B, K, S]``  one-hot of the agent's cell ``s = x * M2 + y`` (a linear network on it is a
            Q-table); the tabular learners read the integer ``("agents", "cell")`` instead.
``coords``  ``[B, K, 3 + 2K]``  ``x / (M1-1)``, ``y / (M2-1)``, the step fraction ``t / max_steps``, the
            agent's one-hot id (``K``), and the free-target mask (``K``: 1 while target ``j`` is free).
            Small networks only: it holds no obstacles and no other agents.
``local``   ``[B, K, C * (2r+1)**2 + 5]``  an egocentric ``(2r+1) x (2r+1)`` view (``r =
            view_radius``, 5 by default) of ``C = 5`` channels, flattened, then a vector of 5. The view
            is also given unflattened as ``("agents", "view")`` ``[B, K, C, 2r+1, 2r+1]`` and the vector as
            ``("agents", "vector")`` ``[B, K, 5]``, for convolutional networks.

The local view: ``view[c, u, v]`` is the cell ``(x + u - r, y + v - r)`` around the agent at ``(x, y)``
(first spatial dim along x, second along y, the agent at the centre ``[r, r]``). Channels, in order:

0. ``obstacle``: obstacles and the outside of the grid (a wall at the border is a row of 1s);
1. ``agents``: how many *other* agents stand on the cell (agents may share cells);
2. ``free_targets``: targets not yet taken;
3. ``taken_targets``: targets already taken;
4. ``roi``: the region of interest.

The vector: the offset to the ROI's centre ``((xc - x) / M1, (yc - y) / M2)``, the offset to the nearest
free target by Manhattan distance (``(0, 0)`` when none is free), and the step fraction ``t /
max_steps``. What a network cannot see: anything beyond ``r`` cells but these two offsets, which agent
stands where (only counts), and which target another agent is heading for.
"""

from __future__ import annotations

import torch

from swarmq_torch.sim import local_view

OBS_KINDS = ("local", "coords", "cell")
LOCAL_CHANNELS = ("obstacle", "agents", "free_targets", "taken_targets", "roi")
LOCAL_VECTOR = ("roi_dx", "roi_dy", "target_dx", "target_dy", "step_fraction")


def observation_size(kind: str, n_cells: int, n_agents: int, view_radius: int) -> int:
    """``F``, the length of ``("agents", "observation")`` of one agent: the local view does not
    depend on the map or the number of agents, ``coords`` on the agents, ``cell`` on the map."""
    if kind == "cell":
        return n_cells
    if kind == "coords":
        return 3 + 2 * n_agents
    side = 2 * view_radius + 1
    return len(LOCAL_CHANNELS) * side * side + len(LOCAL_VECTOR)


class Observer:
    """Builds one kind of observation for worlds of one shape (``tables`` of ``M`` maps)."""

    #: Use the fused numba routine for ``local`` on CPU (:mod:`swarmq_torch.sim.local_view`); the
    #: torch code below is the reference it equals, bit for bit. ``False``: the reference always.
    fast = True

    def __init__(self, kind: str, tables, max_steps: int, view_radius: int = 5):
        if kind not in OBS_KINDS:
            raise ValueError(
                f"obs: got {kind!r}, allowed values are {', '.join(map(repr, OBS_KINDS))}"
            )
        if not isinstance(view_radius, int) or isinstance(view_radius, bool) or view_radius < 1:
            raise ValueError(f"view_radius: must be an integer >= 1, got {view_radius!r}")
        self.kind, self.max_steps, self.r = kind, max_steps, view_radius
        self.W, self.H, self.K, self.S = (
            tables.width,
            tables.height,
            tables.n_agents,
            tables.n_states,
        )
        self.to(tables)

    def to(self, tables) -> Observer:
        """(Re)build the static parts of the maps on the tables' device (the obstacle grids come from
        :meth:`set_obstacles`)."""
        W, H, r = self.W, self.H, self.r
        dev = tables.next_state.device
        M = tables.n_maps
        self.device = dev
        self.targets = tables.targets  # [M, K] cells
        self.in_roi = tables.in_roi.reshape(M, W, H)
        roi_cells = tables.in_roi.float()
        xs = (torch.arange(self.S, device=dev) // H).float()
        ys = (torch.arange(self.S, device=dev) % H).float()
        n = roi_cells.sum(1).clamp(min=1)
        self.roi_centre = torch.stack(
            [(roi_cells * xs).sum(1) / n, (roi_cells * ys).sum(1) / n], -1
        )
        d = torch.arange(-r, r + 1, device=dev)
        self.du, self.dv = d[:, None], d[None, :]
        self.Wp, self.Hp = W + 2 * r, H + 2 * r
        return self

    def set_obstacles(self, obstacles: torch.Tensor) -> None:
        """``obstacles`` ``[M, W, H]`` bool; the padded grid counts the outside as obstacle."""
        r = self.r
        M = obstacles.shape[0]
        pad = torch.ones(M, self.Wp, self.Hp, device=self.device)
        pad[:, r : r + self.W, r : r + self.H] = obstacles.to(self.device).float()
        roi = torch.zeros(M, self.Wp, self.Hp, device=self.device)
        roi[:, r : r + self.W, r : r + self.H] = self.in_roi.float()
        self.static = torch.stack([pad, roi], 1).flatten(2)  # [M, 2, Wp * Hp]

    # ------------------------------------------------------------------ sizes and specs
    @property
    def size(self) -> int:
        return observation_size(self.kind, self.S, self.K, self.r)

    def specs(self) -> dict:
        """Unbatched ``[K, ...]`` specs of the observation entries under ``"agents"``."""
        from torchrl.data import Bounded, Unbounded

        K, side, C = self.K, 2 * self.r + 1, len(LOCAL_CHANNELS)
        out = {"observation": Unbounded(shape=(K, self.size), dtype=torch.float32)}
        if self.kind == "local":
            out["view"] = Bounded(
                low=0.0, high=float(K), shape=(K, C, side, side), dtype=torch.float32
            )
            out["vector"] = Unbounded(shape=(K, len(LOCAL_VECTOR)), dtype=torch.float32)
        return out

    # ------------------------------------------------------------------ building
    def __call__(self, map_idx, pos, taken, steps) -> dict:
        """Observations of ``B`` worlds: ``map_idx`` ``[B]``, ``pos`` ``[B, K]`` cells, ``taken``
        ``[B, K]`` targets, ``steps`` ``[B]`` steps done this episode."""
        if (
            self.kind == "local"
            and self.fast
            and self.device.type == "cpu"
            and local_view.AVAILABLE
        ):
            return self._local_fast(map_idx, pos, taken, steps)
        frac = (steps.float() / self.max_steps)[:, None, None].expand(*pos.shape, 1)
        if self.kind == "cell":
            return {"observation": torch.nn.functional.one_hot(pos, self.S).float()}
        x, y = pos // self.H, pos % self.H
        if self.kind == "coords":
            B, K = pos.shape
            xy = torch.stack([x.float() / max(self.W - 1, 1), y.float() / max(self.H - 1, 1)], -1)
            ids = torch.eye(K, device=pos.device).expand(B, K, K)
            free = (~taken).float()[:, None, :].expand(B, K, K)
            return {"observation": torch.cat([xy, frac, ids, free], -1)}
        view = self._view(map_idx, x, y, taken)
        vec = torch.cat(
            [self._roi_offset(map_idx, x, y), self._target_offset(map_idx, x, y, taken), frac], -1
        )
        flat = torch.cat([view.flatten(2), vec], -1)
        return {"observation": flat, "view": view, "vector": vec}

    def _local_fast(self, map_idx, pos, taken, steps) -> dict:
        N, K = pos.shape
        side, C = 2 * self.r + 1, len(LOCAL_CHANNELS)
        out = torch.empty(N, K, self.size, dtype=torch.float32)
        c = lambda t: t.contiguous().numpy()  # noqa: E731
        local_view.local_obs(c(map_idx), c(pos), c(taken), c(steps), c(self.static), c(self.targets),
                             c(self.roi_centre), self.W, self.H, self.r, self.max_steps, out.numpy())  # fmt: skip
        n_view = C * side * side
        view = out[..., :n_view].view(N, K, C, side, side)
        return {"observation": out, "view": view, "vector": out[..., n_view:]}

    def _view(self, map_idx, x, y, taken) -> torch.Tensor:
        B, K = x.shape
        side = 2 * self.r + 1
        # The static channels: the window of every agent gathered from the padded grids (the agent
        # at (x, y) sees padded (x + u, y + v), u, v in 0 .. 2r).
        u = x[:, :, None, None] + self.r + self.du
        v = y[:, :, None, None] + self.r + self.dv
        win = (u * self.Hp + v).reshape(B, 1, -1)  # [B, 1, K * side * side]
        # One map: expanding is free; several maps: one copy per world.
        static = (
            self.static.expand(B, -1, -1) if self.static.shape[0] == 1 else self.static[map_idx]
        )
        st = static.gather(2, win.expand(B, 2, -1)).view(B, 2, K, side * side).transpose(1, 2)
        # The moving channels from pairwise offsets (K x K per world, far fewer than the window's
        # cells): agent i, or target j, lands in agent k's window at (dx + r, dy + r).
        tc = self.targets[map_idx]
        others = self._pairs(x, y, x, y, ~torch.eye(K, dtype=torch.bool, device=x.device))
        free = self._pairs(x, y, tc // self.H, tc % self.H, (~taken)[:, None, :])
        took = self._pairs(x, y, tc // self.H, tc % self.H, taken[:, None, :])
        view = torch.stack([st[:, :, 0], others, free, took, st[:, :, 1]], 2)
        return view.view(B, K, len(LOCAL_CHANNELS), side, side)

    def _pairs(self, x, y, ox, oy, keep) -> torch.Tensor:
        """``[B, K, side * side]``: for each agent ``k``, how many of the points ``(ox, oy)`` ``[B, N]``
        (where ``keep`` ``[B or 1, K or 1, N]``) fall in its window."""
        r, side = self.r, 2 * self.r + 1
        dx = ox[:, None, :] - x[:, :, None]  # [B, K, N]
        dy = oy[:, None, :] - y[:, :, None]
        inside = (dx.abs() <= r) & (dy.abs() <= r) & keep
        idx = ((dx + r) * side + (dy + r)).clamp(0, side * side - 1)
        out = torch.zeros(*x.shape, side * side, device=x.device)
        return out.scatter_add_(2, idx, inside.float())

    def _roi_offset(self, map_idx, x, y) -> torch.Tensor:
        c = self.roi_centre[map_idx]  # [B, 2]
        return torch.stack([(c[:, None, 0] - x) / self.W, (c[:, None, 1] - y) / self.H], -1)

    def _target_offset(self, map_idx, x, y, taken) -> torch.Tensor:
        t = self.targets[map_idx]  # [B, K]
        tx, ty = t // self.H, t % self.H
        dx = tx[:, None, :] - x[:, :, None]  # [B, K(agents), K(targets)]
        dy = ty[:, None, :] - y[:, :, None]
        dist = (dx.abs() + dy.abs()).float().masked_fill(taken[:, None, :], float("inf"))
        j = dist.argmin(-1, keepdim=True)
        none = taken.all(1)[:, None, None]
        ox = torch.where(none, 0, dx.gather(2, j)).float() / self.W
        oy = torch.where(none, 0, dy.gather(2, j)).float() / self.H
        return torch.cat([ox, oy], -1)
