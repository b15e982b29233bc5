"""Timing of the learned-dynamics fit on peg-insertion transitions.

Measures, on transitions [x_t, u_t, x_{t+1}] (D = 26 + 7 + 26 = 59) of noisy PD-hold rollouts of
the peg task (GPS time convention: T = 100 states, 99 transitions per trajectory):

* cold: a fresh 40-component full-covariance GMM fit (k-means initialisation + EM);
* warm: a warm-started refit after one GPS iteration's worth of new rollouts entered the buffer
  (the oldest ``new`` trajectories dropped);
* update: a full per-condition ``DynamicsModel.update`` (buffer, warm GMM refit, prior evaluation
  at every step, MAP fit, conditioning, initial state) with the buffer already full;
* fit_only: ``fit_dynamics`` with an already fitted prior (the per-step maths alone);
* policy_prior: a warm ``PolicyPriorGMM.update`` (mixture over [x, pi(x)], D = 33, with the
  buffer full) plus ``fit``, for a linear stand-in policy (the network's own evaluation excluded).

Each is timed with BLAS limited to one thread (``blas_single_thread``, the default of
``GMMPriorConfig.single_thread_blas`` and ``DynamicsConfig.single_thread_blas``) and with the default thread count, in the same process,
and reported as medians over ``--repeats`` of the wall time and of the process CPU time (all
threads), with the wall-time ratio default / single-thread: the question is whether extra BLAS
threads shorten the wall time, and the CPU column shows what they cost (the JSON line holds
[CPU, wall] pairs).

    python benchmarks/bench_dynamics.py [--trajectories 20] [--new 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_info

from gps_idg.maths.dynamics import DynamicsConfig, DynamicsModel, fit_dynamics
from gps_idg.maths.priors import GaussianMixturePrior, GMMPriorConfig, transitions
from gps_idg.envs import make
from gps_idg.policies.prior import PolicyPriorConfig, PolicyPriorGMM
from gps_idg.sampling import NoiseConfig, sample

PD_KP = np.array([30.0, 30.0, 5.0, 10.0, 2.0, 2.0, 2.0])  # N m / rad
PD_KD = 0.3 * PD_KP  # N m s / rad
NOISE_STD = np.array([6.0, 6.0, 2.0, 3.0, 0.6, 0.8, 0.5])  # N m


def peg_rollouts(condition: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n rollouts (X [n, T, dX], U [n, T, dU]) of a PD hold around x0 with smoothed torque noise."""
    env = make("peg_insertion", condition=condition, seed=seed)
    x0 = np.asarray(env.x0, dtype=float)

    def act(t, x, noise):
        return PD_KP * (x0[:7] - x[..., :7]) - PD_KD * x[..., 7:14] + NOISE_STD * noise

    s = sample([env], act, n, np.random.default_rng(seed), NoiseConfig())
    return s.X[0], s.U[0]


def _now() -> np.ndarray:
    """(process CPU time, wall time) now (s)."""
    return np.array([time.process_time(), time.perf_counter()])


def _median(times: list) -> tuple[float, float]:
    """Medians of (CPU, wall) pairs."""
    return tuple(float(statistics.median(t[i] for t in times)) for i in (0, 1))


def timed(fn, repeats: int) -> tuple[tuple[float, float], object]:
    """((median CPU s, median wall s) of one call of fn, its last output)."""
    times, out = [], None
    for _ in range(repeats):
        t0 = _now()
        out = fn()
        times.append(_now() - t0)
    return _median(times), out


def bench(X, U, X_new, U_new, gmm: GMMPriorConfig, repeats: int) -> dict:
    z = transitions(X, U)
    pts = z.reshape(-1, z.shape[-1])
    keep = X.shape[0] - X_new.shape[0]
    X_next, U_next = np.concatenate([X[-keep:], X_new]), np.concatenate([U[-keep:], U_new])
    pts_next = transitions(X_next, U_next).reshape(-1, z.shape[-1])
    res = {}

    def cold():
        mix = GaussianMixturePrior(gmm, np.random.default_rng(0))
        return mix.fit(pts)

    res["cold_s"], d = timed(cold, repeats)
    res["cold_em_iterations"] = d.em_iterations

    warm_iters = []

    def warm():
        mix = GaussianMixturePrior(gmm, np.random.default_rng(0))
        mix.fit(pts)
        t0 = _now()
        d = mix.fit(pts_next)
        warm_iters.append(d.em_iterations)
        assert not d.cold_start
        return _now() - t0

    res["warm_s"] = _median([warm() for _ in range(repeats)])
    res["warm_em_iterations"] = int(statistics.median(warm_iters))

    cfg = DynamicsConfig(prior=gmm, single_thread_blas=gmm.single_thread_blas)
    upd = []
    for _ in range(repeats):
        model = DynamicsModel(cfg, np.random.default_rng(0))
        model.prior.update(X, U)  # buffer full, mixture fitted (previous iterations)
        t0 = _now()
        model.update(X_new, U_new)
        upd.append(_now() - t0)
    res["update_s"] = _median(upd)
    res["fit_only_s"], _ = timed(lambda: fit_dynamics(X_new, U_new, model.prior, cfg), repeats)

    gains = np.random.default_rng(0).standard_normal((U.shape[-1], X.shape[-1]))

    def policy_mean(x):
        return x @ gains.T

    pol = []
    for _ in range(repeats):
        prior = PolicyPriorGMM(PolicyPriorConfig(gmm=gmm), np.random.default_rng(0))
        prior.update(X, policy_mean)
        t0 = _now()
        prior.update(X_new, policy_mean)
        prior.fit(X_new, policy_mean(X_new), np.broadcast_to(np.eye(U.shape[-1]), U_new.shape + U.shape[-1:]))
        pol.append(_now() - t0)
    res["policy_prior_s"] = _median(pol)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trajectories", type=int, default=20, help="buffer size (trajectories)")
    ap.add_argument("--new", type=int, default=5, help="rollouts added per GPS iteration")
    ap.add_argument("--clusters", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--condition", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    X, U = peg_rollouts(args.condition, args.trajectories, seed=1)
    X_new, U_new = peg_rollouts(args.condition, args.new, seed=2)
    t_sample = time.perf_counter() - t0
    base = GMMPriorConfig(max_clusters=args.clusters, max_samples=args.trajectories)
    threads = {i["internal_api"]: i["num_threads"] for i in threadpool_info()}
    single = bench(X, U, X_new, U_new, dataclasses.replace(base, single_thread_blas=True), args.repeats)
    default = bench(X, U, X_new, U_new, dataclasses.replace(base, single_thread_blas=False), args.repeats)
    P = X.shape[0] * (X.shape[1] - 1)
    print(f"peg transitions: {X.shape[0]} trajectories x {X.shape[1] - 1} steps = {P} points, "
          f"D = {2 * X.shape[2] + U.shape[2]}, K = {args.clusters}; sampling took {t_sample:.2f} s")
    print(f"BLAS threads by default: {threads}")
    print(f"{'':14s} {'1 thread wall / CPU (s)':>24s} {'default wall / CPU (s)':>24s} {'wall default/1':>15s}")
    for key in ("cold_s", "warm_s", "update_s", "fit_only_s", "policy_prior_s"):
        (c1, w1), (cd, wd) = single[key], default[key]
        print(f"{key:14s} {w1:11.4f} / {c1:8.4f}    {wd:11.4f} / {cd:8.4f}    {wd / w1:12.2f}")
    print(f"EM iterations: cold {single['cold_em_iterations']}, warm {single['warm_em_iterations']}")
    print(json.dumps({"points": P, "single_thread": single, "default_threads": default}))


if __name__ == "__main__":
    main()
