"""`python -m gps_idg.maths.kernels`: compile every backward-pass kernel into numba's disk cache.

    python -m gps_idg.maths.kernels [--jobs N] [--quiet]

A fresh install compiles each of the five kernels (the LQR and the game pass, in the rows and
the lanes layout, and the S-step's training loop ``mlp.adam``) the first time a run uses it,
8-17 s each of a CI-sized run's time. Run once after
``pip install`` (the README's install commands and ``.ci/run`` do), this compiles all five in
``--jobs`` processes at once (default: the CPU count, at most 5) and leaves them in the cache
that every later process loads in well under a second. A kernel already cached is loaded, not
compiled again, so running it twice costs about a second. numba recompiles a kernel whose source
file changed, so after editing ``lanes.py``, ``rows.py`` or ``mlp.py`` run it again (or let the first run
compile). Prints each kernel's time and exits 0; a kernel that fails to compile exits 1 with its
error.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

KERNELS = ("rows.lqr", "rows.game", "lanes.lqr", "lanes.game", "mlp.adam")
"""Each kernel as layout.pass."""


def _problem(B: int, dX: int = 3, dW: int = 2) -> tuple:
    """A small well-posed batch: (Fm, fv, Cm, cv, Vxx_T, Vx_T) with identity-like blocks."""
    n = dX + dW
    Fm = np.concatenate([np.broadcast_to(np.eye(dX), (B, 1, dX, dX)),
                         np.full((B, 1, dX, dW), 0.1)], axis=-1)
    Cm = np.broadcast_to(np.eye(n), (B, 1, n, n)).copy()
    return Fm, np.zeros((B, 1, dX)), Cm, np.zeros((B, 1, n)), np.zeros((B, dX, dX)), np.zeros((B, dX))


def _compile_mlp() -> float:
    """Compile (or load) the S-step kernel with the argument types ``GaussianMLPPolicy`` passes."""
    from gps_idg.maths.kernels import mlp

    sizes = np.array([3, 4, 2], dtype=np.int64)
    w_off, b_off, size = mlp.flat_layout((3, 4, 2))
    theta = np.zeros(size, dtype=np.float32)
    X, U = np.zeros((5, 3), np.float32), np.zeros((5, 2), np.float32)
    P = np.broadcast_to(np.eye(2, dtype=np.float32), (5, 2, 2)).copy()
    order = np.zeros((2, 3), dtype=np.int64)
    tic = time.perf_counter()
    mlp.adam_regression(theta, sizes, w_off, b_off, X, U, P, order, 1e-3, 0.0, 0.9, 0.999, 1e-8,
                        np.zeros_like(theta), np.zeros_like(theta), np.zeros(2, np.float32), 1)
    return time.perf_counter() - tic


def compile_kernel(name: str) -> float:
    """Compile (or load) one kernel by calling its pass on a small problem of its layout;
    returns the seconds it took."""
    from gps_idg.maths import kernels

    if name == "mlp.adam":
        return _compile_mlp()
    layout, which = name.split(".")
    B = kernels.LANES_MIN_BATCH if layout == "lanes" else 1
    assert kernels.use_lanes(B, 3) == (layout == "lanes")
    Fm, fv, Cm, cv, V, v = _problem(B)
    tic = time.perf_counter()
    if which == "lqr":
        kernels.lqr_pass(Fm, fv, Cm, cv, 0.0, V, v)
    else:
        Cm[..., -1, -1] = -1.0  # the maximiser's (last, one-entry) block concave: a saddle
        kernels.game_pass(Fm, fv, Cm, cv, 1, 0.0, 0.0, V, v)
    return time.perf_counter() - tic


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gps_idg.maths.kernels",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=min(len(KERNELS), os.cpu_count() or 1),
                    help="processes compiling at once (default: the CPU count, at most 5)")
    ap.add_argument("--quiet", action="store_true", help="print nothing but errors")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    tic = time.perf_counter()
    failed = 0
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {name: pool.submit(compile_kernel, name) for name in KERNELS}
        for name, future in futures.items():
            try:
                seconds = future.result()
            except Exception as err:  # report every kernel, then fail
                failed += 1
                print(f"error: kernel {name} failed to compile: {err}", file=sys.stderr)
                continue
            if not args.quiet:
                print(f"kernel {name:10s} ready in {seconds:5.1f} s")
    if not args.quiet:
        print(f"all kernels cached in {time.perf_counter() - tic:.1f} s ({args.jobs} processes)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
