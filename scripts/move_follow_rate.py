"""How closely a policy follows the moving task's guide (docs/moving.md, "A learned follower").

    python3 scripts/move_follow_rate.py --run runs/move-guided-dqn-shared-s0
    python3 scripts/move_follow_rate.py --policy guided
    python3 scripts/move_follow_rate.py --run RUN --maps move-50-16 --failed EVAL.json --from 300 --steps 400

Steps the policy greedily on ``--n-maps`` maps of ``--maps`` (default the validation split) with the
run's guide (``guided``: ``move.guide="route"`` with the path feature) and prints, over the steps
``--from`` .. ``--steps``, the share of agents with a move that shortens their L1 distance to the
guided slot whose move is one (``l1``), and the share of agents with a set ``guide_step`` bit whose
move has it set (``path``). ``--failed EVAL.json`` keeps the maps that report failed.
"""

from __future__ import annotations

import argparse
import json

import torch


def rates(env, act, start: int, steps: int) -> dict:
    H = env.tables.height
    n = {"l1": [0, 0], "path": [0, 0]}
    for t in range(steps):
        obs = env.observation()
        a = act(env.pos.clone(), t, env.stage.clone())
        if t >= start:
            live = ~env.over[:, None]
            slots = env.guided_slots(env.map_idx, env.obs_state())
            lag = (env.xy(env.pos) - slots).abs().sum(-1)  # L1, whatever the run's guide_lag
            nxt = torch.cat([env.tables.next_state[env.map_idx[:, None], env.pos],
                             env.pos[..., None]], -1)  # fmt: skip
            xy = torch.stack([nxt // H, nxt % H], -1)
            lag5 = (xy - slots[:, :, None]).abs().sum(-1)
            can = (lag5.amin(-1) < lag) & live
            took = torch.gather(lag5, 2, a[..., None])[..., 0] == lag5.amin(-1)
            n["l1"][0] += int(can.sum())
            n["l1"][1] += int((can & took).sum())
            if "guide_step" in obs:
                bits = torch.cat([obs["guide_step"], torch.zeros_like(lag[..., None])], -1)
                has = (bits.sum(-1) > 0) & live
                n["path"][0] += int(has.sum())
                n["path"][1] += int((has & (torch.gather(bits, 2, a[..., None])[..., 0] > 0)).sum())
        env.advance(a)
    return {k: {"agents": c, "share": h / c if c else None} for k, (c, h) in n.items()}


def main(argv: list[str] | None = None) -> None:
    from swarmq_torch.envs.moving import MoveEnv
    from swarmq_torch.learn.deep.trainer import LoadedPolicy, NetworkMover, eval_task
    from swarmq_torch.runs.folder import RunFolder
    from swarmq_torch.sim.move_policies import GuidedFollower
    from swarmq_torch.sim.moving import MoveConfig, move_maps

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="a moving-task run folder")
    ap.add_argument("--policy", choices=["guided"], help="the planner's follower instead of a run")
    ap.add_argument("--maps", default="move-50-16:validation")
    ap.add_argument("--n-maps", type=int, default=20)
    ap.add_argument("--failed", help="a report of swarmq evaluate --run: keep its failed maps")
    ap.add_argument("--from", dest="start", type=int, default=0)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args(argv)
    if (args.run is None) == (args.policy is None):
        ap.error("give --run or --policy")
    if args.run:
        ck = RunFolder(args.run).checkpoint()
        cfg = ck.config
        move, radius = cfg.task.move, cfg.task.view_radius
        if move is None or move.guide == "none":
            ap.error("--run: the run has no guide (move.guide)")
        maps = cfg.task.map_set(args.maps, args.n_maps)
    else:
        move, radius = MoveConfig(guide="route", guide_path=True), 4
        maps = move_maps(args.maps, args.n_maps, move)
    if args.failed:
        rows = json.loads(open(args.failed).read())["per_map"]
        maps = [m for m, r in zip(maps, rows) if r["success_rate"] == 0]
    env = MoveEnv(maps, batch_size=len(maps), move=move, view_radius=radius, max_steps=1000)
    env.reset()
    if args.run:
        pol = LoadedPolicy.from_payload(cfg, ck.payload, ck.run_id, ck.where)
        act = NetworkMover(pol.policy(maps[0], 0.0, eval_task(cfg))).bind(env)
    else:
        act = GuidedFollower().bind(env)
    print(json.dumps({"maps": len(maps), **rates(env, act, args.start, args.steps)}))


if __name__ == "__main__":
    main()
