"""The benchmark's plain baseline: what a researcher would write first, doing the library's work.

NumPy Q-tables and Python loops over worlds, steps and agents, following the library's rules exactly
(tests/test_rules.py checks it bit for bit against the torch reference): the counter-based draws of
:mod:`swarmq_torch.rng`, synchronous decisions, index-order target taking, the method's rewards and
team bonus, Eq. 5 inside the ROI, Eq. 6 after every ``share_period``-th episode, float32 arithmetic in
the reference's order. It takes the constants of a run (a backend :class:`Context`) and its tables,
so the benchmark's ratio compares the same work. Covered: SQL, SQL-D and SQL-SIE with the default
options (no SAE, blocking, coordinated choice, ROI exploration or learning, step schedule); anything
else is refused. Not used by training; ``swarmq bench`` times it.
"""

from __future__ import annotations

import time

import numpy as np

from swarmq_torch.rng import draws, episode_key, world_key

_UNSUPPORTED = ("share_across", "roi_explore", "roi_learn", "reselect_every", "roi_reserve",
                "eps_per_step", "tie_first")  # fmt: skip


class PlainRun:
    """``n_worlds`` worlds of one map, stepped one agent at a time."""

    def __init__(self, ctx, n_worlds: int, q1=None, qroi=None):
        bad = [f for f in _UNSUPPORTED if getattr(ctx, f)]
        if bad or ctx.tables.agent_blocking or ctx.entry_cells is not None:
            raise ValueError(f"plain baseline: options {bad or ['agent_blocking']} are not covered")
        tb = ctx.tables
        self.ctx = ctx
        self.nxt, self.col = tb.next_state[0].numpy(), tb.collide[0].numpy()
        self.tgt, self.in_roi = tb.target_of[0].numpy(), tb.in_roi[0].numpy()
        self.loc, self.starts = tb.roi_local[0].numpy(), tb.starts[0].numpy()
        self.K, S = self.starts.shape[0], self.nxt.shape[0]
        self.B = n_worlds
        self.Q = np.zeros((n_worlds, self.K, S, 4), np.float32) if q1 is None else np.array(q1)
        self.qroi = None if qroi is None else np.asarray(qroi, dtype=np.float32)
        self.thr = ctx.eps_thr.numpy()
        self.al, self.g = np.float32(ctx.alpha), np.float32(ctx.gamma)
        sc = ctx.scheme
        self.r_coll, self.r_target, self.r_roi = (
            np.float32(x) for x in (sc.collision, sc.target, sc.roi)
        )
        self.r_step = np.float32(sc.step)
        self.wkey = [world_key(ctx.seed, b) for b in range(n_worlds)]
        self.ep = [0] * n_worlds
        self.team = [[] for _ in range(n_worlds)]
        self.worlds = [self._fresh() for _ in range(n_worlds)]

    def _fresh(self) -> dict:
        K = self.K
        return {"pos": self.starts.copy(), "fin": np.zeros(K, bool), "taken": np.zeros(K, bool),
                "step": 0, "chosen": np.full(K, -1), "last": [None] * K,
                "finish": np.zeros(K, np.int64)}  # fmt: skip

    def _greedy(self, q: np.ndarray, v: int) -> int:
        ties = np.flatnonzero(q == q.max())
        return int(ties[(v * len(ties)) >> 24])

    def _choose(self, w: dict, k: int, s: int) -> int:
        """Eq. 5: the free target whose ROI table promises most here (ties to the lowest)."""
        c = w["chosen"][k]
        if c < 0 or w["taken"][c]:
            scores = [-np.inf if w["taken"][j] else self.qroi[j, self.loc[s]].max()
                      for j in range(self.K)]  # fmt: skip
            c = int(np.argmax(scores))
        return c

    def step(self) -> int:
        """One step of every running world; returns the agent moves made."""
        moves = 0
        ctx = self.ctx
        for b in range(self.B):
            if self.ep[b] >= ctx.episodes:
                continue
            moves += self._world_step(b)
        return moves

    def _world_step(self, b: int) -> int:
        ctx, w, Q, K = self.ctx, self.worlds[b], self.Q[b], self.K
        ekey = episode_key(self.wkey[b], self.ep[b])
        thr = self.thr[self.ep[b]]
        # Decisions first, all from the state at the start of the step.
        acts, roi = {}, {}
        for k in range(K):
            if w["fin"][k]:
                continue
            s = w["pos"][k]
            roi[k] = bool(ctx.decompose and self.in_roi[s])
            w["chosen"][k] = self._choose(w, k, s) if roi[k] else -1
        for k in range(K):
            if w["fin"][k]:
                continue
            s = w["pos"][k]
            u, v = draws(ekey, w["step"] * K + k)
            q = self.qroi[w["chosen"][k], self.loc[s]] if roi[k] else Q[k, s]
            acts[k] = (v * 4) >> 24 if (u < thr and not roi[k]) else self._greedy(q, v)
        # Then moves in index order, rewards and updates.
        for k, a in acts.items():
            s = w["pos"][k]
            s2 = self.nxt[s, a]
            took = False
            t = self.tgt[s2]
            if t >= 0 and not w["taken"][t]:
                w["taken"][t] = took = True
            entered = (not self.in_roi[s]) and self.in_roi[s2]
            r = np.float32(self.col[s, a]) * self.r_coll
            if self.r_target:
                r = r + np.float32(took) * self.r_target
            if self.r_roi:
                r = r + np.float32(entered) * self.r_roi
            if self.r_step:
                r = r + self.r_step
            if ctx.learn and not roi[k]:
                term = took or (ctx.decompose and entered)
                tgt = r if term else r + self.g * Q[k, s2].max()
                Q[k, s, a] = Q[k, s, a] + self.al * (tgt - Q[k, s, a])
                w["last"][k] = (s, a, term)
            if took:
                w["fin"][k] = True
                w["finish"][k] = w["step"] + 1
            w["pos"][k] = s2
        w["step"] += 1
        if w["taken"].all() or w["step"] >= ctx.max_steps:
            self._end_episode(b)
        return len(acts)

    def _end_episode(self, b: int) -> None:
        ctx, w, Q = self.ctx, self.worlds[b], self.Q[b]
        success = bool(w["taken"].all())
        sc = ctx.scheme
        if ctx.learn and sc.bonus != "none":
            for k in range(self.K):
                if w["last"][k] is None:
                    continue
                s, a, term = w["last"][k]
                rb = np.float32(sc.team_success if success else
                                (sc.team_fail_on_target if w["fin"][k] else sc.team_fail_off_target))  # fmt: skip
                if sc.bonus == "add":
                    Q[k, s, a] = Q[k, s, a] + self.al * rb
                else:
                    tgt = rb if term else rb + self.g * Q[k, w["pos"][k]].max()
                    Q[k, s, a] = Q[k, s, a] + self.al * (tgt - Q[k, s, a])
        self.team[b].append(int(np.where(w["fin"], w["finish"], ctx.max_steps).max()))
        if ctx.learn and ctx.share_within and (self.ep[b] + 1) % ctx.share_period == 0:
            nz = np.where(Q != 0, Q, -np.inf).max(axis=0)
            Q[:] = np.where(np.isinf(nz), np.float32(0.0), nz).astype(np.float32)[None]
        self.ep[b] += 1
        self.worlds[b] = self._fresh()


def measure(ctx, n_worlds: int, seconds: float = 2.0, qroi=None) -> dict:
    """Agent-steps per second of the plain loop in steady state: after one warm-up step (not timed:
    its first-call costs are not the loop's), over ``seconds`` (at least one step)."""
    run = PlainRun(ctx, n_worlds, qroi=qroi)
    t = time.perf_counter()
    run.step()
    warm = time.perf_counter() - t
    t0 = time.perf_counter()
    moves = run.step()
    while time.perf_counter() - t0 < seconds:
        moves += run.step()
    dt = time.perf_counter() - t0
    return {"agent_steps": moves, "seconds": dt, "agent_steps_per_s": moves / dt,
            "warmup_step_s": warm}  # fmt: skip
