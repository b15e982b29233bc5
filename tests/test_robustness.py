"""The brittleness stage: gamma*, the chart and CSV on the real config, parallel equals serial,
and the linear check of the method (critical gamma = squared H-infinity norm)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gps_idg import run
from gps_idg.algorithms.robustness import (
    bisect_gamma_star,
    closed_loop_hinf_sq,
    critical_gamma,
    gamma_star,
    pooled,
)

ROOT = Path(__file__).resolve().parents[1]

SMALL = [
    "--set", "task.T=20",
    "--set", "task.heldout_conditions=()",
    "--set", "gps.iterations=2",
    "--set", "gps.num_samples=3",
    "--set", "gps.sstep.iterations=150",
    "--set", "gps.dynamics.prior.max_clusters=4",
    "--set", "gps.policy_prior.gmm.max_clusters=4",
    "--set", "robustness.gammas=(1e-4, 1.0, 1e4)",
    "--set", "robustness.adversary.iterations=2",
    "--set", "robustness.adversary.num_samples=3",
    "--set", "robustness.adversary.dynamics.prior.max_clusters=4",
]


def test_gamma_star_reads_the_accepted_tail():
    assert gamma_star([1, 2, 3, 4], [False, False, True, True]) == 3
    assert gamma_star([4, 1, 3, 2], [True, False, True, False]) == 3
    assert gamma_star([1, 2, 3], [True, False, True]) == 3, "a lucky low gamma does not count"
    assert gamma_star([1, 2], [False, False]) is None


def test_pooling_adversaries_gives_the_upper_envelope():
    """Each gamma gets the best adversary of the whole sweep: cost and effort become monotone."""
    rng = np.random.default_rng(0)
    gammas = [0.01, 0.1, 1.0, 10.0]
    done = {}
    for g in gammas:
        cost, effort = rng.uniform(0, 100, 3), rng.uniform(0, 10, 3)
        done[g] = {"gamma": g, "policy_cost": cost.tolist(), "effort": effort.tolist(),
                   "objective": (cost - g * effort).tolist(), "success": (cost < 50).tolist(),
                   "final_distance": (cost / 100).tolist(), "best_iteration": [1, 2, 3], "history": []}
    best = pooled(done)
    for m in range(3):
        cost = [best[g]["policy_cost"][m] for g in gammas]
        effort = [best[g]["effort"][m] for g in gammas]
        assert cost == sorted(cost, reverse=True) and effort == sorted(effort, reverse=True)
        for g in gammas:  # the optimum over all candidates, and never below the gamma's own
            options = [done[h]["policy_cost"][m] - g * done[h]["effort"][m] for h in gammas]
            assert best[g]["objective"][m] == pytest.approx(max(options))
            assert best[g]["objective"][m] >= done[g]["objective"][m]


def fake_result(g, cost, effort):
    """A _run_gamma-shaped result on 4 conditions: success where the policy cost stays < 50."""
    cost, effort = np.asarray(cost, float), np.asarray(effort, float)
    return {"gamma": g, "policy_cost": cost.tolist(), "effort": effort.tolist(),
            "objective": (cost - g * effort).tolist(), "success": (cost < 50).tolist(),
            "final_distance": (cost / 100).tolist(), "best_iteration": [1] * 4, "history": []}


def test_bisection_is_judged_under_the_final_pool():
    """Bisection between the largest failing sweep gamma (1) and gamma* (100) finds, at
    gamma = 10, an adversary strong enough to break gamma = 100 too once pooled. The early
    decisions are then out of date; both values are judged again under the final pool."""
    weak = fake_result(100.0, [0.0] * 4, [0.0] * 4)  # no attack
    done = {1.0: fake_result(1.0, [90.0] * 4, [5.0] * 4),  # strong but expensive: fails at 1
            100.0: weak}
    calls = []

    def run_gamma(g):
        calls.append(g)
        if g == 10.0:  # cheap and strong: pooled, it also wins at gamma = 100
            return fake_result(g, [80.0] * 4, [0.01] * 4)
        return fake_result(g, [0.0] * 4, [0.0] * 4)

    # Without pooling the bisection's new adversary only counts at its own gamma: 10 fails,
    # sqrt(10 * 100) passes.
    star, refined = bisect_gamma_star(dict(done), [1.0, 100.0], run_gamma, 2, 3, pool=False)
    assert calls == [10.0, pytest.approx(10**1.5)]
    assert star == 100.0 and refined == pytest.approx(10**1.5)
    calls.clear()
    star, refined = bisect_gamma_star(done, [1.0, 100.0], run_gamma, 2, 3, pool=True)
    assert calls[0] == 10.0
    view = pooled(done)
    assert not any(view[g]["success"][0] for g in done), "the gamma = 10 attack wins everywhere"
    assert star is None and refined is None
    # A monotone case: the bisection refines gamma* and never runs a gamma twice.
    done = {1.0: fake_result(1.0, [90.0] * 4, [50.0] * 4), 100.0: weak}
    calls.clear()

    def run_mild(g):
        calls.append(g)
        # below gamma = 5 the search finds a breaking attack, above it a mild one
        return fake_result(g, [60.0] * 4, [4.0] * 4) if g < 5 else fake_result(g, [40.0] * 4, [0.5] * 4)

    star, refined = bisect_gamma_star(done, [1.0, 100.0], run_mild, 3, 3, pool=True)
    assert star == 100.0 and refined is not None and 3.0 < refined <= 10.0
    assert len(calls) == len(set(calls)) == 3
    ok = {g: sum(pooled(done)[g]["success"]) >= 3 for g in done}
    assert all(ok[g] for g in done if g >= refined)
    assert not ok[max(g for g in done if g < refined)]
    assert bisect_gamma_star(done, [1.0, 100.0], run_mild, 0, 3, pool=True) == (100.0, 100.0)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("rob")
    serial, parallel = root / "serial", root / "parallel"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(serial),
                     "--workers", "1", *SMALL]) == 0
    assert run.main(["--quiet", str(ROOT / "experiments/peg_robust"), "--logdir", str(parallel),
                     "--workers", "2", *SMALL]) == 0
    return serial, parallel


def test_sweep_outputs(sweep):
    serial, _ = sweep
    rows = list(csv.DictReader((serial / "robustness.csv").open()))
    assert [float(r["gamma"]) for r in rows] == [1e-4, 1.0, 1e4]
    assert (serial / "robustness.png").stat().st_size > 10_000
    res = json.loads((serial / "results.json").read_text())["robustness"]
    for key in ("gammas", "per_gamma", "gamma_star", "robustness_margin", "nominal_cost", "largest_gamma_cost_ratio"):
        assert key in res
    per = res["per_gamma"]
    # the adversary's effort and the policy's cost fall as gamma grows (the pooled curve is
    # monotone), and at gamma = 1e4 the policy is unaffected
    assert per[0]["effort"] > per[-1]["effort"]
    for a, b in zip(per[:-1], per[1:]):
        assert a["effort"] >= b["effort"] and a["policy_cost"] >= b["policy_cost"] - 1e-9
    assert abs(res["largest_gamma_cost_ratio"] - 1.0) < 0.1
    # the reported adversary is the best one found, never worse than doing nothing
    nominal = np.array(res["nominal"]["policy_cost"])
    for row in per:
        assert np.all(np.array(row["per_condition"]["objective"]) >= nominal - 1e-9 * np.abs(nominal))


def test_sweep_in_tensorboard(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(sweep[0] / "tb"))
    acc.Reload()
    scalars = acc.Tags()["scalars"]
    for tag in ("robustness/adversary_objective", "robustness/policy_cost", "robustness/success_rate",
                "robustness/effort", "robustness/log10_gamma"):
        assert len(acc.Scalars(tag)) == 3, tag
    assert any(t.startswith("adversary_") for t in scalars)
    assert "robustness/chart" in acc.Tags()["images"]


def test_parallel_equals_serial(sweep):
    serial, parallel = sweep
    a = json.loads((serial / "results.json").read_text())
    b = json.loads((parallel / "results.json").read_text())
    assert a["robustness"] == b["robustness"]
    assert (serial / "robustness.csv").read_text() == (parallel / "robustness.csv").read_text()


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
