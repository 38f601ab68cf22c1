"""``swarmq bench --only dqn``: the deep loop's cost, phase by phase, in one run.

Six loops of the same config are measured side by side, each in its own process (so its peak RSS
is its own): ``present``, the plain TorchRL loop with the torch observation (the loop as it was before
the fused path; the baseline of the ratio), ``torchrl``, the plain TorchRL loop with the fused local
view, and ``fused``, the fast path (the default). All three are the same run, bit for bit
(``test_dqn.py::test_the_fused_loop_is_the_torchrl_loop``), so a ratio compares the same work.
A fourth, ``sparse``, is the fused loop with ``first_layer="sparse"``: the same work in another
rounding (another run, same maths); a fifth, ``bf16``, the fused loop with
``precision="bfloat16"``: the hidden layers' products in bfloat16 (another run, another rounding),
and a sixth, ``sparse-bf16``, both.

Phases: the env's step (``env_step``, the observation excluded), the env's observation
(``observation``), the policy (the value network and the exploration), replay writes and samples (a
compact replay rebuilds its observations there), the loss and its update (``loss_update``), knowledge
sharing (``sharing``), and what is left (the collector's bookkeeping, booking, shaping).
"""

from __future__ import annotations

import contextlib
import io
import resource
import time

PHASES = ("env_step", "observation", "policy", "replay_write", "replay_sample", "loss_update",
          "sharing")  # fmt: skip
LOOPS = {
    "present": {"loop": "torchrl", "fast_obs": False},
    "torchrl": {"loop": "torchrl", "fast_obs": True},
    "fused": {"loop": "fused", "fast_obs": True},
    "sparse": {"loop": "fused", "fast_obs": True, "cfg": {"first_layer": "sparse"}},
    "bf16": {"loop": "fused", "fast_obs": True, "cfg": {"precision": "bfloat16"}},
    "sparse-bf16": {
        "loop": "fused",
        "fast_obs": True,
        "cfg": {"first_layer": "sparse", "precision": "bfloat16"},
    },
}


def rotated(kinds: list[str], r: int) -> list[str]:
    """The loops in round ``r``'s order, rotated by ``r``: no loop always runs first or last, so
    the machine's drift over a bench run falls on every loop."""
    i = r % len(kinds)
    return kinds[i:] + kinds[:i]


def combine_rounds(rows: list[dict]) -> list[dict]:
    """Rows of several rounds (each with its ``round``) -> one row per method, threads and loop,
    in first-seen order: the median frames/s and agent-steps/s over the rounds, ``ratios`` each
    round's frames/s over the ``present`` loop's of the same round (``ratio`` their median), the
    phases' mean, the largest peak RSS; the other fields (the replay's bytes and the checkpoint,
    the same in every round, and the seconds) are the first round's (``dqn_rounds`` in
    bench.json keeps every round's row)."""
    import statistics

    present = {(x["method"], x["threads"], x["round"]): x["frames_per_s"]
               for x in rows if x["kind"] == "present"}  # fmt: skip
    groups: dict[tuple, list[dict]] = {}
    for x in rows:
        groups.setdefault((x["method"], x["threads"], x["kind"]), []).append(x)
    out = []
    for xs in groups.values():
        ratios = [x["frames_per_s"] / present[(x["method"], x["threads"], x["round"])] for x in xs]
        phases = {p: {k: statistics.fmean(x["phases"][p][k] for x in xs) for k in xs[0]["phases"][p]}
                  for p in xs[0]["phases"]}  # fmt: skip
        out.append({**xs[0], "rounds": len(xs), "ratios": ratios, "ratio": statistics.median(ratios),
                    "frames_per_s": statistics.median(x["frames_per_s"] for x in xs),
                    "agent_steps_per_s": statistics.median(x["agent_steps_per_s"] for x in xs),
                    "phases": phases, "peak_rss_mb": max(x["peak_rss_mb"] for x in xs)})  # fmt: skip
        del out[-1]["round"]
    return out


class _Clock:
    """Seconds per phase, from wrapped calls (nested calls are not counted twice)."""

    def __init__(self):
        self.t = dict.fromkeys(PHASES, 0.0)
        self.stack: list[str] = []

    def wrap(self, obj, name: str, phase: str, when=None):
        f = getattr(obj, name)

        def timed(*a, **k):
            if self.stack or (when is not None and not when()):
                return f(*a, **k)
            self.stack.append(phase)
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self.t[phase] += time.perf_counter() - t
                self.stack.pop()

        setattr(obj, name, timed)


def deep_config(method: str, loop: str, threads: int, overrides: dict | None = None):
    from swarmq_torch.learn.deep.config import DQNConfig

    cfg = DQNConfig(method=method, threads=threads, eval_maps=0, learning_starts=0, loop=loop,
                    frames=2**31 - 1)  # fmt: skip
    # The pool's size does not change a step's cost.
    return cfg.replace({"task.maps.n_train": 32, **(overrides or {})})


def measure_loop(method: str, kind: str, threads: int, warmup: int = 5, iterations: int = 40,
                 overrides: dict | None = None) -> dict:  # fmt: skip
    """One loop (``LOOPS[kind]``) of ``method``'s default config: frames/s, agent-steps/s, seconds per
    frame of each phase, peak RSS, replay bytes per world transition and checkpoint bytes."""
    import torch

    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.learn.deep import fused
    from swarmq_torch.learn.deep.loop import iterations as loop_of
    from swarmq_torch.learn.deep.run import DeepRun
    from swarmq_torch.runs.checkpoint import make_checkpoint
    from swarmq_torch.sim.observations import Observer

    spec = LOOPS[kind]
    Observer.fast = spec["fast_obs"]
    cfg = deep_config(method, spec["loop"], threads, {**spec.get("cfg", {}), **(overrides or {})})
    run = DeepRun(cfg)
    clock = _Clock()
    collecting = [False]
    in_env = lambda: bool(clock.stack == [] and collecting[0])  # noqa: E731
    clock.wrap(Observer, "__call__", "observation", when=in_env)
    if run.fused:
        real_collect = fused.collect

        def collect(r):
            collecting[0] = True
            try:
                return real_collect(r)
            finally:
                collecting[0] = False

        fused.collect = collect
        clock.wrap(FormationEnv, "advance", "env_step")
        clock.wrap(fused, "mlp_forward", "policy", when=lambda: collecting[0])
    else:
        clock.wrap(FormationEnv, "advance", "env_step")
        clock.wrap(run.explorer, "forward", "policy")
        collecting[0] = True  # the env's observations are made by the collector's env only
    clock.wrap(run.replay, "extend", "replay_write")
    clock.wrap(run.replay, "sample", "replay_sample")
    clock.wrap(run, "learn", "loss_update")
    clock.wrap(run, "share", "sharing")
    it = loop_of(run)
    t = time.perf_counter()
    for _ in range(warmup):
        next(it)
    warm = time.perf_counter() - t
    clock.t = dict.fromkeys(PHASES, 0.0)
    f0 = run.counters.frames
    t0 = time.perf_counter()
    for _ in range(iterations):
        next(it)
    wall = time.perf_counter() - t0
    frames = run.counters.frames - f0
    if not run.fused:  # the collector samples its replay through the loop, not the env
        pass
    buf = io.BytesIO()
    torch.save(make_checkpoint("bench", cfg, run.state_dict()), buf)
    replay_bytes = _replay_bytes(run)
    run.close()
    phases = {p: {"seconds": s, "share": s / wall, "us_per_frame": 1e6 * s / frames}
              for p, s in clock.t.items()}  # fmt: skip
    rest = wall - sum(clock.t.values())
    phases["other"] = {"seconds": rest, "share": rest / wall, "us_per_frame": 1e6 * rest / frames}
    return {
        "kind": kind, "method": method, "threads": threads, "loop": spec["loop"],
        "fast_obs": spec["fast_obs"], "frames": frames, "seconds": wall, "warmup_s": warm,
        "frames_per_s": frames / wall, "agent_steps_per_s": frames * run.K / wall,
        "phases": phases, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "replay_bytes_per_transition": replay_bytes, "replay_transitions": len(run.replay),
        "checkpoint_mb": len(buf.getvalue()) / 2**20,
    }  # fmt: skip


def _replay_bytes(run) -> float:
    """Bytes the replay holds per stored world transition."""
    if run.fused:
        return float(run.replay.bytes_per_transition())
    st = run.replay.buffer.storage._storage
    n = run.cfg.buffer_size
    return float(sum(t.numel() * t.element_size() for t in st.values(True, True)) / n)


def measure_large(threads: int, buffer: int = 100_000, iterations: int = 4) -> dict:
    """A 100 x 100 world with K = 64 agents and a ``buffer``-transition replay: peak RSS after the
    replay is allocated and the loop has run ``iterations`` collections with updates."""
    overrides = {
        "task.world.width": 100, "task.world.height": 100, "task.world.agents": 64,
        "task.world.roi_size": 16, "task.world.base_size": 16, "task.maps.n_train": 64,
        "buffer_size": buffer, "num_envs": 16,
    }  # fmt: skip
    from swarmq_torch.learn.deep.loop import iterations as loop_of
    from swarmq_torch.learn.deep.run import DeepRun

    cfg = deep_config("dqn-shared", "fused", threads, overrides)
    run = DeepRun(cfg)
    with contextlib.suppress(StopIteration):
        it = loop_of(run)
        for _ in range(iterations):
            next(it)
    out = {
        "world": "100 x 100, K = 64", "replay_capacity": buffer, "pool_maps": cfg.task.maps.n_train,
        "replay_bytes_per_transition": _replay_bytes(run),
        "replay_mb": _replay_bytes(run) * buffer / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }  # fmt: skip
    run.close()
    return out


def measure_collection(collector: str, workers: int, threads: int, warmup: int = 3,
                       iterations: int = 20) -> dict:  # fmt: skip
    """Collection alone (no update) of the torchrl loop with ``collector``: frames per second."""
    from swarmq_torch.learn.deep.loop import iterations as loop_of
    from swarmq_torch.learn.deep.run import DeepRun

    cfg = deep_config("dqn-shared", "torchrl", threads,
                      {"collector": collector, "collector_workers": workers})  # fmt: skip
    cfg = cfg.replace(learning_starts=2**30)  # no update within the measurement
    run = DeepRun(cfg)
    it = loop_of(run)
    for _ in range(warmup):
        next(it)
    f0, t0 = run.counters.frames, time.perf_counter()
    for _ in range(iterations):
        next(it)
    wall = time.perf_counter() - t0
    run.close()
    return {"collector": collector, "workers": workers, "threads": threads,
            "frames_per_s": (run.counters.frames - f0) / wall}  # fmt: skip
