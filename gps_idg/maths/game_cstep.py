"""The game C-step of robust GPS: a KL-constrained two-player LQ game, dual search on eta.

For each condition (batch entry) solve, under the fitted linear-Gaussian dynamics over
z = [x; u; v] (the adversary's input v included),

    min over p(u|x)  max over v(x)  E[ sum_t c(x_t, u_t, v_t) ]
        s.t.  sum_t E[ KL(p(u_t|x_t) || pbar(u_t|x_t)) ] <= epsilon,

where c already holds the adversary's penalty -gamma g(v) on the v block (the u player
minimises, the v player maximises), pbar is the u player's reference controller (the linearised
global policy in MDGPS), and the KL is measured under the closed-loop marginals of both players
acting. Only the u player is constrained. With the Lagrange multiplier eta on that constraint,
the Lagrangian divided by (eta + omega) is a zero-sum LQ game with the augmented cost

    Cm~ = (Cm + eta PKLm) / (eta + omega),     cv~ = (cv + eta PKLv) / (eta + omega),

PKLm, PKLv the quadratic form of -log pbar(u|x) (``cstep._kl_terms``) placed on the [x; u] block
of z (zero on every v row and column), omega the optional entropy weight (0 by default). The
whole cost is divided, the v player's penalty included: a positive multiple of a zero-sum game
has the same saddle point, so this is the saddle point of E[c] + eta KL. ``idg.game_backward``
on (Cm~, cv~) gives the saddle-point gains. As in ``cstep.kl_constrained_step`` the passes run in
the coordinates [x; du; v] relative to the reference, u = Kbar x + kbar + du, where the KL term
is 0.5 du' Pbar du with no x block (exact at the large eta of a confident reference, where the
absolute form loses the gains, and even positive definiteness, to round-off); the u gains are
mapped back as K = Kbar + dK, k = kbar + dk. The u player's covariance is inv(Q~_uu) (default,
``u_covariance = "stage"``: the exact maximum-entropy solution when v is a function of x only,
as the returned adversary is) or inv(S~_u), S~_u = Q~_uu - Q~_uv Q~_vv^-1 Q~_vu (option
``"schur"``: the u player facing a v that could react to the sampled u). The adversary is
v = Kv x + kv with a small fixed exploration covariance. The KL is measured under the
closed-loop marginals of both players, so the adversary affects it, and KL(eta) need not be
monotone: it can rise again just below an eta where the adversary's problem becomes unbounded
(a larger eta pins u closer to pbar, which leaves the adversary more to exploit: raising eta
does not cure an unbounded adversary). The dual search is the one of
``cstep.kl_constrained_step`` with a slope probe for that branch and the adversary's
boundedness as a bracket end: docs/gps.md ("The game C-step") gives the derivation and every
rule as implemented.

Notation: batch axes ``...`` (usually [M] conditions); T steps; dX, dU, dV; dXU = dX + dU;
dZ = dX + dU + dV. This module is pure numpy: arrays in, frozen dataclasses out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from gps_idg.maths import lqr
from gps_idg.maths.cstep import (
    CStepConfig,
    ConditionStepError,
    NonPositiveDefiniteError,
    _controller_arrays,
    _kl_terms,
    _precision_to_covar,
    affine_substitution,
)
from gps_idg.maths.idg import GameResult, game_backward
from gps_idg.errors import require
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = [
    "GameCStepConfig",
    "GameCStepResult",
    "GameSaddle",
    "UnboundedAdversaryError",
    "NonPositiveDefiniteError",
    "game_augmented_cost",
    "game_step_at_eta",
    "kl_constrained_game_step",
]

_U_COVARIANCES = ("stage", "schur")
_ETA_RTOL = 1e-3  # relative width of a bracket [lo, hi] with a blocked hi at which the search stops
_PROBE = 1e-4  # relative step of eta of the slope probe of KL(eta)


@dataclass(frozen=True)
class GameCStepConfig(CStepConfig):
    """Settings of the game C-step: the dual search on eta (``cstep.CStepConfig``; its
    max_iterations count adversary-unbounded tries too) and the players."""

    u_covariance: str = "stage"
    """The u player's covariance: "stage" = inv(Q~_uu) (exact for an adversary v(x)), or
    "schur" = inv(Q~_uu - Q~_uv Q~_vv^-1 Q~_vu) (smaller: as if v reacted to the sampled u)."""
    adversary_covar: float = 1e-4
    """Variance (v units squared) of the adversary's exploration noise, times the identity [dV, dV];
    it is part of the returned adversary and of the closed-loop marginals (mu, sigma, KL)."""
    raise_unbounded: bool = False
    """Raise ``UnboundedAdversaryError`` where no eta gives a bounded game, instead of flagging
    ``bounded = False`` in the result."""

    def __post_init__(self) -> None:
        super().__post_init__()  # the dual search's settings (CStepConfig)
        require(self.u_covariance in _U_COVARIANCES, "u_covariance",
                f"must be one of {list(_U_COVARIANCES)}, got {self.u_covariance!r}")
        require(self.adversary_covar > 0, "adversary_covar", f"must be > 0, got {self.adversary_covar}")


@dataclass(frozen=True, eq=False)
class GameSaddle:
    """Saddle point of the augmented game at a given eta (``game_step_at_eta``); batch axes ``...``.

    Where ``bounded`` is False the entry is not a solution: its policy is the reference
    controller, its adversary zero, and ``kl`` is 0.
    """

    policy: LinearGaussianPolicy
    """u player: K [..., T, dU, dX], k, pol_covar (inv(Q~_uu) or inv(S~_u))."""
    adversary: LinearGaussianPolicy
    """v player: Kv [..., T, dV, dX], kv, pol_covar = adversary_covar * I."""
    kl: np.ndarray
    """[...] sum_t KL(p(u|x) || pbar(u|x)) under the closed-loop marginals."""
    bounded: np.ndarray
    """[...] bool: Q~_uu > 0 and Q~_vv < 0 at every step (the saddle point exists)."""
    u_ok: np.ndarray
    """[..., T] bool: Q~_uu positive definite (``GameResult.u_ok``)."""
    v_ok: np.ndarray
    """[..., T] bool: Q~_vv negative definite (``GameResult.v_ok``)."""
    mu: np.ndarray
    """[..., T, dZ] closed-loop means of z = [x; u; v] under the fitted dynamics."""
    sigma: np.ndarray
    """[..., T, dZ, dZ] closed-loop covariances of z."""
    game: GameResult
    """The backward pass of the augmented game (value, Q, gains) in the coordinates [x; du; v]
    relative to the reference: its Ku, ku are the changes du = Ku x + ku to the reference's action
    (``policy.K`` = reference K + Ku); Kv, kv, Vxx, Vx and the (u, v) blocks of Qtt are those of
    absolute coordinates; Vc lacks the constant terms of the change of coordinates."""


@dataclass(frozen=True, eq=False)
class GameCStepResult:
    """Result of ``kl_constrained_game_step``; arrays lead with the batch axes ``...`` of the inputs."""

    policy: LinearGaussianPolicy
    """The new u controller (K [..., T, dU, dX], k, pol_covar per ``u_covariance``)."""
    adversary: LinearGaussianPolicy
    """The adversary v = Kv x + kv (+ exploration noise of covariance adversary_covar * I)."""
    eta: np.ndarray
    """[...] the multiplier of the returned controllers (warm start of the next C-step)."""
    kl: np.ndarray
    """[...] sum_t KL of the new u controller to the reference under the closed-loop marginals."""
    epsilon: np.ndarray
    """[...] the KL bound used."""
    iterations: np.ndarray
    """[...] int: dual-search iterations (each one pass, plus a slope probe where KL > epsilon;
    PD retries not counted)."""
    converged: np.ndarray
    """[...] bool: |KL - epsilon| < tolerance * epsilon, or the constraint is inactive. False
    with ``bounded`` True and a finite ``unbounded_eta``: no bounded game meets the bound, the
    pair returned has the smallest KL found (raise gamma or epsilon)."""
    inactive: np.ndarray
    """[...] bool: accepted with KL < epsilon at the smallest admissible eta."""
    bounded: np.ndarray
    """[...] bool: the returned pair is the saddle point of a bounded game. False where the
    adversary's problem was unbounded at every eta tried (gamma below the critical value of this
    C-step): the policy is then the reference controller, the adversary zero, kl 0."""
    unbounded_eta: np.ndarray
    """[...] smallest eta at which the adversary's problem was found unbounded (inf if never)."""
    mu: np.ndarray
    """[..., T, dZ] closed-loop means of z = [x; u; v] of the returned pair."""
    sigma: np.ndarray
    """[..., T, dZ, dZ] closed-loop covariances of z of the returned pair."""


class UnboundedAdversaryError(ConditionStepError):
    """The adversary's problem (Q~_vv < 0) fails at every eta the search may use."""

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return (f"game C-step: the adversary's problem is unbounded (Q_vv not negative definite) for "
                f"condition {condition} at every admissible eta down to {eta:.3g}; gamma is below the "
                "critical value for this step: raise gamma")


# ---------------------------------------------------------------------- problem set-up
@dataclass(frozen=True, eq=False)
class _Problem:
    """Flattened inputs [B, ...] of one game C-step and the sizes.

    Fm, fv, dyn_covar, x0mu, x0sigma, Cm, cv are in absolute coordinates z = [x; u; v] (Cm
    symmetrised); Fm_r, fv_r, Cm_r, cv_r the same problem in the coordinates [x; du; v] relative
    to the reference (``_relative_coordinates``), where the KL term is PKLm_r = P on the du block.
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


def _relative_coordinates(
    K: np.ndarray, k: np.ndarray, Fm: np.ndarray, fv: np.ndarray, Cm: np.ndarray, cv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The game over z = [x; u; v] in the coordinates [x; du; v], u = K x + k + du (the reference).

    As ``cstep._relative_coordinates`` with v carried along unchanged: z = Tm [x; du; v] + c0,
    Tm = [[I, 0, 0], [K, I, 0], [0, 0, I]], c0 = [0; k; 0], and Fm' = Fm Tm, fv' = fv + Fm c0,
    Cm' = Tm' Cm Tm, cv' = Tm' (cv + Cm c0) (Cm symmetric). There -log pbar(u|x) is
    0.5 du' P du: the KL term has no x block and no linear term, so the backward pass never forms
    the difference of the large, nearly equal x blocks K'PK of a confident reference, which at
    large eta is round-off. The (du, v) blocks of every Q are the (u, v) blocks of absolute
    coordinates, and the value is the same function of x (up to the constants dropped here).
    """
    dU, dX = K.shape[-2:]
    dZ = Fm.shape[-1]
    dXU = dX + dU
    Tm = np.zeros(K.shape[:-2] + (dZ, dZ))
    Tm[..., np.arange(dZ), np.arange(dZ)] = 1.0
    Tm[..., dX:dXU, :dX] = K
    c0 = np.zeros(k.shape[:-1] + (dZ,))
    c0[..., dX:dXU] = k
    Fm_r, fv_r, Cm_r, cv_r, _ = affine_substitution(Tm, c0, Fm, fv, Cm, cv)
    return Fm_r, fv_r, lqr.sym(Cm_r), cv_r


def _prepare(dynamics: Any, Cm: np.ndarray, cv: np.ndarray, reference: Any) -> _Problem:
    """Check shapes and finiteness, broadcast everything to the batch and flatten it to [B, ...]."""
    Fm = np.asarray(dynamics.Fm, dtype=np.float64)
    lead, (T, dX, dZ) = Fm.shape[:-3], Fm.shape[-3:]
    Kr, kr, Pr = _controller_arrays(reference)
    dU = Kr.shape[-2]
    dV = dZ - dX - dU
    if dV < 1:
        raise ValueError(f"Fm [..., T, dX, dX+dU+dV] = {Fm.shape} leaves no v input for dU = {dU}")
    if Kr.shape != lead + (T, dU, dX):
        raise ValueError(f"reference K must be {lead + (T, dU, dX)}, got {Kr.shape}")
    Cm = np.asarray(Cm, dtype=np.float64)
    cv = np.asarray(cv, dtype=np.float64)
    if Cm.shape != lead + (T, dZ, dZ) or cv.shape != lead + (T, dZ):
        raise ValueError(
            f"Cm, cv must be {lead + (T, dZ, dZ)}, {lead + (T, dZ)}; got {Cm.shape}, {cv.shape}"
        )
    B = int(np.prod(lead, dtype=int))

    def flat(a: Any, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(np.asarray(a, dtype=np.float64), lead + tail).reshape((B,) + tail)

    arrays = {
        "Fm": flat(Fm, (T, dX, dZ)),
        "fv": flat(dynamics.fv, (T, dX)),
        "dyn_covar": flat(dynamics.dyn_covar, (T, dX, dX)),
        "x0mu": flat(dynamics.x0mu, (dX,)),
        "x0sigma": flat(dynamics.x0sigma, (dX, dX)),
        "Cm": flat(lqr.sym(Cm), (T, dZ, dZ)),
        "cv": flat(cv, (T, dZ)),
    }
    for name, a in arrays.items():
        bad = ~np.isfinite(a.reshape(B, -1)).all(axis=1)
        if bad.any():
            raise ValueError(
                f"game C-step: {name} is not finite for condition {int(np.flatnonzero(bad)[0])}"
            )
    Kr, kr, Pr = flat(Kr, (T, dU, dX)), flat(kr, (T, dU)), flat(Pr, (T, dU, dU))
    # The backward passes run relative to the reference (u = Kr x + kr + du), where the KL term
    # is 0.5 du' Pr du; the u gains are mapped back to absolute coordinates afterwards.
    Fm_r, fv_r, Cm_r, cv_r = _relative_coordinates(Kr, kr, arrays["Fm"], arrays["fv"],
                                                   arrays["Cm"], arrays["cv"])
    PKLm_r = np.zeros((B, T, dZ, dZ))
    PKLm_r[..., dX:dX + dU, dX:dX + dU] = Pr
    return _Problem(**arrays, Kr=Kr, kr=kr, Pr=Pr, Fm_r=Fm_r, fv_r=fv_r, Cm_r=Cm_r, cv_r=cv_r,
                    PKLm_r=PKLm_r, lead=lead, T=T, dX=dX, dU=dU, dV=dV)


def game_augmented_cost(
    Cm: np.ndarray, cv: np.ndarray, reference: Any, eta: np.ndarray | float, max_ent_weight: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The game C-step cost at eta: ((Cm, cv) + eta (PKLm, PKLv) on the [x; u] block) / (eta + omega).

    Args:
        Cm, cv: game cost [..., T, dZ, dZ], [..., T, dZ] over z = [x; u; v].
        reference: pbar for u: K [..., T, dU, dX], k, and inv_pol_covar or pol_covar.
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
    eta = np.asarray(eta, dtype=np.float64)
    denom = eta + max_ent_weight
    fCm = (Cm + eta[..., None, None, None] * PKLm) / denom[..., None, None, None]
    fcv = (cv + eta[..., None, None] * PKLv) / denom[..., None, None]
    return fCm, fcv


# ---------------------------------------------------------------------- one pass at given etas
def _game_pass(p: _Problem, idx: np.ndarray, eta: np.ndarray, omega: float
               ) -> tuple[GameResult, np.ndarray, np.ndarray]:
    """``game_backward`` on the augmented cost of entries idx [b] at multipliers eta [b].

    The pass runs in the coordinates relative to the reference (``_relative_coordinates``).
    Returns (the pass, whose Ku, ku are the changes du = Ku x + ku to the reference's action;
    the u player's gains Kr + Ku [b, T, dU, dX] and kr + ku [b, T, dU] in absolute coordinates).
    The v player's gains Kv, kv are the same in both coordinates.
    """
    e = eta[:, None, None, None]
    fCm = (p.Cm_r[idx] + e * p.PKLm_r[idx]) / (e + omega)
    fcv = p.cv_r[idx] / (e[..., 0] + omega)
    game = game_backward(p.Fm_r[idx], p.fv_r[idx], fCm, fcv, p.dU)
    return game, p.Kr[idx] + game.Ku, p.kr[idx] + game.ku


def _classify(u_ok: np.ndarray, v_ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u_fail [b], v_fail [b]) from the per-step flags [b, T] of a backward pass.

    The pass runs from t = T-1 down; after the first failing step its value is no longer the
    game's, so only the latest failing step is diagnostic: u_fail if Q~_uu fails there (raising
    eta helps), v_fail if only Q~_vv fails there (the adversary's problem is unbounded at this eta).
    """
    bad = ~(u_ok & v_ok)
    any_bad = bad.any(axis=-1)
    T = bad.shape[-1]
    last = T - 1 - np.argmax(bad[:, ::-1], axis=-1)
    u_at_last = u_ok[np.arange(bad.shape[0]), last]
    return any_bad & ~u_at_last, any_bad & u_at_last


def _u_precision_chol(p: _Problem, Qtt: np.ndarray, schur: bool) -> np.ndarray:
    """Lower Cholesky factor [b, T, dU, dU] of the u player's precision Q~_uu or S~_u."""
    iu = slice(p.dX, p.dX + p.dU)
    iv = slice(p.dX + p.dU, None)
    prec = Qtt[..., iu, iu]
    if schur:
        Quv = Qtt[..., iu, iv]
        prec = prec - Quv @ np.linalg.solve(Qtt[..., iv, iv], np.swapaxes(Quv, -1, -2))
    return np.linalg.cholesky(lqr.sym(prec))


def _closed_loop(
    p: _Problem, idx: np.ndarray, K: np.ndarray, k: np.ndarray, S: np.ndarray,
    chol_prec: np.ndarray, Kv: np.ndarray, kv: np.ndarray, Sv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop z marginals and KL to the reference of entries idx with both players acting.

    v = Kv x + kv + nu, nu ~ N(0, Sv), substituted into the dynamics: x' = [Fx + Fv Kv, Fu] [x; u]
    + fv + Fv kv + w + Fv nu, then ``lqr.forward_gaussian`` with the u controller (K, k, S).

    Returns:
        (mu [b, T, dZ], sigma [b, T, dZ, dZ], kl [b]).
    """
    dX, dU = p.dX, p.dU
    dXU = dX + dU
    Fm = p.Fm[idx]
    Fx, Fu, Fv = Fm[..., :dX], Fm[..., dX:dXU], Fm[..., dXU:]
    F_cl = np.concatenate([Fx + Fv @ Kv, Fu], axis=-1)
    f_cl = p.fv[idx] + np.einsum("...ij,...j->...i", Fv, kv)
    W_cl = p.dyn_covar[idx] + Fv @ Sv @ np.swapaxes(Fv, -1, -2)
    mu_xu, sigma_xu = lqr.forward_gaussian(K, k, S, F_cl, f_cl, W_cl, p.x0mu[idx], p.x0sigma[idx])
    new = lqr.LinearGaussianGains(K=K, k=k, inv_pol_covar=chol_prec @ np.swapaxes(chol_prec, -1, -2))
    ref = lqr.LinearGaussianGains(K=p.Kr[idx], k=p.kr[idx], inv_pol_covar=p.Pr[idx])
    kl = lqr.traj_kl(new, ref, mu_xu, sigma_xu).sum(axis=-1)
    # v = Kv x + kv + nu with nu independent of (x, u): append its moments to the [x; u] ones.
    m_x = mu_xu[..., :dX]
    cov_v_xu = Kv @ sigma_xu[..., :dX, :]  # [b, T, dV, dXU]
    mu = np.concatenate([mu_xu, np.einsum("...ij,...j->...i", Kv, m_x) + kv], axis=-1)
    cov_vv = cov_v_xu[..., :dX] @ np.swapaxes(Kv, -1, -2) + Sv
    top = np.concatenate([sigma_xu, np.swapaxes(cov_v_xu, -1, -2)], axis=-1)
    bottom = np.concatenate([cov_v_xu, lqr.sym(cov_vv)], axis=-1)
    return mu, np.concatenate([top, bottom], axis=-2), kl


def _reference_pair(p: _Problem, idx: np.ndarray):
    """Fallback of unbounded entries: (K, k, S, chol_prec) of pbar and a zero adversary (Kv, kv)."""
    chol = np.linalg.cholesky(p.Pr[idx])
    S = _precision_to_covar(chol)
    Kv = np.zeros((idx.size, p.T, p.dV, p.dX))
    kv = np.zeros((idx.size, p.T, p.dV))
    return p.Kr[idx], p.kr[idx], S, chol, Kv, kv


def game_step_at_eta(
    dynamics: Any,
    Cm: np.ndarray,
    cv: np.ndarray,
    reference: Any,
    eta: np.ndarray | float,
    config: GameCStepConfig = GameCStepConfig(),
) -> GameSaddle:
    """The saddle point of the augmented game at a fixed eta (no search, no eta raising).

    Args:
        dynamics: Fm [..., T, dX, dZ], fv [..., T, dX], dyn_covar [..., T, dX, dX], x0mu [..., dX],
            x0sigma [..., dX, dX] (the fit over [x, u, v]).
        Cm, cv: game cost [..., T, dZ, dZ], [..., T, dZ] (with -gamma g(v) on the v block).
        reference: pbar for u with K [..., T, dU, dX], k, and inv_pol_covar or pol_covar.
        eta: [...] (or scalar) multipliers.
        config: u_covariance, adversary_covar and max_ent_weight are used.

    Returns:
        GameSaddle.
    """
    p = _prepare(dynamics, Cm, cv, reference)
    B = int(np.prod(p.lead, dtype=int))
    idx = np.arange(B)
    eta_f = np.broadcast_to(np.asarray(eta, dtype=np.float64), p.lead).reshape(B)
    game, Ku_abs, ku_abs = _game_pass(p, idx, eta_f, config.max_ent_weight)
    ok = game.bounded_all
    Sv = np.broadcast_to(config.adversary_covar * np.eye(p.dV), (B, p.T, p.dV, p.dV))
    K, k, S, chol, Kv, kv = _reference_pair(p, idx)
    K, k, S, chol, Kv, kv = (a.copy() for a in (K, k, S, chol, Kv, kv))
    if ok.any():
        chol[ok] = _u_precision_chol(p, game.Qtt[ok], config.u_covariance == "schur")
        S[ok] = _precision_to_covar(chol[ok])
        K[ok], k[ok], Kv[ok], kv[ok] = Ku_abs[ok], ku_abs[ok], game.Kv[ok], game.kv[ok]
    mu, sigma, kl = _closed_loop(p, idx, K, k, S, chol, Kv, kv, Sv)
    kl = np.where(ok, kl, 0.0)

    def unflat(a: np.ndarray) -> np.ndarray:
        return a.reshape(p.lead + a.shape[1:])

    game_u = GameResult(**{f: (unflat(getattr(game, f)) if isinstance(getattr(game, f), np.ndarray)
                               else getattr(game, f)) for f in GameResult.__dataclass_fields__})
    return GameSaddle(
        policy=LinearGaussianPolicy(unflat(K), unflat(k), unflat(S)),
        adversary=LinearGaussianPolicy(unflat(Kv), unflat(kv), unflat(Sv)),
        kl=unflat(kl), bounded=unflat(ok), u_ok=game_u.u_ok, v_ok=game_u.v_ok,
        mu=unflat(mu), sigma=unflat(sigma), game=game_u,
    )


# ---------------------------------------------------------------------- the dual search
def kl_constrained_game_step(
    dynamics: Any,
    Cm: np.ndarray,
    cv: np.ndarray,
    reference: Any,
    epsilon: np.ndarray | float,
    eta0: np.ndarray | float = 1.0,
    config: GameCStepConfig = GameCStepConfig(),
) -> GameCStepResult:
    """KL-constrained LQ game step with the dual search on eta, vectorised over the batch axes.

    Each entry keeps its own bracket [lo, hi] = [min_eta, max_eta] and stops on its own. Per
    iteration, for the entries still searching (docs/gps.md, "The game C-step"):

    1. ``game_backward`` on the augmented cost at eta. Where Q~_uu fails (at the latest failing
       step), eta <- eta_start + del0, 2 del0, 4 del0, ... until it holds, as in
       ``cstep.kl_constrained_step`` (``NonPositiveDefiniteError`` at max_eta). Where only Q~_vv
       fails there, the adversary's problem is unbounded at this eta ("v_fail").
    2. On a bounded pass: the controllers, their closed-loop marginals and KL; converged when
       |KL - epsilon| < tolerance epsilon; inactive when KL < epsilon at min_eta or at a raised
       eta; given up when KL > epsilon at max_eta.
    3. KL > epsilon is "eta too small" on the falling branch of KL(eta) but "eta too big" on the
       rising branch it can have just below an eta where the adversary becomes unbounded: a
       probe pass at eta (1 + 1e-4) tells them apart (rising if the probe's KL is not smaller,
       or the probe is unbounded).
    4. Too big (KL < epsilon, rising, or v_fail): hi = eta, eta = max(sqrt(lo hi), 0.1 hi);
       too small: lo = eta, eta = min(sqrt(lo hi), 10 lo) (landing on min_eta / max_eta).
    5. Stop without convergence where v_fail happens at min_eta or at a raised eta (no eta gives
       a saddle point), or where the bracket closes (hi < lo (1 + 1e-3)) against a hi that is
       rising or unbounded: the bound cannot be met by a bounded game, and the last pass sits
       at the smallest KL of a bounded game.

    The returned controllers are those of the last bounded pass. An entry with none is
    ``bounded = False`` (reference controller, zero adversary), or ``UnboundedAdversaryError``
    with ``config.raise_unbounded``.

    Args:
        dynamics: Fm [..., T, dX, dX+dU+dV], fv [..., T, dX], dyn_covar [..., T, dX, dX],
            x0mu [..., dX], x0sigma [..., dX, dX]: the fit over [x, u, v].
        Cm, cv: game cost [..., T, dZ, dZ], [..., T, dZ] over z = [x; u; v], with -gamma g(v)
            on the v block.
        reference: pbar for u with K [..., T, dU, dX], k [..., T, dU], and inv_pol_covar or
            pol_covar [..., T, dU, dU] (the linearised global policy); fixes dU.
        epsilon: [...] (or scalar) KL bounds, ``cstep.kl_epsilon(kl_step, step_mult, T)``.
        eta0: [...] (or scalar) starting eta, usually the previous iteration's.
        config: settings.

    Returns:
        GameCStepResult.

    Raises:
        NonPositiveDefiniteError: Q~_uu stays indefinite up to max_eta (condition and eta named).
        UnboundedAdversaryError: with ``config.raise_unbounded``, for the first unbounded entry.
        ValueError: non-finite dynamics or cost (array and condition named), epsilon <= 0,
            inconsistent shapes.
    """
    p = _prepare(dynamics, Cm, cv, reference)
    T, dX, dU, dV = p.T, p.dX, p.dU, p.dV
    dZ = dX + dU + dV
    B = int(np.prod(p.lead, dtype=int))
    eps = np.broadcast_to(np.asarray(epsilon, dtype=np.float64), p.lead).reshape(B).copy()
    if np.any(~(eps > 0)):
        raise ValueError(f"epsilon must be positive, got {eps}")
    eta = np.broadcast_to(np.asarray(eta0, dtype=np.float64), p.lead).reshape(B).copy()
    eta = np.clip(eta, config.min_eta, config.max_eta)
    omega = config.max_ent_weight
    schur = config.u_covariance == "schur"
    Sv_all = np.broadcast_to(config.adversary_covar * np.eye(dV), (B, T, dV, dV))

    def backward(idx: np.ndarray, eta_req: np.ndarray):
        """Passes for entries idx at eta_req, raising eta where Q~_uu is not PD.

        Returns (Ku, ku, Kv, kv, chol_prec, eta_used, raised, v_fail); rows with v_fail hold no gains.
        """
        n = idx.size
        eta_i = eta_req.copy()
        delta = np.full(n, config.del0)
        raised = np.zeros(n, dtype=bool)
        v_fail = np.zeros(n, dtype=bool)
        Ku, ku = np.zeros((n, T, dU, dX)), np.zeros((n, T, dU))
        Kv, kv = np.zeros((n, T, dV, dX)), np.zeros((n, T, dV))
        chol = np.broadcast_to(np.eye(dU), (n, T, dU, dU)).copy()
        todo = np.arange(n)
        while True:
            game, Ku_abs, ku_abs = _game_pass(p, idx[todo], eta_i[todo], omega)
            u_bad, v_bad = _classify(game.u_ok, game.v_ok)
            ok = ~u_bad & ~v_bad
            good = todo[ok]
            Ku[good], ku[good], Kv[good], kv[good] = Ku_abs[ok], ku_abs[ok], game.Kv[ok], game.kv[ok]
            if ok.any():
                chol[good] = _u_precision_chol(p, game.Qtt[ok], schur)
            v_fail[todo[v_bad]] = True
            todo = todo[u_bad]
            if todo.size == 0:
                return Ku, ku, Kv, kv, chol, eta_i, raised, v_fail
            eta_i[todo] = eta_req[todo] + delta[todo]
            delta[todo] *= 2.0
            raised[todo] = True
            over = todo[eta_i[todo] >= config.max_eta]
            if over.size:
                raise NonPositiveDefiniteError(int(idx[over[0]]), float(eta_i[over[0]]))

    lo = np.full(B, config.min_eta)
    hi = np.full(B, config.max_eta)
    hi_blocked = np.zeros(B, dtype=bool)  # hi is unbounded or on the rising branch of KL(eta)
    done = np.zeros(B, dtype=bool)
    converged = np.zeros(B, dtype=bool)
    inactive = np.zeros(B, dtype=bool)
    have = np.zeros(B, dtype=bool)  # a bounded pass has been stored
    iterations = np.zeros(B, dtype=int)
    unbounded_eta = np.full(B, np.inf)
    kl = np.zeros(B)
    eta_out = eta.copy()
    K_out, k_out = np.empty((B, T, dU, dX)), np.empty((B, T, dU))
    S_out = np.empty((B, T, dU, dU))
    Kv_out, kv_out = np.empty((B, T, dV, dX)), np.empty((B, T, dV))
    mu_out, sigma_out = np.empty((B, T, dZ)), np.empty((B, T, dZ, dZ))
    rtol = 1e-12

    def kl_of(idx, Ku, ku, Kv, kv, chol):
        """(S, mu, sigma, kl) of bounded passes of entries idx."""
        S = _precision_to_covar(chol)
        mu, sigma, kl_i = _closed_loop(p, idx, Ku, ku, S, chol, Kv, kv, Sv_all[idx])
        return S, mu, sigma, kl_i

    for _ in range(config.max_iterations):
        idx = np.flatnonzero(~done)
        if idx.size == 0:
            break
        Ku, ku, Kv, kv, chol, eta_used, raised, v_fail = backward(idx, eta[idx])
        iterations[idx] += 1
        eta[idx] = eta_used
        unbounded_eta[idx[v_fail]] = np.minimum(unbounded_eta[idx[v_fail]], eta_used[v_fail])
        good = ~v_fail
        con = np.zeros(idx.size)
        if good.any():
            g = idx[good]
            S, mu, sigma, kl_g = kl_of(g, Ku[good], ku[good], Kv[good], kv[good], chol[good])
            K_out[g], k_out[g], S_out[g] = Ku[good], ku[good], S
            Kv_out[g], kv_out[g] = Kv[good], kv[good]
            mu_out[g], sigma_out[g] = mu, sigma
            kl[g], eta_out[g], have[g] = kl_g, eta_used[good], True
            con[good] = kl_g - eps[g]

        ok = good & (np.abs(con) < config.tolerance * eps[idx])
        too_big = good & (con < 0)
        at_min = eta_used <= config.min_eta * (1 + rtol)
        at_max = eta_used >= config.max_eta * (1 - rtol)
        # KL above the bound: eta is too small on the falling branch of KL(eta), but too big on
        # the rising branch that KL(eta) can have below an eta where the adversary becomes
        # unbounded (its gains grow there). Probe the slope at eta (1 + _PROBE) to tell them apart.
        rising = np.zeros(idx.size, dtype=bool)
        amb = np.flatnonzero(good & ~ok & (con > 0) & ~at_max)
        if amb.size:
            a = idx[amb]
            pKu, pku, pKv, pkv, pchol, eta_p, _, v_fail_p = backward(a, eta_used[amb] * (1 + _PROBE))
            unbounded_eta[a[v_fail_p]] = np.minimum(unbounded_eta[a[v_fail_p]], eta_p[v_fail_p])
            kl_p = np.full(a.size, np.inf)
            gp = ~v_fail_p
            if gp.any():
                kl_p[gp] = kl_of(a[gp], pKu[gp], pku[gp], pKv[gp], pkv[gp], pchol[gp])[3]
            rising[amb] = kl_p >= kl[a]
        small = v_fail | too_big | rising  # eta too big, or no admissible eta above it
        inact = too_big & ~ok & (at_min | raised)
        stuck = good & ~ok & ~small & at_max
        give_up = v_fail & (at_min | raised)

        lo_i, hi_i = lo[idx], hi[idx]
        hi_i = np.where(small, eta_used, hi_i)
        lo_i = np.where(small, lo_i, eta_used)
        blocked_i = np.where(small, v_fail | rising, hi_blocked[idx])
        # Bracket closed against a blocked hi with KL > epsilon at lo: the bound cannot be met by
        # a bounded game; the last pass sits at the smallest KL found.
        limited = ~ok & blocked_i & (hi_i <= lo_i * (1 + _ETA_RTOL)) & have[idx]
        finished = ok | inact | stuck | give_up | limited
        converged[idx[ok | inact]] = True
        inactive[idx[inact]] = True
        done[idx[finished]] = True

        geom = np.sqrt(lo_i * hi_i)
        down = np.maximum(geom, 0.1 * hi_i)
        down = np.where((lo_i <= config.min_eta) & (0.1 * hi_i <= config.min_eta), config.min_eta, down)
        up = np.minimum(geom, 10.0 * lo_i)
        up = np.where((hi_i >= config.max_eta) & (10.0 * lo_i >= config.max_eta), config.max_eta, up)
        new_eta = np.where(small, down, up)
        keep = ~finished
        lo[idx[keep]], hi[idx[keep]] = lo_i[keep], hi_i[keep]
        hi_blocked[idx[keep]] = blocked_i[keep]
        eta[idx[keep]] = new_eta[keep]

    missing = np.flatnonzero(~have)
    if missing.size:
        if config.raise_unbounded:
            raise UnboundedAdversaryError(int(missing[0]), float(eta[missing[0]]))
        K, k, S, chol, Kv, kv = _reference_pair(p, missing)
        mu, sigma, _ = _closed_loop(p, missing, K, k, S, chol, Kv, kv, Sv_all[missing])
        K_out[missing], k_out[missing], S_out[missing] = K, k, S
        Kv_out[missing], kv_out[missing] = Kv, kv
        mu_out[missing], sigma_out[missing] = mu, sigma
        kl[missing], eta_out[missing] = 0.0, eta[missing]

    def unflat(a: np.ndarray) -> np.ndarray:
        return a.reshape(p.lead + a.shape[1:])

    return GameCStepResult(
        policy=LinearGaussianPolicy(unflat(K_out), unflat(k_out), unflat(S_out)),
        adversary=LinearGaussianPolicy(unflat(Kv_out), unflat(kv_out), unflat(Sv_all)),
        eta=unflat(eta_out),
        kl=unflat(kl),
        epsilon=unflat(eps),
        iterations=unflat(iterations),
        converged=unflat(converged),
        inactive=unflat(inactive),
        bounded=unflat(have),
        unbounded_eta=unflat(unbounded_eta),
        mu=unflat(mu_out),
        sigma=unflat(sigma_out),
    )
