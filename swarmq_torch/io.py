"""Atomic file writes and safe checkpoint loading."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch


def _atomic(path, write) -> None:
    """Write a file whole or not at all (a temporary beside it, then a rename). A path that is a
    link, a folder, a device or a FIFO is never replaced."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise ValueError(f"out: {path} exists and is not a regular file (a folder, link, device or "
                         "FIFO); give another path")  # fmt: skip
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:  # name the path asked for, not a temporary
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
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
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
        raise


def atomic_write_text(path, text: str) -> None:
    _atomic(path, lambda f: f.write(text.encode()))


def atomic_write_bytes(path, data: bytes) -> None:
    _atomic(path, lambda f: f.write(data))


def atomic_torch_save(path, obj) -> None:
    _atomic(path, lambda f: torch.save(obj, f))


def load_checkpoint(path, formats: tuple[str, ...]) -> dict:
    """Load one of our checkpoints without executing code from it (``weights_only=True``) and check
    that its format tag is one of ``formats``; the content is validated by
    :func:`swarmq_torch.runs.checkpoint.read_checkpoint`."""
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
    if isinstance(tag, str) and tag.startswith("swarmq-") and tag not in formats:
        raise ValueError(
            f"checkpoint: {path} has format {tag!r}, this version reads {', '.join(formats)} "
            "(written by another swarmq version; start the run over with --force)"
        )
    if tag not in formats:
        raise ValueError(f"checkpoint: {path} is not a swarmq checkpoint (no format tag)")
    return obj
