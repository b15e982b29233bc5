"""Task metrics of rollouts (distance and success per condition), means that skip what is not
finite, and a GPS iteration's record as plain JSON (`_jsonable`) and as TensorBoard scalars
(`log_iteration`)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from gps_idg import sampling

__all__ = ["state_metrics", "rollout_metrics", "log_iteration"]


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


def log_iteration(monitor: Any, record: dict, times: dict, logs: dict, sstep_logs: dict, with_policy: bool
                  ) -> None:
    """The TensorBoard scalars of one GPS iteration (docs/tensorboard.md): its wall times, the
    dynamics and S-step logs and its record's costs, C-step, guard and evaluation numbers per
    condition (`with_policy`: the network's costs as well)."""
    itr = record["iteration"]
    M = len(record["cost_per_condition"])
    scalars = {f"time/{k}": v for k, v in times.items()}
    scalars.update(logs)
    scalars.update(sstep_logs)
    scalars["cost/mean"] = record["cost_mean"]
    scalars["cstep/dual_iterations"] = float(np.mean(record["dual_iterations"]))
    for m in range(M):
        scalars[f"cost/condition_{m}"] = record["cost_per_condition"][m]
        scalars[f"cstep/kl_condition_{m}"] = record["kl"][m]
        scalars[f"cstep/epsilon_condition_{m}"] = record["epsilon"][m]
        scalars[f"cstep/eta_condition_{m}"] = record["eta"][m]
        scalars[f"cstep/step_mult_condition_{m}"] = record["step_mult"][m]
        if "predicted_improvement" in record:
            scalars[f"cost/predicted_improvement_{m}"] = record["predicted_improvement"][m]
            scalars[f"cost/actual_improvement_{m}"] = record["actual_improvement"][m]
    scalars["guard/rejected"] = float(np.sum(record["rejected"]))
    scalars["guard/clipped_share"] = float(np.mean(record["clipped_share"]))
    for m in range(M):
        scalars[f"guard/rejected_condition_{m}"] = float(record["rejected"][m])
    if "local_success" in record:
        scalars["eval/local_success_rate"] = float(np.mean(record["local_success"]))
    if "train_success_noisy" in record:
        scalars["eval/train_success_rate_noisy"] = float(np.mean(record["train_success_noisy"]))
    if "heldout_success_noisy" in record:
        scalars["eval/heldout_success_rate_noisy"] = _mean_metric(record["heldout_success_noisy"])
    if "train_success" in record:
        scalars["eval/train_success_rate"] = float(np.mean(record["train_success"]))
        scalars["eval/train_final_distance"] = float(np.mean(record["train_final_distance"]))
        for m in range(M):
            scalars[f"eval/final_distance_condition_{m}"] = record["train_final_distance"][m]
        if with_policy:
            for m in range(M):
                scalars[f"policy/cost_condition_{m}"] = record["train_cost"][m]
            scalars["policy/cost_mean"] = float(np.mean(record["train_cost"]))
    if "heldout_success" in record:
        scalars["eval/heldout_success_rate"] = _mean_metric(record["heldout_success"])
        scalars["eval/heldout_final_distance"] = _mean_metric(record["heldout_final_distance"])
    monitor.scalars({k: v for k, v in scalars.items() if v is not None}, itr)
    monitor.flush()
