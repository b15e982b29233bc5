"""GPS on the youBot, CI-sized: the three experiment configs through `gps_idg.run.main`, and the
applied-torque control cost (`tasks.AppliedControlCost`) they use."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gps_idg import envs, run
from gps_idg.maths.action_costs import CoshControlCost, DisturbancePenalty
from gps_idg.config import load_experiment
from gps_idg.tasks import AppliedControlCost, NavigationCostConfig, TaskConfig, build_cost
from ci_settings import CI_SWEEP, sets

ROOT = Path(__file__).resolve().parents[1]

# The real configs with a short horizon (the goals stay 2.1 m away: the base covers them in
# about 2 s at full torque), few iterations, a short S-step and small mixtures.
SMALL_GPS = sets({"task.T": 40, "gps.iterations": 4, "gps.num_samples": 3, "gps.sstep.iterations": 300,
                  "gps.dynamics.prior.max_clusters": 4, "gps.policy_prior.gmm.max_clusters": 4,
                  "gps.video_every": 0})
SMALL_SWEEP = sets(CI_SWEEP, {"robustness.gammas": (0.01, 1e3), "robustness.adversary.iterations": 2,
                     "robustness.adversary.num_samples": 3})


def _run(experiment: str, out: Path, *extra: str) -> dict:
    assert run.main(["--quiet", str(ROOT / "experiments" / experiment), "--logdir", str(out), *extra]) == 0
    return json.loads((out / "results.json").read_text())


def _check_gps(results: dict, iterations: int) -> None:
    gps = results["gps"]
    assert len(gps["iterations"]) == iterations
    for record in gps["iterations"]:
        assert np.all(np.isfinite(record["cost_per_condition"])) and len(record["cost_per_condition"]) == 4
        assert len(record["train_success"]) == 4 and len(record["heldout_success"]) == 2
        assert np.all(np.isfinite(record["train_final_distance"] + record["heldout_final_distance"]))
        assert np.all(np.isfinite(record["train_cost"]))
        assert not any(record["cstep_failed"])
    first, last = gps["iterations"][0], gps["iterations"][-1]
    # Learning: the local controllers' samples and the distilled network both cost less than at
    # the first iteration (measured at this size: about 0.6 and 0.55 of it).
    assert last["cost_mean"] < 0.8 * first["cost_mean"], (first["cost_mean"], last["cost_mean"])
    assert np.mean(last["train_cost"]) < 0.8 * np.mean(first["train_cost"])
    final = gps["final"]
    assert final["iteration"] == iterations - 1
    # The final rates are the last iteration's successes: 4 training and 2 held-out conditions.
    assert final["train_success_rate"] == np.mean(last["train_success"])
    assert final["heldout_success_rate"] == np.mean(last["heldout_success"])
    assert all(s == (d < 0.1) for s, d in zip(last["train_success"] + last["heldout_success"],
                                              last["train_final_distance"] + last["heldout_final_distance"]))


def _check_sweep(out: Path, results: dict, gammas: tuple[float, ...]) -> None:
    rob = results["robustness"]
    assert rob["gammas"] == sorted(gammas)
    assert "gamma_star" in rob and "gamma_star" in results["summary"]
    rows = list(csv.DictReader((out / "robustness.csv").open()))
    assert [float(r["gamma"]) for r in rows] == sorted(gammas)
    for r in rows:
        for key in ("adversary_objective", "policy_cost", "final_distance", "effort"):
            assert np.isfinite(float(r[key])), (key, r)
    assert (out / "robustness.png").stat().st_size > 0
    # The adversary's effort is bounded (|v_i| <= 2 N m over T steps) and falls with gamma.
    effort = [float(r["effort"]) for r in rows]
    T = json.loads((out / "config.json").read_text())["task"]["T"]
    assert all(0.0 <= e <= 0.5 * 4 * 2.0**2 * T for e in effort)
    assert effort[-1] < effort[0]
    # At gamma = 1e3 the adversary is negligible: the policy's cost is its nominal cost.
    assert rob["per_gamma"][-1]["policy_cost"] == pytest.approx(rob["nominal_cost"], rel=0.02)


def test_youbot_mdgps_ci(tmp_path):
    config = load_experiment(ROOT / "experiments/youbot_mdgps")
    assert config.task.train_conditions == (0, 1, 2, 3) and config.task.heldout_conditions == (4, 5)
    assert config.task.goal_in_observation and config.gps.algorithm == "mdgps"
    results = _run("youbot_mdgps", tmp_path / "r", *SMALL_GPS)
    _check_gps(results, 4)
    assert (tmp_path / "r" / "checkpoint.pt").is_file() and any((tmp_path / "r" / "tb").iterdir())


def test_youbot_robust_ci(tmp_path):
    results = _run("youbot_robust", tmp_path / "r", *SMALL_GPS, *SMALL_SWEEP)
    _check_gps(results, 4)
    _check_sweep(tmp_path / "r", results, (0.01, 1e3))


def test_youbot_mdgps_idg_ci(tmp_path):
    results = _run("youbot_mdgps_idg", tmp_path / "r", *SMALL_GPS, *SMALL_SWEEP,
                   "--set", "gps.game.gamma_schedule=(1e4, 1e4, 10.0)")
    _check_gps(results, 4)
    records = results["gps"]["iterations"]
    assert results["gps"]["algorithm"] == "mdgps_idg"
    assert [r["game_gamma"] for r in records] == [1e4, 1e4, 10.0, 10.0]
    assert all(len(r["game_bounded"]) == 4 for r in records)
    _check_sweep(tmp_path / "r", results, (0.01, 1e3))


# --------------------------------------------------------------------------------------------
# The control cost on the applied torque
# --------------------------------------------------------------------------------------------


def _cosh() -> CoshControlCost:
    cfg = NavigationCostConfig()
    return CoshControlCost(alpha=cfg.control_alpha, wu=np.ones(4), elementwise=True)


def test_applied_control_cost_equals_cosh_inside_the_bounds_and_is_flat_outside():
    rng = np.random.default_rng(0)
    lo, hi = -2.0 * np.ones(4), 2.0 * np.ones(4)
    term = AppliedControlCost(_cosh(), lo, hi)
    x = rng.normal(size=(3, 7, 6))
    u = rng.uniform(-1.9, 1.9, size=(3, 7, 4))
    inside, plain = term(x, u), _cosh()(x, u)
    for name in ("l", "lu", "luu", "lux"):
        np.testing.assert_allclose(getattr(inside, name), getattr(plain, name), rtol=0, atol=0)
    u_out = u.copy()
    u_out[..., 1] = 5.0 + rng.uniform(size=u.shape[:-1])  # wheel 2 beyond +2 N m
    out = term(x, u_out)
    np.testing.assert_allclose(out.l, _cosh()(x, np.clip(u_out, lo, hi)).l)
    assert np.all(out.lu[..., 1] == 0) and np.all(out.luu[..., 1, :] == 0) and np.all(out.luu[..., :, 1] == 0)
    # Finite differences of the clipped cost agree with the returned gradient everywhere.
    eps = 1e-6
    for i in range(4):
        du = np.zeros(4)
        du[i] = eps
        fd = (term(x, u_out + du).l - term(x, u_out - du).l) / (2 * eps)
        np.testing.assert_allclose(fd, out.lu[..., i], rtol=1e-6, atol=1e-8)


def test_applied_control_cost_leaves_the_disturbance_block():
    rng = np.random.default_rng(1)
    term = AppliedControlCost(_cosh(), -2.0 * np.ones(4), 2.0 * np.ones(4))
    pen = DisturbancePenalty(gamma=3.0, wv=np.ones(4))
    x, u, v = rng.normal(size=(5, 6)), 3.0 * rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    total = term(x, u, v) + pen(x, u, v)
    np.testing.assert_allclose(total.luu[..., 4:, 4:], pen(x, u, v).luu[..., 4:, 4:])
    np.testing.assert_allclose(total.lu[..., 4:], pen(x, u, v).lu[..., 4:])


def test_navigation_cost_charges_the_applied_torque_only_when_asked():
    env = envs.make("youbot", condition=0, T=5)
    xs = np.tile(env.x0, (6, 1))
    us = np.full((5, 4), 10.0)  # far beyond the +-2 N m bound
    plain = build_cost(TaskConfig(env="youbot", cost=NavigationCostConfig()), env).total(xs, us)
    applied = build_cost(TaskConfig(env="youbot", cost=NavigationCostConfig(applied_control=True)), env).total(xs, us)
    pose = 5 * np.sqrt(1e-4 + 2 * 1.5**2)  # at the start, 2.1 m from the goal, heading on target
    assert applied == pytest.approx(pose + 5 * 0.1 * 4 * (np.cosh(2.0) - 1.0))
    assert plain == pytest.approx(pose + 5 * 0.1 * 4 * (np.cosh(10.0) - 1.0))
