"""A run's logs (TorchRL's loggers) and its progress line, for every method.

Logs are written under ``RUN/logs`` only up to what a checkpoint covers, and ``logs/.logged`` records
how far (in the run's unit): a run killed and resumed logs from there, so no scalar is written twice
or skipped; ``--force`` removes the logs with the rest of the run.
"""

from __future__ import annotations

import json
import sys
import time

from swarmq_torch.config import err as _err
from swarmq_torch.io import atomic_write_text

LOGGERS = ("csv", "tensorboard", "wandb")
MARKER = ".logged"


class RunLogger:
    """The scalars of run ``run_id`` through TorchRL's ``kind`` logger, under ``folder/logs``."""

    def __init__(self, kind: str, folder, method: str, run_id: str):
        from torchrl.record.loggers import get_logger

        if kind not in LOGGERS:
            raise _err(
                "logger", f"got {kind!r}, allowed values are {', '.join(map(repr, LOGGERS))}"
            )
        logs = folder.path / "logs"
        kw = {"offline": True, "save_dir": str(logs)} if kind == "wandb" else {}
        try:
            self.logger = get_logger(kind, logger_name=str(logs), experiment_name=method, **kw)
        except ImportError as e:
            raise _err("logger", f"{kind!r} needs a package that is not installed ({e})") from None
        self.marker = logs / MARKER
        self.run_id = run_id

    def upto(self) -> int:
        """How far this run's logs go (0 when nothing, or another run's logs, is there)."""
        try:
            d = json.loads(self.marker.read_text())
        except (OSError, ValueError):
            return 0
        ok = (
            isinstance(d, dict)
            and d.get("run_id") == self.run_id
            and isinstance(d.get("upto"), int)
        )
        return d["upto"] if ok else 0

    def log(self, rows, upto: int) -> None:
        """Write ``(tag, value, step)`` rows, then record that the logs reach ``upto``."""
        for tag, value, step in rows:
            self.logger.log_scalar(tag, value, step=step)
        atomic_write_text(self.marker, json.dumps({"run_id": self.run_id, "upto": int(upto)}))


class Progress:
    """A progress line with the rate and the time left: tqdm's bar when tqdm is installed, else a
    plain line every ``every`` seconds on stderr."""

    def __init__(self, unit: str, total: int, initial: int, desc: str, every: float = 1.0):
        self.unit, self.total, self.desc, self.every = unit, total, desc, every
        self.t0, self.n0, self.last = time.perf_counter(), initial, 0.0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit[:2],
                            mininterval=every, unit_scale=True)  # fmt: skip
        except ImportError:
            self.bar = None

    def update(self, done: int, status: str) -> None:
        if self.bar is not None:
            self.bar.update(done - self.bar.n)
            self.bar.set_postfix_str(status, refresh=False)
            return
        now = time.perf_counter()
        if now - self.last < self.every and done < self.total:
            return
        self.last = now
        rate = (done - self.n0) / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        print(f"{self.desc}: {done:,}/{self.total:,} {self.unit} ({100 * done / self.total:.1f} %), "
              f"{rate:,.0f} {self.unit}/s, {_eta(eta)} left; {status}", file=sys.stderr, flush=True)  # fmt: skip

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _eta(s: float) -> str:
    if s == float("inf"):
        return "?"
    m, sec = divmod(int(s), 60)
    return f"{m} min {sec:02d} s" if m else f"{sec} s"
