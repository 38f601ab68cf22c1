"""How many entries of the local observation are nonzero: what ``first_layer=sparse`` has to sum.

    python3 scripts/obs_density.py                        # the default task, random moves
    python3 scripts/obs_density.py --run runs/fl-sparse-s0  # a deep run's replay at its checkpoint

Prints the mean nonzero entries per agent observation, in all and per channel of the view.
"""

from __future__ import annotations

import argparse

import torch

from swarmq_torch.sim.observations import LOCAL_CHANNELS


def random_moves(steps: int, seed: int) -> torch.Tensor:
    """``[rows, F]`` the observations of the default deep task's worlds under random moves."""
    from swarmq_torch.bench.deep import deep_config
    from swarmq_torch.learn.deep.run import DeepRun

    cfg = deep_config("dqn-shared", "fused", 1).replace(seed=seed)  # the bench's task and pool
    run = DeepRun(cfg)
    env, g = run.env, torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        env.advance(torch.randint(0, env.n_actions, (cfg.num_envs, run.K), generator=g))
        term, trunc = env.flags()[:2]
        done = (term | trunc)[:, 0]
        if bool(done.any()):
            env.reset_worlds(done)
        out.append(env.observe_state(env.map_idx, env.obs_state())["observation"])
    return torch.cat(out).reshape(-1, out[0].shape[-1])


def replay_sample(run_dir: str, batches: int) -> torch.Tensor:
    """``[rows, F]`` observations sampled from a run's replay as its checkpoint left it."""
    from swarmq_torch.learn.deep.run import DeepRun
    from swarmq_torch.runs.checkpoint import read_checkpoint

    ck = read_checkpoint(f"{run_dir}/checkpoint.pt")
    run = DeepRun(ck.config)
    run.load_state_dict(ck.payload)
    obs = [run.replay.sample()["observation"] for _ in range(batches)]
    return torch.cat(obs).reshape(-1, obs[0].shape[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="a deep run folder (default: random moves on the default task)")
    ap.add_argument("--steps", type=int, default=200, help="random-move steps of 32 worlds")
    ap.add_argument("--batches", type=int, default=20, help="replay batches sampled from --run")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    x = replay_sample(a.run, a.batches) if a.run else random_moves(a.steps, a.seed)
    side2 = (x.shape[-1] - 5) // len(LOCAL_CHANNELS)
    nz = x != 0
    print(f"{x.shape[0]:,} observations of {x.shape[-1]} entries: {nz.sum(1).float().mean():.1f} "
          f"nonzero on average ({nz[:, : -5].sum(1).float().mean():.1f} in the view)")  # fmt: skip
    for c, name in enumerate(LOCAL_CHANNELS):
        part = nz[:, c * side2 : (c + 1) * side2].sum(1).float().mean()
        print(f"  {name}: {part:.1f} of {side2}")


if __name__ == "__main__":
    main()
