"""The one writer of a run's outputs, for every method: its tables (``episodes.csv`` and any other
the result has), ``summary.json`` and ``learning_curve.png`` (with matplotlib). A result provides
``summary()``, ``tables()`` (``{file name: (header, rows)}``) and ``curve()`` (the arguments of
:func:`~swarmq_torch.envs.render.learning_curve`, or None)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from swarmq_torch.io import atomic_write_text

#: Tables a run may write; one a result no longer has is removed (a stale file of the run).
TABLE_FILES = ("episodes.csv", "roi_steps.csv")


def write_outputs(result, out) -> dict:
    """Write ``result``'s outputs into the run folder ``out`` (replacing the run's earlier ones);
    returns the summary."""
    out = Path(out)
    tables = result.tables()
    for name in TABLE_FILES:
        if name not in tables:
            (out / name).unlink(missing_ok=True)
    for name, (header, rows) in tables.items():
        atomic_write_text(out / name, _csv(header, rows))
    summ = result.summary()
    atomic_write_text(out / "summary.json", json.dumps(summ, indent=2))
    curve = result.curve()
    if curve is not None:
        from swarmq_torch.envs.render import learning_curve

        try:
            learning_curve(out / "learning_curve.png", **curve)
        except ImportError:  # no matplotlib (extra [plot]): no picture
            pass
    return summ


def _csv(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()
