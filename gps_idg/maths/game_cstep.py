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
does not cure an unbounded adversary). The dual search is that of ``cstep.kl_constrained_step``
(``dual.dual_search``) with its slope probe for that branch and the adversary's boundedness as
a bracket end: docs/gps.md ("The game C-step") gives the derivation and every rule as
implemented. The problem set-up, the change of coordinates and the augmented cost are those of
the single-player step (``cstep.kl_problem``, ``KLProblem.augmented_cost``).

Notation: batch axes ``...`` (usually [M] conditions); T steps; dX, dU, dV; dXU = dX + dU;
dZ = dX + dU + dV. This module is pure numpy: arrays in, frozen dataclasses out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from gps_idg.maths import dual, lqr
from gps_idg.maths.cstep import (
    CStepConfig,
    KLProblem,
    _precision_to_covar,
    kl_problem,
)
from gps_idg.maths.dual import ConditionStepError, NonPositiveDefiniteError
from gps_idg.maths.idg import GameResult, game_backward
from gps_idg.errors import require
from gps_idg.maths.linear_gaussian import LinearGaussianPolicy

__all__ = [
    "GameCStepConfig",
    "GameCStepResult",
    "GameSaddle",
    "UnboundedAdversaryError",
    "NonPositiveDefiniteError",
    "game_step_at_eta",
    "kl_constrained_game_step",
]

_U_COVARIANCES = ("stage", "schur")


@dataclass(frozen=True)
class GameCStepConfig(CStepConfig):
    """Settings of the game C-step: the dual search on eta (``cstep.CStepConfig``; its
    max_iterations count adversary-unbounded tries too) and the players."""

    u_covariance: str = "stage"
    """The u player's covariance: "stage" = inv(Q~_uu) (exact for an adversary v(x)), or
    "schur" = inv(Q~_uu - Q~_uv Q~_vv^-1 Q~_vu) (smaller: as if v reacted to the sampled u)."""
    adversary_covar: float = 1e-4
    """Variance (v units squared) of the adversary's exploration noise, times the identity [dV, dV];
    it is part of the returned adversary and of the closed-loop marginals (z_mean, z_cov, KL)."""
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
    z_mean: np.ndarray
    """[..., T, dZ] closed-loop means of z = [x; u; v] under the fitted dynamics."""
    z_cov: np.ndarray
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
    z_mean: np.ndarray
    """[..., T, dZ] closed-loop means of z = [x; u; v] of the returned pair."""
    z_cov: np.ndarray
    """[..., T, dZ, dZ] closed-loop covariances of z of the returned pair."""


class UnboundedAdversaryError(ConditionStepError):
    """The adversary's problem (Q~_vv < 0) fails at every eta the search may use."""

    @staticmethod
    def describe(condition: int, eta: float) -> str:
        return (f"game C-step: the adversary's problem is unbounded (Q_vv not negative definite) for "
                f"condition {condition} at every admissible eta down to {eta:.3g}; gamma is below the "
                "critical value for this step: raise gamma")


# ---------------------------------------------------------------------- one pass at given etas
def _game_pass(p: KLProblem, idx: np.ndarray, eta: np.ndarray, omega: float
               ) -> tuple[GameResult, np.ndarray, np.ndarray]:
    """``game_backward`` on the augmented cost of entries idx [b] at multipliers eta [b].

    The pass runs in the coordinates relative to the reference (``KLProblem.augmented_cost``).
    Returns (the pass, whose Ku, ku are the changes du = Ku x + ku to the reference's action;
    the u player's gains Kr + Ku [b, T, dU, dX] and kr + ku [b, T, dU] in absolute coordinates).
    The v player's gains Kv, kv are the same in both coordinates.
    """
    game = game_backward(p.Fm_r[idx], p.fv_r[idx], *p.augmented_cost(idx, eta, omega), p.dU)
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


def _u_precision_chol(p: KLProblem, Qtt: np.ndarray, schur: bool) -> np.ndarray:
    """Lower Cholesky factor [b, T, dU, dU] of the u player's precision Q~_uu or S~_u."""
    iu = slice(p.dX, p.dX + p.dU)
    iv = slice(p.dX + p.dU, None)
    prec = Qtt[..., iu, iu]
    if schur:
        Quv = Qtt[..., iu, iv]
        prec = prec - Quv @ np.linalg.solve(Qtt[..., iv, iv], np.swapaxes(Quv, -1, -2))
    return np.linalg.cholesky(lqr.sym(prec))


def _closed_loop(
    p: KLProblem, idx: np.ndarray, K: np.ndarray, k: np.ndarray, S: np.ndarray,
    chol_prec: np.ndarray, Kv: np.ndarray, kv: np.ndarray, Sv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-loop z marginals and KL to the reference of entries idx with both players acting.

    v = Kv x + kv + nu, nu ~ N(0, Sv), substituted into the dynamics: x' = [Fx + Fv Kv, Fu] [x; u]
    + fv + Fv kv + w + Fv nu, then ``lqr.forward_gaussian`` with the u controller (K, k, S).

    Returns:
        (z_mean [b, T, dZ], z_cov [b, T, dZ, dZ], kl [b]).
    """
    dX, dU = p.dX, p.dU
    dXU = dX + dU
    Fm = p.Fm[idx]
    Fx, Fu, Fv = Fm[..., :dX], Fm[..., dX:dXU], Fm[..., dXU:]
    F_cl = np.concatenate([Fx + Fv @ Kv, Fu], axis=-1)
    f_cl = p.fv[idx] + np.einsum("...ij,...j->...i", Fv, kv)
    W_cl = p.dyn_covar[idx] + Fv @ Sv @ np.swapaxes(Fv, -1, -2)
    xu_mean, xu_cov = lqr.forward_gaussian(K, k, S, F_cl, f_cl, W_cl, p.x0mu[idx], p.x0sigma[idx])
    new = lqr.LinearGaussianGains(K=K, k=k, inv_pol_covar=chol_prec @ np.swapaxes(chol_prec, -1, -2))
    ref = lqr.LinearGaussianGains(K=p.Kr[idx], k=p.kr[idx], inv_pol_covar=p.Pr[idx])
    kl = lqr.traj_kl(new, ref, xu_mean, xu_cov).sum(axis=-1)
    # v = Kv x + kv + nu with nu independent of (x, u): append its moments to the [x; u] ones.
    m_x = xu_mean[..., :dX]
    cov_v_xu = Kv @ xu_cov[..., :dX, :]  # [b, T, dV, dXU]
    z_mean = np.concatenate([xu_mean, np.einsum("...ij,...j->...i", Kv, m_x) + kv], axis=-1)
    cov_vv = cov_v_xu[..., :dX] @ np.swapaxes(Kv, -1, -2) + Sv
    top = np.concatenate([xu_cov, np.swapaxes(cov_v_xu, -1, -2)], axis=-1)
    bottom = np.concatenate([cov_v_xu, lqr.sym(cov_vv)], axis=-1)
    return z_mean, np.concatenate([top, bottom], axis=-2), kl


def _reference_pair(p: KLProblem, idx: np.ndarray):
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
    p = kl_problem(dynamics, Cm, cv, reference, game=True)
    B = p.size
    idx = np.arange(B)
    game, Ku_abs, ku_abs = _game_pass(p, idx, p.per_entry(eta), config.max_ent_weight)
    ok = game.bounded_all
    Sv = np.broadcast_to(config.adversary_covar * np.eye(p.dV), (B, p.T, p.dV, p.dV))
    K, k, S, chol, Kv, kv = _reference_pair(p, idx)
    K, k, S, chol, Kv, kv = (a.copy() for a in (K, k, S, chol, Kv, kv))
    if ok.any():
        chol[ok] = _u_precision_chol(p, game.Qtt[ok], config.u_covariance == "schur")
        S[ok] = _precision_to_covar(chol[ok])
        K[ok], k[ok], Kv[ok], kv[ok] = Ku_abs[ok], ku_abs[ok], game.Kv[ok], game.kv[ok]
    z_mean, z_cov, kl = _closed_loop(p, idx, K, k, S, chol, Kv, kv, Sv)
    kl = np.where(ok, kl, 0.0)
    unflat = p.unflat
    game_u = GameResult(**{f: (unflat(getattr(game, f)) if isinstance(getattr(game, f), np.ndarray)
                               else getattr(game, f)) for f in GameResult.__dataclass_fields__})
    return GameSaddle(
        policy=LinearGaussianPolicy(unflat(K), unflat(k), unflat(S)),
        adversary=LinearGaussianPolicy(unflat(Kv), unflat(kv), unflat(Sv)),
        kl=unflat(kl), bounded=unflat(ok), u_ok=game_u.u_ok, v_ok=game_u.v_ok,
        z_mean=unflat(z_mean), z_cov=unflat(z_cov), game=game_u,
    )


# ---------------------------------------------------------------------- the dual search
class _GameOracle:
    """The game step's passes for ``dual.dual_search``: ``game_backward`` on the augmented game
    relative to the reference (v_fail where only Q~_vv fails, ``_classify``), and the KL under
    the closed-loop marginals of both players."""

    def __init__(self, p: KLProblem, config: GameCStepConfig):
        self.p, self.omega, self.schur = p, config.max_ent_weight, config.u_covariance == "schur"
        self.Sv = np.broadcast_to(config.adversary_covar * np.eye(p.dV), (p.size, p.T, p.dV, p.dV))

    def solve(self, idx: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray, dual.Rows]:
        """(u_fail [b], v_fail [b], the gains K, k, Kv, kv and the u precision's Cholesky factor
        of the rest)."""
        game, Ku_abs, ku_abs = _game_pass(self.p, idx, eta, self.omega)
        u_bad, v_bad = _classify(game.u_ok, game.v_ok)
        ok = ~u_bad & ~v_bad
        if not ok.any():
            return u_bad, v_bad, {}
        return u_bad, v_bad, {"K": Ku_abs[ok], "k": ku_abs[ok], "Kv": game.Kv[ok], "kv": game.kv[ok],
                              "chol": _u_precision_chol(self.p, game.Qtt[ok], self.schur)}

    def evaluate(self, idx: np.ndarray, gains: dual.Rows) -> tuple[np.ndarray, dual.Rows]:
        """(KL [b], the rows K, k, S, Kv, kv, z_mean, z_cov of the pairs)."""
        g = gains
        S = _precision_to_covar(g["chol"])
        z_mean, z_cov, kl = _closed_loop(self.p, idx, g["K"], g["k"], S, g["chol"], g["Kv"],
                                         g["kv"], self.Sv[idx])
        return kl, {"K": g["K"], "k": g["k"], "S": S, "Kv": g["Kv"], "kv": g["kv"],
                    "z_mean": z_mean, "z_cov": z_cov}

    def reference_rows(self, idx: np.ndarray) -> dual.Rows:
        """The rows of entries idx without a bounded pass: pbar, a zero adversary, their marginals."""
        K, k, S, chol, Kv, kv = _reference_pair(self.p, idx)
        z_mean, z_cov, _ = _closed_loop(self.p, idx, K, k, S, chol, Kv, kv, self.Sv[idx])
        return {"K": K, "k": k, "S": S, "Kv": Kv, "kv": kv, "z_mean": z_mean, "z_cov": z_cov}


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

    The search of ``cstep.kl_constrained_step`` (``dual.dual_search``, docs/gps.md, "The game
    C-step"), with what the adversary adds:

    1. ``game_backward`` on the augmented cost at eta. Where Q~_uu fails (at the latest failing
       step), eta is raised as in the single-player step (``NonPositiveDefiniteError`` at
       max_eta). Where only Q~_vv fails there, the adversary's problem is unbounded at this eta
       ("v_fail"): eta is too big (hi = eta); raising eta does not cure it.
    2. KL > epsilon is "eta too small" on the falling branch of KL(eta) but "eta too big" on the
       rising branch it can have just below an eta where the adversary becomes unbounded: a
       probe pass at eta (1 + 1e-4) tells them apart (rising if the probe's KL is not smaller,
       or the probe is unbounded).
    3. Stop without convergence where v_fail happens at min_eta or at a raised eta (no eta gives
       a saddle point), or where the bracket closes (hi < lo (1 + 1e-3)) against a hi that is
       rising or unbounded: the bound cannot be met by a bounded game, and the last pass sits
       at the smallest KL of a bounded game.

    The returned controllers and eta are those of the last bounded pass. An entry with none is
    ``bounded = False`` (reference controller, zero adversary, kl 0, the search's last eta), or
    ``UnboundedAdversaryError`` with ``config.raise_unbounded``.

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
    p = kl_problem(dynamics, Cm, cv, reference, game=True)
    oracle = _GameOracle(p, config)
    res = dual.dual_search(oracle, p.per_entry(epsilon), p.per_entry(eta0), config, probe_slope=True)
    s, kl = res.solution, res.kl.copy()
    missing = np.flatnonzero(~res.solved)
    if missing.size:
        if config.raise_unbounded:
            raise UnboundedAdversaryError(int(missing[0]), float(res.eta[missing[0]]))
        dual.store_rows(s, missing, oracle.reference_rows(missing), p.size)
        kl[missing] = 0.0
    s = {name: p.unflat(a) for name, a in s.items()}
    return GameCStepResult(
        policy=LinearGaussianPolicy(s["K"], s["k"], s["S"]),
        adversary=LinearGaussianPolicy(s["Kv"], s["kv"], p.unflat(oracle.Sv)),
        eta=p.unflat(np.where(res.solved, res.solution_eta, res.eta)),
        kl=p.unflat(kl),
        epsilon=p.unflat(p.per_entry(epsilon)),
        iterations=p.unflat(res.iterations),
        converged=p.unflat(res.converged),
        inactive=p.unflat(res.inactive),
        bounded=p.unflat(res.solved),
        unbounded_eta=p.unflat(res.unbounded_eta),
        z_mean=s["z_mean"],
        z_cov=s["z_cov"],
    )
