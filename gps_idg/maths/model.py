"""The model interface of the trajectory optimisers: a discrete-time step with Jacobians.

``Model`` wraps x' = step(x, u, v) and its Jacobians along a trajectory (``Model.from_env``: a
``gps_idg.envs`` environment; ``fd_linearize``: central differences for models without
analytic ones); ``rollout`` is its open-loop rollout. ``gps_idg.maths.ilqg`` solves on it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["Model", "StepFn", "LinearizeFn", "fd_linearize", "rollout"]

StepFn = Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray]
LinearizeFn = Callable[
    [np.ndarray, np.ndarray, np.ndarray | None],
    tuple[np.ndarray, np.ndarray, np.ndarray | None],
]


@dataclasses.dataclass(frozen=True)
class Model:
    """A discrete-time model x' = step(x, u, v) with Jacobians along trajectories."""

    step: StepFn
    """One step from a single state: (x [dX], u [dU], v [dV] or None) -> x' [dX]; a step the
    model refuses (a diverged simulation) gives a non-finite x'. What it raises propagates."""
    linearize: LinearizeFn
    """(xs [T, dX], us [T, dU], vs [T, dV] or None) -> (dfdx [T, dX, dX], dfdu [T, dX, dU],
    dfdv [T, dX, dV] or None), the Jacobians of step at each (x_t, u_t, v_t)."""

    @classmethod
    def from_env(cls, env: Any) -> Model:
        """Wrap an environment's ``step_state`` and ``linearize`` (docs/architecture.md).

        A step the simulator refuses, where ``step_state`` raises the environment's
        ``PhysicsError`` (MuJoCo warned: the simulation diverged), gives an all-NaN x' [dX].
        Uses the full-state Jacobians of the environment's ``Linearization``
        (``dfdx_full``, ``dfdu_full``, ``dfdv_full``: the physics Jacobians chained with the state
        map).
        """
        refused = env.PhysicsError

        def step(x, u, v):
            try:
                return env.step_state(x, u, v)
            except refused:
                return np.full(env.dX, np.nan)

        def linearize(xs, us, vs):
            lin = env.linearize(xs, us, vs)
            return lin.dfdx_full, lin.dfdu_full, (lin.dfdv_full if vs is not None else None)

        return cls(step=step, linearize=linearize)


def fd_linearize(step: StepFn, eps: float = 1e-6) -> LinearizeFn:
    """Central finite-difference Jacobians of ``step`` (for models without analytic ones)."""

    def jac(f, a):
        cols = []
        for i in range(a.size):
            e = np.zeros_like(a)
            e[i] = eps
            cols.append((f(a + e) - f(a - e)) / (2 * eps))
        return np.stack(cols, axis=-1)

    def linearize(xs, us, vs):
        T = us.shape[0]
        dfdx, dfdu, dfdv = [], [], []
        for t in range(T):
            x, u = xs[t], us[t]
            v = None if vs is None else vs[t]
            dfdx.append(jac(lambda a: step(a, u, v), x))
            dfdu.append(jac(lambda a: step(x, a, v), u))
            if vs is not None:
                dfdv.append(jac(lambda a: step(x, u, a), v))
        return np.stack(dfdx), np.stack(dfdu), (np.stack(dfdv) if vs is not None else None)

    return linearize


def rollout(model: Model, x0: np.ndarray, us: np.ndarray, vs: np.ndarray | None = None) -> np.ndarray:
    """Open-loop states [T+1, dX] of the model from x0 under us [T, dU] (and vs [T, dV])."""
    T = us.shape[0]
    xs = np.empty((T + 1, np.asarray(x0).shape[-1]))
    xs[0] = x0
    for t in range(T):
        xs[t + 1] = model.step(xs[t], us[t], None if vs is None else vs[t])
    return xs
