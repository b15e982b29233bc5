"""Atomic, weights-only checkpoints of a run's state.

A checkpoint is a nested structure of dicts, lists, tuples, numbers, strings, None, numpy arrays
and torch tensors. Numpy arrays are stored as torch tensors (marked so they come back as numpy
arrays of the same dtype), so the file loads with `torch.load(weights_only=True)`: no pickled
objects, no code executed on load. Writes go to a temporary file in the same directory and are
moved into place with `os.replace`, so a run killed mid-write never leaves a torn checkpoint
(only, at worst, a stale `.<name>.<random>.tmp` beside it: `stale_temporaries`).

`read_state` and `read_json` read a run's files for a person: a missing, truncated, foreign or
undecodable file is one `ConfigError` naming the file and what is wrong with it.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from gps_idg.errors import ConfigError, one_line

__all__ = ["save", "load", "read_state", "read_json", "stale_temporaries", "atomic_write_text",
           "atomic_write_json"]

_TEMPORARY = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")  # the names of `_atomic_replace`'s files

_NUMPY_TAG = "__numpy__"
_TUPLE_TAG = "__tuple__"


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        import torch  # imported where it is used: a config loads without it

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
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.filename is None and err.errno is not None:
            raise OSError(err.errno, err.strerror, str(path)) from err  # say which file
        raise


def save(path: str | Path, state: Any) -> None:
    """Atomically write `state` to `path`.

    The checkpoint is serialised in memory and then written, so a failed write (a full disk)
    raises the system's own OSError (`[Errno 28] No space left on device: path`), not the
    serialiser's."""
    import torch

    buffer = io.BytesIO()
    torch.save(_encode(state), buffer)
    data = buffer.getvalue()
    _atomic_replace(Path(path), lambda handle: handle.write(data))


def load(path: str | Path) -> Any:
    """Load a checkpoint written by `save` (weights-only: no code runs on load)."""
    import torch

    return _decode(torch.load(Path(path), map_location="cpu", weights_only=True))


def read_state(path: str | Path) -> Any:
    """`load(path)` for a file a person gave: a missing, unreadable, truncated or foreign file
    (not written by `save`, or holding pickled objects) is a one-line `ConfigError` naming it."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(str(p), "no such file")
    if not p.is_file():
        raise ConfigError(str(p), "is not a file")
    try:
        return load(p)
    except PermissionError as err:
        raise ConfigError(str(p), f"cannot read it: {err.strerror}") from None
    except pickle.UnpicklingError:
        raise ConfigError(str(p), "is not a gps_idg checkpoint (it does not load weights-only: "
                                  "pickled objects, or not a checkpoint at all)") from None
    except Exception as err:  # torch's reader: truncated archives, foreign formats, bad records
        reason = one_line(err).split(". ")[0][:160]
        raise ConfigError(str(p), f"is not a readable checkpoint (truncated, or not written by "
                                  f"gps_idg): {reason}") from None


def read_json(path: str | Path) -> Any:
    """The JSON value in `path`: a missing, unreadable, non-UTF-8 or truncated file is a one-line
    `ConfigError` naming it."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(str(p), "no such file") from None
    except OSError as err:
        raise ConfigError(str(p), f"cannot read it: {err.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(str(p), f"is not UTF-8 text (byte {err.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(str(p), f"is not valid JSON (truncated?): {err.msg} at line {err.lineno} "
                                  f"column {err.colno}") from None
    except RecursionError:
        raise ConfigError(str(p), "is not valid JSON (nested too deeply)") from None


def stale_temporaries(directory: str | Path) -> list[Path]:
    """The temporary files of interrupted atomic writes under `directory` (`.<name>.<random>.tmp`),
    left by a process killed mid-write. Only safe to delete while no process writes there."""
    root = Path(directory)
    return sorted(p for p in root.rglob(".*.tmp") if _TEMPORARY.fullmatch(p.name) and p.is_file())


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically write a text file."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically write a binary file (an image, say)."""
    _atomic_replace(Path(path), lambda handle: handle.write(data))


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON data: numpy scalars and arrays as Python numbers and lists, tuples
    as lists, and every non-finite number (NaN, +-inf, numpy's included) as None. A producer that
    must say why a number is missing records that beside it (robustness: `status`, `nonfinite`)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def atomic_write_json(path: str | Path, data: Any) -> None:
    """Atomically write `data` as indented, strict JSON (`json_safe`: numpy values converted,
    non-finite numbers as null; written with allow_nan=False, so a bare NaN or Infinity, which
    is not JSON, can never reach the file)."""

    def default(obj: Any) -> Any:
        raise TypeError(f"not JSON serialisable: {type(obj).__name__}")

    text = json.dumps(json_safe(data), indent=2, sort_keys=True, allow_nan=False, default=default)
    atomic_write_text(path, text + "\n")
