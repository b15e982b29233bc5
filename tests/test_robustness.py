"""The brittleness stage: gamma* with its censoring and the acceptance rules, the bisection, the
cost-based tradeoff figures, the evaluation over several rollouts on the real components, the
chart, CSV and results.json of real sweeps, parallel equals serial, and the linear check of the
method (critical gamma = squared H-infinity norm)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gps_idg import run
from gps_idg.stages.robustness import RobustnessConfig
from gps_idg.stages.robustness_report import _jsonable
from gps_idg.stages.robustness_verdict import (
    Acceptance,
    Censored,
    accepted,
    bisect_gamma_star,
    censored_gamma_star,
    cost_double_gamma,
    gamma_star,
    pooled,
    tradeoff_area,
)
from gps_idg.config import ConfigError
from gps_idg.maths.idg import closed_loop_hinf_sq, critical_gamma
from ci_settings import CI_GPS, CI_SWEEP, sets

ROOT = Path(__file__).resolve().parents[1]

SMALL = sets(CI_GPS, CI_SWEEP, {"task.heldout_conditions": (), "robustness.gammas": (1e-4, 1.0, 1e4),
                         "robustness.adversary.iterations": 2, "robustness.adversary.num_samples": 3})

FLOOR = -10.0  # the cost floor of the synthetic results below


def absolute(min_success: int, conditions: int = 4) -> Acceptance:
    """The absolute rule on synthetic results (nominal: every condition succeeds, cost 0)."""
    return Acceptance("absolute", 1.0, 0.0, FLOOR, 0.25, 2.0, min_success, conditions)


def fake_result(g, cost, effort, success_rate=None, eval_cost=None):
    """A _run_gamma-shaped result on 4 conditions: noiseless success where the policy cost stays
    < 50; the rate over the evaluation rollouts and their mean cost default to the noiseless ones."""
    cost, effort = np.asarray(cost, float), np.asarray(effort, float)
    success = cost < 50
    return {"gamma": g, "policy_cost": cost.tolist(), "effort": effort.tolist(),
            "objective": (cost - g * effort).tolist(), "success": success.tolist(),
            "final_distance": (cost / 100).tolist(), "best_iteration": [1] * len(cost),
            "success_rate": (success.astype(float) if success_rate is None else np.asarray(success_rate)).tolist(),
            "eval_cost": (cost if eval_cost is None else np.asarray(eval_cost, float)).tolist(),
            "eval_final_distance": (cost / 100).tolist(),
            "history": [{"sample_objective": (cost - g * effort).tolist()}]}


def test_gamma_star_reads_the_accepted_tail():
    assert gamma_star([1, 2, 3, 4], [False, False, True, True]) == 3
    assert gamma_star([4, 1, 3, 2], [True, False, True, False]) == 3
    assert gamma_star([1, 2, 3], [True, False, True]) == 3, "a lucky low gamma does not count"
    assert gamma_star([1, 2], [False, False]) is None


def test_gamma_star_censoring():
    """Every gamma passes: '<= smallest'; none passes: '> largest' with the reason; else the value."""
    gs = [0.1, 1.0, 10.0]
    assert censored_gamma_star(gs, [True, True, True]) == Censored(0.1, "left", "every gamma passes")
    assert censored_gamma_star(gs, [False, True, True]) == Censored(1.0, "none")
    none = censored_gamma_star(gs, [False, False, False])
    assert none == Censored(10.0, "right", "every attack breaks it")
    assert censored_gamma_star(gs, [True, True, True], nominal_ok=False) == Censored(10.0, "right",
                                                                                      "nominal policy fails")
    assert censored_gamma_star(gs, [True, True, False]).censored == "right"
    assert none.label("gamma*") == "gamma* > 10"
    assert censored_gamma_star(gs, [True] * 3).label("gamma*") == "gamma* <= 0.1"


def test_acceptance_relative_to_an_imperfect_nominal_policy():
    """A policy that succeeds on 2 of 4 conditions without attack: the relative rule accepts it
    where the attack leaves it at 2/4 and its cost within the factor, the absolute rule
    (3 of 4) never does, and a policy that never succeeds is not acceptable at all."""
    config = RobustnessConfig()
    nominal = {"success_rate": [1.0, 1.0, 0.0, 0.0], "eval_cost": [-5.0, -5.0, 20.0, 20.0],
               "cost_floor": [FLOOR] * 4}
    rule = Acceptance.of(config, nominal)
    assert rule.nominal_success_rate == 0.5 and rule.nominal_ok
    # excess cost over the floor: nominal 7.5 + 10 = 17.5
    kept = fake_result(1.0, [0, 0, 60, 60], [1] * 4, success_rate=[1.0, 1.0, 0.0, 0.0],
                       eval_cost=[0.0, 0.0, 25.0, 25.0])
    assert rule.cost_ratio(kept["eval_cost"]) == pytest.approx(22.5 / 17.5)
    assert rule(kept), "2/4 under attack, like the nominal policy"
    def attacked(rate):
        return fake_result(1.0, [0, 60, 60, 60], [1] * 4, success_rate=rate, eval_cost=[0.0, 0.0, 25.0, 25.0])

    assert rule(attacked([1.0, 0.2, 0.0, 0.0])), "a drop of the rate by 0.2 <= the tolerance 0.25"
    assert rule(attacked([1.0, 0.0, 0.0, 0.0])), "one condition lost: 0.25, on the limit"
    assert not rule(attacked([0.8, 0.0, 0.0, 0.0])), "a drop by 0.3"
    costly = fake_result(1.0, [0, 0, 60, 60], [1] * 4, success_rate=[1.0, 1.0, 0.0, 0.0],
                         eval_cost=[10.0, 10.0, 40.0, 40.0])  # excess 35 = 2 x 17.5: on the limit
    assert rule(costly)
    costlier = fake_result(1.0, [0, 0, 60, 60], [1] * 4, success_rate=[1.0, 1.0, 0.0, 0.0],
                           eval_cost=[10.0, 10.0, 41.0, 41.0])
    assert not rule(costlier), "the cost more than doubles above the floor"
    assert not rule(fake_result(1.0, [0] * 4, [1] * 4, success_rate=[1.0] * 4, eval_cost=[math.nan] * 4))
    # The absolute rule (3 of 4): the nominal policy itself fails it, so no gamma passes.
    strict = Acceptance.of(RobustnessConfig(acceptance="absolute", min_success=3), nominal)
    assert not strict.nominal_ok and not strict(kept)
    gs = [0.1, 1.0, 10.0]
    assert censored_gamma_star(gs, [strict(kept)] * 3, strict.nominal_ok).reason == "nominal policy fails"
    assert censored_gamma_star(gs, [rule(kept)] * 3, rule.nominal_ok).censored == "left"
    # never successful without attack: the relative rule has nothing to keep
    hopeless = Acceptance.of(config, {**nominal, "success_rate": [0.0] * 4})
    assert not hopeless.nominal_ok and not hopeless(fake_result(1.0, [60] * 4, [0] * 4))
    # the absolute rule on rates: 3 of 4 conditions' worth of rollouts
    assert strict._passes(0.75, 1.0) and not strict._passes(0.7, 1.0)
    assert Acceptance.of(RobustnessConfig(acceptance="absolute", min_success=2), nominal).nominal_ok


def test_config_validates_the_new_fields():
    for bad in ({"success_tolerance": 1.5}, {"cost_factor": 0.5}, {"eval_rollouts": -1},
                {"bisection_steps": -1}, {"acceptance": "relative", "gammas": (0.0,)}):
        with pytest.raises(ConfigError):
            RobustnessConfig(**bad)
    from gps_idg.sampling import NoiseConfig

    with pytest.raises(ConfigError, match="eval_noise.scale"):
        RobustnessConfig(eval_noise=NoiseConfig(scale=-1.0))
    assert RobustnessConfig().bisection_steps == 3 and RobustnessConfig().acceptance == "relative"


def test_pooling_adversaries_gives_the_upper_envelope():
    """Each gamma gets the best adversary of the whole sweep at that gamma (the brute-force
    maximum of c_j - gamma g_j over every gamma's adversary j), and the picked adversary's
    evaluation over several rollouts comes with it."""
    rng = np.random.default_rng(0)
    gammas = [0.01, 0.1, 1.0, 10.0]
    done = {}
    for g in gammas:
        cost, effort = rng.uniform(0, 100, 3), rng.uniform(0, 10, 3)
        done[g] = fake_result(g, cost, effort, success_rate=rng.integers(0, 6, 3) / 5,
                              eval_cost=cost + rng.uniform(0, 1, 3))
    best = pooled(done)
    for m in range(3):
        for g in gammas:  # the optimum over all candidates, and never below the gamma's own
            options = [done[h]["policy_cost"][m] - g * done[h]["effort"][m] for h in gammas]
            assert best[g]["objective"][m] == pytest.approx(max(options))
            assert best[g]["source_gamma"][m] == gammas[int(np.argmax(options))]
            assert best[g]["objective"][m] >= done[g]["objective"][m]
            source = best[g]["source_gamma"][m]
            for key in ("success_rate", "eval_cost", "eval_final_distance", "success", "effort"):
                assert best[g][key][m] == done[source][key][m], key
    assert any(best[g]["source_gamma"][m] != g for g in gammas for m in range(3)), "pooling picked others"


def test_pooling_keeps_a_failed_local_search_from_flattering_gamma_star():
    """The adversary search at gamma = 2 found nothing (a zero attack), so on its own results
    the policy looks robust from gamma = 2 on. gamma = 1's adversary (cost 80, effort 25) is
    admissible at gamma = 2 and better there (80 - 2 * 25 = 30 > 0 and > gamma = 4's 20 - 2 = 18),
    and it breaks the policy (success only while the cost < 50): pooled, gamma = 2 fails and
    gamma* is 4, not 2. At gamma = 4 the same adversary is worse than 4's own (80 - 100 < 16),
    so 4 keeps its own and passes: pooling does not just spread the strongest attack."""
    strong = fake_result(1.0, [80.0] * 4, [25.0] * 4)
    done = {1.0: strong, 2.0: fake_result(2.0, [0.0] * 4, [0.0] * 4), 4.0: fake_result(4.0, [20.0] * 4, [1.0] * 4)}
    rule = absolute(3)
    gammas = sorted(done)
    own = censored_gamma_star(gammas, [rule(done[g]) for g in gammas])
    assert own == Censored(2.0, "none"), "the failed search alone would report gamma* = 2"
    view = pooled(done)
    assert view[2.0]["source_gamma"] == [1.0] * 4 and view[2.0]["objective"] == [30.0] * 4
    assert view[2.0]["policy_cost"] == [80.0] * 4 and view[2.0]["success"] == [False] * 4
    assert view[4.0]["source_gamma"] == [4.0] * 4, "80 - 4 * 25 = -20 < 20 - 4 * 1 = 16"
    assert [rule(view[g]) for g in gammas] == [False, False, True]
    assert censored_gamma_star(gammas, [rule(view[g]) for g in gammas]) == Censored(4.0, "none")


def test_bisection_skips_what_cannot_be_judged():
    """A sweep gamma without a verdict (its evaluation is not finite: None) counts for neither
    value, so the bracket starts at the largest gamma that was judged and failed; a bisection
    point whose adversary could not be trained (run_gamma returns None) ends the bisection
    without entering the results."""
    rule = absolute(3)

    def verdict(result):
        return None if any(math.isnan(c) for c in result["eval_cost"]) else rule(result)

    nan = fake_result(30.0, [0.0] * 4, [0.0] * 4, eval_cost=[math.nan] * 4)
    done = {1.0: fake_result(1.0, [90.0] * 4, [50.0] * 4), 30.0: nan,
            100.0: fake_result(100.0, [0.0] * 4, [0.0] * 4)}
    calls = []

    def run_gamma(g):
        calls.append(g)
        return fake_result(g, [0.0] * 4, [0.0] * 4) if g > 5 else None  # cannot be trained below 5

    star, refined = bisect_gamma_star(done, [1.0, 30.0, 100.0], run_gamma, 3, verdict, pool=False)
    # the bracket is [1, 100] (30 is unjudged, not failing): 10 passes, sqrt(10) fails to train
    assert calls == [10.0, pytest.approx(10**0.5)]
    assert sorted(done) == [1.0, 10.0, 30.0, 100.0], "the untrained point is not a result"
    assert (star, refined) == (100.0, 10.0)


def test_bisection_is_judged_under_the_final_pool():
    """Bisection between the largest failing sweep gamma (1) and gamma* (100) finds, at
    gamma = 10, an adversary strong enough to break gamma = 100 too once pooled. The early
    decisions are then out of date; both values are judged again under the final pool."""
    weak = fake_result(100.0, [0.0] * 4, [0.0] * 4)  # no attack
    done = {1.0: fake_result(1.0, [90.0] * 4, [5.0] * 4),  # strong but expensive: fails at 1
            100.0: weak}
    calls = []
    rule = absolute(3)

    def run_gamma(g):
        calls.append(g)
        if g == 10.0:  # cheap and strong: pooled, it also wins at gamma = 100
            return fake_result(g, [80.0] * 4, [0.01] * 4)
        return fake_result(g, [0.0] * 4, [0.0] * 4)

    # Without pooling the bisection's new adversary only counts at its own gamma: 10 fails,
    # sqrt(10 * 100) passes.
    star, refined = bisect_gamma_star(dict(done), [1.0, 100.0], run_gamma, 2, rule, pool=False)
    assert calls == [10.0, pytest.approx(10**1.5)]
    assert star == 100.0 and refined == pytest.approx(10**1.5)
    calls.clear()
    star, refined = bisect_gamma_star(done, [1.0, 100.0], run_gamma, 2, rule, pool=True)
    assert calls[0] == 10.0
    view = pooled(done)
    assert not any(view[g]["success"][0] for g in done), "the gamma = 10 attack wins everywhere"
    assert star is None and refined is None
    assert censored_gamma_star([1.0, 100.0], [rule(view[g]) for g in (1.0, 100.0)]).reason == \
        "every attack breaks it"
    # A monotone case: the bisection refines gamma* and never runs a gamma twice.
    done = {1.0: fake_result(1.0, [90.0] * 4, [50.0] * 4), 100.0: weak}
    calls.clear()

    def run_mild(g):
        calls.append(g)
        # below gamma = 5 the search finds a breaking attack, above it a mild one
        return fake_result(g, [60.0] * 4, [4.0] * 4) if g < 5 else fake_result(g, [40.0] * 4, [0.5] * 4)

    star, refined = bisect_gamma_star(done, [1.0, 100.0], run_mild, 3, rule, pool=True)
    assert star == 100.0 and refined is not None and 3.0 < refined <= 10.0
    assert len(calls) == len(set(calls)) == 3
    ok = {g: accepted(pooled(done)[g]["success"], 3) for g in done}
    assert all(ok[g] for g in done if g >= refined)
    assert not ok[max(g for g in done if g < refined)]
    assert bisect_gamma_star(done, [1.0, 100.0], run_mild, 0, rule, pool=True) == (100.0, 100.0)


def smooth_attack(gamma: float, k: np.ndarray) -> dict:
    """The exact adversary of a known problem: on condition m it picks its effort e to maximise
    c(e) - gamma e with c(e) = 2 k_m sqrt(e), so e = k_m^2 / gamma^2 and c = 2 k_m^2 / gamma (every
    other adversary of the family is worse at this gamma, so pooling keeps each gamma's own).
    Each of 5 evaluation rollouts succeeds while c stays below 8 + rollout index (the noise)."""
    cost = 2.0 * k**2 / gamma
    effort = k**2 / gamma**2
    rate = np.mean(cost[:, None] < 8.0 + np.arange(5)[None, :], axis=1)
    return fake_result(gamma, cost, effort, success_rate=rate, eval_cost=cost)


def test_interior_transition_refined_by_bisection():
    """A sweep with an interior transition: gamma* is a sweep point, and 3 bisection steps
    bracket the true transition of the known problem 8x more tightly, in log gamma."""
    k = np.array([1.0, 1.2, 1.4, 1.6])
    config = RobustnessConfig(gammas=(0.01, 0.1, 1.0, 10.0, 100.0), bisection_steps=3)
    nominal = smooth_attack(1e12, k)  # no attack: cost 0, every rollout succeeds
    rule = Acceptance.of(config, {**nominal, "cost_floor": [-1.0] * 4})
    assert rule.nominal_success_rate == 1.0
    # accepted iff the rate stays >= 0.75 and the excess cost (cost + 1) at most doubles: the
    # cost condition binds, 2 sum(k^2) / (4 gamma) + 1 <= 2, i.e. gamma >= sum(k^2) / 2
    true_star = float(np.sum(k**2) / 2)
    gammas = list(config.gammas)
    done = {g: smooth_attack(g, k) for g in gammas}
    calls = []

    def run_gamma(g):
        calls.append(g)
        return smooth_attack(g, k)

    star, refined = bisect_gamma_star(done, gammas, run_gamma, config.bisection_steps, rule, pool=True)
    assert star == 10.0 and len(calls) == 3
    assert refined is not None and true_star <= refined < star
    below = max(g for g in done if g < refined)
    assert below < true_star
    assert math.log(refined / below) == pytest.approx(math.log(10.0) / 8)
    result = censored_gamma_star(sorted(done), [rule(pooled(done)[g]) for g in sorted(done)], rule.nominal_ok)
    assert result == Censored(refined, "none")
    # the cost figure of the same problem: ratio = (c + 1) / 1 = 1 + 2 sum(k^2) / (4 gamma)
    ratios = [rule.cost_ratio(done[g]["eval_cost"]) for g in gammas]
    double = cost_double_gamma(gammas, ratios)
    assert double.censored == "none" and 1.0 < double.value < 10.0
    assert abs(math.log10(double.value / true_star)) < 0.2  # log-log interpolation of 1 + a / gamma


def _two_attacks(g: float, weak_from: float, strong: tuple, weak: tuple) -> dict:
    """The adversary a gamma's search finds: the strong attack (cost, effort) below
    ``weak_from``, the weak one from there on."""
    cost, effort = strong if g < weak_from else weak
    return fake_result(g, [cost] * 4, [effort] * 4)


ATTACKS = {
    # pooled, the strong attack wins below 5.7: 10 passes (its spare, 10^1.5, is not asked
    # for), sqrt(10) and 10^0.75 fail
    "midpoint passes": dict(weak_from=5.0, strong=(60.0, 4.0), weak=(40.0, 0.5)),
    # pooled, it wins below 22: 10 fails, 10^1.5 (the spare point: the one asked for next)
    # passes, 10^1.25 fails
    "midpoint fails": dict(weak_from=20.0, strong=(60.0, 1.0), weak=(40.0, 0.1)),
}


def test_bisection_lookahead_keeps_the_serial_decisions():
    """With spare points offered for idle workers (``lookahead``), the bisection asks for the
    same points, in the same order, with the same results and values as without; each offer
    is the next level of the bisection tree below the asked point, the upper half first."""
    from gps_idg.stages.robustness_verdict import bisection_candidates

    assert bisection_candidates(1.0, 100.0, 2, 7) == pytest.approx([10.0, 10**1.5, 10**0.5, 10**1.75, 10**1.25,
                                                                    10**0.75, 10**0.25])
    assert bisection_candidates(1.0, 100.0, 0, 3) == [10.0], "no level below the last step"
    rule = absolute(3)
    for name, attack in ATTACKS.items():
        serial_calls, done_serial = [], {g: _two_attacks(g, **attack) for g in (1.0, 100.0)}

        def serial(g):
            serial_calls.append(g)
            return _two_attacks(g, **attack)

        expected = bisect_gamma_star(done_serial, [1.0, 100.0], serial, 3, rule, pool=True)
        for lookahead in (1, 3):
            cache, asked, rounds = {}, [], []
            done = {g: _two_attacks(g, **attack) for g in (1.0, 100.0)}

            def with_spares(g, spare):
                asked.append(g)
                if g not in cache:  # a round: the asked point and the spare ones at once
                    rounds.append([g, *spare])
                    assert len(spare) <= lookahead and g not in spare
                    cache.update({h: _two_attacks(h, **attack) for h in [g, *spare]})
                return cache[g]

            got = bisect_gamma_star(done, [1.0, 100.0], with_spares, 3, rule, pool=True, lookahead=lookahead)
            assert got == expected, name
            assert asked == serial_calls and done == done_serial, name
            assert rounds[0] == pytest.approx(bisection_candidates(1.0, 100.0, 2, 1 + lookahead)), name
            # three steps in two rounds: the second point was trained alongside the first
            # ("midpoint fails"), or the third alongside the second ("midpoint passes")
            assert len(rounds) == 2, name
        assert len(serial_calls) == 3


def _fake_gamma(payload: dict) -> dict:
    """`run_gamma`'s stand-in for `_run_gammas` on a real worker pool: the attack of
    ``payload["attack"]`` after a short sleep, its start and end times written to
    ``payload["dir"]``."""
    import os
    import time

    start = time.time()
    time.sleep(0.3)
    g = payload["gamma"]
    (Path(payload["dir"]) / f"{g!r}_{os.getpid()}").write_text(f"{start} {time.time()}")
    return _two_attacks(g, **ATTACKS[payload["attack"]])


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_bisection_on_two_workers_equals_serial(attack, tmp_path, monkeypatch):
    """The sweep's runner on a real two-worker pool: the idle worker trains the bisection's
    next point alongside the current one, and the results (and robustness_partial.pt) are
    those of the serial run; a spare point that the bisection does not ask for is left out."""
    import types

    from gps_idg import checkpoint
    from gps_idg.stages import robustness as stage

    monkeypatch.setattr(stage, "run_gamma", _fake_gamma)
    rob = RobustnessConfig(gammas=(1.0, 100.0), bisection_steps=3)
    out = {}
    for workers in (1, 2):
        d = tmp_path / f"w{workers}"
        d.mkdir()
        config = types.SimpleNamespace(robustness=rob, workers=workers, name="fake")
        done: dict = {}
        failures = stage._run_gammas(config, {"dir": str(d), "attack": attack}, [1.0, 100.0], done,
                                     d / "partial.pt", absolute(3), progress=False)
        assert failures == {}
        runs = {}
        for f in d.glob("*_*"):
            g, pid = f.name.rsplit("_", 1)
            runs[float(g)] = (int(pid), *map(float, f.read_text().split()))
        saved = {r["gamma"]: r for r in checkpoint.load(d / "partial.pt")["results"]}
        out[workers] = done, runs, saved
    (done1, runs1, saved1), (done2, runs2, saved2) = out[1], out[2]
    assert done1 == done2 and sorted(saved1) == sorted(saved2) == sorted(done1)
    assert len(done1) == 5, "two sweep gammas and three bisection points"
    first, spare = 10.0, 10**1.5  # the first bisection point and the upper half's
    pid_a, start_a, end_a = runs2[first]
    pid_b, start_b, end_b = next(r for g, r in runs2.items() if g == pytest.approx(spare))
    assert pid_a != pid_b and start_b < end_a and start_a < end_b, "trained at the same time"
    if attack == "midpoint fails":
        assert sorted(runs2) == sorted(runs1), "no wasted run: the spare was the next point"
    else:
        assert len(runs2) == len(runs1) + 1 and not any(g == pytest.approx(spare) for g in done2)


def test_cost_double_gamma_and_tradeoff_area():
    """A power law ratio = (10 / gamma)^p is a line in (log gamma, log ratio): the interpolated
    doubling gamma and the trapezoidal area are exact for it."""
    gammas = [0.01, 0.1, 1.0, 10.0, 100.0]
    for p in (0.5, 1.0, 2.0):
        ratios = [(10.0 / g) ** p for g in gammas]
        c = cost_double_gamma(gammas, ratios)
        assert c.censored == "none" and c.value == pytest.approx(10.0 / 2 ** (1 / p))
        # ln ratio = p ln 10 (1 - log10 gamma) for gamma <= 10, clipped at 0 above
        assert tradeoff_area(gammas, ratios) == pytest.approx(p * math.log(10.0) * 4.5)
    assert cost_double_gamma(gammas, [1.5] * 5) == Censored(0.01, "left", "the cost never doubles")
    right = cost_double_gamma(gammas, [9, 8, 7, 6, 3])
    assert right.censored == "right" and right.value == 100.0
    assert cost_double_gamma(gammas, [9, 8, math.nan, 1, 1]) == Censored(10.0, "none"), "NaN counts as doubled"
    assert cost_double_gamma(gammas, [9, 8, math.inf, 1, 1]) == Censored(10.0, "none")
    assert cost_double_gamma(gammas[::-1], [1, 1, 1.5, 3, 9]) == cost_double_gamma(gammas, [9, 3, 1.5, 1, 1])
    assert tradeoff_area(gammas, [1.0] * 5) == 0.0 and tradeoff_area([1.0], [5.0]) == 0.0
    assert tradeoff_area(gammas, [0.5] * 5) == 0.0, "an attack cannot lower the cost: clipped at 0"
    assert tradeoff_area(gammas, [1, 2, math.inf, 1, 1]) is None
    clean = _jsonable({"a": [1.0, math.nan], "b": math.inf, "c": np.float64(-math.inf), "d": (np.int64(2),)})
    assert clean == {"a": [1.0, None], "b": None, "c": None, "d": [2]}


def test_cost_floor_is_the_cost_at_the_target():
    """The floor of the cost ratios, `TrajectoryCost.minimum`, is the real task cost of a
    trajectory that sits at the target with zero action (peg: negative), and a lower bound."""
    from gps_idg.tasks import NavigationCostConfig, TaskConfig, build_cost, make_envs

    peg = TaskConfig(T=30)
    env = make_envs(peg, (1,), 0)[0]
    cost = build_cost(peg, env)
    X = np.tile(env.x0, (31, 1))
    X[:, env.ee_slice] = env.ee_target
    floor = cost.minimum(30)
    assert floor < 0 and cost.total(X, np.zeros((30, env.dU))) == pytest.approx(floor, rel=1e-12)
    rng = np.random.default_rng(0)
    assert np.all(cost.total(X + 0.01 * rng.standard_normal((5,) + X.shape), rng.standard_normal((5, 30, 7)))
                  > floor)
    youbot = TaskConfig(env="youbot", T=30, cost=NavigationCostConfig(applied_control=True, final_multiplier=2.0))
    env = make_envs(youbot, (0,), 0)[0]
    cost = build_cost(youbot, env)
    X = np.tile(np.asarray(env.x0, float), (31, 1))
    X[:, :3] = np.asarray(env.goal, float)[:3]
    assert cost.total(X, np.zeros((30, env.dU))) == pytest.approx(cost.minimum(30), rel=1e-12)
    assert cost.minimum(30) == pytest.approx(32 * 1e-2)  # sqrt(alpha) per step, final x2


def test_evaluation_over_rollouts_on_the_real_adversary():
    """On the peg with an untrained network policy and a real adversary: the evaluation of
    `best_adversary` reproduces the adversary's own noiseless evaluation, the noisy rollouts
    change the costs, the same seed gives the same numbers, and the draws do not depend on
    the attack (common random numbers: without action noise, nothing changes)."""
    from gps_idg.loop.adversary import Adversary
    from gps_idg.loop.configs import AdversaryConfig
    from gps_idg.loop.disturbance import disturbance_scale
    from gps_idg.stages.robustness_gamma import _frozen_policy, evaluate_rollouts
    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import PolicyNetConfig
    from gps_idg.sampling import NoiseConfig
    from gps_idg.tasks import TaskConfig, make_envs

    task = TaskConfig(T=20, train_conditions=(0, 1))
    env = make_envs(task, (0,), 0)[0]
    dX, dU, dV = env.dX, env.dU, env.dV
    policy = GaussianMLPPolicy(dX, dU, PolicyNetConfig(), seed=0)
    adv_config = AdversaryConfig(iterations=2, num_samples=2)
    payload = {"task": task, "seed": 5, "policy_config": PolicyNetConfig(), "policy_state": policy.state_dict()}
    with _frozen_policy(payload) as (envs, cost_fns, act, jac):
        adversary = Adversary(act, jac, envs, cost_fns, 0.01, adv_config, task, 5)
        best = adversary.run()
        assert np.any(best["best_iteration"] > 0), "the adversary found something better than nothing"
        scale = disturbance_scale(task, (), 7)
        attack = adversary.best_adversary()
        plain = evaluate_rollouts(envs, cost_fns, act, attack, 0, NoiseConfig(scale=0.1), scale, 5)
        assert plain["eval_cost"] == pytest.approx(best["policy_cost"].tolist(), rel=1e-12)
        assert plain["eval_success"] == best["success"].tolist()
        noisy = evaluate_rollouts(envs, cost_fns, act, attack, 3, NoiseConfig(scale=0.1), scale, 5)
        again = evaluate_rollouts(envs, cost_fns, act, attack, 3, NoiseConfig(scale=0.1), scale, 5)
        assert noisy == again
        assert not np.allclose(noisy["eval_cost"], plain["eval_cost"])
        quiet = evaluate_rollouts(envs, cost_fns, act, attack, 3, NoiseConfig(scale=0.0), scale, 5)
        # (the network evaluated on 4 rollouts at once rounds differently from one: 1e-9)
        assert quiet["eval_cost"] == pytest.approx(plain["eval_cost"], rel=1e-6)
        nominal = evaluate_rollouts(envs, cost_fns, act, None, 3, NoiseConfig(scale=0.1), scale, 5)
        # common random numbers: a zero attack sees the same action noise as no attack at all
        def zero(t, x, noise):
            return np.zeros(x.shape[:-1] + (dV,))

        idle = evaluate_rollouts(envs, cost_fns, act, zero, 3, NoiseConfig(scale=0.1), scale, 5)
        assert idle["eval_cost"] == pytest.approx(nominal["eval_cost"], rel=1e-12)
        assert idle["success_rate"] == nominal["success_rate"]
        assert all(0.0 <= r <= 1.0 for r in nominal["success_rate"] + noisy["success_rate"])
        # the floor is a lower bound of every rollout's cost
        floor = [fn.minimum(20) for fn in cost_fns]
        assert np.all(np.asarray(noisy["eval_cost"]) > floor)
        assert np.all(np.asarray(nominal["eval_cost"]) > floor)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("rob")
    serial, parallel = root / "serial", root / "parallel"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(serial),
                     "--workers", "1", *SMALL]) == 0
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(parallel),
                     "--workers", "2", *SMALL]) == 0
    return serial, parallel


def _no_nonfinite(text: str) -> dict:
    def refuse(name):
        raise AssertionError(f"{name} in results.json")

    return json.loads(text, parse_constant=refuse)


CENSORING = {"none", "left", "right"}


def _check_figures(res: dict) -> None:
    """The figures' contract: value or bound, its direction, the reason."""
    gammas = res["gammas"]
    for name in ("gamma_star", "gamma_cost_double"):
        assert res[f"{name}_censored"] in CENSORING
        value, censored = res[name], res[f"{name}_censored"]
        assert isinstance(value, float) and min(gammas) <= value <= max(gammas)
        if censored == "left":
            assert value == min(gammas)
        if censored == "right":
            assert value == max(gammas)
    if res["gamma_star_censored"] == "right":
        expected = "nominal policy fails" if not res["nominal_acceptable"] else None
        assert res["gamma_star_reason"] in ({expected} if expected else
                                            {"every attack breaks it", "the attack at the largest gamma breaks it"})
    elif res["gamma_star_censored"] == "none":
        assert res["gamma_star_reason"] is None
    assert isinstance(res["tradeoff_area"], float) and res["tradeoff_area"] >= 0
    assert res["robustness_margin"] == pytest.approx(1.0 / res["gamma_star"])
    assert "gamma_star_refined" in res and res["gamma_star_refined_censored"] in CENSORING
    # a sweep without faults: every gamma finished, judged, and gamma* comes from all of them
    assert [r["status"] for r in res["per_gamma"]] == ["ok"] * len(gammas)
    assert all(r["attempts"] == 1 and r["error"] is None and r["nonfinite"] == [] for r in res["per_gamma"])
    assert res["gamma_star_from"] == gammas and res["gamma_star_note"] is None
    assert res["gammas_failed"] == res["gammas_not_judged"] == res["failures"] == []


def test_sweep_outputs(sweep):
    serial, _ = sweep
    rows = list(csv.DictReader((serial / "robustness.csv").open()))
    assert [float(r["gamma"]) for r in rows] == [1e-4, 1.0, 1e4]
    assert (serial / "robustness.png").stat().st_size > 10_000
    results = _no_nonfinite((serial / "results.json").read_text())
    res = results["robustness"]
    for key in ("gammas", "per_gamma", "gamma_star", "gamma_star_censored", "gamma_star_reason",
                "gamma_star_refined", "robustness_margin", "nominal_cost", "nominal_success_rate",
                "largest_gamma_cost_ratio", "gamma_cost_double", "gamma_cost_double_censored",
                "tradeoff_area", "tradeoff", "cost_floor", "acceptance"):
        assert key in res, key
    _check_figures(res)
    assert results["summary"]["gamma_star_censored"] == res["gamma_star_censored"]
    for r in rows:  # the CSV carries the figures and their direction
        assert float(r["gamma_star"]) == res["gamma_star"] and r["gamma_star_censored"] == res["gamma_star_censored"]
        assert r["gamma_cost_double_censored"] == res["gamma_cost_double_censored"]
    per = res["per_gamma"]
    # the adversary's effort and the policy's cost fall as gamma grows (the pooled curve is
    # monotone), and at gamma = 1e4 the policy is unaffected
    assert per[0]["effort"] > per[-1]["effort"]
    for a, b in zip(per[:-1], per[1:]):
        assert a["effort"] >= b["effort"] and a["policy_cost"] >= b["policy_cost"] - 1e-9
    assert abs(res["largest_gamma_cost_ratio"] - 1.0) < 0.1
    assert abs(per[-1]["cost_ratio"] - 1.0) < 0.1 and per[0]["cost_ratio"] > per[-1]["cost_ratio"]
    # the reported adversary is the best one found, never worse than doing nothing
    nominal = np.array(res["nominal"]["policy_cost"])
    for row in per:
        assert np.all(np.array(row["per_condition"]["objective"]) >= nominal - 1e-9 * np.abs(nominal))
        pc = row["per_condition"]
        assert len(pc["success_rate"]) == len(pc["success"]) == 4
        # 1 noiseless + 4 noisy rollouts per condition: rates in fifths
        assert all(abs(5 * r - round(5 * r)) < 1e-9 for r in pc["success_rate"])
        assert row["success_rate"] == pytest.approx(np.mean(pc["success_rate"]))
        assert row["noiseless_success_rate"] == pytest.approx(np.mean(pc["success"]))
    assert np.all(np.array(res["nominal"]["eval_cost"]) > np.array(res["nominal"]["cost_floor"]))


def test_sweep_in_tensorboard(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(sweep[0] / "tb"))
    acc.Reload()
    scalars = acc.Tags()["scalars"]
    for tag in ("robustness/adversary_objective", "robustness/policy_cost", "robustness/success_rate",
                "robustness/effort", "robustness/cost_ratio", "robustness/log10_gamma"):
        assert len(acc.Scalars(tag)) == 3, tag
    assert any(t.startswith("adversary_") for t in scalars)
    assert "robustness/chart" in acc.Tags()["images"]


def test_parallel_equals_serial(sweep):
    serial, parallel = sweep
    a = json.loads((serial / "results.json").read_text())
    b = json.loads((parallel / "results.json").read_text())
    assert a["robustness"] == b["robustness"]
    assert (serial / "robustness.csv").read_text() == (parallel / "robustness.csv").read_text()


def test_tiny_sweep_end_to_end(tmp_path):
    """The smallest sweep through `gps_idg.run`: two gammas, one adversary iteration. The
    barely trained policy does not succeed anywhere, so the relative rule finds nothing to keep:
    gamma* is right-censored with that reason; the absolute rule asking for no success accepts
    every gamma: left-censored. Neither run writes a non-finite number."""
    tiny = ["--set", "task.T=20", "--set", "gps.iterations=2", "--set", "gps.num_samples=3",
            "--set", "gps.sstep.iterations=150", "--set", "gps.dynamics.prior.max_clusters=4",
            "--set", "gps.policy_prior.gmm.max_clusters=4", "--set", "robustness.gammas=(0.01, 100.0)",
            "--set", "robustness.adversary.iterations=1", "--set", "robustness.adversary.num_samples=2",
            "--set", "robustness.adversary.dynamics.prior.max_clusters=4", "--set", "workers=1"]
    out = tmp_path / "tiny"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(out), *tiny]) == 0
    res = _no_nonfinite((out / "results.json").read_text())["robustness"]
    _check_figures(res)
    assert res["gammas"] == [0.01, 100.0] and res["acceptance"] == "relative"
    assert res["eval_rollouts"] == 4 and len(res["per_gamma"]) == 2
    assert res["nominal_success_rate"] == 0.0, "two GPS iterations on 20 steps do not reach the hole"
    assert not res["nominal_acceptable"]
    assert (res["gamma_star"], res["gamma_star_censored"], res["gamma_star_reason"]) == \
        (100.0, "right", "nominal policy fails")
    assert res["bisection"] == [], "no bisection without an interior transition"
    assert res["per_gamma"][0]["cost_ratio"] > res["per_gamma"][1]["cost_ratio"]
    # the absolute rule with min_success = 0 accepts every gamma: gamma* <= 0.01
    policy = ["--set", "gps=None", "--set", f"robustness.policy_checkpoint={out}",
              "--set", "robustness.acceptance='absolute'", "--set", "robustness.min_success=0"]
    out2 = tmp_path / "tiny_absolute"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(out2), *tiny, *policy]) == 0
    res2 = _no_nonfinite((out2 / "results.json").read_text())["robustness"]
    _check_figures(res2)
    assert (res2["gamma_star"], res2["gamma_star_censored"], res2["gamma_star_reason"]) == \
        (0.01, "left", "every gamma passes")
    # the same policy and seed: the same attacks and evaluations, only the verdicts differ
    assert res2["per_gamma"][0]["per_condition"] == res["per_gamma"][0]["per_condition"]
    assert res2["gamma_cost_double"] == res["gamma_cost_double"]
    rows = list(csv.DictReader((out2 / "robustness.csv").open()))
    assert {r["gamma_star_censored"] for r in rows} == {"left"}


def test_critical_gamma_is_the_squared_hinf_norm():
    rng = np.random.default_rng(0)
    dX, dU, dV = 3, 2, 2
    A = rng.standard_normal((dX, dX))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((dX, dU))
    E = rng.standard_normal((dX, dV))
    Q, R = np.eye(dX), 0.1 * np.eye(dU)
    K = -0.1 * rng.standard_normal((dU, dX))
    assert np.max(np.abs(np.linalg.eigvals(A + B @ K))) < 1
    C = np.linalg.cholesky(Q + K.T @ R @ K).T  # C'C = Q + K'RK: the cost output
    hinf = closed_loop_hinf_sq(A + B @ K, E, C)
    short = critical_gamma(A, B, E, Q, R, K, T=5).gamma
    long = critical_gamma(A, B, E, Q, R, K, T=400).gamma
    assert short < long
    assert abs(long / hinf - 1.0) < 0.05


@pytest.mark.parametrize("cost, effort", [(float("nan"), float("nan")), (-3.0, 0.0)])
def test_chart_draws_sweeps_without_a_positive_finite_value(cost, effort):
    """A sweep whose costs are all non-finite (every gamma unjudged) or non-positive, with no
    attack of positive effort, still gives a chart (log axes only where there is data for them)."""
    from gps_idg.stages.robustness_report import plot_robustness

    rows = [{"gamma": g, "adversary_cost": cost, "policy_cost": cost, "success_rate": 1.0, "accepted": None,
             "status": "nonfinite", "effort": effort, "cost_ratio": cost} for g in (0.01, 1.0, 100.0)]
    fig = plot_robustness(rows, cost, None, title="t")
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    assert buf.getvalue()[:4] == b"\x89PNG"
