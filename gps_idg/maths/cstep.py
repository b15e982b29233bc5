"""The KL-constrained C-step of GPS: LQR with a KL bound to a reference controller, dual search on eta.

For each condition (batch entry) solve

    min_p  E_p[ sum_t c(x_t, u_t) ]   s.t.   sum_t E_p[ KL(p(u_t|x_t) || pbar(u_t|x_t)) ] <= epsilon

over linear-Gaussian controllers p under the fitted linear-Gaussian dynamics, where pbar is the
previous controller (trajectory optimisation) or the linearised global policy (MDGPS). With the
Lagrange multiplier eta the Lagrangian, divided by eta, is an LQR problem with the augmented cost
(GPS's ``compute_costs`` convention, with omega the optional maximum-entropy weight, 0 by default)

    Cm~ = (Cm + eta PKLm) / (eta + omega),     cv~ = (cv + eta PKLv) / (eta + omega),

    PKLm = [[K' P K, -K' P], [-P K, P]],       PKLv = [K' P k, -P k]

(K, k, P = inv(pol_covar) of pbar; this is -log pbar(u|x) up to a constant), and the
maximum-entropy solution: the LQR gains of the augmented cost and pol_covar = inv(Q~_uu). The dual
search moves eta until the KL of the new trajectory distribution to pbar, under the new
controller's own marginals (``lqr.forward_gaussian``, ``lqr.traj_kl``), is within 10% of epsilon.
docs/gps.md gives the derivation and the rules as implemented.

Notation: batch axes ``...`` (usually [M] conditions); T steps; dX, dU; dXU = dX + dU.
This module is pure numpy: arrays in, frozen dataclasses out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from gps_idg.maths import lqr
from gps_idg.errors import require
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = [
    "CStepConfig",
    "CStepResult",
    "ConditionStepError",
    "NonPositiveDefiniteError",
    "StepSizeConfig",
    "kl_epsilon",
    "kl_augmented_cost",
    "kl_constrained_step",
    "estimate_cost",
    "laplace_cost",
    "step_improvements",
    "new_step_mult",
    "affine_substitution",
]


@dataclass(frozen=True)
class CStepConfig:
    """Settings of the dual search on eta (GPS's ``TrajOptLQRPython`` values)."""

    min_eta: float = 1e-8
    """Smallest eta tried; a KL below epsilon there is accepted (the constraint is inactive)."""
    max_eta: float = 1e16
    """Largest eta; raising eta past it to make Q_uu positive definite is an error."""
    del0: float = 1e-4
    """First increment of eta when Q_uu is not positive definite (doubles on each failure)."""
    tolerance: float = 0.1
    """Converged when |KL - epsilon| < tolerance * epsilon."""
    max_iterations: int = 50
    """Most dual-search iterations per condition."""
    max_ent_weight: float = 0.0
    """omega: weight of an extra entropy bonus (GPS's ``max_ent_traj``); 0 is the plain C-step."""

    def __post_init__(self) -> None:
        require(self.min_eta > 0, "min_eta", f"must be > 0, got {self.min_eta}")
        require(self.max_eta > self.min_eta, "max_eta",
                f"must be > min_eta ({self.min_eta}), got {self.max_eta}")
        require(self.del0 > 0, "del0", f"must be > 0, got {self.del0}")
        require(0 < self.tolerance < 1, "tolerance", f"must lie in (0, 1), got {self.tolerance}")
        require(self.max_iterations >= 1, "max_iterations", f"must be >= 1, got {self.max_iterations}")
        require(self.max_ent_weight >= 0, "max_ent_weight", f"must be >= 0, got {self.max_ent_weight}")


@dataclass(frozen=True, eq=False)
class CStepResult:
    """Result of ``kl_constrained_step``; arrays lead with the batch axes ``...`` of the inputs."""

    policy: LinearGaussianPolicy
    """The new controller (K [..., T, dU, dX], k, pol_covar = inv(Q~_uu))."""
    eta: np.ndarray
    """[...] the final Lagrange multiplier (warm start of the next C-step)."""
    kl: np.ndarray
    """[...] sum over t of the KL of the new trajectory distribution to the reference."""
    epsilon: np.ndarray
    """[...] the KL bound used."""
    iterations: np.ndarray
    """[...] int: backward/forward passes of the dual search (PD retries not counted)."""
    converged: np.ndarray
    """[...] bool: |KL - epsilon| < tolerance * epsilon, or the constraint is inactive. False when
    the KL stayed above epsilon at max_eta or max_iterations ran out (the last iterate is
    returned)."""
    inactive: np.ndarray
    """[...] bool: accepted with KL < epsilon at the smallest admissible eta (min_eta, or the
    smallest eta found with Q~_uu positive definite)."""
    mu: np.ndarray
    """[..., T, dXU] state-action means of the new controller under the fitted dynamics."""
    sigma: np.ndarray
    """[..., T, dXU, dXU] state-action covariances of the new controller under the fitted dynamics."""


class ConditionStepError(ValueError):
    """A C-step that failed for one condition (flat batch index) at an eta; picklable across
    worker processes. Subclasses say what failed in `describe`."""

    def __init__(self, condition: int, eta: float):
        self.condition = condition
        self.eta = eta
        super().__init__(self.describe(condition, eta))

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return f"C-step failed for condition {condition} at eta = {eta:.3g}"

    def __reduce__(self):
        return (type(self), (self.condition, self.eta))


class NonPositiveDefiniteError(ConditionStepError):
    """Q~_uu stayed non positive definite for every eta up to the bound."""

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return (f"C-step: Q_uu is not positive definite for condition {condition} even at "
                f"eta = {eta:.3g} (the bound max_eta is reached); check that the fitted dynamics "
                "and the cost are reasonably well conditioned")


@dataclass(frozen=True)
class StepSizeConfig:
    """The step-size rule on predicted versus actual improvement (GPS's ``_set_new_mult``)."""

    min_mult: float = 0.1
    """Lower clip of the multiplicative change of step_mult per iteration."""
    max_mult: float = 5.0
    """Upper clip of the multiplicative change of step_mult per iteration."""
    min_step_mult: float = 0.5
    """Lower bound on step_mult (peg-insertion value)."""
    max_step_mult: float = 3.0
    """Upper bound on step_mult (peg-insertion value)."""
    rule: Literal["mean", "per_condition"] = "mean"
    """`mean`: predicted and actual improvements averaged over conditions and one multiplier
    for all (MDGPS's `_stepadjust`); `per_condition`: each condition from its own improvements."""

    def __post_init__(self) -> None:
        require(self.min_mult > 0, "min_mult", f"must be > 0, got {self.min_mult}")
        require(self.min_mult <= self.max_mult, "min_mult",
                f"must be <= max_mult ({self.max_mult}), got {self.min_mult}")
        require(self.min_step_mult > 0, "min_step_mult", f"must be > 0, got {self.min_step_mult}")
        require(self.min_step_mult <= self.max_step_mult, "min_step_mult",
                f"must be <= max_step_mult ({self.max_step_mult}), got {self.min_step_mult}")
        require(self.rule in ("mean", "per_condition"), "rule",
                f"must be 'mean' or 'per_condition', got {self.rule!r}")


def kl_epsilon(kl_step: float, step_mult: np.ndarray | float, T: int) -> np.ndarray:
    """The KL bound of one C-step over a whole trajectory: epsilon = kl_step * step_mult * T."""
    return np.asarray(kl_step * np.asarray(step_mult, dtype=np.float64) * T)


def _controller_arrays(c: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, k, precision) of a controller object with K, k and inv_pol_covar or pol_covar."""
    K = np.asarray(c.K, dtype=np.float64)
    k = np.asarray(c.k, dtype=np.float64)
    P = getattr(c, "inv_pol_covar", None)
    if P is None:
        P = np.linalg.inv(np.asarray(c.pol_covar, dtype=np.float64))
    P = np.asarray(P, dtype=np.float64)
    return K, k, lqr.sym(P)


def _kl_terms(K: np.ndarray, k: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PKLm [..., T, dXU, dXU], PKLv [..., T, dXU]: the quadratic form of -log N(u; Kx + k, P^-1)."""
    PK = P @ K  # [..., T, dU, dX]
    KtPK = np.swapaxes(K, -1, -2) @ PK
    top = np.concatenate([KtPK, -np.swapaxes(PK, -1, -2)], axis=-1)
    bottom = np.concatenate([-PK, P], axis=-1)
    PKLm = np.concatenate([top, bottom], axis=-2)
    Pk = np.einsum("...ij,...j->...i", P, k)
    PKLv = np.concatenate([np.einsum("...ji,...j->...i", K, Pk), -Pk], axis=-1)
    return PKLm, PKLv


def kl_augmented_cost(
    Cm: np.ndarray, cv: np.ndarray, reference: Any, eta: np.ndarray, max_ent_weight: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The C-step cost for a given eta: ((Cm, cv) + eta (PKLm, PKLv)) / (eta + omega).

    Args:
        Cm, cv: quadratic cost [..., T, dXU, dXU], [..., T, dXU].
        reference: pbar, an object with K [..., T, dU, dX], k, and inv_pol_covar or pol_covar.
        eta: [...] Lagrange multipliers.
        max_ent_weight: omega.

    Returns:
        (fCm [..., T, dXU, dXU], fcv [..., T, dXU]).
    """
    K, k, P = _controller_arrays(reference)
    PKLm, PKLv = _kl_terms(K, k, P)
    eta = np.asarray(eta, dtype=np.float64)
    denom = eta + max_ent_weight
    fCm = (Cm + eta[..., None, None, None] * PKLm) / denom[..., None, None, None]
    fcv = (cv + eta[..., None, None] * PKLv) / denom[..., None, None]
    return fCm, fcv


def _relative_coordinates(
    K: np.ndarray, k: np.ndarray, Fm: np.ndarray, fv: np.ndarray, Cm: np.ndarray, cv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dynamics and cost in the coordinates [x; du] with u = K x + k + du (the reference's action).

    With z = [x; u] = Tm [x; du] + c0, Tm = [[I, 0], [K, I]], c0 = [0; k]:
    Fm' = Fm Tm, fv' = fv + Fm c0, Cm' = Tm' Cm Tm, cv' = Tm' (cv + Cm c0). In these coordinates
    -log pbar(u|x) is 0.5 du' P du: the KL term has no x block, so the backward pass never
    subtracts the large, nearly equal x-blocks K'PK of a confident reference (which at large eta
    cancel to round-off and can break positive definiteness further back in time).
    """
    dU, dX = K.shape[-2:]
    dXU = dX + dU
    Tm = np.zeros(K.shape[:-2] + (dXU, dXU))
    Tm[..., :dX, :dX] = np.eye(dX)
    Tm[..., dX:, dX:] = np.eye(dU)
    Tm[..., dX:, :dX] = K
    c0 = np.concatenate([np.zeros(k.shape[:-1] + (dX,)), k], axis=-1)
    Fm_r, fv_r, Cm_r, cv_r, _ = affine_substitution(Tm, c0, Fm, fv, Cm, cv)
    return Fm_r, fv_r, lqr.sym(Cm_r), cv_r


def affine_substitution(
    Tm: np.ndarray, c0: np.ndarray, Fm: np.ndarray, fv: np.ndarray, Cm: np.ndarray, cv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linear dynamics and a quadratic cost in new variables y, where z = Tm y + c0.

    x' = Fm z + fv and 0.5 z'Cm z + z'cv become x' = (Fm Tm) y + (fv + Fm c0) and
    0.5 y'(Tm'Cm Tm) y + y'Tm'(cv + Cm c0) + const; the last output, Cm c0, gives that constant
    (c0'cv + 0.5 c0'Cm c0) to callers that track it.
    """
    Tt = np.swapaxes(Tm, -1, -2)
    Cc0 = np.einsum("...ij,...j->...i", Cm, c0)
    return Fm @ Tm, fv + np.einsum("...ij,...j->...i", Fm, c0), Tt @ Cm @ Tm, \
        np.einsum("...ij,...j->...i", Tt, cv + Cc0), Cc0


def _precision_to_covar(chol_prec: np.ndarray) -> np.ndarray:
    """inv(L L') from the lower Cholesky factor L of a precision, batched."""
    eye = np.broadcast_to(np.eye(chol_prec.shape[-1]), chol_prec.shape)
    linv = np.linalg.solve(chol_prec, eye)
    return lqr.sym(np.swapaxes(linv, -1, -2) @ linv)


def kl_constrained_step(
    dynamics: Any,
    Cm: np.ndarray,
    cv: np.ndarray,
    reference: Any,
    epsilon: np.ndarray | float,
    eta0: np.ndarray | float = 1.0,
    config: CStepConfig = CStepConfig(),
) -> CStepResult:
    """KL-constrained LQR step with the dual search on eta, vectorised over the batch axes.

    Each batch entry (condition) keeps its own bracket [lo, hi] (initially [min_eta, max_eta])
    and stops on its own. Per iteration, for the entries still searching:

    1. backward pass (``lqr.lqr_backward``) on the augmented cost at eta; where Q~_uu is not
       positive definite, eta <- eta_start + delta with delta = del0, 2 del0, 4 del0, ... until it
       is (``NonPositiveDefiniteError`` once eta reaches max_eta);
    2. new controller K, k, pol_covar = inv(Q~_uu); its marginals under the dynamics
       (``lqr.forward_gaussian``) and KL = sum_t ``lqr.traj_kl``(new, reference);
    3. stop when |KL - epsilon| < tolerance * epsilon; accept (``inactive``) when KL < epsilon at
       min_eta or at an eta that had to be raised for positive definiteness; give up
       (not converged) when KL > epsilon at max_eta;
    4. else KL < epsilon (eta too big): hi = eta, eta = max(sqrt(lo hi), 0.1 hi);
       KL > epsilon (eta too small): lo = eta, eta = min(sqrt(lo hi), 10 lo). So eta moves by
       10x until the bracket closes, then by geometric bisection; an unbracketed step that would
       pass min_eta (max_eta) lands on it.

    Args:
        dynamics: object with Fm [..., T, dX, dXU], fv [..., T, dX], dyn_covar [..., T, dX, dX],
            x0mu [..., dX], x0sigma [..., dX, dX] (``dynamics.LinearGaussianDynamics``).
        Cm, cv: quadratic cost around the samples [..., T, dXU, dXU], [..., T, dXU] (only the
            symmetric part of Cm enters, as in ``lqr.lqr_backward``).
        reference: pbar with K [..., T, dU, dX], k [..., T, dU], and inv_pol_covar or pol_covar
            [..., T, dU, dU]: the previous controller (trajectory optimisation) or the linearised
            global policy (MDGPS), e.g. a ``LinearGaussianPolicy``.
        epsilon: [...] (or scalar) KL bounds, ``kl_epsilon(kl_step, step_mult, T)``.
        eta0: [...] (or scalar) starting eta, usually the previous iteration's.
        config: dual-search settings.

    Returns:
        CStepResult.

    Raises:
        NonPositiveDefiniteError: naming the condition (flat batch index) and eta.
        ValueError: on non-finite dynamics or cost (naming the array and the condition), on
            epsilon <= 0, or on inconsistent shapes.
    """
    Fm = np.asarray(dynamics.Fm, dtype=np.float64)
    fv = np.asarray(dynamics.fv, dtype=np.float64)
    dyn_covar = np.asarray(dynamics.dyn_covar, dtype=np.float64)
    x0mu = np.asarray(dynamics.x0mu, dtype=np.float64)
    x0sigma = np.asarray(dynamics.x0sigma, dtype=np.float64)
    lead, (T, dX, dXU) = Fm.shape[:-3], Fm.shape[-3:]
    dU = dXU - dX
    B = int(np.prod(lead, dtype=int))
    Kr, kr, Pr = _controller_arrays(reference)
    if Kr.shape != lead + (T, dU, dX):
        raise ValueError(f"reference K must be {lead + (T, dU, dX)}, got {Kr.shape}")
    Cm = np.asarray(Cm, dtype=np.float64)
    cv = np.asarray(cv, dtype=np.float64)
    if Cm.shape != lead + (T, dXU, dXU) or cv.shape != lead + (T, dXU):
        raise ValueError(
            f"Cm, cv must be {lead + (T, dXU, dXU)}, {lead + (T, dXU)}; got {Cm.shape}, {cv.shape}"
        )

    def flat(a: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(a, lead + tail).reshape((B,) + tail)

    Fm, fv, dyn_covar = flat(Fm, (T, dX, dXU)), flat(fv, (T, dX)), flat(dyn_covar, (T, dX, dX))
    x0mu, x0sigma = flat(x0mu, (dX,)), flat(x0sigma, (dX, dX))
    Cm, cv = flat(lqr.sym(Cm), (T, dXU, dXU)), flat(cv, (T, dXU))  # only sym(Cm) is the cost
    Kr, kr, Pr = flat(Kr, (T, dU, dX)), flat(kr, (T, dU)), flat(Pr, (T, dU, dU))
    for name, a in (("Fm", Fm), ("fv", fv), ("dyn_covar", dyn_covar), ("x0mu", x0mu),
                    ("x0sigma", x0sigma), ("Cm", Cm), ("cv", cv)):
        bad = ~np.isfinite(a.reshape(B, -1)).all(axis=1)
        if bad.any():
            raise ValueError(f"C-step: {name} is not finite for condition {int(np.flatnonzero(bad)[0])}")
    # The backward passes run relative to the reference (u = Kr x + kr + du), where the KL term is
    # 0.5 du' Pr du; the gains are mapped back to absolute coordinates afterwards.
    Fm_r, fv_r, Cm_r, cv_r = _relative_coordinates(Kr, kr, Fm, fv, Cm, cv)
    PKLm = np.zeros((B, T, dXU, dXU))
    PKLm[..., dX:, dX:] = Pr
    eps = flat(np.asarray(epsilon, dtype=np.float64), ()).copy()
    if np.any(eps <= 0):
        raise ValueError(f"epsilon must be positive, got {eps}")
    eta = np.clip(flat(np.asarray(eta0, dtype=np.float64), ()).copy(), config.min_eta, config.max_eta)
    omega = config.max_ent_weight

    def backward(idx: np.ndarray, eta_req: np.ndarray):
        """Backward passes for entries idx at eta_req, raising eta where Q~_uu is not PD."""
        eta_i = eta_req.copy()
        delta = np.full(idx.shape, config.del0)
        raised = np.zeros(idx.shape, dtype=bool)
        K = np.empty((idx.size, T, dU, dX))
        k = np.empty((idx.size, T, dU))
        chol = np.empty((idx.size, T, dU, dU))
        todo = np.arange(idx.size)
        while True:
            sub = idx[todo]
            e = eta_i[todo][:, None, None, None]
            fCm = (Cm_r[sub] + e * PKLm[sub]) / (e + omega)
            fcv = cv_r[sub] / (e[..., 0] + omega)
            res = lqr.lqr_backward(Fm_r[sub], fv_r[sub], fCm, fcv)
            ok = res.pd_ok
            good = todo[ok]
            K[good] = Kr[idx[good]] + res.K[ok]
            k[good] = kr[idx[good]] + res.k[ok]
            chol[good] = res.Quu_chol[ok]
            todo = todo[~ok]
            if todo.size == 0:
                return K, k, chol, eta_i, raised
            eta_i[todo] = eta_req[todo] + delta[todo]
            delta[todo] *= 2.0
            raised[todo] = True
            over = todo[eta_i[todo] >= config.max_eta]
            if over.size:
                raise NonPositiveDefiniteError(int(idx[over[0]]), float(eta_i[over[0]]))

    lo = np.full(B, config.min_eta)
    hi = np.full(B, config.max_eta)
    done = np.zeros(B, dtype=bool)
    converged = np.zeros(B, dtype=bool)
    inactive = np.zeros(B, dtype=bool)
    iterations = np.zeros(B, dtype=int)
    kl = np.full(B, np.nan)
    K_out = np.empty((B, T, dU, dX))
    k_out = np.empty((B, T, dU))
    S_out = np.empty((B, T, dU, dU))
    mu_out = np.empty((B, T, dXU))
    sigma_out = np.empty((B, T, dXU, dXU))
    rtol = 1e-12

    for _ in range(config.max_iterations):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        K, k, chol, eta_used, raised = backward(idx, eta[idx])
        S = _precision_to_covar(chol)
        mu, sigma = lqr.forward_gaussian(
            K, k, S, Fm[idx], fv[idx], dyn_covar[idx], x0mu[idx], x0sigma[idx]
        )
        new = lqr.LinearGaussianGains(K=K, k=k, inv_pol_covar=chol @ np.swapaxes(chol, -1, -2))
        ref = lqr.LinearGaussianGains(K=Kr[idx], k=kr[idx], inv_pol_covar=Pr[idx])
        kl_i = lqr.traj_kl(new, ref, mu, sigma).sum(axis=-1)
        K_out[idx], k_out[idx], S_out[idx] = K, k, S
        mu_out[idx], sigma_out[idx] = mu, sigma
        kl[idx] = kl_i
        eta[idx] = eta_used
        iterations[idx] += 1

        con = kl_i - eps[idx]
        ok = np.abs(con) < config.tolerance * eps[idx]
        small = con < 0  # eta too big
        at_min = eta_used <= config.min_eta * (1 + rtol)
        at_max = eta_used >= config.max_eta * (1 - rtol)
        inact = ~ok & small & (at_min | raised)
        stuck = ~ok & ~small & at_max
        finished = ok | inact | stuck
        converged[idx[ok | inact]] = True
        inactive[idx[inact]] = True
        done[idx[finished]] = True

        lo_i, hi_i = lo[idx], hi[idx]
        hi_i = np.where(small, eta_used, hi_i)
        lo_i = np.where(small, lo_i, eta_used)
        geom = np.sqrt(lo_i * hi_i)
        down = np.maximum(geom, 0.1 * hi_i)
        down = np.where((lo_i <= config.min_eta) & (0.1 * hi_i <= config.min_eta), config.min_eta, down)
        up = np.minimum(geom, 10.0 * lo_i)
        up = np.where((hi_i >= config.max_eta) & (10.0 * lo_i >= config.max_eta), config.max_eta, up)
        new_eta = np.where(small, down, up)
        keep = ~finished
        lo[idx[keep]], hi[idx[keep]] = lo_i[keep], hi_i[keep]
        eta[idx[keep]] = new_eta[keep]

    def unflat(a: np.ndarray) -> np.ndarray:
        return a.reshape(lead + a.shape[1:])

    return CStepResult(
        policy=LinearGaussianPolicy(unflat(K_out), unflat(k_out), unflat(S_out)),
        eta=unflat(eta),
        kl=unflat(kl),
        epsilon=unflat(eps),
        iterations=unflat(iterations),
        converged=unflat(converged),
        inactive=unflat(inactive),
        mu=unflat(mu_out),
        sigma=unflat(sigma_out),
    )


# ---------------------------------------------------------------------- cost estimates, step size
def estimate_cost(
    Cm: np.ndarray, cv: np.ndarray, mu: np.ndarray, sigma: np.ndarray, cc: np.ndarray | float = 0.0
) -> np.ndarray:
    """Expected quadratic cost per step of a Gaussian state-action distribution.

    E[0.5 y' Cm y + y' cv + cc] = cc + 0.5 tr(Cm sigma) + 0.5 mu' Cm mu + mu' cv, y ~ N(mu, sigma).

    Args:
        Cm, cv: [..., T, dXU, dXU], [..., T, dXU].
        mu, sigma: [..., T, dXU], [..., T, dXU, dXU] (``lqr.forward_gaussian``).
        cc: constant term [..., T] (or scalar) of the cost expansion.

    Returns:
        [..., T] expected cost at each step (GPS's Laplace estimate ``estimate_cost``).
    """
    quad = np.einsum("...i,...ij,...j->...", mu, Cm, mu)
    tr = np.einsum("...ij,...ji->...", Cm, sigma)
    return cc + 0.5 * tr + 0.5 * quad + np.einsum("...i,...i->...", mu, cv)


def laplace_cost(
    policy: Any, dynamics: Any, Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray | float = 0.0
) -> np.ndarray:
    """Expected total cost [...] of a linear-Gaussian controller under fitted dynamics.

    ``policy`` has K, k, pol_covar; ``dynamics`` has Fm, fv, dyn_covar, x0mu, x0sigma; Cm, cv,
    cc as in ``estimate_cost``. Returns sum_t estimate_cost(...).
    """
    mu, sigma = lqr.forward_gaussian(
        policy.K, policy.k, policy.pol_covar,
        dynamics.Fm, dynamics.fv, dynamics.dyn_covar, dynamics.x0mu, dynamics.x0sigma,
    )
    return estimate_cost(Cm, cv, mu, sigma, cc).sum(axis=-1)


def step_improvements(
    prev_laplace: np.ndarray, prev_predicted: np.ndarray, cur_laplace: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, actual) improvement: prev_laplace - prev_predicted, prev_laplace - cur_laplace.

    prev_laplace: expected cost of the controller the previous samples came from, under the
    previous dynamics and cost; prev_predicted: expected cost of the controller the previous
    C-step produced, under the same previous dynamics and cost; cur_laplace: expected cost of
    the current controller under the current dynamics and cost (docs/gps.md shows which
    controllers traj_opt and MDGPS put in).
    """
    prev_laplace = np.asarray(prev_laplace, dtype=np.float64)
    return prev_laplace - prev_predicted, prev_laplace - cur_laplace


def new_step_mult(
    step_mult: np.ndarray | float,
    predicted: np.ndarray | float,
    actual: np.ndarray | float,
    config: StepSizeConfig = StepSizeConfig(),
) -> np.ndarray:
    """GPS's step-size rule, elementwise.

    Fitting the improvement as I(KL) = (pred / KL) KL + ((act - pred) / KL^2) KL^2 and maximising
    gives the new KL as pred / (2 (pred - act)) times the old one:

        mult = clip(pred / (2 max(1e-4, pred - act)), min_mult, max_mult)
        new  = clip(mult * step_mult, min_step_mult, max_step_mult)
    """
    predicted = np.asarray(predicted, dtype=np.float64)
    actual = np.asarray(actual, dtype=np.float64)
    mult = predicted / (2.0 * np.maximum(1e-4, predicted - actual))
    mult = np.clip(mult, config.min_mult, config.max_mult)
    return np.clip(mult * np.asarray(step_mult, dtype=np.float64), config.min_step_mult, config.max_step_mult)
