"""`python -m gps_idg.study EXPERIMENT_DIR [...] --seeds 0-9`: experiments over seeds, aggregated.

    python -m gps_idg.study experiments/peg_robust experiments/peg_robust_idg --seeds 0-9
        [--set key=value ...] [--out DIR] [--jobs N] [--ray [ADDRESS]] [--resume] [--report] [--quiet]

Every (experiment, seed) is an ordinary run directory, `OUT/<experiment name>/seed<N>/`, made by
the code path of `python -m gps_idg.run` (`resolve_config`, `prepare_run_dir`, `run_experiment`):
the same `config.json`, `results.json`, `tb/` and checkpoints, plus `status.json` (queued,
running, done or failed, the one-line error, the wall time) and `log.txt` (the run's output).
The runs go to local worker processes (`--jobs`, default the CPU count) or, with `--ray`, to Ray
tasks on a local instance (`--ray` alone) or an existing cluster (`--ray ADDRESS`). Each run uses
one thread, so results do not depend on `--jobs` or the backend, and `workers` defaults to 1
(parallelism is across runs; `--set workers=N` parallelises each run's gamma sweep as well).

The study directory `OUT` (default `studies/<name>+<name>...`) then holds:

- `study_spec.json`: the experiments, seeds and `--set` overrides (`--resume` reads it);
- `study.csv`: one row per run (`CSV_COLUMNS`; the wall time is the last column);
- `study.json`: per experiment the median, quartiles and bootstrap 95% interval of each metric,
  and the paired comparisons of experiments on common seeds (`gps_idg.study_stats`);
- `study.png` and `tb/` (the same figure in TensorBoard): learning curves, robustness curves,
  gamma* per experiment.

`--resume` keeps finished runs (their results.json carries the summary), resumes interrupted ones
from their checkpoints and retries failed ones. A failed run is recorded with its one-line error;
the others go on, and the exit code is 1. `--report` rebuilds the CSV, JSON and figures from the
run directories without running anything. Invalid input stops before anything is written, with
one line `error: ...` and exit code 2. docs/studies.md says how to read the aggregates.
"""

from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import os
import re
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from gps_idg.config import ConfigError
from gps_idg.errors import describe_error

__all__ = ["main", "parse_seeds", "run_one", "RunTask", "collect", "aggregate", "write_outputs",
           "CSV_COLUMNS", "METRICS"]

SPEC_FILE = "study_spec.json"
STATUS_FILE = "status.json"
LOG_FILE = "log.txt"
POLL_S = 1.0
"""How often the parent looks at the running runs' files for the progress bar (seconds)."""

CSV_COLUMNS = (
    "experiment", "seed", "status",
    "train_success_rate", "heldout_success_rate", "train_success_rate_noisy", "heldout_success_rate_noisy",
    "first_full_success_iteration", "local_success_rate", "final_best_of_last_three", "rejected_steps",
    "final_cost_mean", "nominal_cost",
    "gamma_star", "gamma_star_censored", "gamma_cost_double", "gamma_cost_double_censored", "tradeoff_area",
    "gammas_not_judged", "error", "wall_time_s",
)
"""Columns of study.csv. Everything but `wall_time_s` is a function of the configs and seeds."""

METRICS: dict[str, tuple[str, str]] = {
    "train_success_rate": ("plain", "final noiseless success rate on the training conditions"),
    "heldout_success_rate": ("plain", "final noiseless success rate on the held-out conditions"),
    "train_success_rate_noisy": ("plain", "final success rate over noisy rollouts, training conditions"),
    "heldout_success_rate_noisy": ("plain", "final success rate over noisy rollouts, held-out conditions"),
    "first_full_success_iteration": ("censored", "first iteration with every training condition "
                                     "succeeding; right-censored at the last iteration when never"),
    "local_success_rate": ("plain", "final noiseless success rate of the local controllers (mdgps: "
                           "the network's teachers)"),
    "final_best_of_last_three": ("plain", "1 if the final training success is the best of the last three "
                                 "evaluated iterations, else 0"),
    "rejected_steps": ("plain", "condition-steps the guarded step rejected over the run"),
    "final_cost_mean": ("plain", "mean sample cost of the last evaluated GPS iteration"),
    "nominal_cost": ("plain", "policy cost without disturbance (robustness stage)"),
    "gamma_star": ("censored_log", "gamma* of the robustness sweep, on log10; left-censored when every "
                   "gamma passes, right-censored when the largest fails"),
    "gamma_cost_double": ("censored_log", "gamma at which the policy cost under attack doubles, on log10"),
    "tradeoff_area": ("plain", "area of the performance-robustness tradeoff curve"),
}
"""The aggregated metrics: kind (plain, censored, censored on log10) and meaning."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m gps_idg.study", description=__doc__.split("\n")[0])
    parser.add_argument("experiments", nargs="*", metavar="EXPERIMENT_DIR",
                        help="experiment directories holding config.py")
    parser.add_argument("--seeds", default=None, help="seeds: N, A-B (inclusive) or a comma-separated list")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field of every experiment (repeatable)")
    parser.add_argument("--out", default=None, help="study directory (default: studies/<name>+<name>...)")
    parser.add_argument("--jobs", type=int, default=None, help="runs at once (default: the CPU count)")
    parser.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="run each run as a Ray task: a local instance, or the cluster at ADDRESS")
    parser.add_argument("--resume", action="store_true",
                        help="keep finished runs, resume interrupted ones, retry failed ones")
    parser.add_argument("--report", action="store_true", help="only re-aggregate an existing study")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def parse_seeds(text: str) -> list[int]:
    """`0-9`, `3`, `0,2,5-7` -> sorted unique seeds; ConfigError on anything else."""
    seeds: set[int] = set()
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None:
            raise ConfigError("--seeds", f"expected N, A-B or a comma-separated list of them, got {text!r}")
        a = int(m[1])
        b = int(m[2]) if m[2] is not None else a
        if b < a:
            raise ConfigError("--seeds", f"the range {part.strip()!r} runs backwards (A-B needs A <= B)")
        seeds.update(range(a, b + 1))
    return sorted(seeds)


# --------------------------------------------------------------------------------------------
# One run (in a worker process or a Ray task)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    """What a worker needs to run one (experiment, seed)."""

    experiment: str
    """Experiment name (the run directory's parent)."""
    seed: int
    """The run's seed."""
    run_dir: str
    """Absolute path of the run directory (config.json already written)."""
    config: Any
    """The resolved (or saved, when resuming) experiment config."""
    resume: bool
    """Continue from the run directory's checkpoint and results."""
    hparams: dict = field(default_factory=dict)
    """Overridden fields and their values, logged as TensorBoard hyperparameters."""


def write_status(run_dir: Path, status: dict) -> None:
    from gps_idg import checkpoint

    checkpoint.atomic_write_json(Path(run_dir) / STATUS_FILE, status)


def read_status(run_dir: Path) -> dict:
    try:
        return json.loads((Path(run_dir) / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return {}


_LIMITS: Any = None


def _one_thread() -> None:
    """One BLAS / OpenMP / torch thread in this process (results independent of the backend)."""
    global _LIMITS
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    if _LIMITS is None:
        _LIMITS = threadpool_limits(limits=1)


@contextmanager
def _output_to(path: Path):
    """Send this process's stdout and stderr (file descriptors 1 and 2) to `path` (appending)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "a") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def run_one(task: RunTask) -> dict:
    """Run one (experiment, seed) into its run directory; returns (and writes) its status.

    Never raises for a failing run: the status says "failed" with the one-line error, and the
    traceback goes to the run's log.txt.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    _one_thread()
    run_dir = Path(task.run_dir)
    write_status(run_dir, {"status": "running"})
    with _output_to(run_dir / LOG_FILE):
        tic = time.perf_counter()
        try:
            from gps_idg.experiment import run_experiment  # imported once per worker process

            tic = time.perf_counter()
            run_experiment(task.config, run_dir, resume=task.resume, progress=False, hparams=task.hparams)
            status = {"status": "done"}
        except Exception as err:  # a failing run is recorded; the study goes on
            traceback.print_exc()
            status = {"status": "failed", "error": describe_error(err, 400)}
    status["wall_time_s"] = time.perf_counter() - tic
    write_status(run_dir, status)
    return status


# --------------------------------------------------------------------------------------------
# Planning: everything is validated before anything is written
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """A study: where, which runs, which of them to run."""

    out: Path
    """The study directory."""
    experiments: list
    """(name, absolute experiment directory) in order."""
    seeds: list
    """Seeds, sorted."""
    overrides: list
    """The `--set` overrides applied to every experiment."""
    tasks: list
    """RunTask of every run still to run (with its config; fresh run directories not yet made)."""
    total: int
    """Number of runs in the study."""


def _default_out(names: list[str]) -> Path:
    return Path("studies") / "+".join(names)


def _read_spec(out: Path) -> dict | None:
    try:
        return json.loads((out / SPEC_FILE).read_text())
    except (OSError, ValueError):
        return None


def _is_done(run_dir: Path) -> bool:
    try:
        return "summary" in json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        return False


def _check_ray_address(address: str) -> None:
    if address in ("local", "auto") or address.startswith("ray://") or re.fullmatch(r"[\w.\-]+:\d+", address):
        return
    raise ConfigError("--ray", f"{address!r} is not a Ray address (HOST:PORT, ray://HOST:PORT or auto); "
                      "write --ray after the experiment directories, or --ray=ADDRESS")


def make_plan(args: argparse.Namespace) -> Plan:
    """Validate the command line against the experiments and the study directory (no writes)."""
    from gps_idg.run import prepare_run_dir, resolve_config

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {args.jobs}")
    if args.ray is not None:
        _check_ray_address(args.ray)
    seeds = parse_seeds(args.seeds) if args.seeds is not None else []
    names_given = []
    paths = []
    for exp in args.experiments:
        path = Path(exp).resolve()
        if not (path / "config.py").is_file():
            raise ConfigError("experiment", f"no config.py in {exp}")
        paths.append(path)
    configs0 = {}
    for path in paths:
        try:
            configs0[path] = resolve_config(str(path), None, list(args.overrides), workers=1)
        except ConfigError as err:
            raise ConfigError(f"{path.name}: {err.field}", err.problem) from None
        names_given.append(configs0[path].name)
    if args.out is None and not names_given:
        raise ConfigError("--out", "give the study directory (--out) or its experiment directories")
    # The study directory and what it already holds.
    out = Path(args.out) if args.out is not None else _default_out(names_given)
    spec = _read_spec(out)
    existing = spec is not None or any(out.glob("*/seed*/config.json"))
    if args.report:
        if not existing:
            raise ConfigError("--report", f"{out} holds no study")
        return Plan(out, [], [], [], [], 0)
    overrides = list(args.overrides)
    if existing and not args.resume:
        raise ConfigError("--out", f"{out} already holds a study; use --resume or another --out")
    experiments: list[tuple[str, Path]] = []
    if spec is not None:
        if overrides and sorted(overrides) != sorted(spec["overrides"]):
            raise ConfigError("--set", f"the study in {out} was made with --set {spec['overrides']}; "
                              "a resumed study keeps them (start another --out to change them)")
        overrides = list(spec["overrides"])
        experiments = [(e["name"], Path(e["path"])) for e in spec["experiments"]]
        seeds = sorted(set(seeds) | set(spec["seeds"]))
    for path in paths:
        if path not in [p for _, p in experiments]:
            experiments.append((configs0[path].name, path))
    if not experiments:
        raise ConfigError("experiment", "give at least one experiment directory")
    if not seeds:
        raise ConfigError("--seeds", "required, e.g. --seeds 0-9")
    names = [n for n, _ in experiments]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError("experiment", f"two experiments are named {dup[0]!r} (their runs would share a directory)")
    tasks = []
    for name, path in experiments:
        for seed in seeds:
            run_dir = (out / name / f"seed{seed}").resolve()
            try:
                config = resolve_config(str(path), seed, overrides, workers=1)
                if (run_dir / "config.json").is_file():
                    if _is_done(run_dir):
                        continue
                    config, _, _ = prepare_run_dir(config, str(run_dir), resume=True, changed=True)
                    tasks.append(RunTask(name, seed, str(run_dir), config, resume=True))
                else:
                    tasks.append(RunTask(name, seed, str(run_dir), config, resume=False))
            except ConfigError as err:
                raise ConfigError(f"{name}/seed{seed}: {err.field}", err.problem) from None
    return Plan(out, [(n, str(p)) for n, p in experiments], seeds, overrides, tasks,
                len(experiments) * len(seeds))


def _prepare(plan: Plan) -> list[RunTask]:
    """Write the spec and the fresh run directories; the tasks with their hyperparameters."""
    from gps_idg import checkpoint
    from gps_idg.run import hparams_of, prepare_run_dir, record_overrides

    plan.out.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write_json(plan.out / SPEC_FILE, {
        "experiments": [{"name": n, "path": p} for n, p in plan.experiments],
        "seeds": plan.seeds, "overrides": plan.overrides})
    tasks = []
    for task in plan.tasks:
        if not task.resume:
            prepare_run_dir(task.config, task.run_dir, resume=False)
        keys = record_overrides(Path(task.run_dir), plan.overrides)
        write_status(Path(task.run_dir), {"status": "queued"})
        tasks.append(RunTask(task.experiment, task.seed, task.run_dir, task.config, task.resume,
                             hparams_of(task.config, keys)))
    return tasks


# --------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------


def _stage(task: RunTask) -> str | None:
    """The stage a running run is in, read from its files (None unless it is running)."""
    run_dir = Path(task.run_dir)
    if read_status(run_dir).get("status") != "running":
        return None
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        results = {}
    config = task.config
    if getattr(config, "gps", None) is not None:
        k = len(results.get("gps", {}).get("iterations", []))
        if k < config.gps.iterations:
            return f"gps {k}/{config.gps.iterations}"
    if getattr(config, "robustness", None) is not None and "robustness" not in results:
        return "robustness"
    if getattr(config, "trajopt", None) is not None and "trajopt" not in results:
        return "trajopt"
    return "finishing"


def _failed_status(task: RunTask, err: BaseException | str) -> dict:
    status = {"status": "failed", "error": err if isinstance(err, str) else describe_error(err, 400)}
    write_status(Path(task.run_dir), status)
    return status


def _work(payload: Any) -> Any:
    """A local worker's task: a `RunTask` (`run_one`) or a callable (the study's aggregation)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ.setdefault("MUJOCO_GL", "egl")
    return run_one(payload) if isinstance(payload, RunTask) else payload()


def _run_local(tasks: list[RunTask], jobs: int, on_done: Callable, on_poll: Callable,
               final: Callable | None = None):
    """Run `tasks` on local spawn workers (`workers.Pool`: they die with the study, and a run
    whose worker dies costs only that run); then `final()` on one of them (None if no `final`).

    `final` (the study's aggregation) runs in a worker because the workers have already imported
    torch, scipy and matplotlib: done in this process it would pay those imports again, seconds
    that `--jobs` cannot shorten.
    """
    from gps_idg.workers import Pool

    with Pool(_work, min(jobs, len(tasks))) as pool:
        for i, outcome in pool.map(tasks, poll_s=POLL_S, on_wait=on_poll):
            if outcome.ok:
                status = outcome.value
            else:  # run_one records a failing run itself: this is a worker that died
                status = _failed_status(tasks[i], outcome.error)
            on_done(tasks[i], status)
            on_poll()
        if final is None:
            return None
        ((_, outcome),) = list(pool.map([final]))
    if outcome.ok:
        return outcome.value
    return final()  # its worker died (the error repeats here, with a traceback, if it is real)


def _run_ray(tasks: list[RunTask], jobs: int, address: str, on_done: Callable, on_poll: Callable) -> None:
    import logging

    try:
        import ray
    except ImportError:
        raise ConfigError("--ray", 'needs Ray: pip install -e ".[ray]"') from None
    env = {"env_vars": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}}
    kwargs = dict(runtime_env=env, log_to_driver=False, logging_level=logging.WARNING)
    if address == "local":
        ray.init(address="local", num_cpus=jobs, include_dashboard=False, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_one)
        refs = {remote.remote(t): t for t in tasks}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
            for ref in done:
                try:
                    status = ray.get(ref)
                except Exception as err:  # the task's worker died
                    status = _failed_status(refs[ref], err)
                on_done(refs[ref], status)
            on_poll()
    finally:
        ray.shutdown()


def execute(tasks: list[RunTask], total: int, jobs: int, ray_address: str | None, progress: bool,
            final: Callable | None = None):
    """Run `tasks` with a progress bar over the study's runs (and the running runs' stages), then
    `final()` (locally: in a worker process, see `_run_local`); returns what `final` returned."""
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=total - len(tasks), desc="study", unit="run", disable=not progress,
               dynamic_ncols=True, file=sys.stderr)
    running = list(tasks)
    last = [0.0]

    def on_done(task: RunTask, status: dict) -> None:
        running.remove(task)
        bar.update(1)
        if status.get("status") != "done":
            bar.write(f"{task.experiment}/seed{task.seed} failed: {status.get('error')}")

    def on_poll() -> None:
        if not progress or time.monotonic() - last[0] < 2 * POLL_S:
            return
        last[0] = time.monotonic()
        stages = [(t, _stage(t)) for t in running]
        bar.set_postfix_str("; ".join(f"{t.experiment}/seed{t.seed}: {s}" for t, s in stages if s))

    try:
        if ray_address is None:
            return _run_local(tasks, jobs, on_done, on_poll, final)
        _run_ray(tasks, jobs, ray_address, on_done, on_poll)
    finally:
        bar.close()
    return final() if final is not None else None


# --------------------------------------------------------------------------------------------
# Collecting and aggregating
# --------------------------------------------------------------------------------------------


def _record(name: str, seed: int, run_dir: Path) -> dict:
    """The row of one run (CSV_COLUMNS) plus what the figures need (keys starting with _)."""
    from gps_idg.study_stats import censored_value

    status = read_status(run_dir)
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, ValueError):
        results = {}
    row: dict[str, Any] = {k: None for k in CSV_COLUMNS}
    row.update(experiment=name, seed=seed, wall_time_s=status.get("wall_time_s"))
    if "summary" in results:
        row["status"] = "done"
    elif status.get("status") == "failed":
        row.update(status="failed", error=status.get("error"))
    else:
        row["status"] = "incomplete"
    row["_censoring"] = {}
    gps = results.get("gps") or {}
    final = gps.get("final") or {}
    for key in ("train_success_rate", "heldout_success_rate", "train_success_rate_noisy",
                "heldout_success_rate_noisy", "first_full_success_iteration"):
        row[key] = final.get(key)
    row["final_cost_mean"] = final.get("cost_mean")
    row["rejected_steps"] = final.get("rejected_steps")
    iterations = gps.get("iterations") or []
    evaluated = [h for h in iterations if h.get("train_success")]
    if final and evaluated:
        counts = [sum(h["train_success"]) for h in evaluated]
        row["final_best_of_last_three"] = int(counts[-1] >= max(counts[-3:]))
        local = evaluated[-1].get("local_success")
        row["local_success_rate"] = float(sum(local) / len(local)) if local else None
    if final and row["first_full_success_iteration"] is None and iterations:
        # Never reached: the true iteration is after the last one.
        row["_censoring"]["first_full_success_iteration"] = ("right", float(len(iterations) - 1))
    elif row["first_full_success_iteration"] is not None:
        row["_censoring"]["first_full_success_iteration"] = ("none", float(row["first_full_success_iteration"]))
    rob = results.get("robustness") or {}
    gammas = rob.get("gammas")
    if rob:
        row["nominal_cost"] = rob.get("nominal_cost")
        row["tradeoff_area"] = rob.get("tradeoff_area")
        if "gammas_not_judged" in rob:  # (older results.json: every gamma was judged or the sweep failed)
            row["gammas_not_judged"] = len(rob["gammas_not_judged"])
        for key, legacy in (("gamma_star", True), ("gamma_cost_double", False)):
            value, censoring = censored_value(rob, key, gammas, none_is_right=legacy)
            row[key], row[f"{key}_censored"] = value, censoring
            if value is not None:
                row["_censoring"][key] = (censoring, value)
    row["_curves"] = {
        "iteration": [h.get("iteration", i) for i, h in enumerate(iterations)],
        "train_success": [float(sum(h["train_success"]) / len(h["train_success"]))
                          if h.get("train_success") else None for h in iterations],
        "cost_mean": [h.get("cost_mean") for h in iterations],
    }
    per_gamma = rob.get("per_gamma") or []
    row["_robustness"] = {
        "gamma": [r["gamma"] for r in per_gamma],
        "policy_cost": [r.get("policy_cost") for r in per_gamma],
        "success_rate": [r.get("success_rate") for r in per_gamma],
    }
    return row


def collect(out: Path) -> tuple[list[dict], dict]:
    """The records of every run of the study in `out` (spec order), and the spec."""
    spec = _read_spec(out)
    if spec is None:  # a study directory without its spec: every run directory found
        found: dict[str, set[int]] = {}
        for cfg in sorted(out.glob("*/seed*/config.json")):
            found.setdefault(cfg.parent.parent.name, set()).add(int(cfg.parent.name[4:]))
        spec = {"experiments": [{"name": n, "path": ""} for n in found],
                "seeds": sorted(set().union(*found.values())) if found else [], "overrides": []}
    records = []
    for exp in spec["experiments"]:
        for seed in spec["seeds"]:
            run_dir = out / exp["name"] / f"seed{seed}"
            if run_dir.is_dir():
                records.append(_record(exp["name"], seed, run_dir))
    return records, spec


def _metric_values(rows: list[dict], metric: str) -> tuple[list, list]:
    kind = METRICS[metric][0]
    if kind == "plain":
        return [r[metric] for r in rows], [None] * len(rows)
    values, censoring = [], []
    for r in rows:
        c = r["_censoring"].get(metric)
        values.append(None if c is None else c[1])
        censoring.append(None if c is None else c[0])
    return values, censoring


def aggregate(records: list[dict], spec: dict) -> dict:
    """study.json: per-experiment summaries and paired comparisons (seeded, deterministic)."""
    from gps_idg import study_stats as st

    names = [e["name"] for e in spec["experiments"]]
    by_exp = {n: [r for r in records if r["experiment"] == n] for n in names}
    experiments = {}
    for name in names:
        rows = by_exp[name]
        done = [r for r in rows if r["status"] == "done"]
        metrics = {}
        for metric, (kind, _) in METRICS.items():
            values, censoring = _metric_values(done, metric)
            if all(v is None for v in values):
                continue
            if kind == "plain":
                metrics[metric] = st.summarise(values)
            else:
                metrics[metric] = st.summarise_censored(values, censoring, log=kind == "censored_log")
        experiments[name] = {
            "path": next((e["path"] for e in spec["experiments"] if e["name"] == name), ""),
            "seeds": [r["seed"] for r in rows],
            "n_runs": len(rows), "n_done": len(done),
            "n_failed": sum(r["status"] == "failed" for r in rows),
            "n_incomplete": sum(r["status"] == "incomplete" for r in rows),
            "metrics": metrics,
        }
    comparisons = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra = {r["seed"]: r for r in by_exp[a] if r["status"] == "done"}
            rb = {r["seed"]: r for r in by_exp[b] if r["status"] == "done"}
            seeds = sorted(set(ra) & set(rb))
            if not seeds:
                continue
            metrics = {}
            for metric, (kind, _) in METRICS.items():
                va, ca = _metric_values([ra[s] for s in seeds], metric)
                vb, cb = _metric_values([rb[s] for s in seeds], metric)
                if not any(x is not None and y is not None for x, y in zip(va, vb)):
                    continue
                if kind == "plain":
                    metrics[metric] = st.paired(va, vb)
                else:
                    metrics[metric] = st.paired_censored(va, ca, vb, cb, log=kind == "censored_log")
            comparisons.append({"a": a, "b": b, "difference": f"{b} - {a}", "seeds": seeds, "metrics": metrics})
    failed = [{"experiment": r["experiment"], "seed": r["seed"], "error": r["error"]}
              for r in records if r["status"] == "failed"]
    return {"experiment_names": names, "seeds": spec["seeds"], "overrides": spec["overrides"],
            "experiments": experiments,
            "comparisons": comparisons, "failed": failed,
            "metrics": {m: {"kind": k, "meaning": d} for m, (k, d) in METRICS.items()}}


def _csv_text(records: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in records:
        writer.writerow(["" if r[k] is None else r[k] for k in CSV_COLUMNS])
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _band(ax, x, matrix, label: str, color) -> None:
    import numpy as np
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(matrix, axis=0)
        lo, hi = np.nanpercentile(matrix, 25, axis=0), np.nanpercentile(matrix, 75, axis=0)
    ok = np.isfinite(med)
    if not ok.any():
        return
    x = np.asarray(x, dtype=float)
    ax.plot(x[ok], med[ok], "o-", color=color, label=f"{label} (n={matrix.shape[0]})", markersize=3)
    ax.fill_between(x[ok], lo[ok], hi[ok], color=color, alpha=0.25, linewidth=0)


def _matrix(rows: list[dict], source: str, key: str, xkey: str):
    """[seeds, x] values of a per-run curve over the union of x (NaN where a run lacks one)."""
    import numpy as np

    xs = sorted({x for r in rows for x in r[source][xkey]})
    m = np.full((len(rows), len(xs)), np.nan)
    for i, r in enumerate(rows):
        for x, v in zip(r[source][xkey], r[source][key]):
            if v is not None:
                m[i, xs.index(x)] = float(v)
    return xs, m


def plot_study(records: list[dict], names: list[str], stats: dict | None = None):
    """study.png: learning curves, robustness curves and gamma* per experiment (median and IQR)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    done = {n: [r for r in records if r["experiment"] == n and r["status"] == "done"] for n in names}
    (a_succ, a_cost, a_star), (a_pcost, a_psucc, a_final) = axes
    any_rob = False
    for i, name in enumerate(names):
        rows, color = done[name], colors[i % len(colors)]
        if not rows:
            continue
        xs, m = _matrix(rows, "_curves", "train_success", "iteration")
        _band(a_succ, xs, m, name, color)
        xs, m = _matrix(rows, "_curves", "cost_mean", "iteration")
        _band(a_cost, xs, m, name, color)
        if any(r["_robustness"]["gamma"] for r in rows):
            any_rob = True
            xs, m = _matrix(rows, "_robustness", "policy_cost", "gamma")
            _band(a_pcost, xs, m, name, color)
            xs, m = _matrix(rows, "_robustness", "success_rate", "gamma")
            _band(a_psucc, xs, m, name, color)
        offsets = np.linspace(-0.2, 0.2, len(rows)) if len(rows) > 1 else np.zeros(1)
        star = (stats or {}).get("experiments", {}).get(name, {}).get("metrics", {}).get("gamma_star")
        if star and star.get("median") is not None:
            dashed = star["median_censored"] != "none"
            a_star.hlines(star["median"], i - 0.3, i + 0.3, colors="black", linestyles="--" if dashed else "-",
                          zorder=4)
        for off, r in zip(offsets, rows):
            c = r["_censoring"].get("gamma_star")
            if c is not None:
                marker = {"none": "o", "right": "^", "left": "v"}[c[0]]
                a_star.scatter(i + off, c[1], marker=marker, color=color, edgecolor="black", zorder=3)
            for key, marker, dx in (("train_success_rate", "o", -0.15), ("heldout_success_rate", "s", 0.15)):
                if r[key] is not None:
                    a_final.scatter(i + dx + 0.3 * off, r[key], marker=marker, color=color, edgecolor="black",
                                    alpha=0.8, zorder=3)
    a_succ.set(title="training success (noiseless policy)", xlabel="GPS iteration", ylabel="success rate",
               ylim=(-0.05, 1.05))
    a_cost.set(title="mean sample cost", xlabel="GPS iteration", ylabel="cost_mean")
    if a_cost.lines and all(np.all(np.asarray(ln.get_ydata()) > 0) for ln in a_cost.lines):
        a_cost.set_yscale("log")
    for ax in (a_pcost, a_psucc):
        ax.set_xscale("log")
        if not any_rob:
            ax.text(0.5, 0.5, "no robustness stage", ha="center", va="center", transform=ax.transAxes)
    a_pcost.set(title="policy cost under attack", xlabel="gamma", ylabel="policy cost")
    if a_pcost.lines and all(np.all(np.asarray(ln.get_ydata()) > 0) for ln in a_pcost.lines):
        a_pcost.set_yscale("log")
    a_psucc.set(title="success under attack", xlabel="gamma", ylabel="success rate", ylim=(-0.05, 1.05))
    a_star.set(title="gamma* per seed (bar: median, dashed: a bound)", ylabel="gamma*")
    a_star.set_yscale("log")
    from matplotlib.lines import Line2D

    a_star.legend(handles=[Line2D([], [], marker=m, color="gray", linestyle="", label=t) for m, t in
                           (("o", "measured"), ("^", "above (largest gamma fails)"),
                            ("v", "at most (every gamma passes)"))], fontsize=7, loc="best")
    from matplotlib.ticker import MaxNLocator

    for ax in (a_succ, a_cost):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    a_final.set(title="final success per seed (o training, s held out)", ylabel="success rate", ylim=(-0.05, 1.05))
    for ax in (a_star, a_final):
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=15, fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.4)
    for ax in (a_succ, a_cost, a_pcost, a_psucc):
        if ax.lines:
            ax.legend(fontsize=7, loc="best")
    fig.suptitle("study: median over seeds, band = interquartile range")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------
# Outputs and the printed summary
# --------------------------------------------------------------------------------------------


def write_outputs(out: Path) -> tuple[list[dict], dict]:
    """study.csv, study.json, study.png and tb/ of the study in `out`; returns (records, aggregates)."""
    from gps_idg import checkpoint
    from gps_idg.media import save_figure
    from gps_idg.monitor import Monitor

    records, spec = collect(out)
    stats = aggregate(records, spec)
    checkpoint.atomic_write_text(out / "study.csv", _csv_text(records))
    checkpoint.atomic_write_json(out / "study.json", stats)
    names = [e["name"] for e in spec["experiments"]]
    fig = plot_study(records, names, stats)
    tb = out / "tb"
    for old in tb.glob("events.out.tfevents.*"):
        old.unlink()  # the figures of an earlier report
    monitor = Monitor(tb)
    save_figure(fig, out / "study.png", monitor, "study/summary")  # drawn once, for the file and TB
    monitor.close()
    return records, stats


def _fmt(summary: dict | None, key: str = "median") -> str:
    if not summary or summary.get(key) is None:
        return "-"
    v = summary[key]
    c = summary.get(f"{key}_censored", "none")
    text = f"{v:.3g}"
    return {"right": ">" + text, "left": "<=" + text}.get(c, text)


def _fmt_iqr(summary: dict | None) -> str:
    if not summary or summary.get("q25") is None:
        return ""
    return f" [{_fmt(summary, 'q25')}, {_fmt(summary, 'q75')}]"


def summary_table(stats: dict) -> str:
    """The printed summary: median [q25, q75] per experiment, then the paired comparisons."""
    cols = ("train_success_rate", "heldout_success_rate", "first_full_success_iteration", "gamma_star")
    lines = ["experiment | runs (done/failed/total) | " + " | ".join(cols)]
    for name in stats["experiment_names"]:
        e = stats["experiments"][name]
        cells = [f"{_fmt(e['metrics'].get(c))}{_fmt_iqr(e['metrics'].get(c))}" for c in cols]
        lines.append(f"{name} | {e['n_done']}/{e['n_failed']}/{e['n_runs']} | " + " | ".join(cells))
    for comp in stats["comparisons"]:
        for metric in ("train_success_rate", "gamma_star"):
            m = comp["metrics"].get(metric)
            if not m:
                continue
            unit = " decades" if m.get("scale") == "log10" else ""
            d = m["median_difference"]
            text = "-" if d is None else f"{d:+.3g}{unit}"
            if m.get("median_difference_censored") in ("left", "right"):
                text = {"right": ">", "left": "<="}[m["median_difference_censored"]] + text
            p = m["wilcoxon_p"]
            lines.append(f"{comp['difference']}: {metric} median difference {text} over {m['n_pairs']} seeds, "
                         f"Wilcoxon p = {'-' if p is None else f'{p:.3g}'}")
    for f in stats["failed"]:
        lines.append(f"failed: {f['experiment']}/seed{f['seed']}: {f['error']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        plan = make_plan(args)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    tasks: list[RunTask] = []
    if not args.report:
        if args.ray is not None:
            try:
                import ray  # noqa: F401
            except ImportError:
                print('error: --ray: needs Ray: pip install -e ".[ray]"', file=sys.stderr)
                return 2
        jobs = args.jobs or os.cpu_count() or 1
        tasks = _prepare(plan)
        where = ""
        if tasks:
            where = f" on Ray at {args.ray}" if args.ray else f", {min(jobs, len(tasks))} at a time"
        print(f"study directory: {plan.out} ({plan.total} runs, {len(tasks)} to run{where})", flush=True)
        if tasks:
            try:
                records, stats = execute(tasks, plan.total, jobs, args.ray, progress=not args.quiet,
                                         final=functools.partial(write_outputs, plan.out))
            except KeyboardInterrupt:
                print(f"interrupted: continue with --resume --out {plan.out}", file=sys.stderr)
                return 130
    if not tasks:
        records, stats = write_outputs(plan.out)
    print(summary_table(stats))
    print(f"wrote {plan.out / 'study.csv'}, study.json, study.png, tb/")
    return 1 if any(r["status"] != "done" for r in records) else 0


if __name__ == "__main__":
    from gps_idg.study import main as _main  # the importable module, so workers can unpickle its functions

    sys.exit(_main())
