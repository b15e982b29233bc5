"""The run command on the real experiment configs, CI-sized: outputs, errors, determinism, resume,
the run directory's lock, timings across resumes, a full disk. (Bad input: tests/test_bad_input.py.)"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gps_idg import checkpoint, run
from gps_idg.loop.gps import GPS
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
    killed = json.loads((out / "timings.json").read_text())
    assert len(killed["gps"]) == 1 and killed["sessions"] == [{"resumed": False, "seconds": None, "workers": 1}]
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), "--resume"]) == 0
    assert (out / "results.json").read_text() == (small_run / "results.json").read_text()
    timings = json.loads((out / "timings.json").read_text())
    assert timings["gps"][0] == killed["gps"][0] and len(timings["gps"]) == 2, "the killed session's times are kept"
    assert [s["resumed"] for s in timings["sessions"]] == [False, True]
    assert timings["total"] == timings["sessions"][1]["seconds"] > 0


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


def _tree(root: Path) -> dict[str, tuple]:
    return {str(p.relative_to(root)): (p.is_dir(), p.stat().st_mtime_ns, None if p.is_dir() else p.read_bytes())
            for p in sorted(root.rglob("*"))}


def test_resume_of_another_experiments_run_is_refused(small_run, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(small_run, copy)
    before = _tree(copy)
    assert _run([str(ROOT / "experiments/peg_robust"), "--logdir", str(copy), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --resume:") and "'peg_mdgps', not 'peg_robust'" in err[0]
    assert _tree(copy) == before


def test_resume_honours_workers_keeps_timings_and_removes_stale_temporaries(small_run, tmp_path, capsys):
    """--workers on resume replaces the saved value (results do not depend on it); the earlier
    timings stay in timings.json; the temporary files of writes a killed process left behind
    (and only those) are deleted."""
    copy = tmp_path / "copy"
    shutil.copytree(small_run, copy)
    saved = json.loads((copy / "config.json").read_text())
    config = run.resolve_config(str(ROOT / "experiments/peg_mdgps"), None, [], workers=3)
    assert run.prepare_run_dir(config, str(copy), resume=True, workers=3)[0].workers == 3
    assert run.prepare_run_dir(config, str(copy), resume=True)[0].workers == saved["workers"] == 1
    before = json.loads((copy / "timings.json").read_text())
    stale = [copy / ".checkpoint.pt.k2m_x9qa.tmp", copy / ".results.json.abcd1234.tmp"]
    for p in stale:
        p.write_bytes(b"half a file")
    foreign = copy / ".notes.tmp"
    foreign.write_text("not ours")
    assert _run([str(ROOT / "experiments/peg_mdgps"), "--logdir", str(copy), "--resume", "--workers", "3"]) == 0
    capsys.readouterr()
    assert not any(p.exists() for p in stale) and foreign.exists()
    timings = json.loads((copy / "timings.json").read_text())
    assert timings["gps"] == before["gps"], "the earlier iterations' times are kept"
    assert timings["sessions"][0] == before["sessions"][0]
    assert timings["sessions"][1]["workers"] == 3 and timings["sessions"][1]["resumed"] is True
    assert json.loads((copy / "config.json").read_text()) == saved
    assert (copy / "results.json").read_text() == (small_run / "results.json").read_text()


def test_resume_picks_the_newest_run_by_time_not_by_name(tmp_path):
    runs = tmp_path / "runs"
    names = ["peg_mdgps-seed2-20250101-000000", "peg_mdgps-seed10-20240101-000000",
             "peg_mdgps_x-seed1-20990101-000000", "peg_mdgps-seed3-20250101-000000"]
    for name in names:
        (runs / name).mkdir(parents=True)
        (runs / name / "config.json").write_text("{}")
    (runs / names[3] / "config.json").unlink()  # not a run

    def touch(name: str, t: int) -> None:
        os.utime(runs / name / "config.json", ns=(t * 10**9, t * 10**9))

    touch(names[0], 1_000)
    touch(names[1], 2_000)
    touch(names[2], 3_000)  # newest, but of another experiment
    assert run._newest_run(runs, "peg_mdgps") == runs / names[1]
    touch(names[0], 4_000)
    assert run._newest_run(runs, "peg_mdgps") == runs / names[0]
    assert run._newest_run(tmp_path / "none", "peg_mdgps") is None


def test_a_second_process_on_a_running_run_stops_with_one_line(tmp_path):
    """A run holds the lock on its directory from before its first write; a second process that
    resumes (or starts) the same directory stops with one line and exit 2, and the directory
    takes a new process once the first is gone (here: killed)."""
    from gps_idg.experiment import LOCK_FILE, acquire_run_lock, release_run_lock

    out = tmp_path / "busy"
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen([sys.executable, "-m", "gps_idg.run", str(ROOT / "experiments/peg_mdgps"),
                              "--logdir", str(out), "--quiet", *sets(CI_GPS, {"gps.iterations": 50})],
                             cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 300
        while not ((out / "config.json").is_file() and (out / LOCK_FILE).is_file()
                   and (out / LOCK_FILE).read_text().strip() == str(first.pid)):
            assert first.poll() is None, first.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the first run did not start"
            time.sleep(0.05)
        second = subprocess.run([sys.executable, "-m", "gps_idg.run", str(ROOT / "experiments/peg_mdgps"),
                                 "--logdir", str(out), "--resume"], cwd=tmp_path, env=env,
                                capture_output=True, text=True, timeout=300)
        assert first.poll() is None, "the first run ended before the second tried"
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1, second.stderr[-2000:]
        assert lines[0] == (f"error: {out}: is in use by another process (pid {first.pid}): a run directory "
                            "takes one process at a time; wait for it to end or stop it")
        with pytest.raises(ValueError, match="in use by another process"):
            acquire_run_lock(out)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    acquire_run_lock(out)  # the kernel dropped the killed process's lock
    release_run_lock(out)


def test_a_full_disk_stops_the_run_with_one_line(tmp_path):
    """A write that fails during the run (here: the checkpoint, beyond a file-size limit of 1 MB,
    as on a full disk) stops it with one line naming the file, exit code 1, and no temporary
    file left."""
    out = tmp_path / "full"
    code = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (2**20, 2**20)); "
            "from gps_idg.run import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out),
                           "--quiet", *SMALL], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith(f"error: {out / 'checkpoint.pt'}: cannot write: File too large"), lines[0]
    assert "--resume continues it" in lines[0]
    assert not (out / "checkpoint.pt").exists() and not checkpoint.stale_temporaries(out)


def test_a_run_where_no_condition_can_go_on_stops_with_one_line(tmp_path, monkeypatch, capsys):
    """Every condition's samples are non-finite (the real sampler's output corrupted): GPS raises
    NoConditionLeftError and the command prints one line and exits 1."""
    import numpy as np

    from gps_idg import sampling

    real = sampling.sample

    def all_nan(*args, **kwargs):
        s = real(*args, **kwargs)
        s.X[:, 0, 3, 0] = np.nan
        return s

    monkeypatch.setattr(sampling, "sample", all_nan)
    out = tmp_path / "r"
    with pytest.warns(RuntimeWarning):
        rc = run.main(["--quiet", str(ROOT / "experiments/peg_mdgps"), "--logdir", str(out), *SMALL])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert err[0].startswith("error: GPS iteration 0: no condition can go on (condition 0: ")
    assert str(out) in err[0]


def test_help_with_an_experiment_lists_every_field_with_its_docstring(capsys):
    """`python -m gps_idg.run EXPERIMENT --help`: the usage, then every field of the experiment's
    config tree with its type, the experiment's value and its docstring; every field has one."""
    from gps_idg.config import describe, load_experiment

    for name in sorted(p.name for p in (ROOT / "experiments").iterdir() if (p / "config.py").is_file()):
        rows = describe(load_experiment(ROOT / "experiments" / name))
        undocumented = [path for path, _, _, doc in rows if not doc]
        assert not undocumented, f"{name}: fields without a docstring: {undocumented}"
    assert run.main([str(ROOT / "experiments/peg_robust"), "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m gps_idg.run")
    rows = describe(load_experiment(ROOT / "experiments/peg_robust"))
    assert len(rows) > 150
    for path, kind, value, _ in rows:
        assert f"  {path}: {kind}" in out
    assert "  gps.game.cstep.u_covariance: str = 'stage'" in out and "inv(Q~_uu)" in out
    assert "  gps.kl_step: float = " in out
    assert run.main([str(ROOT / "experiments/nonexistent"), "--help"]) == 2
    assert capsys.readouterr().err.strip() == "error: experiment: no such experiment directory: " + str(
        ROOT / "experiments/nonexistent")
