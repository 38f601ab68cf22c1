"""A moving-task run's greedy success with the action mask, whatever it trained with
(docs/moving.md, "A learned follower"): how much of its failure is moves into walls.

    python3 scripts/move_masked_eval.py --run runs/move-guided-dqn-shared-s0 --maps move-50-16 --n-maps 100
    python3 scripts/move_masked_eval.py --run RUN --maps move-50-16 --n-maps 100 --walls EVAL.json

Steps the run's network greedily on ``--n-maps`` maps of ``--maps`` (held-out by default), once
choosing among every action and once among the env's legal ones (``("agents", "action_mask")``),
and prints both success rates as JSON. ``swarmq evaluate --run`` acts as the run trained
(``DQNConfig.action_mask``; ``--action-mask`` acts masked). ``--walls EVAL.json`` (a report of
``swarmq evaluate --run`` on the same maps) instead steps the run as trained on the maps the report
failed and counts, at the last step, the maps with an agent whose greedy action is a move into a
wall, those agents, and how many of them have a ``guide_step`` bit set. ``--stuck EVAL.json``
steps the run as that report acted (its ``action_mask``) on the maps it failed and prints, per
map, every agent off its goal slot at the last step: its L1 distance from its guided slot, its
``guide_step`` bits and how many cells it stood on in the last 40 steps (1: it stays; 2: it steps
to and fro).

    python3 scripts/move_masked_eval.py --run RUN --maps move-50-16 --n-maps 100 --stuck EVAL.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json


def walls(cfg, ck, maps) -> dict:
    import torch

    out = {"failed_maps": len(maps), "maps_with_an_agent_into_a_wall": 0, "agents_into_a_wall": 0,
           "of_them_with_a_path_bit": 0}  # fmt: skip
    if not maps:
        return out
    env, a, _ = _rollout(cfg, ck, maps, 0)
    into = ~torch.gather(env.action_mask(), 2, a[..., None])[..., 0]
    hint = env._path_bits(env.map_idx, env.obs_state()) if env.path_hint else torch.zeros_like(into)
    out.update(maps_with_an_agent_into_a_wall=int(into.any(1).sum()),
               agents_into_a_wall=int(into.sum()), of_them_with_a_path_bit=int((into & (hint > 0)).sum()))  # fmt: skip
    return out


def _rollout(cfg, ck, maps, last: int):
    """The run's greedy episode on ``maps`` to the step limit; returns the env at the last step,
    the last action and the agents' cells over the ``last`` steps before it ``[last, B, K]``."""
    import torch

    from swarmq_torch.envs.moving import MoveEnv
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, NetworkMover, eval_task

    env = MoveEnv(maps, batch_size=len(maps), move=cfg.task.move, view_radius=cfg.task.view_radius,
                  max_steps=cfg.eval_max_steps)  # fmt: skip
    env.reset()
    pol = LoadedPolicy.from_payload(cfg, ck.payload, ck.run_id, ck.where)
    act = NetworkMover(pol.policy(maps[0], 0.0, eval_task(cfg))).bind(env)
    cells = []
    for t in range(cfg.eval_max_steps):
        a = act(env.pos.clone(), t, env.stage.clone())
        if t < cfg.eval_max_steps - 1:
            env.advance(a)
            if t >= cfg.eval_max_steps - 1 - last:
                cells.append(env.pos.clone())
    return env, a, torch.stack(cells) if cells else None


def stuck(cfg, ck, maps) -> list[dict]:
    """``--stuck``: per failed map, the agents off their goal slot at the last step."""
    if not maps:
        return []
    env, _, cells = _rollout(cfg, ck, maps, 40)
    st = env.obs_state()
    l1 = (env.xy(env.pos.long()) - env.guided_slots(env.map_idx, st)).abs().sum(-1)
    bits = env._path_bits(env.map_idx, st) if env.path_hint else 0 * l1
    off = env.pos != env.goal()
    return [{"map": b, "agents": [{"agent": k, "l1_to_guided_slot": int(l1[b, k]),
                                   "guide_step_bits": int(bits[b, k]),
                                   "cells_in_last_40_steps": len(set(cells[:, b, k].tolist()))}
                                  for k in off[b].nonzero().flatten().tolist()]}
            for b in range(len(maps))]  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    from swarmq_torch.envs.moving import run_episodes
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, NetworkMover, eval_task
    from swarmq_torch.runs.folder import RunFolder

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a moving-task deep run folder")
    ap.add_argument("--maps", default="move-50-16")
    ap.add_argument("--n-maps", type=int, default=100)
    ap.add_argument(
        "--walls", metavar="EVAL.json", help="count the moves into walls on its failures"
    )
    ap.add_argument(
        "--stuck", metavar="EVAL.json", help="the agents off their slots on its failures"
    )
    args = ap.parse_args(argv)
    ck = RunFolder(args.run).checkpoint()
    cfg = ck.config
    if cfg.task.kind != "move":
        ap.error("--run: not a moving-task run")
    maps = cfg.task.map_set(args.maps, args.n_maps)
    for flag, report in (("--walls", args.walls), ("--stuck", args.stuck)):
        if not report:
            continue
        rep = json.loads(open(report).read())
        rows = rep["per_map"]
        if len(rows) != len(maps):
            ap.error(f"{flag}: the report has {len(rows)} maps, --maps/--n-maps give {len(maps)}")
        failed = [m for m, r in zip(maps, rows) if r["success_rate"] == 0]
        if flag == "--walls":
            print(json.dumps(walls(cfg, ck, failed)))
        else:
            if not isinstance(rep.get("action_mask"), bool):
                ap.error("--stuck: the report does not say how the network acted (action_mask); "
                         "evaluate the run again")  # fmt: skip
            acted = dataclasses.replace(cfg, action_mask=rep["action_mask"])
            idx = [r["map"] for r in rows if r["success_rate"] == 0]
            print(json.dumps([{**d, "map": i} for i, d in zip(idx, stuck(acted, ck, failed))]))
        return
    out = {"maps": len(maps), "trained_masked": cfg.action_mask}
    for masked in (False, True):
        c = dataclasses.replace(cfg, action_mask=masked)
        pol = LoadedPolicy.from_payload(c, ck.payload, ck.run_id, ck.where)
        act = NetworkMover(pol.policy(maps[0], 0.0, eval_task(c)))
        rows = run_episodes(act, maps, c.eval_max_steps, move=c.task.move,
                            view_radius=c.task.view_radius)  # fmt: skip
        out["masked" if masked else "unmasked"] = sum(r["success_rate"] for r in rows) / len(rows)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
