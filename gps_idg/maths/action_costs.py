"""Cost terms on the action: torque and cosh control costs on u, the disturbance penalty on v.

Each is a ``CostTerm`` (``costs``, notation there): ``term(x, u, v=None) -> CostDerivatives``
with analytic derivatives w.r.t. the joint action w = [u; v]; the x derivatives are zero.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from gps_idg.maths.costs import CostTerm, checked_minimum, zero_derivatives

__all__ = ["TorqueCost", "CoshControlCost", "DisturbancePenalty"]


def _control_block(u: np.ndarray, v: np.ndarray | None, on: str) -> tuple[np.ndarray, slice]:
    """The action block a control term acts on and its slice in w = [u; v]."""
    dU = u.shape[-1]
    if on == "u":
        return u, slice(0, dU)
    if v is None:
        raise ValueError("this term acts on the disturbance v, but v is None")
    return v, slice(dU, dU + v.shape[-1])


def _cosh_parts(a: np.ndarray, w: np.ndarray, alpha: float, elementwise: bool):
    """alpha^2 (cosh(w'a) - 1) or alpha^2 sum_i (cosh(w_i a_i) - 1): (l, la, laa)."""
    a2 = alpha * alpha
    with np.errstate(over="ignore"):  # huge actions give an infinite cost, rejected by callers
        if elementwise:
            s = w * a
            l = a2 * np.sum(np.cosh(s) - 1.0, axis=-1)
            la = a2 * np.sinh(s) * w
            n = a.shape[-1]
            laa = np.zeros(a.shape + (n,))
            laa[..., np.arange(n), np.arange(n)] = a2 * np.cosh(s) * w * w
        else:
            s = a @ w
            l = a2 * (np.cosh(s) - 1.0)
            la = (a2 * np.sinh(s))[..., None] * w
            laa = (a2 * np.cosh(s))[..., None, None] * np.outer(w, w)
    return l, la, laa


@dataclasses.dataclass(frozen=True)
class TorqueCost(CostTerm):
    """0.5 sum_i wu_i u_i^2 (GPS's CostAction)."""

    wu: np.ndarray | float = 1.0
    """Per-entry weights [dU] or a scalar."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        wu = np.broadcast_to(np.asarray(self.wu, dtype=float), u.shape[-1:])
        dU = u.shape[-1]
        out.l[...] = 0.5 * np.sum(wu * u * u, axis=-1)
        out.lu[..., :dU] = wu * u
        out.luu[..., :dU, :dU] = np.diag(wu)
        return out

    def minimum(self) -> float:
        """0 at u = 0 (weights >= 0)."""
        return checked_minimum(self.wu, "wu", 0.0)


@dataclasses.dataclass(frozen=True)
class CoshControlCost(CostTerm):
    """The seed paper's alpha^2 (cosh(wu'u) - 1) on u, with its exact Hessian.

    wu'u is a scalar, so the Hessian alpha^2 cosh(wu'u) wu wu' has rank one (the cost does not
    penalise controls orthogonal to wu). ``elementwise=True`` gives alpha^2 sum_i (cosh(wu_i
    u_i) - 1) instead, whose Hessian is diagonal and positive definite.
    """

    alpha: float = 1e-4
    """Scale; the cost is alpha^2 times the cosh term."""
    wu: np.ndarray | float = 1.0
    """Weights [dU] or a scalar."""
    elementwise: bool = False
    """Sum of per-entry cosh terms instead of the cosh of the weighted sum."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        wu = np.broadcast_to(np.asarray(self.wu, dtype=float), u.shape[-1:])
        l, la, laa = _cosh_parts(u, wu, self.alpha, self.elementwise)
        dU = u.shape[-1]
        out.l[...] = l
        out.lu[..., :dU] = la
        out.luu[..., :dU, :dU] = laa
        return out

    def minimum(self) -> float:
        """0 at u = 0 (cosh >= 1)."""
        return 0.0


@dataclasses.dataclass(frozen=True)
class DisturbancePenalty(CostTerm):
    """-gamma g(v): the adversary's penalty in the game's stage cost.

    ``quadratic``: g = 0.5 sum_i wv_i v_i^2. ``cosh``: g = alpha^2 (cosh(wv'v) - 1), or with
    ``elementwise`` alpha^2 sum_i (cosh(wv_i v_i) - 1). (The seed paper writes alpha^2 (cosh(wu'u)
    - gamma cosh(wv'v)); ours differs by the constant alpha^2 (gamma - 1), so g(0) = 0.) The
    non-elementwise cosh has a rank-one Hessian: for dV > 1 the adversary is then free along the
    directions orthogonal to wv, and Q_vv < 0 can only come from the dynamics.
    """

    gamma: float
    """Disturbance weight gamma > 0 (larger: weaker adversary)."""
    form: Literal["quadratic", "cosh"] = "quadratic"
    """Shape of g."""
    wv: np.ndarray | float = 1.0
    """Weights [dV] or a scalar."""
    alpha: float = 1.0
    """Scale of the cosh form (the penalty is gamma alpha^2 (...))."""
    elementwise: bool = True
    """cosh form only: per-entry cosh terms (diagonal Hessian) or the cosh of wv'v."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        vv, sl = _control_block(u, v, "v")
        wv = np.broadcast_to(np.asarray(self.wv, dtype=float), vv.shape[-1:])
        if self.form == "quadratic":
            g, gv, gvv = 0.5 * np.sum(wv * vv * vv, axis=-1), wv * vv, np.diag(wv)
        elif self.form == "cosh":
            g, gv, gvv = _cosh_parts(vv, wv, self.alpha, self.elementwise)
        else:
            raise ValueError(f"unknown form {self.form!r}")
        out.l[...] = -self.gamma * g
        out.lu[..., sl] = -self.gamma * gv
        out.luu[..., sl, sl] = -self.gamma * gvv
        return out
