"""A high-precision reference for the LQR and LQ-game backward passes (tests only).

Plain per-step recursions in absolute coordinates with the explicit Schur-complement formulas
(docs/idg.md), carried out in ``decimal`` arithmetic at ``PRECISION`` significant digits. Float
inputs convert to Decimal exactly, so the only rounding is at 60 digits: where the float64
passes lose digits to cancellation (the KL-augmented cost of a confident reference at large eta)
this reference does not, and its gains are exact to far more digits than a float64 comparison
can see.
"""

from __future__ import annotations

import decimal
from decimal import Decimal

import numpy as np

PRECISION = 60


def _dec(a) -> list:
    """Nested lists of Decimal from a float array (exact conversion)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0:
        return Decimal(float(a))
    return [_dec(x) for x in a]


def _float(a) -> np.ndarray:
    return np.array([[float(x) for x in row] for row in a]) if isinstance(a[0], list) else \
        np.array([float(x) for x in a])


def _mm(A, B):
    Bt = list(zip(*B))
    return [[sum((a * b for a, b in zip(row, col)), Decimal(0)) for col in Bt] for row in A]


def _mv(A, x):
    return [sum((a * b for a, b in zip(row, x)), Decimal(0)) for row in A]


def _t(A):
    return [list(r) for r in zip(*A)]


def _add(A, B, s=1):
    return [[a + s * b for a, b in zip(ra, rb)] for ra, rb in zip(A, B)]


def _vadd(x, y, s=1):
    return [a + s * b for a, b in zip(x, y)]


def _block(A, rows, cols):
    return [[A[i][j] for j in cols] for i in rows]


def _solve(A, B):
    """A^-1 B by Gaussian elimination with partial pivoting (A [n, n], B [n, m])."""
    n = len(A)
    M = [list(A[i]) + list(B[i]) for i in range(n)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(M[r][c]))
        M[c], M[p] = M[p], M[c]
        for r in range(n):
            if r != c and M[r][c] != 0:
                f = M[r][c] / M[c][c]
                M[r] = [a - f * b for a, b in zip(M[r], M[c])]
    return [[x / M[i][i] for x in M[i][n:]] for i in range(n)]


def _positive_definite(A) -> bool:
    """All pivots of the symmetric elimination (no pivoting) positive."""
    n = len(A)
    M = [list(r) for r in A]
    for c in range(n):
        if not M[c][c] > 0:
            return False
        for r in range(c + 1, n):
            f = M[r][c] / M[c][c]
            M[r] = [a - f * b for a, b in zip(M[r], M[c])]
    return True


def augmented_cost(Cm, cv, K, k, P, eta, dXU):
    """Decimal (Cm + eta PKLm) / eta and (cv + eta PKLv) / eta for one step, PKLm = [[K'PK, -K'P],
    [-PK, P]], PKLv = [K'Pk, -Pk] on the first dXU rows and columns (the rest is the v block)."""
    with decimal.localcontext() as ctx:
        ctx.prec = PRECISION
        C, c, Kd, kd, Pd, e = _dec(Cm), _dec(cv), _dec(K), _dec(k), _dec(P), Decimal(float(eta))
        PK = _mm(Pd, Kd)
        KtPK = _mm(_t(Kd), PK)
        Pk = _mv(Pd, kd)
        KtPk = _mv(_t(Kd), Pk)
        dX = len(Kd[0])
        n = len(C)
        out_C = [[C[i][j] / e for j in range(n)] for i in range(n)]
        out_c = [c[i] / e for i in range(n)]
        for i in range(dXU):
            for j in range(dXU):
                if i < dX and j < dX:
                    add = KtPK[i][j]
                elif i < dX:
                    add = -PK[j - dX][i]
                elif j < dX:
                    add = -PK[i - dX][j]
                else:
                    add = Pd[i - dX][j - dX]
                out_C[i][j] += add
            out_c[i] += KtPk[i] if i < dX else -Pk[i - dX]
        return out_C, out_c


def backward(Fm, fv, Cm, cv, dU, decimal_cost=None, reference=None):
    """Backward pass of the LQ game (dV = n - dX - dU >= 1) or, with dV = 0, of the LQR.

    Fm [T, dX, n], fv [T, dX] floats; the cost either as floats Cm [T, n, n], cv [T, n] or, with
    ``decimal_cost``, a list of T (C, c) pairs in Decimal (``augmented_cost``). Zero terminal
    value. Returns float arrays Ku [T, dU, dX], ku, Kv [T, dV, dX], kv, Vxx [T, dX, dX], Vx and the
    flags u_ok (Q_uu > 0), v_ok (Q_vv < 0) [T]; with ``reference`` = (K [T, dU, dX], k [T, dU])
    also dKu = Ku - K and dku = ku - k, subtracted before rounding to float.
    """
    T, dX, n = np.shape(Fm)
    dV = n - dX - dU
    out = {name: [] for name in ("Ku", "ku", "Kv", "kv", "Vxx", "Vx", "u_ok", "v_ok", "dKu", "dku")}
    with decimal.localcontext() as ctx:
        ctx.prec = PRECISION
        V = [[Decimal(0)] * dX for _ in range(dX)]
        v = [Decimal(0)] * dX
        xs, us, vs = range(dX), range(dX, dX + dU), range(dX + dU, n)
        for t in reversed(range(T)):
            F, f = _dec(Fm[t]), _dec(fv[t])
            C, c = decimal_cost[t] if decimal_cost is not None else (_dec(Cm[t]), _dec(cv[t]))
            Q = _add(C, _mm(_t(F), _mm(V, F)))
            q = _vadd(c, _mv(_t(F), _vadd(v, _mv(V, f))))
            Quu, Qux, qu = _block(Q, us, us), _block(Q, us, xs), [q[i] for i in us]
            u_ok = _positive_definite(Quu)
            if dV:
                Quv, Qvv = _block(Q, us, vs), _block(Q, vs, vs)
                Qvx, qv = _block(Q, vs, xs), [q[i] for i in vs]
                v_ok = _positive_definite([[-a for a in r] for r in Qvv])
                Su = _add(Quu, _mm(Quv, _solve(Qvv, _t(Quv))), -1)
                Sv = _add(Qvv, _mm(_t(Quv), _solve(Quu, Quv)), -1)
                Ru = _add([r + [a] for r, a in zip(Qux, qu)],
                          _mm(Quv, _solve(Qvv, [r + [a] for r, a in zip(Qvx, qv)])), -1)
                Rv = _add([r + [a] for r, a in zip(Qvx, qv)],
                          _mm(_t(Quv), _solve(Quu, [r + [a] for r, a in zip(Qux, qu)])), -1)
                Gu = [[-a for a in r] for r in _solve(Su, Ru)]
                Gv = [[-a for a in r] for r in _solve(Sv, Rv)]
            else:
                v_ok = True
                Gu = [[-a for a in r] for r in _solve(Quu, [r + [a] for r, a in zip(Qux, qu)])]
                Gv = []
            G = Gu + Gv  # [[K k]] over w = [u; v]
            Kw = [r[:dX] for r in G]
            kw = [r[dX] for r in G]
            ws = range(dX, n)
            Qww, Qwx, qw = _block(Q, ws, ws), _block(Q, ws, xs), [q[i] for i in ws]
            QwwK = _mm(Qww, Kw)
            Vn = _add(_block(Q, xs, xs), _mm(_t(Kw), _add(QwwK, Qwx)))
            Vn = _add(Vn, _mm(_t(Qwx), Kw))
            V = [[(Vn[i][j] + Vn[j][i]) / 2 for j in range(dX)] for i in range(dX)]
            v = _vadd(_vadd([q[i] for i in xs], _mv(_t(Kw), _vadd(_mv(Qww, kw), qw))),
                      _mv(_t(Qwx), kw))
            out["Ku"].append(_float(Kw[:dU]))
            out["ku"].append(_float(kw[:dU]))
            out["Kv"].append(_float(Kw[dU:]) if dV else np.zeros((0, dX)))
            out["kv"].append(_float(kw[dU:]) if dV else np.zeros(0))
            out["Vxx"].append(_float(V))
            out["Vx"].append(_float(v))
            if reference is not None:
                Kr, kr = _dec(reference[0][t]), _dec(reference[1][t])
                out["dKu"].append(_float(_add(Kw[:dU], Kr, -1)))
                out["dku"].append(_float(_vadd(kw[:dU], kr, -1)))
            out["u_ok"].append(u_ok)
            out["v_ok"].append(v_ok)
    return {name: np.array(a[::-1]) for name, a in out.items() if a}
