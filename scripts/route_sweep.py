"""How well ``sql-move``'s explorers learn the route, by exploration rate, episodes and sharing, on a
map set's validation maps (how its defaults were chosen; docs/moving.md, "The learner").

    python3 scripts/route_sweep.py --set move-50-16:validation --n-maps 20 \
        --epsilon 0.5,0.7,0.9 --episodes 25,50,100,200

For each setting it prints the share of maps whose route reaches the goal, the learned cost-to-go
at the leader's start over the optimum (the leader planner's Dijkstra cost; 1.000 is optimal), the
share of maps where it is exactly optimal, the explorer steps walked and the seconds.
"""

from __future__ import annotations

import argparse
import time

import torch

from swarmq_torch.sim import move_policies as mp
from swarmq_torch.sim.dynamics import build_tables
from swarmq_torch.sim.move_route import UNKNOWN, RouteConfig, as_field, learn_routes, route_costs
from swarmq_torch.sim.moving import MoveConfig, move_maps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", default="move-50-16:validation")
    ap.add_argument("--n-maps", type=int, default=20)
    ap.add_argument("--epsilon", default="0.5,0.7,0.9")
    ap.add_argument("--episodes", default="25,50,100")
    ap.add_argument("--sharing", default="sie,none")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    maps = move_maps(args.set, args.n_maps, MoveConfig())
    tables = build_tables([m.world for m in maps])
    B, H, K = len(maps), tables.height, tables.starts.shape[1]
    b = torch.arange(B)
    L, _, clash = mp.leader_frame(maps, H)
    optimum = mp.planned_field(maps, tables, L, clash)[:, -1]
    start = tables.starts[b, L]
    goal = torch.as_tensor([int(m.goal[int(L[i]), 0]) * H + int(m.goal[int(L[i]), 1])
                            for i, m in enumerate(maps)])  # fmt: skip
    best = optimum[b, start].double()
    tau = route_costs(clash, mp.CLEARANCE)
    print(f"{args.set}, {B} maps, K = {K} explorers, seed {args.seed}")
    print(
        "| epsilon | episodes | sharing | route found | cost / optimum | optimal | steps | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for eps in [float(e) for e in args.epsilon.split(",")]:
        for ep in [int(e) for e in args.episodes.split(",")]:
            for sharing in args.sharing.split(","):
                cfg = RouteConfig(episodes=ep, epsilon=eps, sharing=sharing, seed=args.seed)
                t0 = time.perf_counter()
                out = learn_routes(tables.next_state, tau, start, goal, K, L, cfg)
                dt = time.perf_counter() - t0
                f = as_field(out["Q"], goal)[b, start].double()
                ok = f < UNKNOWN
                ratio = (f[ok] / best[ok]).mean().item() if ok.any() else float("nan")
                print(f"| {eps} | {ep} | {sharing} | {ok.double().mean():.2f} | {ratio:.3f} | "
                      f"{(f == best).double().mean():.2f} | {out['steps']:,} | {dt:.1f} |",
                      flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
