"""`python -m gps_idg.study EXPERIMENT_DIR [...] --seeds 0-9`: experiments over seeds, aggregated.

    python -m gps_idg.study experiments/peg_robust experiments/peg_robust_idg --seeds 0-9
        [--set key=value ...] [--out DIR] [--jobs N] [--threads N] [--ray [ADDRESS]] [--resume]
        [--report] [--quiet]

Every (experiment, seed) is an ordinary run directory, `OUT/<experiment name>/seed<N>/`, made by
the code path of `python -m gps_idg.run` (`resolve_config`, `prepare_run_dir`, `run_experiment`):
the same `config.json`, `results.json`, `tb/` and checkpoints, plus `status.json` (queued,
running, done or failed, the one-line error, the wall time) and `log.txt` (the run's output).
The runs go to local worker processes (`--jobs`, default the CPU count) or, with `--ray`, to Ray
tasks on a local instance (`--ray` alone) or an existing cluster (`--ray ADDRESS`). Each run uses
one thread (`--threads N`: N BLAS / OpenMP / torch threads, the same for every run, kept in the
spec), so results do not depend on `--jobs` or the backend, and `workers` defaults to 1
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
import functools
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from gps_idg.config import ConfigError
from gps_idg.study_report import summary_table, write_outputs
from gps_idg.study_runs import SPEC_FILE, RunTask, execute, read_spec, write_status

__all__ = ["main", "parse_seeds", "make_plan", "Plan"]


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
    parser.add_argument("--threads", type=int, default=None,
                        help="BLAS / torch threads of each run (default 1; a resumed study keeps its own)")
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
    threads: int = 1
    """BLAS / torch threads of every run (`--threads`)."""


def _default_out(names: list[str]) -> Path:
    return Path("studies") / "+".join(names)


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
    spec = read_spec(out)
    existing = spec is not None or any(out.glob("*/seed*/config.json"))
    if args.report:
        if not existing:
            raise ConfigError("--report", f"{out} holds no study")
        return Plan(out, [], [], [], [], 0)
    overrides = list(args.overrides)
    threads = 1 if args.threads is None else int(args.threads)
    if threads < 1:
        raise ConfigError("--threads", f"must be >= 1, got {threads}")
    if existing and not args.resume:
        raise ConfigError("--out", f"{out} already holds a study; use --resume or another --out")
    experiments: list[tuple[str, Path]] = []
    if spec is not None:
        if overrides and sorted(overrides) != sorted(spec["overrides"]):
            raise ConfigError("--set", f"the study in {out} was made with --set {spec['overrides']}; "
                              "a resumed study keeps them (start another --out to change them)")
        overrides = list(spec["overrides"])
        kept = int(spec.get("threads", 1))
        if args.threads is not None and threads != kept:
            raise ConfigError("--threads", f"the study in {out} runs with --threads {kept}; a resumed "
                              "study keeps it (start another --out to change it)")
        threads = kept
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
                len(experiments) * len(seeds), threads)


def _prepare(plan: Plan) -> list[RunTask]:
    """Write the spec and the fresh run directories; the tasks with their hyperparameters."""
    from gps_idg import checkpoint
    from gps_idg.run import hparams_of, prepare_run_dir, record_overrides

    plan.out.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write_json(plan.out / SPEC_FILE, {
        "experiments": [{"name": n, "path": p} for n, p in plan.experiments],
        "seeds": plan.seeds, "overrides": plan.overrides, "threads": plan.threads})
    tasks = []
    for task in plan.tasks:
        if not task.resume:
            prepare_run_dir(task.config, task.run_dir, resume=False)
        keys = record_overrides(Path(task.run_dir), plan.overrides)
        write_status(Path(task.run_dir), {"status": "queued"})
        tasks.append(RunTask(task.experiment, task.seed, task.run_dir, task.config, task.resume,
                             hparams_of(task.config, keys), plan.threads))
    return tasks


def main(argv: list[str] | None = None) -> int:
    """The command (module docstring); returns its exit code: 0, 1 when a run failed or is
    unfinished, 2 on invalid input, 130 when interrupted."""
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
                                         final=(functools.partial(write_outputs, plan.out, "tables"),
                                                functools.partial(write_outputs, plan.out, "figure")))
            except KeyboardInterrupt:
                print(f"interrupted: continue with --resume --out {plan.out}", file=sys.stderr)
                return 130
    if not tasks:
        records, stats = write_outputs(plan.out)
    print(summary_table(stats))
    print(f"wrote {plan.out / 'study.csv'}, study.json, study.png, tb/")
    return 1 if any(r["status"] != "done" for r in records) else 0


if __name__ == "__main__":
    sys.exit(main())
