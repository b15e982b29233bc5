"""Faults per condition (docs/gps.md, "Faults"): what the loop tolerates and what ends a run.

A condition whose numerics fail (`_FAULTS`) keeps its previous controller while the others go
on; the guarded step (`GuardConfig`) rejects a condition whose new samples diverge (`diverged`,
`sample_faults`), and `_merge_samples` puts its last accepted samples in place of the rejected
ones. When no condition can go on, `NoConditionLeftError` stops the run with one line.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gps_idg import sampling
from gps_idg.errors import describe_error, one_line
from gps_idg.loop.configs import GuardConfig

__all__ = ["NoConditionLeftError", "sample_faults", "diverged"]


_FAULTS = (ValueError, ArithmeticError)
"""What a per-condition failure of the numerics raises: ValueError (the C-step's non-finite input
and `NonPositiveDefiniteError`, numpy's LinAlgError, scikit-learn's failed mixture fit) and
ArithmeticError (FloatingPointError, OverflowError). Anything else is a bug and propagates."""


class NoConditionLeftError(RuntimeError):
    """No condition can go on: none has accepted samples and fitted dynamics to continue from
    (docs/gps.md, "Faults"). The message is one line, naming each condition's failure."""

    def __init__(self, iteration: int, failures: Sequence[str]):
        self.iteration = int(iteration)
        self.failures = [one_line(f) for f in failures]
        detail = "; ".join(f"condition {m}: {f or 'failed'}" for m, f in enumerate(self.failures))
        super().__init__(f"GPS iteration {self.iteration}: no condition can go on ({detail})")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.iteration, self.failures))


def _describe(err: BaseException) -> str:
    """An exception as one line: its type and message."""
    return describe_error(err)


def _fatal(err: BaseException) -> bool:
    """An invalid setting (ConfigError) is not a per-condition failure."""
    from gps_idg.config import ConfigError

    return isinstance(err, ConfigError)


def sample_faults(samples: sampling.Samples, cost: np.ndarray) -> list[str]:
    """[M] why each condition's samples cannot be learnt from ("" if they can): a simulation
    that diverged (the sampler's `Samples.diverged`: MuJoCo's warning), or non-finite states,
    actions or cost. Checked on every iteration's samples, whatever `GuardConfig` says."""
    M, N = samples.M, samples.N
    finite = np.isfinite(samples.X_all).all(axis=(1, 2, 3)) & np.isfinite(samples.U).all(axis=(1, 2, 3))
    if samples.V is not None and samples.V.size:
        finite &= np.isfinite(samples.V).all(axis=(1, 2, 3))
    gone = np.zeros((M, N), dtype=bool) if samples.diverged is None else np.asarray(samples.diverged, dtype=bool)
    reasons = [""] * M
    for m in range(M):
        if gone[m].any():
            reasons[m] = f"the simulation diverged in {int(gone[m].sum())} of {N} samples"
        elif not finite[m] or not np.isfinite(cost[m]):
            reasons[m] = "non-finite states or actions"
    return reasons


def diverged(samples: sampling.Samples, cost: np.ndarray, prediction_error: np.ndarray,
             accepted_cost: np.ndarray, accepted_prediction_error: np.ndarray,
             config: GuardConfig, floor: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Which conditions' new samples diverged, and why ([M] bool, [M] reasons, "" if accepted).

    Args:
      samples: the new rollouts [M, N, ...] (with `clipped`, the commands outside the range).
      cost: their mean total cost [M]; prediction_error: the one-step error [M] of the last
        fitted dynamics on them (NaN: unknown).
      accepted_cost, accepted_prediction_error: the same of the last accepted samples.
      floor: [M] the lower bound of each condition's total cost (NaN or None: unknown).
    """
    M = samples.M
    reasons = sample_faults(samples, cost)
    clipped = samples.clipped_share
    floor = np.full(M, np.nan) if floor is None else np.asarray(floor, dtype=float)
    with np.errstate(all="ignore"):
        cost_limit = np.where(
            np.isfinite(floor), floor + config.max_cost_ratio * (accepted_cost - floor),
            accepted_cost + (config.max_cost_ratio - 1.0) * np.maximum(np.abs(accepted_cost), 1.0))
        error_limit = config.max_prediction_error_ratio * accepted_prediction_error
    for m in range(M):
        if reasons[m]:
            pass
        elif clipped[m] > config.max_clipped_share:
            reasons[m] = f"commands outside the actuator range on {clipped[m]:.0%} of the steps"
        elif np.isfinite(cost_limit[m]) and cost[m] > cost_limit[m]:
            reasons[m] = f"sample cost {cost[m]:.4g} against {accepted_cost[m]:.4g} last accepted"
        elif np.isfinite(error_limit[m]) and np.isfinite(prediction_error[m]) and prediction_error[m] > error_limit[m]:
            reasons[m] = (f"dynamics prediction error {prediction_error[m]:.3g} against "
                          f"{accepted_prediction_error[m]:.3g} last accepted")
    return np.array([bool(r) for r in reasons]), reasons


def _merge_samples(mask: np.ndarray, a: sampling.Samples, b: sampling.Samples) -> sampling.Samples:
    """Per condition m: the rollouts of a where mask[m], else those of b."""
    def pick(x, y):
        if x is None or y is None:
            return None
        return np.where(np.reshape(mask, (-1,) + (1,) * (x.ndim - 1)), x, y)

    return sampling.Samples(X=pick(a.X, b.X), U=pick(a.U, b.U), V=pick(a.V, b.V),
                            X_final=pick(a.X_final, b.X_final), noise=pick(a.noise, b.noise),
                            v_noise=pick(a.v_noise, b.v_noise), clipped=pick(a.clipped, b.clipped),
                            diverged=pick(a.diverged, b.diverged))
