"""Time-varying LQR in GPS notation: backward pass, Gaussian forward pass, KL between controllers.

Notation (every array may lead with any batch axes ``...``, e.g. [M conditions] or [gammas]):

=====================  ==========================  =============================================
symbol                 shape                       meaning
=====================  ==========================  =============================================
T, dX, dU, dXU         ints                        steps, state size, control size, dX + dU
xu_t = [x_t; u_t]      [..., T, dXU]               state-action vector (absolute coordinates)
Fm, fv                 [..., T, dX, dXU], [..., T, dX]
                                                   dynamics  x_{t+1} = Fm_t xu_t + fv_t (+ w_t)
dyn_covar              [..., T, dX, dX]            covariance of w_t
Cm, cv                 [..., T, dXU, dXU], [..., T, dXU]
                                                   cost  0.5 xu_t' Cm_t xu_t + xu_t' cv_t (+ const)
Vxx, Vx, Vc            [..., T+1, dX, dX], [..., T+1, dX], [..., T+1]
                                                   value V_t(x) = 0.5 x' Vxx_t x + x' Vx_t + Vc_t;
                                                   index T is the terminal value (zero by default)
Qtt, Qt                [..., T, dXU, dXU], [..., T, dXU]
                                                   Q_t(xu) = 0.5 xu' Qtt_t xu + xu' Qt_t + const
K, k                   [..., T, dU, dX], [..., T, dU]
                                                   controller mean u_t = K_t x_t + k_t
pol_covar              [..., T, dU, dU]            controller covariance (= inverse of Q_uu in the
                                                   maximum-entropy / KL-constrained C-step)
xu_mean, xu_cov        [..., T, dXU], [..., T, dXU, dXU]
                                                   Gaussian state-action marginals
=====================  ==========================  =============================================

Backward recursion (``lqr_backward``), from V_T given (zero unless ``Vxx_final``/``Vx_final``)::

    Qtt_t = Cm_t + Fm_t' Vxx_{t+1} Fm_t
    Qt_t  = cv_t + Fm_t' (Vx_{t+1} + Vxx_{t+1} fv_t)
    Quu~  = Q_uu + reg I                                  (regularised; Cholesky checks it is PD)
    K_t = -Quu~^-1 Q_ux,   k_t = -Quu~^-1 Q_u
    Vxx_t = Q_xx + K' Q_uu K + K' Q_ux + Q_xu K           (value of the gain actually returned;
    Vx_t  = Q_x  + K' Q_uu k + K' Q_u  + Q_xu k            with reg = 0 it equals
                                                           Q_xx - Q_xu Q_uu^-1 Q_ux and
                                                           Q_x - Q_xu Q_uu^-1 Q_u)
    Vc_t  = Vc_{t+1} + fv' Vx_{t+1} + 0.5 fv' Vxx_{t+1} fv + 0.5 k' Q_uu k + k' Q_u

All blocks use the unregularised Q_uu except the gain solve, as in Tassa et al. (2012), so
Vxx/Vx are the exact quadratic value of the controller returned. ``dJ[..., t] = [k' Q_u,
0.5 k' Q_uu k]`` gives the expected cost change of a step alpha as alpha dJ0 + alpha^2 dJ1.
This is the LQ game of ``gps_idg.maths.idg`` without a maximiser (dV = 0): the readable
reference ``gps_idg.maths.reference`` spells out both, one step at a time.

The forward pass (``forward_gaussian``) and the KL (``traj_kl``) follow GPS's
``forward`` and ``traj_distr_kl``; see their docstrings.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

from gps_idg.maths.backward import (
    backend_module,
    expected_change,
    flatten_batch,
    q_blocks,
    value_constants,
)

__all__ = [
    "LQRResult",
    "LinearGaussianGains",
    "lqr_backward",
    "forward_gaussian",
    "traj_kl",
    "traj_kl_closed_form",
    "sym",
]


def sym(a: np.ndarray) -> np.ndarray:
    """Symmetric part 0.5 (a + a') over the last two axes."""
    return 0.5 * (a + np.swapaxes(a, -1, -2))


@dataclasses.dataclass(frozen=True)
class LinearGaussianGains:
    """A linear-Gaussian controller u ~ N(K x + k, pol_covar), given by covariance or precision.

    Exactly one of ``pol_covar`` and ``inv_pol_covar`` needs to be given; ``traj_kl`` accepts this,
    an ``LQRResult``, a policy object with the same attributes, or a plain ``(K, k, pol_covar)``.
    """

    K: np.ndarray
    """Feedback gains [..., T, dU, dX]."""
    k: np.ndarray
    """Feedforward terms [..., T, dU]."""
    pol_covar: np.ndarray | None = None
    """Action covariance [..., T, dU, dU], or None when ``inv_pol_covar`` is given."""
    inv_pol_covar: np.ndarray | None = None
    """Action precision [..., T, dU, dU], or None when ``pol_covar`` is given."""


@dataclasses.dataclass(frozen=True)
class LQRResult:
    """Output of ``lqr_backward``. Shapes as in the module notation block.

    ``Vc``, ``Qtt``, ``Qt``, ``Quu``, ``dJ``, ``pol_covar`` (inverse of the regularised Q_uu) and
    ``chol_pol_covar`` (its lower Cholesky factor) are computed on first access, batched over
    all steps, from the stored inputs and values (the time loop keeps only what it needs).
    """

    K: np.ndarray
    """Feedback gains [..., T, dU, dX]."""
    k: np.ndarray
    """Feedforward terms [..., T, dU]."""
    Vxx: np.ndarray
    """Value Hessians [..., T+1, dX, dX] (index T: terminal value)."""
    Vx: np.ndarray
    """Value gradients [..., T+1, dX]."""
    Quu_chol: np.ndarray
    """Lower Cholesky factor L of the regularised Q_uu + reg I [..., T, dU, dU] (I where ``pd``
    is False)."""
    Linv_T: np.ndarray
    """L^-T [..., T, dU, dU], so that pol_covar = Linv_T Linv_T'."""
    pd: np.ndarray
    """[..., T] bool: regularised Q_uu positive definite at that step."""
    reg: float
    """The control-space regulariser added to Q_uu."""
    Fm: np.ndarray
    """The input dynamics [..., T, dX, dX+dW] (broadcast to the batch shape; for the lazy Q)."""
    fv: np.ndarray
    """The input dynamics offsets [..., T, dX]."""
    Cm: np.ndarray
    """The input cost Hessians [..., T, dX+dW, dX+dW], as given (the pass and Qtt use sym(Cm))."""
    cv: np.ndarray
    """The input cost gradients [..., T, dX+dW]."""

    @property
    def pd_ok(self) -> np.ndarray:
        """[...] bool: Q_uu positive definite at every step (the result is a valid solution)."""
        return np.all(self.pd, axis=-1)

    @functools.cached_property
    def Quu(self) -> np.ndarray:
        """Regularised Q_uu + reg I [..., T, dU, dU] (= inv_pol_covar; I where ``pd`` is False)."""
        return self.Quu_chol @ np.swapaxes(self.Quu_chol, -1, -2)

    @property
    def inv_pol_covar(self) -> np.ndarray:
        """Alias of ``Quu`` [..., T, dU, dU], GPS's name for the controller precision."""
        return self.Quu

    @functools.cached_property
    def _q(self) -> tuple[np.ndarray, np.ndarray]:
        return q_blocks(self.Fm, self.fv, sym(self.Cm), self.cv, self.Vxx, self.Vx)

    @property
    def Qtt(self) -> np.ndarray:
        """Q-function Hessians [..., T, dXU, dXU] (unregularised)."""
        return self._q[0]

    @property
    def Qt(self) -> np.ndarray:
        """Q-function gradients [..., T, dXU]."""
        return self._q[1]

    @functools.cached_property
    def dJ(self) -> np.ndarray:
        """Expected-change coefficients [..., T, 2]: [k' Q_u, 0.5 k' Q_uu k] per step."""
        dX = self.K.shape[-1]
        return expected_change(self.k, self.Qt[..., dX:], self.Qtt[..., dX:, dX:])

    @functools.cached_property
    def Vc(self) -> np.ndarray:
        """Value constants [..., T+1] (absent cost constants excluded)."""
        return value_constants(self.fv, self.Vxx, self.Vx, self.dJ)

    @functools.cached_property
    def pol_covar(self) -> np.ndarray:
        """Inverse of the regularised Q_uu [..., T, dU, dU]."""
        return self.Linv_T @ np.swapaxes(self.Linv_T, -1, -2)

    @functools.cached_property
    def chol_pol_covar(self) -> np.ndarray:
        """Lower Cholesky factor of ``pol_covar`` [..., T, dU, dU]."""
        return np.linalg.cholesky(sym(self.pol_covar))

    @property
    def expected_reduction(self) -> np.ndarray:
        """[..., 2] sums of ``dJ`` over time."""
        return self.dJ.sum(axis=-2)


def lqr_backward(
    Fm: np.ndarray,
    fv: np.ndarray,
    Cm: np.ndarray,
    cv: np.ndarray,
    *,
    reg: float = 0.0,
    Vxx_final: np.ndarray | None = None,
    Vx_final: np.ndarray | None = None,
    backend: str = "compiled",
) -> LQRResult:
    """Finite-horizon time-varying LQR backward pass (see the module notation block).

    Args:
      Fm: dynamics matrices [..., T, dX, dXU].
      fv: dynamics offsets [..., T, dX].
      Cm: cost Hessians [..., T, dXU, dXU]; only the symmetric part ``sym(Cm)`` enters (the
        cost is 0.5 xu' Cm xu): both backends solve it (the compiled one forms it as it reads Cm,
        the reference symmetrises each step's copy), and ``Qtt`` is built from it.
      cv: cost gradients [..., T, dXU].
      reg: added to the diagonal of Q_uu before the gain solve (control-space regularisation).
      Vxx_final: terminal value Hessian [..., dX, dX] (default zero; its symmetric part enters).
      Vx_final: terminal value gradient [..., dX] (default zero).
      backend: "compiled" (default: the numba kernels of ``gps_idg.maths.kernels``) or
        "reference" (``gps_idg.maths.reference``: the readable per-step numpy recursion that
        the tests compare the kernels against; slow). The two agree to rounding.

    Returns:
      LQRResult. Where Q_uu + reg I is not positive definite at some step, ``pd`` is False there,
      that step's gains are set to zero (its value is then that of u = 0, so the pass runs on
      with finite numbers), ``Quu``/``Quu_chol`` hold the identity there, and ``pd_ok`` is False
      for that batch entry: its gains are not a solution. Nothing is raised.

    Implementation (compiled): per step one Cholesky factor L of Q_uu (+ reg I) and its
    inverse; with Y = L^-1 [Q_ux, Q_u]: [K, k] = -L^-T Y and, with reg = 0, Vxx = Q_xx -
    Y_x'Y_x, Vx = Q_x - Y_x'y_1 (symmetric by construction); the whole recursion of the batch
    is one kernel call.
    """
    Fm = np.asarray(Fm, dtype=float)
    fv = np.asarray(fv, dtype=float)
    Cm = np.asarray(Cm, dtype=float)
    cv = np.asarray(cv, dtype=float)
    if Fm.ndim < 3 or Fm.shape[-1] <= Fm.shape[-2]:
        raise ValueError(f"Fm must be [..., T, dX, dX+dU] with dU > 0, got {Fm.shape}")
    passes = backend_module(backend)
    batch = flatten_batch(Fm, fv, Cm, cv)
    out = passes.lqr_pass(*batch.arrays, float(reg), *batch.terminal(Vxx_final, Vx_final))
    K, k, Vxx, Vx, L, Lit, pd = batch.shaped(out)
    Fm, fv, Cm, cv = batch.inputs(Fm, fv, Cm, cv)
    return LQRResult(K=K, k=k, Vxx=Vxx, Vx=Vx, Quu_chol=L, Linv_T=Lit, pd=pd, reg=float(reg),
                     Fm=Fm, fv=fv, Cm=Cm, cv=cv)


def forward_gaussian(
    K: np.ndarray,
    k: np.ndarray,
    pol_covar: np.ndarray,
    Fm: np.ndarray,
    fv: np.ndarray,
    dyn_covar: np.ndarray,
    x0mu: np.ndarray,
    x0sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Propagate Gaussian state-action marginals of x' = Fm [x; u] + fv + w, u ~ N(Kx + k, S).

    Args:
      K, k, pol_covar: controller [..., T, dU, dX], [..., T, dU], [..., T, dU, dU].
      Fm, fv, dyn_covar: dynamics [..., T, dX, dXU], [..., T, dX], [..., T, dX, dX]
        (the last step's entries are not used).
      x0mu, x0sigma: initial state mean [..., dX] and covariance [..., dX, dX].

    Returns:
      (xu_mean [..., T, dXU], xu_cov [..., T, dXU, dXU]) with, at each t,
      xu_mean_t = [m; K m + k], xu_cov_t = [[S, S K'], [K S, K S K' + pol_covar]] for the state
      marginal N(m, S), and m_{t+1} = Fm xu_mean_t + fv, S_{t+1} = Fm xu_cov_t Fm' + dyn_covar_t.
    """
    K, k, pol_covar, Fm, fv, dyn_covar, x0mu, x0sigma = (
        np.asarray(a, dtype=float) for a in (K, k, pol_covar, Fm, fv, dyn_covar, x0mu, x0sigma)
    )
    T, dU, dX = K.shape[-3:]
    lead = np.broadcast_shapes(
        K.shape[:-3], k.shape[:-2], pol_covar.shape[:-3], Fm.shape[:-3], fv.shape[:-2],
        dyn_covar.shape[:-3], x0mu.shape[:-1], x0sigma.shape[:-2],
    )
    dXU = dX + dU
    xu_mean = np.empty(lead + (T, dXU))
    xu_cov = np.empty(lead + (T, dXU, dXU))
    m = np.broadcast_to(x0mu, lead + (dX,))
    S = np.broadcast_to(x0sigma, lead + (dX, dX))
    for t in range(T):
        Kt = K[..., t, :, :]
        SKt = S @ np.swapaxes(Kt, -1, -2)
        xu_mean[..., t, :dX] = m
        xu_mean[..., t, dX:] = (Kt @ m[..., None])[..., 0] + k[..., t, :]
        xu_cov[..., t, :dX, :dX] = S
        xu_cov[..., t, :dX, dX:] = SKt
        xu_cov[..., t, dX:, :dX] = np.swapaxes(SKt, -1, -2)
        xu_cov[..., t, dX:, dX:] = Kt @ SKt + pol_covar[..., t, :, :]
        if t < T - 1:
            F = Fm[..., t, :, :]
            m = (F @ xu_mean[..., t, :, None])[..., 0] + fv[..., t, :]
            S = sym(F @ xu_cov[..., t, :, :] @ np.swapaxes(F, -1, -2) + dyn_covar[..., t, :, :])
    return xu_mean, xu_cov


def _unpack_controller(c: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(K, k, precision, chol of covariance or None, logdet of covariance) of a controller."""
    if isinstance(c, tuple):
        K, k, cov = c
        prec = None
    else:
        K, k = c.K, c.k
        prec = getattr(c, "inv_pol_covar", None)
        cov = None if prec is not None else c.pol_covar
    K = np.asarray(K, dtype=float)
    k = np.asarray(k, dtype=float)
    if prec is not None:
        prec = sym(np.asarray(prec, dtype=float))
        L = np.linalg.cholesky(prec)
        logdet_cov = -2.0 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
    else:
        cov = sym(np.asarray(cov, dtype=float))
        L = np.linalg.cholesky(cov)
        logdet_cov = 2.0 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(-1)
        eye = np.broadcast_to(np.eye(cov.shape[-1]), cov.shape)
        linv = np.linalg.solve(L, eye)
        prec = np.swapaxes(linv, -1, -2) @ linv
    return K, k, prec, logdet_cov


def _expected_loglik(K, k, prec, logdet_cov, xu_mean, xu_cov):
    """E_{[x;u] ~ N(xu_mean, xu_cov)} [log N(u; K x + k, cov)] + 0.5 dU log(2 pi), batched
    [..., T]."""
    dU, dX = K.shape[-2:]
    A = np.concatenate([-K, np.broadcast_to(np.eye(dU), K.shape[:-1] + (dU,))], axis=-1)
    r = (A @ xu_mean[..., None])[..., 0] - k
    ASA = A @ xu_cov @ np.swapaxes(A, -1, -2)
    quad = np.einsum("...i,...ij,...j->...", r, prec, r) + np.einsum("...ij,...ji->...", prec, ASA)
    return -0.5 * quad - 0.5 * logdet_cov


def traj_kl(
    new: Any, prev: Any, xu_mean: np.ndarray, xu_cov: np.ndarray, *, clip: bool = True
) -> np.ndarray:
    """Per-step KL divergence between two linear-Gaussian controllers under given marginals.

    kl_t = E_{[x;u] ~ N(xu_mean_t, xu_cov_t)} [log p_new(u | x) - log p_prev(u | x)], GPS's
    ``traj_distr_kl``. When (xu_mean, xu_cov) are the new controller's own marginals (from
    ``forward_gaussian``) this is E_x KL(p_new(.|x) || p_prev(.|x)) >= 0 exactly, the
    per-step term of KL(p_new(tau) || p_prev(tau)) under shared dynamics.

    Args:
      new, prev: controllers: ``(K, k, pol_covar)`` tuples, or objects with ``K``, ``k`` and
        ``inv_pol_covar`` (used if present and not None) or ``pol_covar`` (LQRResult,
        LinearGaussianGains, policy objects). Shapes [..., T, dU, dX], [..., T, dU],
        [..., T, dU, dU].
      xu_mean, xu_cov: state-action marginals [..., T, dXU], [..., T, dXU, dXU].
      clip: clip negative values (rounding) at zero, as GPS does.

    Returns:
      kl [..., T].
    """
    xu_mean = np.asarray(xu_mean, dtype=float)
    xu_cov = np.asarray(xu_cov, dtype=float)
    Kn, kn, Pn, ldn = _unpack_controller(new)
    Kp, kp, Pp, ldp = _unpack_controller(prev)
    kl = (_expected_loglik(Kn, kn, Pn, ldn, xu_mean, xu_cov)
          - _expected_loglik(Kp, kp, Pp, ldp, xu_mean, xu_cov))
    return np.maximum(kl, 0.0) if clip else kl


def traj_kl_closed_form(new: Any, prev: Any, x_mean: np.ndarray, x_cov: np.ndarray) -> np.ndarray:
    """E_{x ~ N(x_mean, x_cov)} KL(N(K_n x + k_n, S_n) || N(K_p x + k_p, S_p)) per step [..., T].

    0.5 [tr(P_p S_n) - dU + logdet S_p - logdet S_n + E (dK x + dk)' P_p (dK x + dk)] with
    dK = K_n - K_p, dk = k_n - k_p, P_p = S_p^-1; x_mean [..., T, dX], x_cov [..., T, dX, dX].
    A second, independent formula for ``traj_kl`` (equal when the marginals are the new
    controller's own).
    """
    Kn, kn, Pn, ldn = _unpack_controller(new)
    Kp, kp, Pp, ldp = _unpack_controller(prev)
    dU = Kn.shape[-2]
    Sn = np.linalg.inv(Pn)
    dK = Kn - Kp
    dm = (dK @ np.asarray(x_mean)[..., None])[..., 0] + (kn - kp)
    quad = np.einsum("...i,...ij,...j->...", dm, Pp, dm)
    quad = quad + np.einsum("...ij,...ji->...", Pp, dK @ x_cov @ np.swapaxes(dK, -1, -2))
    return 0.5 * (np.einsum("...ij,...ji->...", Pp, Sn) - dU + ldp - ldn + quad)
