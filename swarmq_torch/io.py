"""Atomic file writes and safe checkpoint loading."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch


def _atomic(path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    _atomic(path, lambda f: f.write(text.encode()))


def atomic_write_bytes(path, data: bytes) -> None:
    _atomic(path, lambda f: f.write(data))


def atomic_torch_save(path, obj) -> None:
    _atomic(path, lambda f: torch.save(obj, f))


#: The format tag of the checkpoints this version writes and reads.
CHECKPOINT_FORMAT = "swarmq-checkpoint-v2"


def load_checkpoint(path, fmt: str = CHECKPOINT_FORMAT) -> dict:
    """Load one of our checkpoints without executing code from it (``weights_only=True``) and check
    its format tag; the content is validated by :func:`swarmq_torch.runs.folder.read_checkpoint`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not ours"
        raise ValueError(
            f"checkpoint: {path} is not a swarmq checkpoint ({type(e).__name__}: {e})"
        ) from None
    tag = obj.get("format") if isinstance(obj, dict) else None
    if isinstance(tag, str) and tag.startswith("swarmq-checkpoint-") and tag != fmt:
        raise ValueError(
            f"checkpoint: {path} has format {tag!r}, this version reads {fmt!r} "
            "(written by another swarmq version; start the run over with --force)"
        )
    if tag != fmt:
        raise ValueError(f"checkpoint: {path} is not a swarmq checkpoint (format {fmt!r} missing)")
    return obj
