"""The disturbance v of the game (mdgps_idg) and of the brittleness adversary: its scale, the
weights of its penalty g, and its bound on the sampled actions."""

from __future__ import annotations

from typing import Any

import numpy as np

from gps_idg.maths.linear_gaussian import LinearGaussianPolicy
from gps_idg.tasks import PR2_GAINS, TaskConfig

__all__ = ["disturbance_scale", "penalty_weights", "bounded"]


def disturbance_scale(task: TaskConfig, given: tuple[float, ...], dV: int) -> np.ndarray:
    """Per-dimension scale of v (N m): `given`, else the peg's joint torque scales PR2_GAINS, else ones."""
    from gps_idg.tasks import PegCostConfig

    if given:
        scale = np.asarray(given, dtype=float)
    elif isinstance(task.cost, PegCostConfig) and dV == PR2_GAINS.size:
        scale = PR2_GAINS.copy()
    else:
        scale = np.ones(dV)
    if scale.shape != (dV,):
        raise ValueError(f"disturbance scale must have {dV} entries, got {scale.shape}")
    return scale


def penalty_weights(task: TaskConfig, config: Any, dV: int) -> np.ndarray:
    """wv of the disturbance penalty g (`config.penalty_weights`, else weighted like the torque cost)."""
    from gps_idg.tasks import PR2_GAINS, PegCostConfig

    if config.penalty_weights:
        w = np.asarray(config.penalty_weights, dtype=float)
    elif isinstance(task.cost, PegCostConfig):
        w = task.cost.torque_scale / PR2_GAINS
    else:
        w = np.asarray(task.cost.control_weights, dtype=float)
    if w.shape != (dV,):
        raise ValueError(f"penalty weights must have {dV} entries, got {w.shape}")
    return w


def bounded(controller: LinearGaussianPolicy, bound: np.ndarray | None) -> Any:
    """The controller with its actions clipped to [-bound, bound] (as a sampler callable)."""
    if bound is None:
        return controller

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        return np.clip(controller.act(t, x, noise), -bound, bound)

    return act
