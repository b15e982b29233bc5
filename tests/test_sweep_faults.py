"""The gamma sweep under faults, on the real peg_robust config (CI-sized): per-gamma resume after
kill -9 of the run (its workers and resource tracker die with it), a failing and a dying worker
(retried once, then marked; the other gammas kept), NaN results (null with a status, never a
bare NaN in results.json), and the worker pool itself.

Faults are injected through the sweep's test hook, the environment variable
`robustness.FAULT_ENV` read where each gamma runs (a worker process inherits it)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gps_idg import checkpoint, run, workers
from gps_idg.stages.robustness_gamma import FAULT_ENV
from gps_idg.stages.robustness_report import plot_robustness
from procs import children, alive, cmdline
from ci_settings import CI_GPS, CI_SWEEP, sets

ROOT = Path(__file__).resolve().parents[1]
ROBUST = str(ROOT / "experiments/peg_robust")
GAMMAS = (1e-2, 1.0, 1e2, 1e4)
TASK = {k: v for k, v in CI_GPS.items() if k.startswith("task.")}


def sweep_args(policy: Path) -> list[str]:
    """A four-gamma sweep of one adversary iteration against the stored CI policy."""
    return sets(TASK, CI_SWEEP, {"gps": None, "robustness.policy_checkpoint": str(policy),
                                 "robustness.gammas": GAMMAS})


def strict_json(path: Path) -> dict:
    """results.json parsed as strict JSON: a bare NaN / Infinity fails the test."""
    def refuse(name):
        raise AssertionError(f"{name} in {path}")

    return json.loads(path.read_text(), parse_constant=refuse)


def raw(run_dir: Path) -> dict[float, dict]:
    """Each gamma's own stored result (robustness_partial.pt), by gamma."""
    return {float(r["gamma"]): r for r in checkpoint.load(run_dir / "robustness_partial.pt")["results"]}


def same(a, b) -> bool:
    """Equal results (arrays compared exactly; the `attempts` counter left out)."""
    if isinstance(a, dict):
        keys = set(a) - {"attempts"}
        return keys == set(b) - {"attempts"} and all(same(a[k], b[k]) for k in keys)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("faults") / "policy"
    assert run.main(["--quiet", ROBUST, "--logdir", str(out), *sets(CI_GPS), "--set", "robustness=None"]) == 0
    return out


@pytest.fixture(scope="module")
def reference(policy, tmp_path_factory) -> Path:
    """The uninterrupted sweep without faults (in this process)."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    assert run.main(["--quiet", ROBUST, "--logdir", str(out), "--workers", "1", *sweep_args(policy)]) == 0
    return out


def _finished(partial: Path) -> int:
    try:
        return len(checkpoint.load(partial)["results"])
    except (OSError, RuntimeError, EOFError):
        return 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_kill_9_mid_sweep_then_resume(policy, reference, tmp_path, monkeypatch):
    """A real run on two workers, killed with SIGKILL once three of its four gammas are saved
    (the fourth hangs): its worker processes and the resource tracker die with it within
    seconds. --resume redoes only the unfinished gamma (a fault at each finished gamma would
    show a redo) and its results.json and CSV equal the uninterrupted run's byte for byte."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "gps_idg.run", ROBUST, "--logdir", str(out), "--workers", "2", "--quiet",
           *sweep_args(policy)]
    env = {**os.environ, FAULT_ENV: "sleep@10000"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    try:
        while _finished(out / "robustness_partial.pt") < 3:
            assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read()[-2000:]}"
            assert time.monotonic() < deadline, "timed out waiting for three gammas"
            time.sleep(0.05)
        kids = {p: cmdline(p) for p in children(proc.pid)}
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    spawned = [p for p, cmd in kids.items() if "multiprocessing.spawn" in cmd]
    tracker = [p for p, cmd in kids.items() if "resource_tracker" in cmd]
    assert len(spawned) == 2, kids
    assert tracker, "the spawn context's resource tracker"
    tic = time.monotonic()
    while any(alive(p) for p in kids) and time.monotonic() < tic + 5:
        time.sleep(0.05)
    survivors = [p for p in kids if alive(p)]
    for p in survivors:  # not left behind when the test fails (the hung worker would sleep an hour)
        os.kill(p, signal.SIGKILL)
    assert not survivors, "the run's workers (or the tracker) outlive it"
    assert sorted(raw(out)) == [1e-2, 1.0, 1e2], "each finished gamma was saved at once"
    assert not (out / "results.json").exists() or "robustness" not in strict_json(out / "results.json")

    monkeypatch.setenv(FAULT_ENV, "raise@0.01,raise@1,raise@100")  # a redone gamma would fail
    assert run.main(["--quiet", ROBUST, "--logdir", str(out), "--resume"]) == 0
    assert (out / "results.json").read_text() == (reference / "results.json").read_text()
    assert (out / "robustness.csv").read_text() == (reference / "robustness.csv").read_text()
    ours, ref = raw(out), raw(reference)
    assert sorted(ours) == sorted(ref) and all(same(ours[g], ref[g]) for g in ref)


def test_failing_and_dying_workers_are_retried_then_marked(policy, reference, tmp_path, monkeypatch):
    """On two workers: gamma 0.01 raises at every attempt, 1's worker dies at the first attempt
    only, 100's worker dies at every attempt. The sweep finishes (exit 0): 0.01 and 100 are
    retried once and marked failed in results.json, the CSV and the chart; 1 is retried and
    equals the fault-free result; 1e4 is kept; gamma* comes from 1 and 1e4 and says so."""
    monkeypatch.setenv(FAULT_ENV, "raise@0.01,exit@1#1,exit@100")
    out = tmp_path / "faulty"
    assert run.main(["--quiet", ROBUST, "--logdir", str(out), "--workers", "2", *sweep_args(policy)]) == 0
    res = strict_json(out / "results.json")["robustness"]
    rows = {r["gamma"]: r for r in res["per_gamma"]}
    assert [rows[g]["status"] for g in GAMMAS] == ["failed", "ok", "failed", "ok"]
    assert [rows[g]["attempts"] for g in GAMMAS] == [2, 2, 2, 1]
    assert "RuntimeError: fault injected" in rows[1e-2]["error"]
    assert rows[1e2]["error"] == "the worker process exited with code 3 without a result"
    for g in (1e-2, 1e2):
        assert rows[g]["accepted"] is None and rows[g]["per_condition"] is None
        assert rows[g]["policy_cost"] is None and rows[g]["effort"] is None
    assert res["gammas_failed"] == [1e-2, 1e2] and res["gammas_not_judged"] == []
    assert [(f["gamma"], f["stage"], f["attempts"]) for f in res["failures"]] == [(1e-2, "sweep", 2), (1e2, "sweep", 2)]
    assert res["failures"][1]["first_error"] == res["failures"][1]["error"]
    assert res["gamma_star_from"] == [1.0, 1e4]
    assert res["gamma_star_note"] == "from 2 of 4 sweep gammas (failed: 0.01, 100)"
    assert min(res["gamma_star_from"]) <= res["gamma_star"] <= max(res["gamma_star_from"])
    # the finished gammas: the fault-free results (the retried one too), kept
    ours, ref = raw(out), raw(reference)
    assert sorted(ours) == [1.0, 1e4]
    assert same(ours[1.0], ref[1.0]) and ours[1.0]["attempts"] == 2
    assert same(ours[1e4], ref[1e4]) and ours[1e4]["attempts"] == 1
    table = list(csv.DictReader((out / "robustness.csv").open()))
    assert [r["status"] for r in table] == ["failed", "ok", "failed", "ok"]
    assert [r["attempts"] for r in table] == ["2", "2", "2", "1"]
    assert table[0]["policy_cost"] == "" and table[0]["accepted"] == ""
    assert (out / "robustness.png").stat().st_size > 10_000
    # the chart marks the failed gammas and says where gamma* comes from
    from gps_idg.stages.robustness_verdict import Censored

    star = Censored(res["gamma_star"], res["gamma_star_censored"], res["gamma_star_reason"])
    fig = plot_robustness(res["per_gamma"], res["nominal_cost"], star, note=res["gamma_star_note"])
    marks = [t.get_text() for t in fig.axes[0].texts]
    notes = [t.get_text() for ax in fig.axes for t in ax.texts if "sweep gammas" in t.get_text()]
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert marks.count("failed") == 2
    assert notes and "failed: 0.01, 100" in notes[0]


def test_nan_result_is_null_with_a_status(policy, reference, tmp_path, monkeypatch):
    """In this process (workers = 1): gamma 1's result has NaN costs, gamma 100 raises at its
    first attempt only. results.json is strict JSON with the NaNs as null; gamma 1 says
    `nonfinite` and which numbers, has no verdict (not a silent "not accepted") and gamma*
    leaves it out and says so; gamma 100 is retried in this process and equals the fault-free
    result."""
    monkeypatch.setenv(FAULT_ENV, "nan@1,raise@100#1")
    out = tmp_path / "nan"
    assert run.main(["--quiet", ROBUST, "--logdir", str(out), "--workers", "1", *sweep_args(policy)]) == 0
    text = (out / "results.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    res = strict_json(out / "results.json")["robustness"]
    rows = {r["gamma"]: r for r in res["per_gamma"]}
    bad = rows[1.0]
    assert bad["status"] == "nonfinite" and bad["accepted"] is None and bad["attempts"] == 1
    for key in ("adversary_objective", "adversary_cost", "policy_cost", "eval_cost", "cost_ratio"):
        assert key in bad["nonfinite"] and bad[key] is None, key
    for key in ("objective", "policy_cost", "eval_cost"):
        assert f"per_condition.{key}" in bad["nonfinite"]
        assert bad["per_condition"][key][0] is None and all(v is not None for v in bad["per_condition"][key][1:])
    assert bad["effort"] is not None and "effort" not in bad["nonfinite"]
    assert [rows[g]["status"] for g in (1e-2, 1e2, 1e4)] == ["ok"] * 3
    assert rows[1e2]["attempts"] == 2 and res["failures"] == [] and res["gammas_failed"] == []
    assert res["gammas_not_judged"] == [1.0] and res["gamma_star_from"] == [1e-2, 1e2, 1e4]
    assert res["gamma_star_note"] == "from 3 of 4 sweep gammas (not finite: 1)"
    assert all(t["gamma"] != 1.0 or t["cost_ratio"] is None for t in res["tradeoff"])
    ours, ref = raw(out), raw(reference)
    assert same(ours[1e2], ref[1e2]) and ours[1e2]["attempts"] == 2
    assert math.isnan(ours[1.0]["eval_cost"][0]), "the partial keeps the raw NaN"
    table = {float(r["gamma"]): r for r in csv.DictReader((out / "robustness.csv").open())}
    assert table[1.0]["status"] == "nonfinite" and table[1.0]["accepted"] == ""
    fig = plot_robustness(res["per_gamma"], res["nominal_cost"], res["gamma_star"], note=res["gamma_star_note"])
    marks = [t.get_text() for t in fig.axes[0].texts]
    import matplotlib.pyplot as plt

    plt.close(fig)
    assert marks == ["not finite"]


def test_json_writer_writes_strict_json(tmp_path):
    """`checkpoint.atomic_write_json`, the writer of every JSON file of a run or a study
    (results.json, timings.json, config.json, status.json, study.json): non-finite numbers of
    any kind become null, numpy values plain numbers, and finite data is written as before."""
    data = {"a": [1.0, math.nan, -math.inf], "b": np.float64(math.nan), "c": np.array([[1.5, np.inf]]),
            "d": (np.int64(2), np.float32(-np.inf), np.bool_(True)), "e": {"f": math.inf, "g": "nan"},
            "h": np.array([1, 2], dtype=np.int32)}
    path = tmp_path / "x.json"
    checkpoint.atomic_write_json(path, data)
    assert strict_json(path) == {"a": [1.0, None, None], "b": None, "c": [[1.5, None]], "d": [2, None, True],
                                 "e": {"f": None, "g": "nan"}, "h": [1, 2]}
    finite = {"z": [0.1, 2, {"y": -3.5e-12}], "a": "s", "m": None, "k": True}
    checkpoint.atomic_write_json(path, finite)
    assert path.read_text() == json.dumps(finite, indent=2, sort_keys=True) + "\n"
    with pytest.raises(TypeError):
        checkpoint.atomic_write_json(path, {"x": object()})


def test_worker_pool_reports_each_task():
    """`workers.Pool` on spawn workers: a result, an exception and a worker's death are each one
    task's outcome; a dead worker is replaced and the others' results come back; `InProcess`
    reports exceptions the same way."""
    with workers.Pool(int, 2) as pool:
        outcomes = dict(pool.map(["1", "x", "3"]))
        assert [outcomes[i].status for i in range(3)] == ["ok", "error", "ok"]
        assert outcomes[0].value == 1 and outcomes[2].value == 3
        assert outcomes[1].error.startswith("ValueError: invalid literal") and "Traceback" in outcomes[1].traceback
        assert len(pool.pids()) == 2
    with workers.Pool(os._exit, 1) as pool:
        (index, outcome), = pool.map([5])
        assert (index, outcome.status) == (0, "died")
        assert outcome.error == "the worker process exited with code 5 without a result"
        assert pool.pids() == []
    with workers.Pool(os._exit, 1) as pool:  # one worker: the task after a death gets a new process
        assert [(i, o.error) for i, o in pool.map([6, 7])] == [
            (0, "the worker process exited with code 6 without a result"),
            (1, "the worker process exited with code 7 without a result")]
    with workers.InProcess(int) as inline:
        assert [o.status for _, o in inline.map(["4", "y"])] == ["ok", "error"]


POOL_SCRIPT = '''
from gps_idg.workers import Pool


def task(x):
    from tqdm.auto import tqdm  # tqdm's lock is a named semaphore of the worker process

    tqdm.get_lock()
    return 2 * x


if __name__ == "__main__":
    with Pool(task, 2) as pool:
        print(sorted(o.value for _, o in pool.map([1, 2, 3])))
'''


def test_stopped_workers_leave_no_semaphore_behind(tmp_path):
    """Workers stop without the interpreter's teardown but with multiprocessing's finalizers: the
    resource tracker finds nothing of theirs to clean up (it warns of leaked semaphores otherwise)."""
    import subprocess
    import sys

    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[2, 4, 6]"
    assert "leaked" not in proc.stderr, proc.stderr
