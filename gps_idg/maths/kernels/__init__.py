"""Compiled kernels of the LQR and LQ-game backward passes (numba, float64).

(The package also holds ``mlp``, the S-step's compiled training loop, float32; it shares only
the disk cache and the install step below with the backward passes.)

``lqr.lqr_backward`` and ``idg.game_backward`` check shapes, flatten the batch axes and call
``lqr_pass`` / ``game_pass`` here (their default ``backend="compiled"``); the readable per-step
numpy recursion of ``gps_idg.maths.reference`` (``backend="reference"``) has the same interface
and is what the tests compare these kernels against.

Why compiled: at the youBot size (dX = 6, dU = 4) one step of the recursion is about a thousand
multiply-adds per problem, far less than the cost of the twenty-odd numpy calls that spell it
out in batched numpy, so per-call overhead, not arithmetic, set the speed of a numpy pass.

One family of four kernels, two passes in two layouts, chosen per call by ``use_lanes(B, dX)``:

- **lanes** (``lanes.py``; batches of at least ``LANES_MIN_BATCH`` problems with dX <
  ``LANES_MAX_DX``): the batch is split into the fewest groups of at most ``MAX_LANES`` problems
  (evenly; the last group's spare lanes repeat its last problem and their results are dropped),
  and each group is worked in structure-of-arrays form, the problem as the last axis; the
  outputs are written as [groups, T, ..., W] arrays, returned as [B, T, ...] views.
- **rows** (``rows.py``; everything else: single problems, small batches, large states): one
  problem at a time on the batch-major arrays, with the two Q products in BLAS (dgemm) from
  dX = ``BLAS_MIN_DX`` on.

In each layout the LQR kernel and the game kernel are sequences of the same inlined step
helpers (the Q expansion, the factorisations with their regulariser, the solves, the value
update and its symmetrisation, the masking of failed steps; the LQR is the game without a
maximiser), so each kernel is one compiled specialisation. Within one layout a
problem's result does not depend on the batch it is solved in (bit for bit); the two layouts
agree to rounding (about 1e-15 relative).

A Cholesky factorisation fails at a pivot that is not > 0, NaN included (LAPACK's ``potrf``
as numpy calls it lets a NaN pivot through). A cost Hessian enters through its symmetric part:
the kernels form the lower triangle of (Cm + Cm') / 2 as they read Cm (for a symmetric Cm that
is Cm itself, bit for bit), so no symmetrised copy of the inputs is made.

Each kernel compiles on first use and is cached on disk (numba ``cache=True``, in
``__pycache__`` or, where that is not writable, numba's user cache directory); later processes
load it in well under a second. numba's cache sees changes to a kernel's own file only, so each
layout's kernels and helpers live in one file. The inputs always reach a kernel as read-only
views (``_readonly``), so a kernel compiles once, whatever its callers pass (numba types
read-only and writable arrays apart, and both kinds of caller exist).
``python -m gps_idg.maths.kernels`` (``__main__.py``, the install step) compiles all four, and
``mlp``'s kernel, into the cache at once. ``benchmarks/bench_compile.py`` measures what a clean cache costs a CI-sized run: 8.0 s for
peg_robust (the LQR kernel; 15.8 s when read-only and writable inputs compiled it twice),
16.8 s for peg_robust_idg (the game kernel too).
"""

from __future__ import annotations

import numpy as np

from gps_idg.maths.kernels import lanes, rows

__all__ = ["LQRPass", "GamePass", "lqr_pass", "game_pass", "use_lanes", "MAX_LANES",
           "LANES_MIN_BATCH", "LANES_MAX_DX", "BLAS_MIN_DX"]

MAX_LANES = 32
"""Most problems processed in lockstep (the lane axis of the work arrays)."""
LANES_MIN_BATCH = 8
"""Smallest batch that goes to the lanes layout (below it the lanes are too short to pay)."""
LANES_MAX_DX = 20
"""Largest state size (exclusive) that goes to the lanes layout; larger ones go to rows + BLAS."""
BLAS_MIN_DX = 26
"""From this state size on, the rows layout computes the Q products in BLAS (dgemm); below it
the loops are faster (one step's Q at dX = 14: 2.4 us against 3.3 us in BLAS for the LQR, 3.0
against 3.2 for the game; at dX = 26, the peg's, 7.0 against 7.3 and 8.2 against 7.6)."""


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
    Q, solved the regularised solve (``lanes.game_kernel``)."""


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
    """((groups, lanes W) or None for the rows layout, read-only inputs, value arrays with the
    terminal value filled) for either pass."""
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
    cv [B, T, n], terminal value Vxx_T [B, dX, dX], Vx_T [B, dX]; see ``lanes.lqr_kernel``."""
    B, T, dX, n = Fm.shape
    dU = n - dX
    groups_lanes, inputs, V, v = _prepare(Fm, fv, Cm, cv, Vxx_T, Vx_T)
    if groups_lanes is None:
        G = np.empty((B, T, dU, dX + 1))
        L = np.empty((B, T, dU, dU))
        Li = np.empty((B, T, dU, dU))
        ok = np.empty((B, T), dtype=bool)
        rows.lqr_kernel(*inputs, float(reg), V, v, G, L, Li, ok, dX >= BLAS_MIN_DX)
        return LQRPass((G[..., :dX], G[..., dX], V, v, L, np.swapaxes(Li, -1, -2), ok))
    groups, W = groups_lanes
    G = np.empty((groups, T, dU, dX + 1, W))
    L = np.empty((groups, T, dU, dU, W))
    Li = np.empty((groups, T, dU, dU, W))
    ok = np.empty((groups, T, W), dtype=bool)
    lanes.lqr_kernel(*inputs, float(reg), V, v, G, L, Li, ok)
    G = _from_lanes(G, B)
    return LQRPass((G[..., :dX], G[..., dX], _from_lanes(V, B), _from_lanes(v, B),
                    _from_lanes(L, B), np.swapaxes(_from_lanes(Li, B), -1, -2),
                    _from_lanes(ok, B)))


def game_pass(Fm, fv, Cm, cv, dU, mu_u, mu_v, Vxx_T, Vx_T) -> GamePass:
    """Zero-sum LQ game backward pass of B problems (z = [x; u; v], dU minimiser inputs);
    shapes as ``lqr_pass``; see ``lanes.game_kernel``."""
    B, T, dX, n = Fm.shape
    dW = n - dX
    groups_lanes, inputs, V, v = _prepare(Fm, fv, Cm, cv, Vxx_T, Vx_T)
    if groups_lanes is None:
        G = np.empty((B, T, dW, dX + 1))
        oku = np.empty((B, T), dtype=bool)
        okv = np.empty((B, T), dtype=bool)
        solved = np.empty((B, T), dtype=bool)
        rows.game_kernel(*inputs, int(dU), float(mu_u), float(mu_v), V, v, G, oku, okv, solved,
                         dX >= BLAS_MIN_DX)
        return GamePass((G[..., :dX], G[..., dX], V, v, oku, okv, solved))
    groups, W = groups_lanes
    G = np.empty((groups, T, dW, dX + 1, W))
    oku = np.empty((groups, T, W), dtype=bool)
    okv = np.empty((groups, T, W), dtype=bool)
    solved = np.empty((groups, T, W), dtype=bool)
    lanes.game_kernel(*inputs, int(dU), float(mu_u), float(mu_v), V, v, G, oku, okv, solved)
    G = _from_lanes(G, B)
    return GamePass((G[..., :dX], G[..., dX], _from_lanes(V, B), _from_lanes(v, B),
                     _from_lanes(oku, B), _from_lanes(okv, B), _from_lanes(solved, B)))
