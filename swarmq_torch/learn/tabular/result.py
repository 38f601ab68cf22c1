"""``TrainResult``: what a tabular run returns, its summary, and the tables and curve it writes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.state import RunState
from swarmq_torch.sim.metrics import (
    SCALARS,
    episode_scalars,
    mean_std,
    optimality_gap,
    per_trial,
    read_episodes,
)
from swarmq_torch.sim.world import World


@dataclass
class TrainResult:
    """Metrics are ``[trials * W, episodes]`` tensors (W = SAE worlds per trial, else 1)."""

    config: TrainConfig
    metrics: dict
    q1: torch.Tensor
    qroi: torch.Tensor | None
    roi_steps: torch.Tensor | None
    lower_bound: list
    timings: dict
    agent_steps: int
    evaluation: dict = field(default_factory=dict)
    worlds: list = field(default_factory=list)
    run_id: str | None = None

    def read(self) -> dict:
        """Team steps, gap and success ``[B, T]`` under the config's reading of Table II/III
        (``metrics.read_episodes``; excluded episodes are NaN)."""
        cfg = self.config
        return read_episodes(
            self.metrics, int(self.q1.shape[1]), cfg.task.max_steps, cfg.metric_unfinished,
            cfg.metric_failed, cfg.metric_success,
        )  # fmt: skip

    def summary(self) -> dict:
        cfg = self.config
        n, ws = cfg.trials, cfg.window_start()
        m = self.metrics
        r = self.read()
        out = {
            "method": cfg.method,
            "agents": int(self.q1.shape[1]),
            "trials": n,
            "episodes": cfg.episodes,
            "window_start": ws,
            "floor_reached_episode": cfg.floor_reached_episode(),
            "wall_seconds": self.timings.get("total_seconds"),
            "agent_steps": self.agent_steps,
            "agent_steps_per_second": self.agent_steps
            / max(self.timings.get("train_seconds", 0.0), 1e-9),
            "metric_reading": {
                "unfinished": cfg.metric_unfinished,
                "failed": cfg.metric_failed,
                "success": cfg.metric_success,
            },
            "team_steps_after": mean_std(per_trial(r["team_steps"], n, ws)),
            "gap_after": mean_std(per_trial(r["gap"], n, ws)),
            "first_step_after": mean_std(per_trial(m["first_step"], n, ws)),
            "success_after": mean_std(per_trial(r["success"], n, ws)),
            "collisions_after": mean_std(per_trial(m["collisions"], n, ws)),
            "lower_bound": mean_std(torch.tensor(self.lower_bound, dtype=torch.float64)),
            "timings": self.timings,
        }
        if self.evaluation:
            ev = self.evaluation
            out["greedy_team_steps"] = mean_std(per_trial(ev["team_steps"], n, 0))
            out["greedy_success"] = mean_std(per_trial(ev["success"], n, 0))
            lb = torch.tensor(self.lower_bound, dtype=torch.float64)
            gts = per_trial(ev["team_steps"], n, 0)
            out["optimality_gap"] = mean_std(optimality_gap(gts, lb))
        return out

    def summary_lines(self) -> list[str]:
        """The summary as ``swarmq train`` prints it."""
        s = self.summary()

        def ms(d):
            if d is None or d.get("mean") is None:
                return "n/a"
            return (
                f"{d['mean']:.1f} ± {d['std']:.1f}"
                if d.get("std") is not None
                else f"{d['mean']:.1f}"
            )

        def ms3(d):
            return "n/a" if d is None or d.get("mean") is None else f"{d['mean']:.3f}"

        return [
            f"method {s['method']}  agents {s['agents']}  trials {s['trials']}  episodes {s['episodes']}",
            f"  team steps after episode {s['window_start']}: {ms(s['team_steps_after'])}   "
            f"first-to-last gap: {ms(s['gap_after'])}",
            f"  success after: {ms3(s['success_after'])}   greedy team steps: "
            f"{ms(s.get('greedy_team_steps'))}   lower bound: {ms(s['lower_bound'])}",
            f"  wall {s['wall_seconds']:.1f} s   agent-steps {s['agent_steps']:,}   "
            f"({s['agent_steps_per_second'] / 1e6:.1f} M/s, backend {s['timings'].get('backend')})",
        ]

    # ------------------------------------------------------------------ what a run folder gets
    def tables(self) -> dict[str, tuple[list, list]]:
        """``{file name: (header, rows)}``: ``episodes.csv`` (one row per world and episode) and, for
        the decomposed methods, ``roi_steps.csv`` (the ROI pre-training's episodes)."""
        m = self.metrics
        B, T = m["team_steps"].shape
        W = self.config.worlds_per_trial
        cols = [m[k].tolist() for k in SCALARS]
        mr = m["return"].double().mean(-1).tolist()
        rows = [[b // W, b % W, e, *(int(c[b][e]) for c in cols), f"{mr[b][e]:.4f}"]
                for b in range(B) for e in range(T)]  # fmt: skip
        out = {"episodes.csv": (["trial", "world", "episode", *SCALARS, "mean_return"], rows)}
        if self.roi_steps is not None:
            arr = self.roi_steps.numpy()
            roi = [[i, j, e, int(arr[i, j, e])] for i, j, e in np.ndindex(*arr.shape)]
            out["roi_steps.csv"] = (["trial", "target", "episode", "steps"], roi)
        return out

    def curve(self) -> dict:
        """The learning curve: team steps per episode, mean over each trial's worlds."""
        cfg = self.config
        ts = self.metrics["team_steps"]
        curves = ts.reshape(cfg.trials, -1, ts.shape[1]).double().mean(1)
        return {
            "curves": {cfg.method: curves},
            "title": f"{cfg.method}, K={self.q1.shape[1]}, {cfg.trials} trials (mean, min-max band)",
            "window_start": cfg.window_start(),
        }


def metrics_from_state(st: RunState) -> dict:
    """The finished episodes' metrics ``[B, done]`` of a run state."""
    T = st.out_team.shape[1]
    done = int(st.ep.min())
    d = episode_scalars(st, 0, max(done, 0) if done < T else T)
    return {k: d[k] for k in (*SCALARS, "return")}


def lower_bounds(cfg: TrainConfig, worlds: list[World]) -> list[int]:
    """The lower bound of each trial's map."""
    lbs = [w.lower_bound() for w in worlds]
    return [lbs[i if cfg.map_per_trial else 0] for i in range(cfg.trials)]
