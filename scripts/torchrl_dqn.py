"""A multi-agent DQN on FormationEnv, written the standard TorchRL way (a recipe to copy).

Independent Q-learning with one network shared by all agents: ``Collector`` over a batched
``FormationEnv``, ``TensorDictReplayBuffer`` with ``LazyTensorStorage``, ``QValueModule`` +
``EGreedyModule`` (annealed epsilon), ``DQNLoss`` (double DQN) on the env's per-agent entries, and a
soft target update. The env, the network, the policy modules and the loss come from the package's own
builders (those ``swarmq train --method dqn`` uses), so the recipe is the library's DQN without its
run folder, sharing and fast path.

    python3 scripts/torchrl_dqn.py                   # 8 x 8, 2 agents (the README quotes its time)
    python3 scripts/torchrl_dqn.py --frames 3200     # a short smoke run
    python3 scripts/torchrl_dqn.py --help            # every option, its default and meaning
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from swarmq_torch.config import field_docs
from swarmq_torch.envs.formation import FormationEnv
from swarmq_torch.learn.deep.networks import policy_modules, value_network
from swarmq_torch.learn.deep.run import make_loss
from swarmq_torch.sim.task import TaskConfig
from swarmq_torch.sim.world import WorldConfig


@dataclass
class Args:
    seed: int = 0
    """Seeds torch (network initialisation, exploration, replay sampling) and the env."""
    threads: int = 1
    """torch intra-op threads (1 is fastest for these small networks on a shared CPU)."""
    width: int = 8
    """Grid width and height."""
    agents: int = 2
    """Agents (and targets)."""
    obstacle_density: float = 0.0
    """Fraction of cells that are obstacles."""
    obs: str = "local"
    """Observation kind of the env: local | coords | cell."""
    max_steps: int = 50
    """Episode step limit (also the greedy evaluation's)."""
    num_envs: int = 16
    """Worlds stepped together (the env's batch; also the evaluation's episodes)."""
    frames: int = 64_000
    """Total env steps x worlds collected; a multiple of frames_per_batch."""
    frames_per_batch: int = 320
    """Env steps x worlds per collection; a multiple of num_envs."""
    buffer_size: int = 50_000
    """Replay capacity in transitions (one transition holds every agent)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    updates_per_batch: int = 8
    """Gradient steps per collection."""
    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = 0.9
    """Discount (the paper's)."""
    tau: float = 0.01
    """Soft target update rate."""
    eps_start: float = 1.0
    """Initial exploration rate."""
    eps_end: float = 0.05
    """Final exploration rate."""
    eps_frames: int = 32_000
    """Frames over which epsilon anneals linearly."""
    hidden: int = 64
    """Width of the two hidden layers."""
    out: str = ""
    """Write the final metrics here as JSON (nothing written when empty)."""

    # The loss options make_loss reads, fixed here: the recipe is plain double DQN, soft updates.
    double_dqn = True
    loss_function = "l2"
    target_update = "soft"
    hard_update_every = 0


def check(a: Args) -> None:
    """Refuse arguments the run cannot use, naming the option."""
    positive = ("threads", "width", "agents", "max_steps", "num_envs", "frames", "frames_per_batch",
                "buffer_size", "batch_size", "updates_per_batch", "eps_frames", "hidden")  # fmt: skip
    for name in positive:
        if getattr(a, name) < 1:
            raise SystemExit(
                f"--{name.replace('_', '-')}: must be at least 1, got {getattr(a, name)}"
            )
    if a.frames_per_batch % a.num_envs:
        raise SystemExit(f"--frames-per-batch: must be a multiple of --num-envs ({a.num_envs}), got {a.frames_per_batch}")  # fmt: skip
    if a.frames % a.frames_per_batch:
        raise SystemExit(f"--frames: must be a multiple of --frames-per-batch ({a.frames_per_batch}), got {a.frames}")  # fmt: skip


def make_env(a: Args) -> FormationEnv:
    world = WorldConfig(
        width=a.width, height=a.width, agents=a.agents, obstacle_density=a.obstacle_density
    )
    task = TaskConfig(world=world, max_steps=a.max_steps, obs=a.obs)
    return FormationEnv.from_config(task, batch_size=a.num_envs, seed=a.seed)


def evaluate(env: FormationEnv, policy) -> dict:
    """Each world's first greedy episode: the success rate and mean team steps."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.max_steps, policy, break_when_any_done=False)
    done = td["next", "done"][..., 0]  # [B, T]
    first = done.float().argmax(1)
    b = torch.arange(done.shape[0])
    success = td["next", "terminated"][..., 0][b, first]
    return {
        "success_rate": float(success.float().mean()),
        "team_steps": float(torch.where(success, first + 1, env.max_steps).float().mean()),
    }


def main(a: Args) -> dict:
    check(a)
    # ---- seeding and threads, in one place
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    env = make_env(a)
    spec = env.full_action_spec_unbatched
    value = value_network(env.observer.size, env.n_agents, shared=True, hidden=a.hidden, depth=2)
    policy, explore, egreedy = policy_modules(value, spec, a.eps_start, a.eps_end, a.eps_frames)
    loss, target = make_loss(policy, spec, a)
    opt = torch.optim.Adam(loss.parameters(), lr=a.lr)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(a.buffer_size), batch_size=a.batch_size
    )
    collector = Collector(env, explore, frames_per_batch=a.frames_per_batch, total_frames=a.frames,
                          auto_register_policy_transforms=False)  # fmt: skip

    t0 = time.perf_counter()
    for i, data in enumerate(collector):
        buffer.extend(data.reshape(-1))
        egreedy.step(data.numel())
        if len(buffer) < a.batch_size:
            continue
        for _ in range(a.updates_per_batch):
            out = loss(buffer.sample())
            opt.zero_grad()
            out["loss"].mean().backward()
            opt.step()
            target.step()
        if i % 25 == 0:
            ends = data["next", "done"][..., 0]
            wins = data["next", "terminated"][..., 0][ends]
            rate = float(wins.float().mean()) if ends.any() else float("nan")
            print(f"batch {i:>4}  eps {egreedy.eps.item():.2f}  loss {out['loss'].mean().item():.3f}  "
                  f"success {rate:.2f}", flush=True)  # fmt: skip
    collector.shutdown()
    result = {"seconds": time.perf_counter() - t0, **evaluate(make_env(a), policy)}
    print(json.dumps(result))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"args": dataclasses.asdict(a), **result}, f, indent=2)
    return result


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    docs = field_docs(Args)
    for f in dataclasses.fields(Args):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                       help=docs[f.name].replace("%", "%%"))  # fmt: skip
    return p


if __name__ == "__main__":
    main(Args(**vars(parser().parse_args())))
