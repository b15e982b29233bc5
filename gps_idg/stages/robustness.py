"""The brittleness test: an adversary per gamma against a frozen policy, the robustness curve, gamma*.

For each gamma of a sweep, `gps_idg.loop.adversary.Adversary` trains linear-Gaussian
adversaries (GPS on the disturbance v, added to the policy's torques in the same episode) that
maximise E[sum_t c(x_t, u_t) - gamma g(v_t)]. Per gamma we record the adversary's objective, the policy's
cost, success and final distance under attack, and the adversary's effort sum_t g(v_t).

Evaluation: the nominal policy and the policy under each gamma's best adversary are rolled out
once without noise and `eval_rollouts` times with a small action noise on u (the same draws for
the nominal policy and every adversary: common random numbers); the success rate and the mean
cost over these rollouts are what the acceptance rule reads.

gamma* is the smallest gamma of the sweep from which on (for it and every larger gamma) the
policy meets the acceptance rule: by default relative to the policy's own nominal performance
(success rate within `success_tolerance` of the nominal rate, cost above the cost's floor within
`cost_factor` of the nominal), or the absolute `min_success`. It is censored when the sweep does
not bracket it (`censored_gamma_star`), and refined by geometric bisection when it is interior.
The second, threshold-free figure is the performance-robustness tradeoff: the cost ratio under
attack against the adversary's effort, summarised as the gamma at which the cost doubles
(`cost_double_gamma`) and the area `tradeoff_area`. docs/robustness.md explains how to read them.

Gammas are independent: each runs from the same seed (common random numbers, which also makes
the curve smoother), in worker processes when `workers > 1` (`gps_idg.workers.Pool`: they die
with the run), with results identical to a serial run. The bisection asks for one point at a
time; with idle workers, each round also trains the points that can come next (the next level
of the bisection tree, the upper half first), kept aside until asked for, so a bisection of 3
steps takes 2 rounds on 2 workers when the first midpoint fails and 2 or 3 when it passes,
with the serial run's results. Each finished gamma is saved at once to
robustness_partial.pt (`--resume` redoes only the others). A gamma whose run raises, or whose
worker process dies, is retried once, serially; if it fails again it is marked `failed` and the
sweep goes on: gamma* and the cost figures are computed from the gammas that could be judged
and say so (`gamma_star_from`, `gamma_star_note`). Non-finite numbers are written as null, each
row says which (`status`, `nonfinite`), and a gamma whose evaluation is not finite is not judged
(`accepted` null).

The stage's parts: this module (the config and the sweep), `robustness_gamma` (one gamma's
adversary and the evaluations, in a worker), `robustness_verdict` (the acceptance rule, gamma*,
the tradeoff figures) and `robustness_report` (robustness.csv, the chart, results.json).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from gps_idg import checkpoint, workers
from gps_idg.config import require
from gps_idg.loop.configs import AdversaryConfig
from gps_idg.sampling import NoiseConfig
from gps_idg.stages.robustness_gamma import evaluate_nominal, run_gamma, sweep_payload
from gps_idg.stages.robustness_report import results_section, summarise_sweep, write_sweep_report
from gps_idg.stages.robustness_verdict import Acceptance, bisect_gamma_star, judged, verdict

__all__ = ["PAPER_GAMMAS", "RobustnessConfig", "run_sweep"]

PAPER_GAMMAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.5, 1.5, 2.0, 3.0, 5.0, 7.0)
"""The gamma sweep of the seed paper's peg-insertion figure."""


@dataclass(frozen=True)
class RobustnessConfig:
    """The gamma sweep of the brittleness test and its acceptance rule (docs/robustness.md)."""

    gammas: tuple[float, ...] = PAPER_GAMMAS
    """Penalty weights of the adversary's effort, swept (any order; reported sorted)."""
    adversary: AdversaryConfig = AdversaryConfig()
    """Adversary training per gamma."""
    acceptance: Literal["relative", "absolute"] = "relative"
    """`relative`: under attack the policy keeps its nominal success rate within
    `success_tolerance` and its cost within `cost_factor` of the nominal cost (both above the
    cost's floor); `absolute`: the success rate under attack times the number of conditions is
    at least `min_success` (with `eval_rollouts = 0`, the earlier rule on one noiseless rollout)."""
    success_tolerance: float = 0.25
    """Relative rule: success_rate_attacked >= nominal_success_rate - this (0.25: one of four
    conditions' worth of rollouts)."""
    cost_factor: float = 2.0
    """Relative rule: (cost_attacked - floor) <= this * (nominal_cost - floor), with the mean
    costs over the evaluation rollouts and floor the task cost's lower bound."""
    min_success: int = 3
    """Absolute rule: successful conditions needed under attack (as a rate: min_success / M)."""
    eval_rollouts: int = 4
    """Noisy evaluation rollouts per condition, besides the noiseless one, of the nominal policy
    and of the policy under each adversary (0: the noiseless rollout only)."""
    eval_noise: NoiseConfig = NoiseConfig(scale=0.1)
    """Action noise of those rollouts, added to the policy's torques: smoothed standard-normal
    noise times `scale`, in units of the task's torque scale (peg: PR2_GAINS, else 1). The draws
    come from the run's seed and are the same for the nominal policy and every adversary."""
    bisection_steps: int = 3
    """Geometric bisection steps between the largest failing sweep gamma and gamma* when the
    transition is interior (each trains one more adversary; 0: the sweep only)."""
    policy_checkpoint: str = ""
    """A run directory (or its checkpoint.pt) whose trained policy to test; "" trains it here."""
    pool_adversaries: bool = True
    """Report, per gamma and condition, the best adversary found at any gamma of the sweep
    (`pooled`): every adversary is admissible at every gamma. False: each gamma's own only."""

    def __post_init__(self) -> None:
        require(len(self.gammas) > 0, "gammas", "needs at least one gamma")
        require(all(g > 0 and math.isfinite(g) for g in self.gammas), "gammas",
                f"must all be finite and > 0, got {self.gammas}")
        require(0.0 <= self.success_tolerance <= 1.0, "success_tolerance",
                f"must be in [0, 1], got {self.success_tolerance}")
        require(self.cost_factor >= 1.0, "cost_factor", f"must be >= 1, got {self.cost_factor}")
        require(self.min_success >= 0, "min_success", f"must be >= 0, got {self.min_success}")
        require(self.eval_rollouts >= 0, "eval_rollouts", f"must be >= 0, got {self.eval_rollouts}")
        require(self.eval_noise.scale >= 0, "eval_noise.scale", f"must be >= 0, got {self.eval_noise.scale}")
        require(self.bisection_steps >= 0, "bisection_steps", f"must be >= 0, got {self.bisection_steps}")



def run_sweep(config: Any, gps: Any, run_dir: Path, monitor: Any, resume: bool, progress: bool,
              timings: dict) -> dict:
    """The robustness stage of an experiment; returns the `robustness` section of results.json.

    The nominal policy's evaluation sets the acceptance rule; then every gamma's adversary (in
    workers, each failed gamma retried once), the bisection towards gamma*, the judged sweep,
    and robustness.csv, robustness.png and TensorBoard."""
    rob: RobustnessConfig = config.robustness
    payload = sweep_payload(config, gps)
    tic = time.perf_counter()
    nominal = evaluate_nominal(payload)
    accept = Acceptance.of(rob, nominal)
    gammas = sorted(set(float(g) for g in rob.gammas))
    partial = run_dir / "robustness_partial.pt"
    done: dict[float, dict] = {}
    if resume and partial.is_file():
        done = {float(r["gamma"]): r for r in checkpoint.load(partial)["results"]}
    failures = _run_gammas(config, payload, gammas, done, partial, accept, progress)
    outcome = summarise_sweep(done, failures, gammas, nominal, accept, rob.pool_adversaries, config.name, partial)
    timings["robustness"] = time.perf_counter() - tic
    write_sweep_report(run_dir, monitor, config.name, outcome, rob)
    return results_section(outcome, rob)


def _run_gammas(config: Any, payload: dict, gammas: list[float], done: dict[float, dict], partial: Path,
                accept: Acceptance, progress: bool) -> dict[float, dict]:
    """Run the sweep gammas not yet in `done`, then the bisection points, adding each result to
    `done` (and to `partial`) as it comes; returns the gammas that failed twice."""
    from tqdm.auto import tqdm

    rob: RobustnessConfig = config.robustness

    def judge(result: dict) -> bool | None:
        return verdict(accept, result)

    todo = [g for g in gammas if g not in done]
    with workers.executor(run_gamma, config.workers) as pool:
        runner = _Runner(pool, payload, config.name, done, partial)
        with tqdm(total=len(todo), desc=f"{config.name} gamma sweep", disable=not progress,
                  dynamic_ncols=True) as bar:
            runner.run(todo, "sweep", bar)

        def bisection_point(g: float, spare: list[float] = ()) -> dict | None:
            runner.run([g], "bisection", spare=spare)
            return done.get(g)

        view = judged(done, rob.pool_adversaries)
        sweep_known = [g for g in gammas if g in done and judge(view[g]) is not None]
        # Idle workers train the bisection points that come next on either verdict (kept
        # aside until the bisection asks for them: the results are those of a serial run).
        bisect_gamma_star(done, sweep_known, bisection_point, rob.bisection_steps, judge, rob.pool_adversaries,
                          lookahead=max(0, config.workers - 1))
    return runner.failures


class _Runner:
    """Runs gammas on a pool (`workers.executor`): each finished one goes into `done` and is saved
    to `partial` at once; a failed one is tried again, alone, and if it fails again it goes to
    `failures`. Spare gammas (`run`'s `spare`: points a later call may ask for) run alongside on
    the first attempt and are kept in `spare` (not in `done`, not saved) until asked for; one
    that fails is dropped and, if asked for, run as any other."""

    def __init__(self, pool: Any, payload: dict, name: str, done: dict[float, dict], partial: Path):
        self.pool, self.payload, self.name = pool, payload, name
        self.done, self.partial = done, partial
        self.failures: dict[float, dict] = {}
        self.spare: dict[float, dict] = {}

    def run(self, gs: list[float], stage: str, bar: Any = None, spare: Any = ()) -> None:
        """Every gamma of `gs` (in parallel, with the `spare` gammas not yet known), then each
        failed one again, one at a time. A gamma of `gs` already in `spare` is taken from
        there; when all of them are, nothing runs."""
        for g in [g for g in gs if g in self.spare]:
            self._finish(g, self.spare.pop(g))
        gs = [g for g in gs if g not in self.done]
        if not gs:
            return
        extra = [g for g in spare if g not in self.done and g not in self.spare and g not in gs]
        first = self._attempt(gs, 1, bar, extra)
        for g in sorted(first):
            again = self._attempt([g], 2, bar)
            if g in again:
                self.failures[g] = {"gamma": g, "stage": stage, "attempts": 2, "error": again[g].error,
                                    "first_error": first[g].error}

    def _finish(self, g: float, result: dict) -> None:
        self.done[g] = result
        checkpoint.save(self.partial, {"results": [self.done[g] for g in sorted(self.done)]})

    def _attempt(self, gs: list[float], n: int, bar: Any = None,
                 extra: list[float] = ()) -> dict[float, workers.Outcome]:
        """Attempt `n` at each of `gs` (and of the spare gammas `extra`, into `spare`); saves each
        finished gamma of `gs` at once; returns the failures of `gs`."""
        failed = {}
        every = list(gs) + list(extra)
        for i, outcome in self.pool.map([{**self.payload, "gamma": g, "attempt": n} for g in every]):
            if i >= len(gs):
                if outcome.ok:
                    self.spare[every[i]] = outcome.value
                continue
            if outcome.ok:
                self._finish(gs[i], outcome.value)
            else:
                failed[gs[i]] = outcome
                print(f"{self.name}: gamma {gs[i]:g} failed (attempt {n} of 2): {outcome.error}"
                      + (f"\n{outcome.traceback}" if outcome.traceback else ""), file=sys.stderr, flush=True)
            if bar is not None and (outcome.ok or n == 2):
                bar.update(1)
        return failed
