"""Judging a gamma sweep: the acceptance rule, gamma* with its censoring, the tradeoff figures.

`Acceptance` is one sweep's rule (`RobustnessConfig.acceptance` with the nominal policy's
numbers) and `verdict` its judgement of one gamma's result (None where the result is not
finite). gamma* is the smallest gamma from which on every gamma is accepted (`gamma_star`),
reported with its censoring (`censored_gamma_star`, a `Censored`) and refined by geometric
bisection (`bisect_gamma_star`); the threshold-free figures read the cost ratio under attack
(`cost_double_gamma`, `tradeoff_area`). With `RobustnessConfig.pool_adversaries` each gamma is
judged by the best adversary of the whole sweep (`pooled`). docs/robustness.md explains them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Literal, Sequence

import numpy as np

if TYPE_CHECKING:
    from gps_idg.stages.robustness import RobustnessConfig

__all__ = [
    "Acceptance",
    "Censored",
    "accepted",
    "verdict",
    "gamma_star",
    "censored_gamma_star",
    "cost_double_gamma",
    "tradeoff_area",
    "pooled",
    "bisection_candidates",
    "judged",
    "bisect_gamma_star",
    "COST_DOUBLE",
]

COST_DOUBLE = 2.0
"""The cost ratio that `gamma_cost_double` reads: the attacked excess cost twice the nominal."""

NOMINAL_FAILS = "nominal policy fails"
EVERY_ATTACK_BREAKS_IT = "every attack breaks it"
LARGEST_GAMMA_BREAKS_IT = "the attack at the largest gamma breaks it"
EVERY_GAMMA_PASSES = "every gamma passes"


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
        `eval_cost`, `cost_floor`, as `robustness_gamma.nominal` returns it)."""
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
    run_gamma: Callable[..., dict | None],
    steps: int,
    accept: Callable[[dict], bool],
    pool: bool,
    lookahead: int = 0,
) -> tuple[float | None, float | None]:
    """(gamma*, refined gamma*) of a sweep, refined by ``steps`` geometric bisection steps.

    ``done`` maps each gamma to its result (as `robustness_gamma.run_gamma` returns it) and
    ``accept`` judges one result (an `Acceptance`); the bisection runs the argument
    ``run_gamma`` at sqrt(lo * hi) between the largest failing sweep gamma and gamma*, and adds
    those results to ``done``. With ``pool`` every decision uses the pooled view (``pooled``),
    which grows with each new adversary: a point accepted early can fail once a stronger
    adversary is found. So both values are judged again at the end, under the final pool:
    gamma* over the sweep gammas, the refined value over every gamma evaluated. Without
    bisection (``steps`` 0, no failing sweep gamma, or no gamma* at all: the transition is not
    interior) both are gamma*. None: the largest gamma fails.

    ``accept`` may return None (a result that cannot be judged: its evaluation is not finite)
    and ``run_gamma`` may return None (the gamma's adversary could not be trained): such a
    gamma counts for neither value, and a bisection point of either kind ends the bisection
    (the bracket cannot be halved past it).

    ``lookahead`` > 0 calls ``run_gamma(mid, spare)`` instead, with ``spare`` the first
    ``lookahead`` later bisection points that mid's verdict and the ones after it could lead to
    (``bisection_candidates``), for a caller with idle workers to train alongside mid and keep
    until asked. The decisions, ``done`` and both values are those of ``lookahead`` 0: a spare
    point enters ``done`` only when the bisection asks for it.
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
    for step in range(steps):
        mid = float(np.sqrt(lo * hi))
        if mid not in done:
            if lookahead > 0:
                spare = [g for g in bisection_candidates(lo, hi, steps - step - 1, lookahead + 1)[1:]
                         if g not in done][:lookahead]
                result = run_gamma(mid, spare)
            else:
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


def bisection_candidates(lo: float, hi: float, depth: int, count: int) -> list[float]:
    """The first ``count`` points of the bisection tree of [lo, hi] in breadth-first order: its
    midpoint sqrt(lo hi), then the midpoints of the two halves, the upper one first (where the
    bisection goes when the midpoint fails, the likelier verdict: a new point is judged under the
    pool of every adversary found before it; in 20 peg_robust runs the first midpoint failed in
    12, and 18 of the 20 bisections took 2 rounds of 2 workers this way, against 12 lower half
    first; docs/robustness.md), and so on, at most ``depth`` levels below the midpoint."""
    out: list[float] = []
    level = [(lo, hi)]
    for _ in range(depth + 1):
        following = []
        for a, b in level:
            mid = float(np.sqrt(a * b))
            out.append(mid)
            if len(out) == count:
                return out
            following += [(mid, b), (a, mid)]
        level = following
    return out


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


def _mean(values: Any) -> float:
    """The mean of numbers (None counts as NaN)."""
    return float(np.mean(np.asarray(values, dtype=float)))


def verdict(accept: Callable[[dict], bool], result: dict) -> bool | None:
    """``accept(result)``, or None when the result cannot be judged: the mean success rate or
    the mean evaluation cost over its rollouts is not finite (a NaN is not a failure)."""
    if not (math.isfinite(_mean(result["success_rate"])) and math.isfinite(_mean(result["eval_cost"]))):
        return None
    return bool(accept(result))
