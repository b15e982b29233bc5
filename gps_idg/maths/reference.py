"""The readable backward pass: the reference that the compiled kernels are tested against.

One problem, one step at a time, in plain numpy: the backward recursion of Tassa et al. (2012)
for the zero-sum LQ game min_u max_v, with the LQR as its case without a maximiser (dV = 0).
``lqr_backward`` and ``game_backward`` run it with ``backend="reference"``: ``lqr_pass`` and
``game_pass`` below take and return what ``kernels.lqr_pass`` and ``kernels.game_pass`` do, and
``tests/test_kernels.py`` compares the two backends on every field. It is written to be read,
not to be fast (a Python loop over problems and steps). The kernels compute the same saddle
point by elimination with Cholesky factors (docs/idg.md); this spells out the joint
stationarity system instead, so the two are independent computations.

At each step, from the next value V_{t+1}(x) = 0.5 x'Vxx x + x'Vx, with z = [x; w], w = [u; v]
(dU minimiser and dV maximiser inputs; notation of ``gps_idg.maths.lqr`` and ``idg``)::

    Q = sym(Cm) + Fm' Vxx Fm,   q = cv + Fm' (Vx + Vxx fv)        (the Q expansion)
    u_ok = Quu > 0,   v_ok = Qvv < 0                              (saddle condition, unregularised)
    Q~ww = Qww + diag(mu_u I, -mu_v I)                            (regularised, for the solve only)
    solved = Q~uu > 0,  Q~vv < 0,  S~u = Q~uu - Quv Q~vv^-1 Qvu > 0
    [K k] = -Q~ww^-1 [Qwx qw]       (stationarity of min_u max_v; zero where not solved)
    Vxx = sym(Qxx + K'Qww K + K'Qwx + Qxw K),   Vx = qx + K'Qww k + K'qw + Qxw k

The value is that of the gains returned under the unregularised Q (Tassa et al. 2012), so it is
exact with a regulariser too; without one it equals Qxx - Qxw Qww^-1 Qwx. Where a step is not
solved its gains are zero and its value that of w = 0, and the pass runs on. For the LQR
(dV = 0) ``solved`` is Q~uu = Quu + reg I > 0 and S~u = Q~uu. A matrix counts as positive
definite where its Cholesky factorisation succeeds with finite numbers (a NaN fails).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ReferencePass", "backward_pass", "lqr_pass", "game_pass"]


@dataclasses.dataclass(frozen=True)
class ReferencePass:
    """Output of ``backward_pass`` for one problem; w = [u; v], dW = dU + dV."""

    K: np.ndarray
    """Feedback gains [T, dW, dX] = [Ku; Kv]."""
    k: np.ndarray
    """Feedforward terms [T, dW] = [ku; kv]."""
    Vxx: np.ndarray
    """Value Hessians [T+1, dX, dX] (index T: the terminal value)."""
    Vx: np.ndarray
    """Value gradients [T+1, dX]."""
    u_ok: np.ndarray
    """[T] bool: Quu > 0 (unregularised)."""
    v_ok: np.ndarray
    """[T] bool: Qvv < 0 (unregularised; True for dV = 0)."""
    solved: np.ndarray
    """[T] bool: the regularised solve went through (module docstring)."""
    chol_u: np.ndarray
    """[T, dU, dU] lower Cholesky factor of S~u (= Quu + reg I for the LQR); I where not solved."""


def _cholesky(A: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor of A, or None where A is not positive definite (NaN included)."""
    try:
        L = np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        return None
    return L if np.isfinite(L).all() else None


def _minimiser_factor(Qr: np.ndarray, dU: int) -> np.ndarray | None:
    """Cholesky factor of S~u = Q~uu - Quv Q~vv^-1 Qvu, the minimiser's Hessian once the maximiser
    has responded, from the regularised Q~ww [dW, dW]; None where the regularised stage game has
    no saddle point (not Q~uu > 0, Q~vv < 0 and S~u > 0)."""
    Quu, Quv, Qvv = Qr[:dU, :dU], Qr[:dU, dU:], Qr[dU:, dU:]
    if _cholesky(Quu) is None or _cholesky(-Qvv) is None:
        return None
    return _cholesky(Quu - Quv @ np.linalg.solve(Qvv, Quv.T))


def backward_pass(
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
) -> ReferencePass:
    """Backward pass of one LQ game (dV = n - dX - dU >= 0; dV = 0: the LQR with reg = mu_u).

    Fm [T, dX, n], fv [T, dX], Cm [T, n, n] (only its symmetric part enters), cv [T, n]; dU the
    minimiser's inputs; mu_u, mu_v the regularisers of the solve; terminal value Vxx_final
    [dX, dX] (its symmetric part), Vx_final [dX] (zero by default). The recursion is the module
    docstring's.
    """
    T, dX, n = np.shape(Fm)
    dW = n - dX
    x, u, v, w = slice(0, dX), slice(dX, dX + dU), slice(dX + dU, n), slice(dX, n)
    shift = np.diag(np.r_[np.full(dU, float(mu_u)), np.full(dW - dU, -float(mu_v))])
    Vxx, Vx = np.zeros((T + 1, dX, dX)), np.zeros((T + 1, dX))
    if Vxx_final is not None:
        Vxx[T] = 0.5 * (Vxx_final + np.transpose(Vxx_final))
    if Vx_final is not None:
        Vx[T] = Vx_final
    K, k = np.zeros((T, dW, dX)), np.zeros((T, dW))
    u_ok, v_ok, solved = (np.zeros(T, dtype=bool) for _ in range(3))
    chol_u = np.tile(np.eye(dU), (T, 1, 1))
    for t in reversed(range(T)):
        # The Q expansion: stage cost plus the next value through the dynamics.
        F = Fm[t]
        Q = 0.5 * (Cm[t] + Cm[t].T) + F.T @ Vxx[t + 1] @ F
        q = cv[t] + F.T @ (Vx[t + 1] + Vxx[t + 1] @ fv[t])
        # The saddle condition of the stage game, on the unregularised blocks.
        u_ok[t] = _cholesky(Q[u, u]) is not None
        v_ok[t] = _cholesky(-Q[v, v]) is not None
        # The gains: the stationary point of the regularised stage game, where it is a saddle.
        Qr = Q[w, w] + shift
        Lu = _minimiser_factor(Qr, dU)
        if Lu is not None:
            solved[t] = True
            chol_u[t] = Lu
            G = -np.linalg.solve(Qr, np.c_[Q[w, x], q[w]])
            K[t], k[t] = G[:, :dX], G[:, dX]
        # The value of the gains returned (zero gains: that of w = 0), unregularised Q.
        Kt, kt = K[t], k[t]
        V = Q[x, x] + Kt.T @ Q[w, w] @ Kt + Kt.T @ Q[w, x] + Q[x, w] @ Kt
        Vxx[t] = 0.5 * (V + V.T)
        Vx[t] = q[x] + Kt.T @ Q[w, w] @ kt + Kt.T @ q[w] + Q[x, w] @ kt
    return ReferencePass(K=K, k=k, Vxx=Vxx, Vx=Vx, u_ok=u_ok, v_ok=v_ok, solved=solved,
                         chol_u=chol_u)


def _each_problem(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vxx_T, Vx_T) -> list[ReferencePass]:
    return [backward_pass(Fm[b], fv[b], Cm[b], cv[b], dU, mu_u=mu_u, mu_v=mu_v,
                          Vxx_final=Vxx_T[b], Vx_final=Vx_T[b]) for b in range(Fm.shape[0])]


def lqr_pass(Fm, fv, Cm, cv, reg, Vxx_T, Vx_T) -> tuple[np.ndarray, ...]:
    """``kernels.lqr_pass`` by the reference: (K, k, Vxx, Vx, L, Linv_T, pd) of B problems."""
    dU = Fm.shape[-1] - Fm.shape[-2]
    passes = _each_problem(Fm, fv, Cm, cv, dU, reg, 0.0, Vxx_T, Vx_T)
    L = np.stack([p.chol_u for p in passes])
    return (*(np.stack([getattr(p, f) for p in passes]) for f in ("K", "k", "Vxx", "Vx")), L,
            np.swapaxes(np.linalg.inv(L), -1, -2), np.stack([p.solved for p in passes]))


def game_pass(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vxx_T, Vx_T) -> tuple[np.ndarray, ...]:
    """``kernels.game_pass`` by the reference: (Kw, kw, Vxx, Vx, u_ok, v_ok, solved) of B games."""
    passes = _each_problem(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vxx_T, Vx_T)
    return tuple(np.stack([getattr(p, f) for p in passes])
                 for f in ("K", "k", "Vxx", "Vx", "u_ok", "v_ok", "solved"))
