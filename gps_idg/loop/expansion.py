"""The task cost on the samples and its quadratic model for the C-step.

`condition_costs` and `total_costs` evaluate each condition's own cost on its rollouts;
`expand_cost` averages the second-order expansions around the samples into a `Quadratic`;
`fold_final_cost` folds the final cost into the last step through the fitted dynamics, and
`substitute_adversary` puts a linear adversary v = Kv x + kv into dynamics and cost over [x, u, v].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from gps_idg import sampling
from gps_idg.maths import costs as costs_lib
from gps_idg.maths import cstep as cstep_lib
from gps_idg.maths.dynamics import LinearGaussianDynamics
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = ["condition_costs", "total_costs", "Quadratic", "expand_cost", "fold_final_cost", "substitute_adversary"]


def condition_costs(cost_fns: Sequence[costs_lib.TrajectoryCost], X_all: np.ndarray, U: np.ndarray,
                    V: np.ndarray | None = None) -> tuple[costs_lib.CostDerivatives, costs_lib.CostDerivatives]:
    """Each condition's cost derivatives on its rollouts X_all [M, N, T+1, dX], U [M, N, T, dU]
    (and V), stacked to [M, N, T] (running) and [M, N] (final)."""
    parts = [fn(X_all[m], U[m], None if V is None else V[m]) for m, fn in enumerate(cost_fns)]
    return _stack_derivatives([p[0] for p in parts]), _stack_derivatives([p[1] for p in parts])


def total_costs(cost_fns: Sequence[costs_lib.TrajectoryCost], samples: sampling.Samples) -> np.ndarray:
    """Total task cost [M, N] of each rollout, with each condition's own cost."""
    X_all = samples.X_all
    return np.stack([fn.total(X_all[m], samples.U[m]) for m, fn in enumerate(cost_fns)])


def _stack_derivatives(parts: Sequence[costs_lib.CostDerivatives]) -> costs_lib.CostDerivatives:
    names = ("l", "lx", "lu", "lxx", "luu", "lux")
    return costs_lib.CostDerivatives(**{n: np.stack([getattr(p, n) for p in parts]) for n in names},
                                     dV=parts[0].dV)


def _cost_floor(cost_fn: Any, T: int) -> float:
    """The lower bound of a task cost over a whole episode, NaN where it is not known."""
    try:
        return float(cost_fn.minimum(T))
    except (ValueError, AttributeError):
        return float("nan")


@dataclass(frozen=True, eq=False)
class Quadratic:
    """A quadratic cost per condition, 0.5 z' Cm z + z' cv + cc with z = [x; w], w the input.

    Cm [M, T, dXW, dXW], cv [M, T, dXW], cc [M, T] for the running steps, and the final cost
    at x_T as (A [M, dX, dX], b [M, dX], c [M]).
    """

    Cm: np.ndarray
    cv: np.ndarray
    cc: np.ndarray
    A: np.ndarray
    b: np.ndarray
    c: np.ndarray


def _constant(l: np.ndarray, g: np.ndarray, H: np.ndarray, z: np.ndarray) -> np.ndarray:
    """cc = l - g'z + 0.5 z'Hz: the constant of the expansion about z in absolute coordinates."""
    Hz = (H @ z[..., None])[..., 0]
    return l + np.sum(z * (0.5 * Hz - g), axis=-1)


def expand_cost(run: costs_lib.CostDerivatives, fin: costs_lib.CostDerivatives,
                X_all: np.ndarray, W: np.ndarray) -> Quadratic:
    """Average over samples the second-order expansions of the cost around each sample.

    Args:
      run: running derivatives [M, N, T] w.r.t. (x, w) (the input w is u or v).
      fin: final derivatives [M, N] w.r.t. x_T.
      X_all: states [M, N, T + 1, dX]; W: inputs [M, N, T, dW].
    """
    X = X_all[..., :-1, :]
    Cm, cv = costs_lib.quadratic_form(run, X, W)
    z = np.concatenate([X, W], axis=-1)
    g = np.concatenate([run.lx, run.lu], axis=-1)
    cc = _constant(run.l, g, Cm, z)
    xT = X_all[..., -1, :]
    A, lx, l = fin.lxx, fin.lx, fin.l
    b = lx - np.einsum("...ij,...j->...i", A, xT)
    c = _constant(l, lx, A, xT)
    return Quadratic(Cm=Cm.mean(1), cv=cv.mean(1), cc=cc.mean(1), A=A.mean(1), b=b.mean(1), c=c.mean(1))


def fold_final_cost(q: Quadratic, dyn: LinearGaussianDynamics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Cm, cv, cc) with the final cost E[0.5 x_T'A x_T + b'x_T + c] folded into the last step.

    With x_T = F z_{T-1} + f + w, w ~ N(0, Sigma): the last step gains F'AF, F'(Af + b) and
    c + b'f + 0.5 f'Af + 0.5 tr(A Sigma). Exact for the linear-Gaussian model the C-step uses.
    """
    F, f, S = dyn.Fm[..., -1, :, :], dyn.fv[..., -1, :], dyn.dyn_covar[..., -1, :, :]
    Ft = np.swapaxes(F, -1, -2)
    Cm, cv, cc = q.Cm.copy(), q.cv.copy(), q.cc.copy()
    Cm[..., -1, :, :] += Ft @ q.A @ F
    cv[..., -1, :] += np.einsum("...ij,...j->...i", Ft, np.einsum("...ij,...j->...i", q.A, f) + q.b)
    cc[..., -1] += (q.c + np.einsum("...i,...i->...", q.b, f)
                    + 0.5 * np.einsum("...i,...ij,...j->...", f, q.A, f)
                    + 0.5 * np.einsum("...ij,...ji->...", q.A, S))
    return Cm, cv, cc


def substitute_adversary(dyn: LinearGaussianDynamics, Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray,
                         adversary: LinearGaussianPolicy, dU: int):
    """Dynamics and cost over [x, u] with v = Kv x + kv substituted into those over [x, u, v].

    With z = [x; u; v] = Tm [x; u] + c0, Tm = [[I, 0], [0, I], [Kv, 0]], c0 = [0; 0; kv]:
    Fm' = Fm Tm, fv' = fv + Fm c0, Cm' = Tm' Cm Tm, cv' = Tm' (cv + Cm c0),
    cc' = cc + cv'c0 + 0.5 c0' Cm c0. (The adversary's exploration noise is left out.)
    """
    Kv, kv = adversary.K, adversary.k
    dV, dX = Kv.shape[-2:]
    dXU = dX + dU
    Tm = np.zeros(Kv.shape[:-2] + (dXU + dV, dXU))
    Tm[..., :dXU, :dXU] = np.eye(dXU)
    Tm[..., dXU:, :dX] = Kv
    c0 = np.concatenate([np.zeros(kv.shape[:-1] + (dXU,)), kv], axis=-1)
    Fm_xu, fv_xu, Cm_xu, cv_xu, Cc0 = cstep_lib.affine_substitution(Tm, c0, dyn.Fm, dyn.fv, Cm, cv)
    dyn_xu = LinearGaussianDynamics(Fm=Fm_xu, fv=fv_xu, dyn_covar=dyn.dyn_covar, x0mu=dyn.x0mu,
                                    x0sigma=dyn.x0sigma)
    cc_xu = cc + np.sum(cv * c0, axis=-1) + 0.5 * np.sum(c0 * Cc0, axis=-1)
    return dyn_xu, Cm_xu, cv_xu, cc_xu
