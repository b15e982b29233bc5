"""The trajopt stage (youBot iLQG / iDG) CI-sized: outputs, closed-loop evaluation, matched energy."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede dm_control's import

import numpy as np
import pytest

from gps_idg import run
from gps_idg.config import ConfigError, load_experiment
from gps_idg.monitor import Monitor, tag_is_documented
from gps_idg.stages.trajopt import PAPER_GAMMAS, TrajOptStageConfig, run_trajopt
from gps_idg.stages.trajopt_eval import closed_loop, matched_random_disturbance
from gps_idg.stages.trajopt_report import CSV_COLUMNS
from gps_idg.stages.trajopt_solve import _solve, goal_env, solver_config, stage_cost

ROOT = Path(__file__).resolve().parents[1]
GAMMAS = (3.0, 0.65)
# CI size: 3 s horizons (the base still reaches the goals), few iterations, tiny videos.
SMALL = dict(T=30, gammas=GAMMAS, max_iter=8, random_seeds=2, video_stride=10, video_size=(48, 64),
             video_gamma=0.5)


def _stage(tmp: Path, workers: int = 1, **kw) -> tuple[dict, dict]:
    cfg = SimpleNamespace(name="ci", seed=0, workers=workers, trajopt=TrajOptStageConfig(**{**SMALL, **kw}))
    monitor = Monitor(tmp / "tb")
    timings: dict = {}
    try:
        results = run_trajopt(cfg, tmp, monitor, False, timings)
    finally:
        monitor.close()
    return results, timings


@pytest.fixture(scope="module")
def idg_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("idg")
    results, timings = _stage(out)
    return out, results, timings


def test_experiment_configs_load():
    ilqg = load_experiment(ROOT / "experiments/youbot_ilqg").trajopt
    game = load_experiment(ROOT / "experiments/youbot_idg").trajopt
    assert ilqg.solver == "ilqg" and game.solver == "idg"
    assert ilqg.goals == game.goals == (0, 1) and game.gammas == PAPER_GAMMAS
    assert ilqg.T == game.T == 0  # the task's own 150 steps


@pytest.mark.parametrize("field, value", [
    ("solver", "lqr"), ("schedule", "fast"), ("idg_warm_start", "x"), ("feedback_gains", "x"),
    ("goals", ()), ("goals", (0, 0)), ("gammas", (1.0, -1.0)), ("gammas", ()),
    ("control_weights", (1.0, 1.0)), ("max_iter", 0), ("random_seeds", -1), ("video_size", (8, 8)),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ConfigError) as err:
        TrajOptStageConfig(**{field: value})
    assert err.value.field == field


def test_idg_stage_outputs(idg_run):
    out, results, timings = idg_run
    goals, G = (0, 1), len(GAMMAS)
    json.dumps(results)  # json-ready
    for g in goals:
        assert (out / f"trajectories_goal{g}.png").stat().st_size > 1000
        assert (out / f"video_goal{g}_ilqg.gif").is_file() or (out / f"video_goal{g}_ilqg.mp4").is_file()
    # video_gamma 0.5 picks the nearest sweep gamma, 0.65.
    assert {v["run"] for v in results["videos"]} == {"goal0_ilqg", "goal0_idg_gamma0.65", "goal1_ilqg",
                                                      "goal1_idg_gamma0.65"}
    for v in results["videos"]:
        assert v["frames"] == 4  # steps 0, 10, 20, 30
        assert v["file"] in (f"video_{v['run']}.gif", f"video_{v['run']}.mp4") and (out / v["file"]).is_file()
    if not results["videos"][0]["file"].endswith(".mp4"):
        import imageio.v3 as iio

        frames = iio.imread(out / "video_goal1_idg_gamma0.65.gif", index=None)
        assert frames.shape[0] == 4 and frames.shape[1:3] == (48, 64)
        assert frames[0].std() > 0 and np.any(frames[0] != frames[-1])  # the base moves
    rows = list(csv.DictReader((out / "trajopt.csv").open()))
    assert tuple(rows[0]) == CSV_COLUMNS
    # goals x controllers (iLQG + one per gamma) x disturbances (none + adversary and random per gamma)
    assert len(rows) == len(results["evaluations"]) == len(goals) * (1 + G) * (1 + 2 * G)
    runs = results["runs"]
    assert [(r["goal"], r["gamma"]) for r in runs] == [(g, x) for g in goals for x in (None, *GAMMAS)]
    for r in runs:
        assert r["iterations"] >= 1 and len(r["objective_history"]) == r["iterations"] + 1
        assert isinstance(r["converged"], bool) and r["success"] == (r["final_distance"] < 0.1)
        assert (r["saddle_point"] is None) == (r["solver"] == "ilqg")
        if r["solver"] == "ilqg" or r["saddle_point"]:  # evaluated with unregularised final gains
            assert r["gain_regularisation"] == 0.0 and r["max_gain_norm"] > 0
    assert len(results["comparison"]) == len(goals) * G
    # The stage reaches both goals with iLQG and with the game at gamma = 3 even at this size.
    assert all(r["success"] for r in runs if r["gamma"] in (None, 3.0))
    # Wall times only in the timings.
    assert set(timings["trajopt"]["solve"]) == {r["label"] for r in runs}

    def keys(node):
        if isinstance(node, dict):
            for k, v in node.items():
                yield k
                yield from keys(v)
        elif isinstance(node, list):
            for v in node:
                yield from keys(v)

    assert not [k for k in keys(results) if "time" in k or "wall" in k]


def test_bad_override_fails_with_the_field(tmp_path):
    with pytest.raises(ConfigError) as err:
        run.resolve_config(str(ROOT / "experiments/youbot_idg"), None, ["trajopt.gammas=(1.0, 0.0)"])
    assert err.value.field == "trajopt.gammas"


def test_idg_stage_tensorboard_tags(idg_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, _, _ = idg_run
    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    for tag in ("trajopt_goal0_ilqg/cost", "trajopt_goal1_idg_gamma0.65/regularisation",
                "trajopt/attack_cost_idg_goal_1", "trajopt/log10_gamma"):
        assert tag in tags, tag
    assert all(tag_is_documented(t) for t in tags)
    assert "trajopt/trajectories_goal_0" in acc.Tags()["images"]


def test_nominal_rows_match_the_solver_records(idg_run):
    _, results, _ = idg_run
    for r in results["runs"]:
        row = next(e for e in results["evaluations"] if e["goal"] == r["goal"] and e["controller"] == r["solver"]
                   and e["controller_gamma"] == r["gamma"] and e["disturbance"] == "none")
        if r["solver"] == "ilqg":  # no disturbance: exactly the solver's trajectory
            assert row["final_distance"] == r["final_distance"]
        own = next(e for e in results["evaluations"] if e["goal"] == r["goal"] and e["controller"] == r["solver"]
                   and e["controller_gamma"] == r["gamma"] and e["disturbance"] == "adversary"
                   and e["attack_gamma"] == r["gamma"]) if r["solver"] == "idg" else None
        if own is not None:  # the iDG controller against its own adversary: the saddle trajectory
            assert own["final_distance"] == r["final_distance"]
            assert own["disturbance_energy"] == pytest.approx(r["disturbance_energy"], rel=1e-12)


def test_closed_loop_reproduces_the_solver_trajectories():
    cfg = TrajOptStageConfig(**SMALL)
    env = goal_env(cfg, 1)
    plain = _solve({"cfg": cfg, "goal": 1, "gamma": None, "gamma_index": None, "us0": None, "seed": 0})
    game = _solve({"cfg": cfg, "goal": 1, "gamma": 3.0, "gamma_index": 0, "us0": None, "seed": 0})
    p, g = plain["arrays"], game["arrays"]
    r = closed_loop(env.step_state, env.x0, p["xs"], p["us"], p["K"], u_limit=2.0)
    np.testing.assert_array_equal(r.xs, p["xs"])
    assert r.vs is None and r.diverged_at is None
    np.testing.assert_array_equal(r.us, np.clip(p["us"], -2.0, 2.0))
    a = closed_loop(env.step_state, env.x0, g["xs"], g["us"], g["K"], u_limit=2.0,
                    adversary=(g["xs"], g["vs"], g["Kv"]))
    np.testing.assert_array_equal(a.xs, g["xs"])
    np.testing.assert_array_equal(a.vs, g["vs"])
    # An explicit zero schedule is the nominal system.
    z = closed_loop(env.step_state, env.x0, p["xs"], p["us"], p["K"], u_limit=2.0,
                    v_open=np.zeros((env.T, env.dV)))
    np.testing.assert_array_equal(z.xs, p["xs"])
    # The feedback acts: from a perturbed start, K pulls the state back towards the nominal.
    x0 = env.x0.copy()
    x0[:2] += 0.05
    fb = closed_loop(env.step_state, x0, p["xs"], p["us"], p["K"], u_limit=2.0)
    ol = closed_loop(env.step_state, x0, p["xs"], p["us"], np.zeros_like(p["K"]), u_limit=2.0)
    err = lambda z: np.linalg.norm(z.xs[-1, :2] - p["xs"][-1, :2])  # noqa: E731
    assert err(fb) < 0.5 * err(ol)
    # A huge disturbance ends the rollout as diverged (MuJoCo would reset the state silently).
    v = np.zeros((env.T, env.dV))
    v[5] = 1e9
    d = closed_loop(env.step_state, env.x0, p["xs"], p["us"], p["K"], u_limit=2.0, v_open=v)
    assert d.diverged_at == 5 and np.all(d.xs[6:] == d.xs[5]) and not np.any(d.vs[5:])
    # The solver's task cost is the evaluation's cost when no torque is clipped.
    cost = stage_cost(cfg, env.goal)
    if np.abs(p["us"]).max() <= 2.0:
        assert float(cost.total(r.xs, r.us)) == pytest.approx(plain["record"]["task_cost"], rel=1e-12)


def test_matched_energy_random_disturbance(idg_run):
    _, results, _ = idg_run
    for c in results["comparison"]:
        for controller in ("ilqg", "idg"):
            row = next(e for e in results["evaluations"] if e["goal"] == c["goal"] and e["controller"] == controller
                       and e["disturbance"] == "random" and e["attack_gamma"] == c["gamma"]
                       and (controller == "ilqg" or e["controller_gamma"] == c["gamma"]))
            assert row["samples"] == 2
            assert row["disturbance_energy"] == pytest.approx(c["adversary_energy"], rel=1e-12)
    rng = lambda s: np.random.default_rng(s)  # noqa: E731
    v = matched_random_disturbance(rng(4), 30, 4, 2.5, 2.0)
    assert np.sum(v * v) == pytest.approx(2.5, rel=1e-12)
    np.testing.assert_array_equal(v, matched_random_disturbance(rng(4), 30, 4, 2.5, 2.0))
    assert not np.allclose(v, matched_random_disturbance(rng(5), 30, 4, 2.5, 2.0))
    lag1 = np.mean([np.corrcoef(v[:-1, i], v[1:, i])[0, 1] for i in range(4)])
    assert lag1 > 0.7  # smoothed, not white
    assert not np.any(matched_random_disturbance(rng(4), 30, 4, 0.0, 2.0))


def test_ilqg_stage_and_worker_processes_match_serial(tmp_path):
    """youbot_ilqg's stage: iLQG alone, nominal evaluation; 2 spawned workers give the same results."""
    a, _ = _stage(tmp_path / "a", solver="ilqg", T=20, render=False)
    b, _ = _stage(tmp_path / "b", workers=2, solver="ilqg", T=20, render=False)
    assert a == b
    assert [e["disturbance"] for e in a["evaluations"]] == ["none", "none"]
    assert a["comparison"] == [] and a["videos"] == [] and a["gammas"] == []
    assert (tmp_path / "a" / "trajectories_goal1.png").is_file()
    assert (tmp_path / "a" / "trajopt.csv").read_text() == (tmp_path / "b" / "trajopt.csv").read_text()


def test_run_command_with_the_youbot_idg_config(tmp_path):
    out = tmp_path / "r"
    args = ["--quiet", str(ROOT / "experiments/youbot_idg"), "--logdir", str(out), "--workers", "1",
            "--set", "trajopt.T=20", "--set", "trajopt.gammas=(3.0,)", "--set", "trajopt.goals=(0,)",
            "--set", "trajopt.max_iter=4", "--set", "trajopt.render=False", "--set", "trajopt.random_seeds=1"]
    assert run.main(args) == 0
    results = json.loads((out / "results.json").read_text())
    timings = json.loads((out / "timings.json").read_text())
    assert results["trajopt"]["solver"] == "idg" and len(results["trajopt"]["comparison"]) == 1
    assert "trajopt" in results["summary"] and "trajopt" in timings
    assert (out / "trajopt.csv").is_file() and (out / "trajectories_goal0.png").is_file()


def test_config_settings_reach_the_solver_and_the_cost():
    """The stage config is frozen, its solver settings are the solvers', and its cost settings
    give the cost of the module docstring (computed here term by term at one state)."""
    cfg = TrajOptStageConfig(schedule="paper", max_iter=7, tol_rel=1e-3, tol_grad=1e-4, mu_init=0.5,
                             c_accept=0.3, pose_weights=(2.0, 1.0, 0.5), pose_alpha=1e-3,
                             control_weights=(1.0, 2.0, 1.0, 0.5), control_scale=0.2,
                             disturbance_weights=(1.0, 1.0, 3.0, 1.0), disturbance_scale=0.4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.solver = "ilqg"  # type: ignore[misc]
    solver = solver_config(cfg, keep_history=False)
    assert (solver.schedule, solver.max_iter, solver.tol_rel, solver.tol_grad, solver.mu_init,
            solver.c_accept, solver.keep_history) == ("paper", 7, 1e-3, 1e-4, 0.5, 0.3, False)
    goal = np.array([1.5, -1.5, 0.3])
    x = np.array([[0.2, 0.1, -0.4, 0.5, 0.0, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])  # [T+1, dX]
    u, v = np.array([[0.3, -0.7, 1.1, 0.2]]), np.array([[-0.5, 0.4, 0.9, 0.1]])
    dq = x[0, :3] - goal
    pose = np.sqrt(1e-3 + np.sum(np.array([2.0, 1.0, 0.5]) * dq * dq))
    control = 0.2 * np.sum(np.cosh(np.array([1.0, 2.0, 1.0, 0.5]) * u[0]) - 1.0)
    disturbance = 0.4 * np.sum(np.cosh(np.array([1.0, 1.0, 3.0, 1.0]) * v[0]) - 1.0)
    assert stage_cost(cfg, goal).total(x, u) == pytest.approx(pose + control, rel=1e-12)
    assert stage_cost(cfg, goal, 2.5).total(x, u, v) == pytest.approx(pose + control - 2.5 * disturbance,
                                                                        rel=1e-12)
    rank_one = dataclasses.replace(cfg, cosh_elementwise=False)
    assert stage_cost(rank_one, goal).total(x, u) == pytest.approx(
        pose + 0.2 * (np.cosh(np.array([1.0, 2.0, 1.0, 0.5]) @ u[0]) - 1.0), rel=1e-12)
