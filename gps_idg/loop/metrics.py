"""Task metrics of rollouts (distance and success per condition), means that skip what is not
finite, and records as plain JSON (`_jsonable`)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from gps_idg import sampling

__all__ = ["state_metrics", "rollout_metrics"]


def state_metrics(envs: Sequence[Any], X_all: np.ndarray) -> dict[str, np.ndarray]:
    """Task metrics of trajectories X_all [M, N, T + 1, dX]: distance [M, N], success [M, N]."""
    out = [env.metrics(X_all[m]) for m, env in enumerate(envs)]
    return {
        "distance": np.stack([np.asarray(o["distance"], dtype=float).reshape(-1) for o in out]),
        "success": np.stack([np.asarray(o["success"], dtype=bool).reshape(-1) for o in out]),
    }


def rollout_metrics(envs: Sequence[Any], samples: sampling.Samples) -> dict[str, np.ndarray]:
    """Task metrics of every rollout: distance [M, N] and success [M, N]."""
    return state_metrics(envs, samples.X_all)


def _metrics(envs: Sequence[Any], samples: sampling.Samples) -> dict[str, np.ndarray]:
    """Task metrics of the first rollout of each condition: distance [M] and success [M]."""
    return {k: v[:, 0] for k, v in state_metrics(envs, samples.X_all[:, :1]).items()}


def _mean_finite(values: np.ndarray) -> float:
    """The mean of the finite entries (NaN if none)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _mean_metric(values: np.ndarray) -> float:
    return float(np.mean(values)) if np.size(values) else float("nan")


def _jsonable(value: Any) -> Any:
    """numpy values as plain Python, NaN as None (valid JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
