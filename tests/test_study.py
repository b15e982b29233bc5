"""The study command on the real experiment configs, CI-sized: outputs and aggregates, a failing
run, kill -9 and --resume, the Ray backend (a real local instance), --report, invalid input."""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gps_idg import study
from gps_idg.study_report import CSV_COLUMNS
from gps_idg.study_runs import read_status
from gps_idg.monitor import tag_is_documented

from procs import children, alive
from ci_settings import CI_GPS, CI_SWEEP, sets

ROOT = Path(__file__).resolve().parents[1]
ROBUST = str(ROOT / "experiments/peg_robust")
ROBUST_IDG = str(ROOT / "experiments/peg_robust_idg")

# CI-sized robustness runs of the real configs (as tests/test_run.py and test_robustness.py).
SMALL = sets(CI_GPS, CI_SWEEP)

# Two copies of peg_robust whose runs fail at run time, after their GPS stage, where no config
# validation can catch it: the sweep's fault hook (robustness.FAULT_ENV, set for the whole study,
# each entry limited to one experiment by its name) makes every gamma of peg_bad_sweep raise (a
# run that fails) and kills the process running peg_dying_worker's first gamma (a worker that dies).
BAD_CONFIG = """
from gps_idg.config import apply_overrides, load_experiment

CONFIG = apply_overrides(load_experiment({robust!r}), ["name={name}"])
"""
BAD = ("peg_bad_sweep", "peg_dying_worker")
FAULTS = "raise@0.01/peg_bad_sweep,raise@100/peg_bad_sweep,exit@0.01/peg_dying_worker"


def _rows(path: Path, experiment: str | None = None) -> list[dict]:
    """study.csv rows without the wall time (the one column that is not reproducible)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        assert set(r) == set(CSV_COLUMNS)
        r.pop("wall_time_s")
    return [r for r in rows if experiment is None or r["experiment"] == experiment]


def _shared_dir(tmp_path_factory) -> Path:
    """A directory shared by the pytest-xdist workers of this session (the per-worker base's parent)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> dict:
    """One uninterrupted 2-seed study of peg_robust, peg_robust_idg and a failing experiment,
    local backend, 2 jobs; built once per session (under a lock, whichever xdist worker asks first)."""
    root = _shared_dir(tmp_path_factory) / "study_reference"
    root.mkdir(exist_ok=True)
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / "result.json").is_file():
            bad = []
            for name in BAD:
                (root / name).mkdir(exist_ok=True)
                (root / name / "config.py").write_text(BAD_CONFIG.format(robust=ROBUST, name=name))
                bad.append(str(root / name))
            out = root / "out"
            buf = io.StringIO()
            tic = time.perf_counter()
            from gps_idg.stages.robustness_gamma import FAULT_ENV

            os.environ[FAULT_ENV] = FAULTS  # inherited by the study's workers
            try:
                with contextlib.redirect_stdout(buf):
                    rc = study.main([ROBUST, ROBUST_IDG, *bad, "--seeds", "0-1", "--jobs", "2", "--out", str(out),
                                     "--quiet", *SMALL])
            finally:
                del os.environ[FAULT_ENV]
            (root / "result.json").write_text(json.dumps({"rc": rc, "stdout": buf.getvalue(), "out": str(out),
                                                          "wall_s": time.perf_counter() - tic}))
        fcntl.flock(lock, fcntl.LOCK_UN)
    result = json.loads((root / "result.json").read_text())
    result["out"] = Path(result["out"])
    return result


def test_parse_seeds():
    assert study.parse_seeds("0-3") == [0, 1, 2, 3]
    assert study.parse_seeds("5") == [5]
    assert study.parse_seeds("0,2,4-5,2") == [0, 2, 4, 5]
    for bad in ("3-1", "a", "1-", "", "1,,2", "-1"):
        with pytest.raises(study.ConfigError):
            study.parse_seeds(bad)


def test_study_writes_rows_aggregates_and_figures(reference):
    out = reference["out"]
    assert reference["rc"] == 1, "a failed run makes the exit code 1"
    rows = _rows(out / "study.csv")
    assert [(r["experiment"], r["seed"], r["status"]) for r in rows] == [
        ("peg_robust", "0", "done"), ("peg_robust", "1", "done"),
        ("peg_robust_idg", "0", "done"), ("peg_robust_idg", "1", "done"),
        ("peg_bad_sweep", "0", "failed"), ("peg_bad_sweep", "1", "failed"),
        ("peg_dying_worker", "0", "failed"), ("peg_dying_worker", "1", "failed")]
    for r in rows:
        run_dir = out / r["experiment"] / f"seed{r['seed']}"
        config = json.loads((run_dir / "config.json").read_text())
        assert config["seed"] == int(r["seed"]) and config["task"]["T"] == 20 and config["workers"] == 1
        status = json.loads((run_dir / "status.json").read_text())
        assert status["status"] == r["status"]
        if r["status"] == "failed":
            assert "\n" not in r["error"] and r["error"] == status["error"]
            if r["experiment"] == "peg_bad_sweep":  # the run raised: its worker recorded it
                assert "no gamma of the sweep could be judged (failed: 0.01, 100" in r["error"], r["error"]
                assert "fault injected" in (run_dir / "log.txt").read_text()
                assert status["wall_time_s"] > 0
            else:  # the worker died mid-run: the study recorded it and went on
                assert r["error"] == "the worker process exited with code 3 without a result"
            continue
        assert status["wall_time_s"] > 0
        # An ordinary run directory, and the row is read from its results.json.
        assert (run_dir / "checkpoint.pt").is_file() and list((run_dir / "tb").glob("events.out.tfevents.*"))
        results = json.loads((run_dir / "results.json").read_text())
        final, rob = results["gps"]["final"], results["robustness"]
        assert float(r["train_success_rate"]) == final["train_success_rate"]
        assert float(r["heldout_success_rate"]) == final["heldout_success_rate"]
        assert float(r["final_cost_mean"]) == final["cost_mean"]
        assert float(r["nominal_cost"]) == rob["nominal_cost"]
        assert r["gamma_star_censored"] in ("none", "left", "right")
        star = rob["gamma_star"] if rob["gamma_star"] is not None else max(rob["gammas"])
        assert float(r["gamma_star"]) == star
        for key in ("train_success_rate_noisy", "heldout_success_rate_noisy"):
            assert r[key] == ("" if final.get(key) is None else str(final[key]))
        first = final["first_full_success_iteration"]
        assert r["first_full_success_iteration"] == ("" if first is None else str(first))
        assert r["error"] == ""
        assert r["gammas_not_judged"] == str(len(rob["gammas_not_judged"])) == "0"

    stats = json.loads((out / "study.json").read_text())
    assert stats["experiment_names"] == ["peg_robust", "peg_robust_idg", *BAD]
    assert set(stats["experiments"]) == set(stats["experiment_names"])
    for name in BAD:
        bad = stats["experiments"][name]
        assert (bad["n_done"], bad["n_failed"], bad["metrics"]) == (0, 2, {})
    assert len(stats["failed"]) == 4
    for name in ("peg_robust", "peg_robust_idg"):
        e = stats["experiments"][name]
        assert (e["n_runs"], e["n_done"], e["seeds"]) == (2, 2, [0, 1])
        m = e["metrics"]["train_success_rate"]
        values = [float(r["train_success_rate"]) for r in rows if r["experiment"] == name]
        assert m["n"] == 2 and m["median"] == pytest.approx(sum(values) / 2)
        assert m["q25"] <= m["median"] <= m["q75"] and m["ci_low"] <= m["median"] <= m["ci_high"]
        g = e["metrics"]["gamma_star"]
        assert g["scale"] == "log10" and g["n"] == 2
        censored = [r["gamma_star_censored"] for r in rows if r["experiment"] == name]
        assert g["n_censored"] == {"left": censored.count("left"), "right": censored.count("right")}
        assert g["median_censored"] in ("none", "left", "right", "unknown")
    (comp,) = stats["comparisons"]  # the failing experiment has no finished seed to pair
    assert (comp["a"], comp["b"], comp["seeds"]) == ("peg_robust", "peg_robust_idg", [0, 1])
    train = comp["metrics"]["train_success_rate"]
    a = [float(r["train_success_rate"]) for r in rows if r["experiment"] == "peg_robust"]
    b = [float(r["train_success_rate"]) for r in rows if r["experiment"] == "peg_robust_idg"]
    assert train["differences"] == pytest.approx([y - x for x, y in zip(a, b)])
    assert train["wilcoxon_p"] is not None and 0 <= train["wilcoxon_p"] <= 1
    gstar = comp["metrics"]["gamma_star"]
    assert gstar["n_pairs"] == 2 and len(gstar["differences_censored"]) == 2 and "n_tied_censored" in gstar

    png = (out / "study.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tb"))
    acc.Reload()
    assert acc.Tags()["images"] == ["study/summary"]
    (event,) = acc.Images("study/summary")
    assert event.encoded_image_string == png  # the figure is drawn once, for the file and TensorBoard
    assert (event.width, event.height) == (int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big"))
    text = reference["stdout"]
    assert "peg_robust | 2/0/2 |" in text and "peg_bad_sweep | 0/2/2 |" in text and "peg_dying_worker | 0/2/2 |" in text
    assert "peg_robust_idg - peg_robust: gamma_star median difference" in text
    assert text.count("failed: peg_bad_sweep/seed") == 2 and text.count("failed: peg_dying_worker/seed") == 2


def test_runs_log_their_hyperparameters(reference):
    """Every run writes its hparams (experiment, seed, the --set fields) and final metrics into its
    own event file; every scalar tag is documented."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    run_dir = reference["out"] / "peg_robust_idg" / "seed1"
    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    info = plugin_data_pb2.HParamsPluginData.FromString(
        acc.SummaryMetadata("_hparams_/session_start_info").plugin_data.content).session_start_info
    hp = info.hparams
    assert hp["experiment"].string_value == "peg_robust_idg" and hp["seed"].number_value == 1
    assert hp["task.T"].number_value == 20 and hp["gps.iterations"].number_value == 2
    assert hp["robustness.gammas"].string_value == "(0.01, 100.0)"
    assert json.loads((run_dir / "overrides.json").read_text())["keys"] == sorted(
        SMALL[i].split("=")[0] for i in range(1, len(SMALL), 2))
    scalars = acc.Tags()["scalars"]
    for tag in ("hparams/train_success_rate", "hparams/log10_gamma_star", "hparams/gamma_star_censored",
                "hparams/nominal_cost"):
        assert tag in scalars, tag
    assert all(tag_is_documented(t) for t in scalars)
    results = json.loads((run_dir / "results.json").read_text())
    (event,) = acc.Scalars("hparams/train_success_rate")
    assert event.value == pytest.approx(results["gps"]["final"]["train_success_rate"])


def test_kill_9_then_resume_gives_the_same_study(reference, tmp_path):
    """SIGKILL the study once its first run has finished and the second has a checkpoint; its
    workers die with it; --resume keeps the first run, resumes the second from its checkpoint,
    and the study equals the uninterrupted one."""
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "gps_idg.study", ROBUST, "--seeds", "0-1", "--jobs", "1", "--out", str(out),
           "--quiet", *SMALL]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first, second = out / "peg_robust" / "seed0", out / "peg_robust" / "seed1"
    deadline = time.monotonic() + 300
    try:
        while not (read_status(first).get("status") == "done" and (second / "checkpoint.pt").is_file()):
            assert proc.poll() is None, "the study ended before it could be killed"
            assert time.monotonic() < deadline, "timed out waiting for the first run"
            time.sleep(0.02)
        workers = children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert workers
    deadline = time.monotonic() + 30
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in workers), "the study's workers outlive it"
    assert read_status(second)["status"] == "running", "the second run was interrupted"
    assert not (out / "study.csv").exists()
    done_before = (first / "results.json").stat().st_mtime_ns

    resumed = subprocess.run([*cmd, "--resume"], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "(2 runs, 1 to run" in resumed.stdout
    assert (first / "results.json").stat().st_mtime_ns == done_before, "a finished run is kept"
    ref = reference["out"]
    assert _rows(out / "study.csv") == _rows(ref / "study.csv", "peg_robust")
    assert (second / "results.json").read_text() == (ref / "peg_robust" / "seed1" / "results.json").read_text()
    ours = json.loads((out / "study.json").read_text())["experiments"]["peg_robust"]
    assert ours == json.loads((ref / "study.json").read_text())["experiments"]["peg_robust"]


def test_ray_backend_gives_the_same_study(reference, tmp_path):
    """The same runs as Ray tasks on a real local instance (ray.init(num_cpus=2))."""
    out = tmp_path / "ray_study"
    proc = subprocess.run([sys.executable, "-m", "gps_idg.study", ROBUST, "--seeds", "0-1", "--jobs", "2",
                           "--out", str(out), "--quiet", *SMALL, "--ray"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "on Ray at local" in proc.stdout
    assert _rows(out / "study.csv") == _rows(reference["out"] / "study.csv", "peg_robust")
    for seed in (0, 1):
        run_dir = out / "peg_robust" / f"seed{seed}"
        assert (run_dir / "results.json").read_text() == \
            (reference["out"] / "peg_robust" / f"seed{seed}" / "results.json").read_text()


def test_report_reaggregates_without_running(reference, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(reference["out"], copy)
    for name in ("study.csv", "study.json", "study.png"):
        (copy / name).unlink()
    runs = {p: p.stat().st_mtime_ns for p in copy.glob("*/seed*/**/*") if p.is_file()}
    assert study.main(["--report", "--out", str(copy)]) == 1, "the study holds failed runs"
    assert "peg_robust | 2/0/2 |" in capsys.readouterr().out
    assert (copy / "study.csv").read_text() == (reference["out"] / "study.csv").read_text()
    assert json.loads((copy / "study.json").read_text()) == json.loads((reference["out"] / "study.json").read_text())
    assert (copy / "study.png").is_file() and len(list((copy / "tb").glob("events.out.tfevents.*"))) == 1
    assert (copy / "study.png").read_bytes() == (reference["out"] / "study.png").read_bytes(), \
        "the figure the study drew in a worker beside the tables (--jobs 2) is the one --report draws"
    assert {p: p.stat().st_mtime_ns for p in copy.glob("*/seed*/**/*") if p.is_file()} == runs, \
        "--report runs nothing"


def _exit_code(args: list[str]) -> int:
    try:
        return study.main(args)
    except SystemExit as exit_:  # argparse's own errors
        return int(exit_.code)


def test_invalid_input_exits_2_with_one_line_before_writing(tmp_path, capsys):
    proc = subprocess.run([sys.executable, "-m", "gps_idg.study", ROBUST, "--seeds", "3-1", "--out",
                           str(tmp_path / "s")], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --seeds: the range '3-1' runs backwards (A-B needs A <= B)"]
    assert not (tmp_path / "s").exists()
    twin = tmp_path / "twin"
    twin.mkdir()
    (twin / "config.py").write_text(f"from gps_idg.config import load_experiment\nCONFIG = load_experiment({ROBUST!r})\n")
    out = ["--out", str(tmp_path / "s")]
    cases = [
        ([str(tmp_path), "--seeds", "0", *out], "error: experiment: no config.py in"),
        ([ROBUST, "--seeds", "0", "--set", "gps.kl_step=-1", *out], "error: peg_robust: gps.kl_step: must be > 0"),
        ([ROBUST, "--seeds", "0", "--set", "gps.nope=1", *out], "error: peg_robust: gps.nope: unknown field"),
        ([ROBUST, *out], "error: --seeds: required"),
        ([ROBUST, str(twin), "--seeds", "0", *out], "error: experiment: two experiments are named 'peg_robust'"),
        ([ROBUST, "--seeds", "0", "--jobs", "0", *out], "error: --jobs: must be >= 1"),
        ([ROBUST, "--seeds", "0", *out, "--ray", "not an address"], "error: --ray:"),
        ([ROBUST, "--seeds", "0", "--jobs", "x", *out], "error: argument --jobs: invalid int value"),
        (["--report"], "error: --out:"),
        (["--report", *out], "error: --report:"),
    ]
    for args, start in cases:
        assert _exit_code(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(start), (args, err)
        assert not (tmp_path / "s").exists(), args


def test_an_existing_study_is_not_overwritten(reference, capsys):
    """Nor resumed with other --set values."""
    before = (reference["out"] / "study_spec.json").read_text()
    assert study.main([ROBUST, "--seeds", "0-1", "--out", str(reference["out"]), *SMALL]) == 2
    assert "already holds a study; use --resume" in capsys.readouterr().err
    assert study.main([ROBUST, "--seeds", "0-1", "--out", str(reference["out"]), "--resume",
                       "--set", "task.T=30"]) == 2
    assert "--set" in capsys.readouterr().err
    assert (reference["out"] / "study_spec.json").read_text() == before


def test_runs_use_the_studys_thread_count(reference, tmp_path, capsys):
    """Every run has one torch and one BLAS thread by default; `--threads 2` gives each run two,
    is kept in the spec, and a resumed study refuses another count."""
    for run_dir in (reference["out"] / "peg_robust").glob("seed*"):
        assert read_status(run_dir)["threads"] == {"torch": 1, "blas": 1}
    out = tmp_path / "two"
    args = [str(ROOT / "experiments/peg_mdgps"), "--seeds", "0", "--jobs", "1", "--out", str(out), "--quiet",
            *sets(CI_GPS, {"gps.iterations": 1})]
    assert study.main([*args, "--threads", "2"]) == 0
    assert read_status(out / "peg_mdgps" / "seed0")["threads"] == {"torch": 2, "blas": 2}
    assert json.loads((out / "study_spec.json").read_text())["threads"] == 2
    capsys.readouterr()
    assert study.main([*args, "--resume", "--threads", "1"]) == 2
    assert "runs with --threads 2" in capsys.readouterr().err
    assert study.main([*args, "--resume"]) == 0  # keeps 2
    capsys.readouterr()
    assert study.main([str(ROOT / "experiments/peg_mdgps"), "--seeds", "0", "--out", str(tmp_path / "zero"),
                       "--threads", "0"]) == 2
    assert capsys.readouterr().err.strip() == "error: --threads: must be >= 1, got 0"
    assert not (tmp_path / "zero").exists()


def test_monitor_hparams_refuses_undocumented_metrics(tmp_path):
    from gps_idg.monitor import Monitor

    monitor = Monitor(tmp_path)
    monitor.hparams({"experiment": "x", "seed": 1, "gammas": (0.1, 1.0), "none": None},
                    {"hparams/train_success_rate": 0.5, "hparams/log10_gamma_star": None})
    with pytest.raises(KeyError):
        monitor.hparams({"experiment": "x"}, {"made/up": 1.0})
    monitor.close()
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_study_summarises_the_learning_curves(reference):
    """study.json's ``curves``: per iteration, the median and quartiles over seeds of each run's
    success rates and cost, recomputed here from the runs' results.json; each run's curve mean
    (the height of its learning curve) is a column and a paired metric."""
    import numpy as np

    out = reference["out"]
    stats = json.loads((out / "study.json").read_text())
    rows = {(r["experiment"], r["seed"]): r for r in _rows(out / "study.csv")}
    for name in ("peg_robust", "peg_robust_idg"):
        curves = stats["experiments"][name]["curves"]
        per_run = []
        for seed in (0, 1):
            its = json.loads((out / name / f"seed{seed}" / "results.json").read_text())["gps"]["iterations"]
            rates = [float(np.mean(h["train_success"])) for h in its]
            per_run.append(rates)
            mean = float(rows[(name, str(seed))]["train_success_curve_mean"])
            assert mean == pytest.approx(np.mean(rates))
            costs = [h["cost_mean"] for h in its]
        assert curves["iteration"] == list(range(len(per_run[0]))) and curves["n_runs"] == 2
        m = np.array(per_run)
        assert curves["train_success"]["median"] == pytest.approx(list(np.median(m, axis=0)))
        assert curves["train_success"]["q25"] == pytest.approx(list(np.percentile(m, 25, axis=0)))
        assert len(curves["cost_mean"]["median"]) == len(costs)
        assert stats["experiments"][name]["metrics"]["train_success_curve_mean"]["n"] == 2
    (comp,) = stats["comparisons"]
    assert comp["metrics"]["train_success_curve_mean"]["n_pairs"] == 2
    assert "peg_robust_idg - peg_robust: train_success_curve_mean median difference" in reference["stdout"]
