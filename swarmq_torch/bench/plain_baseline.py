"""The benchmark's plain baseline: what a researcher would write first.

NumPy Q-tables, Python loops over worlds, steps and agents, NumPy's own random generator, the same
rules as the library (collisions, index-order target taking, SQL's reward and team bonus, SQL-SIE's
ROI entry reward, Eq. 5 choice inside the ROI, Eq. 6 sharing after every episode). It uses the
library only for the map and its transition tables (data, not the learning loop), so the comparison
is loop against loop. Not used by training; ``swarmq bench`` times it.
"""

from __future__ import annotations

import time

import numpy as np


class PlainRun:
    def __init__(
        self,
        tables,
        method: str,
        n_worlds: int,
        qroi=None,
        alpha=0.1,
        gamma=0.9,
        eps=1.0,
        max_steps=1000,
        seed=0,
    ):
        self.nxt = tables.next_state[0].numpy()
        self.col = tables.collide[0].numpy()
        self.tgt = tables.target_of[0].numpy()
        self.in_roi = tables.in_roi[0].numpy()
        self.loc = tables.roi_local[0].numpy()
        self.starts = tables.starts[0].numpy()
        self.K, self.S = self.starts.shape[0], self.nxt.shape[0]
        self.sie = method == "sql-sie"
        self.B = n_worlds
        self.Q = [np.zeros((self.K, self.S, 4), dtype=np.float32) for _ in range(n_worlds)]
        self.qroi = None if qroi is None else np.asarray(qroi, dtype=np.float32)
        self.alpha, self.gamma, self.eps, self.max_steps = alpha, gamma, eps, max_steps
        self.rng = np.random.default_rng(seed)
        self.worlds = [self._fresh() for _ in range(n_worlds)]

    def _fresh(self):
        K = self.K
        return {
            "pos": self.starts.copy(),
            "fin": np.zeros(K, bool),
            "taken": np.zeros(K, bool),
            "step": 0,
            "chosen": np.full(K, -1),
            "last": [None] * K,
        }

    def _act(self, q):
        if self.rng.random() < self.eps:
            return int(self.rng.integers(4))
        ties = np.flatnonzero(q == q.max())
        return int(ties[self.rng.integers(len(ties))])

    def step(self) -> int:
        """One step of every world; returns the agent moves made."""
        moves = 0
        for b in range(self.B):
            w, Q = self.worlds[b], self.Q[b]
            for k in range(self.K):
                if w["fin"][k]:
                    continue
                s = w["pos"][k]
                roi_mode = self.sie and self.in_roi[s]
                if roi_mode:
                    c = w["chosen"][k]
                    if c < 0 or w["taken"][c]:
                        scores = [
                            -np.inf if w["taken"][j] else self.qroi[j, self.loc[s]].max()
                            for j in range(self.K)
                        ]
                        c = int(np.argmax(scores))
                        w["chosen"][k] = c
                    a = int(np.argmax(self.qroi[c, self.loc[s]]))
                else:
                    w["chosen"][k] = -1
                    a = self._act(Q[k, s])
                s2 = self.nxt[s, a]
                r = -1.0 if self.col[s, a] else 0.0
                took = False
                t = self.tgt[s2]
                if t >= 0 and not w["taken"][t]:
                    w["taken"][t] = True
                    w["fin"][k] = True
                    took = True
                entered = (not self.in_roi[s]) and self.in_roi[s2]
                if self.sie:
                    r += 10.0 * entered
                    term = took or entered
                else:
                    r += 10.0 * took
                    term = took
                if not roi_mode:
                    target = r if term else r + self.gamma * Q[k, s2].max()
                    Q[k, s, a] += self.alpha * (target - Q[k, s, a])
                    w["last"][k] = (s, a, term)
                w["pos"][k] = s2
                moves += 1
            w["step"] += 1
            success = bool(w["taken"].all())
            if success or w["step"] >= self.max_steps:
                if not self.sie:
                    for k in range(self.K):
                        if w["last"][k] is None:
                            continue
                        s, a, term = w["last"][k]
                        rb = 10.0 if success else (-1.0 if w["fin"][k] else -2.0)
                        target = rb if term else rb + self.gamma * Q[k, w["pos"][k]].max()
                        Q[k, s, a] += self.alpha * (target - Q[k, s, a])
                else:
                    nz = np.where(Q != 0, Q, -np.inf).max(axis=0)
                    Q[:] = np.where(np.isinf(nz), 0.0, nz)[None]
                self.worlds[b] = self._fresh()
        return moves


def measure(tables, method: str, n_worlds: int, seconds: float = 2.0, qroi=None) -> dict:
    """Agent-steps per second of the plain loop over ``seconds`` (at least one step)."""
    run = PlainRun(tables, method, n_worlds, qroi=qroi)
    t0 = time.perf_counter()
    moves = run.step()
    while time.perf_counter() - t0 < seconds:
        moves += run.step()
    dt = time.perf_counter() - t0
    return {"agent_steps": moves, "seconds": dt, "agent_steps_per_s": moves / dt}
