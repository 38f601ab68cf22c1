"""Run folders: one run each, never overwritten, mixed or lost.

The rules (the CLI and the Python API follow the same ones, for every method):

* a folder that holds anything is refused unless the run resumes (``resume``) or starts over
  (``force``, which removes the files of the earlier run, its logs included, and leaves any other file
  alone);
* a run holds an exclusive lock while it writes: a ``flock`` on the folder itself (``.lock`` only
  names the holder's pid), so no file written into the folder can defeat it;
* ``run.json`` names the run (a random ``run_id``) and is written, with ``config.json``, when the run
  starts; every checkpoint carries the same ``run_id``, so a checkpoint copied from another run is
  refused;
* an output of another command (``evaluate``, ``render``) may not replace a run's own file, and no
  output replaces anything that is not a regular file (:func:`check_output_file`).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
import uuid
from pathlib import Path

from swarmq_torch.config import err as _err
from swarmq_torch.io import atomic_torch_save, atomic_write_text

RUN_FORMAT = "swarmq-run-v1"

#: The files a run writes; ``force`` removes exactly these (and leftover temporaries).
RUN_FILES = (
    "run.json",
    "config.json",
    "checkpoint.pt",
    "episodes.csv",
    "mix_episodes.csv",
    "summary.json",
    "roi_steps.csv",
    "learning_curve.png",
    "maps.json",
)
#: The folder of the run's logs (``--logger``); ``force`` removes it too.
LOGS = "logs"
LOCK_FILE = ".lock"


class RunFolder:
    """A run folder, locked for the lifetime of this object (use it as a context manager)."""

    def __init__(self, path, option: str = "out"):
        # ``option``: the field errors name (``out``, or ``branch_from`` for a branch's parent)
        self.option = option
        if not isinstance(path, (str, Path)) or str(path).strip() == "":
            raise _err(option, f"expected the path of a folder, got {path!r}")
        self.path = Path(path)
        self._fd: int | None = None

    # ----------------------------------------------------------------- lock
    def __enter__(self) -> RunFolder:
        self.lock()
        return self

    def __exit__(self, *exc) -> None:
        self.unlock()

    def lock(self) -> None:
        import fcntl

        p = self.path
        if p.is_symlink() or (p.exists() and not p.is_dir()):
            raise _err(self.option, f"{p} is not a folder")
        try:
            p.mkdir(parents=True, exist_ok=True)
            fd = os.open(p, os.O_RDONLY | os.O_DIRECTORY)
        except (FileExistsError, NotADirectoryError):
            raise _err(
                self.option, f"cannot create the folder {p}: a part of its path is a file"
            ) from None
        except PermissionError:
            raise _err(self.option, f"cannot write to {p} (permission denied)") from None
        except OSError as e:
            raise _err(self.option, f"cannot use {p} as a run folder ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                holder = _read(p / LOCK_FILE) or "?"
                raise _err(
                    self.option,
                    f"{p} is in use by another swarmq run (pid {holder}); wait for it to end",
                ) from None
            raise
        self._fd = fd
        try:
            atomic_write_text(p / LOCK_FILE, str(os.getpid()))
        except (OSError, ValueError) as e:
            self.unlock()
            raise _err(
                self.option, f"cannot write to {p} ({getattr(e, 'strerror', None) or e})"
            ) from None
        self.remove_temporaries()

    def unlock(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    # ----------------------------------------------------------------- contents
    def remove_temporaries(self) -> None:
        """Temporaries of killed atomic writes (``.NAME.*.tmp``): safe to remove under the lock."""
        for f in self.path.glob(".*.tmp"):
            f.unlink(missing_ok=True)

    def entries(self) -> list[str]:
        return sorted(e.name for e in self.path.iterdir() if e.name != LOCK_FILE)

    def run_info(self) -> dict | None:
        try:
            d = json.loads((self.path / "run.json").read_text())
        except (OSError, ValueError):
            return None
        return d if isinstance(d, dict) and d.get("format") == RUN_FORMAT else None

    def describe(self) -> str:
        info = self.run_info()
        if info is None:
            return f"it holds {', '.join(self.entries()[:5])}"
        if info.get("status") == "finished":
            return "it holds a finished run"
        if (self.path / "checkpoint.pt").is_file():
            return "it holds an unfinished run (continue it with --resume)"
        return "it holds a run that stopped before its first checkpoint (--resume starts it again)"

    def start(self, cfg, force: bool) -> str:
        """Claim the folder for a new run: refuse a non-empty folder unless ``force``, which removes the
        earlier run's files. Writes ``run.json`` and ``config.json``; returns the new ``run_id``."""
        if self.entries():
            if not force:
                raise _err(
                    "out",
                    f"{self.path} is not empty: {self.describe()}. Use --resume to continue it, "
                    "--force (force=True) to start over, or another folder",
                )
            for name in RUN_FILES:
                (self.path / name).unlink(missing_ok=True)
            shutil.rmtree(self.path / LOGS, ignore_errors=True)
        run_id = uuid.uuid4().hex
        self.write_info(run_id, "running", cfg)
        cfg.save(self.path / "config.json")
        return run_id

    def write_info(self, run_id: str, status: str, cfg, **extra) -> None:
        info = {
            "format": RUN_FORMAT,
            "run_id": run_id,
            "status": status,
            "method": cfg.method,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            **extra,
        }
        atomic_write_text(self.path / "run.json", json.dumps(info, indent=2))

    def checkpoint(self):
        """The folder's checkpoint (checked: format, hash, config), which must belong to the
        folder's run."""
        from swarmq_torch.runs.checkpoint import read_checkpoint

        ck_path = self.path / "checkpoint.pt"
        if not ck_path.is_file():
            raise FileNotFoundError(f"run: no checkpoint in {self.path}")
        ck = read_checkpoint(ck_path)
        info = self.run_info()
        if info is None:
            raise ValueError(f"run: {self.path} has no valid run.json naming its run")
        if info["run_id"] != ck.run_id:
            raise ValueError(
                f"checkpoint {ck_path}: it belongs to run {ck.run_id[:8]}, not to this folder's "
                f"run {str(info['run_id'])[:8]} (copied from another folder?)"
            )
        if info.get("method") != ck.config.method:
            raise ValueError(f"checkpoint {ck_path}: a {ck.config.method} checkpoint, but the "
                             f"folder's run is {info.get('method')!r} (copied or edited?)")  # fmt: skip
        return ck

    def save_checkpoint(self, ck: dict) -> Path:
        path = self.path / "checkpoint.pt"
        try:
            atomic_torch_save(path, ck)
        except (OSError, RuntimeError) as e:
            # torch.save reports a full disk as a RuntimeError; the earlier checkpoint is intact.
            raise OSError(f"cannot write the checkpoint in {self.path} ({_short(e)}); the "
                          "previous checkpoint is kept") from None  # fmt: skip
        return path


def _read(p: Path) -> str:
    try:
        return p.read_text().strip()
    except OSError:
        return ""


def _short(e: BaseException) -> str:
    s = str(e).splitlines()
    return s[-1] if s else type(e).__name__


def check_output_file(path, option: str = "out") -> Path:
    """``path`` as the output file of a command that is not a training (a report, a picture, a
    world): refused, naming ``option``, when it is a folder, a link or another special file, a file
    of a run folder (``run.json`` and the other files a run writes, its lock or its logs), or in a
    folder that cannot be made."""
    p = Path(path)
    if str(path).strip() == "":
        raise _err(option, "expected a file name, got ''")
    if p.is_symlink() or (p.exists() and not p.is_file()):
        kind = "a folder" if p.is_dir() else "not a regular file (a link, device or FIFO)"
        raise _err(option, f"{p} is {kind}; give the path of a file")
    parent = p.parent
    in_run = (parent / "run.json").is_file() or (
        parent.name == LOGS and (parent.parent / "run.json").is_file()
    )
    if in_run and (p.name in RUN_FILES or p.name == LOCK_FILE or parent.name == LOGS):
        raise _err(option, f"{p} is a file of the run in {parent}; write it elsewhere")
    if any(part.name == LOGS and (part.parent / "run.json").is_file() for part in p.parents):
        raise _err(option, f"{p} lies in a run's logs; write it elsewhere")
    return p
