"""An experiment: its config tree and the stages `python -m gps_idg.run` runs in order.

Stages (each present when its config section is set):

1. `gps`: train local controllers (traj_opt) or a network policy (mdgps) with GPS;
2. `robustness`: hold the trained policy fixed and sweep gamma with a trained adversary;
3. `trajopt`: model-based iLQG / iDG runs and their closed-loop evaluation (youBot).

The results of every stage go into `results.json` under the stage's name (keys documented in
`docs/results.md`), and a short `summary`. Wall times are kept out of `results.json` (so two runs
with the same seed give identical files) and written to `timings.json` and TensorBoard;
`timings.json` is rewritten after every GPS iteration and kept across `--resume` (the earlier
sessions' times stay; `sessions` lists each start with its `workers`, `resumed` and `seconds`,
null for a session that did not finish; `total` sums the finished ones).

`check_experiment` validates what the dataclasses cannot see on their own: the environment's
name, condition indices, sizes (gains, weights, scales against dU and dV) and, with
`files=True`, the policy checkpoint a robustness stage loads; `python -m gps_idg.run` calls it
before it creates a run directory.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gps_idg import checkpoint
from gps_idg.config import ConfigError, require, to_text_table
from gps_idg.loop.configs import GPSConfig
from gps_idg.stages.robustness import RobustnessConfig, run_sweep
from gps_idg.stages.trajopt import TrajOptStageConfig, run_trajopt
from gps_idg.tasks import TaskConfig

__all__ = ["ExperimentConfig", "EnvFacts", "env_facts", "check_experiment", "run_experiment",
           "LOCK_FILE", "run_lock", "acquire_run_lock", "release_run_lock"]

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
"""An experiment name: it names run directories (`runs/<name>-seed<N>-<time>`) and is matched
when `--resume` looks for the newest run, so no path separators and no glob characters."""

MAX_SEED = 2**32 - 1


@dataclass(frozen=True)
class ExperimentConfig:
    """The whole configuration of one experiment (`experiments/<name>/config.py: CONFIG`)."""

    name: str
    """Experiment name (the run directory's prefix)."""
    task: TaskConfig = TaskConfig()
    """Environment, conditions, horizon and cost."""
    gps: GPSConfig | None = None
    """The GPS stage, or None to skip it."""
    robustness: RobustnessConfig | None = None
    """The gamma sweep against the trained (or loaded) policy, or None."""
    trajopt: TrajOptStageConfig | None = None
    """Model-based iLQG / iDG runs (youBot), or None."""
    seed: int = 0
    """Seed of every random draw of the run."""
    workers: int = 1
    """Worker processes for independent work (the gammas of a sweep); results do not depend on it."""

    def __post_init__(self) -> None:
        require(isinstance(self.name, str) and NAME_PATTERN.fullmatch(self.name) is not None
                and ".." not in self.name, "name",
                "must be 1-100 letters, digits, '_', '-' or '.' starting with a letter or digit, "
                f"without '..' (it names the run directory), got {self.name!r}")
        require(isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed <= MAX_SEED,
                "seed", f"must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        require(isinstance(self.workers, int) and not isinstance(self.workers, bool) and self.workers >= 1,
                "workers", f"must be an integer >= 1, got {self.workers!r}")
        require(self.gps is not None or self.robustness is not None or self.trajopt is not None,
                "gps", "an experiment needs at least one stage (gps, robustness or trajopt)")


@dataclass(frozen=True)
class EnvFacts:
    """What the checks need to know of an environment (from a probe instance, condition 0)."""

    name: str
    dX: int
    dU: int
    dV: int
    conditions: tuple[int, ...]
    """Every valid condition index (training and held out)."""
    peg_cost: bool
    """It has the peg's end-effector target (PegCostConfig applies)."""
    goal: bool
    """It has a goal position (NavigationCostConfig and goal_in_observation apply)."""


@functools.lru_cache(maxsize=None)
def env_facts(name: str) -> EnvFacts:
    """The sizes and conditions of environment `name` (cached; one cheap probe instance)."""
    from gps_idg import envs

    known = envs.names()
    if name not in known:
        raise ConfigError("task.env", f"unknown environment {name!r} (known: {', '.join(known)})")
    env = envs.make(name, condition=0)
    conditions = tuple(sorted(set(range(int(env.num_conditions))) | {int(c) for c in env.held_out_conditions}))
    return EnvFacts(name, int(env.dX), int(env.dU), int(env.dV), conditions,
                    hasattr(env, "ee_target") and hasattr(env, "ee_slice"), hasattr(env, "goal"))


def _check_conditions(facts: EnvFacts, field: str, given: tuple[int, ...]) -> None:
    bad = [c for c in given if c not in facts.conditions]
    require(not bad, field, f"{facts.name} has conditions {facts.conditions[0]}..{facts.conditions[-1]}, "
                            f"got {bad[0] if len(bad) == 1 else bad}")


def _check_size(field: str, values: tuple, size: int, what: str) -> None:
    require(len(values) == size, field, f"needs {size} entries ({what}), got {len(values)}")


def check_experiment(config: ExperimentConfig, files: bool = False) -> None:
    """Raise a one-line `ConfigError` (dotted field) where `config` does not fit its environment
    or its stages cannot run: what construction would otherwise find only inside the run.

    Checks the environment's name, the condition indices, the cost section against the task,
    the sizes of gains, weights and scales against dU / dV, the LQR initialiser's dX >= 2 dU,
    that a robustness stage has a network policy and at most as many required successes as
    conditions, and the trajopt goals. With ``files``, also that robustness.policy_checkpoint
    exists, is readable and holds a policy of this experiment's architecture.
    """
    from gps_idg.tasks import NavigationCostConfig, PegCostConfig

    task = config.task
    facts = env_facts(task.env)
    _check_conditions(facts, "task.train_conditions", task.train_conditions)
    _check_conditions(facts, "task.heldout_conditions", task.heldout_conditions)
    if isinstance(task.cost, PegCostConfig):
        require(facts.peg_cost, "task.cost", f"PegCostConfig is the peg-insertion cost; {task.env} needs "
                                             "a NavigationCostConfig")
    elif isinstance(task.cost, NavigationCostConfig):
        require(facts.goal, "task.cost", f"NavigationCostConfig needs a task with a goal; {task.env} needs "
                                         "a PegCostConfig")
        _check_size("task.cost.control_weights", task.cost.control_weights, facts.dU, f"dU of {task.env}")
    require(not task.goal_in_observation or facts.goal, "task.goal_in_observation",
            f"{task.env} has no goal to observe")
    gps = config.gps
    if gps is not None:
        if gps.init_mode == "lqr":
            require(facts.dX >= 2 * facts.dU, "gps.init_mode",
                    f"'lqr' needs dX >= 2 dU (joint positions and velocities); {task.env} has dX = "
                    f"{facts.dX}, dU = {facts.dU}: use 'gaussian'")
            _check_size("gps.init_gains", gps.init_gains, facts.dU, f"dU of {task.env}")
            if gps.init.init_acc is not None:
                _check_size("gps.init.init_acc", gps.init.init_acc, facts.dU, f"dU of {task.env}")
        if gps.algorithm == "mdgps_idg" and gps.game.penalty_weights:
            _check_size("gps.game.penalty_weights", gps.game.penalty_weights, facts.dV, f"dV of {task.env}")
    rob = config.robustness
    if rob is not None:
        require(bool(rob.policy_checkpoint) or (gps is not None and gps.algorithm != "traj_opt"),
                "robustness", "needs a network policy: a gps stage with algorithm 'mdgps' or 'mdgps_idg', "
                              "or robustness.policy_checkpoint")
        if rob.adversary.penalty_weights:
            _check_size("robustness.adversary.penalty_weights", rob.adversary.penalty_weights, facts.dV,
                        f"dV of {task.env}")
        if rob.adversary.disturbance_scale:
            _check_size("robustness.adversary.disturbance_scale", rob.adversary.disturbance_scale, facts.dV,
                        f"dV of {task.env}")
        require(rob.min_success <= len(task.train_conditions), "robustness.min_success",
                f"must be at most the number of training conditions ({len(task.train_conditions)}), "
                f"got {rob.min_success}")
        if files and rob.policy_checkpoint:
            _check_policy_checkpoint(config, facts)
    if config.trajopt is not None:
        _check_conditions(env_facts("youbot"), "trajopt.goals", config.trajopt.goals)


def _check_policy_checkpoint(config: ExperimentConfig, facts: EnvFacts) -> None:
    """robustness.policy_checkpoint exists, reads, and holds a policy this experiment can load."""
    from gps_idg.policies.neural import GaussianMLPPolicy
    from gps_idg.policies.neural_config import PolicyNetConfig

    field = "robustness.policy_checkpoint"
    given = config.robustness.policy_checkpoint
    path = Path(given)
    if path.is_dir():
        path = path / "checkpoint.pt"
        require(path.is_file(), field, f"{given} is a directory without checkpoint.pt")
    require(path.is_file(), field, f"{given}: no such file or run directory")
    try:
        state = checkpoint.read_state(path)
    except ConfigError as err:
        raise ConfigError(field, f"{err.field}: {err.problem}") from None
    policy = state.get("gps", {}).get("policy") if isinstance(state, dict) and isinstance(state.get("gps"), dict) else None
    require(isinstance(policy, dict), field, f"{path} holds no trained network policy (an mdgps checkpoint)")
    architecture = config.gps.policy if config.gps is not None else PolicyNetConfig()
    dO = facts.dX + (2 if config.task.goal_in_observation else 0)
    try:
        GaussianMLPPolicy(dO, facts.dU, architecture).load_state_dict(policy)
    except Exception as err:  # torch's shape and key checks
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        raise ConfigError(field, f"{path}: its policy does not fit this experiment "
                                 f"(gps.policy, task): {' '.join(lines[1:2] or lines[:1])[:200]}") from None


# ------------------------------------------------------------------------------ the run lock
# (here, not in gps_idg.run: `python -m gps_idg.run` runs that module as __main__, and a second
# copy of it would hold a registry of its own)

LOCK_FILE = ".lock"
"""The file in a run directory that a running process holds an exclusive flock on."""


_HELD: dict[str, list[int]] = {}  # real path of a run directory -> [lock fd, depth]


def acquire_run_lock(run_dir: str | Path) -> None:
    """Take the exclusive lock of `run_dir` (flock on its `.lock`, which records our pid), or raise
    a one-line `ConfigError` when another process holds it. Re-entrant within a process."""
    key = os.path.realpath(run_dir)
    if key in _HELD:
        _HELD[key][1] += 1
        return
    path = os.path.join(key, LOCK_FILE)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise ConfigError(str(run_dir), f"cannot open its lock file {LOCK_FILE}: {err.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        try:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        except OSError:
            holder = ""
        os.close(fd)
        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise ConfigError(str(run_dir), f"cannot lock it: {err.strerror}") from None
        who = f" (pid {holder})" if holder.isdigit() else ""
        raise ConfigError(str(run_dir), f"is in use by another process{who}: a run directory takes one "
                                        "process at a time; wait for it to end or stop it") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = [fd, 1]


def release_run_lock(run_dir: str | Path) -> None:
    """Give back one `acquire_run_lock` of `run_dir` (the lock goes with the last)."""
    key = os.path.realpath(run_dir)
    held = _HELD.get(key)
    if held is None:
        return
    held[1] -= 1
    if held[1] <= 0:
        del _HELD[key]
        os.close(held[0])


@contextlib.contextmanager
def run_lock(run_dir: str | Path):
    """Hold the run directory's exclusive lock inside the block (`acquire_run_lock`)."""
    acquire_run_lock(run_dir)
    try:
        yield
    finally:
        release_run_lock(run_dir)


def run_experiment(config: ExperimentConfig, run_dir: Path, resume: bool = False, progress: bool = True,
                   hparams: dict[str, Any] | None = None) -> dict:
    """Run every stage of `config` into `run_dir`; returns the results dict (also results.json).

    At the end the run logs its hyperparameters to TensorBoard (`Monitor.hparams`): the
    experiment name, the seed and `hparams` (the overridden fields, see `gps_idg.run`), beside
    its final metrics (`hparam_metrics`).

    The run holds the run directory's lock throughout (`run_lock`: a second process
    on the same directory is refused); a resumed run first deletes the temporary files of writes
    that an earlier, killed process left behind, and continues `timings.json`.
    """
    from gps_idg.monitor import Monitor
    from gps_idg.stages.gps import train_gps  # the loop: torch, scikit-learn, numba

    run_dir = Path(run_dir)
    with run_lock(run_dir):
        if resume:
            for stale in checkpoint.stale_temporaries(run_dir):  # left by a process killed mid-write
                stale.unlink(missing_ok=True)
        results_path = run_dir / "results.json"
        results: dict[str, Any] = {"experiment": config.name, "seed": config.seed}
        timings: dict[str, Any] = {}
        if resume and results_path.is_file():
            results = checkpoint.read_json(results_path)
        if resume and (run_dir / "timings.json").is_file():
            timings = checkpoint.read_json(run_dir / "timings.json")
        sessions = timings.setdefault("sessions", [])
        session = {"resumed": bool(resume), "workers": config.workers, "seconds": None}
        sessions.append(session)
        monitor = Monitor(run_dir / "tb")
        monitor.text("config", to_text_table(config))
        try:
            start = time.perf_counter()
            gps = None
            if config.gps is not None:
                gps = train_gps(config, run_dir, monitor, resume, progress, results, timings)
            if config.robustness is not None:
                results["robustness"] = run_sweep(config, gps, run_dir, monitor, resume, progress, timings)
            if config.trajopt is not None:
                results["trajopt"] = run_trajopt(config, run_dir, monitor, progress, timings)
            results["summary"] = summarise(results)
            session["seconds"] = time.perf_counter() - start
            timings["total"] = sum(s["seconds"] or 0.0 for s in sessions)
            checkpoint.atomic_write_json(results_path, results)
            checkpoint.atomic_write_json(run_dir / "timings.json", timings)
            monitor.hparams({"experiment": config.name, "seed": config.seed, **(hparams or {})},
                            hparam_metrics(results))
        finally:
            monitor.close()
    return results


def hparam_metrics(results: dict) -> dict[str, float | None]:
    """The final metrics logged beside a run's hyperparameters (tags `hparams/*`), where present."""
    from gps_idg.study_stats import censored_value

    out: dict[str, float | None] = {}
    final = results.get("gps", {}).get("final", {})
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration"):
        if key in final:
            out[f"hparams/{key}"] = final[key]
    if "cost_mean" in final:
        out["hparams/final_cost_mean"] = final["cost_mean"]
    rob = results.get("robustness")
    if rob:
        star, censored = censored_value(rob, "gamma_star", rob.get("gammas"), none_is_right=True)
        out["hparams/log10_gamma_star"] = None if star is None else float(np.log10(star))
        out["hparams/gamma_star_censored"] = {"none": 0, "left": -1, "right": 1}.get(censored)
        out["hparams/nominal_cost"] = rob.get("nominal_cost")
    return out


def summarise(results: dict) -> dict:
    """A few headline numbers of a run."""
    out: dict[str, Any] = {}
    final = results.get("gps", {}).get("final", {})
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration", "rejected_steps"):
        if key in final:
            out[f"gps_{key}"] = final[key]
    if results.get("trajopt", {}).get("summary"):
        out["trajopt"] = results["trajopt"]["summary"]
    rob = results.get("robustness")
    if rob:
        out["gamma_star"] = rob.get("gamma_star")
        out["gamma_star_censored"] = rob.get("gamma_star_censored")
        out["robustness_margin"] = rob.get("robustness_margin")
    return out
