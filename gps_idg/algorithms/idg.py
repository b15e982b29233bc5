"""Two-player zero-sum LQ game backward pass (exact saddle point) and the critical gamma.

Notation (batch axes ``...`` lead every array; see also ``gps_idg.algorithms.lqr``):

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
                                                     saddle-point policies u = Ku x + ku, v = Kv x + kv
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
the minimiser's Quu > 0, ``bounded = u_ok & v_ok``.

Regularisation adds +mu_u I to Quu and -mu_v I to Qvv in the solve (and the checks). The value
uses the unregularised blocks with the gains actually returned, so it is the exact value of that
policy pair:

    Vxx = Qxx + Ku'Quu Ku + Kv'Qvv Kv + Ku'Qux + Qxu Ku + Kv'Qvx + Qxv Kv + Ku'Quv Kv + Kv'Qvu Ku
    Vx  = Qx + Ku'Qu + Kv'Qv + Ku'Quu ku + Kv'Qvv kv + Qxu ku + Qxv kv + Ku'Quv kv + Kv'Qvu ku
    dV  = [ku'Qu + kv'Qv,  0.5 ku'Quu ku + 0.5 kv'Qvv kv + ku'Quv kv]
    Vc  = Vc' + fv'Vx' + 0.5 fv'Vxx' fv + dV0 + dV1.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gps_idg.algorithms.lqr import _safe_cholesky, lqr_backward, sym

__all__ = ["GameResult", "game_backward", "critical_gamma", "CriticalGamma", "closed_loop_hinf_sq"]


@dataclasses.dataclass(frozen=True)
class GameResult:
    """Output of ``game_backward``. Shapes in the module notation block."""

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
    Vc: np.ndarray
    """Game value constants [..., T+1]."""
    Qtt: np.ndarray
    """Q Hessians [..., T, dZ, dZ] (unregularised)."""
    Qt: np.ndarray
    """Q gradients [..., T, dZ]."""
    dV: np.ndarray
    """[..., T, 2] coefficients of the expected change alpha dV0 + alpha^2 dV1 of a step alpha."""
    u_ok: np.ndarray
    """[..., T] bool: Quu + mu_u I positive definite."""
    v_ok: np.ndarray
    """[..., T] bool: Qvv - mu_v I negative definite (the adversary's stage problem is bounded)."""
    mu_u: float
    """Regulariser added to Quu."""
    mu_v: float
    """Regulariser subtracted from Qvv."""

    @property
    def bounded(self) -> np.ndarray:
        """[..., T] bool: the saddle point exists at that step (u_ok and v_ok)."""
        return self.u_ok & self.v_ok

    @property
    def bounded_all(self) -> np.ndarray:
        """[...] bool: the saddle point exists at every step (the result is a valid solution)."""
        return np.all(self.bounded, axis=-1)

    @property
    def K(self) -> np.ndarray:
        """Joint gains [..., T, dU+dV, dX] = [Ku; Kv]."""
        return np.concatenate([self.Ku, self.Kv], axis=-2)

    @property
    def k(self) -> np.ndarray:
        """Joint feedforward [..., T, dU+dV] = [ku; kv]."""
        return np.concatenate([self.ku, self.kv], axis=-1)

    @property
    def expected_change(self) -> np.ndarray:
        """[..., 2] sums of ``dV`` over time."""
        return self.dV.sum(axis=-2)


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
) -> GameResult:
    """Backward pass of the zero-sum LQ game min_u max_v (module notation block).

    Args:
      Fm: dynamics [..., T, dX, dX+dU+dV]; fv: offsets [..., T, dX].
      Cm: stage cost Hessians [..., T, dZ, dZ] (symmetrised here); cv: gradients [..., T, dZ].
      dU: size of the minimiser's control; dV = dZ - dX - dU >= 1.
      mu_u, mu_v: >= 0; Quu + mu_u I and Qvv - mu_v I are used in the solve.
      Vxx_final, Vx_final: terminal value [..., dX, dX], [..., dX] (default zero).

    Returns:
      GameResult. At steps where the saddle condition fails (``bounded`` False), both players'
      gains are set to zero there (the value is then that of u = 0, v = 0 at that step, so the
      pass runs on with finite numbers); the result of that batch entry is not a solution
      (``bounded_all`` False). Nothing is raised.
    """
    Fm = np.asarray(Fm, dtype=float)
    fv = np.asarray(fv, dtype=float)
    Cm = np.asarray(Cm, dtype=float)
    cv = np.asarray(cv, dtype=float)
    *lead, T, dX, dZ = Fm.shape
    dW = dZ - dX
    dV = dW - dU
    if dU < 1 or dV < 1:
        raise ValueError(f"need dU >= 1 and dV >= 1, got Fm {Fm.shape} with dU = {dU}")
    if fv.shape[-2:] != (T, dX) or Cm.shape[-3:] != (T, dZ, dZ) or cv.shape[-2:] != (T, dZ):
        raise ValueError(
            f"inconsistent shapes Fm {Fm.shape}, fv {fv.shape}, Cm {Cm.shape}, cv {cv.shape}"
        )
    if mu_u < 0 or mu_v < 0:
        raise ValueError("mu_u and mu_v must be >= 0")
    lead = np.broadcast_shapes(tuple(lead), fv.shape[:-2], Cm.shape[:-3], cv.shape[:-2])
    B = int(np.prod(lead, dtype=int))

    def flat(a, tail):
        return np.broadcast_to(a, lead + tail).reshape((B,) + tail)

    Fm_b = flat(Fm, (T, dX, dZ))
    fv_b = flat(fv, (T, dX))
    Cm_b = flat(sym(Cm), (T, dZ, dZ))
    cv_b = flat(cv, (T, dZ))

    Vxx = np.zeros((B, T + 1, dX, dX))
    Vx = np.zeros((B, T + 1, dX))
    Vc = np.zeros((B, T + 1))
    if Vxx_final is not None:
        Vxx[:, T] = flat(sym(np.asarray(Vxx_final, dtype=float)), (dX, dX))
    if Vx_final is not None:
        Vx[:, T] = flat(np.asarray(Vx_final, dtype=float), (dX,))
    Qtt = np.empty((B, T, dZ, dZ))
    Qt = np.empty((B, T, dZ))
    Kw = np.empty((B, T, dW, dX))
    kw = np.empty((B, T, dW))
    dVs = np.empty((B, T, 2))
    u_ok = np.empty((B, T), dtype=bool)
    v_ok = np.empty((B, T), dtype=bool)
    reg = np.diag(np.r_[np.full(dU, float(mu_u)), np.full(dV, -float(mu_v))])
    use_reg = bool(mu_u or mu_v)
    fallback = np.diag(np.r_[np.ones(dU), -np.ones(dV)])  # any invertible stand-in (gains zeroed)
    ix, iw = slice(None, dX), slice(dX, None)
    iu, iv = slice(0, dU), slice(dU, None)

    for t in range(T - 1, -1, -1):
        F = Fm_b[:, t]
        Ft = np.swapaxes(F, -1, -2)
        Vxx_n = Vxx[:, t + 1]
        Vx_n = Vx[:, t + 1]
        f = fv_b[:, t]
        Vf_n = (Vxx_n @ f[..., None])[..., 0]
        Q2 = Cm_b[:, t] + Ft @ Vxx_n @ F
        Q2 = 0.5 * (Q2 + np.swapaxes(Q2, -1, -2))
        Q1 = cv_b[:, t] + (Ft @ (Vx_n + Vf_n)[..., None])[..., 0]
        Qtt[:, t] = Q2
        Qt[:, t] = Q1
        Qww = Q2[:, iw, iw]
        Qwx = Q2[:, iw, ix]
        Qw = Q1[:, iw]
        H = Qww + reg if use_reg else Qww
        _, ok_u = _safe_cholesky(H[:, iu, iu])
        _, ok_v = _safe_cholesky(-H[:, iv, iv])
        u_ok[:, t] = ok_u
        v_ok[:, t] = ok_v
        ok = ok_u & ok_v
        if not ok.all():
            H = np.where(ok[:, None, None], H, fallback)
        sol = -np.linalg.solve(H, np.concatenate([Qwx, Qw[..., None]], axis=-1))
        if not ok.all():
            sol[~ok] = 0.0
        Kt = sol[..., :dX]
        kt = sol[..., dX]
        Kw[:, t] = Kt
        kw[:, t] = kt
        # Value of the joint policy w = Kt x + kt in Q (unregularised blocks): the same formula as
        # the block-by-block recursion in the module docstring, written with the joint w block.
        Kt_T = np.swapaxes(Kt, -1, -2)
        Qxw = Q2[:, ix, iw]
        Qww_k = (Qww @ kt[..., None])[..., 0]
        if use_reg or not ok.all():
            V2 = Q2[:, ix, ix] + Kt_T @ (Qww @ Kt) + Kt_T @ Qwx + Qxw @ Kt
            V1 = Q1[:, ix] + (Kt_T @ (Qww_k + Qw)[..., None])[..., 0] + (Qxw @ kt[..., None])[..., 0]
        else:  # exact stationary point: Qww K = -Qwx, so two of the terms cancel
            V2 = Q2[:, ix, ix] + Qxw @ Kt
            V1 = Q1[:, ix] + (Qxw @ kt[..., None])[..., 0]
        Vxx[:, t] = 0.5 * (V2 + np.swapaxes(V2, -1, -2))
        Vx[:, t] = V1
        d0 = np.einsum("bi,bi->b", kt, Qw)
        d1 = 0.5 * np.einsum("bi,bi->b", kt, Qww_k)
        dVs[:, t, 0] = d0
        dVs[:, t, 1] = d1
        Vc[:, t] = Vc[:, t + 1] + np.einsum("bi,bi->b", f, Vx_n + 0.5 * Vf_n) + d0 + d1

    def unflat(a):
        return a.reshape(lead + a.shape[1:])

    return GameResult(
        Ku=unflat(Kw[:, :, iu]), ku=unflat(kw[:, :, iu]),
        Kv=unflat(Kw[:, :, iv]), kv=unflat(kw[:, :, iv]),
        Vxx=unflat(Vxx), Vx=unflat(Vx), Vc=unflat(Vc), Qtt=unflat(Qtt), Qt=unflat(Qt),
        dV=unflat(dVs), u_ok=unflat(u_ok), v_ok=unflat(v_ok), mu_u=float(mu_u), mu_v=float(mu_v),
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
