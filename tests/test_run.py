"""The run command on the real experiment configs, CI-sized: outputs, errors, determinism, resume."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gps_idg import checkpoint, run
from gps_idg.algorithms.gps import GPS
from gps_idg.monitor import tag_is_documented
from ci_settings import CI_GPS, sets

ROOT = Path(__file__).resolve().parents[1]

# A CI-sized peg MDGPS run of the real experiment config: few iterations, short horizon.
SMALL = sets(CI_GPS)


def _run(args: list[str]) -> int:
    return run.main(["--quiet", *args])


def test_bad_override_fails_fast_with_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "gps_idg.run", str(ROOT / "experiments/peg_mdgps"), "--logdir", str(tmp_path / "r"),
         "--set", "gps.kl_step=-1"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )
    assert proc.returncode == 2
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert lines == ["error: gps.kl_step: must be > 0, got -1.0"], proc.stderr
    assert not (tmp_path / "r").exists(), "no run directory for an invalid config"
    for bad, field in [("gps.nope=1", "gps.nope"), ("task.T=abc", "task.T")]:
        proc = subprocess.run([sys.executable, "-m", "gps_idg.run", str(ROOT / "experiments/peg_mdgps"),
                               "--set", bad], capture_output=True, text=True, cwd=tmp_path, timeout=120)
        assert proc.returncode == 2 and proc.stderr.startswith(f"error: {field}:"), proc.stderr


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "a"
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--seed", "3", *SMALL]) == 0
    return out


def test_run_directory_contents(small_run):
    results = json.loads((small_run / "results.json").read_text())
    config = json.loads((small_run / "config.json").read_text())
    assert config["seed"] == 3 and config["task"]["T"] == 20 and config["gps"]["iterations"] == 2
    gps = results["gps"]
    assert len(gps["iterations"]) == 2
    first = gps["iterations"][0]
    for key in ("cost_per_condition", "kl", "eta", "step_mult", "train_success", "train_final_distance",
                "heldout_success", "heldout_final_distance", "train_cost"):
        assert key in first, key
    assert len(first["train_success"]) == 4 and len(first["heldout_success"]) == 1
    final = gps["final"]
    for key in ("train_success", "train_success_rate", "heldout_success_rate", "train_final_distance",
                "first_full_success_iteration"):
        assert key in final
    assert np.all(np.isfinite(first["cost_per_condition"]))
    state = checkpoint.load(small_run / "checkpoint.pt")
    assert state["gps"]["iteration_index"] == 2
    assert "time" not in json.dumps(results), "wall times stay out of results.json"
    assert json.loads((small_run / "timings.json").read_text())["gps"]


def test_tensorboard_tags_are_documented(small_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = list((small_run / "tb").glob("events.out.tfevents.*"))
    assert files
    acc = EventAccumulator(str(small_run / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    for tag in ("cost/mean", "cost/condition_0", "policy/cost_mean", "eval/train_success_rate",
                "eval/heldout_success_rate", "cstep/kl_condition_0", "cstep/eta_condition_0",
                "cstep/step_mult_condition_0", "dynamics/clusters", "losses/policy", "time/sampling",
                "time/cstep", "time/sstep", "time/dynamics"):
        assert tag in tags, tag
    assert all(tag_is_documented(t) for t in tags)
    assert len(acc.Scalars("cost/mean")) == 2
    assert "config" in str(acc.Tags()["tensors"])


def test_same_seed_same_results(small_run, tmp_path):
    out = tmp_path / "b"
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--seed", "3", *SMALL]) == 0
    assert (out / "results.json").read_text() == (small_run / "results.json").read_text()


def test_resume_after_kill_gives_the_same_results(small_run, tmp_path, monkeypatch):
    out = tmp_path / "c"
    real = GPS.iteration

    def dying(self):
        if self.iteration_index == 1:
            raise KeyboardInterrupt("killed")
        return real(self)

    monkeypatch.setattr(GPS, "iteration", dying)
    with pytest.raises(KeyboardInterrupt):
        _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--seed", "3", *SMALL])
    assert checkpoint.load(out / "checkpoint.pt")["gps"]["iteration_index"] == 1
    monkeypatch.setattr(GPS, "iteration", real)
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--resume"]) == 0
    assert (out / "results.json").read_text() == (small_run / "results.json").read_text()


def test_resume_refuses_a_changed_config(small_run, tmp_path, capsys):
    """--set or --seed that would change a resumed run's saved config stop it with one line;
    the same values as saved, or only --workers, are fine."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(small_run, copy)
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(copy), "--resume",
                 "--set", "gps.kl_step=2.0"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "gps.kl_step" in err
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(copy), "--resume",
                 "--seed", "4"]) == 2
    assert "seed" in capsys.readouterr().err
    saved = json.loads((copy / "config.json").read_text())
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(copy), "--resume",
                 "--workers", "1", "--seed", str(saved["seed"]), *SMALL]) == 0


def test_existing_run_directory_is_not_overwritten(small_run, capsys):
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(small_run)]) == 2
    assert "--logdir" in capsys.readouterr().err
