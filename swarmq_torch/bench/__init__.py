"""``swarmq bench``: training throughput of every backend against the plain baseline, in one run.

Each point runs in its own subprocess (so its peak RSS is its own) from a fresh run at episode 0 of
the paper's map (50 x 50, K = 16, 5 % obstacles): early episodes, epsilon near 1, almost every agent
active, the phase that dominates a run's agent-steps. Throughput counts agent-steps (moves made by
agents still active). The baseline is :mod:`swarmq_torch.bench.plain_baseline` (NumPy tables, Python loops),
measured on the same method and number of worlds in the same ``swarmq bench`` invocation.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def bench_episodes(B: int) -> int:
    """Episodes per world: enough that no point runs out within its measurement."""
    return max(400, 20000 // B)


def _baseline_module():
    from swarmq_torch.bench import (
        plain_baseline,  # inside the package, so the benchmark works from a wheel
    )

    return plain_baseline


def _setup(method: str, B: int, backend: str, threads: int, device: str):
    from swarmq_torch.learn.tabular import backends
    from swarmq_torch.learn.tabular.build import build_run, trial_worlds
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.learn.tabular.roi import pretrain_roi

    cfg = TrainConfig(
        method=method,
        trials=B,
        episodes=bench_episodes(B),
        eps_decay=0.0,
        backend=backend,
        threads=threads,
        device=device,
        roi_episodes=1000,
    )
    qroi = None
    if cfg.spec.decompose:
        one = TrainConfig(
            method=method,
            trials=1,
            backend="auto" if device == "cpu" else "torch",
            roi_episodes=1000,
        )
        qroi = pretrain_roi(one, trial_worlds(one)).qroi.to(device).expand(B, -1, -1, -1)
    run = build_run(cfg, device=device, qroi=qroi)
    return cfg, run.ctx, run.st, backends, run.st.qroi


def measure_point(
    backend: str, method: str, B: int, threads: int, seconds: float, device: str = "cpu"
) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from swarmq_torch.learn.tabular import backends as _b  # noqa: F401  (imports count in the floor, not the run)

    floor = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    cfg, ctx, st, backends, _ = _setup(method, B, backend, threads, device)

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def done_steps():
        return int(st.out_agent_steps.sum()) + int(st.ep_agent_steps.sum())

    t0 = time.perf_counter()
    backends.advance(ctx, st, backend, 1, threads)
    sync()
    first = time.perf_counter() - t0
    n = 1
    s0 = done_steps()
    t0 = time.perf_counter()
    while True:
        backends.advance(ctx, st, backend, n, threads)
        sync()
        dt = time.perf_counter() - t0
        if dt >= seconds or int(st.ep.max()) >= ctx.episodes:
            break
        if backend == "numba":
            n = min(4096, n * 2)
    steps = done_steps() - s0
    q_mb = st.q1.numel() * 4 / 2**20
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if device.startswith("cuda"):
        peak_gpu = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak_gpu = None
    return {
        "backend": backend if device == "cpu" else f"{backend}-{device}",
        "method": method,
        "worlds": B,
        "agents": st.pos.shape[1],
        "threads": threads,
        "agent_steps": steps,
        "seconds": dt,
        "ran_out_of_episodes": int(st.ep.max()) >= ctx.episodes,
        "agent_steps_per_s": steps / dt,
        "first_step_s": first,
        "peak_rss_mb": peak,
        "rss_after_imports_mb": floor,
        "peak_rss_above_imports_mb": peak - floor,
        "peak_gpu_mb": peak_gpu,
        "q_table_mb": q_mb,
        "memory_target_mb": 1.5 * q_mb + 300,
    }


def measure_baseline(method: str, B: int, seconds: float) -> dict:
    import resource

    import torch

    torch.set_num_threads(1)
    cfg, ctx, st, _, qroi = _setup(method, B, "torch", 1, "cpu")
    mod = _baseline_module()
    r = mod.measure(ctx, B, seconds, qroi=qroi[0].numpy() if cfg.spec.decompose else None)
    r.update(
        {
            "method": method,
            "worlds": B,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }
    )
    return r


def measure_env(obs: str, B: int, seconds: float) -> dict:
    """``FormationEnv`` on the paper's map: env steps per second with random actions, and the part of a
    step spent building the observation (the same observation call alone)."""
    import torch

    from swarmq_torch.envs.formation import FormationEnv
    from swarmq_torch.sim.task import TaskConfig

    torch.set_num_threads(1)
    env = FormationEnv.from_config(TaskConfig(obs=obs, max_steps=10**6), batch_size=B)
    td = env.reset()
    K = env.n_agents
    g = torch.Generator().manual_seed(0)

    def rate(fn) -> float:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            fn()
            n += 1
        return n / (time.perf_counter() - t0)

    def one_step():
        td.set(("agents", "action"), torch.randint(0, 4, (B, K), generator=g))
        env._step(td)

    steps = rate(one_step)
    obs_rate = rate(lambda: env.observer(env.map_idx, env.pos, env.taken, env.steps))
    return {
        "obs": obs,
        "worlds": B,
        "agents": K,
        "features": env.observer.size,
        "env_steps_per_s": steps,
        "agent_steps_per_s": steps * B * K,
        "observation_ms": 1e3 / obs_rate,
        "step_ms": 1e3 / steps,
        "observation_share": steps / obs_rate,
    }


#: The README's main job (its output is quoted there).
MAIN_JOB = ("train", "--method", "sql-sie", "--trials", "10", "--episodes", "4000", "--quiet")


def cold_cache_env() -> dict:
    """The environment of a child process with an empty numba cache of its own."""
    import tempfile

    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="swarmq-numba-cold-")
    return env


def measure_main_job(args=MAIN_JOB) -> dict:
    """The main job as a user runs it, whole process: first with an empty numba cache (``cold``), then
    again with the cache that run left (``warm``). Each gives the whole-process time, the time to the
    first step (from the process's start), the learning itself (ROI pre-training, training, greedy
    evaluation) and the parts outside it."""
    import tempfile

    from swarmq_torch.learn.tabular.warmup import COMPILE_CMD

    env = cold_cache_env()
    out = {}
    for label in ("cold", "warm"):
        run = Path(tempfile.mkdtemp(prefix="swarmq-bench-run-")) / "run"
        t0 = time.time()
        p = subprocess.run(
            [sys.executable, "-m", "swarmq_torch", *args, "--out", str(run)],
            env=env, capture_output=True, text=True, timeout=3600,
        )  # fmt: skip
        whole = time.time() - t0
        if p.returncode != 0:
            raise RuntimeError(f"main job ({label}) failed:\n{p.stderr[-2000:]}")
        t = json.loads((run / "summary.json").read_text())["timings"]
        parts = t.get("parts", {})
        out[label] = {
            "whole_process_s": whole,
            "first_step_s": t["first_step_epoch"] - t0,
            "learning_s": t["total_seconds"],
            "overhead_s": whole - t["total_seconds"],
            "imports_and_start_s": whole - t["wall_seconds_this_call"] - parts.get("outputs", 0.0),
            "parts": parts,
            "background_compile": t.get("background_compile"),
        }
        if label == "cold":  # let a background compile that outlived the run finish first
            subprocess.run([sys.executable, "-c", COMPILE_CMD], env=env, timeout=3600)
    return out


def _sub(args: dict, cold_cache: bool = False) -> dict:

    cmd = [sys.executable, "-m", "swarmq_torch.bench", json.dumps(args)]
    env = dict(os.environ)
    if cold_cache:  # an empty numba cache and a foreground compile: the kernel's compile time
        env = cold_cache_env()
        env["SWARMQ_BACKGROUND_COMPILE"] = "0"
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"bench point {args} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_bench(
    out,
    quick: bool = False,
    exp1: bool = False,
    device: str = "cpu",
    worlds: str | None = None,
    smoke: bool = False,
    only: str | None = None,
    rounds: int = 1,
) -> dict:
    import torch

    from swarmq_torch.io import atomic_write_text
    from swarmq_torch.learn.tabular import backends

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    Bs = (
        [int(x) for x in worlds.split(",")]
        if worlds
        else ([1, 10, 1000] if quick else [1, 10, 100, 1000])
    )
    secs = 1.0 if quick else 3.0
    base_secs = 1.5 if quick else 4.0
    thread_opts = [1, 2] if (os.cpu_count() or 1) >= 2 else [1]
    methods = ["sql", "sql-sie"]
    if smoke:  # the test suite's check that the harness runs end to end; its numbers mean nothing
        Bs, secs, base_secs, thread_opts, methods = [1], 0.2, 0.2, [1], ["sql"]
    rows = []
    base = {}
    t_all = time.perf_counter()
    if only is not None:  # one part alone: "startup" (the main job cold and warm) or "env"
        methods = []
    for m in methods:
        for B in Bs:
            base[(m, B)] = _sub(
                {"kind": "baseline", "method": m, "worlds": B, "seconds": base_secs}
            )
            print(
                f"baseline {m:8s} B={B:5d}: {base[(m, B)]['agent_steps_per_s']:,.0f} agent-steps/s",
                flush=True,
            )
    devs = ["cpu"] + ([device] if device.startswith("cuda") and torch.cuda.is_available() else [])
    for dev in devs:
        for be in backends.available(dev):
            for m in methods:
                for B in Bs:
                    for th in thread_opts if dev == "cpu" else [1]:
                        if be == "torch" and dev == "cpu" and B >= 1000 and quick:
                            continue
                        r = _sub(
                            {
                                "kind": "point",
                                "backend": be,
                                "method": m,
                                "worlds": B,
                                "threads": th,
                                "seconds": secs,
                                "device": dev,
                            }
                        )
                        b = base[(m, B)]["agent_steps_per_s"]
                        r["baseline_agent_steps_per_s"] = b
                        r["ratio"] = r["agent_steps_per_s"] / b
                        rows.append(r)
                        print(
                            f"{r['backend']:10s} {m:8s} B={B:5d} threads={th}: {r['agent_steps_per_s']:14,.0f} agent-steps/s  x{r['ratio']:8.1f}  peak {r['peak_rss_mb']:.0f} MB",
                            flush=True,
                        )
    cold = []
    if "numba" in backends.available("cpu") and not smoke and only is None:
        # SQL only: SQL-SIE's set-up pre-trains its ROI tables with the kernel before the clock starts.
        for m in ("sql",):
            args = {
                "kind": "point",
                "backend": "numba",
                "method": m,
                "worlds": 10,
                "threads": thread_opts[-1],
                "seconds": 0.5,
                "device": "cpu",
            }
            r = _sub(args, cold_cache=True)
            cold.append({"method": m, "worlds": 10, "first_step_s": r["first_step_s"]})
            print(
                f"numba {m}: first step with an empty kernel cache {r['first_step_s']:.1f} s",
                flush=True,
            )
    env_rows = []
    from swarmq_torch.sim.observations import OBS_KINDS

    for obs in ("coords",) if smoke else (OBS_KINDS if only in (None, "env") else ()):
        for B in [1] if smoke else [1, 100]:
            r = _sub({"kind": "env", "obs": obs, "worlds": B, "seconds": 0.2 if smoke else secs})
            env_rows.append(r)
            print(
                f"env obs={obs:6s} B={B:4d}: {r['agent_steps_per_s']:12,.0f} agent-steps/s, "
                f"observation {r['observation_ms']:.2f} ms of a {r['step_ms']:.2f} ms step",
                flush=True,
            )
    dqn_rows, dqn_collection, dqn_large = [], [], None
    if only in (None, "dqn") and not smoke:
        from swarmq_torch.bench.deep import LOOPS, combine_rounds, rotated

        for th in thread_opts:
            for m in ("dqn-shared", "dqn"):
                for rnd, kind in [(i, k) for i in range(rounds) for k in rotated(list(LOOPS), i)]:
                    r = _sub({"kind": "dqn", "method": m, "loop": kind, "threads": th})
                    dqn_rows.append({**r, "round": rnd} if rounds > 1 else r)
                    print(f"{m:10s} {kind:8s} threads={th}: {r['frames_per_s']:8,.0f} frames/s, "
                          f"{r['agent_steps_per_s']:10,.0f} agent-steps/s, peak {r['peak_rss_mb']:.0f} "
                          f"MB, replay {r['replay_bytes_per_transition']:,.0f} B/transition, "
                          f"checkpoint {r['checkpoint_mb']:.1f} MB", flush=True)  # fmt: skip
        for coll, w in (("single", 1), ("multi-sync", 2), ("multi-async", 2)):
            r = _sub({"kind": "dqn-collection", "collector": coll, "workers": w, "threads": 1})
            dqn_collection.append(r)
            print(f"collection alone, {coll} ({w} process(es)): {r['frames_per_s']:,.0f} frames/s",
                  flush=True)  # fmt: skip
        dqn_large = _sub({"kind": "dqn-large", "threads": thread_opts[-1]})
        print(f"deep, {dqn_large['world']}, {dqn_large['replay_capacity']:,} transitions: peak "
              f"{dqn_large['peak_rss_mb']:.0f} MB (replay {dqn_large['replay_mb']:.0f} MB)", flush=True)  # fmt: skip
    result = {
        "machine": _machine(),
        "dqn": combine_rounds(dqn_rows) if rounds > 1 else dqn_rows,
        "dqn_rounds": dqn_rows if rounds > 1 else None,
        "dqn_large": dqn_large,
        "dqn_collection": dqn_collection,
        "quick": quick,
        "rows": rows,
        "env": env_rows,
        "cold_start": cold,
        "baseline": [base[k] for k in base],
        "cuda": torch.cuda.is_available(),
        "seconds": None,
    }
    if "numba" in backends.available("cpu") and not smoke and only in (None, "startup"):
        result["main_job"] = measure_main_job()
        for label, m in result["main_job"].items():
            print(
                f"main job {label}: whole process {m['whole_process_s']:.1f} s, first step at "
                f"{m['first_step_s']:.1f} s, learning {m['learning_s']:.1f} s",
                flush=True,
            )
    if exp1:
        result["exp1"] = time_exp1()
    result["seconds"] = time.perf_counter() - t_all
    atomic_write_text(out / "bench.json", json.dumps(result, indent=1))
    atomic_write_text(out / "bench.md", bench_md(result))
    print(f"wrote {out}/bench.json and {out}/bench.md")
    return result


def time_exp1() -> dict:
    from swarmq_torch.learn.tabular.config import TrainConfig
    from swarmq_torch.runs.lifecycle import train

    res = {}
    t0 = time.perf_counter()
    for m in ("sql", "sql-d", "sql-sie"):
        t = time.perf_counter()
        r = train(TrainConfig(method=m))
        res[m] = {
            "wall_seconds": time.perf_counter() - t,
            "agent_steps": r.agent_steps,
            "team_steps_after": r.summary()["team_steps_after"]["mean"],
        }
        print(
            f"exp1 {m}: {res[m]['wall_seconds']:.1f} s, {r.agent_steps:,} agent-steps", flush=True
        )
    res["total_wall_seconds"] = time.perf_counter() - t0
    return res


def _machine() -> str:
    import platform

    import torch

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"


def bench_md(r: dict) -> str:
    lines = [
        f"Machine: {r['machine']}. Paper map (50 x 50, K = 16), fresh runs (epsilon ~ 1). Ratios are against the plain baseline measured in the same run.",
        "",
        "Peak RSS is the whole process; 'above imports' subtracts the RSS right after importing torch, numba and the library.",
        "",
        "| backend | method | worlds | threads | agent-steps/s | baseline | ratio | first step (s) | peak RSS (MB) | above imports (MB) | Q-tables (MB) | memory target (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for x in r["rows"]:
        lines.append(
            f"| {x['backend']} | {x['method']} | {x['worlds']} | {x['threads']} | {x['agent_steps_per_s']:,.0f} | {x['baseline_agent_steps_per_s']:,.0f} | {x['ratio']:,.1f} | {x['first_step_s']:.2f} | {x['peak_rss_mb']:.0f} | {x['peak_rss_above_imports_mb']:.0f} | {x['q_table_mb']:.1f} | {x['memory_target_mb']:.0f} |"
        )
    if r.get("env"):
        lines += [
            "",
            "FormationEnv on the paper's map (K = 16), random actions, 1 torch thread: the whole step, and "
            "the observation alone (built inside the step).",
            "",
            "| obs | worlds | features | agent-steps/s | step (ms) | observation (ms) | share of the step |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {e['obs']} | {e['worlds']} | {e['features']} | {e['agent_steps_per_s']:,.0f} | "
            f"{e['step_ms']:.2f} | {e['observation_ms']:.2f} | {100 * e['observation_share']:.0f} % |"
            for e in r["env"]
        ]
    if r.get("dqn"):
        lines += _dqn_md(r["dqn"], r.get("dqn_large"), r.get("dqn_collection") or [])
    if r.get("cold_start"):
        lines += [
            "",
            "Time to first step with an empty numba cache (compiling the kernel; later runs load it from the cache):",
        ]
        lines += [
            f"- numba {c['method']}, B = {c['worlds']}: {c['first_step_s']:.1f} s"
            for c in r["cold_start"]
        ]
    if r.get("main_job"):
        mj = r["main_job"]
        lines += [
            "",
            "The README's main job (`swarmq "
            + " ".join(MAIN_JOB)
            + " --out DIR`), whole process, with an "
            "empty numba cache (cold) and then with the cache it left (warm):",
            "",
            "| cache | whole process (s) | first step at (s) | learning (s) | outside learning (s) | imports and start (s) | worlds, tables (s) | lower bound (s) | checkpoints (s) | outputs (s) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label in ("cold", "warm"):
            m, p = mj[label], mj[label]["parts"]
            lines.append(
                f"| {label} | {m['whole_process_s']:.1f} | {m['first_step_s']:.1f} | {m['learning_s']:.1f} | "
                f"{m['overhead_s']:.1f} | {m['imports_and_start_s']:.1f} | "
                f"{p.get('worlds', 0) + p.get('tables', 0):.2f} | {p.get('bound', 0):.2f} | "
                f"{p.get('checkpoints', 0):.2f} | {p.get('outputs', 0):.2f} |"
            )
    if r.get("exp1"):
        e = r["exp1"]
        lines += [
            "",
            f"Full default Experiment 1 (SQL, SQL-D, SQL-SIE; 10 trials x 10 000 episodes each): **{e['total_wall_seconds']:.1f} s** wall.",
        ]
        for m in ("sql", "sql-d", "sql-sie"):
            lines.append(
                f"- {m}: {e[m]['wall_seconds']:.1f} s, {e[m]['agent_steps']:,} agent-steps, team steps after episode 3000 {e[m]['team_steps_after']:.1f}"
            )
    if not r.get("cuda"):
        lines += ["", "No CUDA device on this machine: no GPU rows."]
    return "\n".join(lines) + "\n"


def _rounds_md(rows: list[dict]) -> str:
    """What a bench run of several rounds reports (nothing for one round)."""
    if not rows or "ratios" not in rows[0]:
        return ""
    return (f" {rows[0]['rounds']} rounds, the loops in a rotated order each round: frames/s is the "
            "median over the rounds, `x present` the median of each round's ratio to the same "
            "round's present loop (lowest-highest in brackets), the phases their mean.")  # fmt: skip


def _dqn_md(rows: list[dict], large: dict | None, collection: list[dict]) -> list[str]:
    from swarmq_torch.bench.deep import PHASES

    head = ["method", "threads", "loop", "frames/s", "agent-steps/s", "x present", "peak RSS (MB)",
            "replay B/transition", "checkpoint (MB)"]  # fmt: skip
    lines = ["", "The deep loop (`swarmq bench --only dqn`): the default config (50 x 50, K = 16, 32 "
             "worlds, 4 updates of 64 world transitions per 256 frames), 40 iterations after 5 of "
             "warm-up, each loop in its own process; `present` is the plain TorchRL loop with the "
             "torch observation (the loop before the fused path), `torchrl` the same with the fused "
             "local view, `fused` the fast path (the default). These three are the same run, bit for bit; "
             "`sparse` is `fused` with `first_layer=sparse` (the same maths in another rounding), "
             "`bf16` is `fused` with `precision=bfloat16` (the hidden layers in bfloat16: "
             "another rounding), `sparse-bf16` both." + _rounds_md(rows),
             "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    base = {(x["method"], x["threads"]): x for x in rows if x["kind"] == "present"}
    for x in rows:
        b = base[(x["method"], x["threads"])]["frames_per_s"]
        ratio = (f"{x['ratio']:.2f} ({min(x['ratios']):.2f}-{max(x['ratios']):.2f})"
                 if "ratios" in x else f"{x['frames_per_s'] / b:.2f}")  # fmt: skip
        lines.append(f"| {x['method']} | {x['threads']} | {x['kind']} | {x['frames_per_s']:,.0f} | "
                     f"{x['agent_steps_per_s']:,.0f} | {ratio} | "
                     f"{x['peak_rss_mb']:.0f} | {x['replay_bytes_per_transition']:,.0f} | "
                     f"{x['checkpoint_mb']:.1f} |")  # fmt: skip
    cols = [*PHASES, "other"]
    lines += ["", "Microseconds per frame by phase (share of the loop's time):", "",
              "| method | threads | loop | " + " | ".join(cols) + " |", "|" + "---|" * (3 + len(cols))]  # fmt: skip
    for x in rows:
        cells = [f"{x['phases'][c]['us_per_frame']:.0f} ({100 * x['phases'][c]['share']:.0f} %)"
                 for c in cols]  # fmt: skip
        lines.append(
            f"| {x['method']} | {x['threads']} | {x['kind']} | " + " | ".join(cells) + " |"
        )
    if collection:
        lines += ["", "Collection alone (the torchrl loop, no update, 1 torch thread, 20 collections "
                  "after 3): " + ", ".join(f"{c['collector']} with {c['workers']} process(es) "
                                           f"{c['frames_per_s']:,.0f} frames/s" for c in collection) + "."]  # fmt: skip
    if large:
        lines += ["", f"{large['world']}, a replay of {large['replay_capacity']:,} world transitions "
                  f"({large['replay_bytes_per_transition']:,.0f} B each, {large['replay_mb']:.0f} MB), "
                  f"{large['pool_maps']} training maps: peak RSS {large['peak_rss_mb']:.0f} MB."]  # fmt: skip
    return lines


def point_main(argv: list[str]) -> None:
    """One measurement in this process (the child side of ``_sub``): prints its JSON."""
    a = json.loads(argv[0])
    if a["kind"] == "baseline":
        res = measure_baseline(a["method"], a["worlds"], a["seconds"])
    elif a["kind"] == "dqn":
        from swarmq_torch.bench.deep import measure_loop

        res = measure_loop(a["method"], a["loop"], a["threads"])
    elif a["kind"] == "dqn-collection":
        from swarmq_torch.bench.deep import measure_collection

        res = measure_collection(a["collector"], a["workers"], a["threads"])
    elif a["kind"] == "dqn-large":
        from swarmq_torch.bench.deep import measure_large

        res = measure_large(a["threads"])
    elif a["kind"] == "env":
        res = measure_env(a["obs"], a["worlds"], a["seconds"])
    else:
        res = measure_point(
            a["backend"],
            a["method"],
            a["worlds"],
            a["threads"],
            a["seconds"],
            a.get("device", "cpu"),
        )
    print(json.dumps(res))
