"""A multi-agent DQN on FormationEnv, written the standard TorchRL way (a recipe to copy).

Independent Q-learning with one network shared by all agents (it sees the agent's one-hot id):
``Collector`` over a batched ``FormationEnv``, ``TensorDictReplayBuffer`` with ``LazyTensorStorage``,
``QValueModule`` + ``EGreedyModule`` (annealed epsilon), ``DQNLoss`` (double DQN) with its keys set to the
env's per-agent entries, and ``SoftUpdate`` for the target network. Nothing here is specific to this
library but the env.

    python3 scripts/torchrl_dqn.py                  # 8 x 8, 2 agents: greedy success in under a minute
    python3 scripts/torchrl_dqn.py --frames 4000    # a short smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, MultiAgentMLP, QValueModule
from torchrl.objectives import DQNLoss, SoftUpdate

from swarmq_torch import FormationEnv, WorldConfig


@dataclass
class Args:
    seed: int = 0
    """Seeds torch (network initialisation, exploration, replay sampling) and the env."""
    width: int = 8
    """Grid width (and height)."""
    agents: int = 2
    """Agents (and targets)."""
    obstacle_density: float = 0.0
    """Fraction of cells that are obstacles."""
    obs: str = "local"
    """Observation kind of the env: coords | local | cell."""
    max_steps: int = 50
    """Episode step limit."""
    num_envs: int = 16
    """Worlds stepped together (the env's batch)."""
    frames: int = 60_000
    """Total env steps x worlds collected."""
    frames_per_batch: int = 320
    """Env steps x worlds per collection."""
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
    """Soft target update rate (SoftUpdate's eps = 1 - tau)."""
    eps_start: float = 1.0
    """Initial exploration rate."""
    eps_end: float = 0.05
    """Final exploration rate."""
    eps_frames: int = 30_000
    """Frames over which epsilon anneals linearly."""
    hidden: int = 64
    """Width of the two hidden layers."""
    eval_episodes: int = 16
    """Greedy evaluation episodes (one per world) at the end."""
    out: str | None = None
    """Write the final metrics here as JSON."""


def make_env(a: Args) -> FormationEnv:
    world = WorldConfig(
        width=a.width, height=a.width, agents=a.agents, obstacle_density=a.obstacle_density
    )
    return FormationEnv(world, batch_size=a.num_envs, obs=a.obs, max_steps=a.max_steps, seed=a.seed)


def make_policy(env: FormationEnv, a: Args):
    spec = env.full_action_spec_unbatched  # the Composite spec (see docs/world.md for the leaf one)
    net = MultiAgentMLP(
        n_agent_inputs=env.observer.size,
        n_agent_outputs=4,
        n_agents=env.n_agents,
        centralised=False,
        share_params=True,
        depth=2,
        num_cells=a.hidden,
    )
    value = TensorDictModule(
        net, in_keys=[("agents", "observation")], out_keys=[("agents", "action_value")]
    )
    qvalue = QValueModule(
        spec=spec,
        action_value_key=("agents", "action_value"),
        out_keys=[
            ("agents", "action"),
            ("agents", "action_value"),
            ("agents", "chosen_action_value"),
        ],
    )
    policy = TensorDictSequential(value, qvalue)
    greedy = EGreedyModule(
        spec=spec,
        eps_init=a.eps_start,
        eps_end=a.eps_end,
        annealing_num_steps=a.eps_frames,
        action_key=("agents", "action"),
    )
    return policy, TensorDictSequential(policy, greedy), greedy


def evaluate(env: FormationEnv, policy) -> dict:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.max_steps, policy, break_when_any_done=False)
    done = td["next", "done"][..., 0]  # [B, T]
    first = done.float().argmax(1)  # the step each world's first episode ended
    b = torch.arange(done.shape[0])
    success = td["next", "terminated"][..., 0][b, first]
    return {
        "success_rate": float(success.float().mean()),
        "team_steps": float(torch.where(success, first + 1, env.max_steps).float().mean()),
    }


def main(a: Args) -> dict:
    # ---- seeding, in one place
    torch.manual_seed(a.seed)
    env = make_env(a)
    policy, explore, greedy = make_policy(env, a)

    loss = DQNLoss(policy, action_space=env.full_action_spec_unbatched["agents", "action"],
                   delay_value=True, double_dqn=True, loss_function="l2")  # fmt: skip
    loss.set_keys(
        action_value=("agents", "action_value"),
        action=("agents", "action"),
        value=("agents", "chosen_action_value"),
        reward=("agents", "reward"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(gamma=a.gamma)
    target = SoftUpdate(loss, eps=1.0 - a.tau)
    opt = torch.optim.Adam(loss.parameters(), lr=a.lr)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(a.buffer_size), batch_size=a.batch_size
    )
    collector = Collector(env, explore, frames_per_batch=a.frames_per_batch, total_frames=a.frames)

    t0 = time.perf_counter()
    for i, data in enumerate(collector):
        buffer.extend(data.reshape(-1))
        greedy.step(data.numel())
        if len(buffer) < a.batch_size:
            continue
        for _ in range(a.updates_per_batch):
            out = loss(buffer.sample())
            opt.zero_grad()
            out["loss"].backward()
            opt.step()
            target.step()
        if i % 25 == 0:
            ends = data["next", "done"][..., 0]
            wins = data["next", "terminated"][..., 0][ends]
            rate = float(wins.float().mean()) if ends.any() else float("nan")
            print(f"frames {collector._frames:>7}  eps {greedy.eps.item():.2f}  "
                  f"loss {out['loss'].item():.3f}  success {rate:.2f}", flush=True)  # fmt: skip
    collector.shutdown()
    result = {"seconds": time.perf_counter() - t0, **evaluate(make_env(a), policy)}
    print(json.dumps(result))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"args": dataclasses.asdict(a), **result}, f, indent=2)
    return result


def parse() -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        kind = type(f.default) if f.default is not None else str
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default)
    return Args(**vars(p.parse_args()))


if __name__ == "__main__":
    main(parse())
