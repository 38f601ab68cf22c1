"""The tabular family in the run lifecycle: ROI pre-training, the batched episodes, greedy evaluation.

:class:`TabularTrainer` is what :func:`swarmq_torch.runs.lifecycle.train` drives for ``sql``,
``sql-sae``, ``sql-d``, ``sql-sie`` and ``sql-d-sae``; the lifecycle owns the run folder, the signals,
the checkpoints, the logs and the progress. The trainer's checkpoint payload is the run state (every
tensor is validated against the config before it reaches a kernel), the ROI pre-training's episode
lengths, the timings and the worlds with their content hash.
"""

from __future__ import annotations

import json
import time

import torch

from swarmq_torch.config import err as _err
from swarmq_torch.learn.tabular import backends
from swarmq_torch.learn.tabular.build import (
    build_run,
    check_memory,
    fresh_state,
    make_context,
    no_roi_tables,
    resolve_threads,
    tables_for,
    trial_worlds,
)
from swarmq_torch.learn.tabular.checks import resize_episodes, validate_roi_steps, validate_state
from swarmq_torch.learn.tabular.collector import EpisodeCollector
from swarmq_torch.learn.tabular.config import TrainConfig
from swarmq_torch.learn.tabular.result import TrainResult, lower_bounds, metrics_from_state
from swarmq_torch.learn.tabular.roi import pretrain_roi
from swarmq_torch.learn.tabular.warmup import BackendSwitch
from swarmq_torch.rng import mix32
from swarmq_torch.sim.metrics import SCALARS, episode_scalars, map_row
from swarmq_torch.sim.world import World, worlds_hash, worlds_json

#: Keys the greedy evaluation's random stream apart from training's (same run seed).
EVAL_SEED_SALT = 0xE7A1
#: Steps per backend call in the greedy evaluation: no effect on results.
EVAL_CHUNK = {"numba": 1024, "torch": 64}
#: Episodes per world between two looks at a run (progress, logging, checkpoints): no effect on results.
PROGRESS_EVERY = 100


class TabularTrainer:
    """One tabular run under the lifecycle: ``start`` (or ``load_state_dict``), ``iterate``,
    ``finish``."""

    unit = "episodes"
    log_seconds = 1.0

    def __init__(self, cfg: TrainConfig):
        t0 = time.perf_counter()
        if cfg.device != "cpu" and not torch.cuda.is_available():
            raise _err("device", f"{cfg.device!r} requested but CUDA is not available")
        self.cfg = cfg
        self.backend = backends.resolve(cfg.backend, cfg.device)
        self.threads = resolve_threads(cfg.threads, self.backend)
        self.worlds = trial_worlds(cfg)
        check_memory(cfg, self.worlds)
        #: Seconds per part outside the learning itself (docs/benchmarks.md); the lifecycle adds its own.
        self.parts: dict = {"worlds": time.perf_counter() - t0}
        t1 = time.perf_counter()
        torch.set_num_threads(1 if self.backend == "numba" else self.threads)
        self.tables = tables_for(cfg, self.worlds, cfg.device)
        self.ctx = make_context(cfg, self.tables)
        self.parts["tables"] = time.perf_counter() - t1
        self.timings: dict = {"roi_seconds": 0.0}
        self.st = None
        self.roi_steps = None
        # On a cold numba cache, start on the torch reference and move to the kernel once compiled.
        self.switch = BackendSwitch(self.backend, auto=cfg.backend == "auto")
        self.steps_before = 0
        self.first_chunk: float | None = None
        self.last_team = float("nan")
        self.t_start = t1

    # ------------------------------------------------------------------ the lifecycle's calls
    @staticmethod
    def saved_done(payload: dict, where: str) -> int:
        """Episodes a checkpoint's run has done (its most advanced world, before validation)."""
        ep = payload.get("state", {}).get("ep") if isinstance(payload.get("state"), dict) else None
        if not isinstance(ep, torch.Tensor) or ep.numel() == 0:
            raise ValueError(f"{where}: its run state has no episode counters")
        return int(ep.max())

    @property
    def total(self) -> int:
        return self.cfg.episodes

    def done(self) -> int:
        return int(self.st.ep.min())

    def start(self, should_stop) -> None:
        """ROI pre-training (the decomposed methods), then the state before the first episode."""
        cfg, device = self.cfg, self.cfg.device
        if cfg.spec.decompose:
            roi = pretrain_roi(cfg, self.worlds, device, self.switch, should_stop)
            qroi = roi.qroi.repeat_interleave(cfg.worlds_per_trial, dim=0)
            self.roi_steps = roi.steps
            self.timings["roi_seconds"] = roi.seconds
        else:
            qroi = no_roi_tables(cfg.batch, device)
        self.st = fresh_state(cfg, self.ctx, qroi, device)

    def iterate(self):
        """Batches of episodes; yields after each, where the state may be checkpointed."""
        cfg = self.cfg
        numba = self.backend == "numba"
        col = EpisodeCollector(
            self.ctx, self.st, self.backend,
            episodes_per_batch=min(PROGRESS_EVERY, cfg.checkpoint_every, cfg.episodes),
            chunk_steps=cfg.chunk_steps if numba else 1, threads=self.threads,
            eps=cfg.epsilon(), switch=self.switch if numba else None,
        )  # fmt: skip
        self.collector = col
        self.steps_before = col.agent_steps()
        t = time.perf_counter()
        for lo, hi in col.batches():
            now = time.perf_counter()
            self.timings["train_seconds"] = self.timings.get("train_seconds", 0.0) + now - t
            if self.first_chunk is None:
                self.first_chunk = now - t
            if hi > lo:
                self.last_team = float(self.st.out_team[:, lo:hi].float().mean())
            yield
            t = time.perf_counter()

    def status(self) -> str:
        return f"team steps {self.last_team:.0f}"

    def state_dict(self) -> dict:
        return {
            # Saved at once, so CPU tensors need no copy.
            "state": {k: v.detach().cpu() for k, v in self.st.state_dict().items()},
            "roi_steps": None if self.roi_steps is None else self.roi_steps.detach().cpu(),
            "timings": json.dumps(self.timings),
            "worlds": worlds_json(self.worlds),
            "world_hash": worlds_hash(self.worlds),
        }

    def load_state_dict(self, d: dict, saved: TrainConfig, where: str) -> None:
        """Restore a checkpoint's payload, checked against the config it was saved under (and the
        maps this config builds now); the run then continues under ``self.cfg``."""
        worlds, st = validated_payload(d, saved, where)
        if worlds_hash(self.worlds) != worlds_hash(worlds):
            raise _err(
                "task.world",
                "the maps this config builds differ from the ones the run was trained on "
                "(was the obstacle_map file edited?)",
            )
        if self.cfg.episodes != saved.episodes:
            st = resize_episodes(st, self.cfg.episodes)
        self.st = st.to(self.cfg.device)
        self.roi_steps = d["roi_steps"]
        self.timings = dict(json.loads(d["timings"]))

    def log_rows(self, lo: int, hi: int):
        """``(tag, value, step)`` of episodes ``lo .. hi-1`` of every trial (its SAE worlds
        averaged): team steps, success, first-to-last gap and epsilon."""
        cfg = self.cfg
        d = episode_scalars(self.st, lo, hi, cfg.epsilon())
        W = cfg.worlds_per_trial
        for k in ("team_steps", "success", "gap", "epsilon"):
            per = d[k].double().reshape(cfg.trials, W, -1).mean(1)
            for i in range(cfg.trials):
                for e, x in zip(range(lo, hi), per[i].tolist()):
                    yield f"trial_{i}/{k}", x, e

    def finish(self, evaluate_now: bool = True) -> TrainResult:
        """The result; with ``evaluate_now``, the greedy evaluation (a stopped run has none)."""
        cfg, st, timings = self.cfg, self.st, self.timings
        t0 = time.perf_counter()
        bounds = lower_bounds(cfg, self.worlds)
        self.parts["bound"] = time.perf_counter() - t0
        col = getattr(self, "collector", None)
        steps = col.agent_steps() if col is not None else _agent_steps(st)
        res = TrainResult(
            config=cfg, metrics=metrics_from_state(st), q1=st.q1.cpu(),
            qroi=st.qroi.cpu() if cfg.spec.decompose else None, roi_steps=self.roi_steps,
            lower_bound=bounds, timings=timings, agent_steps=steps, worlds=self.worlds,
        )  # fmt: skip
        if evaluate_now:
            t_eval = time.perf_counter()
            res.evaluation = evaluate(res, worlds=self.worlds, backend=self.switch.poll())
            timings["eval_seconds"] = time.perf_counter() - t_eval
        timings.setdefault("train_seconds", 0.0)
        timings["first_chunk_seconds"] = self.first_chunk
        timings["agent_steps_this_call"] = steps - self.steps_before
        timings["total_seconds"] = (
            timings.get("roi_seconds", 0.0)
            + timings["train_seconds"]
            + timings.get("eval_seconds", 0.0)
        )
        timings["wall_seconds_this_call"] = time.perf_counter() - self.t_start
        timings["backend"] = self.backend
        timings["threads"] = self.threads
        if self.switch.started_on != self.switch.target:
            # Started on torch while the kernel compiled in the background (a cold numba cache).
            timings["background_compile"] = {
                "switched_at_episode": self.switch.switched_at_episode,
                "finished_on": self.switch.current,
            }
        timings["parts"] = self.parts
        timings["first_step_epoch"] = backends.first_advance_epoch
        return res


def _agent_steps(st) -> int:
    return int(st.out_agent_steps.sum()) + int(st.ep_agent_steps.sum())


def validated_payload(d: dict, cfg: TrainConfig, where: str) -> tuple[list[World], object]:
    """``(worlds, run state)`` of a checkpoint's payload, every part checked against ``cfg`` (its
    worlds against their hash, every tensor's shape, dtype and range): raises ``ValueError``."""
    kinds = {"state": dict, "timings": str, "worlds": str, "world_hash": str}
    for key, kind in kinds.items():
        if not isinstance(d.get(key), kind):
            raise ValueError(f"{where}: entry {key!r} is missing or not a {kind.__name__}")
    if not all(isinstance(v, torch.Tensor) for v in d["state"].values()):
        raise ValueError(f"{where}: the run state holds something that is not a tensor")
    rs = d.get("roi_steps")
    if rs is not None and not isinstance(rs, torch.Tensor):
        raise ValueError(f"{where}: entry 'roi_steps' is not a tensor")
    try:
        worlds = [World.from_dict(w) for w in json.loads(d["worlds"])]
        timings = json.loads(d["timings"])
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{where}: invalid content ({e})") from None
    if not isinstance(timings, dict):
        raise ValueError(f"{where}: its timings are not a table")
    if not worlds or worlds_hash(worlds) != d["world_hash"]:
        raise ValueError(f"{where}: its worlds do not match their content hash")
    state = dict(d["state"])
    if "out_last" not in state and isinstance(state.get("out_team"), torch.Tensor):
        # Saved before the last_arrival metric: unknown (-1) for the episodes already done.
        state["out_last"] = torch.full_like(state["out_team"], -1)
    st = validate_state(state, cfg, worlds, where)
    validate_roi_steps(rs, cfg, worlds[0].n_agents, where)
    return worlds, st


def result_from_payload(cfg: TrainConfig, d: dict, run_id: str | None, where: str) -> TrainResult:
    """A :class:`TrainResult` from a validated checkpoint payload (the worlds come from the
    checkpoint, so the map files are not read again)."""
    worlds, st = validated_payload(d, cfg, where)
    return TrainResult(
        config=cfg, metrics=metrics_from_state(st), q1=st.q1,
        qroi=st.qroi if cfg.spec.decompose else None, roi_steps=d.get("roi_steps"),
        lower_bound=lower_bounds(cfg, worlds), timings=json.loads(d["timings"]),
        agent_steps=_agent_steps(st), worlds=worlds, run_id=run_id,
    )  # fmt: skip


# --------------------------------------------------------------------------- greedy evaluation
def greedy_run(result: TrainResult, episodes: int, seed: int, worlds=None):
    """A CPU run that replays the trained tables greedily (epsilon 0, no learning, no sharing) for
    ``episodes`` episodes (a :class:`~swarmq_torch.learn.tabular.build.TabularRun`)."""
    cfg = result.config
    return build_run(
        cfg, device="cpu", worlds=worlds or result.worlds or None, q1=result.q1,
        qroi=result.qroi, learn=False, episodes=episodes, seed=seed,
        eps=torch.zeros(episodes, dtype=torch.float64),
    )  # fmt: skip


def evaluate(
    result: TrainResult,
    episodes: int | None = None,
    seed: int | None = None,
    worlds=None,
    backend: str | None = None,
) -> dict:
    """Greedy evaluation (epsilon 0, no learning, no sharing) of the trained tables; returns the metric
    tensors ``[B, episodes]``. Ties are still split at random (from an evaluation seed)."""
    cfg = result.config
    episodes = cfg.eval_episodes if episodes is None else episodes
    seed = int(mix32((cfg.seed ^ EVAL_SEED_SALT) & 0xFFFFFFFF)) if seed is None else seed
    run = greedy_run(result, episodes, seed, worlds)
    backend = backend or backends.resolve(cfg.backend, "cpu")
    while int(run.st.ep.min()) < episodes:
        backends.advance(run.ctx, run.st, backend, EVAL_CHUNK[backend], cfg.threads)
    d = episode_scalars(run.st, 0, episodes)
    return {k: d[k] for k in SCALARS}


def evaluate_payload(cfg: TrainConfig, d: dict, request) -> tuple[list, list[dict], dict]:
    """``swarmq evaluate`` of a tabular run folder: its tables on their own maps (one row per world;
    a table holds one map, so no other map set is allowed)."""
    if request.maps not in (None, "train"):
        raise _err("maps", f"a tabular run holds one table per map it was trained on; it is "
                           f"evaluated on its own maps (--maps train), got {request.maps!r}")  # fmt: skip
    if request.epsilon:
        raise _err("epsilon", "a tabular run is evaluated greedily (its ties are split at random)")
    if request.agent_blocking is not None:
        raise _err("agent_blocking", "a tabular run is evaluated under the rules it was trained on")
    if request.action_mask:
        raise _err("action_mask", "a tabular run's greedy moves are its table's (deep runs only)")
    if request.agent_networks != "own":
        raise _err("agent_networks", "a tabular run has one table per agent of its own maps "
                                     "(deep runs only)")  # fmt: skip
    if request.loop_escape:
        raise _err("loop_escape", "a tabular run has no path prior to grow (deep runs only)")
    if request.give_way:
        raise _err("give_way", "a tabular run's greedy moves are its table's (deep runs only)")
    res = result_from_payload(cfg, d, None, request.where)
    ev = evaluate(res, episodes=request.episodes)
    worlds, idx = res.worlds, cfg.map_indices()
    rows = []
    for b in range(cfg.batch):
        w = worlds[idx[b]]
        ok, team = ev["success"][b].double(), ev["team_steps"][b].double()
        on = float(ev["on_targets"][b].double().mean()) / w.n_agents
        rows.append(map_row(w, float(ok.mean()), on, float(team.mean()),
                            float(ev["agent_steps"][b].double().mean())))  # fmt: skip
    if request.n_maps is not None:
        rows = rows[: request.n_maps * cfg.worlds_per_trial]
    return [None] * len(rows), rows, {}


def greedy_trajectory(ck, trial: int, seed: int):
    """``(world, cells [T + 1, K], title)`` of trial ``trial``'s greedy episode (for ``swarmq
    render``)."""
    from swarmq_torch.learn.tabular.torch_ref import step_once

    cfg = ck.config
    if isinstance(trial, bool) or not isinstance(trial, int) or not 0 <= trial < cfg.trials:
        raise _err("trial", f"must be in [0, {cfg.trials}), got {trial!r}")
    res = result_from_payload(cfg, ck.payload, ck.run_id, ck.where)
    run = greedy_run(res, episodes=1, seed=seed)
    st, b = run.st, trial * cfg.worlds_per_trial
    traj = [st.pos[b].clone()]
    rec: list = []
    while int(st.ep[b]) < 1:
        step_once(run.ctx, st, record=rec)
        traj.append(rec[-1].next_cell[b].clone())  # the step's end, before any reset
    tr = torch.stack(traj).numpy()
    title = f"{cfg.method} greedy episode, trial {trial}: {len(tr) - 1} steps"
    return run.worlds[int(st.map_idx[b])], tr, title
