"""``swarmq render``: one greedy episode of a trained run as an animation (``.gif``) or a picture
(``.png``), for every method (the family replays its own policy: the tables' episode, or the
network's in the env); or, with ``--task move --policy NAME``, one episode of a moving-task policy
drawn by the env (the slots the formation would fill in yellow)."""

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


def render_move_policy(policy: str, out, maps: str | None = None, index: int = 0,
                       max_frames: int = 120, move: dict | None = None, seed: int = 0) -> Path:  # fmt: skip
    """Animate (``.gif``) or draw the last step (``.png``) of policy ``policy`` of the moving task on
    map ``index`` of ``maps`` (default ``move-50-16``), through :class:`~swarmq_torch.envs.moving.MoveEnv`'s
    own pictures; ``seed``: sql-move's explorers. Returns the path."""
    import io

    from PIL import Image

    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.io import atomic_write_bytes
    from swarmq_torch.sim.move_policies import policy_maker, policy_move
    from swarmq_torch.sim.moving import MoveConfig, move_maps

    out = check_output_file(out)
    if out.suffix not in (".gif", ".png"):
        raise ValueError(f"out: expected a .gif or .png file, got {out.name!r}")
    maker, _ = policy_maker(policy, {"seed": seed})
    mc = policy_move(policy, MoveConfig.from_dict(move or {}))
    m = move_maps(maps or "move-50-16", index + 1, mc)[index]
    frames: list = []
    (row,) = run_episodes(maker, [m], 1000, move=mc,
                          on_step=lambda env: frames.append(env.pixels(6)[0]))  # fmt: skip
    n, k = len(frames), min(max_frames, len(frames))
    idx = sorted({round(i * (n - 1) / max(1, k - 1)) for i in range(k)})  # the first and the last
    images = [Image.fromarray(frames[i].numpy()) for i in idx]
    buf = io.BytesIO()
    if out.suffix == ".png":
        images[-1].save(buf, format="PNG")
    else:
        images[0].save(
            buf, format="GIF", save_all=True, append_images=images[1:], duration=100, loop=0
        )
    atomic_write_bytes(out, buf.getvalue())
    return out
