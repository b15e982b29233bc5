"""Bad input to `python -m gps_idg.run`: every case exits 2 with one line on stderr naming the
field, option or file, and leaves every run directory (and everything else under the case's
working directory) as it was.

Each case runs in a real process of its own. Starting Python and importing torch, scikit-learn
and numba takes seconds, so the cases are forked from one launcher process that has imported
them once (`Launcher`); each child then runs `gps_idg.run` as `python -m` does
(`runpy.run_module(..., run_name="__main__")`), from its own working directory, with its own
stdout and stderr, and exits with the command's exit code. A few cases also run in a fresh
interpreter (`test_fresh_interpreter`) to show that the two agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Callable

import pytest
import torch

from gps_idg import checkpoint
from gps_idg.config import to_dict

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"

LAUNCHER = r'''
import io, json, os, runpy, signal, sys, traceback
os.environ.setdefault("MUJOCO_GL", "egl")
# Imported once, shared by the forks (not gps_idg.run itself: `python -m` runs it as __main__).
import gps_idg.config, gps_idg.experiment, gps_idg.envs, gps_idg.checkpoint
print("ready", flush=True)
for line in sys.stdin:
    request = json.loads(line)
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.chdir(request["cwd"])
            for fd, name in ((1, request["stdout"]), (2, request["stderr"])):
                target = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.dup2(target, fd)
                os.close(target)
            sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), line_buffering=True)
            sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), line_buffering=True)
            signal.alarm(int(request["timeout"]))
            sys.argv = ["gps_idg.run", *request["args"]]
            try:
                runpy.run_module("gps_idg.run", run_name="__main__", alter_sys=True)
                code = 0
            except SystemExit as exit_:
                code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
            except BaseException:
                traceback.print_exc()
                code = 1
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    rc = os.waitstatus_to_exitcode(status)
    print(json.dumps({"rc": rc}), flush=True)
'''


class Launcher:
    """A Python process with gps_idg's dependencies imported that forks one child per command."""

    def __init__(self) -> None:
        env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen([sys.executable, "-c", LAUNCHER], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        assert self.proc.stdout.readline().strip() == "ready"

    def run(self, args: list[str], cwd: Path, timeout: int = 60) -> tuple[int, str, str]:
        out, err = cwd.parent / f"{cwd.name}.stdout", cwd.parent / f"{cwd.name}.stderr"
        request = {"args": [str(a) for a in args], "cwd": str(cwd), "stdout": str(out), "stderr": str(err),
                   "timeout": timeout}
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        rc = json.loads(self.proc.stdout.readline())["rc"]
        return rc, out.read_text(), err.read_text()

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def launcher():
    launcher = Launcher()
    yield launcher
    launcher.close()


def snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under `root`: kind, size, modification time and (files) a content hash."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(root))] = ("file", st.st_size, st.st_mtime_ns,
                                             hashlib.sha1(p.read_bytes()).hexdigest())
        else:
            out[str(p.relative_to(root))] = ("dir" if p.is_dir() else "other", st.st_mtime_ns)
    return out


# ---------------------------------------------------------------------------- fixtures of cases

_CONFIGS: dict[str, dict] = {}


def saved_config(experiment: str) -> dict:
    """The config.json a fresh run of `experiment` writes."""
    from gps_idg import run

    if experiment not in _CONFIGS:
        _CONFIGS[experiment] = to_dict(run.resolve_config(str(EXP / experiment), None, []))
    return json.loads(json.dumps(_CONFIGS[experiment]))


def make_run(work: Path, experiment: str = "peg_mdgps", where: str = "run", config: object = None,
             **files: bytes | str) -> Path:
    """A run directory as an interrupted run leaves it: config.json (or `config`, raw text or
    bytes) and `files` (name -> content)."""
    run_dir = work / where
    run_dir.mkdir(parents=True)
    text = json.dumps(saved_config(experiment), indent=2) if config is None else config
    for name, content in {"config.json": text, **files}.items():
        data = content.encode() if isinstance(content, str) else content
        (run_dir / name).write_bytes(data)
    return run_dir


def edited_config(experiment: str, edit: Callable[[dict], None]) -> str:
    data = saved_config(experiment)
    edit(data)
    return json.dumps(data, indent=2)


def torch_file(obj: object) -> bytes:
    import io

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def state_file(state: object) -> bytes:
    """The bytes of `checkpoint.save(state)`."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "state.pt"
        checkpoint.save(path, state)
        return path.read_bytes()


def policy_state(hidden: tuple[int, ...]) -> dict:
    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import PolicyNetConfig

    return {"gps": {"policy": GaussianMLPPolicy(26, 7, PolicyNetConfig(hidden=hidden)).state_dict(),
                    "iteration_index": 1}}


def experiment_dir(work: Path, source: str) -> Path:
    d = work / "exp"
    d.mkdir()
    (d / "config.py").write_text(textwrap.dedent(source))
    return d


def mdgps(*args: str) -> list[str]:
    return [str(EXP / "peg_mdgps"), "--logdir", "r", *args]


def exp(name: str, *args: str) -> list[str]:
    return [str(EXP / name), "--logdir", "r", *args]


def sets(*items: str) -> list[str]:
    out = []
    for item in items:
        out += ["--set", item]
    return out


# Each case: (id, build(work) -> (args, the token the error line must name)).
Case = Callable[[Path], tuple[list[str], str]]
CASES: list[tuple[str, Case]] = []


def case(name: str, expected: str, args: Callable[[Path], list[str]] | list[str]):
    CASES.append((name, lambda work: (args(work) if callable(args) else list(args), expected)))


# --- values that do not fit their field or the environment (issue 14) ---
case("unknown-env", "task.env", mdgps(*sets("task.env='nope'")))
case("condition-99", "task.train_conditions", mdgps(*sets("task.train_conditions=(99,)")))
case("condition-negative", "task.train_conditions", mdgps(*sets("task.train_conditions=(-1,)")))
case("seed-negative", "seed", mdgps("--seed", "-1"))
case("seed-too-large", "seed", mdgps("--seed", str(2**32)))
case("init-gains-length", "gps.init_gains", mdgps(*sets("gps.init_gains=(1.0,)")))
case("hidden-zero", "gps.policy.hidden", mdgps(*sets("gps.policy.hidden=(0,)")))
case("policy-checkpoint-missing", "robustness.policy_checkpoint",
     exp("peg_robust", *sets("robustness.policy_checkpoint='/nonexistent/run'")))
case("kl-step-inf", "gps.kl_step", mdgps(*sets("gps.kl_step=1e999")))
case("sstep-lr-inf", "gps.sstep.lr", mdgps(*sets("gps.sstep.lr=1e999")))
case("gammas-inf", "robustness.gammas", exp("peg_robust", *sets("robustness.gammas=(1e999,)")))
case("min-success-above-conditions", "robustness.min_success", exp("peg_robust", *sets("robustness.min_success=5")))
case("heldout-duplicates", "task.heldout_conditions", mdgps(*sets("task.heldout_conditions=(4, 4)")))
case("train-duplicates", "task.train_conditions", mdgps(*sets("task.train_conditions=(0, 1, 1)")))
case("batch-size-zero", "gps.sstep.batch_size", mdgps(*sets("gps.sstep.batch_size=0")))
case("max-eta-negative", "gps.cstep.max_eta", mdgps(*sets("gps.cstep.max_eta=-1")))
case("min-step-mult-above-max", "gps.step.min_step_mult", mdgps(*sets("gps.step.min_step_mult=5.0")))
case("tolerance-zero", "gps.cstep.tolerance", mdgps(*sets("gps.cstep.tolerance=0.0")))
case("prior-clusters", "gps.dynamics.prior.max_clusters", mdgps(*sets("gps.dynamics.prior.max_clusters=1")))
case("dynamics-regularization", "gps.dynamics.regularization", mdgps(*sets("gps.dynamics.regularization=-1")))
case("policy-prior-regularization", "gps.policy_prior.regularization",
     mdgps(*sets("gps.policy_prior.regularization=-1")))
case("game-u-covariance", "gps.game.cstep.u_covariance",
     exp("peg_robust_idg", *sets("gps.game.cstep.u_covariance='quu'")))
case("game-min-eta", "gps.game.cstep.min_eta", exp("peg_robust_idg", *sets("gps.game.cstep.min_eta=0.0")))
case("name-escapes-runs", "name", [str(EXP / "peg_mdgps"), *sets("name='../../x'")])
case("name-glob", "name", [str(EXP / "peg_mdgps"), "--resume", *sets("name='p*'")])
case("name-empty", "name", mdgps(*sets("name=''")))
case("unknown-field", "gps.nope", mdgps(*sets("gps.nope=1")))
case("int-from-text", "task.T", mdgps(*sets("task.T=abc")))
case("horizon-negative", "task.T", mdgps(*sets("task.T=-1")))
case("iterations-zero", "gps.iterations", mdgps(*sets("gps.iterations=0")))
case("iterations-fraction", "gps.iterations", mdgps(*sets("gps.iterations=2.5")))
case("algorithm-unknown", "gps.algorithm", mdgps(*sets("gps.algorithm='foo'")))
case("section-from-number", "gps", mdgps(*sets("gps=5")))
case("cost-none", "task.cost", mdgps(*sets("task.cost=None")))
case("workers-zero", "workers", mdgps("--workers", "0"))
case("workers-negative", "workers", mdgps("--workers", "-2"))
case("seed-bool", "seed", mdgps(*sets("seed=True")))
case("override-without-value", "gps.kl_step", mdgps(*sets("gps.kl_step")))
case("override-empty-key", "=3", mdgps(*sets("=3")))
case("cost-alpha-zero", "task.cost.alpha", mdgps(*sets("task.cost.alpha=0.0")))
case("peg-cost-on-youbot", "task.cost", mdgps(*sets("task.env='youbot'", "task.train_conditions=(0, 1)",
                                                    "task.heldout_conditions=()")))
case("lqr-init-on-youbot", "gps.init_mode", exp("youbot_mdgps", *sets("gps.init_mode='lqr'")))
case("control-weights-length", "task.cost.control_weights",
     exp("youbot_mdgps", *sets("task.cost.control_weights=(1.0, 1.0)")))
case("game-penalty-weights-length", "gps.game.penalty_weights",
     exp("peg_robust_idg", *sets("gps.game.penalty_weights=(1.0,)")))
case("adversary-scale-length", "robustness.adversary.disturbance_scale",
     exp("peg_robust", *sets("robustness.adversary.disturbance_scale=(1.0, 2.0)")))
case("robustness-without-network", "robustness", exp("peg_robust", *sets("gps.algorithm='traj_opt'")))
case("trajopt-goal-range", "trajopt.goals", exp("youbot_idg", *sets("trajopt.goals=(9,)")))
case("trajopt-gamma-zero", "trajopt.gammas", exp("youbot_idg", *sets("trajopt.gammas=(1.0, 0.0)")))
case("noise-scale-negative", "gps.noise.scale", mdgps(*sets("gps.noise.scale=-1.0")))
case("noise-width-negative", "gps.noise.smooth_noise_var", mdgps(*sets("gps.noise.smooth_noise_var=-1.0")))
case("init-acc-length", "gps.init.init_acc", mdgps(*sets("gps.init.init_acc=(1.0,)")))
case("goal-on-peg", "task.goal_in_observation", mdgps(*sets("task.goal_in_observation=True")))
case("heldout-overlaps-training", "task.heldout_conditions", mdgps(*sets("task.heldout_conditions=(0,)")))
case("guard-ratio", "gps.guard.max_cost_ratio", mdgps(*sets("gps.guard.max_cost_ratio=1.0")))
case("sub-field-of-none", "robustness: is None", mdgps(*sets("robustness.gammas=(1.0,)")))

# --- robustness.policy_checkpoint: existence and readability ---
case("policy-checkpoint-dir-without-file", "robustness.policy_checkpoint",
     lambda w: ((w / "empty").mkdir(), exp("peg_robust", *sets(f"robustness.policy_checkpoint='{w / 'empty'}'")))[1])
case("policy-checkpoint-truncated", "robustness.policy_checkpoint",
     lambda w: ((w / "p.pt").write_bytes(state_file(policy_state((42, 42)))[:300]),
                exp("peg_robust", *sets(f"robustness.policy_checkpoint='{w / 'p.pt'}'")))[1])
case("policy-checkpoint-foreign", "robustness.policy_checkpoint",
     lambda w: ((w / "p.pt").write_bytes(state_file({"something": 1})),
                exp("peg_robust", *sets(f"robustness.policy_checkpoint='{w / 'p.pt'}'")))[1])
case("policy-checkpoint-other-architecture", "robustness.policy_checkpoint",
     lambda w: ((w / "p.pt").write_bytes(state_file(policy_state((8,)))),
                exp("peg_robust", *sets(f"robustness.policy_checkpoint='{w / 'p.pt'}'")))[1])

# --- the experiment directory and its config.py ---
case("experiment-missing", "experiment", lambda w: [str(w / "nope"), "--logdir", "r"])
case("experiment-without-config", "experiment", lambda w: [str(w), "--logdir", "r"])
case("config-syntax-error", "config.py", lambda w: [str(experiment_dir(w, "CONFIG = (\n")), "--logdir", "r"])
case("config-import-error", "config.py",
     lambda w: [str(experiment_dir(w, "from gps_idg.nothing_here import X\n")), "--logdir", "r"])
case("config-raises", "config.py", lambda w: [str(experiment_dir(w, "CONFIG = 1 / 0\n")), "--logdir", "r"])
case("config-without-CONFIG", "CONFIG", lambda w: [str(experiment_dir(w, "X = 1\n")), "--logdir", "r"])
case("config-foreign-dataclass", "CONFIG", lambda w: [str(experiment_dir(w, """
    from __future__ import annotations
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Mine:
        name: str = "mine"

    CONFIG = Mine()
    """)), "--logdir", "r"])
case("config-invalid-inside", "kl_step", lambda w: [str(experiment_dir(w, """
    from gps_idg.loop.configs import GPSConfig
    from gps_idg.experiment import ExperimentConfig
    CONFIG = ExperimentConfig(name="x", gps=GPSConfig(kl_step=-1.0))
    """)), "--logdir", "r"])
case("config-infinite-inside", "gps.kl_step", lambda w: [str(experiment_dir(w, """
    from gps_idg.loop.configs import GPSConfig
    from gps_idg.experiment import ExperimentConfig
    CONFIG = ExperimentConfig(name="x", gps=GPSConfig(kl_step=float("inf")))
    """)), "--logdir", "r"])
case("config-wrong-type-inside", "task", lambda w: [str(experiment_dir(w, """
    from gps_idg.loop.configs import GPSConfig
    from gps_idg.experiment import ExperimentConfig
    CONFIG = ExperimentConfig(name="x", task="peg", gps=GPSConfig())
    """)), "--logdir", "r"])

# --- the run directory of a fresh run ---
case("logdir-is-a-file", "--logdir", lambda w: ((w / "f").write_text("x"), mdgps_at(w / "f"))[1])
case("logdir-under-a-file", "--logdir", lambda w: ((w / "f").write_text("x"), mdgps_at(w / "f" / "sub"))[1])
case("logdir-unwritable", "--logdir", [str(EXP / "peg_mdgps"), "--logdir", "/proc/gps_idg_test/run"])
case("logdir-holds-a-run", "--logdir", lambda w: (make_run(w, where="r"), mdgps())[1])


def mdgps_at(logdir: Path) -> list[str]:
    return [str(EXP / "peg_mdgps"), "--logdir", str(logdir)]


def resume(work: Path, experiment: str = "peg_mdgps", *args: str) -> list[str]:
    return [str(EXP / experiment), "--resume", "--logdir", str(work / "run"), *args]


def resume_with(experiment: str = "peg_mdgps", config: object = None, *args: str, **files) -> Case:
    return lambda w: (make_run(w, experiment, config=config, **files), resume(w, experiment, *args))[1]


# --- --resume ---
case("resume-nothing", "--resume", [str(EXP / "peg_mdgps"), "--resume"])
case("resume-missing-logdir", "--logdir", lambda w: resume(w))
case("resume-dir-without-run", "--resume", lambda w: ((w / "run").mkdir(), resume(w))[1])
case("resume-logdir-is-a-file", "--logdir", lambda w: ((w / "run").write_text("x"), resume(w))[1])
case("resume-other-experiment", "--resume", lambda w: (make_run(w, "peg_mdgps"), resume(w, "peg_robust"))[1])
case("resume-changed-config", "--resume", resume_with("peg_mdgps", None, *sets("gps.kl_step=2.0")))
case("config-json-truncated", "config.json",
     resume_with(config=json.dumps(saved_config("peg_mdgps"))[:200]))
case("config-json-not-utf8", "config.json", resume_with(config=b'{"name": "peg_mdgps\xff\xfe"}'))
case("config-json-list", "config.json", resume_with(config="[1, 2]"))
case("config-json-nested-value", "gps.iterations",
     resume_with(config=edited_config("peg_mdgps", lambda d: d["gps"].update(iterations=0))))
case("config-json-unknown-field", "gps.nope",
     resume_with(config=edited_config("peg_mdgps", lambda d: d["gps"].update(nope=1))))
case("config-json-nan", "gps.kl_step",
     resume_with(config=edited_config("peg_mdgps", lambda d: d["gps"].update(kl_step=float("nan")))))
case("config-json-section-text", "task: must be a TaskConfig section", resume_with(config=edited_config("peg_mdgps", lambda d: d.update(task="x"))))
case("config-json-bad-condition", "task.train_conditions",
     resume_with(config=edited_config("peg_mdgps", lambda d: d["task"].update(train_conditions=[42]))))
case("checkpoint-truncated", "checkpoint.pt",
     lambda w: (make_run(w, **{"checkpoint.pt": state_file(policy_state((42, 42)))[:400]}), resume(w))[1])
case("checkpoint-garbage", "checkpoint.pt", resume_with(**{"checkpoint.pt": b"not a checkpoint at all"}))
case("checkpoint-foreign", "checkpoint.pt", lambda w: (make_run(w, **{"checkpoint.pt": torch_file({"w": torch.ones(2)})}),
                                                        resume(w))[1])
case("checkpoint-pickled-object", "checkpoint.pt",
     lambda w: (make_run(w, **{"checkpoint.pt": torch_file({"gps": argparse.Namespace(a=1)})}), resume(w))[1])
case("results-json-corrupt", "results.json", resume_with(**{"results.json": '{"gps": {"iterations": ['}))
case("results-json-list", "results.json", resume_with(**{"results.json": "[]"}))
case("timings-json-corrupt", "timings.json", resume_with(**{"timings.json": "{"}))
case("overrides-json-corrupt", "overrides.json", resume_with(**{"overrides.json": '{"keys": 3}'}))
case("robustness-partial-garbage", "robustness_partial.pt",
     resume_with("peg_robust", **{"robustness_partial.pt": b"\x00" * 64}))


def _two_corrupt_runs(work: Path) -> list[str]:
    """runs/ holds seed2 (older) and seed10 (newer), both with a corrupt results.json: the error
    names the one --resume picked, which must be the newer."""
    old = make_run(work, where="runs/peg_mdgps-seed2-20990101-000000", **{"results.json": "{"})
    new = make_run(work, where="runs/peg_mdgps-seed10-20000101-000000", **{"results.json": "{"})
    os.utime(old / "config.json", ns=(2_000_000_000 * 10**9, 2_000_000_000 * 10**9))
    os.utime(new / "config.json", ns=(2_000_000_100 * 10**9, 2_000_000_100 * 10**9))
    return [str(EXP / "peg_mdgps"), "--resume"]


case("resume-newest-by-time", "peg_mdgps-seed10-20000101-000000", _two_corrupt_runs)

# --- the command line itself ---
case("seed-not-a-number", "--seed", mdgps("--seed", "abc"))
case("workers-not-a-number", "--workers", mdgps("--workers", "x"))
case("unknown-option", "--bogus", mdgps("--bogus"))
case("no-experiment", "experiment", [])


def test_the_battery_is_large_enough():
    assert len(CASES) >= 60
    assert len({name for name, _ in CASES}) == len(CASES)


def check_case(rc: int, out: str, err: str, expected: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, (rc, err[-3000:])
    assert len(lines) == 1, err[-3000:]
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert "Traceback" not in err and not out.strip(), (out, err)


@pytest.mark.parametrize("name, build", CASES, ids=[name for name, _ in CASES])
def test_bad_input_exits_2_with_one_line_and_changes_nothing(launcher, tmp_path, name, build):
    work = tmp_path / "work"
    work.mkdir()
    args, expected = build(work)
    before = snapshot(work)
    rc, out, err = launcher.run(args, work)
    check_case(rc, out, err, expected)
    assert snapshot(work) == before, f"{name}: the command changed {work}"
    assert not Path("/proc/gps_idg_test").exists()


@pytest.mark.parametrize("name", ["unknown-env", "config-json-nested-value", "seed-not-a-number"])
def test_fresh_interpreter(tmp_path, name):
    """The same as a plain `python -m gps_idg.run` in a new interpreter."""
    build = dict(CASES)[name]
    work = tmp_path / "work"
    work.mkdir()
    args, expected = build(work)
    before = snapshot(work)
    proc = subprocess.run([sys.executable, "-m", "gps_idg.run", *args], cwd=work, capture_output=True,
                          text=True, timeout=300)
    check_case(proc.returncode, proc.stdout, proc.stderr, expected)
    assert snapshot(work) == before


def test_valid_policy_checkpoint_passes_and_files_are_checked_only_when_asked(tmp_path):
    """The checks accept a policy checkpoint that fits; `resolve_config` checks the files a
    config names only with check_files (gps_idg.study validates configs without them: a run
    whose checkpoint is missing fails as a run of its study)."""
    from gps_idg import run
    from gps_idg.experiment import check_experiment

    path = tmp_path / "p.pt"
    path.write_bytes(state_file(policy_state((42, 42))))
    robust = str(EXP / "peg_robust")
    config = run.resolve_config(robust, None, [f"robustness.policy_checkpoint='{path}'"], check_files=True)
    check_experiment(config, files=True)
    missing = [f"robustness.policy_checkpoint='{tmp_path / 'nope'}'"]
    assert run.resolve_config(robust, None, missing).robustness.policy_checkpoint.endswith("nope")
    with pytest.raises(ValueError, match="robustness.policy_checkpoint"):
        run.resolve_config(robust, None, missing, check_files=True)
