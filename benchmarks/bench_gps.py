"""Wall time of one peg MDGPS iteration, split by phase, beside the physics alone.

    python benchmarks/bench_gps.py [--warmup 4] [--repeats 3] [--seed 0]

One iteration of the experiments/peg_mdgps settings: 4 conditions x 5 rollouts x 100 steps, a
40-component dynamics prior over [x, u, x'] (buffer full after 4 iterations), the 20-component
policy prior, 4000 S-step Adam steps. After `--warmup` iterations (so the mixtures see a full
buffer, as in the steady state of a run) it times `--repeats` further iterations and prints
the phase times (from the loop's own timers), and the time MuJoCo alone takes to replay rollouts
of the same size (`env.step_state` with recorded actions). The ratio iteration / physics is the
framework's overhead over the simulator. Numbers drift on shared machines; compare ratios.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from gps_idg import sampling  # noqa: E402
from gps_idg.loop.configs import GPSConfig
from gps_idg.loop.gps import GPS  # noqa: E402
from gps_idg.tasks import TaskConfig  # noqa: E402


def physics_alone(gps: GPS, samples: sampling.Samples) -> float:
    """Seconds to replay the rollouts' actions through the physics only."""
    tic = time.perf_counter()
    for m, env in enumerate(gps.envs):
        for n in range(samples.N):
            x = samples.X[m, n, 0]
            for t in range(samples.T):
                x = env.step_state(x, samples.U[m, n, t])
    return time.perf_counter() - tic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--warmup", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    cfg = GPSConfig(algorithm="mdgps", iterations=args.warmup + args.repeats, num_samples=5)
    gps = GPS(cfg, TaskConfig(heldout_conditions=(4, 5, 6, 7)), seed=args.seed)
    phases = ("sampling", "dynamics", "cstep", "sstep", "evaluation", "iteration")
    captured: list[dict] = []

    class _Capture:
        def scalars(self, values, step):
            captured.append({k.split("/", 1)[1]: v for k, v in values.items() if k.startswith("time/")})

        def flush(self):
            pass

    gps.monitor = _Capture()
    for _ in range(args.warmup):
        gps.iteration()
    captured.clear()
    physics = []
    for _ in range(args.repeats):
        gps.iteration()
        # rollouts of the same size (the current controllers), replayed through the physics only
        samples = sampling.sample(gps.envs, gps.local.controllers, cfg.num_samples,
                                  np.random.default_rng(args.seed), cfg.noise)
        physics.append(physics_alone(gps, samples))

    print(f"peg MDGPS iteration (M=4, N=5, T=100, K=40, 4000 S-step steps), {args.repeats} repeats "
          f"after {args.warmup} warm-up iterations")
    print(f"{'phase':<12}{'median s':>10}{'min s':>10}")
    for p in phases:
        vals = [c[p] for c in captured]
        print(f"{p:<12}{np.median(vals):>10.3f}{np.min(vals):>10.3f}")
    it = np.median([c["iteration"] for c in captured])
    train = np.median([sum(c[p] for p in ("sampling", "dynamics", "cstep", "sstep")) for c in captured])
    ph = np.median(physics)
    print(f"{'physics':<12}{ph:>10.3f}{np.min(physics):>10.3f}   (2000 control steps = 10000 MuJoCo steps)")
    print(f"iteration / physics alone: {it / ph:.1f}x")
    print(f"training phases (sampling + dynamics + C-step + S-step): {train:.2f} s; "
          f"target <= 3 s -> {'met' if train <= 3.0 else 'missed'}")
    print(f"whole iteration, with the noiseless evaluation on 4 training + 4 held-out conditions: {it:.2f} s")


if __name__ == "__main__":
    main()
