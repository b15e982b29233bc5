"""Tests of gps_idg.maths.dual: the dual search on eta, on scalar problems with a known KL(eta)."""

from __future__ import annotations

import numpy as np
import pytest

from gps_idg.maths import dual
from gps_idg.maths.cstep import CStepConfig

CONFIG = CStepConfig()


class ScalarOracle:
    """KL(eta) = c / eta + d / (v_max - eta) per entry: not positive definite below pd_min,
    v_fail at eta >= v_max (d = 0, v_max = inf: the monotone single-player shape)."""

    def __init__(self, c, d=0.0, v_max=np.inf, pd_min=0.0):
        self.c, self.d, self.v_max, self.pd_min = (np.broadcast_to(np.asarray(a, dtype=float), np.shape(c))
                                                   for a in (c, d, v_max, pd_min))
        self.passes = 0

    def kl(self, idx, eta):
        with np.errstate(divide="ignore"):
            return self.c[idx] / eta + np.where(self.d[idx] > 0, self.d[idx] / (self.v_max[idx] - eta), 0.0)

    def solve(self, idx, eta):
        self.passes += 1
        u_fail = eta < self.pd_min[idx]
        v_fail = ~u_fail & (eta >= self.v_max[idx])
        ok = ~u_fail & ~v_fail
        return u_fail, v_fail, {"eta": eta[ok]}

    def evaluate(self, idx, gains):
        return self.kl(idx, gains["eta"]), {"eta": gains["eta"], "kl": self.kl(idx, gains["eta"])}


def search(oracle, eps, eta0=1.0, probe_slope=False, config=CONFIG):
    eps = np.asarray(eps, dtype=float)
    return dual.dual_search(oracle, eps, np.full(eps.shape, eta0), config, probe_slope)


def test_monotone_kl_meets_the_bound_from_any_start():
    c = np.array([1.0, 1.0, 1e-3, 1e3])
    eps = np.array([10.0, 0.01, 1.0, 1.0])
    for eta0 in (1e-8, 1.0, 1e10):
        res = search(ScalarOracle(c), eps, eta0)
        assert res.converged.all() and res.solved.all() and not res.inactive.any()
        assert np.all(np.abs(res.kl - eps) < 0.1 * eps)
        np.testing.assert_allclose(res.solution["eta"], res.solution_eta)
        np.testing.assert_allclose(res.solution_eta, c / eps, rtol=0.11)
        np.testing.assert_array_equal(res.eta, res.solution_eta)  # stopped: the last eta is the solution's
        assert np.all(res.iterations < 30) and np.all(np.isinf(res.unbounded_eta))


def test_inactive_at_min_eta_and_at_an_eta_raised_for_positive_definiteness():
    res = search(ScalarOracle(np.array([1.0, 1.0]), pd_min=np.array([0.0, 2.0])), [1e12, 1e12])
    assert res.converged.all() and res.inactive.all()
    assert res.eta[0] == CONFIG.min_eta
    assert 2.0 <= res.eta[1] < 4.0  # eta_start + del0, + 2 del0, ... until positive definite


def test_not_positive_definite_up_to_max_eta_names_the_condition():
    with pytest.raises(dual.NonPositiveDefiniteError, match="condition 1") as err:
        search(ScalarOracle(np.ones(3), pd_min=np.array([0.0, 1e17, 0.0])), np.ones(3))
    assert err.value.condition == 1 and err.value.eta >= CONFIG.max_eta


def test_gives_up_at_max_eta_and_when_iterations_run_out():
    res = search(ScalarOracle(np.array([1e30])), [1.0])
    assert not res.converged[0] and res.solution_eta[0] == CONFIG.max_eta
    short = search(ScalarOracle(np.array([1.0])), [1e-6], config=CStepConfig(max_iterations=2))
    assert not short.converged[0] and short.iterations[0] == 2
    assert short.eta[0] == 10 * short.solution_eta[0]  # the next eta it would have tried


@pytest.mark.parametrize("eta0", [1e-3, 5.0, 9.99, 50.0])
def test_rising_branch_and_v_fail_converge_on_the_falling_branch(eta0):
    """KL = 1/eta + 1/(10 - eta): minimum 0.4 at eta = 5, rising up to v_fail at eta = 10."""
    oracle = ScalarOracle(np.array([1.0]), d=1.0, v_max=10.0)
    res = search(oracle, [1.0], eta0, probe_slope=True)
    assert res.converged[0] and res.solved[0] and abs(res.kl[0] - 1.0) < 0.1
    assert res.solution_eta[0] < 5.0  # the falling branch (the other root is above 5)
    if eta0 >= 10.0:
        assert res.unbounded_eta[0] == eta0


def test_infeasible_bound_stops_at_the_smallest_kl_and_no_solution_is_flagged():
    oracle = ScalarOracle(np.array([1.0, 1.0]), d=1.0, v_max=np.array([10.0, 0.0]))
    res = search(oracle, [0.1, 1.0], probe_slope=True)
    assert not res.converged.any()
    assert res.solved.tolist() == [True, False] and "eta" in res.solution
    np.testing.assert_allclose(res.solution_eta[0], 5.0, rtol=1e-2)  # the minimum of KL(eta)
    assert np.isfinite(res.unbounded_eta[0]) and res.unbounded_eta[1] == CONFIG.min_eta
    assert np.isnan(res.kl[1]) and np.isnan(res.solution_eta[1])


def test_bad_epsilon_and_store_rows():
    with pytest.raises(ValueError, match="epsilon"):
        search(ScalarOracle(np.ones(2)), [1.0, np.nan])
    store = {}
    dual.store_rows(store, np.array([2, 0]), {"a": np.array([[1.0, 2.0], [3.0, 4.0]])}, 3)
    assert store["a"].shape == (3, 2) and store["a"][2].tolist() == [1.0, 2.0]
