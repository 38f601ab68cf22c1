"""The deep loop on one page (CleanRL's ``dqn.py`` as the model; the parts are built in
:mod:`swarmq_torch.learn.deep.run`).

Every collection of ``num_envs x steps_per_batch`` world transitions (epsilon-greedy actions from the
Q-network, annealed linearly over ``eps_frames``; from TorchRL's ``Collector``, or the fused fast path
that makes the same ones) is booked (the episodes that ended), shaped (potential-based, training
reward only), stored in replay as world transitions, and followed by ``updates_per_batch`` gradient
steps of double DQN on the agents still active, with a soft (or hard) target update after each;
``dqn-sie`` then shares knowledge when due. The loop yields after every iteration: the points where
the run lifecycle may log, report progress, checkpoint or stop, so a run stopped there and resumed is
the same run, bit for bit.
"""

from __future__ import annotations

import time

from swarmq_torch.learn.deep.run import DeepRun


def iterations(run: DeepRun):
    """Advance ``run`` collection by collection (a generator; see the module docstring)."""
    cfg, c = run.cfg, run.counters
    frames_per_batch = cfg.num_envs * cfg.steps_per_batch
    t0 = time.perf_counter()
    for data in run.batches():  # [num_envs, steps_per_batch] world transitions
        run.book(data)
        run.store(data)
        if run.mix is not None:  # the second pool (DQNConfig.mix), at the same epsilon
            run.collect_mix()
        c.frames += frames_per_batch
        run.anneal(frames_per_batch)
        t2 = time.perf_counter()
        if run.learning_due():
            for _ in range(cfg.updates_per_batch):
                c.losses.append(run.learn(*run.sample()))
        t3 = time.perf_counter()
        if run.share_due():
            run.share()
        # Collection counts the env, the policy and storing; learning counts sampling and updates.
        c.collect_seconds += t2 - t0
        c.learn_seconds += t3 - t2
        yield
        t0 = time.perf_counter()
