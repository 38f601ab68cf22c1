"""A policy's episodes on a list of maps, in the env: the evaluation of every method that acts through
``FormationEnv`` (deep policies, planners), in the metrics of :mod:`swarmq_torch.sim.metrics`."""

from __future__ import annotations

import torch

from swarmq_torch.sim.maps import group_by_shape
from swarmq_torch.sim.metrics import map_row


@torch.no_grad()
def greedy_episodes(policy, worlds, task, device="cpu", chunk: int = 100,
                    explore: bool = False, on_step=None) -> list[dict]:  # fmt: skip
    """One episode of ``policy`` (a TensorDict module writing ``("agents", "action")``, or a planner
    whose ``bind(env)`` gives the policy of each env, :mod:`swarmq_torch.envs.planner`) on every map
    of ``worlds`` (one shape), under ``task``'s rules (a resolved task: rewards, step limit, blocking,
    observation); maps are batched ``chunk`` at a time. ``explore``: run the policy's exploration
    (an epsilon-greedy policy) instead of its deterministic mode; ``on_step(env)`` is called after
    the reset and after every step. Returns one metrics row per map."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from swarmq_torch.envs.formation import FormationEnv

    rows = []
    mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
    for lo in range(0, len(worlds), chunk):
        part = worlds[lo : lo + chunk]
        env = FormationEnv.from_config(task, batch_size=len(part), worlds=part, device=device)
        td = env.reset()
        watch = on_step or (lambda env: None)
        watch(env)
        act = policy.bind(env) if hasattr(policy, "bind") else policy
        with set_exploration_type(mode):
            while not bool(env.over.all()):
                td = env.step(act(td))["next"]
                watch(env)
        rows += episode_rows(env, part)
    return rows


def episode_rows(env, worlds) -> list[dict]:
    """The metrics of the episodes that just ended, from the env's own counters: the steps of the
    episode (the last arrival on success, the limit on a failure) and the agents' moves."""
    st = env.st
    ok, fin = st.taken.all(1).cpu(), st.finished.cpu()
    team, moves = st.step.cpu(), st.ep_agent_steps.cpu()
    return [map_row(w, float(ok[b]), float(fin[b].float().mean()), float(team[b]), float(moves[b]))
            for b, w in enumerate(worlds)]  # fmt: skip


def by_shape(worlds) -> list[tuple[tuple[int, int, int], list[int]]]:
    """``[((width, height, agents), indices)]``: the maps one env can batch together."""
    return list(group_by_shape(worlds).items())
