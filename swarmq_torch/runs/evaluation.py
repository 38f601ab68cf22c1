"""Greedy evaluation on a list of maps, for deep and tabular runs, in one set of metrics.

Per map (averaged over its episodes), then ``{"mean", "std", "n"}`` over maps:

``success_rate``        1 when every target is taken, else 0
``agent_success_rate``  the fraction of agents on a target at the end
``team_steps``          the last arrival (Eq. 1) on success, the step limit on a failure
``sum_of_costs``        the agents' moves summed: each agent moves until it takes a target (the step
                        limit for an agent that never does)
``lower_bound``         :meth:`World.lower_bound` (bottleneck assignment on BFS distances)
``optimality_gap``      ``team_steps / lower_bound - 1``

``evaluate_run`` reads a run folder: a deep run is evaluated on ``heldout`` (default), ``train``,
``paper`` or maps from a file (:func:`swarmq_torch.sim.maps.load_maps`); a tabular run on its own maps
(``train``, the default; its tables hold one map each, so no other map is allowed).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from swarmq_torch.config import err as _err
from swarmq_torch.sim.metrics import mean_std, optimality_gap

METRICS = ("success_rate", "agent_success_rate", "team_steps", "sum_of_costs", "lower_bound",
           "optimality_gap")  # fmt: skip
MAP_CHOICES = ("heldout", "train", "paper")


def map_row(world, success: float, agent_success: float, team_steps: float, soc: float) -> dict:
    lb = world.lower_bound()
    return {
        "success_rate": success,
        "agent_success_rate": agent_success,
        "team_steps": team_steps,
        "sum_of_costs": soc,
        "lower_bound": float(lb),
        "optimality_gap": float(optimality_gap(team_steps, lb)),
    }


def summarise(rows: list[dict]) -> dict:
    return {k: mean_std(torch.tensor([r[k] for r in rows], dtype=torch.float64)) for k in METRICS}


@torch.no_grad()
def greedy_episodes(policy, worlds, max_steps: int, rewards, view_radius: int, agent_blocking: bool,
                    device="cpu", chunk: int = 100, explore: bool = False) -> list[dict]:  # fmt: skip
    """One greedy episode of ``policy`` (a TensorDict module writing ``("agents", "action")``) on every
    map of ``worlds`` (one shape); maps are batched ``chunk`` at a time. ``explore``: run the policy's
    exploration (an epsilon-greedy policy) instead of its deterministic mode."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from swarmq_torch.envs.formation import FormationEnv

    rows = []
    for lo in range(0, len(worlds), chunk):
        part = worlds[lo : lo + chunk]
        env = FormationEnv(part, batch_size=len(part), rewards=rewards, max_steps=max_steps,
                           agent_blocking=agent_blocking, device=device, obs="local",
                           view_radius=view_radius)  # fmt: skip
        td = env.reset()
        mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        with set_exploration_type(mode):
            while not bool(env.over.all()):
                td = env.step(policy(td))["next"]
        rows += _rows(env, part)
    return rows


def _rows(env, worlds) -> list[dict]:
    """The metrics of the episodes that just ended, from the run state's own counters: the steps of
    the episode (the last arrival on success, the limit on a failure) and the agents' moves."""
    st = env.st
    ok, fin = st.taken.all(1).cpu(), st.finished.cpu()
    team, moves = st.step.cpu(), st.ep_agent_steps.cpu()
    return [map_row(w, float(ok[b]), float(fin[b].float().mean()), float(team[b]), float(moves[b]))
            for b, w in enumerate(worlds)]  # fmt: skip


# --------------------------------------------------------------------------- run folders
def resolve_maps(spec: str, cfg, n: int | None) -> list:
    """The maps of ``--maps``: ``heldout``, ``train``, ``paper`` or a PATH, the first ``n``."""
    from swarmq_torch.sim import maps

    if spec == "heldout":
        return maps.heldout_maps(cfg.maps, 100 if n is None else n)
    if spec == "train":
        return maps.train_maps(
            cfg.maps, cfg.maps.n_train if n is None else min(n, cfg.maps.n_train)
        )
    if spec == "paper":
        return [maps.paper_map()]
    found = maps.load_maps(spec)
    return found if n is None else found[:n]


def evaluate_run(run: str | Path, maps: str | None = None, n_maps: int | None = None,
                 episodes: int = 1, agent_blocking: bool | None = None,
                 epsilon: float = 0.0, seed: int = 0) -> dict:  # fmt: skip
    """Evaluate the run folder ``run`` (see the module docstring); returns the JSON-ready report."""
    if isinstance(n_maps, bool) or (
        n_maps is not None and (not isinstance(n_maps, int) or n_maps < 1)
    ):
        raise _err("n_maps", f"must be an integer >= 1, got {n_maps!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise _err("episodes", f"must be an integer >= 1, got {episodes!r}")
    if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0 <= epsilon <= 1:
        raise _err("epsilon", f"must be a number in [0, 1], got {epsilon!r}")
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise _err("run", f"{run} holds no config.json (not a run folder)")
    try:
        method = json.loads(cfg_path.read_text()).get("method")
    except (OSError, ValueError, AttributeError) as e:
        raise _err("run", f"{cfg_path} is not a readable config ({e})") from None
    from swarmq_torch.learn.deep.dqn import is_deep

    if is_deep(method):
        return _evaluate_deep(
            run, maps or "heldout", n_maps, episodes, agent_blocking, epsilon, seed
        )
    if epsilon:
        raise _err("epsilon", "a tabular run is evaluated greedily (its ties are split at random)")
    if agent_blocking is not None:
        raise _err("agent_blocking", "a tabular run is evaluated under the rules it was trained on")
    return _evaluate_tabular(run, maps or "train", n_maps, episodes)


def _evaluate_deep(run: Path, spec: str, n_maps, episodes: int, blocking, epsilon: float,
                   seed: int) -> dict:  # fmt: skip
    from swarmq_torch.learn.deep.dqn import load_policy
    from swarmq_torch.sim.maps import group_by_shape

    cfg, policy = load_policy(run)
    blocking = cfg.agent_blocking if blocking is None else blocking
    worlds = resolve_maps(spec, cfg, n_maps)
    rows: list[dict] = [{}] * len(worlds)
    for (_w, _h, K), idx in group_by_shape(worlds).items():
        if K != policy.n_agents and cfg.method != "dqn-shared":
            raise _err("maps", f"maps of {K} agents; this {cfg.method} run has one network per agent "
                               f"for {policy.n_agents} agents (dqn-shared runs take any K)")  # fmt: skip
        part = [worlds[i] for i in idx]
        pol = policy.for_agents(K, epsilon)
        torch.manual_seed(seed)  # the exploration's draws (epsilon > 0)
        reps = [greedy_episodes(pol, part, cfg.eval_max_steps, cfg.reward_scheme(), cfg.view_radius,
                                blocking, cfg.device, explore=epsilon > 0) for _ in range(episodes)]  # fmt: skip
        for j, i in enumerate(idx):
            rows[i] = {k: sum(r[j][k] for r in reps) / episodes for k in METRICS}
    rep = _report(run, cfg.method, spec, episodes, worlds, rows)
    rep["agent_blocking"] = blocking
    rep["epsilon"] = epsilon
    return rep


def _evaluate_tabular(run: Path, spec: str, n_maps, episodes: int) -> dict:
    from swarmq_torch.learn.tabular.train import evaluate, load_run

    if spec != "train":
        raise _err("maps", f"a tabular run holds one table per map it was trained on; it is evaluated "
                           f"on its own maps (--maps train), got {spec!r}")  # fmt: skip
    res = load_run(run)
    ev = evaluate(res, episodes=episodes)
    cfg = res.config
    W = cfg.worlds_per_trial
    worlds = res.worlds
    rows = []
    for b in range(cfg.batch):
        w = worlds[cfg.map_indices()[b]] if len(worlds) > 1 else worlds[0]
        ok = ev["success"][b].double()
        team = ev["team_steps"][b].double()  # the last arrival on success, the limit otherwise
        rows.append(map_row(w, float(ok.mean()), float(ev["on_targets"][b].double().mean()) / w.n_agents,
                            float(team.mean()), float(ev["agent_steps"][b].double().mean())))  # fmt: skip
    if n_maps is not None:
        rows = rows[: n_maps * W]
    return _report(run, cfg.method, spec, episodes, [None] * len(rows), rows)


def _report(run, method: str, spec: str, episodes: int, worlds, rows) -> dict:
    per_map = []
    for i, (w, r) in enumerate(zip(worlds, rows)):
        per_map.append({"map": i, "seed": None if w is None else int(w.seed), **r})
    return {"run": str(run), "method": method, "maps": spec, "episodes": episodes,
            **summarise(rows), "per_map": per_map}  # fmt: skip
