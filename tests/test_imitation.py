"""`python -m gps_idg.imitation`: the network against its teachers, on a CI-sized MDGPS run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gps_idg import imitation, run
from gps_idg.config import load_experiment, to_dict
from gps_idg.envs.peg_insertion import EE_POINTS, HOLE_CENTRE, TABLE_TOP_Z, final_motion, table_contact
from ci_settings import CI_GPS, sets

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mdgps_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "mdgps"
    assert run.main(["--quiet", str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--seed", "1",
                     *sets(CI_GPS)]) == 0
    return out


def test_records_agree_with_the_runs_own_evaluation(mdgps_run, tmp_path):
    """Teacher and network outcomes are those the GPS stage recorded for its last iteration
    (local_* and train_*), so the restored loop is the trained one."""
    out = tmp_path / "imitation.json"
    assert imitation.main([str(mdgps_run), "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    last = json.loads((mdgps_run / "results.json").read_text())["gps"]["iterations"][-1]
    rows = result["conditions"]
    assert [r["condition"] for r in rows] == [0, 1, 2, 3] and result["iteration"] == 2
    np.testing.assert_allclose([r["teacher_final_distance"] for r in rows], last["local_final_distance"], rtol=1e-12)
    np.testing.assert_allclose([r["network_final_distance"] for r in rows], last["train_final_distance"], rtol=1e-12)
    assert [r["teacher_success"] for r in rows] == last["local_success"]
    assert [r["network_success"] for r in rows] == last["train_success"]
    for r in rows:
        assert 0.0 <= r["action_error_median"] <= r["action_error_max"]
        assert r["teacher_contact_step"] >= -1 and r["network_contact_step"] >= -1
        assert r["network_final_speed"] >= 0.0 and r["network_final_offset"] >= 0.0


def test_action_error_is_the_teachers_precision_norm_at_its_own_states(mdgps_run):
    """action_error_max, recomputed from the network's and the teacher's actions at the
    teacher's noiseless state of that step."""
    from gps_idg import sampling

    gps = imitation.load_gps(mdgps_run)
    rows = imitation.compare(gps)
    teachers = gps.local.controllers
    X = sampling.sample_noiseless(gps.envs, teachers).X[:, 0]
    for m, r in enumerate(rows):
        t = r["action_error_max_step"]
        x = X[m, t]
        u = teachers.K[m, t] @ x + teachers.k[m, t]
        net = gps.network_controller(gps.observation)
        xs = np.zeros((gps.M, 1, gps.dX))
        xs[m, 0] = x
        pi = net(t, xs, np.zeros((gps.M, 1, gps.dU)))[m, 0]
        d = pi - u
        # (float32 network: a batch of one rounds differently from the whole path)
        assert d @ teachers.inv_pol_covar[m, t] @ d == pytest.approx(r["action_error_max"], rel=1e-5)


def test_table_contact_tells_a_straight_drop_from_a_landing_on_the_table():
    T = 30
    xs = np.zeros((3, T + 1, 26))
    z = np.linspace(TABLE_TOP_Z + 0.2, TABLE_TOP_Z - 0.09, T + 1)
    xs[..., EE_POINTS.start + 2] = z  # peg bottom height
    xs[0, :, EE_POINTS.start:EE_POINTS.start + 2] = HOLE_CENTRE  # straight down the axis
    xs[1, :, EE_POINTS.start:EE_POINTS.start + 2] = HOLE_CENTRE + [0.04, 0.0]  # 40 mm off: lands
    xs[2, :, EE_POINTS.start + 2] = TABLE_TOP_Z + 0.05  # stays above the table
    step, offset = table_contact(xs)
    first = int(np.argmax(z <= TABLE_TOP_Z + 0.002))
    assert step.tolist() == [first, first, -1]
    assert offset[0] == pytest.approx(0.0, abs=1e-12) and offset[1] == pytest.approx(0.04)
    assert np.isnan(offset[2])


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert imitation.main([str(tmp_path / "missing")]) == 2
    assert "no config.json" in capsys.readouterr().err
    trajopt = tmp_path / "trajopt"
    trajopt.mkdir()
    (trajopt / "config.json").write_text(json.dumps(to_dict(load_experiment(ROOT / "experiments/peg_trajopt"))))
    (trajopt / "results.json").write_text(json.dumps({"seed": 0}))
    (trajopt / "checkpoint.pt").write_bytes(b"")
    assert imitation.main([str(trajopt)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a network policy run" in err and err.count("\n") == 1


def test_final_motion_is_the_mean_speed_of_the_last_steps_and_the_final_offset():
    T = 30
    xs = np.zeros((2, T + 1, 26))
    xs[..., EE_POINTS.start:EE_POINTS.start + 2] = HOLE_CENTRE + [0.03, 0.0]
    xs[0, :, EE_POINTS.start] += 0.001 * np.arange(T + 1)  # 1 mm a step all along
    xs[1, :T - 5, EE_POINTS.start + 1] += np.linspace(0.1, 0.0, T - 5)  # comes to rest 5 steps early
    speed, offset = final_motion(xs, steps=10)
    assert speed[0] == pytest.approx(0.001) and speed[1] == pytest.approx(0.1 / (T - 6) * 4 / 10)
    assert offset[0] == pytest.approx(0.03 + 0.001 * T) and offset[1] == pytest.approx(0.03)
