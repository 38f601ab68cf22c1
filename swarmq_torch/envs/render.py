"""Pictures of a world: a still image (numpy RGB or PNG) and a GIF of an episode (matplotlib, extra ``[plot]``)."""

from __future__ import annotations

import numpy as np

from swarmq_torch.sim.world import World

COLORS = {
    "free": (1.0, 1.0, 1.0),
    "obstacle": (0.15, 0.15, 0.15),
    "base": (0.85, 0.92, 1.0),
    "roi": (1.0, 0.93, 0.8),
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw(ax, world: World, agents=None, trajectories=None, title=None):
    W, H = world.width, world.height
    img = np.ones((H, W, 3))
    for name, rect in (("base", world.base), ("roi", world.roi)):
        x0, y0, w, h = rect
        img[y0 : y0 + h, x0 : x0 + w] = COLORS[name]
    xs, ys = np.nonzero(world.obstacles)
    img[ys, xs] = COLORS["obstacle"]
    ax.imshow(img, origin="lower", extent=(-0.5, W - 0.5, -0.5, H - 0.5), interpolation="nearest")
    ax.scatter(
        world.targets[:, 0],
        world.targets[:, 1],
        marker="s",
        s=30,
        facecolors="none",
        edgecolors="tab:red",
        label="targets",
    )
    ax.scatter(
        world.starts[:, 0],
        world.starts[:, 1],
        marker="o",
        s=12,
        c="tab:blue",
        alpha=0.4,
        label="starts",
    )
    if trajectories is not None:
        tr = np.asarray(trajectories)  # [T, K] cells
        for k in range(tr.shape[1]):
            ax.plot(tr[:, k] // H, tr[:, k] % H, lw=0.8, alpha=0.7)
    if agents is not None:
        a = np.asarray(agents)
        ax.scatter(
            a[:, 0],
            a[:, 1],
            marker="o",
            s=25,
            c="tab:green",
            edgecolors="k",
            label="agents",
            zorder=3,
        )
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(-0.5, H - 0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def world_rgb(world: World, agents=None, trajectories=None, size: float = 5.0) -> np.ndarray:
    """``[H_px, W_px, 3]`` uint8 picture of the map, targets, agents and optional trajectories."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(size, size), dpi=80)
    _draw(ax, world, agents, trajectories)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def save_png(path, world: World, agents=None, trajectories=None, title=None) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    _draw(ax, world, agents, trajectories, title)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)


def _savefig(fig, path) -> None:
    import io as _io

    from swarmq_torch.io import atomic_write_bytes

    buf = _io.BytesIO()
    fig.savefig(buf, format=str(path).rsplit(".", 1)[-1])
    atomic_write_bytes(path, buf.getvalue())


def save_gif(path, world: World, trajectory: np.ndarray, fps: int = 10, every: int = 1) -> None:
    """An animation of one episode: ``trajectory [T, K]`` cells per step."""
    from PIL import Image

    plt = _plt()
    H = world.height
    frames = []
    idx = list(range(0, trajectory.shape[0], every))
    if idx[-1] != trajectory.shape[0] - 1:
        idx.append(trajectory.shape[0] - 1)
    for t in idx:
        fig, ax = plt.subplots(figsize=(4, 4), dpi=70)
        cells = trajectory[t]
        _draw(
            ax,
            world,
            agents=np.stack([cells // H, cells % H], 1),
            trajectories=trajectory[: t + 1],
            title=f"step {t}",
        )
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
        plt.close(fig)
    import io as _io

    from swarmq_torch.io import atomic_write_bytes

    buf = _io.BytesIO()
    frames[0].save(
        buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0
    )
    atomic_write_bytes(path, buf.getvalue())


def learning_curve(
    path,
    curves: dict,
    title: str = "",
    ylabel: str = "team steps",
    xlabel: str = "episode",
    smooth: int = 50,
    window_start=None,
    x0: int = 0,
) -> None:
    """Plot ``{label: [trials, episodes] tensor}`` as mean (smoothed) with a min-max band over trials."""
    import torch

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for label, c in curves.items():
        c = torch.as_tensor(c, dtype=torch.float64)
        if c.dim() == 1:
            c = c[None]
        k = max(1, min(smooth, c.shape[1]))
        ker = torch.ones(1, 1, k, dtype=torch.float64) / k
        sm = torch.nn.functional.conv1d(c[:, None], ker).squeeze(1)
        x = np.arange(sm.shape[1]) + (k - 1) + x0
        mean = sm.mean(0).numpy()
        ax.plot(x, mean, label=label, lw=1.2)
        ax.fill_between(x, sm.amin(0).numpy(), sm.amax(0).numpy(), alpha=0.2)
    if window_start is not None:
        ax.axvline(window_start, color="gray", ls=":", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _savefig(fig, path)
    plt.close(fig)
