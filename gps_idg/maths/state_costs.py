"""Cost terms on the state: quadratic, smooth-abs and end-effector distances, GPS's norms.

Each is a ``CostTerm`` (``costs``, notation there): ``term(x, u, v=None) -> CostDerivatives``
with analytic derivatives w.r.t. x; the action derivatives are zero. The end-effector terms
measure points p(x) [..., T, P] with Jacobian J(x) = dp/dx [..., T, P, dX].

Ramps (end-effector terms), GPS semantics: a per-step multiplier on the point weights wp,
``constant`` 1, ``linear`` (t+1)/T, ``quadratic`` ((t+1)/T)^2, ``final_only`` 1 at t = T-1 and 0
elsewhere; then the last step's multiplier is multiplied by ``wp_final_multiplier``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import numpy as np

from gps_idg.maths.costs import CostTerm, checked_minimum, zero_derivatives

__all__ = [
    "StateQuadraticCost",
    "SmoothAbsStateCost",
    "StateEndEffectorCost",
    "FkEndEffectorCost",
    "ramp_multiplier",
    "norm_derivatives",
]

Ramp = Literal["constant", "linear", "quadratic", "final_only"]
Norm = Literal["log_l2", "l1_l2"]


def ramp_multiplier(ramp: Ramp, T: int, wp_final_multiplier: float = 1.0) -> np.ndarray:
    """Per-step weight multiplier [T] (module docstring; GPS's get_ramp_multiplier semantics)."""
    steps = (np.arange(T, dtype=float) + 1.0) / T
    if ramp == "constant":
        wpm = np.ones(T)
    elif ramp == "linear":
        wpm = steps
    elif ramp == "quadratic":
        wpm = steps**2
    elif ramp == "final_only":
        wpm = np.zeros(T)
        wpm[-1] = 1.0
    else:
        raise ValueError(f"unknown ramp {ramp!r}")
    wpm[-1] *= wp_final_multiplier
    return wpm


def norm_derivatives(
    d: np.ndarray, wp: np.ndarray, l1: float, l2: float, alpha: float, norm: Norm
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value and derivatives w.r.t. d of a GPS distance penalty, with r = sum_i wp_i d_i^2.

    ``log_l2``: 0.5 l2 r + 0.5 l1 log(alpha + r); ``l1_l2``: 0.5 l2 r + l1 sqrt(alpha + r).

    Args:
      d: distances [..., P]; wp: weights broadcastable to d (>= 0).
    Returns:
      (l [...], ld [..., P], ldd [..., P, P]).
    """
    wp = np.broadcast_to(wp, d.shape)
    r = np.sum(wp * d * d, axis=-1)
    if norm == "log_l2":
        a = alpha + r
        phi = 0.5 * l2 * r + 0.5 * l1 * np.log(a)
        dphi = 0.5 * l2 + 0.5 * l1 / a
        ddphi = -0.5 * l1 / a**2
    elif norm == "l1_l2":
        s = np.sqrt(alpha + r)
        phi = 0.5 * l2 * r + l1 * s
        dphi = 0.5 * l2 + 0.5 * l1 / s
        ddphi = -0.25 * l1 / s**3
    else:
        raise ValueError(f"unknown norm {norm!r}")
    g = 2.0 * wp * d  # dr / dd
    ld = dphi[..., None] * g
    ldd = (2.0 * dphi[..., None, None]) * (wp[..., None] * np.eye(d.shape[-1]))
    ldd = ldd + ddphi[..., None, None] * (g[..., :, None] * g[..., None, :])
    return phi, ld, ldd


def _selection(index, dX: int) -> np.ndarray:
    """Selection matrix [n, dX] of the state entries ``index`` (None: all)."""
    idx = np.arange(dX) if index is None else np.arange(dX)[np.asarray(index, dtype=int)]
    S = np.zeros((idx.size, dX))
    S[np.arange(idx.size), idx] = 1.0
    return S


@dataclasses.dataclass(frozen=True)
class StateQuadraticCost(CostTerm):
    """0.5 (x_s - target)' diag(wx) (x_s - target) on the selected state entries x_s."""

    target: np.ndarray
    """Target of the selected entries [n] (or [..., T, n])."""
    wx: np.ndarray | float = 1.0
    """Weights [n] or a scalar."""
    index: tuple[int, ...] | None = None
    """Which state entries (default: all)."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        S = _selection(self.index, x.shape[-1])
        d = x @ S.T - self.target
        wx = np.broadcast_to(np.asarray(self.wx, dtype=float), d.shape[-1:])
        out.l[...] = 0.5 * np.sum(wx * d * d, axis=-1)
        out.lx[...] = (wx * d) @ S
        out.lxx[...] = S.T @ np.diag(wx) @ S
        return out

    def minimum(self) -> float:
        """0 at the target (weights >= 0)."""
        return checked_minimum(self.wx, "wx", 0.0)


@dataclasses.dataclass(frozen=True)
class SmoothAbsStateCost(CostTerm):
    """The seed paper's smooth-abs sqrt(alpha + (x_s - target)' diag(wx) (x_s - target))."""

    target: np.ndarray
    """Target of the selected entries [n] (or [..., T, n])."""
    wx: np.ndarray | float = 1.0
    """Weights [n] or a scalar (the paper: [1, 1, 0.8] on the youBot pose)."""
    alpha: float = 1e-4
    """Smoothing constant (squared length scale of the quadratic region)."""
    index: tuple[int, ...] | None = None
    """Which state entries (default: all)."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        S = _selection(self.index, x.shape[-1])
        d = x @ S.T - self.target
        l, ld, ldd = norm_derivatives(d, np.asarray(self.wx, dtype=float), 1.0, 0.0, self.alpha,
                                      "l1_l2")
        out.l[...] = l
        out.lx[...] = ld @ S
        out.lxx[...] = S.T @ ldd @ S
        return out

    def minimum(self) -> float:
        """sqrt(alpha), at the target (weights >= 0)."""
        return checked_minimum(self.wx, "wx", float(np.sqrt(self.alpha)))


@dataclasses.dataclass(frozen=True)
class _EndEffectorBase(CostTerm):
    target: np.ndarray
    """Target points [P] (or [..., T, P])."""
    wp: np.ndarray | float = 1.0
    """Per-coordinate weights [P] or a scalar."""
    l1: float = 0.0
    """Weight of the log / sqrt part of the norm."""
    l2: float = 1.0
    """Weight of the squared part of the norm."""
    alpha: float = 1e-5
    """Constant inside the log / sqrt (squared metres)."""
    norm: Norm = "log_l2"
    """``log_l2`` (GPS's evallogl2term) or ``l1_l2`` (GPS's evall1l2term)."""
    ramp: Ramp = "constant"
    """Per-step multiplier on wp (module docstring)."""
    wp_final_multiplier: float = 1.0
    """Multiplier on the last step's weights, after the ramp."""

    def _weights(self, T: int, P: int) -> np.ndarray:
        wp = np.broadcast_to(np.asarray(self.wp, dtype=float), (P,))
        return ramp_multiplier(self.ramp, T, self.wp_final_multiplier)[:, None] * wp  # [T, P]

    def minimum(self) -> float:
        """The norm at zero distance, the same at every step whatever the ramp (r = 0):
        0.5 l1 log(alpha) (``log_l2``) or l1 sqrt(alpha) (``l1_l2``); l1, l2, wp >= 0."""
        if self.l1 < 0 or self.l2 < 0:
            raise ValueError(f"no lower bound with l1 = {self.l1}, l2 = {self.l2} (needs >= 0)")
        at_zero = 0.5 * self.l1 * np.log(self.alpha) if self.norm == "log_l2" else self.l1 * np.sqrt(self.alpha)
        return checked_minimum(self.wp, "wp", float(at_zero))


@dataclasses.dataclass(frozen=True)
class StateEndEffectorCost(_EndEffectorBase):
    """End-effector cost on points stored in the state (the peg's EE points), p = x[index].

    The Jacobian is a selection matrix, so the derivatives are exact.
    """

    index: tuple[int, ...] | None = None
    """State entries holding the points (P of them)."""

    def __call__(self, x, u, v=None):
        out = zero_derivatives(x, u, v)
        S = _selection(self.index, x.shape[-1])
        d = x @ S.T - self.target
        l, ld, ldd = norm_derivatives(d, self._weights(x.shape[-2], S.shape[0]), self.l1, self.l2,
                                      self.alpha, self.norm)
        out.l[...] = l
        out.lx[...] = ld @ S
        out.lxx[...] = S.T @ ldd @ S
        return out


@dataclasses.dataclass(frozen=True)
class FkEndEffectorCost(_EndEffectorBase):
    """End-effector cost through a points map: ``points(x) -> (p, J)`` or ``(p, J, H)``.

    p [..., T, P], J = dp/dx [..., T, P, dX], H = d2p/dx2 [..., T, P, dX, dX]. Without H the
    Hessian is the Gauss-Newton J' ldd J (GPS's choice; exact when p is linear in x).
    """

    points: Callable[[np.ndarray], tuple[np.ndarray, ...]] | None = None
    """The points map (forward kinematics with site Jacobians)."""

    def __call__(self, x, u, v=None):
        if self.points is None:
            raise ValueError("FkEndEffectorCost needs a points callable")
        out = zero_derivatives(x, u, v)
        pj = self.points(x)
        p, J = pj[0], pj[1]
        d = p - self.target
        l, ld, ldd = norm_derivatives(d, self._weights(x.shape[-2], p.shape[-1]), self.l1, self.l2,
                                      self.alpha, self.norm)
        Jt = np.swapaxes(J, -1, -2)
        out.l[...] = l
        out.lx[...] = (Jt @ ld[..., None])[..., 0]
        lxx = Jt @ ldd @ J
        if len(pj) > 2:
            lxx = lxx + np.einsum("...p,...pij->...ij", ld, pj[2])
        out.lxx[...] = lxx
        return out
