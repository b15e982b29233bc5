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
with the run), with results identical to a serial run. Each finished gamma is saved at once to
robustness_partial.pt (`--resume` redoes only the others). A gamma whose run raises, or whose
worker process dies, is retried once, serially; if it fails again it is marked `failed` and the
sweep goes on: gamma* and the cost figures are computed from the gammas that could be judged
and say so (`gamma_star_from`, `gamma_star_note`). Non-finite numbers are written as null, each
row says which (`status`, `nonfinite`), and a gamma whose evaluation is not finite is not judged
(`accepted` null).
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from gps_idg import checkpoint, workers
from gps_idg.loop.configs import AdversaryConfig
from gps_idg.config import require
from gps_idg.sampling import NoiseConfig

__all__ = [
    "PAPER_GAMMAS",
    "RobustnessConfig",
    "Acceptance",
    "Censored",
    "run_sweep",
    "gamma_star",
    "censored_gamma_star",
    "cost_double_gamma",
    "tradeoff_area",
    "bisect_gamma_star",
    "accepted",
    "verdict",
    "FAULT_ENV",
    "evaluate_rollouts",
    "pooled",
    "plot_robustness",
]

PAPER_GAMMAS = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.5, 1.5, 2.0, 3.0, 5.0, 7.0)
"""The gamma sweep of the seed paper's peg-insertion figure."""

COST_DOUBLE = 2.0
"""The cost ratio that `gamma_cost_double` reads: the attacked excess cost twice the nominal."""

NOMINAL_FAILS = "nominal policy fails"
EVERY_ATTACK_BREAKS_IT = "every attack breaks it"
LARGEST_GAMMA_BREAKS_IT = "the attack at the largest gamma breaks it"
EVERY_GAMMA_PASSES = "every gamma passes"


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


def accepted(success: Sequence[bool], min_success: int) -> bool:
    """The absolute rule on one rollout per condition: at least `min_success` successes."""
    return int(np.sum(np.asarray(success, dtype=bool))) >= min_success


_SLACK = 1e-9  # rates are ratios of small integers; compare them with this slack


@dataclass(frozen=True)
class Acceptance:
    """The acceptance rule of one sweep: the config's rule with the nominal policy's numbers.

    Costs are compared above the task cost's floor (its lower bound, `TrajectoryCost.minimum`):
    the excess cost c - floor is >= 0, so its ratio is defined whatever the sign of c (the peg's
    cost is negative near the goal). `__call__` judges one gamma's result (per-condition
    `success_rate` and `eval_cost`).
    """

    rule: Literal["relative", "absolute"]
    """Which rule (`RobustnessConfig.acceptance`)."""
    nominal_success_rate: float
    """Success rate of the nominal policy over its evaluation rollouts and conditions."""
    nominal_cost: float
    """Mean cost of the nominal policy over its evaluation rollouts and conditions."""
    cost_floor: float
    """Mean over conditions of the task cost's lower bound."""
    success_tolerance: float
    """Relative rule: allowed drop of the success rate."""
    cost_factor: float
    """Relative rule: allowed factor on the excess cost."""
    min_success: int
    """Absolute rule: successful conditions needed."""
    conditions: int
    """Number of conditions M."""

    @classmethod
    def of(cls, config: RobustnessConfig, nominal: dict) -> "Acceptance":
        """The rule of `config` for a nominal evaluation (per-condition `success_rate`,
        `eval_cost`, `cost_floor`, as `_nominal` returns it)."""
        return cls(rule=config.acceptance,
                   nominal_success_rate=float(np.mean(nominal["success_rate"])),
                   nominal_cost=float(np.mean(nominal["eval_cost"])),
                   cost_floor=float(np.mean(nominal["cost_floor"])),
                   success_tolerance=config.success_tolerance, cost_factor=config.cost_factor,
                   min_success=config.min_success, conditions=len(nominal["success_rate"]))

    def cost_ratio(self, eval_cost: Sequence[float]) -> float:
        """(mean cost - floor) / (nominal cost - floor); inf where it is not defined (a
        non-finite cost, or a nominal cost at the floor)."""
        excess_nominal = self.nominal_cost - self.cost_floor
        excess = float(np.mean(eval_cost)) - self.cost_floor
        if not (math.isfinite(excess) and math.isfinite(excess_nominal)) or excess_nominal <= 0:
            return math.inf
        return max(excess, 0.0) / excess_nominal

    def _passes(self, success_rate: float, cost_ratio: float) -> bool:
        if self.rule == "absolute":
            return success_rate * self.conditions >= self.min_success - _SLACK
        return (success_rate >= self.nominal_success_rate - self.success_tolerance - _SLACK
                and cost_ratio <= self.cost_factor)

    @property
    def nominal_ok(self) -> bool:
        """Whether the nominal policy itself is acceptable: a success rate > 0 and a finite
        cost (relative rule), or at least `min_success` successful conditions (absolute)."""
        if self.rule == "relative":
            return self.nominal_success_rate > 0 and math.isfinite(self.cost_ratio([self.nominal_cost]))
        return self._passes(self.nominal_success_rate, 1.0)

    def __call__(self, result: dict) -> bool:
        """Whether the policy meets the rule under one gamma's (or pooled) attack."""
        if not self.nominal_ok:
            return False
        return self._passes(float(np.mean(result["success_rate"])), self.cost_ratio(result["eval_cost"]))


def gamma_star(gammas: Sequence[float], ok: Sequence[bool]) -> float | None:
    """Smallest gamma such that it and every larger gamma are accepted (None if the largest fails)."""
    order = np.argsort(gammas)
    g = np.asarray(gammas, dtype=float)[order]
    a = np.asarray(ok, dtype=bool)[order]
    star = None
    for gi, ai in zip(g[::-1], a[::-1]):
        if not ai:
            break
        star = float(gi)
    return star


@dataclass(frozen=True)
class Censored:
    """A robustness figure read off a sweep, with its censoring."""

    value: float
    """The figure where the sweep brackets it; otherwise the bound: the smallest gamma (left
    censored) or the largest (right censored)."""
    censored: Literal["none", "left", "right"]
    """`none`: interior; `left`: the true value is <= `value`; `right`: it is > `value`."""
    reason: str | None = None
    """Why it is censored (None when it is not)."""

    def label(self, name: str) -> str:
        """`name = v`, `name <= v` or `name > v`, as the chart writes it."""
        op = {"none": "=", "left": "<=", "right": ">"}[self.censored]
        return f"{name} {op} {self.value:.3g}"


def censored_gamma_star(gammas: Sequence[float], ok: Sequence[bool], nominal_ok: bool = True) -> Censored:
    """gamma* of a sweep with its censoring.

    Every gamma accepted: left censored at the smallest gamma (the policy withstands every
    attack tried). The largest gamma rejected: right censored at the largest gamma, because the
    nominal policy itself is not acceptable (`nominal_ok` False), because every gamma is
    rejected, or because the largest one is. Otherwise the smallest gamma from which on every
    gamma is accepted (`gamma_star`).
    """
    g = sorted(float(x) for x in gammas)
    if not nominal_ok:
        return Censored(g[-1], "right", NOMINAL_FAILS)
    star = gamma_star(gammas, ok)
    if star is None:
        reason = EVERY_ATTACK_BREAKS_IT if not any(ok) else LARGEST_GAMMA_BREAKS_IT
        return Censored(g[-1], "right", reason)
    if star == g[0]:
        return Censored(star, "left", EVERY_GAMMA_PASSES)
    return Censored(star, "none")


def cost_double_gamma(gammas: Sequence[float], ratios: Sequence[float], threshold: float = COST_DOUBLE) -> Censored:
    """The gamma at which the cost ratio under attack falls to `threshold` (2: the excess cost
    doubles), from which on it stays at or below it, interpolated linearly in (log gamma,
    log ratio) between the two sweep points around the crossing.

    A ratio that is not finite counts as above the threshold. Left censored (at the smallest
    gamma) when no gamma exceeds it; right censored (at the largest) when the largest does.
    """
    order = np.argsort(gammas)
    g = np.asarray(gammas, dtype=float)[order]
    r = np.asarray(ratios, dtype=float)[order]
    above = ~(r <= threshold)  # NaN counts as above
    if not above.any():
        return Censored(float(g[0]), "left", "the cost never doubles")
    if above[-1]:
        return Censored(float(g[-1]), "right", "the cost doubles at the largest gamma")
    i = int(np.flatnonzero(above)[-1])
    lo, hi = g[i], g[i + 1]
    if not math.isfinite(r[i]):  # the limit of the interpolation as r[i] grows without bound
        return Censored(float(hi), "none")
    log_r_lo, log_r_hi = math.log(r[i]), math.log(max(r[i + 1], 1e-300))
    t = (log_r_lo - math.log(threshold)) / (log_r_lo - log_r_hi)
    return Censored(float(math.exp(math.log(lo) + t * (math.log(hi) - math.log(lo)))), "none")


def tradeoff_area(gammas: Sequence[float], ratios: Sequence[float]) -> float | None:
    """Area under the tradeoff curve: the integral over log10 gamma, from the smallest to the
    largest sweep gamma, of max(0, ln(cost ratio)) (trapezoidal between sweep points; 0 for a
    single gamma). None when a ratio is not finite."""
    order = np.argsort(gammas)
    x = np.log10(np.asarray(gammas, dtype=float)[order])
    r = np.asarray(ratios, dtype=float)[order]
    if not np.all(np.isfinite(r)):
        return None
    y = np.maximum(np.log(np.maximum(r, 1e-300)), 0.0)
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def judged(done: dict[float, dict], pool: bool) -> dict[float, dict]:
    """The results each gamma is judged by: the pooled view (``pooled``) or its own."""
    return pooled(done) if pool else done


def bisect_gamma_star(
    done: dict[float, dict],
    gammas: Sequence[float],
    run_gamma: Callable[[float], dict],
    steps: int,
    accept: Callable[[dict], bool],
    pool: bool,
) -> tuple[float | None, float | None]:
    """(gamma*, refined gamma*) of a sweep, refined by ``steps`` geometric bisection steps.

    ``done`` maps each gamma to its result (as ``_run_gamma`` returns it) and ``accept`` judges
    one result (an `Acceptance`); the bisection runs ``run_gamma`` at sqrt(lo * hi) between the
    largest failing sweep gamma and gamma*, and adds those results to ``done``. With ``pool``
    every decision uses the pooled view (``pooled``), which grows with each new adversary: a
    point accepted early can fail once a stronger adversary is found. So both values are judged
    again at the end, under the final pool: gamma* over the sweep gammas, the refined value over
    every gamma evaluated. Without bisection (``steps`` 0, no failing sweep gamma, or no gamma*
    at all: the transition is not interior) both are gamma*. None: the largest gamma fails.

    ``accept`` may return None (a result that cannot be judged: its evaluation is not finite)
    and ``run_gamma`` may return None (the gamma's adversary could not be trained): such a
    gamma counts for neither value, and a bisection point of either kind ends the bisection
    (the bracket cannot be halved past it).
    """
    def known(gs: Sequence[float]) -> dict[float, bool]:
        view = judged(done, pool)
        verdicts = {g: accept(view[g]) for g in gs if g in view}
        return {g: bool(v) for g, v in verdicts.items() if v is not None}

    def star_of(gs: Sequence[float]) -> float | None:
        verdicts = known(gs)
        return gamma_star(list(verdicts), list(verdicts.values()))

    star = star_of(gammas)
    failing = [g for g in known(gammas) if star is not None and g < star]
    if not steps or not failing:
        return star, star
    lo, hi = max(failing), star
    for _ in range(steps):
        mid = float(np.sqrt(lo * hi))
        if mid not in done:
            result = run_gamma(mid)
            if result is None:
                break
            done[mid] = result
        ok = accept(judged(done, pool)[mid])
        if ok is None:
            break
        if ok:
            hi = mid
        else:
            lo = mid
    return star_of(gammas), star_of(list(done))


# --------------------------------------------------------------------------------------------
# Evaluation over several rollouts
# --------------------------------------------------------------------------------------------


EVAL_STREAM = 4
"""Stream index of the evaluation noise: np.random.default_rng([seed, EVAL_STREAM]) (the
adversary's own draws use stream 2, the GPS stage's noisy evaluation [seed, 3, iteration])."""


def evaluate_rollouts(envs: Sequence[Any], cost_fns: Sequence[Any], policy_act: Callable,
                      adversary_act: Callable | None, rollouts: int, noise: NoiseConfig,
                      action_scale: np.ndarray, seed: int) -> dict[str, list]:
    """The policy (under an attack, or none) over one noiseless and ``rollouts`` noisy
    rollouts per condition.

    ``policy_act(t, x, noise)`` is the frozen policy's mean (it ignores its noise argument);
    the noisy rollouts add ``action_scale * eps`` to its actions, eps the smoothed noise of
    ``noise`` drawn from np.random.default_rng([seed, EVAL_STREAM]). The control noise is drawn
    first, so every call with the same seed, attacked or not, sees the same eps (common random
    numbers). ``adversary_act`` should be a deterministic attack (`Adversary.best_adversary`).

    Returns per condition: ``success_rate`` over the 1 + rollouts rollouts, the mean
    ``eval_cost`` and ``eval_final_distance``, and the noiseless rollout's ``eval_success``.
    """
    from gps_idg import sampling
    from gps_idg.loop.metrics import state_metrics

    parts = [sampling.sample_noiseless(envs, policy_act, adversary=adversary_act)]
    if rollouts > 0:
        scale = np.asarray(action_scale, dtype=float)

        def noisy(t: int, x: np.ndarray, eps: np.ndarray) -> np.ndarray:
            return policy_act(t, x, None) + scale * eps

        rng = np.random.default_rng([int(seed), EVAL_STREAM])
        parts.append(sampling.sample(envs, noisy, rollouts, rng, noise, adversary=adversary_act,
                                     adversary_noise=NoiseConfig(scale=0.0)))
    X_all = np.concatenate([p.X_all for p in parts], axis=1)  # [M, 1 + rollouts, T + 1, dX]
    U = np.concatenate([p.U for p in parts], axis=1)
    cost = np.stack([fn.total(X_all[m], U[m]) for m, fn in enumerate(cost_fns)])  # [M, N]
    metrics = state_metrics(envs, X_all)
    success, distance = metrics["success"], metrics["distance"]  # [M, N]
    return {"success_rate": success.mean(1).tolist(), "eval_cost": cost.mean(1).tolist(),
            "eval_final_distance": distance.mean(1).tolist(), "eval_success": success[:, 0].tolist()}


# --------------------------------------------------------------------------------------------
# One gamma (runs in a worker process or in-process)
# --------------------------------------------------------------------------------------------


def _policy_tools(policy: Any, observation: Any):
    """(act, jacobian) of a frozen network policy on states (through the observation map)."""
    J_obs = observation.jacobian()  # [dO, dX]

    def act(t: int, x: np.ndarray, noise: np.ndarray | None) -> np.ndarray:
        return policy.act(t, observation(x), None)

    def jacobian(X: np.ndarray) -> np.ndarray:
        return policy.jacobian(observation(X)) @ J_obs

    return act, jacobian


@contextlib.contextmanager
def _frozen_policy(payload: dict):
    """The training environments, their costs and the frozen network (act, jacobian) of a payload,
    with torch on one thread (the same arithmetic in worker processes and in-process)."""
    import torch

    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.tasks import Observation, build_cost, make_envs

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = payload["task"]
        envs = make_envs(task, task.train_conditions, payload["seed"])
        cost_fns = [build_cost(task, env) for env in envs]
        observation = Observation.for_envs(task, envs)
        policy = GaussianMLPPolicy(observation.dO, envs[0].dU, payload["policy_config"])
        policy.load_state_dict(payload["policy_state"])
        policy.eval()
        act, jac = _policy_tools(policy, observation)
        yield envs, cost_fns, act, jac
    finally:
        torch.set_num_threads(threads)


def _evaluate(payload: dict, envs: Sequence[Any], cost_fns: Sequence[Any], act: Callable,
              adversary_act: Callable | None) -> dict[str, list]:
    """`evaluate_rollouts` with the payload's settings (the same seed for every gamma)."""
    from gps_idg.loop.disturbance import disturbance_scale

    rollouts, noise = payload["evaluation"]
    scale = disturbance_scale(payload["task"], (), int(envs[0].dU))  # the task's torque scale
    with threadpool_limits(limits=1, user_api="blas"):
        return evaluate_rollouts(envs, cost_fns, act, adversary_act, rollouts, noise, scale, payload["seed"])


FAULT_ENV = "GPS_IDG_SWEEP_FAULT"
"""Test hook: faults injected into `_run_gamma`, read from this environment variable in the
process that runs the gamma (a worker inherits it). Comma-separated entries
``KIND@GAMMA`` or ``KIND@GAMMA#ATTEMPT`` (only at that attempt, 1 or 2), either followed by
``/NAME`` to hit only the runs of the experiment called NAME (a study of several). KIND: ``raise`` (an
exception), ``exit`` (the process ends at once: os._exit(3)), ``sleep`` (hang for an hour, to
be killed), ``nan`` (the result's objective, policy cost and evaluation cost on the first
condition become NaN)."""

_FAULT_KINDS = ("raise", "exit", "sleep", "nan")


def _injected_faults(gamma: float, attempt: int, name: str | None = None) -> set[str]:
    """The kinds of fault `FAULT_ENV` asks for at this gamma and attempt (in experiment `name`)."""
    kinds = set()
    for entry in os.environ.get(FAULT_ENV, "").split(","):
        if not entry.strip():
            continue
        entry, _, only_name = entry.strip().partition("/")
        kind, _, rest = entry.partition("@")
        where, _, only = rest.partition("#")
        if kind not in _FAULT_KINDS:
            raise ValueError(f"{FAULT_ENV}: unknown fault {kind!r} in {entry!r} (one of {_FAULT_KINDS})")
        if float(where) == gamma and (not only or int(only) == attempt) and (not only_name or only_name == name):
            kinds.add(kind)
    return kinds


def _run_gamma(payload: dict) -> dict:
    """Train and evaluate the adversary of one gamma (picklable for worker processes): the
    noiseless evaluation of the best adversary per condition (`Adversary.run`) and its
    evaluation over several rollouts (`success_rate`, `eval_cost`, `eval_final_distance`).
    `attempts` is the payload's `attempt` (1, or 2 for the retry)."""
    from gps_idg.loop.adversary import Adversary

    gamma = payload["gamma"]
    attempt = int(payload.get("attempt", 1))
    faults = _injected_faults(float(gamma), attempt, payload.get("name"))
    if "raise" in faults:
        raise RuntimeError(f"fault injected by {FAULT_ENV} at gamma {gamma:g}, attempt {attempt}")
    if "exit" in faults:
        os._exit(3)
    if "sleep" in faults:
        import time

        time.sleep(3600)
    with _frozen_policy(payload) as (envs, cost_fns, act, jac):
        adversary = Adversary(act, jac, envs, cost_fns, gamma, payload["adversary"], payload["task"],
                              payload["seed"])
        result = adversary.run()
        evaluation = _evaluate(payload, envs, cost_fns, act, adversary.best_adversary())
    evaluation.pop("eval_success")  # the noiseless rollout again: `success` holds it
    best = adversary.best_controllers
    out = {"gamma": gamma, **{k: np.asarray(v).tolist() for k, v in result.items()}, **evaluation,
           "history": adversary.history, "attempts": attempt,
           # The best adversary per training condition (`Adversary.best_adversary`: v = clip(Kv x
           # + kv, -bound, bound)), kept in robustness_partial.pt for `gps_idg.evaluate`.
           "adversary": {"K": np.array(best.K), "k": np.array(best.k),
                         "bound": None if adversary.bound is None else np.array(adversary.bound)}}
    if "nan" in faults:
        for key in ("objective", "policy_cost", "eval_cost"):
            out[key][0] = math.nan
    return out


def _nominal(payload: dict) -> dict:
    """The policy without any disturbance, per condition: the noiseless rollout's cost, success
    and distance, the rate and means over the evaluation rollouts, and the cost's floor."""
    from gps_idg import sampling
    from gps_idg.loop.expansion import total_costs
    from gps_idg.loop.metrics import _metrics

    with _frozen_policy(payload) as (envs, cost_fns, act, _):
        s = sampling.sample_noiseless(envs, act)
        cost = total_costs(cost_fns, s)[:, 0]
        metrics = _metrics(envs, s)
        evaluation = _evaluate(payload, envs, cost_fns, act, None)
        floor = [fn.minimum(int(env.T)) for fn, env in zip(cost_fns, envs)]
    evaluation.pop("eval_success")
    return {"policy_cost": cost.tolist(), "success": metrics["success"].tolist(),
            "final_distance": metrics["distance"].tolist(), **evaluation, "cost_floor": floor}


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------


_PER_CONDITION = ("objective", "policy_cost", "effort", "success", "final_distance", "best_iteration",
                  "success_rate", "eval_cost", "eval_final_distance")
"""Per-condition values of a gamma's result: the noiseless evaluation of its best adversary
(`objective` = c - gamma g, `policy_cost`, `effort`, `success`, `final_distance`,
`best_iteration`) and its evaluation over several rollouts (`success_rate`, `eval_cost`,
`eval_final_distance`). Pooling carries them together: each belongs to one adversary."""


def pooled(done: dict[float, dict]) -> dict[float, dict]:
    """Per gamma and condition, the best of all adversaries found in the sweep.

    Every adversary is a valid disturbance at every gamma, and its noiseless rollout, hence its
    task cost c_j and effort g_j, does not depend on gamma. So for gamma_i and each condition the
    adversary maximising c_j - gamma_i g_j over every gamma's result j is a better estimate of the
    optimum than gamma_i's own local search alone. The maximiser of this upper envelope of lines
    moves to smaller effort and cost as gamma grows, so the pooled curve is monotone. The picked
    adversary's other values (its success rate and costs over the evaluation rollouts) come with
    it. `source_gamma` records, per condition, whose adversary was used.
    """
    gammas = sorted(done)
    carried = [k for k in _PER_CONDITION if k != "objective"]
    out = {}
    for gi in gammas:
        res = {k: np.array(done[gi][k], dtype=float if k not in ("success", "best_iteration") else None)
               for k in _PER_CONDITION}
        res["source_gamma"] = np.full(res["policy_cost"].shape, gi)
        for gj in gammas:
            cand = done[gj]
            obj = np.asarray(cand["policy_cost"], float) - gi * np.asarray(cand["effort"], float)
            better = obj > res["objective"] + 1e-12 * np.abs(res["objective"])
            if not better.any():
                continue
            for k in carried:
                res[k] = np.where(better, np.asarray(cand[k]), res[k])
            res["objective"] = np.where(better, obj, res["objective"])
            res["source_gamma"] = np.where(better, gj, res["source_gamma"])
        out[gi] = {**done[gi], **{k: v.tolist() for k, v in res.items()}}
    return out


def _load_policy_state(path: str) -> dict:
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    state = checkpoint.load(p)
    try:
        return state["gps"]["policy"]
    except (KeyError, TypeError):
        raise ValueError(f"{p} holds no trained network policy (an mdgps checkpoint)") from None


def _mean(values: Any) -> float:
    """The mean of numbers (None counts as NaN)."""
    return float(np.mean(np.asarray(values, dtype=float)))


def verdict(accept: Callable[[dict], bool], result: dict) -> bool | None:
    """``accept(result)``, or None when the result cannot be judged: the mean success rate or
    the mean evaluation cost over its rollouts is not finite (a NaN is not a failure)."""
    if not (math.isfinite(_mean(result["success_rate"])) and math.isfinite(_mean(result["eval_cost"]))):
        return None
    return bool(accept(result))


STATUSES = ("ok", "nonfinite", "failed")
"""A sweep gamma's `status`: `ok` (finished, every number finite), `nonfinite` (finished; the
numbers listed in `nonfinite` are not finite and written as null), `failed` (its adversary
could not be trained: the run raised or its worker process died, twice)."""


def _row(result: dict, accept: Acceptance) -> dict:
    success = np.asarray(result["success"], dtype=bool)
    row = {
        "gamma": float(result["gamma"]),
        "adversary_objective": _mean(result["objective"]),
        "adversary_cost": -_mean(result["objective"]),
        "policy_cost": _mean(result["policy_cost"]),
        "eval_cost": _mean(result["eval_cost"]),
        "cost_ratio": accept.cost_ratio(np.asarray(result["eval_cost"], dtype=float)),
        "success_rate": _mean(result["success_rate"]),
        "noiseless_success_rate": float(success.mean()),
        "successes": int(success.sum()),
        "final_distance": _mean(result["final_distance"]),
        "effort": _mean(result["effort"]),
        "sample_objective_last": _mean(result["history"][-1]["sample_objective"]),
        "accepted": verdict(accept, result),
        "per_condition": {k: result[k] for k in _PER_CONDITION + ("source_gamma",) if k in result},
    }
    nonfinite = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
    nonfinite += [f"per_condition.{k}" for k, v in row["per_condition"].items()
                  if not np.all(np.isfinite(np.asarray(v, dtype=float)))]
    row.update(status="nonfinite" if nonfinite else "ok", attempts=int(result.get("attempts", 1)),
               error=None, nonfinite=nonfinite)
    return row


_ROW_NUMBERS = ("adversary_objective", "adversary_cost", "policy_cost", "eval_cost", "cost_ratio", "success_rate",
                "noiseless_success_rate", "successes", "final_distance", "effort", "sample_objective_last")


def _failed_row(failure: dict) -> dict:
    """The row of a gamma whose adversary could not be trained: no numbers, the error."""
    row: dict[str, Any] = {k: None for k in _ROW_NUMBERS}
    row.update(gamma=float(failure["gamma"]), accepted=None, per_condition=None, status="failed",
               attempts=failure["attempts"], error=failure["error"], nonfinite=[])
    return row


CSV_COLUMNS = ("gamma", "adversary_objective", "adversary_cost", "policy_cost", "eval_cost", "cost_ratio",
               "success_rate", "noiseless_success_rate", "successes", "final_distance", "effort",
               "sample_objective_last", "accepted", "status", "attempts", "gamma_star", "gamma_star_censored",
               "gamma_cost_double", "gamma_cost_double_censored")
"""robustness.csv: one row per sweep gamma (empty cells: not finite, or a failed gamma); the last
four columns repeat the sweep's figures and their censoring on every row."""


def _write_csv(path: Path, rows: list[dict], figures: dict) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: figures[k] if k in figures else r[k] for k in CSV_COLUMNS})
    checkpoint.atomic_write_text(path, buf.getvalue())


def _finite(values: Sequence[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    return np.where(np.isfinite(a), a, np.nan)


def plot_robustness(rows: list[dict], nominal_cost: float, star: Censored | float | None, title: str = "",
                    cost_double: Censored | None = None, tradeoff: Sequence[dict] = (),
                    nominal_success_rate: float | None = None, cost_factor: float | None = None,
                    note: str | None = None):
    """The robustness chart: the adversary's cost per gamma (bars, log gamma axis); the policy's
    cost and success rate under attack against gamma; and the performance-robustness tradeoff,
    the cost ratio under attack against the adversary's effort. gamma* and the cost-doubling
    gamma are annotated with their censoring ("gamma* <= x", "gamma* > x"), and with ``note``
    (which gammas they come from, when some could not be judged). A row whose `status` is not
    `ok` is marked on the bar chart ("failed", or "not finite" where its verdict is unknown);
    bars of gammas without a verdict are grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if star is not None and not isinstance(star, Censored):
        star = Censored(float(star), "none")
    g = np.array([r["gamma"] for r in rows])
    adv = _finite([r["adversary_cost"] for r in rows])
    cost = _finite([r["policy_cost"] for r in rows])
    succ = _finite([r["success_rate"] for r in rows])
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(16, 4.4))
    width = 0.35 * g  # bars of equal width on the log axis
    ax0.bar(g, np.nan_to_num(adv), width=width,
            color=["lightgray" if r["accepted"] is None else "tab:green" if r["accepted"] else "tab:red"
                   for r in rows], edgecolor="black")
    for r in rows:
        status = r.get("status", "ok")
        if status == "failed" or (status == "nonfinite" and r["accepted"] is None):
            ax0.annotate("failed" if status == "failed" else "not finite", xy=(r["gamma"], 0.03),
                         xycoords=("data", "axes fraction"), rotation=90, ha="center", va="bottom",
                         fontsize=8, color="dimgray")
    ax0.set_xscale("log")
    nonzero = np.abs(adv[np.isfinite(adv) & (adv != 0)])
    ax0.set_yscale("symlog", linthresh=max(1.0, float(nonzero.min())) if nonzero.size else 1.0)
    ax0.set_xlabel("gamma (penalty on the adversary's effort)")
    ax0.set_ylabel("adversary's optimal cost  sum -c + gamma g")
    ax0.set_title("Optimal adversarial cost vs gamma (green: accepted"
                  + ("; grey: no verdict)" if any(r["accepted"] is None for r in rows) else ")"),
                  fontsize=10 if any(r["accepted"] is None for r in rows) else None)
    ax0.axhline(0.0, color="black", linewidth=0.5)
    ax1.plot(g, cost, "o-", color="tab:blue", label="policy cost under attack")
    ax1.axhline(nominal_cost, color="tab:blue", linestyle=":", label="nominal cost")
    ax1.set_xscale("log")
    ax1.set_xlim(ax0.get_xlim())  # the bar chart's gammas (a sweep with no finite cost draws no line)
    shown = np.append(cost[np.isfinite(cost)], nominal_cost if np.isfinite(nominal_cost) else [])
    ax1.set_yscale("log" if shown.size and np.all(shown > 0) else "symlog")
    ax1.set_xlabel("gamma")
    ax1.set_ylabel("policy cost", color="tab:blue")
    twin = ax1.twinx()
    twin.plot(g, succ, "s--", color="tab:orange", label="success rate under attack")
    if nominal_success_rate is not None:
        twin.axhline(nominal_success_rate, color="tab:orange", linestyle=":", label="nominal success rate")
    twin.set_ylim(-0.05, 1.05)
    twin.set_ylabel("success rate under attack", color="tab:orange")
    if star is not None:
        for ax in (ax0, ax1):
            ax.axvline(star.value, color="gray", linestyle="--")
        text = star.label("gamma*") + (f"\n({star.reason})" if star.censored == "right" and star.reason else "")
        text += f"\n{note}" if note else ""
        ax1.annotate(text, xy=(star.value, 0.88), xycoords=("data", "axes fraction"), fontsize=9,
                     ha="right" if star.censored == "right" else "left")
    ax1.set_title("Policy under attack vs gamma")
    lines = ax1.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    labels = ax1.get_legend_handles_labels()[1] + twin.get_legend_handles_labels()[1]
    ax1.legend(lines, labels, loc="lower right", fontsize=7)
    # The tradeoff: every adversary found (grey) and the pooled attack per sweep gamma (line).
    # (log axes: an effort of 0, the attack that does nothing, and ratios <= 0 are not drawn)
    def positive(values: Sequence[float]) -> np.ndarray:
        a = _finite(values)
        return np.where(a > 0, a, np.nan)

    effort = positive([r["effort"] for r in rows])
    ratio = positive([r["cost_ratio"] for r in rows])
    if tradeoff:
        ax2.plot(positive([p["effort"] for p in tradeoff]), positive([p["cost_ratio"] for p in tradeoff]),
                 "o", color="lightgray", markeredgecolor="gray", label="each adversary found")
    ax2.plot(effort, ratio, "o-", color="tab:purple", label="attack per sweep gamma (labels: gamma)")
    for e, rr, gg in zip(effort, ratio, g):
        if np.isfinite(e) and np.isfinite(rr):
            ax2.annotate(f"{gg:g}", (e, rr), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax2.axhline(1.0, color="black", linestyle=":", linewidth=0.8, label="nominal")
    ax2.axhline(COST_DOUBLE, color="black", linestyle="--", linewidth=0.8, label="cost doubled")
    if cost_factor is not None and cost_factor != COST_DOUBLE:
        ax2.axhline(cost_factor, color="gray", linestyle=":", linewidth=0.8, label="acceptance cost factor")
    if np.isfinite(effort).any() or any(np.isfinite(positive([p["effort"] for p in tradeoff]))):
        ax2.set_xscale("log")  # (with no attack of positive effort, the panel stays linear and empty)
    ax2.set_yscale("log")
    drawn = ratio[np.isfinite(ratio)]
    ax2.set_ylim(min(0.8, float(drawn.min()) / 1.2) if drawn.size else 0.8,
                 max(2.5, float(drawn.max()) * 1.5) if drawn.size else 2.5)
    ax2.set_xlabel("adversary's effort  sum_t g(v_t)")
    ax2.set_ylabel("cost ratio  (c - floor) / (c_nominal - floor)")
    title2 = "Performance-robustness tradeoff"
    if cost_double is not None:
        title2 += "\ncost doubles at " + cost_double.label("gamma")
    ax2.set_title(title2, fontsize=10)
    ax2.legend(loc="upper left", fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _jsonable(value: Any) -> Any:
    """Plain Python values for results.json; non-finite numbers become None."""
    from gps_idg.loop.metrics import _jsonable as plain

    return plain(value)


def run_sweep(config: Any, gps: Any, run_dir: Path, monitor: Any, resume: bool, progress: bool,
              timings: dict) -> dict:
    """The robustness stage of an experiment; returns the `robustness` section of results.json."""
    import time

    rob: RobustnessConfig = config.robustness
    task = config.task
    if rob.policy_checkpoint:
        policy_state = _load_policy_state(rob.policy_checkpoint)
    elif gps is not None and gps.policy is not None:
        policy_state = {k: v.clone() for k, v in gps.policy.state_dict().items()}
    else:
        raise ValueError("robustness needs a network policy: an mdgps stage or robustness.policy_checkpoint")
    from gps_idg.policies.neural_config import PolicyNetConfig

    policy_config = config.gps.policy if config.gps is not None else PolicyNetConfig()
    base = {"name": config.name, "task": task, "adversary": rob.adversary, "seed": config.seed,
            "policy_config": policy_config, "policy_state": policy_state,
            "evaluation": (rob.eval_rollouts, rob.eval_noise)}
    tic = time.perf_counter()
    nominal = _nominal(base)
    nominal_cost = float(np.mean(nominal["policy_cost"]))
    accept = Acceptance.of(rob, nominal)

    def judge(result: dict) -> bool | None:
        return verdict(accept, result)

    done: dict[float, dict] = {}
    failures: dict[float, dict] = {}
    partial = run_dir / "robustness_partial.pt"
    if resume and partial.is_file():
        done = {float(r["gamma"]): r for r in checkpoint.load(partial)["results"]}
    gammas = sorted(set(float(g) for g in rob.gammas))
    todo = [g for g in gammas if g not in done]

    def save() -> None:
        checkpoint.save(partial, {"results": [done[g] for g in sorted(done)]})

    with workers.executor(_run_gamma, config.workers) as pool:

        def attempt(gs: list[float], n: int, bar: Any = None) -> dict[float, workers.Outcome]:
            """Attempt `n` at each of `gs`; saves each finished gamma at once; returns the failures."""
            failed = {}
            for i, outcome in pool.map([{**base, "gamma": g, "attempt": n} for g in gs]):
                if outcome.ok:
                    done[gs[i]] = outcome.value
                    save()
                else:
                    failed[gs[i]] = outcome
                    print(f"{config.name}: gamma {gs[i]:g} failed (attempt {n} of 2): {outcome.error}"
                          + (f"\n{outcome.traceback}" if outcome.traceback else ""), file=sys.stderr, flush=True)
                if bar is not None and (outcome.ok or n == 2):
                    bar.update(1)
            return failed

        def run_gammas(gs: list[float], stage: str, bar: Any = None) -> None:
            """Every gamma of `gs` (in parallel), then each failed one again, one at a time; a
            gamma that fails twice goes to `failures`."""
            first = attempt(gs, 1, bar)
            for g in sorted(first):
                again = attempt([g], 2, bar)
                if g in again:
                    failures[g] = {"gamma": g, "stage": stage, "attempts": 2, "error": again[g].error,
                                   "first_error": first[g].error}

        from tqdm.auto import tqdm

        with tqdm(total=len(todo), desc=f"{config.name} gamma sweep", disable=not progress,
                  dynamic_ncols=True) as bar:
            run_gammas(todo, "sweep", bar)

        def view() -> dict[float, dict]:
            return judged(done, rob.pool_adversaries)

        def bisection_point(g: float) -> dict | None:
            run_gammas([g], "bisection")
            return done.get(g)

        sweep_known = [g for g in gammas if g in done and judge(view()[g]) is not None]
        bisect_gamma_star(done, sweep_known, bisection_point, rob.bisection_steps, judge, rob.pool_adversaries)
    final = view()
    rows = [_row(final[g], accept) if g in final else _failed_row(failures[g]) for g in gammas]
    known = [r["gamma"] for r in rows if r["accepted"] is not None]
    unjudged = [r["gamma"] for r in rows if r["accepted"] is None and r["status"] != "failed"]
    failed = [r["gamma"] for r in rows if r["status"] == "failed"]
    if not known:
        raise RuntimeError(f"{config.name}: no gamma of the sweep could be judged (failed: "
                           f"{', '.join(f'{g:g}' for g in failed) or 'none'}; not finite: "
                           f"{', '.join(f'{g:g}' for g in unjudged) or 'none'}); the finished ones "
                           f"are kept in {partial} (--resume retries the rest)")
    note = None
    if len(known) < len(gammas):
        parts = [f"failed: {', '.join(f'{g:g}' for g in failed)}"] if failed else []
        parts += [f"not finite: {', '.join(f'{g:g}' for g in unjudged)}"] if unjudged else []
        note = f"from {len(known)} of {len(gammas)} sweep gammas ({'; '.join(parts)})"
    evaluated = [g for g in sorted(done) if judge(final[g]) is not None]
    star = censored_gamma_star(known, [r["accepted"] for r in rows if r["accepted"] is not None],
                               accept.nominal_ok)
    refined = censored_gamma_star(evaluated, [judge(final[g]) for g in evaluated], accept.nominal_ok)
    ratios = [r["cost_ratio"] for r in rows if r["accepted"] is not None]
    cost_double = cost_double_gamma(known, ratios)
    area = tradeoff_area(known, ratios)
    tradeoff = [{"gamma": g, "effort": _mean(done[g]["effort"]),
                 "cost_ratio": accept.cost_ratio(np.asarray(done[g]["eval_cost"], dtype=float))}
                for g in sorted(done)]
    timings["robustness"] = time.perf_counter() - tic

    figures = {"gamma_star": star.value, "gamma_star_censored": star.censored,
               "gamma_cost_double": cost_double.value, "gamma_cost_double_censored": cost_double.censored}
    _write_csv(run_dir / "robustness.csv", rows, figures)
    fig = plot_robustness(rows, nominal_cost, star, title=config.name, cost_double=cost_double,
                          tradeoff=tradeoff, nominal_success_rate=accept.nominal_success_rate,
                          cost_factor=rob.cost_factor if rob.acceptance == "relative" else None, note=note)
    from gps_idg.media import save_figure

    # drawn once, for the file and the TensorBoard image
    save_figure(fig, run_dir / "robustness.png", monitor, "robustness/chart", dpi=120)
    if monitor is not None:
        for i, r in enumerate(rows):
            scalars = {
                "robustness/adversary_objective": r["adversary_objective"],
                "robustness/policy_cost": r["policy_cost"],
                "robustness/success_rate": r["success_rate"],
                "robustness/final_distance": r["final_distance"],
                "robustness/effort": r["effort"],
                "robustness/cost_ratio": r["cost_ratio"],
                "robustness/log10_gamma": float(np.log10(r["gamma"])),
            }
            monitor.scalars({k: v for k, v in scalars.items() if v is not None and math.isfinite(v)}, i)
            label = f"{r['gamma']:g}"
            for j, h in enumerate(done[r["gamma"]]["history"] if r["gamma"] in done else []):
                monitor.scalars({k: v for k, v in {
                    f"adversary_{label}/objective": _mean(h["sample_objective"]),
                    f"adversary_{label}/policy_cost": _mean(h["sample_policy_cost"])}.items()
                    if math.isfinite(v)}, j)
        monitor.flush()
    largest = rows[-1]
    nominal_nonfinite = [k for k, v in nominal.items() if not np.all(np.isfinite(np.asarray(v, dtype=float)))]
    return _jsonable({
        "gammas": gammas,
        "per_gamma": rows,
        "nominal": nominal,
        "nominal_cost": nominal_cost,
        "nominal_nonfinite": nominal_nonfinite,
        "nominal_success_rate": accept.nominal_success_rate,
        "nominal_eval_cost": accept.nominal_cost,
        "cost_floor": accept.cost_floor,
        "nominal_acceptable": accept.nominal_ok,
        "acceptance": rob.acceptance,
        "success_tolerance": rob.success_tolerance,
        "cost_factor": rob.cost_factor,
        "min_success": rob.min_success,
        "eval_rollouts": rob.eval_rollouts,
        "eval_noise": rob.eval_noise.scale,
        "gamma_star": star.value,
        "gamma_star_censored": star.censored,
        "gamma_star_reason": star.reason,
        "gamma_star_from": known,
        "gamma_star_note": note,
        "gammas_failed": failed,
        "gammas_not_judged": unjudged,
        "failures": [failures[g] for g in sorted(failures)],
        "gamma_star_refined": refined.value,
        "gamma_star_refined_censored": refined.censored,
        "robustness_margin": 1.0 / star.value,
        "gamma_cost_double": cost_double.value,
        "gamma_cost_double_censored": cost_double.censored,
        "tradeoff_area": area,
        "tradeoff": tradeoff,
        "largest_gamma_cost_ratio": (largest["policy_cost"] / nominal_cost
                                     if nominal_cost and largest["policy_cost"] is not None else None),
        "bisection": [[g, judge(final[g])] for g in sorted(done) if g not in gammas],
    })
