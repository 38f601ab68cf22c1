"""Metrics: one definition each, used by training, evaluation, the CLI and the experiments.

Per world and episode (``[B, T]``):

===================  ===================================================================================
team_steps           the last agent's finishing step, the paper's mission completion time; an agent that
                     never takes a target counts as the step limit
first_step           the first agent's finishing step (same convention)
gap                  team_steps - first_step (Table III)
last_arrival         the last finishing step among the agents that took a target (0: none did); -1 in
                     runs saved before this metric existed
success              every target taken
on_targets           agents on a target at the end
collisions           collisions summed over agents
agent_steps          moves made by agents still active, summed over agents
return               ``[B, T, K]`` return of each agent (step rewards plus the team bonus, if any)
epsilon              the exploration rate of the episode
===================  ===================================================================================

A run summary averages each trial's episodes from ``window_start`` on (the paper's "after episode
3000"), over the SAE worlds of the trial first, then gives the mean and the sample std over trials.
"""

from __future__ import annotations

import math

import torch

#: The per-episode scalars, in the order of ``episodes.csv``.
SCALARS = (
    "team_steps",
    "first_step",
    "gap",
    "success",
    "on_targets",
    "collisions",
    "agent_steps",
    "last_arrival",
)
METRICS = (*SCALARS, "epsilon")
#: Readings of Table II/III's averages (metrics only, learning is unchanged): docs/reproduction.md.
METRIC_UNFINISHED = ("limit", "ignored")
METRIC_FAILED = ("counted", "excluded")
METRIC_SUCCESS = ("all", "all_but_one")


def episode_scalars(st, lo: int, hi: int, eps: torch.Tensor | None = None) -> dict:
    """``{name: [B, hi - lo]}`` metrics of episodes ``lo .. hi-1`` (all finished), as plain tensors
    (copies): what the training loop reads, with no TensorDict import on its path."""
    B = st.out_team.shape[0]
    sl = slice(lo, hi)
    team = st.out_team[:, sl]
    first = st.out_first[:, sl]
    d = {
        "episode": torch.arange(lo, hi).expand(B, hi - lo),
        "team_steps": team,
        "first_step": first,
        "gap": team - first,
        "success": st.out_success[:, sl],
        "on_targets": st.out_on_targets[:, sl],
        "collisions": st.out_collisions[:, sl],
        "agent_steps": st.out_agent_steps[:, sl],
        "last_arrival": st.out_last[:, sl],
        "return": st.out_return[:, sl],
    }
    if eps is not None:
        d["epsilon"] = eps[sl].float().expand(B, hi - lo)
    return {k: v.clone() for k, v in d.items()}


def episode_metrics(st, lo: int, hi: int, eps: torch.Tensor | None = None):
    """TensorDict ``[B, hi - lo]`` of the metrics of episodes ``lo .. hi-1`` (all finished)."""
    from tensordict import TensorDict

    return TensorDict(episode_scalars(st, lo, hi, eps), batch_size=[st.out_team.shape[0], hi - lo])


def read_episodes(
    m: dict,
    n_agents: int,
    max_steps: int,
    unfinished: str = "limit",
    failed: str = "counted",
    success: str = "all",
) -> dict:
    """``{"team_steps", "gap", "success"}`` ``[B, T]`` float64 under a reading of Table II and III
    (``TrainConfig.metric_*``; learning is unchanged). Episodes a reading excludes are NaN.

    * ``unfinished``: ``limit`` counts an agent that took no target as ``max_steps``; ``ignored``
      takes the last arrival among the agents that did (``max_steps`` when none did).
    * ``success``: ``all`` targets taken, or ``all_but_one`` (at most one target free).
    * ``failed``: ``counted`` averages every episode, ``excluded`` the successful ones only."""
    from swarmq_torch.config import check_choice

    check_choice("metric_unfinished", unfinished, METRIC_UNFINISHED)
    check_choice("metric_failed", failed, METRIC_FAILED)
    check_choice("metric_success", success, METRIC_SUCCESS)
    team = m["team_steps"].double()
    first = m["first_step"].double()
    if unfinished == "ignored":
        last = m["last_arrival"]
        if bool((last < 0).any()):
            raise ValueError(
                "metric_unfinished: 'ignored' needs the last_arrival metric, which this run "
                "predates; train it again"
            )
        team = torch.where(m["on_targets"] > 0, last.double(), float(max_steps))
    ok = m["success"] if success == "all" else m["on_targets"] >= n_agents - 1
    gap = team - first
    if failed == "excluded":
        team = torch.where(ok, team, float("nan"))
        gap = torch.where(ok, gap, float("nan"))
    return {"team_steps": team, "gap": gap, "success": ok.double()}


def optimality_gap(team_steps, lower_bound) -> torch.Tensor:
    """``(team steps - bound) / bound`` (the bound floored at 1), as float64, floored at 0: how far
    above the lower bound a policy's team steps are.

    A successful episode never beats the bound, so its gap is exact. A failed one counts the step
    limit as its team steps (the episode was cut there): its true team steps are unknown, at least
    the limit and at least the bound, so its gap is the lower bound ``(max(limit, bound) - bound) /
    bound`` of the true gap; when the limit binds below the bound (no policy could finish in time)
    that is 0, never below."""
    lb = torch.as_tensor(lower_bound, dtype=torch.float64)
    gap = (torch.as_tensor(team_steps, dtype=torch.float64) - lb) / lb.clamp(min=1)
    return gap.clamp(min=0.0)


def mean_std(x) -> dict:
    """``{"mean", "std", "n"}`` with the sample (n-1) std; std is None for a single value."""
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    x = x[~x.isnan()]  # a trial with no episode left under a reading
    n = int(x.numel())
    if n == 0:
        return {"mean": None, "std": None, "n": 0}
    mean = float(x.mean())
    std = float(x.std(unbiased=True)) if n > 1 else None
    return {"mean": mean, "std": std, "n": n}


def per_trial(x: torch.Tensor, trials: int, start: int, end: int | None = None) -> torch.Tensor:
    """``[B, T]`` -> ``[trials]``: the mean over episodes ``start:end`` and over each trial's worlds."""
    x = x[:, start:end].double()
    x = x.reshape(trials, -1)
    # NaN marks episodes a reading excludes (read_episodes); plain data keeps the plain mean.
    return x.nanmean(1) if bool(x.isnan().any()) else x.mean(1)


def welch_t(a, b) -> dict:
    """Welch's unequal-variance t-test (two-sided), as the paper reports its p-values."""
    from scipy import stats

    a = torch.as_tensor(a, dtype=torch.float64).numpy()
    b = torch.as_tensor(b, dtype=torch.float64).numpy()
    if len(a) < 2 or len(b) < 2:
        return {"t": None, "p": None, "df": None}
    res = stats.ttest_ind(a, b, equal_var=False)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    df = (
        (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
        if (va + vb) > 0
        else float("nan")
    )
    t, p = float(res.statistic), float(res.pvalue)
    return {
        "t": None if math.isnan(t) else t,
        "p": None if math.isnan(p) else p,
        "df": None if math.isnan(df) else float(df),
    }


def area_under_curve(curve) -> float:
    """Area under a learning curve (team steps per episode), by the trapezoidal rule."""
    c = torch.as_tensor(curve, dtype=torch.float64)
    return float(torch.trapz(c)) if c.numel() > 1 else float(c.sum())


# --------------------------------------------------------------------------- evaluation on maps
#: The metrics of a greedy evaluation on a set of maps: per map (averaged over its episodes), then
#: ``{"mean", "std", "n"}`` over maps.
#:
#: ``success_rate``        1 when every target is taken, else 0
#: ``agent_success_rate``  the fraction of agents on a target at the end
#: ``team_steps``          the last arrival (Eq. 1) on success, the step limit on a failure
#: ``sum_of_costs``        the agents' moves summed: each agent moves until it takes a target (the step
#:                         limit for an agent that never does)
#: ``lower_bound``         ``World.lower_bound`` (bottleneck assignment on BFS distances)
#: ``optimality_gap``      ``team_steps / lower_bound - 1`` (docs/dqn.md: what it means at the limit)
EVAL_METRICS = ("success_rate", "agent_success_rate", "team_steps", "sum_of_costs", "lower_bound",
                "optimality_gap")  # fmt: skip


def map_row(world, success: float, agent_success: float, team_steps: float, soc: float) -> dict:
    """The evaluation metrics of one map."""
    lb = world.lower_bound()
    return {
        "success_rate": success,
        "agent_success_rate": agent_success,
        "team_steps": team_steps,
        "sum_of_costs": soc,
        "lower_bound": float(lb),
        "optimality_gap": float(optimality_gap(team_steps, lb)),
    }


def summarise(rows: list[dict], metrics=EVAL_METRICS) -> dict:
    """``{metric: {"mean", "std", "n"}}`` over the rows of maps."""
    return {k: mean_std(torch.tensor([r[k] for r in rows], dtype=torch.float64)) for k in metrics}
