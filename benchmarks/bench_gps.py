"""CPU and wall time of one peg MDGPS iteration, split by phase, beside the physics alone.

    python benchmarks/bench_gps.py [--warmup 4] [--repeats 3] [--seed 0] [--threads 1] [--no-reference]

One iteration of the experiments/peg_mdgps settings: 4 conditions x 5 rollouts x 100 steps, a
40-component dynamics prior over [x, u, x'] (buffer full after 4 iterations), the 20-component
policy prior, 4000 S-step Adam steps. After `--warmup` iterations (so the mixtures see a full
buffer, as in the steady state of a run) it times `--repeats` further iterations and prints
the phase times (from the loop's own timers), and the time MuJoCo alone takes to replay rollouts
of the same size (`env.step_state` with recorded actions). The ratio iteration / physics is the
framework's overhead over the simulator. BLAS and torch are limited to ``--threads`` threads (1,
as in a study's runs). The whole iteration and the physics are timed as process CPU time and as
wall time. The goal of issue 16 (at most 2.0 s per iteration on 2 quiet cores) is judged on the
CPU time of the training phases the issue names (sampling 4 x 5 rollouts, the dynamics fit with
its K = 40 prior, the C-step, the 4000-step S-step): the iteration's CPU time less that of its
evaluation, which is timed again on its own right after. The evaluation is reported beside it:
its 44 rollouts (the network noiseless and with 4 noisy rollouts on 4 training and 4 held-out
conditions, the teachers noiseless) cost more physics than the whole 2 s. A busy shared machine
inflates CPU time far less than wall time (phase times are the loop's own wall-clock timers).
Numbers drift on shared machines; compare ratios: the same iterations are also run with the
reference settings (the S-step on PyTorch operators, ``sstep.backend = "torch"``, and mixture
fits of up to 5 EM iterations, the defaults before the compiled S-step and the 2-iteration
cap), and the ratios current / reference are printed (``--no-reference`` skips that run).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from gps_idg import sampling  # noqa: E402
import dataclasses  # noqa: E402

from gps_idg.loop.configs import GPSConfig  # noqa: E402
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
    parser.add_argument("--no-reference", action="store_true", help="skip the reference settings' run")
    args = parser.parse_args()
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(args.threads)
    with threadpool_limits(limits=args.threads):
        current = measure(args, GPSConfig(algorithm="mdgps", iterations=args.warmup + args.repeats, num_samples=5))
        report("current defaults", current)
        if not args.no_reference:
            ref = measure(args, reference_config(args.warmup + args.repeats))
            report("reference (S-step on PyTorch operators, mixture fits of up to 5 EM iterations)", ref)
            print("\nratios current / reference (median):")
            for key in ("training_cpu", "iteration_cpu", "iteration_wall"):
                print(f"  {key:<16}{current[key] / ref[key]:6.2f}")
            for p in ("dynamics", "sstep"):
                print(f"  {p + ' (wall)':<16}{current['phases'][p][0] / ref['phases'][p][0]:6.2f}")


def reference_config(iterations: int) -> GPSConfig:
    """The peg MDGPS settings with the S-step on PyTorch operators and 5-iteration mixture fits."""
    cfg = GPSConfig(algorithm="mdgps", iterations=iterations, num_samples=5)
    prior = dataclasses.replace(cfg.dynamics.prior, max_iter=5)
    policy_prior = dataclasses.replace(cfg.policy_prior, gmm=dataclasses.replace(cfg.policy_prior.gmm, max_iter=5))
    return dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, prior=prior),
                               policy_prior=policy_prior,
                               sstep=dataclasses.replace(cfg.sstep, backend="torch"))


def measure(args: argparse.Namespace, cfg: GPSConfig) -> dict:
    """Warm up, then time ``args.repeats`` iterations, their evaluation and the physics alone."""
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
    physics, physics_cpu, cpu, wall, eval_cpu = [], [], [], [], []
    for _ in range(args.repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        gps.iteration()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        # the iteration's evaluation once more, alone: its CPU time (the same rollouts: the
        # network noiseless and noisy on every condition, the teachers noiseless)
        c0 = time.process_time()
        gps.evaluate()
        eval_cpu.append(time.process_time() - c0)
        # rollouts of the same size (the current controllers), replayed through the physics only
        samples = sampling.sample(gps.envs, gps.local.controllers, cfg.num_samples,
                                  np.random.default_rng(args.seed), cfg.noise)
        c0 = time.process_time()
        physics.append(physics_alone(gps, samples))
        physics_cpu.append(time.process_time() - c0)
    return {
        "phases": {p: (float(np.median([c[p] for c in captured])), float(np.min([c[p] for c in captured])))
                   for p in phases},
        "training_wall": float(np.median([sum(c[p] for p in ("sampling", "dynamics", "cstep", "sstep"))
                                          for c in captured])),
        "training_cpu": float(np.median(np.subtract(cpu, eval_cpu))),
        "evaluation_cpu": float(np.median(eval_cpu)),
        "iteration_cpu": float(np.median(cpu)), "iteration_wall": float(np.median(wall)),
        "physics_cpu": float(np.median(physics_cpu)), "physics_wall": float(np.median(physics)),
        "physics_min": float(np.min(physics)), "repeats": args.repeats, "warmup": args.warmup,
        "noisy": cfg.eval_noisy_rollouts,
    }


def report(title: str, r: dict) -> None:
    """Print one settings' table and the goal's verdict."""
    print(f"\n{title}: peg MDGPS iteration (M=4, N=5, T=100, K=40, 4000 S-step steps), "
          f"{r['repeats']} repeats after {r['warmup']} warm-up iterations")
    print(f"{'phase':<12}{'median s':>10}{'min s':>10}")
    for p, (med, low) in r["phases"].items():
        print(f"{p:<12}{med:>10.3f}{low:>10.3f}")
    print(f"{'physics':<12}{r['physics_wall']:>10.3f}{r['physics_min']:>10.3f}   "
          f"(2000 control steps = 10000 MuJoCo steps)")
    print(f"training phases (sampling + dynamics + C-step + S-step): CPU {r['training_cpu']:.2f} s "
          f"(the iteration's CPU time less its evaluation's, {r['evaluation_cpu']:.2f} s), "
          f"wall {r['training_wall']:.2f} s")
    print(f"whole iteration (with the evaluation: the network noiseless and with {r['noisy']} noisy "
          f"rollouts on 4 training + 4 held-out conditions, the teachers noiseless): "
          f"CPU {r['iteration_cpu']:.2f} s, wall {r['iteration_wall']:.2f} s")
    print(f"physics alone (the 20 training rollouts): CPU {r['physics_cpu']:.3f} s, wall "
          f"{r['physics_wall']:.3f} s; training phases / physics alone (CPU): "
          f"{r['training_cpu'] / r['physics_cpu']:.1f}x")
    print(f"goal: the training phases of one iteration (4 conditions x 5 rollouts x 100 steps, K = 40, "
          f"4000 S-step steps) <= 2.0 s of CPU time -> {'met' if r['training_cpu'] <= 2.0 else 'missed'}")


if __name__ == "__main__":
    main()
