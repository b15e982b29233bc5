"""Compiled kernels of the LQR and LQ-game backward passes (numba, float64).

``lqr.lqr_backward`` and ``idg.game_backward`` check shapes, flatten the batch axes and call
``lqr_pass`` / ``game_pass`` here (their default ``backend="compiled"``); the numpy spelling of
the same recursions (``backend="numpy"``) stays beside them as the reference that the tests
compare against.

Why compiled: at the youBot size (dX = 6, dU = 4) one step of the recursion is about a thousand
multiply-adds per problem, far less than the cost of the twenty-odd numpy calls that spell it
out, so per-call overhead, not arithmetic, set the speed of the numpy pass.

Two layouts, chosen per call by ``use_lanes(B, dX)``:

- **lanes** (batches of at least ``LANES_MIN_BATCH`` problems with dX < ``LANES_MAX_DX``): the
  batch is split into the fewest groups of at most ``MAX_LANES`` problems (evenly; the last
  group's spare lanes repeat its last problem and their results are dropped), and each group is
  worked in structure-of-arrays form, the problem as the last axis: each step's inputs are
  gathered into lane buffers (F [dX, n, W], ...), and the outputs are written as
  [groups, T, ..., W] arrays, returned as [B, T, ...] views. Every scalar operation of the
  recursion is then a loop over the W lanes, contiguous in memory, which LLVM vectorises. A
  lane's arithmetic does not depend on the lane, the group or W, and a lane whose factorisation
  fails is masked on its own (its gains zeroed).
- **rows** (everything else: single problems, small batches, large states): one problem at a
  time on the batch-major arrays, with the two Q products in BLAS (dgemm) from dX =
  ``BLAS_MIN_DX`` on, where BLAS beats the loops.

Within one layout a problem's result does not depend on the batch it is solved in (bit for
bit); the two layouts sum in different orders and agree to rounding (about 1e-15 relative).

A Cholesky factorisation fails at a pivot that is not > 0, NaN included (LAPACK's ``potrf``
as numpy calls it lets a NaN pivot through). A cost Hessian enters through its symmetric part:
the kernels form the lower triangle of (Cm + Cm') / 2 as they read Cm (for a symmetric Cm that
is Cm itself, bit for bit), so no symmetrised copy of the inputs is made.

Each kernel compiles on first use and is cached on disk (numba ``cache=True``, in
``__pycache__`` or, where that is not writable, numba's user cache directory); later processes
load it in well under a second. The inputs always reach a kernel as read-only views
(``_readonly``), so a kernel compiles once, whatever its callers pass (numba types read-only and
writable arrays apart, and both kinds of caller exist). ``benchmarks/bench_compile.py`` measures
what a clean cache costs a CI-sized run: 8.0 s for peg_robust (the LQR kernel; 15.8 s when read-
only and writable inputs compiled it twice), 16.8 s for peg_robust_idg (the game kernel too).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["LQRPass", "GamePass", "lqr_pass", "game_pass", "use_lanes", "MAX_LANES",
           "LANES_MIN_BATCH", "LANES_MAX_DX", "BLAS_MIN_DX"]

MAX_LANES = 32
"""Most problems processed in lockstep (the lane axis of the work arrays)."""
LANES_MIN_BATCH = 8
"""Smallest batch that goes to the lanes layout (below it the lanes are too short to pay)."""
LANES_MAX_DX = 20
"""Largest state size (exclusive) that goes to the lanes layout; larger ones go to rows + BLAS."""
BLAS_MIN_DX = 12
"""From this state size on, the rows layout computes the Q products in BLAS (dgemm)."""

_FM = {"contract"}  # fused multiply-add only: NaN and inf keep their meaning
_JIT = dict(cache=True, fastmath=_FM)
_INLINE = dict(cache=True, fastmath=_FM, inline="always")


# --- The lanes family: W problems in lockstep, the problem as the last axis ---------------------


@njit(**_INLINE)
def _columns(k, last):
    """Column indices [0, 1, ..., k-1, last]: the first k columns and one more (the constant)."""
    cols = np.empty(k + 1, dtype=np.int64)
    for j in range(k):
        cols[j] = j
    cols[k] = last
    return cols


@njit(**_INLINE)
def _gather_lanes(Fm, fv, Cm, cv, bs, t, F, f, C, c):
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
def _q_lanes(F, f, C, c, V, v, P, Vf, Q):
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
def _chol_lanes(A, ro, co, m, sign, shift, L, ok, s):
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
def _inv_lanes(L, Li):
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
def _forward_lanes(Li, R, ro, cols, Y):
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
def _backward_lanes(Li, Y, G, sign):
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
def _policy_value_lanes(Q, o, Kw, V, v, N):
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
def _value_init_lanes(Q, V, v):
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
def _value_add_lanes(Y, one, sign, V, v):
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
def _mirror_lanes(V):
    """Copy the lower triangle of V [d, d, W] to its upper triangle."""
    W = V.shape[-1]
    for i in range(V.shape[0]):
        for j in range(i):
            for lane in range(W):
                V[j, i, lane] = V[i, j, lane]


@njit(**_INLINE)
def _mask_lanes(ok, Q, G, V, v):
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
def _identity_lanes(ok, L, Li):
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


@njit(**_JIT)
def _lqr_lanes(Fm, fv, Cm, cv, reg, V, v, G, L, Li, ok):
    """TV-LQR backward pass of the lane groups (``lqr.lqr_backward``'s recursion).

    In: the batch-major problems Fm [B, T, dX, n], fv [B, T, dX], Cm [B, T, n, n], cv [B, T, n]
    (group g, lane l is problem min(g W + l, B - 1); each step is gathered into lane buffers),
    reg, and the terminal value in V[:, T] [g, dX, dX, W], v[:, T] [g, dX, W]. Out: V, v at t < T,
    G [g, T, dU, dX+1, W] = [K k], L [g, T, dU, dU, W] (lower Cholesky factor of Q_uu + reg I),
    Li (its inverse), ok [g, T, W] (Q_uu + reg I PD). With Y = L^-1 [Q_ux Q_u]: [K k] = -L^-T Y;
    the value is Q_xx - Y_x'Y_x, q_x - Y_x'y when reg = 0, otherwise the exact value of the gains
    under the unregularised Q. Where Q_uu + reg I is not PD: zero gains, L = Li = I, and the
    value of u = 0.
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
            _gather_lanes(Fm, fv, Cm, cv, bs, t, F, f, C, c)
            _q_lanes(F, f, C, c, V[g, t + 1], v[g, t + 1], P, Vf, Q)
            okt = ok[g, t]
            okt[:] = True
            _chol_lanes(Q, dX, dX, dU, 1.0, reg, L[g, t], okt, s)
            _inv_lanes(L[g, t], Li[g, t])
            _forward_lanes(Li[g, t], Q, dX, cols, Y)
            _backward_lanes(Li[g, t], Y, G[g, t], -1.0)
            if reg == 0.0:
                _value_init_lanes(Q, V[g, t], v[g, t])
                _value_add_lanes(Y, dX, -1.0, V[g, t], v[g, t])
                _mirror_lanes(V[g, t])
                _mask_lanes(okt, Q, G[g, t], V[g, t], v[g, t])
            else:
                _mask_lanes(okt, Q, G[g, t], V[g, t], v[g, t])
                _policy_value_lanes(Q, dX, G[g, t], V[g, t], v[g, t], N)
            _identity_lanes(okt, L[g, t], Li[g, t])


@njit(**_JIT)
def _game_lanes(Fm, fv, Cm, cv, dU, mu_u, mu_v, V, v, G, oku, okv, solved):
    """Zero-sum LQ game backward pass of the lane groups (``idg.game_backward``'s recursion).

    z = [x; u; v] with dU minimiser and dV = n - dX - dU maximiser inputs. In: as
    ``_lqr_lanes`` plus mu_u, mu_v. Out: V, v at t < T, G [g, T, dU+dV, dX+1, W] =
    [[Ku ku]; [Kv kv]], the saddle flags of the unregularised Q: oku [g, T, W] (Quu > 0), okv
    (Qvv < 0), and solved [g, T, W]: the regularised solve went through (Quu + mu_u I > 0,
    Qvv - mu_v I < 0 and S_u + mu_u I > 0). By elimination: Lv Lv' = -(Qvv - mu_v I),
    Yv = Lv^-1 Q_v[x u 1]; the v-maximised u rows Ru = Q_u[x u 1] + Yv_u'Yv;
    Lu Lu' = Ru_u + mu_u I, Yu = Lu^-1 Ru[x 1]; [Ku ku] = -Lu^-T Yu,
    [Kv kv] = Lv^-T (Yv_u [Ku ku] + Yv[x 1]); the value is Qxx + Yv_x'Yv_x - Yu_x'Yu_x (and the
    same for q) when mu_u = mu_v = 0, otherwise the exact value of the gains under the
    unregularised Q. Where the solve fails (solved False), both players' gains are zero and the
    value is that of w = 0.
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
    regularised = mu_u != 0.0 or mu_v != 0.0
    for g in range(groups):
        for lane in range(W):
            bs[lane] = min(g * W + lane, B - 1)
        for t in range(T - 1, -1, -1):
            Gt = G[g, t]
            _gather_lanes(Fm, fv, Cm, cv, bs, t, F, f, C, c)
            _q_lanes(F, f, C, c, V[g, t + 1], v[g, t + 1], P, Vf, Q)
            # The saddle flags, on the unregularised blocks.
            oku[g, t, :] = True
            okv[g, t, :] = True
            _chol_lanes(Q, dX, dX, dU, 1.0, 0.0, Lc, oku[g, t], s)
            _chol_lanes(Q, dX + dU, dX + dU, dV, -1.0, 0.0, Lv, okv[g, t], s)
            for lane in range(W):
                ok[lane] = oku[g, t, lane]
                ok_v[lane] = okv[g, t, lane]
            # The solve, on the regularised ones (Lv then holds the factor of -(Qvv - mu_v I)).
            if mu_u != 0.0:
                ok[:] = True
                _chol_lanes(Q, dX, dX, dU, 1.0, mu_u, Lc, ok, s)
            if mu_v != 0.0:
                ok_v[:] = True
                _chol_lanes(Q, dX + dU, dX + dU, dV, -1.0, mu_v, Lv, ok_v, s)
            _inv_lanes(Lv, Lvi)
            _forward_lanes(Lvi, Q, dX + dU, cols_v, Yv)
            for i in range(dU):
                for jj in range(dX + dU + 1):
                    for lane in range(W):
                        Ru[i, jj, lane] = Q[dX + i, cols_v[jj], lane]
                    for r in range(dV):
                        for lane in range(W):
                            Ru[i, jj, lane] += Yv[r, dX + i, lane] * Yv[r, jj, lane]
            for lane in range(W):
                ok[lane] = ok[lane] and ok_v[lane]
            _chol_lanes(Ru, 0, dX, dU, 1.0, mu_u, Lu, ok, s)
            for lane in range(W):
                solved[g, t, lane] = ok[lane]
            _inv_lanes(Lu, Lui)
            _forward_lanes(Lui, Ru, 0, cols_u, Yu)
            Gu = Gt[:dU]
            _backward_lanes(Lui, Yu, Gu, -1.0)
            for i in range(dV):
                for j in range(dX + 1):
                    for lane in range(W):
                        Tv[i, j, lane] = Yv[i, cols_u[j], lane]
                    for p in range(dU):
                        for lane in range(W):
                            Tv[i, j, lane] += Yv[i, dX + p, lane] * Gu[p, j, lane]
            _backward_lanes(Lvi, Tv, Gt[dU:], 1.0)
            if regularised:
                _mask_lanes(ok, Q, Gt, V[g, t], v[g, t])
                _policy_value_lanes(Q, dX, Gt, V[g, t], v[g, t], N)
            else:
                _value_init_lanes(Q, V[g, t], v[g, t])
                _value_add_lanes(Yv, dX + dU, 1.0, V[g, t], v[g, t])
                _value_add_lanes(Yu, dX, -1.0, V[g, t], v[g, t])
                _mirror_lanes(V[g, t])
                _mask_lanes(ok, Q, Gt, V[g, t], v[g, t])


# --- The rows family: one problem at a time ----------------------------------------------------


@njit(**_INLINE)
def _q_rows(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q):
    """``_q_lanes`` for problem b at step t, read straight from the batch-major inputs (Fm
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
    _mirror_q_rows(Q)


@njit(**_INLINE)
def _mirror_q_rows(Q):
    n = Q.shape[0] - 1
    for i in range(n):
        Q[n, i] = Q[i, n]
        for j in range(i):
            Q[j, i] = Q[i, j]


@njit(**_JIT)
def _q_rows_blas(F, f, C, c, V, v, Q):
    """``_q_rows`` with the two products in BLAS (dgemm), for the larger state sizes (F [dX, n],
    f, C, c: one step of one problem)."""
    n = F.shape[1]
    X = F.T @ (V @ F)
    q = c + F.T @ (V @ f + v)
    for i in range(n):
        Q[i, n] = q[i]
        for j in range(i + 1):
            Q[i, j] = 0.5 * (C[i, j] + C[j, i]) + X[i, j]
    _mirror_q_rows(Q)


@njit(**_INLINE)
def _chol_rows(A, ro, co, m, sign, shift, L):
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
def _inv_rows(L, Li):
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
def _forward_rows(Li, R, ro, cols, Y):
    """Y = Li R[ro:ro+m, cols] [m, len(cols)] (Li lower triangular)."""
    m = Li.shape[0]
    nc = cols.shape[0]
    for i in range(m):
        for jj in range(nc):
            Y[i, jj] = 0.0
        for r in range(i + 1):
            w = Li[i, r]
            for jj in range(nc):
                Y[i, jj] += w * R[ro + r, cols[jj]]


@njit(**_INLINE)
def _backward_rows(Li, Y, G, sign):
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
def _value_init_rows(Q, V, v):
    """V = Q_xx (lower triangle), v = q_x from the augmented Q [n+1, n+1]."""
    dX = V.shape[0]
    n = Q.shape[0] - 1
    for i in range(dX):
        v[i] = Q[i, n]
        for j in range(i + 1):
            V[i, j] = Q[i, j]


@njit(**_INLINE)
def _value_add_rows(Y, one, sign, V, v):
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
def _mirror_rows(V):
    for i in range(V.shape[0]):
        for j in range(i):
            V[j, i] = V[i, j]


@njit(**_INLINE)
def _zero_policy_rows(Q, G, V, v):
    """Gains G zero and the value of w = 0: V = Q_xx, v = q_x."""
    dX = V.shape[0]
    n = Q.shape[0] - 1
    G[:, :] = 0.0
    for i in range(dX):
        v[i] = Q[i, n]
        for j in range(dX):
            V[i, j] = Q[i, j]


@njit(**_INLINE)
def _policy_value_rows(Q, o, G, V, v, N):
    """``_policy_value_lanes`` for one problem: G [m, dX+1], Q [n+1, n+1], scratch N."""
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
def _q_rows_any(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q, blas):
    if blas:
        _q_rows_blas(Fm[b, t], fv[b, t], Cm[b, t], cv[b, t], V, v, Q)
    else:
        _q_rows(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q)


@njit(**_INLINE)
def _load_rows(Vout, vout, b, t, V, v):
    """V, v (local) = Vout[b, t], vout[b, t]."""
    dX = V.shape[0]
    for i in range(dX):
        v[i] = vout[b, t, i]
        for j in range(dX):
            V[i, j] = Vout[b, t, i, j]


@njit(**_INLINE)
def _store_rows(V, v, G, b, t, Vout, vout, Gout):
    """Vout[b, t], vout[b, t], Gout[b, t] = V, v, G (local)."""
    dX = V.shape[0]
    for i in range(dX):
        vout[b, t, i] = v[i]
        for j in range(dX):
            Vout[b, t, i, j] = V[i, j]
    for i in range(G.shape[0]):
        for j in range(G.shape[1]):
            Gout[b, t, i, j] = G[i, j]


@njit(**_JIT)
def _lqr_rows(Fm, fv, Cm, cv, reg, Vout, vout, Gout, Lout, Liout, ok, blas):
    """``_lqr_lanes`` one problem at a time, on batch-major arrays: Fm [B, T, dX, n], fv, Cm,
    cv, Vout [B, T+1, dX, dX] (terminal value in Vout[:, T]), vout, Gout [B, T, dU, dX+1],
    Lout, Liout [B, T, dU, dU], ok [B, T]; ``blas``: the Q products in BLAS. The recursion runs
    on local work arrays, written out once per step."""
    B, T, dX, n = Fm.shape
    dU = n - dX
    P = np.empty((dX, n))
    Vf = np.empty(dX)
    Q = np.zeros((n + 1, n + 1))
    V = np.empty((dX, dX))
    v = np.empty(dX)
    L = np.empty((dU, dU))
    Li = np.empty((dU, dU))
    Y = np.empty((dU, dX + 1))
    G = np.empty((dU, dX + 1))
    N = np.empty((dU, dX + 1))
    cols = _columns(dX, n)  # x and constant columns of the augmented Q
    for b in range(B):
        _load_rows(Vout, vout, b, T, V, v)
        for t in range(T - 1, -1, -1):
            _q_rows_any(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q, blas)
            okt = _chol_rows(Q, dX, dX, dU, 1.0, reg, L)
            ok[b, t] = okt
            if okt:
                _inv_rows(L, Li)
                _forward_rows(Li, Q, dX, cols, Y)
                _backward_rows(Li, Y, G, -1.0)
                if reg == 0.0:
                    _value_init_rows(Q, V, v)
                    _value_add_rows(Y, dX, -1.0, V, v)
                    _mirror_rows(V)
                else:
                    _policy_value_rows(Q, dX, G, V, v, N)
            else:
                _zero_policy_rows(Q, G, V, v)
            for i in range(dU):
                for j in range(dU):
                    Lout[b, t, i, j] = L[i, j] if okt else (1.0 if i == j else 0.0)
                    Liout[b, t, i, j] = Li[i, j] if okt else (1.0 if i == j else 0.0)
            _store_rows(V, v, G, b, t, Vout, vout, Gout)


@njit(**_JIT)
def _game_rows(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vout, vout, Gout, oku, okv, solved, blas):
    """``_game_lanes`` one problem at a time, on batch-major arrays (see ``_lqr_rows``):
    Gout [B, T, dU+dV, dX+1], oku, okv, solved [B, T]."""
    B, T, dX, n = Fm.shape
    dV = n - dX - dU
    P = np.empty((dX, n))
    Vf = np.empty(dX)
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
    cols_v = _columns(dX + dU, n)  # x, u and constant columns of Q
    cols_u = _columns(dX, dX + dU)  # x and constant columns of Ru and Yv
    regularised = mu_u != 0.0 or mu_v != 0.0
    for b in range(B):
        _load_rows(Vout, vout, b, T, V, v)
        for t in range(T - 1, -1, -1):
            _q_rows_any(Fm, fv, Cm, cv, b, t, V, v, P, Vf, Q, blas)
            # The saddle flags on the unregularised blocks; the solve on the regularised ones
            # (Lv then holds the factor of -(Qvv - mu_v I)).
            u_ok = _chol_rows(Q, dX, dX, dU, 1.0, 0.0, Lc)
            v_ok = _chol_rows(Q, dX + dU, dX + dU, dV, -1.0, 0.0, Lv)
            oku[b, t] = u_ok
            okv[b, t] = v_ok
            good_u = u_ok or (mu_u != 0.0 and _chol_rows(Q, dX, dX, dU, 1.0, mu_u, Lc))
            good_v = v_ok
            if mu_v != 0.0:
                good_v = _chol_rows(Q, dX + dU, dX + dU, dV, -1.0, mu_v, Lv)
            good = good_u and good_v
            if good:
                _inv_rows(Lv, Lvi)
                _forward_rows(Lvi, Q, dX + dU, cols_v, Yv)
                for i in range(dU):
                    for jj in range(dX + dU + 1):
                        Ru[i, jj] = Q[dX + i, cols_v[jj]]
                    for r in range(dV):
                        w = Yv[r, dX + i]
                        for jj in range(dX + dU + 1):
                            Ru[i, jj] += w * Yv[r, jj]
                good = _chol_rows(Ru, 0, dX, dU, 1.0, mu_u, Lu)
            solved[b, t] = good
            if good:
                _inv_rows(Lu, Lui)
                _forward_rows(Lui, Ru, 0, cols_u, Yu)
                _backward_rows(Lui, Yu, Gu, -1.0)
                for i in range(dV):
                    for j in range(dX + 1):
                        Tv[i, j] = Yv[i, cols_u[j]]
                    for p in range(dU):
                        w = Yv[i, dX + p]
                        for j in range(dX + 1):
                            Tv[i, j] += w * Gu[p, j]
                _backward_rows(Lvi, Tv, Gv, 1.0)
                for j in range(dX + 1):
                    for i in range(dU):
                        G[i, j] = Gu[i, j]
                    for i in range(dV):
                        G[dU + i, j] = Gv[i, j]
                if regularised:
                    _policy_value_rows(Q, dX, G, V, v, N)
                else:
                    _value_init_rows(Q, V, v)
                    _value_add_rows(Yv, dX + dU, 1.0, V, v)
                    _value_add_rows(Yu, dX, -1.0, V, v)
                    _mirror_rows(V)
            else:
                _zero_policy_rows(Q, G, V, v)
            _store_rows(V, v, G, b, t, Vout, vout, Gout)


# --- Dispatch ----------------------------------------------------------------------------------


def use_lanes(B: int, dX: int) -> bool:
    """Whether a batch of B problems of state size dX goes to the lanes layout."""
    return B >= LANES_MIN_BATCH and dX < LANES_MAX_DX


def _layout(B: int) -> tuple[int, int]:
    """(groups, lanes W): B split into the fewest groups of at most MAX_LANES, evenly."""
    groups = -(-B // MAX_LANES)
    return groups, -(-B // groups)


def _to_lanes(a: np.ndarray, groups: int, W: int) -> np.ndarray:
    """[B, ...] -> contiguous float64 [groups, ..., W], padded with copies of the last problem."""
    B = a.shape[0]
    if groups * W > B:
        a = np.concatenate([a, np.broadcast_to(a[-1:], (groups * W - B,) + a.shape[1:])])
    a = a.reshape((groups, W) + a.shape[1:])
    return np.ascontiguousarray(np.moveaxis(a, 1, -1), dtype=float)


def _from_lanes(a: np.ndarray, B: int) -> np.ndarray:
    """[groups, ..., W] -> [B, ...] (a view for a single group)."""
    a = np.moveaxis(a, -1, 1)
    return a.reshape((-1,) + a.shape[2:])[:B]


class LQRPass(tuple):
    """(K [B, T, dU, dX], k [B, T, dU], Vxx [B, T+1, dX, dX], Vx [B, T+1, dX], L [B, T, dU, dU]
    (lower Cholesky factor of Q_uu + reg I), Linv_T (L^-T), pd [B, T]): ``lqr_pass``'s output."""


class GamePass(tuple):
    """(Kw [B, T, dW, dX], kw [B, T, dW], Vxx, Vx, u_ok [B, T], v_ok [B, T], solved [B, T]):
    ``game_pass``'s output, Kw = [Ku; Kv] and kw = [ku; kv]; u_ok, v_ok on the unregularised
    Q, solved the regularised solve (``_game_lanes``)."""


def _readonly(a) -> np.ndarray:
    """A C-contiguous float64 read-only view of `a` (a copy only where `a` is not such already).

    numba compiles a kernel once per argument type, and a read-only array is another type than a
    writable one: callers pass both (np.broadcast_to and frozen results are read-only), which
    compiled every kernel twice (about 8 s each on a fresh install). The kernels never write
    their inputs, so they are always given read-only views: one compilation per kernel."""
    view = np.ascontiguousarray(a, dtype=float).view()
    view.flags.writeable = False
    return view


def _prepare(Fm, fv, Cm, cv, Vxx_T, Vx_T):
    """Layout, input arrays and value arrays (terminal value filled) for either family."""
    B, T, dX, n = Fm.shape
    inputs = tuple(_readonly(a) for a in (Fm, fv, Cm, cv))
    if use_lanes(B, dX):
        groups, W = _layout(B)
        V = np.empty((groups, T + 1, dX, dX, W))
        v = np.empty((groups, T + 1, dX, W))
        V[:, T] = _to_lanes(Vxx_T, groups, W)
        v[:, T] = _to_lanes(Vx_T, groups, W)
        return (groups, W), inputs, V, v
    V = np.empty((B, T + 1, dX, dX))
    v = np.empty((B, T + 1, dX))
    V[:, T] = Vxx_T
    v[:, T] = Vx_T
    return None, inputs, V, v


def lqr_pass(Fm, fv, Cm, cv, reg, Vxx_T, Vx_T) -> LQRPass:
    """TV-LQR backward pass of B problems: Fm [B, T, dX, n], fv [B, T, dX], Cm [B, T, n, n],
    cv [B, T, n], terminal value Vxx_T [B, dX, dX], Vx_T [B, dX]; see ``_lqr_lanes``."""
    B, T, dX, n = Fm.shape
    dU = n - dX
    lanes, inputs, V, v = _prepare(Fm, fv, Cm, cv, Vxx_T, Vx_T)
    if lanes is None:
        G = np.empty((B, T, dU, dX + 1))
        L = np.empty((B, T, dU, dU))
        Li = np.empty((B, T, dU, dU))
        ok = np.empty((B, T), dtype=bool)
        _lqr_rows(*inputs, float(reg), V, v, G, L, Li, ok, dX >= BLAS_MIN_DX)
        return LQRPass((G[..., :dX], G[..., dX], V, v, L, np.swapaxes(Li, -1, -2), ok))
    groups, W = lanes
    G = np.empty((groups, T, dU, dX + 1, W))
    L = np.empty((groups, T, dU, dU, W))
    Li = np.empty((groups, T, dU, dU, W))
    ok = np.empty((groups, T, W), dtype=bool)
    _lqr_lanes(*inputs, float(reg), V, v, G, L, Li, ok)
    G = _from_lanes(G, B)
    return LQRPass((G[..., :dX], G[..., dX], _from_lanes(V, B), _from_lanes(v, B),
                    _from_lanes(L, B), np.swapaxes(_from_lanes(Li, B), -1, -2),
                    _from_lanes(ok, B)))


def game_pass(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vxx_T, Vx_T) -> GamePass:
    """Zero-sum LQ game backward pass of B problems (z = [x; u; v], dU minimiser inputs);
    shapes as ``lqr_pass``; see ``_game_lanes``."""
    B, T, dX, n = Fm.shape
    dW = n - dX
    lanes, inputs, V, v = _prepare(Fm, fv, Cm, cv, Vxx_T, Vx_T)
    if lanes is None:
        G = np.empty((B, T, dW, dX + 1))
        oku = np.empty((B, T), dtype=bool)
        okv = np.empty((B, T), dtype=bool)
        solved = np.empty((B, T), dtype=bool)
        _game_rows(*inputs, int(dU), float(mu_u), float(mu_v), V, v, G, oku, okv, solved,
                   dX >= BLAS_MIN_DX)
        return GamePass((G[..., :dX], G[..., dX], V, v, oku, okv, solved))
    groups, W = lanes
    G = np.empty((groups, T, dW, dX + 1, W))
    oku = np.empty((groups, T, W), dtype=bool)
    okv = np.empty((groups, T, W), dtype=bool)
    solved = np.empty((groups, T, W), dtype=bool)
    _game_lanes(*inputs, int(dU), float(mu_u), float(mu_v), V, v, G, oku, okv, solved)
    G = _from_lanes(G, B)
    return GamePass((G[..., :dX], G[..., dX], _from_lanes(V, B), _from_lanes(v, B),
                     _from_lanes(oku, B), _from_lanes(okv, B), _from_lanes(solved, B)))
