"""CPU and wall time of one peg MDGPS iteration, split by phase, beside the physics alone.

    python benchmarks/bench_gps.py [--warmup 4] [--repeats 3] [--seed 0] [--threads 1]

One iteration of the experiments/peg_mdgps settings: 4 conditions x 5 rollouts x 100 steps, a
40-component dynamics prior over [x, u, x'] (buffer full after 4 iterations), the 20-component
policy prior, 4000 S-step Adam steps. After `--warmup` iterations (so the mixtures see a full
buffer, as in the steady state of a run) it times `--repeats` further iterations and prints
the phase times (from the loop's own timers), and the time MuJoCo alone takes to replay rollouts
of the same size (`env.step_state` with recorded actions). The ratio iteration / physics is the
framework's overhead over the simulator. BLAS and torch are limited to ``--threads`` threads (1,
as in a study's runs). The whole iteration and the physics are timed as process CPU time and as
wall time; the goal of issue 16 (at most 2.0 s per iteration on 2 quiet cores) is judged on the
CPU time, which a busy shared machine inflates far less than the wall time (phase times are the
loop's own wall-clock timers). Numbers drift on shared machines; compare ratios.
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
    parser.add_argument("--threads", type=int, default=1, help="BLAS and torch threads")
    args = parser.parse_args()
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(args.threads)
    with threadpool_limits(limits=args.threads):
        run(args)


def run(args: argparse.Namespace) -> None:
    """Warm up, then time ``args.repeats`` iterations and the physics alone; print the table."""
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
    physics, physics_cpu, cpu, wall = [], [], [], []
    for _ in range(args.repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        gps.iteration()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        # rollouts of the same size (the current controllers), replayed through the physics only
        samples = sampling.sample(gps.envs, gps.local.controllers, cfg.num_samples,
                                  np.random.default_rng(args.seed), cfg.noise)
        c0 = time.process_time()
        physics.append(physics_alone(gps, samples))
        physics_cpu.append(time.process_time() - c0)

    print(f"peg MDGPS iteration (M=4, N=5, T=100, K=40, 4000 S-step steps), {args.repeats} repeats "
          f"after {args.warmup} warm-up iterations")
    print(f"{'phase':<12}{'median s':>10}{'min s':>10}")
    for p in phases:
        vals = [c[p] for c in captured]
        print(f"{p:<12}{np.median(vals):>10.3f}{np.min(vals):>10.3f}")
    train = np.median([sum(c[p] for p in ("sampling", "dynamics", "cstep", "sstep")) for c in captured])
    ph = np.median(physics)
    print(f"{'physics':<12}{ph:>10.3f}{np.min(physics):>10.3f}   (2000 control steps = 10000 MuJoCo steps)")
    it_cpu, it_wall, ph_cpu = np.median(cpu), np.median(wall), np.median(physics_cpu)
    print(f"training phases (sampling + dynamics + C-step + S-step), wall: {train:.2f} s")
    print(f"whole iteration (with the noiseless evaluation on 4 training + 4 held-out conditions): "
          f"CPU {it_cpu:.2f} s, wall {it_wall:.2f} s; physics alone CPU {ph_cpu:.3f} s, wall {ph:.3f} s")
    print(f"iteration / physics alone (CPU): {it_cpu / ph_cpu:.1f}x")
    print(f"goal: whole iteration <= 2.0 s of CPU time -> {'met' if it_cpu <= 2.0 else 'missed'}")


if __name__ == "__main__":
    main()
