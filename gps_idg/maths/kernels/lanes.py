"""The lanes layout of the backward-pass kernels: W problems in lockstep, the problem last.

Each step's inputs are gathered into lane buffers (F [dX, n, W], ...), and every scalar
operation of the recursion is a loop over the W lanes, contiguous in memory, which LLVM
vectorises. A lane's arithmetic does not depend on the lane, the group or W; a lane whose
factorisation fails gets finite numbers (pivot 1) and is masked on its own. ``lqr_kernel`` and
``game_kernel`` are sequences of the same step helpers (the LQR is the game without a
maximiser): the Q expansion (``_gather``, ``_q``), the factorisations (``_chol``, with the
regulariser as its shift, ``_inv``), the solves (``_forward``, ``_backward``), the value update
(``_value_init``, ``_value_add``, ``_mirror``, or ``_policy_value``) and the masking of failed
lanes (``_mask``); the game adds the maximiser's elimination (``_u_rows``, ``_v_rhs``). The
kernels call the steps directly: every helper is inlined (numba ``inline="always"``), and numba
runs its untyped pipeline again for each layer of inlining, so helpers that only group other
helpers cost compile time (about a quarter more, measured). The helpers live in this file with
the kernels: numba's on-disk cache sees changes to the kernel's own file only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["lqr_kernel", "game_kernel"]

_JIT = dict(cache=True, fastmath={"contract"})  # fused multiply-add only: NaN, inf keep meaning
_INLINE = dict(_JIT, inline="always")  # the helpers: inlined into the kernels


@njit(**_INLINE)
def _columns(k, last):
    """Column indices [0, 1, ..., k-1, last]: the first k columns and one more (the constant)."""
    cols = np.empty(k + 1, dtype=np.int64)
    for j in range(k):
        cols[j] = j
    cols[k] = last
    return cols


@njit(**_INLINE)
def _gather(Fm, fv, Cm, cv, bs, t, F, f, C, c):
    """Step t of the problems bs [W] into the lane buffers F [dX, n, W], f, C (lower triangle of
    the symmetric part of Cm), c; the lane index innermost, so the writes are contiguous."""
    W = F.shape[-1]
    dX, n = F.shape[0], F.shape[1]
    for i in range(dX):
        for lane in range(W):
            f[i, lane] = fv[bs[lane], t, i]
        for j in range(n):
            for lane in range(W):
                F[i, j, lane] = Fm[bs[lane], t, i, j]
    for i in range(n):
        for lane in range(W):
            c[i, lane] = cv[bs[lane], t, i]
        for j in range(i + 1):
            for lane in range(W):
                C[i, j, lane] = 0.5 * (Cm[bs[lane], t, i, j] + Cm[bs[lane], t, j, i])


@njit(**_INLINE)
def _q(F, f, C, c, V, v, P, Vf, Q):
    """Augmented Q [n+1, n+1, W] of one step, lane by lane: Q[:n, :n] = C + F' V F (symmetric),
    Q[:n, n] = Q[n, :n] = c + F' (v + V f); Q[n, n] is not touched.

    F [dX, n, W], f [dX, W], C [n, n, W] (lower triangle read: sym(Cm)), c [n, W], V [dX, dX, W]
    (symmetric), v [dX, W]; scratch P [dX, n, W] = V F and Vf [dX, W] = v + V f. The sums run
    four terms at a time, which quarters the loads and stores of P and Q.
    """
    W = F.shape[-1]
    dX, n = F.shape[0], F.shape[1]
    for a in range(dX):
        for lane in range(W):
            Vf[a, lane] = v[a, lane]
        for e in range(dX):
            for lane in range(W):
                Vf[a, lane] += V[a, e, lane] * f[e, lane]
        for j in range(n):
            for lane in range(W):
                P[a, j, lane] = 0.0
        e = 0
        while e + 3 < dX:
            for j in range(n):
                for lane in range(W):
                    P[a, j, lane] += ((V[a, e, lane] * F[e, j, lane]
                                       + V[a, e + 1, lane] * F[e + 1, j, lane])
                                      + (V[a, e + 2, lane] * F[e + 2, j, lane]
                                         + V[a, e + 3, lane] * F[e + 3, j, lane]))
            e += 4
        while e < dX:
            for j in range(n):
                for lane in range(W):
                    P[a, j, lane] += V[a, e, lane] * F[e, j, lane]
            e += 1
    for i in range(n):
        for lane in range(W):
            Q[i, n, lane] = c[i, lane]
        for j in range(i + 1):
            for lane in range(W):
                Q[i, j, lane] = C[i, j, lane]
    a = 0
    while a + 3 < dX:
        for i in range(n):
            for lane in range(W):
                Q[i, n, lane] += ((F[a, i, lane] * Vf[a, lane] + F[a + 1, i, lane] * Vf[a + 1, lane])
                                  + (F[a + 2, i, lane] * Vf[a + 2, lane]
                                     + F[a + 3, i, lane] * Vf[a + 3, lane]))
            for j in range(i + 1):
                for lane in range(W):
                    Q[i, j, lane] += ((F[a, i, lane] * P[a, j, lane]
                                       + F[a + 1, i, lane] * P[a + 1, j, lane])
                                      + (F[a + 2, i, lane] * P[a + 2, j, lane]
                                         + F[a + 3, i, lane] * P[a + 3, j, lane]))
        a += 4
    while a < dX:
        for i in range(n):
            for lane in range(W):
                Q[i, n, lane] += F[a, i, lane] * Vf[a, lane]
            for j in range(i + 1):
                for lane in range(W):
                    Q[i, j, lane] += F[a, i, lane] * P[a, j, lane]
        a += 1
    for i in range(n):
        for lane in range(W):
            Q[n, i, lane] = Q[i, n, lane]
        for j in range(i):
            for lane in range(W):
                Q[j, i, lane] = Q[i, j, lane]


@njit(**_INLINE)
def _chol(A, ro, co, m, sign, shift, L, ok, s):
    """Lower Cholesky L [m, m, W] of sign * A[ro:ro+m, co:co+m] + shift I, lane by lane.

    ok [W] is and-ed with each lane's success. A failing lane gets pivot 1 from its first
    non-positive pivot on (finite numbers; its results are masked by the caller). Scratch s [W].
    """
    W = L.shape[-1]
    for j in range(m):
        for lane in range(W):
            s[lane] = sign * A[ro + j, co + j, lane] + shift
        for r in range(j):
            for lane in range(W):
                s[lane] -= L[j, r, lane] * L[j, r, lane]
        for lane in range(W):
            good = s[lane] > 0.0
            ok[lane] = ok[lane] and good
            L[j, j, lane] = np.sqrt(s[lane]) if good else 1.0
        for i in range(j + 1, m):
            for lane in range(W):
                s[lane] = sign * A[ro + i, co + j, lane]
            for r in range(j):
                for lane in range(W):
                    s[lane] -= L[i, r, lane] * L[j, r, lane]
            for lane in range(W):
                L[i, j, lane] = s[lane] / L[j, j, lane]
        for i in range(j):
            for lane in range(W):
                L[i, j, lane] = 0.0


@njit(**_INLINE)
def _inv(L, Li):
    """Li = L^-1 [m, m, W] of lower-triangular L (forward substitution on I), lane by lane."""
    W = L.shape[-1]
    m = L.shape[0]
    for j in range(m):
        for i in range(m):
            for lane in range(W):
                Li[i, j, lane] = 0.0
        for lane in range(W):
            Li[j, j, lane] = 1.0 / L[j, j, lane]
        for i in range(j + 1, m):
            for r in range(j, i):
                for lane in range(W):
                    Li[i, j, lane] -= L[i, r, lane] * Li[r, j, lane]
            for lane in range(W):
                Li[i, j, lane] /= L[i, i, lane]


@njit(**_INLINE)
def _forward(Li, R, ro, cols, Y):
    """Y = Li R[ro:ro+m, cols] [m, len(cols), W], lane by lane (Li [m, m, W] lower triangular,
    ``cols`` an int array of R's columns, taken in order)."""
    W = Y.shape[-1]
    m = Li.shape[0]
    for i in range(m):
        for jj in range(cols.shape[0]):
            j = cols[jj]
            for lane in range(W):
                Y[i, jj, lane] = 0.0
            for r in range(i + 1):
                for lane in range(W):
                    Y[i, jj, lane] += Li[i, r, lane] * R[ro + r, j, lane]


@njit(**_INLINE)
def _backward(Li, Y, G, sign):
    """G = sign * Li' Y [m, nc, W], lane by lane (Li [m, m, W] lower triangular)."""
    W = G.shape[-1]
    m, nc = Y.shape[0], Y.shape[1]
    for i in range(m):
        for j in range(nc):
            for lane in range(W):
                G[i, j, lane] = 0.0
            for r in range(i, m):
                for lane in range(W):
                    G[i, j, lane] += Li[r, i, lane] * Y[r, j, lane]
            for lane in range(W):
                G[i, j, lane] *= sign


@njit(**_INLINE)
def _policy_value(Q, o, Kw, V, v, N):
    """Value of w = Kw [x; 1] in Q (w = z[o:o+m]), lane by lane, with the unregularised Q.

    Q [n+1, n+1, W] (the last row and column hold q), Kw [m, dX+1, W] (last column: kw).
    V = sym(Qxx + Kw'(Qww Kw + Qwx) + Qxw Kw), v = Qx + Kw'(Qww kw + Qw) + Qxw kw.
    Scratch N [m, dX+1, W] = Qww [Kw] + [Qwx Qw].
    """
    W = Kw.shape[-1]
    m = Kw.shape[0]
    dX = Kw.shape[1] - 1
    n = Q.shape[0] - 1
    for r in range(m):
        for j in range(dX + 1):
            jq = j if j < dX else n
            for lane in range(W):
                N[r, j, lane] = Q[o + r, jq, lane]
            for p in range(m):
                for lane in range(W):
                    N[r, j, lane] += Q[o + r, o + p, lane] * Kw[p, j, lane]
    for i in range(dX):
        for lane in range(W):
            v[i, lane] = Q[i, n, lane]
        for r in range(m):
            for lane in range(W):
                v[i, lane] += Kw[r, i, lane] * N[r, dX, lane] + Q[o + r, i, lane] * Kw[r, dX, lane]
        for j in range(i + 1):
            for lane in range(W):
                s = 0.0
                for r in range(m):
                    s += (Kw[r, i, lane] * N[r, j, lane] + Q[o + r, i, lane] * Kw[r, j, lane]
                          + Kw[r, j, lane] * N[r, i, lane] + Q[o + r, j, lane] * Kw[r, i, lane])
                V[i, j, lane] = Q[i, j, lane] + 0.5 * s
                V[j, i, lane] = V[i, j, lane]


@njit(**_INLINE)
def _value_init(Q, V, v):
    """V = Q_xx (lower triangle), v = q_x from the augmented Q [n+1, n+1, W]."""
    W = V.shape[-1]
    dX = V.shape[0]
    n = Q.shape[0] - 1
    for i in range(dX):
        for lane in range(W):
            v[i, lane] = Q[i, n, lane]
        for j in range(i + 1):
            for lane in range(W):
                V[i, j, lane] = Q[i, j, lane]


@njit(**_INLINE)
def _value_add(Y, one, sign, V, v):
    """V += sign Y_x' Y_x (lower triangle), v += sign Y_x' Y[:, one]; Y [m, ., W], x = 0..dX-1."""
    W = V.shape[-1]
    dX = V.shape[0]
    for r in range(Y.shape[0]):
        for i in range(dX):
            for lane in range(W):
                v[i, lane] += sign * Y[r, i, lane] * Y[r, one, lane]
            for j in range(i + 1):
                for lane in range(W):
                    V[i, j, lane] += sign * Y[r, i, lane] * Y[r, j, lane]


@njit(**_INLINE)
def _mirror(V):
    """Copy the lower triangle of V [d, d, W] to its upper triangle."""
    W = V.shape[-1]
    for i in range(V.shape[0]):
        for j in range(i):
            for lane in range(W):
                V[j, i, lane] = V[i, j, lane]


@njit(**_INLINE)
def _mask(ok, Q, G, V, v):
    """Lanes with ok False: gains G zero, value that of w = 0 (V = Q_xx, v = q_x)."""
    W = V.shape[-1]
    dX = V.shape[0]
    n = Q.shape[0] - 1
    for lane in range(W):
        if ok[lane]:
            continue
        for i in range(G.shape[0]):
            for j in range(G.shape[1]):
                G[i, j, lane] = 0.0
        for i in range(dX):
            v[i, lane] = Q[i, n, lane]
            for j in range(dX):
                V[i, j, lane] = Q[i, j, lane]


@njit(**_INLINE)
def _identity(ok, L, Li):
    """L = Li = I [m, m, W] in the lanes where ok is False."""
    W = L.shape[-1]
    m = L.shape[0]
    for lane in range(W):
        if ok[lane]:
            continue
        for i in range(m):
            for j in range(m):
                L[i, j, lane] = 1.0 if i == j else 0.0
                Li[i, j, lane] = 1.0 if i == j else 0.0


@njit(**_INLINE)
def _u_rows(Q, dX, cols_v, Yv, Ru):
    """The u rows of the v-maximised Q, Ru = Q_u[x u 1] + Yv_u'Yv [dU, dX+dU+1, W], lane by lane
    (Yv = Lv^-1 Q_v[x u 1], Lv Lv' = -(Qvv - mu_v I))."""
    W = Ru.shape[-1]
    dU, dV = Ru.shape[0], Yv.shape[0]
    for i in range(dU):
        for jj in range(dX + dU + 1):
            for lane in range(W):
                Ru[i, jj, lane] = Q[dX + i, cols_v[jj], lane]
            for r in range(dV):
                for lane in range(W):
                    Ru[i, jj, lane] += Yv[r, dX + i, lane] * Yv[r, jj, lane]


@njit(**_INLINE)
def _v_rhs(Yv, Gu, cols_u, dX, Tv):
    """Tv = Yv[x 1] + Yv_u Gu [dV, dX+1, W], lane by lane: [Kv kv] = Lv^-T Tv (Gu = [Ku ku])."""
    W = Gu.shape[-1]
    dU, dV = Gu.shape[0], Yv.shape[0]
    for i in range(dV):
        for j in range(dX + 1):
            for lane in range(W):
                Tv[i, j, lane] = Yv[i, cols_u[j], lane]
            for p in range(dU):
                for lane in range(W):
                    Tv[i, j, lane] += Yv[i, dX + p, lane] * Gu[p, j, lane]


@njit(**_JIT)
def lqr_kernel(Fm, fv, Cm, cv, reg, V, v, G, L, Li, ok):
    """TV-LQR backward pass of the lane groups (``lqr.lqr_backward``'s recursion).

    In: the batch-major problems Fm [B, T, dX, n], fv [B, T, dX], Cm [B, T, n, n], cv [B, T, n]
    (group g, lane l is problem min(g W + l, B - 1); each step is gathered into lane buffers),
    reg, and the terminal value in V[:, T] [g, dX, dX, W], v[:, T] [g, dX, W]. Out: V, v at t < T,
    G [g, T, dU, dX+1, W] = [K k], L [g, T, dU, dU, W] (lower Cholesky factor of Q_uu + reg I),
    Li (its inverse), ok [g, T, W] (Q_uu + reg I PD). With Y = L^-1 [Q_ux Q_u]: [K k] = -L^-T Y;
    the value is Q_xx - Y_x'Y_x, q_x - Y_x'y when reg = 0, otherwise the exact value of the gains
    under the unregularised Q. Where Q_uu + reg I is not PD: zero gains, L = Li = I, and the
    value of u = 0. The steps are those of ``game_kernel`` without a maximiser (dV = 0).
    """
    B, T, dX, n = Fm.shape
    groups, W = V.shape[0], V.shape[-1]
    F = np.empty((dX, n, W))
    f = np.empty((dX, W))
    C = np.empty((n, n, W))
    c = np.empty((n, W))
    bs = np.empty(W, dtype=np.int64)
    dU = n - dX
    P = np.empty((dX, n, W))
    Vf = np.empty((dX, W))
    Q = np.zeros((n + 1, n + 1, W))
    Y = np.empty((dU, dX + 1, W))
    N = np.empty((dU, dX + 1, W))
    s = np.empty(W)
    cols = _columns(dX, n)  # x and constant columns of the augmented Q
    for g in range(groups):
        for lane in range(W):
            bs[lane] = min(g * W + lane, B - 1)
        for t in range(T - 1, -1, -1):
            Gt, Vt, vt, okt = G[g, t], V[g, t], v[g, t], ok[g, t]
            _gather(Fm, fv, Cm, cv, bs, t, F, f, C, c)
            _q(F, f, C, c, V[g, t + 1], v[g, t + 1], P, Vf, Q)
            okt[:] = True
            _chol(Q, dX, dX, dU, 1.0, reg, L[g, t], okt, s)
            _inv(L[g, t], Li[g, t])
            _forward(Li[g, t], Q, dX, cols, Y)
            _backward(Li[g, t], Y, Gt, -1.0)
            if reg == 0.0:
                _value_init(Q, Vt, vt)
                _value_add(Y, dX, -1.0, Vt, vt)
                _mirror(Vt)
                _mask(okt, Q, Gt, Vt, vt)
            else:
                _mask(okt, Q, Gt, Vt, vt)
                _policy_value(Q, dX, Gt, Vt, vt, N)
            _identity(okt, L[g, t], Li[g, t])


@njit(**_JIT)
def game_kernel(Fm, fv, Cm, cv, dU, mu_u, mu_v, V, v, G, oku, okv, solved):
    """Zero-sum LQ game backward pass of the lane groups (``idg.game_backward``'s recursion).

    z = [x; u; v], dU minimiser and dV = n - dX - dU maximiser inputs. In: as ``lqr_kernel``
    plus mu_u, mu_v. Out: V, v at t < T, G [g, T, dU+dV, dX+1, W] = [[Ku ku]; [Kv kv]], the
    saddle flags of the unregularised Q, oku [g, T, W] (Quu > 0) and okv (Qvv < 0), and solved
    [g, T, W] (Quu + mu_u I > 0, Qvv - mu_v I < 0, S_u + mu_u I > 0). By elimination: the
    maximiser's factor Lv, Yv = Lv^-1 Q_v[x u 1], the v-maximised u rows Ru (``_u_rows``), the
    minimiser's solve on them as in ``lqr_kernel``, [Kv kv] = Lv^-T Tv (``_v_rhs``); the value
    Q_xx + Yv_x'Yv_x - Yu_x'Yu_x unregularised, else that of the gains; unsolved: w = 0.
    """
    B, T, dX, n = Fm.shape
    groups, W = V.shape[0], V.shape[-1]
    F = np.empty((dX, n, W))
    f = np.empty((dX, W))
    C = np.empty((n, n, W))
    c = np.empty((n, W))
    bs = np.empty(W, dtype=np.int64)
    dV = n - dX - dU
    P = np.empty((dX, n, W))
    Vf = np.empty((dX, W))
    Q = np.zeros((n + 1, n + 1, W))
    Lc = np.empty((dU, dU, W))
    Lv = np.empty((dV, dV, W))
    Lvi = np.empty((dV, dV, W))
    Lu = np.empty((dU, dU, W))
    Lui = np.empty((dU, dU, W))
    Yv = np.empty((dV, dX + dU + 1, W))
    Ru = np.empty((dU, dX + dU + 1, W))
    Yu = np.empty((dU, dX + 1, W))
    Tv = np.empty((dV, dX + 1, W))
    N = np.empty((dU + dV, dX + 1, W))
    ok = np.empty(W, dtype=np.bool_)
    ok_v = np.empty(W, dtype=np.bool_)
    s = np.empty(W)
    cols_v = _columns(dX + dU, n)  # x, u and constant columns of Q
    cols_u = _columns(dX, dX + dU)  # x and constant columns of Ru and Yv
    for g in range(groups):
        for lane in range(W):
            bs[lane] = min(g * W + lane, B - 1)
        for t in range(T - 1, -1, -1):
            Gt, Vt, vt = G[g, t], V[g, t], v[g, t]
            _gather(Fm, fv, Cm, cv, bs, t, F, f, C, c)
            _q(F, f, C, c, V[g, t + 1], v[g, t + 1], P, Vf, Q)
            oku[g, t, :] = True  # the saddle flags, on the unregularised blocks
            okv[g, t, :] = True
            _chol(Q, dX, dX, dU, 1.0, 0.0, Lc, oku[g, t], s)
            _chol(Q, dX + dU, dX + dU, dV, -1.0, 0.0, Lv, okv[g, t], s)
            for lane in range(W):  # the solve, on the regularised ones (Lv: -(Qvv - mu_v I))
                ok[lane] = oku[g, t, lane]
                ok_v[lane] = okv[g, t, lane]
            if mu_u != 0.0:
                ok[:] = True
                _chol(Q, dX, dX, dU, 1.0, mu_u, Lc, ok, s)
            if mu_v != 0.0:
                ok_v[:] = True
                _chol(Q, dX + dU, dX + dU, dV, -1.0, mu_v, Lv, ok_v, s)
            _inv(Lv, Lvi)
            _forward(Lvi, Q, dX + dU, cols_v, Yv)
            _u_rows(Q, dX, cols_v, Yv, Ru)
            for lane in range(W):
                ok[lane] = ok[lane] and ok_v[lane]
            _chol(Ru, 0, dX, dU, 1.0, mu_u, Lu, ok, s)
            for lane in range(W):
                solved[g, t, lane] = ok[lane]
            _inv(Lu, Lui)
            _forward(Lui, Ru, 0, cols_u, Yu)
            _backward(Lui, Yu, Gt[:dU], -1.0)
            _v_rhs(Yv, Gt[:dU], cols_u, dX, Tv)
            _backward(Lvi, Tv, Gt[dU:], 1.0)
            if mu_u != 0.0 or mu_v != 0.0:
                _mask(ok, Q, Gt, Vt, vt)
                _policy_value(Q, dX, Gt, Vt, vt, N)
            else:
                _value_init(Q, Vt, vt)
                _value_add(Yv, dX + dU, 1.0, Vt, vt)
                _value_add(Yu, dX, -1.0, Vt, vt)
                _mirror(Vt)
                _mask(ok, Q, Gt, Vt, vt)
