"""The rows layout of the backward-pass kernels: one problem at a time, on batch-major arrays.

For single problems, small batches and large states (``gps_idg.maths.kernels.use_lanes``): the
recursion runs on local work arrays, read straight from the inputs and written out once per
step, with the two Q products in BLAS (dgemm) from dX = ``BLAS_MIN_DX`` on, where BLAS ties or beats the
loops. ``lqr_kernel`` and ``game_kernel`` are the sequences of ``lanes`` over the same step
helpers (the same names, one problem instead of W lanes): a failing factorisation returns False,
and the step then gets zero gains and the value of w = 0 (``_zero_policy``). The helpers are
inlined into the kernels and live in this file with them (see ``lanes``).

The game kernel has a few helpers of its own (``_u_rows``, ``_v_rhs``, ``_value_game``), and
both kernels take the column sets [x, (u,) 1] as a range plus one column (``_forward_cols``)
instead of an index array, so that the inner loops are contiguous. They do
the same arithmetic in the same order as the former kernels, whose results they reproduce bit
for bit (the LQR kernel is the C-step of every GPS run: its numbers must not move with a
speed-up); the BLAS products go into preallocated arrays, and the game's value update keeps
four entries of a row in registers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["lqr_kernel", "game_kernel"]

_JIT = dict(cache=True, fastmath={"contract"})  # fused multiply-add only: NaN, inf keep meaning
_INLINE = dict(_JIT, inline="always")  # the helpers: inlined into the kernels


@njit(**_INLINE)
def _q(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q):
    """``lanes._q`` for problem b at step t, read straight from the batch-major inputs (Fm
    [B, T, dX, n], ...; no per-step views, whose reference counting costs more than the
    arithmetic at small sizes); V [dX, dX], v [dX] hold V_{t+1}; scratch P [dX, n], Vf [dX];
    out: the augmented Q [n+1, n+1]."""
    dX, n = Fm.shape[2], Fm.shape[3]
    for a in range(dX):
        s = v[a]
        for e in range(dX):
            s += V[a, e] * fv[b, t, e]
        Vf[a] = s
        for j in range(n):
            P[a, j] = 0.0
        e = 0
        while e + 3 < dX:
            w0, w1, w2, w3 = V[a, e], V[a, e + 1], V[a, e + 2], V[a, e + 3]
            for j in range(n):
                P[a, j] += ((w0 * Fm[b, t, e, j] + w1 * Fm[b, t, e + 1, j])
                            + (w2 * Fm[b, t, e + 2, j] + w3 * Fm[b, t, e + 3, j]))
            e += 4
        while e < dX:
            w0 = V[a, e]
            for j in range(n):
                P[a, j] += w0 * Fm[b, t, e, j]
            e += 1
    for i in range(n):
        Q[i, n] = cv[b, t, i]
        for j in range(i + 1):
            Q[i, j] = 0.5 * (Cm[b, t, i, j] + Cm[b, t, j, i])
    a = 0
    while a + 3 < dX:
        for i in range(n):
            f0, f1, f2, f3 = Fm[b, t, a, i], Fm[b, t, a + 1, i], Fm[b, t, a + 2, i], Fm[b, t, a + 3, i]
            Q[i, n] += (f0 * Vf[a] + f1 * Vf[a + 1]) + (f2 * Vf[a + 2] + f3 * Vf[a + 3])
            for j in range(i + 1):
                Q[i, j] += (f0 * P[a, j] + f1 * P[a + 1, j]) + (f2 * P[a + 2, j] + f3 * P[a + 3, j])
        a += 4
    while a < dX:
        for i in range(n):
            f0 = Fm[b, t, a, i]
            Q[i, n] += f0 * Vf[a]
            for j in range(i + 1):
                Q[i, j] += f0 * P[a, j]
        a += 1
    _mirror_q(Q)


@njit(**_INLINE)
def _mirror_q(Q):
    n = Q.shape[0] - 1
    for i in range(n):
        Q[n, i] = Q[i, n]
        for j in range(i):
            Q[j, i] = Q[i, j]


@njit(**_INLINE)
def _q_dot(Fm, fv, Cm, cv, b, t, V, v, P, X, Vf, q, Q):
    """``_q`` with V F and F' (V F) in BLAS (dgemm), for the larger state sizes: np.dot into the
    preallocated P [dX, n], X [n, n], Vf [dX], q [n] (no temporaries per step)."""
    n = Fm.shape[3]
    F = Fm[b, t]
    np.dot(V, F, P)
    np.dot(F.T, P, X)
    np.dot(V, fv[b, t], Vf)
    Vf += v
    np.dot(F.T, Vf, q)
    for i in range(n):
        Q[i, n] = cv[b, t, i] + q[i]
        for j in range(i + 1):
            Q[i, j] = 0.5 * (Cm[b, t, i, j] + Cm[b, t, j, i]) + X[i, j]
    _mirror_q(Q)


@njit(**_INLINE)
def _chol(A, ro, co, m, sign, shift, L):
    """Lower Cholesky L [m, m] of sign * A[ro:ro+m, co:co+m] + shift I; False if not PD
    (L is then incomplete)."""
    for j in range(m):
        s = sign * A[ro + j, co + j] + shift
        for r in range(j):
            s -= L[j, r] * L[j, r]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            s = sign * A[ro + i, co + j]
            for r in range(j):
                s -= L[i, r] * L[j, r]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(**_INLINE)
def _inv(L, Li):
    """Li = L^-1 [m, m] of lower-triangular L (forward substitution on I)."""
    m = L.shape[0]
    for j in range(m):
        for i in range(m):
            Li[i, j] = 0.0
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            s = 0.0
            for r in range(j, i):
                s -= L[i, r] * Li[r, j]
            Li[i, j] = s / L[i, i]


@njit(**_INLINE)
def _backward(Li, Y, G, sign):
    """G = sign * Li' Y [m, nc] (Li lower triangular)."""
    m, nc = Y.shape
    for i in range(m):
        for j in range(nc):
            G[i, j] = 0.0
        for r in range(i, m):
            w = sign * Li[r, i]
            for j in range(nc):
                G[i, j] += w * Y[r, j]


@njit(**_INLINE)
def _value_init(Q, V, v):
    """V = Q_xx (lower triangle), v = q_x from the augmented Q [n+1, n+1]."""
    dX = V.shape[0]
    n = Q.shape[0] - 1
    for i in range(dX):
        v[i] = Q[i, n]
        for j in range(i + 1):
            V[i, j] = Q[i, j]


@njit(**_INLINE)
def _value_add(Y, one, sign, V, v):
    """V += sign Y_x'Y_x (lower triangle), v += sign Y_x' Y[:, one]; x = columns 0..dX-1."""
    dX = V.shape[0]
    for r in range(Y.shape[0]):
        y1 = Y[r, one]
        for i in range(dX):
            yi = sign * Y[r, i]
            v[i] += yi * y1
            for j in range(i + 1):
                V[i, j] += yi * Y[r, j]


@njit(**_INLINE)
def _mirror(V):
    for i in range(V.shape[0]):
        for j in range(i):
            V[j, i] = V[i, j]


@njit(**_INLINE)
def _zero_policy(Q, G, V, v):
    """Gains G zero and the value of w = 0: V = Q_xx, v = q_x."""
    dX = V.shape[0]
    n = Q.shape[0] - 1
    G[:, :] = 0.0
    for i in range(dX):
        v[i] = Q[i, n]
        for j in range(dX):
            V[i, j] = Q[i, j]


@njit(**_INLINE)
def _policy_value(Q, o, G, V, v, N):
    """``lanes._policy_value`` for one problem: G [m, dX+1], Q [n+1, n+1], scratch N."""
    m = G.shape[0]
    dX = G.shape[1] - 1
    n = Q.shape[0] - 1
    for r in range(m):
        for j in range(dX):
            N[r, j] = Q[o + r, j]
        N[r, dX] = Q[o + r, n]
        for p in range(m):
            w = Q[o + r, o + p]
            for j in range(dX + 1):
                N[r, j] += w * G[p, j]
    for i in range(dX):
        s = Q[i, n]
        for r in range(m):
            s += G[r, i] * N[r, dX] + Q[o + r, i] * G[r, dX]
        v[i] = s
        for j in range(i + 1):
            s = 0.0
            for r in range(m):
                s += (G[r, i] * N[r, j] + Q[o + r, i] * G[r, j]
                      + G[r, j] * N[r, i] + Q[o + r, j] * G[r, i])
            V[i, j] = Q[i, j] + 0.5 * s
            V[j, i] = V[i, j]


@njit(**_INLINE)
def _q_any(Fm, fv, Cm, cv, b, t, V, v, P, X, Vf, q, Q, blas):
    """``_q_dot`` (``blas``) or ``_q``; X and q are ``_q_dot``'s scratch."""
    if blas:
        _q_dot(Fm, fv, Cm, cv, b, t, V, v, P, X, Vf, q, Q)
    else:
        _q(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q)


@njit(**_INLINE)
def _load(Vout, vout, b, t, V, v):
    """V, v (local) = Vout[b, t], vout[b, t]."""
    dX = V.shape[0]
    for i in range(dX):
        v[i] = vout[b, t, i]
        for j in range(dX):
            V[i, j] = Vout[b, t, i, j]


@njit(**_INLINE)
def _store(V, v, G, b, t, Vout, vout, Gout):
    """Vout[b, t], vout[b, t], Gout[b, t] = V, v, G (local)."""
    dX = V.shape[0]
    for i in range(dX):
        vout[b, t, i] = v[i]
        for j in range(dX):
            Vout[b, t, i, j] = V[i, j]
    for i in range(G.shape[0]):
        for j in range(G.shape[1]):
            Gout[b, t, i, j] = G[i, j]


@njit(**_INLINE)
def _join(Gu, Gv, G):
    """The joint gains G = [Gu; Gv] [dU+dV, dX+1]."""
    dU, dV = Gu.shape[0], Gv.shape[0]
    for j in range(G.shape[1]):
        for i in range(dU):
            G[i, j] = Gu[i, j]
        for i in range(dV):
            G[dU + i, j] = Gv[i, j]


@njit(**_INLINE)
def _forward_cols(Li, R, ro, nx, last, Y):
    """Y = Li R[ro:ro+m, [0, ..., nx-1, last]] [m, nx+1] (Li lower triangular)."""
    m = Li.shape[0]
    for i in range(m):
        for jj in range(nx + 1):
            Y[i, jj] = 0.0
        for r in range(i + 1):
            w = Li[i, r]
            for jj in range(nx):
                Y[i, jj] += w * R[ro + r, jj]
            Y[i, nx] += w * R[ro + r, last]


# The game kernel's own helpers (module docstring).


@njit(**_INLINE)
def _u_rows(Q, dX, dU, Yv, Ru):
    """Ru = Q[u, [x u 1]] + Yv_u' Yv (Yv [dV, dX+dU+1]: the columns x, u, 1)."""
    dV = Yv.shape[0]
    n = Q.shape[0] - 1
    nc = dX + dU
    for i in range(dU):
        for jj in range(nc):
            Ru[i, jj] = Q[dX + i, jj]
        Ru[i, nc] = Q[dX + i, n]
        for r in range(dV):
            w = Yv[r, dX + i]
            for jj in range(nc + 1):
                Ru[i, jj] += w * Yv[r, jj]


@njit(**_INLINE)
def _v_rhs(Yv, Gu, dX, Tv):
    """Tv = Yv[:, [x 1]] + Yv_u Gu (Gu [dU, dX+1])."""
    dU, dV = Gu.shape[0], Yv.shape[0]
    last = Yv.shape[1] - 1
    for i in range(dV):
        for j in range(dX):
            Tv[i, j] = Yv[i, j]
        Tv[i, dX] = Yv[i, last]
        for p in range(dU):
            w = Yv[i, dX + p]
            for j in range(dX + 1):
                Tv[i, j] += w * Gu[p, j]


@njit(**_INLINE)
def _value_game(Q, Yv, Yu, V, v):
    """V = Q_xx + Yv_x'Yv_x - Yu_x'Yu_x, v = q_x + Yv_x' yv - Yu_x' yu, with yv, yu the constant
    columns of Yv [dV, dX+dU+1] and Yu [dU, dX+1]: ``_value_add`` twice, with the same sums in the
    same order (each entry: Q, then the rows of Yv, then those of Yu), computed four entries of a
    row at a time in registers rather than row by row through memory; the lower triangle, then
    mirrored as there."""
    dX = V.shape[0]
    n = Q.shape[0] - 1
    mv, mu = Yv.shape[0], Yu.shape[0]
    lv = Yv.shape[1] - 1
    lu = Yu.shape[1] - 1
    for i in range(dX):
        s = Q[i, n]
        for r in range(mv):
            s += Yv[r, i] * Yv[r, lv]
        for r in range(mu):
            s += -Yu[r, i] * Yu[r, lu]
        v[i] = s
        j = 0
        while j + 3 <= i:
            s0, s1, s2, s3 = Q[i, j], Q[i, j + 1], Q[i, j + 2], Q[i, j + 3]
            for r in range(mv):
                w = Yv[r, i]
                s0 += w * Yv[r, j]
                s1 += w * Yv[r, j + 1]
                s2 += w * Yv[r, j + 2]
                s3 += w * Yv[r, j + 3]
            for r in range(mu):
                w = -Yu[r, i]
                s0 += w * Yu[r, j]
                s1 += w * Yu[r, j + 1]
                s2 += w * Yu[r, j + 2]
                s3 += w * Yu[r, j + 3]
            V[i, j], V[i, j + 1], V[i, j + 2], V[i, j + 3] = s0, s1, s2, s3
            j += 4
        while j <= i:
            s0 = Q[i, j]
            for r in range(mv):
                s0 += Yv[r, i] * Yv[r, j]
            for r in range(mu):
                s0 += -Yu[r, i] * Yu[r, j]
            V[i, j] = s0
            j += 1
    _mirror(V)


@njit(**_JIT)
def lqr_kernel(Fm, fv, Cm, cv, reg, Vout, vout, Gout, Lout, Liout, ok, blas):
    """``lanes.lqr_kernel`` one problem at a time, on batch-major arrays: Fm [B, T, dX, n], fv,
    Cm, cv, Vout [B, T+1, dX, dX] (terminal value in Vout[:, T]), vout, Gout [B, T, dU, dX+1],
    Lout, Liout [B, T, dU, dU], ok [B, T]; ``blas``: the Q products in BLAS. The recursion runs
    on local work arrays, written out once per step."""
    B, T, dX, n = Fm.shape
    dU = n - dX
    P = np.empty((dX, n))
    X = np.empty((n, n))
    Vf = np.empty(dX)
    q = np.empty(n)
    Q = np.zeros((n + 1, n + 1))
    V = np.empty((dX, dX))
    v = np.empty(dX)
    L = np.empty((dU, dU))
    Li = np.empty((dU, dU))
    Y = np.empty((dU, dX + 1))
    G = np.empty((dU, dX + 1))
    N = np.empty((dU, dX + 1))
    for b in range(B):
        _load(Vout, vout, b, T, V, v)
        for t in range(T - 1, -1, -1):
            _q_any(Fm, fv, Cm, cv, b, t, V, v, P, X, Vf, q, Q, blas)
            okt = _chol(Q, dX, dX, dU, 1.0, reg, L)
            ok[b, t] = okt
            if okt:
                _inv(L, Li)
                _forward_cols(Li, Q, dX, dX, n, Y)
                _backward(Li, Y, G, -1.0)
                if reg == 0.0:
                    _value_init(Q, V, v)
                    _value_add(Y, dX, -1.0, V, v)
                    _mirror(V)
                else:
                    _policy_value(Q, dX, G, V, v, N)
            else:
                _zero_policy(Q, G, V, v)
            for i in range(dU):
                for j in range(dU):
                    Lout[b, t, i, j] = L[i, j] if okt else (1.0 if i == j else 0.0)
                    Liout[b, t, i, j] = Li[i, j] if okt else (1.0 if i == j else 0.0)
            _store(V, v, G, b, t, Vout, vout, Gout)


@njit(**_JIT)
def game_kernel(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vout, vout, Gout, oku, okv, solved, blas):
    """``lanes.game_kernel`` one problem at a time, on batch-major arrays (see ``lqr_kernel``):
    Gout [B, T, dU+dV, dX+1], oku, okv, solved [B, T]."""
    B, T, dX, n = Fm.shape
    dV = n - dX - dU
    P = np.empty((dX, n))
    X = np.empty((n, n))
    Vf = np.empty(dX)
    q = np.empty(n)
    Q = np.zeros((n + 1, n + 1))
    V = np.empty((dX, dX))
    v = np.empty(dX)
    Lc = np.empty((dU, dU))
    Lv = np.empty((dV, dV))
    Lvi = np.empty((dV, dV))
    Lu = np.empty((dU, dU))
    Lui = np.empty((dU, dU))
    Yv = np.empty((dV, dX + dU + 1))
    Ru = np.empty((dU, dX + dU + 1))
    Yu = np.empty((dU, dX + 1))
    Gu = np.empty((dU, dX + 1))
    Gv = np.empty((dV, dX + 1))
    Tv = np.empty((dV, dX + 1))
    G = np.empty((dU + dV, dX + 1))
    N = np.empty((dU + dV, dX + 1))
    regularised = mu_u != 0.0 or mu_v != 0.0
    for b in range(B):
        _load(Vout, vout, b, T, V, v)
        for t in range(T - 1, -1, -1):
            _q_any(Fm, fv, Cm, cv, b, t, V, v, P, X, Vf, q, Q, blas)
            # The saddle flags on the unregularised blocks; the solve on the regularised ones
            # (Lv then holds the factor of -(Qvv - mu_v I)).
            u_ok = _chol(Q, dX, dX, dU, 1.0, 0.0, Lc)
            v_ok = _chol(Q, dX + dU, dX + dU, dV, -1.0, 0.0, Lv)
            oku[b, t] = u_ok
            okv[b, t] = v_ok
            good_u = u_ok or (mu_u != 0.0 and _chol(Q, dX, dX, dU, 1.0, mu_u, Lc))
            good_v = v_ok
            if mu_v != 0.0:
                good_v = _chol(Q, dX + dU, dX + dU, dV, -1.0, mu_v, Lv)
            good = good_u and good_v
            if good:
                _inv(Lv, Lvi)
                _forward_cols(Lvi, Q, dX + dU, dX + dU, n, Yv)
                _u_rows(Q, dX, dU, Yv, Ru)
                good = _chol(Ru, 0, dX, dU, 1.0, mu_u, Lu)
            solved[b, t] = good
            if good:
                _inv(Lu, Lui)
                _forward_cols(Lui, Ru, 0, dX, dX + dU, Yu)
                _backward(Lui, Yu, Gu, -1.0)
                _v_rhs(Yv, Gu, dX, Tv)
                _backward(Lvi, Tv, Gv, 1.0)
                _join(Gu, Gv, G)
                if regularised:
                    _policy_value(Q, dX, G, V, v, N)
                else:
                    _value_game(Q, Yv, Yu, V, v)
            else:
                _zero_policy(Q, G, V, v)
            _store(V, v, G, b, t, Vout, vout, Gout)
