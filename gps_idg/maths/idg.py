"""Two-player zero-sum LQ game backward pass (exact saddle point) and the critical gamma.

Notation (batch axes ``...`` lead every array; see also ``gps_idg.maths.lqr``):

==================  ===============================  ===========================================
symbol              shape                            meaning
==================  ===============================  ===========================================
dX, dU, dV          ints                             state, minimiser (u), maximiser (v) sizes
z_t = [x; u; v]     [..., T, dX+dU+dV]               state-action vector (absolute coordinates)
Fm, fv              [..., T, dX, dX+dU+dV], [..., T, dX]
                                                     x_{t+1} = Fm_t z_t + fv_t
Cm, cv              [..., T, dZ, dZ], [..., T, dZ]   stage cost 0.5 z' Cm z + z' cv (dZ = dX+dU+dV);
                                                     the u player minimises, the v player maximises
Qtt, Qt             [..., T, dZ, dZ], [..., T, dZ]   Q_t(z) = 0.5 z' Qtt z + z' Qt + const
Ku, ku / Kv, kv     [..., T, dU|dV, dX], [..., T, dU|dV]
                                                     saddle-point policies u = Ku x + ku,
                                                     v = Kv x + kv
Vxx, Vx, Vc         [..., T+1, dX, dX], [..., T+1, dX], [..., T+1]
                                                     game value V_t(x) = 0.5 x'Vxx x + x'Vx + Vc
==================  ===============================  ===========================================

At each step, Qtt = Cm + Fm' Vxx' Fm, Qt = cv + Fm' (Vx' + Vxx' fv) (primes: step t+1), and the
stationarity system of min_u max_v Q is solved jointly and exactly,

    [Quu  Quv] [Ku ku]     [Qux Qu]
    [Qvu  Qvv] [Kv kv] = - [Qvx Qv],

which is the Schur-complement solution (docs/idg.md): with S_u = Quu - Quv Qvv^-1 Qvu and
S_v = Qvv - Qvu Quu^-1 Quv,

    Ku = -S_u^-1 (Qux - Quv Qvv^-1 Qvx),   ku = -S_u^-1 (Qu - Quv Qvv^-1 Qv),
    Kv = -S_v^-1 (Qvx - Qvu Quu^-1 Qux),   kv = -S_v^-1 (Qv - Qvu Quu^-1 Qu).

Saddle condition. We require Quu > 0 and Qvv < 0 at every step: the stage Q is then strictly
convex in u for every v and strictly concave in v for every u, which implies S_u > 0 and S_v < 0,
so min_u max_v and max_v min_u agree and the point above is the unique saddle point. (For the
min-max order alone, Qvv < 0 and S_u > 0 would suffice; for max-min, Quu > 0 and S_v < 0.)
``v_ok`` is the maximiser's condition Qvv < 0 (the adversary's problem is bounded), ``u_ok``
the minimiser's Quu > 0, both on the unregularised blocks; ``bounded = u_ok & v_ok & solved``.

Regularisation adds +mu_u I to Quu and -mu_v I to Qvv in the solve only: ``solved`` says that
the regularised solve went through (Quu + mu_u I > 0, Qvv - mu_v I < 0, S_u + mu_u I > 0), the
saddle flags stay those of the unregularised Q (a regulariser can make Qvv - mu_v I < 0 where
the game has no saddle). The value uses the unregularised blocks with the gains actually
returned, so it is the exact value of that policy pair:

    Vxx = Qxx + Ku'Quu Ku + Kv'Qvv Kv + Ku'Qux + Qxu Ku + Kv'Qvx + Qxv Kv + Ku'Quv Kv + Kv'Qvu Ku
    Vx  = Qx + Ku'Qu + Kv'Qv + Ku'Quu ku + Kv'Qvv kv + Qxu ku + Qxv kv + Ku'Quv kv + Kv'Qvu ku
    dJ  = [ku'Qu + kv'Qv,  0.5 ku'Quu ku + 0.5 kv'Qvv kv + ku'Quv kv]
    Vc  = Vc' + fv'Vx' + 0.5 fv'Vxx' fv + dJ0 + dJ1.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from gps_idg.maths.backward import (
    backend_module,
    expected_change,
    flatten_batch,
    q_blocks,
    value_constants,
)
from gps_idg.maths.lqr import lqr_backward, sym

__all__ = ["GameResult", "game_backward", "critical_gamma", "CriticalGamma", "closed_loop_hinf_sq"]


@dataclasses.dataclass(frozen=True)
class GameResult:
    """Output of ``game_backward``. Shapes in the module notation block.

    ``Vc``, ``Qtt``, ``Qt`` and ``dJ`` are computed on first access, batched over all steps.
    """

    Ku: np.ndarray
    """Minimiser feedback gains [..., T, dU, dX]."""
    ku: np.ndarray
    """Minimiser feedforward [..., T, dU]."""
    Kv: np.ndarray
    """Maximiser feedback gains [..., T, dV, dX]."""
    kv: np.ndarray
    """Maximiser feedforward [..., T, dV]."""
    Vxx: np.ndarray
    """Game value Hessians [..., T+1, dX, dX]."""
    Vx: np.ndarray
    """Game value gradients [..., T+1, dX]."""
    u_ok: np.ndarray
    """[..., T] bool: Quu positive definite (unregularised, whatever mu_u)."""
    v_ok: np.ndarray
    """[..., T] bool: Qvv negative definite (unregularised, whatever mu_v: the adversary's stage
    problem is bounded)."""
    solved: np.ndarray
    """[..., T] bool: the regularised solve went through (Quu + mu_u I > 0, Qvv - mu_v I < 0,
    S_u + mu_u I > 0); where False both players' gains are zero. With mu_u = mu_v = 0 it is
    ``u_ok & v_ok`` (up to rounding in S_u)."""
    mu_u: float
    """Regulariser added to Quu."""
    mu_v: float
    """Regulariser subtracted from Qvv."""
    Fm: np.ndarray
    """The input dynamics [..., T, dX, dX+dW] (broadcast to the batch shape; for the lazy Q)."""
    fv: np.ndarray
    """The input dynamics offsets [..., T, dX]."""
    Cm: np.ndarray
    """The input cost Hessians [..., T, dX+dW, dX+dW], as given (the pass and Qtt use sym(Cm))."""
    cv: np.ndarray
    """The input cost gradients [..., T, dX+dW]."""

    @property
    def bounded(self) -> np.ndarray:
        """[..., T] bool: the unregularised stage game of this pass has its saddle point at that
        step (u_ok and v_ok), and the solve went through (solved)."""
        return self.u_ok & self.v_ok & self.solved

    @property
    def bounded_all(self) -> np.ndarray:
        """[...] bool: a saddle at every step; with mu_u = mu_v = 0 the result is then the
        game's solution. (A regularised pass can be ``solved_all`` without being bounded.)"""
        return np.all(self.bounded, axis=-1)

    @property
    def solved_all(self) -> np.ndarray:
        """[...] bool: the regularised solve went through at every step (gains everywhere)."""
        return np.all(self.solved, axis=-1)

    @property
    def K(self) -> np.ndarray:
        """Joint gains [..., T, dU+dV, dX] = [Ku; Kv]."""
        return np.concatenate([self.Ku, self.Kv], axis=-2)

    @property
    def k(self) -> np.ndarray:
        """Joint feedforward [..., T, dU+dV] = [ku; kv]."""
        return np.concatenate([self.ku, self.kv], axis=-1)

    @functools.cached_property
    def _q(self) -> tuple[np.ndarray, np.ndarray]:
        return q_blocks(self.Fm, self.fv, sym(self.Cm), self.cv, self.Vxx, self.Vx)

    @property
    def Qtt(self) -> np.ndarray:
        """Q Hessians [..., T, dZ, dZ] (unregularised)."""
        return self._q[0]

    @property
    def Qt(self) -> np.ndarray:
        """Q gradients [..., T, dZ]."""
        return self._q[1]

    @functools.cached_property
    def dJ(self) -> np.ndarray:
        """[..., T, 2] coefficients of the expected change alpha dJ0 + alpha^2 dJ1 of a step
        alpha: [kw' Q_w, 0.5 kw' Q_ww kw] with kw = [ku; kv] (includes ku' Q_uv kv)."""
        dX = self.Ku.shape[-1]
        return expected_change(self.k, self.Qt[..., dX:], self.Qtt[..., dX:, dX:])

    @functools.cached_property
    def Vc(self) -> np.ndarray:
        """Game value constants [..., T+1]."""
        return value_constants(self.fv, self.Vxx, self.Vx, self.dJ)

    @property
    def expected_change(self) -> np.ndarray:
        """[..., 2] sums of ``dJ`` over time."""
        return self.dJ.sum(axis=-2)


def game_backward(
    Fm: np.ndarray,
    fv: np.ndarray,
    Cm: np.ndarray,
    cv: np.ndarray,
    dU: int,
    *,
    mu_u: float = 0.0,
    mu_v: float = 0.0,
    Vxx_final: np.ndarray | None = None,
    Vx_final: np.ndarray | None = None,
    backend: str = "compiled",
) -> GameResult:
    """Backward pass of the zero-sum LQ game min_u max_v (module notation block).

    Args:
      Fm: dynamics [..., T, dX, dX+dU+dV]; fv: offsets [..., T, dX].
      Cm: stage cost Hessians [..., T, dZ, dZ] (only ``lqr.sym(Cm)`` enters, as in
        ``lqr_backward``); cv: gradients [..., T, dZ].
      dU: size of the minimiser's control; dV = dZ - dX - dU >= 1.
      mu_u, mu_v: >= 0; Quu + mu_u I and Qvv - mu_v I are used in the solve (``solved``); the
        saddle flags ``u_ok``, ``v_ok`` are those of the unregularised Quu, Qvv.
      Vxx_final, Vx_final: terminal value [..., dX, dX], [..., dX] (default zero).
      backend: "compiled" (default: ``kernels.game_pass``) or "reference" (the readable
        per-step recursion of ``gps_idg.maths.reference`` that the tests compare against).

    Returns:
      GameResult. At steps where the (regularised) solve fails (``solved`` False), both players'
      gains are set to zero there (the value is then that of u = 0, v = 0 at that step, so the
      pass runs on with finite numbers). A batch entry is the game's solution where mu_u = mu_v
      = 0 and ``bounded_all``; with a regulariser, ``bounded_all`` still reports the saddle
      condition of the unregularised blocks. Nothing is raised.

    Implementation (compiled; the Schur-complement solution, by elimination): with Lv Lv' =
    -Qvv~ and Yv = Lv^-1 [Qvx Qv], the maximised Q in (u, x) has u rows R~u = [Qux Qu] +
    Yv_u' Yv and Hessian S_u = Quu~ + Yv_u'Yv_u (Yv_u = Lv^-1 Qvu); with Lu Lu' = S_u and
    Yu = Lu^-1 R~u: [Ku ku] = -Lu^-T Yu, [Kv kv] = Lv^-T (Yv_u [Ku ku] + Yv), and Vxx = Qxx +
    Yv_x'Yv_x - Yu_x'Yu_x, Vx = Qx + Yv_x'yv_1 - Yu_x'yu_1. Three Cholesky factorisations per
    step (Quu for the check, -Qvv~ and S_u~ with their inverses), and with a regulariser the
    checks of both the unregularised blocks (the flags) and the regularised ones (the solve);
    the whole recursion of the batch is one kernel call.
    """
    Fm = np.asarray(Fm, dtype=float)
    fv = np.asarray(fv, dtype=float)
    Cm = np.asarray(Cm, dtype=float)
    cv = np.asarray(cv, dtype=float)
    if Fm.ndim < 3:
        raise ValueError(f"Fm must be [..., T, dX, dX+dU+dV], got {Fm.shape}")
    dV = Fm.shape[-1] - Fm.shape[-2] - dU
    if dU < 1 or dV < 1:
        raise ValueError(f"need dU >= 1 and dV >= 1, got Fm {Fm.shape} with dU = {dU}")
    if mu_u < 0 or mu_v < 0:
        raise ValueError("mu_u and mu_v must be >= 0")
    passes = backend_module(backend)
    batch = flatten_batch(Fm, fv, Cm, cv)
    out = passes.game_pass(*batch.arrays, int(dU), float(mu_u), float(mu_v),
                           *batch.terminal(Vxx_final, Vx_final))
    Kw, kw, Vxx, Vx, u_ok, v_ok, solved = batch.shaped(out)
    Fm, fv, Cm, cv = batch.inputs(Fm, fv, Cm, cv)
    return GameResult(
        Ku=Kw[..., :dU, :], ku=kw[..., :dU], Kv=Kw[..., dU:, :], kv=kw[..., dU:], Vxx=Vxx, Vx=Vx,
        u_ok=u_ok, v_ok=v_ok, solved=solved, mu_u=float(mu_u), mu_v=float(mu_v), Fm=Fm, fv=fv,
        Cm=Cm, cv=cv,
    )


@dataclasses.dataclass(frozen=True)
class CriticalGamma:
    """Output of ``critical_gamma``."""

    gamma: float
    """Upper end of the final bracket: the smallest bounded gamma found (within rtol)."""
    lower: float
    """Lower end of the final bracket (unbounded there)."""
    evaluations: int
    """Number of backward passes run (each batched over ``grid`` gammas)."""


def _bounded_for_gammas(gammas, A, B, E, Q, R, K, T, Qf):
    """[G] bool: adversary's problem bounded over horizon T, for each gamma (one batched pass)."""
    dX, dV = E.shape
    G = gammas.shape[0]
    Qf_ = np.zeros((dX, dX)) if Qf is None else Qf
    if K is not None:  # fixed policy: one-player maximiser on x' = (A + BK) x + E v
        Acl = A + B @ K
        Qcl = Q + K.T @ R @ K
        Fm = np.broadcast_to(np.c_[Acl, E], (T, dX, dX + dV))
        Cm = np.zeros((G, T, dX + dV, dX + dV))
        Cm[:, :, :dX, :dX] = Qcl
        Cm[:, :, dX:, dX:] = -gammas[:, None, None, None] * np.eye(dV)
        # max_v J = -min_v (-J): the maximiser's problem is bounded iff -Qvv > 0 at every step.
        res = lqr_backward(Fm, np.zeros((T, dX)), -Cm, np.zeros((T, dX + dV)), Vxx_final=-Qf_)
        return res.pd_ok
    dU = B.shape[1]
    dZ = dX + dU + dV
    Fm = np.broadcast_to(np.c_[A, B, E], (T, dX, dZ))
    Cm = np.zeros((G, T, dZ, dZ))
    Cm[:, :, :dX, :dX] = Q
    Cm[:, :, dX:dX + dU, dX:dX + dU] = R
    Cm[:, :, dX + dU:, dX + dU:] = -gammas[:, None, None, None] * np.eye(dV)
    res = game_backward(Fm, np.zeros((T, dX)), Cm, np.zeros((T, dZ)), dU, Vxx_final=Qf_)
    return res.bounded_all


def critical_gamma(
    A: np.ndarray,
    B: np.ndarray,
    E: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    K: np.ndarray | None,
    T: int,
    *,
    Qf: np.ndarray | None = None,
    bracket: tuple[float, float] = (1e-8, 1e8),
    rtol: float = 1e-6,
    grid: int = 16,
) -> CriticalGamma:
    """Smallest gamma for which the adversary's problem over horizon T is bounded.

    System x' = A x + B u + E v, stage cost 0.5 x'Q x + 0.5 u'R u - 0.5 gamma v'v, final cost
    0.5 x_T' Qf x_T (default 0). With a fixed policy u = K x the adversary solves a one-player
    maximisation (bounded iff Qvv < 0 at every step of its backward pass); with ``K=None`` the
    u player minimises in the game (bounded iff the saddle condition holds at every step).
    Boundedness is monotone in gamma, so a bracketing search applies: each round evaluates
    ``grid`` log-spaced gammas in one batched backward pass and keeps the sub-bracket where the
    answer changes, until upper / lower - 1 < rtol. For a stable closed loop and large T the
    result tends to ||C (zI - A - BK)^-1 E||_inf^2 with C'C = Q + K'RK (``closed_loop_hinf_sq``).

    Args:
      A [dX, dX], B [dX, dU], E [dX, dV], Q [dX, dX] (>= 0), R [dU, dU] (> 0), K [dU, dX] or None.
      T: horizon. bracket: (lower, upper) initial search interval. rtol: relative bracket width.
      grid: gammas per batched pass (>= 2).

    Raises:
      ValueError: if the adversary is bounded already at bracket[0] or unbounded at bracket[1].
    """
    A, B, E, Q, R = (np.asarray(a, dtype=float) for a in (A, B, E, Q, R))
    K = None if K is None else np.asarray(K, dtype=float)
    lo, hi = float(bracket[0]), float(bracket[1])
    ends = _bounded_for_gammas(np.array([lo, hi]), A, B, E, Q, R, K, T, Qf)
    if ends[0] or not ends[1]:
        raise ValueError(f"bracket {bracket} does not contain the critical gamma (bounded: {ends})")
    evaluations = 1
    while hi / lo - 1.0 > rtol:
        g = np.geomspace(lo, hi, grid + 2)[1:-1]
        ok = _bounded_for_gammas(g, A, B, E, Q, R, K, T, Qf)
        evaluations += 1
        first = int(np.argmax(ok)) if ok.any() else grid
        hi = g[first] if first < grid else hi
        lo = g[first - 1] if first > 0 else lo
    return CriticalGamma(gamma=hi, lower=lo, evaluations=evaluations)


def closed_loop_hinf_sq(
    Acl: np.ndarray, E: np.ndarray, C: np.ndarray, *, n_freq: int = 4096, refine: int = 3
) -> float:
    """Squared H-infinity norm of G(z) = C (zI - Acl)^-1 E by a frequency sweep on the unit circle.

    The maximum singular value is sampled on ``n_freq`` frequencies in [0, pi] and the peak is
    refined ``refine`` times on a finer grid around the best frequency. Acl must be stable.
    """
    Acl, E, C = (np.asarray(a, dtype=float) for a in (Acl, E, C))
    n = Acl.shape[0]

    def peak(omegas):
        z = np.exp(1j * omegas)[:, None, None]
        G = C @ np.linalg.solve(z * np.eye(n) - Acl, np.broadcast_to(E, (len(omegas),) + E.shape))
        s = np.linalg.svd(G, compute_uv=False)[:, 0]
        i = int(np.argmax(s))
        return omegas[i], s[i]

    omegas = np.linspace(0.0, np.pi, n_freq)
    w, s = peak(omegas)
    width = np.pi / n_freq
    for _ in range(refine):
        w, s = peak(np.clip(np.linspace(w - 2 * width, w + 2 * width, 401), 0.0, np.pi))
        width /= 100
    return float(s**2)
