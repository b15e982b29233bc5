"""Cost terms with analytic first and second derivatives over whole trajectories.

Notation (batch axes ``...`` lead every array):

===============  ====================  ======================================================
symbol           shape                 meaning
===============  ====================  ======================================================
x                [..., T, dX]          states
u                [..., T, dU]          controls (minimiser)
v                [..., T, dV]          disturbance (maximiser); absent (None) outside the game
w = [u; v]       [..., T, dW]          the joint action, dW = dU + dV (dW = dU without v)
l                [..., T]              stage cost
lx, lxx          [..., T, dX], [..., T, dX, dX]
lu, luu, lux     [..., T, dW], [..., T, dW, dW], [..., T, dW, dX]
                                       derivatives w.r.t. the joint action w (``CostDerivatives``
                                       splits them into u and v blocks by index)
p(x), J(x)       [..., T, P], [..., T, P, dX]
                                       end-effector points and their Jacobian
===============  ====================  ======================================================

Every term is a frozen dataclass called as ``term(x, u, v=None) -> CostDerivatives``. Control
terms act on u; ``DisturbancePenalty`` acts on v. ``CostSum`` adds named, weighted terms;
``TrajectoryCost`` pairs a running sum (steps 0..T-1) with a final sum at x_T.
``quadratic_form`` turns derivatives around a trajectory into GPS's (Cm, cv).

Ramps (end-effector terms), GPS semantics: a per-step multiplier on the point weights wp,
``constant`` 1, ``linear`` (t+1)/T, ``quadratic`` ((t+1)/T)^2, ``final_only`` 1 at t = T-1 and 0
elsewhere; then the last step's multiplier is multiplied by ``wp_final_multiplier``.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Literal

import numpy as np

__all__ = [
    "CostDerivatives",
    "CostTerm",
    "TorqueCost",
    "CoshControlCost",
    "DisturbancePenalty",
    "StateQuadraticCost",
    "SmoothAbsStateCost",
    "StateEndEffectorCost",
    "FkEndEffectorCost",
    "CostSum",
    "TrajectoryCost",
    "ramp_multiplier",
    "norm_derivatives",
    "quadratic_form",
    "youbot_cost",
]

Ramp = Literal["constant", "linear", "quadratic", "final_only"]
Norm = Literal["log_l2", "l1_l2"]


@dataclasses.dataclass(frozen=True)
class CostDerivatives:
    """Stage cost and its derivatives w.r.t. x and the joint action w = [u; v].

    The last ``dV`` entries of the action are the disturbance v (dV = 0 outside the game). GPS
    uses the fields as they are; the game reads the u and v blocks through the properties.
    """

    l: np.ndarray
    """Cost [..., T]."""
    lx: np.ndarray
    """Gradient w.r.t. x [..., T, dX]."""
    lu: np.ndarray
    """Gradient w.r.t. the joint action w [..., T, dW]."""
    lxx: np.ndarray
    """Hessian w.r.t. x [..., T, dX, dX]."""
    luu: np.ndarray
    """Hessian w.r.t. w [..., T, dW, dW]."""
    lux: np.ndarray
    """Mixed Hessian d2l / dw dx [..., T, dW, dX]."""
    dV: int = 0
    """Number of trailing action entries that are the disturbance v."""

    @property
    def dU(self) -> int:
        """Size of the minimiser's control u."""
        return self.lu.shape[-1] - self.dV

    @property
    def lv(self) -> np.ndarray:
        """Gradient w.r.t. v [..., T, dV]."""
        return self.lu[..., self.dU :]

    @property
    def lvv(self) -> np.ndarray:
        """Hessian w.r.t. v [..., T, dV, dV]."""
        return self.luu[..., self.dU :, self.dU :]

    @property
    def lvx(self) -> np.ndarray:
        """Mixed Hessian d2l / dv dx [..., T, dV, dX]."""
        return self.lux[..., self.dU :, :]

    @property
    def lvu(self) -> np.ndarray:
        """Mixed Hessian d2l / dv du [..., T, dV, dU]."""
        return self.luu[..., self.dU :, : self.dU]

    def minimiser(self) -> CostDerivatives:
        """The same derivatives restricted to (x, u): the v blocks dropped, dV = 0."""
        n = self.dU
        return CostDerivatives(self.l, self.lx, self.lu[..., :n], self.lxx, self.luu[..., :n, :n],
                               self.lux[..., :n, :], 0)

    def scaled(self, weight: float) -> CostDerivatives:
        """weight * (this cost)."""
        return CostDerivatives(weight * self.l, weight * self.lx, weight * self.lu,
                               weight * self.lxx, weight * self.luu, weight * self.lux, self.dV)

    def __add__(self, other: CostDerivatives) -> CostDerivatives:
        if self.dV != other.dV:
            raise ValueError(f"cannot add derivatives with dV = {self.dV} and {other.dV}")
        return CostDerivatives(self.l + other.l, self.lx + other.lx, self.lu + other.lu,
                               self.lxx + other.lxx, self.luu + other.luu, self.lux + other.lux,
                               self.dV)

    @property
    def final(self) -> CostDerivatives:
        """The last time step with the time axis dropped (l [...], lx [..., dX], ...)."""
        return CostDerivatives(self.l[..., -1], self.lx[..., -1, :], self.lu[..., -1, :],
                               self.lxx[..., -1, :, :], self.luu[..., -1, :, :],
                               self.lux[..., -1, :, :], self.dV)


def _zeros(x: np.ndarray, u: np.ndarray, v: np.ndarray | None) -> CostDerivatives:
    """Zero derivatives shaped for (x, u, v)."""
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], () if v is None else v.shape[:-1])
    dX = x.shape[-1]
    dV = 0 if v is None else v.shape[-1]
    dW = u.shape[-1] + dV
    return CostDerivatives(
        l=np.zeros(lead), lx=np.zeros(lead + (dX,)), lu=np.zeros(lead + (dW,)),
        lxx=np.zeros(lead + (dX, dX)), luu=np.zeros(lead + (dW, dW)), lux=np.zeros(lead + (dW, dX)),
        dV=dV,
    )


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


class CostTerm(abc.ABC):
    """Base of cost terms: ``term(x, u, v=None) -> CostDerivatives`` (module notation)."""

    @abc.abstractmethod
    def __call__(
        self, x: np.ndarray, u: np.ndarray, v: np.ndarray | None = None
    ) -> CostDerivatives:
        """Cost and derivatives of x [..., T, dX], u [..., T, dU], v [..., T, dV] or None."""

    def minimum(self) -> float:
        """The infimum of the stage cost over all (x, u), the same at every step: the floor of a
        cost ratio (docs/robustness.md). Terms with no known lower bound raise ValueError."""
        raise ValueError(f"{type(self).__name__} has no known lower bound")


def _nonnegative_weights(w: np.ndarray | float, name: str, value: float) -> float:
    """``value`` (a term's minimum), after checking that its weights ``w`` are >= 0."""
    if np.any(np.asarray(w, dtype=float) < 0):
        raise ValueError(f"no lower bound with negative weights {name} = {w}")
    return value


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
        out = _zeros(x, u, v)
        wu = np.broadcast_to(np.asarray(self.wu, dtype=float), u.shape[-1:])
        dU = u.shape[-1]
        out.l[...] = 0.5 * np.sum(wu * u * u, axis=-1)
        out.lu[..., :dU] = wu * u
        out.luu[..., :dU, :dU] = np.diag(wu)
        return out

    def minimum(self) -> float:
        """0 at u = 0 (weights >= 0)."""
        return _nonnegative_weights(self.wu, "wu", 0.0)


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
        out = _zeros(x, u, v)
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
        out = _zeros(x, u, v)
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
        out = _zeros(x, u, v)
        S = _selection(self.index, x.shape[-1])
        d = x @ S.T - self.target
        wx = np.broadcast_to(np.asarray(self.wx, dtype=float), d.shape[-1:])
        out.l[...] = 0.5 * np.sum(wx * d * d, axis=-1)
        out.lx[...] = (wx * d) @ S
        out.lxx[...] = S.T @ np.diag(wx) @ S
        return out

    def minimum(self) -> float:
        """0 at the target (weights >= 0)."""
        return _nonnegative_weights(self.wx, "wx", 0.0)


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
        out = _zeros(x, u, v)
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
        return _nonnegative_weights(self.wx, "wx", float(np.sqrt(self.alpha)))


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
        return _nonnegative_weights(self.wp, "wp", float(at_zero))


@dataclasses.dataclass(frozen=True)
class StateEndEffectorCost(_EndEffectorBase):
    """End-effector cost on points stored in the state (the peg's EE points), p = x[index].

    The Jacobian is a selection matrix, so the derivatives are exact.
    """

    index: tuple[int, ...] | None = None
    """State entries holding the points (P of them)."""

    def __call__(self, x, u, v=None):
        out = _zeros(x, u, v)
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
        out = _zeros(x, u, v)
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


@dataclasses.dataclass(frozen=True, init=False)
class CostSum:
    """Named weighted sum of terms: ``CostSum(("torque", TorqueCost(1.0), 1e-3), ...)``."""

    terms: tuple[tuple[str, CostTerm, float], ...]
    """(name, term, weight) triples."""

    def __init__(self, *terms: tuple[str, CostTerm, float]):
        terms = tuple((str(n), t, float(w)) for n, t, w in terms)
        names = [n for n, _, _ in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate term names in {names}")
        for n, t, _ in terms:
            if not isinstance(t, CostTerm):
                raise TypeError(f"term {n!r} is not a CostTerm: {t!r}")
        object.__setattr__(self, "terms", terms)

    @property
    def names(self) -> tuple[str, ...]:
        """Term names in order."""
        return tuple(n for n, _, _ in self.terms)

    def __call__(self, x, u, v=None) -> CostDerivatives:
        """Sum of weight * term(x, u, v) (zero derivatives for an empty sum)."""
        total = _zeros(np.asarray(x, dtype=float), np.asarray(u, dtype=float),
                       None if v is None else np.asarray(v, dtype=float))
        for _, term, weight in self.terms:
            total = total + term(x, u, v).scaled(weight)
        return total

    def values(self, x, u, v=None) -> dict[str, np.ndarray]:
        """Each weighted term's cost [..., T], by name (for logging)."""
        return {name: weight * term(x, u, v).l for name, term, weight in self.terms}

    def minimum(self) -> float:
        """Sum of weight * term.minimum() (weights >= 0): a lower bound of the stage cost, exact
        when every term reaches its minimum at once (zero distance and zero action)."""
        for name, _, weight in self.terms:
            if weight < 0:
                raise ValueError(f"term {name!r} has a negative weight {weight}: no lower bound")
        return float(sum(weight * term.minimum() for _, term, weight in self.terms))


@dataclasses.dataclass(frozen=True)
class TrajectoryCost:
    """Running cost at steps 0..T-1 plus a final cost at x_T (final terms see no action)."""

    running: CostSum
    """Stage cost l_t(x_t, u_t, v_t)."""
    final: CostSum = dataclasses.field(default_factory=CostSum)
    """Final cost l_T(x_T); its terms are called with an empty action."""

    def __call__(self, xs, us, vs=None) -> tuple[CostDerivatives, CostDerivatives]:
        """(running derivatives [..., T], final derivatives [...] w.r.t. x_T).

        Args:
          xs [..., T+1, dX], us [..., T, dU], vs [..., T, dV] or None.
        """
        xs = np.asarray(xs, dtype=float)
        us = np.asarray(us, dtype=float)
        run = self.running(xs[..., :-1, :], us, vs)
        xT = xs[..., -1:, :]
        fin = self.final(xT, np.zeros(xT.shape[:-1] + (0,))).final
        return run, fin

    def total(self, xs, us, vs=None) -> np.ndarray:
        """Total cost [...] of trajectories."""
        xs = np.asarray(xs, dtype=float)
        xT = xs[..., -1:, :]
        return (self.running(xs[..., :-1, :], us, vs).l.sum(-1)
                + self.final(xT, np.zeros(xT.shape[:-1] + (0,))).l[..., 0])

    def minimum(self, T: int) -> float:
        """A lower bound of the total cost of T steps: T running minima plus the final one."""
        return float(T * self.running.minimum() + self.final.minimum())


def quadratic_form(
    d: CostDerivatives, x: np.ndarray, u: np.ndarray, v: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """GPS's quadratic cost around a trajectory: (Cm [..., T, dXW, dXW], cv [..., T, dXW]).

    Cm = [[lxx, lux'], [lux, luu]], cv = [lx; lu] - Cm [x; u; v], so that
    0.5 z' Cm z + z' cv equals the second-order expansion of l about [x; u; v] up to a constant.
    """
    z = np.concatenate([x, u] + ([] if v is None else [v]), axis=-1)
    lux = d.lux
    top = np.concatenate([d.lxx, np.swapaxes(lux, -1, -2)], axis=-1)
    bottom = np.concatenate([lux, d.luu], axis=-1)
    Cm = np.concatenate([top, bottom], axis=-2)
    cv = np.concatenate([d.lx, d.lu], axis=-1) - (Cm @ z[..., None])[..., 0]
    return Cm, cv


YOUBOT_POSE_WEIGHTS = np.array([1.0, 1.0, 0.8])  # wx on (x, y, theta), the seed paper's
YOUBOT_POSE_ALPHA = 1e-4  # (m^2) smooth-abs constant, the seed paper's
YOUBOT_CONTROL_SCALE = 0.1  # (cost per step) alpha_u^2 of the cosh control cost; paper: 1e-8
YOUBOT_DISTURBANCE_SCALE = 1.0  # (cost per step) alpha_v^2 of the cosh disturbance penalty


def youbot_cost(
    goal_pose: np.ndarray,
    gamma: float | None = None,
    *,
    control_scale: float = YOUBOT_CONTROL_SCALE,
    disturbance_scale: float = YOUBOT_DISTURBANCE_SCALE,
) -> TrajectoryCost:
    """The seed paper's youBot cost, scaled for our model (docs/idg.md, "youBot costs").

    Running cost: sqrt(1e-4 + (q - q*)' diag([1, 1, 0.8]) (q - q*)) on the pose q = x[0:3],
    plus control_scale * sum_i (cosh(u_i) - 1), and for the game
    - gamma * disturbance_scale * sum_i (cosh(v_i) - 1). No final cost.

    Differences from the paper, and why: the cosh terms are per wheel (elementwise), because
    cosh(wu'u) with wu = [1, 1, 1, 1] has a rank-one Hessian and leaves the wheel-torque null
    space of B(theta)^T (u = [1, -1, 1, -1]) with zero curvature, so Q_uu is singular there; the
    scale alpha^2 = 1e-8 of the paper makes the control cost negligible against the distance
    summed over 150 steps, so it is 0.1 here (torques then stay near the +-2 N m bound); and the
    disturbance penalty has its own scale (1.0) so that gamma = 1.5 lies above the critical
    gamma of the linearised game around the iLQG solution (about 0.2-0.3; with the control's
    0.1 scale it would be about 2-3).

    Args:
      goal_pose: (x*, y*, theta*) [3] (m, m, rad).
      gamma: disturbance weight, or None for the one-player (iLQG) cost.
      control_scale, disturbance_scale: alpha_u^2 and alpha_v^2.
    """
    terms = [
        ("pose", SmoothAbsStateCost(np.asarray(goal_pose, dtype=float), YOUBOT_POSE_WEIGHTS,
                                    YOUBOT_POSE_ALPHA, (0, 1, 2)), 1.0),
        ("control", CoshControlCost(np.sqrt(control_scale), 1.0, elementwise=True), 1.0),
    ]
    if gamma is not None:
        terms.append(("disturbance", DisturbancePenalty(gamma, "cosh", 1.0,
                                                        np.sqrt(disturbance_scale), True), 1.0))
    return TrajectoryCost(CostSum(*terms))
