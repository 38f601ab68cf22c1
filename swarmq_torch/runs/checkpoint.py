"""Checkpoints of every method: one format, one writer, one reader.

A checkpoint is a dict of plain values and tensors (loaded with ``weights_only=True``, so nothing in
it is executed): its format tag, the method's family, the run's id, the config it was saved under,
the family's payload (``Trainer.state_dict()``) and a content hash of all of it. :func:`read_checkpoint`
checks the tag, the hash and the config (through the method's registered config class) before
anything else reads it; the family then checks its payload against that config before any of it
reaches a kernel or a network (``Trainer.load_state_dict``, the evaluators).

Tabular checkpoints of the previous format (``swarmq-checkpoint-v2``, flat configs) are still read;
deep checkpoints of the previous format are refused with a message.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch

from swarmq_torch.io import load_checkpoint
from swarmq_torch.learn import registry

CHECKPOINT_FORMAT = "swarmq-checkpoint-v3"
#: The tabular checkpoints of the previous version (read, and resumed under this version).
TABULAR_V2 = "swarmq-checkpoint-v2"
#: The deep checkpoints of the previous version (refused: their env state changed).
DEEP_V1 = "swarmq-dqn-checkpoint-v1"
FORMATS = (CHECKPOINT_FORMAT, TABULAR_V2, DEEP_V1)


def digest(obj, h=None) -> str:
    """Content hash of a nested checkpoint value (dicts in key order, tensors by dtype, shape and
    bytes, other values as JSON)."""
    top = h is None
    h = h or hashlib.sha256()
    if isinstance(obj, dict):
        h.update(b"{")
        for key in sorted(obj, key=str):
            h.update(repr(key).encode())
            digest(obj[key], h)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            digest(v, h)
        h.update(b"]")
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}:{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())  # the bytes, without a copy
    else:
        h.update(json.dumps(obj, sort_keys=True).encode())
    return h.hexdigest() if top else ""


def make_checkpoint(run_id: str, cfg, payload: dict) -> dict:
    """The checkpoint of ``cfg``'s run ``run_id`` with the family's ``payload``."""
    family = registry.family_of(cfg)
    ck = {
        "format": CHECKPOINT_FORMAT,
        "family": family.name,
        "method": cfg.method,
        "run_id": run_id,
        "config": cfg.to_dict(),
        "payload": payload,
    }
    ck["digest"] = digest(ck)
    return ck


@dataclass
class Checkpoint:
    """A checkpoint whose format, hash and config have been checked (the payload is the family's to
    check)."""

    path: Path
    run_id: str
    family: registry.Family
    config: object
    payload: dict

    @property
    def where(self) -> str:
        return f"checkpoint {self.path}"


def read_checkpoint(path) -> Checkpoint:
    """Load and check a checkpoint (see the module docstring). Raises ``ValueError`` naming the
    checkpoint and what is wrong."""
    path = Path(path)
    raw = load_checkpoint(path, FORMATS)
    where = f"checkpoint {path}"
    if raw["format"] == DEEP_V1:
        raise ValueError(f"{where}: a deep checkpoint of an earlier swarmq version (its env state "
                         "changed since); start the run over with --force")  # fmt: skip
    if raw["format"] == TABULAR_V2:
        return _read_tabular_v2(path, raw, where)
    for key, kind in (("run_id", str), ("family", str), ("method", str), ("config", dict),
                      ("payload", dict), ("digest", str)):  # fmt: skip
        if not isinstance(raw.get(key), kind):
            raise ValueError(f"{where}: entry {key!r} is missing or not a {kind.__name__}")
    if digest({k: v for k, v in raw.items() if k != "digest"}) != raw["digest"]:
        raise ValueError(
            f"{where}: its content hash does not match (the file is corrupt or was edited)"
        )
    cfg = _config(raw["config"], where)
    family = registry.family_of(cfg)
    # The config's own method name, before a rename since (the config reads in today's names).
    if family.name != raw["family"] or raw["config"].get("method") != raw["method"]:
        raise ValueError(f"{where}: its config's method {cfg.method!r} is not the method it was "
                         f"saved for ({raw['method']!r})")  # fmt: skip
    return Checkpoint(path, raw["run_id"], family, cfg, raw["payload"])


def _config(d: dict, where: str):
    try:
        return registry.saved_config_from_dict(d)
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{where}: invalid config ({e})") from None


def _read_tabular_v2(path: Path, raw: dict, where: str) -> Checkpoint:
    """A checkpoint of the previous version: same run state, the config flat (migrated on read)."""
    for key, kind in (("run_id", str), ("config", dict), ("state", dict), ("digest", str)):
        if not isinstance(raw.get(key), kind):
            raise ValueError(f"{where}: entry {key!r} is missing or not a {kind.__name__}")
    if _digest_v2(raw) != raw["digest"]:
        raise ValueError(
            f"{where}: its content hash does not match (the file is corrupt or was edited)"
        )
    cfg = _config(raw["config"], where)
    payload = {k: raw.get(k) for k in ("state", "roi_steps", "timings", "worlds", "world_hash")}
    return Checkpoint(path, raw["run_id"], registry.family_of(cfg), cfg, payload)


def _digest_v2(ck: dict) -> str:
    """The content hash of a ``swarmq-checkpoint-v2`` file (as that version computed it)."""
    h = hashlib.sha256()
    for key in sorted(ck):
        if key == "digest":
            continue
        v = ck[key]
        h.update(key.encode())
        if key == "state":
            for name in sorted(v):
                t = v[name]
                if not isinstance(t, torch.Tensor):
                    raise ValueError(
                        "checkpoint: the run state holds something that is not a tensor"
                    )
                h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
                h.update(t.contiguous().numpy().tobytes())
        elif isinstance(v, torch.Tensor):
            h.update(f"{v.dtype}:{tuple(v.shape)}".encode())
            h.update(v.contiguous().numpy().tobytes())
        else:
            h.update(json.dumps(v, sort_keys=True).encode())
    return h.hexdigest()
