"""Sweeps: a grid of configs, each cell one batched training run in its own run folder, on Ray or locally.

``swarmq sweep --grid method=sql-d,sql-sie --grid world.agents=4,9 --out DIR`` runs the Cartesian product
of the ``--grid`` options (``--zip`` options are paired with each other instead) over a base config. Cell
``i`` lives in ``DIR/cells/<readable name>-<hash of its config>``; ``DIR/results.csv`` and
``DIR/results.json`` get a row per cell (the swept keys, then ``<metric>_mean``, ``_std``, ``_n``) each
time a cell finishes (atomically), and ``DIR/report.md`` a table and a figure per swept key at the end.

A rerun of the same command skips the finished cells, resumes interrupted ones from their checkpoints
(the run-folder rules of :mod:`swarmq_torch.runs.folder`), and records a failing cell's error without stopping
the others. On Ray each cell is one task (``num_cpus`` = the cell's threads); a task whose worker dies is
retried by Ray and resumes from the cell's last checkpoint.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import itertools
import json
import os
import re
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from swarmq_torch.config import apply_overrides, changed_fields, err, parse_assignment
from swarmq_torch.io import atomic_write_text

#: Summary metrics that become ``<metric>_mean``, ``<metric>_std``, ``<metric>_n`` columns.
METRICS = (
    "team_steps_after",
    "gap_after",
    "success_after",
    "greedy_team_steps",
    "lower_bound",
    "optimality_gap",
    "wall_seconds",
    "agent_steps",
)
ENGINES = ("ray", "local")


@dataclass
class Cell:
    """One point of a sweep: its swept values, its whole config and its folder."""

    values: dict
    config: dict
    folder: Path

    @property
    def name(self) -> str:
        return self.folder.name


# --------------------------------------------------------------------------- grids
def parse_axis(item: str, option: str) -> tuple[str, list]:
    """``"key=v1,v2"`` -> ``(key, [v1, v2])``; each value is JSON when it parses, else a string."""
    key, _ = parse_assignment(item, option)
    text = item.split("=", 1)[1]
    parts = _split_values(text)
    if not parts or any(p.strip() == "" for p in parts):
        raise err(option, f"expected KEY=V1,V2,... with no empty value, got {item!r}")
    vals = [parse_assignment(f"{key}={p.strip()}", option)[1] for p in parts]
    seen = [json.dumps(v, sort_keys=True) for v in vals]
    dup = next((v for i, v in enumerate(seen) if v in seen[:i]), None)
    if dup is not None:
        raise err(option, f"value {dup} of {key!r} is given twice (each cell runs once)")
    return key, vals


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes (so ``[1,2],[3,4]`` is two values)."""
    out, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return out


def expand(grid: list[str], zipped: list[str]) -> list[dict]:
    """The cells' swept values: the product of the ``--grid`` axes, times the ``--zip`` axes taken
    together."""
    axes = [parse_axis(g, "--grid") for g in grid]
    zips = [parse_axis(z, "--zip") for z in zipped]
    keys = [k for k, _ in axes] + [k for k, _ in zips]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise err("--grid", f"key {sorted(dup)[0]!r} is swept twice")
    if zips and len({len(v) for _, v in zips}) != 1:
        raise err("--zip", "every --zip option needs the same number of values")
    zip_rows = [dict(zip([k for k, _ in zips], vals)) for vals in zip(*[v for _, v in zips])]
    out = []
    for combo in itertools.product(*[v for _, v in axes]):
        base = dict(zip([k for k, _ in axes], combo))
        for z in zip_rows or [{}]:
            out.append({**base, **z})
    if not axes and not zips:
        raise err("--grid", "give at least one --grid or --zip option")
    return out


def config_hash(d: dict) -> str:
    """Hash of a config by the fields it sets away from its family's defaults, so a cell keeps its
    folder when a later version adds fields (with defaults that keep the old behaviour). Tabular
    fields are hashed under their names of the flat configs before 0.2 (``world.*``, ``bonus``, ...),
    so cells made then keep their folders too."""
    from swarmq_torch.learn import registry

    try:
        cfg = registry.config_from_dict(copy.deepcopy(d))
        cls, full = type(cfg), cfg.to_dict()
    except (ValueError, TypeError):  # an invalid cell fails when it runs, with its error recorded
        cls, full = None, d
    default = cls().to_dict() if cls is not None else {}
    diff = {f: _leaf(full, f) for f in changed_fields(default, full)}
    if cls is registry.TABULAR.config:
        diff = _flat_names(diff, cls.RENAMED)
    return hashlib.sha256(json.dumps(diff, sort_keys=True).encode()).hexdigest()[:10]


def _flat_names(diff: dict, renamed: dict[str, str]) -> dict:
    """``diff`` under the tabular names before 0.2 (the inverse of ``TrainConfig.RENAMED``)."""
    back = sorted(((new, old) for old, new in renamed.items()), key=lambda p: -len(p[0]))
    out = {}
    for key, v in diff.items():
        if key == "task.rewards" and isinstance(v, dict):
            rest = {k: x for k, x in v.items() if k != "bonus"}
            if "bonus" in v:
                out["bonus"] = v["bonus"]
            if rest:
                out["rewards"] = rest
            continue
        for new, old in back:
            if key == new or key.startswith(new + "."):
                key = old + key[len(new) :]
                break
        out[key] = v
    return out


def _leaf(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d.get(part) if isinstance(d, dict) else None
    return d


def cell_name(values: dict) -> str:
    parts = [f"{k}-{json.dumps(v) if not isinstance(v, str) else v}" for k, v in values.items()]
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", "__".join(parts))[:120]


def make_cells(base: dict, grid_values: list[dict], out: Path) -> list[Cell]:
    cells = []
    for values in grid_values:
        d = apply_overrides(copy.deepcopy(base), values)
        folder = out / "cells" / f"{cell_name(values)}-{config_hash(d)}"
        cells.append(Cell(values, d, folder))
    return cells


# --------------------------------------------------------------------------- one cell
def run_cell(config: dict, folder: str, logger: str | None = None) -> dict:
    """Run (or finish, or skip) one cell in ``folder``; never raises: returns ``{"status": "done" |
    "skipped" | "failed", "summary" | "error", "seconds"}``."""
    t0 = time.perf_counter()
    try:
        from swarmq_torch.learn import registry
        from swarmq_torch.runs.folder import RunFolder
        from swarmq_torch.runs.lifecycle import train

        cfg = registry.config_from_dict(config)
        family = registry.family_of(cfg)
        folder = Path(folder)
        summary_path = folder / "summary.json"
        info = RunFolder(folder).run_info() if folder.is_dir() else None
        if info and info.get("status") == "finished" and summary_path.is_file():
            saved = registry.saved_config_from_dict(
                json.loads((folder / "config.json").read_text())
            )
            same = [f for f in changed_fields(saved.to_dict(), cfg.to_dict())
                    if f.split(".")[0] not in family.resume_free]  # fmt: skip
            if not same:
                return {"status": "skipped", "summary": json.loads(summary_path.read_text()),
                        "seconds": 0.0}  # fmt: skip
        resume = info is not None and info.get("status") == "running"
        res = train(cfg, out=folder, resume=resume, force=not resume, logger=logger)
        return {"status": "done", "summary": json.loads(summary_path.read_text()),
                "seconds": time.perf_counter() - t0, "resumed": resume,
                "agent_steps": res.summary().get("agent_steps")}  # fmt: skip
    except Exception as e:  # noqa: BLE001 - a failing cell is recorded, the others go on
        return {"status": "failed", "error": f"{type(e).__name__}: {e}",
                "seconds": time.perf_counter() - t0}  # fmt: skip


# --------------------------------------------------------------------------- engines
def _local(cells, max_parallel: int, logger, on_result):
    if max_parallel <= 1:
        for c in cells:
            on_result(c, run_cell(c.config, str(c.folder), logger))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, (os.cpu_count() or 1) // max_parallel)
    pool = ProcessPoolExecutor(max_parallel, mp_context=mp.get_context("spawn"))
    with _sigterm_raises():
        try:
            futs = {
                pool.submit(
                    _worker_cell, _with_threads(c.config, threads), str(c.folder), logger
                ): c
                for c in cells
            }
            for f in as_completed(futs):
                on_result(futs[f], f.result())
        except KeyboardInterrupt:
            _stop_workers(pool)
            raise
    pool.shutdown(wait=True)


@contextlib.contextmanager
def _sigterm_raises():
    """SIGTERM stops the sweep's parent as Ctrl-C does (its workers are then stopped in turn)."""

    def handler(*_):
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not in the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _worker_cell(config: dict, folder: str, logger: str | None) -> dict:
    """:func:`run_cell` in a pool worker. A worker told to stop (SIGTERM) checkpoints its cell inside
    ``train`` and then exits, instead of waiting for a next task."""
    try:
        return run_cell(config, folder, logger)
    except KeyboardInterrupt:
        os._exit(130)


#: Seconds a stopped worker gets to checkpoint its cell before it is killed.
STOP_GRACE_S = 60


def _stop_workers(pool) -> None:
    """Stop a local sweep's workers (each checkpoints its cell on SIGTERM), so none is left running
    a cell after the sweep is gone; a rerun resumes them. Never waits on the pool itself, whose
    shutdown can hang once a worker was terminated."""
    procs = list(getattr(pool, "_processes", {}).values())
    for proc in procs:
        proc.terminate()
    # A worker that has checkpointed waits for its next task: the shutdown tells it there is none.
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.join(STOP_GRACE_S)
        if proc.is_alive():
            proc.kill()


def _with_threads(config: dict, threads: int) -> dict:
    """The cell's config with ``threads`` set when it leaves it open (threads do not change results,
    and are not part of the cell's hash)."""
    return config if config.get("threads") else {**config, "threads": threads}


def _ray(cells, max_parallel: int, logger, on_result, address: str | None, progress):
    try:
        import ray
    except ImportError:
        raise err("--engine", "ray is not installed (pip install 'swarmq-torch[ray]')") from None
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=os.cpu_count(), log_to_driver=False, include_dashboard=False)
    task = ray.remote(max_retries=3)(run_cell)
    pending = list(cells)
    running: dict = {}
    limit = max_parallel if max_parallel > 0 else len(cells)
    while pending or running:
        while pending and len(running) < limit:
            c = pending.pop(0)
            cfg = _with_threads(c.config, 1)  # one core per cell unless the cell asks for more
            opts = task.options(num_cpus=cfg["threads"])
            running[opts.remote(cfg, str(c.folder), logger)] = c
        done, _ = ray.wait(list(running), num_returns=1, timeout=5.0)
        for ref in done:
            c = running.pop(ref)
            try:
                r = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - retries exhausted: record it
                r = {"status": "failed", "error": f"{type(e).__name__}: {e}", "seconds": 0.0}
            on_result(c, r)
        if not done:
            progress([c for c in running.values()])


# --------------------------------------------------------------------------- the sweep
def row(cell: Cell, result: dict) -> dict:
    r = {**{k: v for k, v in cell.values.items()}, "cell": cell.name, "status": result["status"]}
    s = result.get("summary") or {}
    for m in METRICS:
        v = s.get(m)
        if isinstance(v, dict):
            r[f"{m}_mean"], r[f"{m}_std"], r[f"{m}_n"] = v.get("mean"), v.get("std"), v.get("n")
        else:
            r[f"{m}_mean"], r[f"{m}_std"], r[f"{m}_n"] = v, None, (1 if v is not None else 0)
    r["seconds"] = result.get("seconds")
    r["error"] = result.get("error")
    return r


def write_results(out: Path, keys: list[str], rows: list[dict]) -> None:
    import csv
    import io

    atomic_write_text(out / "results.json", json.dumps({"keys": keys, "rows": rows}, indent=1))
    cols = list(dict.fromkeys(k for r in rows for k in r)) if rows else keys
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in rows:
        w.writerow({k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in r.items()})
    atomic_write_text(out / "results.csv", buf.getvalue())


def sweep(
    base: dict,
    grid: list[str],
    zipped: list[str],
    out,
    engine: str | None = None,
    address: str | None = None,
    max_parallel: int = 0,
    logger: str | None = None,
    quiet: bool = False,
) -> list[dict]:
    """Run a sweep (see the module docstring); returns the rows of ``results.json``."""
    from swarmq_torch.learn import registry

    values = expand(grid, zipped)
    registry.config_from_dict(copy.deepcopy(base))  # the base itself must be valid
    cells = make_cells(base, values, Path(out))
    return execute(cells, out, list(values[0]), engine, address, max_parallel, logger, quiet)


def execute(
    cells: list[Cell],
    out,
    keys: list[str],
    engine: str | None = None,
    address: str | None = None,
    max_parallel: int = 0,
    logger: str | None = None,
    quiet: bool = False,
) -> list[dict]:
    """Run ``cells`` on ``engine`` (rows in cell order), writing the results and the report into
    ``out`` as cells finish; the sweeps and ``swarmq reproduce sensitivity`` both run through here."""
    engine = engine or default_engine()
    if engine not in ENGINES:
        raise err("--engine", f"got {engine!r}, allowed values are 'ray', 'local'")
    with SweepLock(Path(out)):
        return _execute(cells, Path(out), keys, engine, address, max_parallel, logger, quiet)


class SweepLock:
    """A sweep holds its folder (``flock`` on the folder) while it runs: a second sweep into the same
    folder is refused, naming ``--out``, instead of rewriting its results beside it."""

    def __init__(self, path: Path):
        self.path, self.fd = path, None

    def __enter__(self):
        import errno
        import fcntl

        if self.path.is_symlink() or (self.path.exists() and not self.path.is_dir()):
            raise err("--out", f"{self.path} is not a folder")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self.fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as e:
            raise err(
                "--out", f"cannot use {self.path} as a sweep folder ({e.strerror or e})"
            ) from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(self.fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise err("--out", f"{self.path} is in use by another swarmq sweep; wait for it "
                                   "to end") from None  # fmt: skip
            raise
        return self

    def __exit__(self, *exc):
        os.close(self.fd)


def _execute(cells, out: Path, keys, engine, address, max_parallel, logger, quiet) -> list[dict]:
    done: dict[str, dict] = {}
    t0 = time.perf_counter()

    def say(*a):
        if not quiet:
            print(*a, flush=True)

    def on_result(cell: Cell, result: dict):
        done[cell.name] = row(cell, result)
        rows = [done[c.name] for c in cells if c.name in done]
        write_results(out, keys, rows)
        n_fail = sum(r["status"] == "failed" for r in rows)
        what = {"skipped": "already finished, skipped", "done": "finished", "failed": "FAILED"}
        extra = result.get("error") or (
            f"team steps {done[cell.name]['team_steps_after_mean']}"
            if result.get("summary")
            else ""
        )
        say(f"[{len(rows)}/{len(cells)} done, {n_fail} failed] {cell.name}: "
            f"{what[result['status']]} {extra}")  # fmt: skip

    def progress(running):
        eps = []
        for c in running:
            try:
                info = json.loads((c.folder / "run.json").read_text())
                n = info.get("episodes_done", info.get("frames_done", 0))
                eps.append(f"{c.name}: {n} {'frames' if 'frames_done' in info else 'episodes'}")
            except (OSError, ValueError):
                eps.append(f"{c.name}: starting")
        say(f"[{len(done)}/{len(cells)} done, {len(running)} running] " + "; ".join(eps))

    say(f"sweep: {len(cells)} cells on engine {engine} into {out}")
    if engine == "local":
        _local(cells, max_parallel, logger, on_result)
    else:
        _ray(cells, max_parallel, logger, on_result, address, progress)
    rows = [done[c.name] for c in cells]
    write_results(out, keys, rows)
    write_report(out, keys, rows, time.perf_counter() - t0)
    return rows


def default_engine() -> str:
    try:
        import ray  # noqa: F401
    except ImportError:
        return "local"
    return "ray"


def write_report(out: Path, keys: list[str], rows: list[dict], seconds: float) -> None:
    lines = [
        f"# Sweep: {len(rows)} cells over {', '.join(keys)} ({seconds:.0f} s)",
        "",
        "| " + " | ".join([*keys, "status", "team steps after", "success after", "greedy team steps", "wall (s)"]) + " |",
        "|" + "---|" * (len(keys) + 5),
    ]  # fmt: skip

    def ms(r, m):
        mu, sd = r.get(f"{m}_mean"), r.get(f"{m}_std")
        if mu is None:
            return "—"
        return f"{mu:.1f} ± {sd:.1f}" if sd is not None else f"{mu:.1f}"

    for r in rows:
        cells = [str(r.get(k)) for k in keys] + [r["status"], ms(r, "team_steps_after"),
                 ms(r, "success_after"), ms(r, "greedy_team_steps"), ms(r, "wall_seconds")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    figs = _figures(out, keys, rows)
    for k, f in figs.items():
        lines += ["", f"![team steps against {k}]({f})"]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


def _figures(out: Path, keys: list[str], rows: list[dict]) -> dict:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return {}
    figs = {}
    ok = [r for r in rows if r.get("team_steps_after_mean") is not None]
    for k in keys:
        others = [o for o in keys if o != k]
        series: dict = {}
        for r in ok:
            label = ", ".join(f"{o}={r.get(o)}" for o in others) or "all"
            series.setdefault(label, []).append(r)
        fig, ax = plt.subplots(figsize=(6, 4))
        xs = list(dict.fromkeys(str(r.get(k)) for r in rows))
        for label, rs in series.items():
            x = [xs.index(str(r.get(k))) for r in rs]
            y = [r["team_steps_after_mean"] for r in rs]
            e = [r.get("team_steps_after_std") or 0.0 for r in rs]
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=label)
        ax.set_xticks(range(len(xs)), xs)
        ax.set_xlabel(k)
        ax.set_ylabel("team steps after the window start")
        if len(series) > 1:
            ax.legend(fontsize=7)
        name = f"sweep_{re.sub(r'[^A-Za-z0-9]+', '_', k)}.png"
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        figs[k] = name
    return figs
