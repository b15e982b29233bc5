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
controller's own marginals (``lqr.forward_gaussian``, ``lqr.traj_kl``), is within 10% of epsilon
(``dual.dual_search``). The game step shares the search, the problem relative to the reference
(``kl_problem``) and its augmented cost. docs/gps.md gives the derivation and the rules.

Notation: batch axes ``...`` (usually [M] conditions); T steps; dX, dU; dXU = dX + dU.
This module is pure numpy: arrays in, frozen dataclasses out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from gps_idg.maths import dual, lqr
from gps_idg.errors import require
from gps_idg.maths.dual import NonPositiveDefiniteError
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = [
    "CStepConfig",
    "CStepResult",
    "NonPositiveDefiniteError",
    "StepSizeConfig",
    "KLProblem",
    "kl_problem",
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
    xu_mean: np.ndarray
    """[..., T, dXU] state-action means of the new controller under the fitted dynamics."""
    xu_cov: np.ndarray
    """[..., T, dXU, dXU] state-action covariances of the new controller under the dynamics."""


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


def _augment(Cm: np.ndarray, cv: np.ndarray, eta: np.ndarray, omega: float, PKLm: np.ndarray,
             PKLv: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """((Cm, cv) + eta (PKLm, PKLv)) / (eta + omega) for eta [...]; PKLv None: no linear KL term."""
    e = np.asarray(eta, dtype=np.float64)[..., None, None, None]
    fCm = (Cm + e * PKLm) / (e + omega)
    fcv = (cv if PKLv is None else cv + e[..., 0] * PKLv) / (e[..., 0] + omega)
    return fCm, fcv


def kl_augmented_cost(
    Cm: np.ndarray, cv: np.ndarray, reference: Any, eta: np.ndarray | float, max_ent_weight: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The C-step cost at eta in absolute coordinates: ((Cm, cv) + eta (PKLm, PKLv)) / (eta + omega).

    PKLm, PKLv (``_kl_terms``) sit on the [x; u] block of z; a game's z = [x; u; v] has zeros on
    every v row and column (the whole cost is divided, the adversary's penalty included). The
    steps themselves use the same cost relative to the reference (``KLProblem.augmented_cost``).

    Args:
        Cm, cv: quadratic cost [..., T, dZ, dZ], [..., T, dZ], dZ >= dX + dU.
        reference: pbar, an object with K [..., T, dU, dX], k, and inv_pol_covar or pol_covar.
        eta: [...] (or scalar) Lagrange multipliers.
        max_ent_weight: omega.

    Returns:
        (fCm [..., T, dZ, dZ], fcv [..., T, dZ]).
    """
    Cm = np.asarray(Cm, dtype=np.float64)
    cv = np.asarray(cv, dtype=np.float64)
    K, k, P = _controller_arrays(reference)
    PKLm_xu, PKLv_xu = _kl_terms(K, k, P)
    dXU = PKLm_xu.shape[-1]
    PKLm = np.zeros(np.broadcast_shapes(PKLm_xu.shape[:-2], Cm.shape[:-2]) + Cm.shape[-2:])
    PKLm[..., :dXU, :dXU] = PKLm_xu
    PKLv = np.zeros(PKLm.shape[:-1])
    PKLv[..., :dXU] = PKLv_xu
    return _augment(Cm, cv, eta, max_ent_weight, PKLm, PKLv)


def _relative_coordinates(
    K: np.ndarray, k: np.ndarray, Fm: np.ndarray, fv: np.ndarray, Cm: np.ndarray, cv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dynamics and cost in the coordinates [x; du; v] with u = K x + k + du (the reference's action).

    z = [x; u] (or a game's [x; u; v], v carried along unchanged) = Tm [x; du; v] + c0,
    Tm = [[I, 0, 0], [K, I, 0], [0, 0, I]], c0 = [0; k; 0]: Fm' = Fm Tm, fv' = fv + Fm c0,
    Cm' = Tm' Cm Tm, cv' = Tm' (cv + Cm c0) (Cm symmetric). Here -log pbar(u|x) is 0.5 du' P du,
    with no x block and no linear term, so the backward pass never subtracts the large, nearly
    equal x blocks K'PK of a confident reference (at large eta round-off that can break positive
    definiteness further back in time). The (du, v) blocks of every Q are the (u, v) blocks of
    absolute coordinates, and the value is the same function of x (up to dropped constants).
    """
    dU, dX = K.shape[-2:]
    dZ = Fm.shape[-1]
    Tm = np.zeros(K.shape[:-2] + (dZ, dZ))
    Tm[..., np.arange(dZ), np.arange(dZ)] = 1.0
    Tm[..., dX:dX + dU, :dX] = K
    c0 = np.zeros(k.shape[:-1] + (dZ,))
    c0[..., dX:dX + dU] = k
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


# ---------------------------------------------------------------------- the problem of a step
@dataclass(frozen=True, eq=False)
class KLProblem:
    """Flattened inputs [B, ...] of one KL-constrained step and the sizes (``kl_problem``).

    z = [x; u] for the single-player step (dV = 0), [x; u; v] for the game; dZ = dX + dU + dV.
    Fm, fv, dyn_covar, x0mu, x0sigma, Cm, cv are in absolute coordinates (Cm symmetrised);
    Fm_r, fv_r, Cm_r, cv_r the same problem in the coordinates [x; du; v] relative to the
    reference (``_relative_coordinates``), where the KL term is PKLm_r = Pr on the du block.
    """

    Fm: np.ndarray
    fv: np.ndarray
    dyn_covar: np.ndarray
    x0mu: np.ndarray
    x0sigma: np.ndarray
    Cm: np.ndarray
    cv: np.ndarray
    Kr: np.ndarray
    kr: np.ndarray
    Pr: np.ndarray
    Fm_r: np.ndarray
    fv_r: np.ndarray
    Cm_r: np.ndarray
    cv_r: np.ndarray
    PKLm_r: np.ndarray
    lead: tuple[int, ...]
    T: int
    dX: int
    dU: int
    dV: int
    size: int  # B

    def per_entry(self, a: Any) -> np.ndarray:
        """A per-entry value ([...] or scalar) as a fresh float64 array [B]."""
        return np.broadcast_to(np.asarray(a, dtype=np.float64), self.lead).reshape(self.size).copy()

    def unflat(self, a: np.ndarray) -> np.ndarray:
        """[B, ...] back to the batch axes [..., ...] of the inputs."""
        return a.reshape(self.lead + a.shape[1:])

    def augmented_cost(self, idx: np.ndarray, eta: np.ndarray, omega: float
                       ) -> tuple[np.ndarray, np.ndarray]:
        """The augmented cost of entries idx [b] at eta [b] relative to the reference:
        (Cm_r + eta PKLm_r) / (eta + omega), cv_r / (eta + omega) (the KL term has no linear part)."""
        return _augment(self.Cm_r[idx], self.cv_r[idx], eta, omega, self.PKLm_r[idx])


def kl_problem(dynamics: Any, Cm: np.ndarray, cv: np.ndarray, reference: Any,
               game: bool = False) -> KLProblem:
    """A step's inputs (as in ``kl_constrained_step``; with ``game``, z = [x; u; v], dU from the
    reference, dV >= 1) checked, broadcast to the batch, flattened and made relative.

    Raises ValueError on inconsistent shapes, no v input (game), non-finite dynamics or cost
    (naming the array and the condition)."""
    Fm = np.asarray(dynamics.Fm, dtype=np.float64)
    lead, (T, dX, dZ) = Fm.shape[:-3], Fm.shape[-3:]
    Kr, kr, Pr = _controller_arrays(reference)
    dU = Kr.shape[-2] if game else dZ - dX
    dV = dZ - dX - dU
    if game and dV < 1:
        raise ValueError(f"Fm [..., T, dX, dX+dU+dV] = {Fm.shape} leaves no v input for dU = {dU}")
    if Kr.shape != lead + (T, dU, dX):
        raise ValueError(f"reference K must be {lead + (T, dU, dX)}, got {Kr.shape}")
    Cm = np.asarray(Cm, dtype=np.float64)
    cv = np.asarray(cv, dtype=np.float64)
    if Cm.shape != lead + (T, dZ, dZ) or cv.shape != lead + (T, dZ):
        raise ValueError(f"Cm, cv must be {lead + (T, dZ, dZ)}, {lead + (T, dZ)}; got {Cm.shape}, {cv.shape}")
    B = int(np.prod(lead, dtype=int))

    def flat(a: Any, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(np.asarray(a, dtype=np.float64), lead + tail).reshape((B,) + tail)

    arrays = {
        "Fm": flat(Fm, (T, dX, dZ)),
        "fv": flat(dynamics.fv, (T, dX)),
        "dyn_covar": flat(dynamics.dyn_covar, (T, dX, dX)),
        "x0mu": flat(dynamics.x0mu, (dX,)),
        "x0sigma": flat(dynamics.x0sigma, (dX, dX)),
        "Cm": flat(lqr.sym(Cm), (T, dZ, dZ)),  # only sym(Cm) is the cost
        "cv": flat(cv, (T, dZ)),
    }
    for name, a in arrays.items():
        bad = ~np.isfinite(a.reshape(B, -1)).all(axis=1)
        if bad.any():
            raise ValueError(f"{'game C-step' if game else 'C-step'}: {name} is not finite for "
                             f"condition {int(np.flatnonzero(bad)[0])}")
    Kr, kr, Pr = flat(Kr, (T, dU, dX)), flat(kr, (T, dU)), flat(Pr, (T, dU, dU))
    Fm_r, fv_r, Cm_r, cv_r = _relative_coordinates(Kr, kr, arrays["Fm"], arrays["fv"],
                                                   arrays["Cm"], arrays["cv"])
    PKLm_r = np.zeros((B, T, dZ, dZ))
    PKLm_r[..., dX:dX + dU, dX:dX + dU] = Pr
    return KLProblem(**arrays, Kr=Kr, kr=kr, Pr=Pr, Fm_r=Fm_r, fv_r=fv_r, Cm_r=Cm_r, cv_r=cv_r,
                     PKLm_r=PKLm_r, lead=lead, T=T, dX=dX, dU=dU, dV=dV, size=B)


# ---------------------------------------------------------------------- the single-player step
class _LQROracle:
    """The single-player step's passes for ``dual.dual_search``: ``lqr.lqr_backward`` on the
    augmented cost relative to the reference, and the KL under the new controller's marginals."""

    def __init__(self, p: KLProblem, omega: float):
        self.p, self.omega = p, omega

    def solve(self, idx: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray, dual.Rows]:
        """(not PD [b], no v_fail [b], the gains K, k and the Cholesky factor of Q~_uu of the rest)."""
        p = self.p
        res = lqr.lqr_backward(p.Fm_r[idx], p.fv_r[idx], *p.augmented_cost(idx, eta, self.omega))
        ok = res.pd_ok
        sub = idx[ok]
        gains = {"K": p.Kr[sub] + res.K[ok], "k": p.kr[sub] + res.k[ok], "chol": res.Quu_chol[ok]}
        return ~ok, np.zeros(idx.size, dtype=bool), gains

    def evaluate(self, idx: np.ndarray, gains: dual.Rows) -> tuple[np.ndarray, dual.Rows]:
        """(KL [b], the rows K, k, S = pol_covar, xu_mean, xu_cov of the new controllers)."""
        p = self.p
        K, k, chol = gains["K"], gains["k"], gains["chol"]
        S = _precision_to_covar(chol)
        xu_mean, xu_cov = lqr.forward_gaussian(K, k, S, p.Fm[idx], p.fv[idx], p.dyn_covar[idx],
                                               p.x0mu[idx], p.x0sigma[idx])
        new = lqr.LinearGaussianGains(K=K, k=k, inv_pol_covar=chol @ np.swapaxes(chol, -1, -2))
        ref = lqr.LinearGaussianGains(K=p.Kr[idx], k=p.kr[idx], inv_pol_covar=p.Pr[idx])
        kl = lqr.traj_kl(new, ref, xu_mean, xu_cov).sum(axis=-1)
        return kl, {"K": K, "k": k, "S": S, "xu_mean": xu_mean, "xu_cov": xu_cov}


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

    Each batch entry (condition) has its own bracket on eta and stops on its own (the rules:
    ``dual.dual_search``). A pass at eta: ``lqr.lqr_backward`` on the augmented cost relative to
    the reference (eta raised by del0, 2 del0, ... where Q~_uu is not positive definite), the new
    controller K, k, pol_covar = inv(Q~_uu), its marginals (``lqr.forward_gaussian``) and
    KL = sum_t ``lqr.traj_kl``(new, reference).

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
        CStepResult (eta: the search's last, the next it would try where max_iterations ran out).

    Raises:
        NonPositiveDefiniteError: naming the condition (flat batch index) and eta.
        ValueError: on non-finite dynamics or cost (naming the array and the condition), on
            epsilon <= 0, or on inconsistent shapes.
    """
    p = kl_problem(dynamics, Cm, cv, reference)
    res = dual.dual_search(_LQROracle(p, config.max_ent_weight), p.per_entry(epsilon),
                           p.per_entry(eta0), config)
    s = {name: p.unflat(a) for name, a in res.solution.items()}
    return CStepResult(
        policy=LinearGaussianPolicy(s["K"], s["k"], s["S"]),
        eta=p.unflat(res.eta),
        kl=p.unflat(res.kl),
        epsilon=p.unflat(p.per_entry(epsilon)),
        iterations=p.unflat(res.iterations),
        converged=p.unflat(res.converged),
        inactive=p.unflat(res.inactive),
        xu_mean=s["xu_mean"],
        xu_cov=s["xu_cov"],
    )


# ---------------------------------------------------------------------- cost estimates, step size
def estimate_cost(
    Cm: np.ndarray, cv: np.ndarray, mean: np.ndarray, cov: np.ndarray, cc: np.ndarray | float = 0.0
) -> np.ndarray:
    """Expected quadratic cost per step of a Gaussian state-action distribution.

    E[0.5 y' Cm y + y' cv + cc] = cc + 0.5 tr(Cm cov) + 0.5 mean' Cm mean + mean' cv, y ~ N(mean, cov).

    Args:
        Cm, cv: [..., T, dXU, dXU], [..., T, dXU].
        mean, cov: [..., T, dXU], [..., T, dXU, dXU]: ``xu_mean``, ``xu_cov`` (or a game's z's).
        cc: constant term [..., T] (or scalar) of the cost expansion.

    Returns:
        [..., T] expected cost at each step (GPS's Laplace estimate ``estimate_cost``).
    """
    quad = np.einsum("...i,...ij,...j->...", mean, Cm, mean)
    tr = np.einsum("...ij,...ji->...", Cm, cov)
    return cc + 0.5 * tr + 0.5 * quad + np.einsum("...i,...i->...", mean, cv)


def laplace_cost(
    policy: Any, dynamics: Any, Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray | float = 0.0
) -> np.ndarray:
    """Expected total cost [...] of a linear-Gaussian controller under fitted dynamics.

    ``policy`` has K, k, pol_covar; ``dynamics`` has Fm, fv, dyn_covar, x0mu, x0sigma; Cm, cv,
    cc as in ``estimate_cost``. Returns sum_t estimate_cost(...).
    """
    xu_mean, xu_cov = lqr.forward_gaussian(
        policy.K, policy.k, policy.pol_covar,
        dynamics.Fm, dynamics.fv, dynamics.dyn_covar, dynamics.x0mu, dynamics.x0sigma,
    )
    return estimate_cost(Cm, cv, xu_mean, xu_cov, cc).sum(axis=-1)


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
