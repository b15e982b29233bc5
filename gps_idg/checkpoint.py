"""Atomic, weights-only checkpoints of a run's state.

A checkpoint is a nested structure of dicts, lists, tuples, numbers, strings, None, numpy arrays
and torch tensors. Numpy arrays are stored as torch tensors (marked so they come back as numpy
arrays of the same dtype), so the file loads with `torch.load(weights_only=True)`: no pickled
objects, no code executed on load. Writes go to a temporary file in the same directory and are
moved into place with `os.replace`, so a run killed mid-write never leaves a torn checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["save", "load", "atomic_write_text", "atomic_write_json"]

_NUMPY_TAG = "__numpy__"
_TUPLE_TAG = "__tuple__"


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {_NUMPY_TAG: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _encode(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return {_TUPLE_TAG: [_encode(v) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v) for v in obj]
    return obj


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _NUMPY_TAG in obj and len(obj) == 1:
            return obj[_NUMPY_TAG].numpy()
        if _TUPLE_TAG in obj and len(obj) == 1:
            return tuple(_decode(v) for v in obj[_TUPLE_TAG])
        return {k: _decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    return obj


def _atomic_replace(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save(path: str | Path, state: Any) -> None:
    """Atomically write `state` to `path`."""
    encoded = _encode(state)
    _atomic_replace(Path(path), lambda handle: torch.save(encoded, handle))


def load(path: str | Path) -> Any:
    """Load a checkpoint written by `save` (weights-only: no code runs on load)."""
    return _decode(torch.load(Path(path), map_location="cpu", weights_only=True))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically write a text file."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically write a binary file (an image, say)."""
    _atomic_replace(Path(path), lambda handle: handle.write(data))


def atomic_write_json(path: str | Path, data: Any) -> None:
    """Atomically write `data` as indented JSON (numpy scalars and arrays converted)."""

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(f"not JSON serialisable: {type(obj).__name__}")

    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=default) + "\n")
