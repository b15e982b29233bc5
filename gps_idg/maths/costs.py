"""Cost derivatives over whole trajectories, the cost-term interface, weighted sums of terms.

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
===============  ====================  ======================================================

Every term is a frozen dataclass called as ``term(x, u, v=None) -> CostDerivatives`` with
analytic first and second derivatives: the action terms (``action_costs``: control terms act on
u, ``DisturbancePenalty`` on v) and the state terms (``state_costs``: quadratic, smooth-abs and
end-effector distances). ``CostSum`` adds named, weighted terms; ``TrajectoryCost`` pairs a
running sum (steps 0..T-1) with a final sum at x_T. ``quadratic_form`` turns derivatives around a
trajectory into GPS's (Cm, cv).
"""

from __future__ import annotations

import abc
import dataclasses

import numpy as np

__all__ = [
    "CostDerivatives",
    "CostTerm",
    "CostSum",
    "TrajectoryCost",
    "zero_derivatives",
    "checked_minimum",
    "quadratic_form",
]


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


def zero_derivatives(x: np.ndarray, u: np.ndarray, v: np.ndarray | None) -> CostDerivatives:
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


def checked_minimum(w: np.ndarray | float, name: str, value: float) -> float:
    """``value`` (a term's minimum), after checking that its weights ``w`` are >= 0 (else a
    ValueError: the term has no lower bound)."""
    if np.any(np.asarray(w, dtype=float) < 0):
        raise ValueError(f"no lower bound with negative weights {name} = {w}")
    return value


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
        total = zero_derivatives(np.asarray(x, dtype=float), np.asarray(u, dtype=float),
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
