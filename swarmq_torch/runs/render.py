"""``swarmq render``: one greedy episode of a trained run as an animation (``.gif``) or a picture
(``.png``), for every method (the family replays its own policy: the tables' episode, or the
network's in the env)."""

from __future__ import annotations

from pathlib import Path

from swarmq_torch.runs.folder import RunFolder, check_output_file

#: Seeds the tie-breaking draws of the greedy episode that ``render_run`` shows.
RENDER_SEED = 12345


def render_run(run, out, trial: int = 0, max_frames: int = 120) -> Path:
    """Animate (``.gif``) or draw (``.png``) one greedy episode of the run folder ``run``: trial
    ``trial``'s world for a tabular run, held-out map ``trial`` for a deep one; returns the path."""
    from swarmq_torch.envs.render import save_gif, save_png

    out = check_output_file(out)
    if out.suffix not in (".gif", ".png"):
        raise ValueError(f"out: expected a .gif or .png file, got {out.name!r}")
    folder = RunFolder(run)
    if not folder.path.is_dir():
        raise FileNotFoundError(f"run: no such folder {folder.path}")
    ck = folder.checkpoint()
    world, tr, title = ck.family.load("trajectory")(ck, trial, RENDER_SEED)
    if out.suffix == ".png":
        H = world.height
        agents = [(int(c) // H, int(c) % H) for c in tr[-1]]
        save_png(out, world, agents=agents, trajectories=tr, title=title)
    else:
        save_gif(out, world, tr, every=max(1, len(tr) // max_frames))
    return out
