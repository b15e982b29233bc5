"""CPU and wall time of one S-step, the compiled training loop against the PyTorch one.

    python benchmarks/bench_sstep.py [--repeats 3] [--points 2000] [--iterations 4000]

One `GaussianMLPPolicy.fit` at the peg's size (dX = 26, dU = 7, the 42 x 42 network, minibatches
of 25, the default 4000 Adam steps) on random states, targets and precisions, with
`SStepConfig.backend = "compiled"` (the default: the whole loop in the numba kernel of
`gps_idg/maths/kernels/mlp.py`) and `"torch"` (PyTorch operators step by step), alternating, in
one process, BLAS and torch on one thread. Prints the median and minimum CPU time (process time)
and the median wall time of each, and the ratio torch / compiled of the median CPU times, which
the docs quote. The first, untimed, call loads the kernel from numba's cache (or compiles it).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=2000, help="training points (peg: 4 x 5 x 100)")
    ap.add_argument("--iterations", type=int, default=4000, help="Adam steps per S-step")
    args = ap.parse_args()
    import torch
    from threadpoolctl import threadpool_limits

    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import SStepConfig

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    dX, dU, n = 26, 7, args.points
    X, U = rng.normal(size=(n, dX)), rng.normal(size=(n, dU))
    A = rng.normal(size=(n, dU, dU))
    P = A @ np.swapaxes(A, 1, 2) / dU + np.eye(dU)
    times: dict[str, list[tuple[float, float]]] = {"compiled": [], "torch": []}
    with threadpool_limits(limits=1):
        GaussianMLPPolicy(dX, dU).fit(X, U, P, config=SStepConfig(iterations=10))  # load the kernel
        for _ in range(args.repeats):
            for backend in times:
                pol = GaussianMLPPolicy(dX, dU, seed=0)
                c0, w0 = time.process_time(), time.perf_counter()
                pol.fit(X, U, P, seed=0, config=SStepConfig(iterations=args.iterations, backend=backend))
                times[backend].append((time.process_time() - c0, time.perf_counter() - w0))
    print(f"S-step fit: {args.iterations} Adam steps, {n} points, dX {dX}, dU {dU}, 42 x 42, "
          f"{args.repeats} repeats")
    med = {}
    for backend, v in times.items():
        a = np.array(v)
        med[backend] = float(np.median(a[:, 0]))
        print(f"  {backend:<9} CPU median {med[backend]:.3f} s (min {a[:, 0].min():.3f}), "
              f"wall median {np.median(a[:, 1]):.3f} s")
    print(f"ratio torch / compiled (median CPU): {med['torch'] / med['compiled']:.2f}")


if __name__ == "__main__":
    main()
