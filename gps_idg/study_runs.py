"""The runs of a study: one (experiment, seed) in its run directory, and the backends that run them.

`run_one(RunTask)` runs one run with the code path of `python -m gps_idg.run` (one thread, its
output in the run's `log.txt`, its state in `status.json`); `execute` runs a study's tasks on
local spawn workers (`gps_idg.workers.Pool`) or as Ray tasks, with a progress bar over the
study's runs. `study_spec.json` (`read_spec`) and `status.json` (`read_status`) are the study
directory's own files; `gps_idg.study` is the command line, `gps_idg.study_report` the outputs.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from gps_idg.config import ConfigError
from gps_idg.errors import describe_error

__all__ = ["RunTask", "run_one", "execute", "read_spec", "read_status", "write_status", "SPEC_FILE",
           "STATUS_FILE", "LOG_FILE"]

SPEC_FILE = "study_spec.json"
STATUS_FILE = "status.json"
LOG_FILE = "log.txt"
POLL_S = 1.0
"""How often the parent looks at the running runs' files for the progress bar (seconds)."""


def read_spec(out: Path) -> dict | None:
    """The study's `study_spec.json` in the study directory `out` (None when missing or unreadable)."""
    try:
        return json.loads((out / SPEC_FILE).read_text())
    except (OSError, ValueError):
        return None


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
    threads: int = 1
    """BLAS / OpenMP / torch threads of the run (the study's `--threads`)."""


def write_status(run_dir: Path, status: dict) -> None:
    """Atomically write a run's `status.json`."""
    from gps_idg import checkpoint

    checkpoint.atomic_write_json(Path(run_dir) / STATUS_FILE, status)


def read_status(run_dir: Path) -> dict:
    """A run's `status.json` ({} when missing or unreadable)."""
    try:
        return json.loads((Path(run_dir) / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return {}


_LIMITS: Any = None


def _set_threads(n: int) -> None:
    """n BLAS / OpenMP / torch threads in this process from now on (the same for every run of a
    study, whichever backend or worker runs it)."""
    global _LIMITS
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    if _LIMITS is None or _LIMITS[0] != n:
        _LIMITS = (n, threadpool_limits(limits=n))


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
    _set_threads(task.threads)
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
    import torch
    from threadpoolctl import threadpool_info

    status["threads"] = {"torch": torch.get_num_threads(),
                         "blas": max((i["num_threads"] for i in threadpool_info()), default=1)}
    write_status(run_dir, status)
    return status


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
               final: Sequence[Callable] = ()):
    """Run `tasks` on local spawn workers (`workers.Pool`: they die with the study, and a run
    whose worker dies costs only that run); then the `final` parts on them, at once where there
    are two workers; returns what the first part returned (None without `final`).

    `final` (the study's aggregation: the tables and the figure) runs in the workers because they
    have already imported torch, scipy and matplotlib: done in this process it would pay those
    imports again, seconds that `--jobs` cannot shorten; split in two parts, two workers halve it.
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
        outcomes = dict(pool.map(list(final)))
    # a part whose worker died runs here (its error repeats, with a traceback, if it is real)
    values = [outcomes[i].value if outcomes[i].ok else part() for i, part in enumerate(final)]
    return values[0] if values else None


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
            final: Sequence[Callable] = ()):
    """Run `tasks` with a progress bar over the study's runs (and the running runs' stages), then
    each of the `final` parts (locally: in the worker processes, see `_run_local`); returns what
    the first part returned."""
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
    values = [part() for part in final]
    return values[0] if values else None
