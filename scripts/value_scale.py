"""The scale of trained deep runs' values: their mean and their spread over the actions.

    python3 scripts/value_scale.py --maps paper-layout:validation --n-maps 4 runs/A runs/B ...

For each run, its value network (the checkpoint's ``value``, agent ``k`` on network ``k mod N``)
on the first observation of every agent of the first ``--n-maps`` maps of ``--maps``, under the
run's evaluation task with agent blocking: the mean value over agents and actions, and the mean
and largest spread (an agent's best action's value minus its worst). The path prior is left out:
these are the network's own values (docs/dqn.md, "Training on both agent counts"). One JSON line
per run.
"""

from __future__ import annotations

import argparse
import json

import torch

from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.learn.deep.networks import cycle_networks, mlp_forward, mlp_layers
from swarmq_torch.learn.deep.trainer import eval_task
from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.sim.families import family_maps


def value_scale(run: str, maps: str, n_maps: int) -> dict:
    with RunFolder(run, "run") as folder:
        ck = folder.checkpoint()
    cfg, d = ck.config, ck.payload
    worlds = family_maps(maps, n_maps)
    env = FormationEnv.from_config(eval_task(cfg, True), batch_size=len(worlds), worlds=worlds,
                                   resample_maps=False)  # fmt: skip
    env.reset()
    obs = env.observe()  # [B, K, F]
    weights = d["value"]
    if not cfg.spec.shared and d["value_agents"] != env.n_agents:
        weights = cycle_networks(weights, d["value_agents"], env.n_agents)
    with torch.no_grad():
        q = mlp_forward(mlp_layers(weights), cfg.spec.shared, obs)  # [B, K, A]
    spread = q.amax(-1) - q.amin(-1)
    return {"run": run, "maps": maps, "n_maps": len(worlds), "value_mean": round(float(q.mean()), 3),
            "spread_mean": round(float(spread.mean()), 3),
            "spread_max": round(float(spread.max()), 3)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="deep run folders")
    ap.add_argument("--maps", default="paper-layout:validation", help="a map family NAME[:SPLIT]")
    ap.add_argument("--n-maps", type=int, default=4, help="maps of the set")
    args = ap.parse_args()
    for run in args.runs:
        print(json.dumps(value_scale(run, args.maps, args.n_maps)), flush=True)


if __name__ == "__main__":
    main()
