"""Speed of a study: `--jobs 2` against `--jobs 1` on the same CI-sized runs, in one process.

Runs the same study twice, `python -m gps_idg.study experiments/peg_robust --seeds 0-3` with the
CI-sized settings of tests/test_study.py (4 runs: 2 GPS iterations at T = 20, then a 2-gamma
robustness sweep with 1 adversary iteration), once with one worker process and once with two,
each into a fresh study directory, and reports the wall time of each, the ratio jobs-1 / jobs-2,
and the CPU time (this process and its workers). One untimed run first fills the numba cache, so
neither timed study compiles.

Both studies count what a user waits for: spawning the workers (each imports torch, MuJoCo,
scikit-learn and numba's cached kernels, then pays its first run's warm-up), the runs, and the
final aggregation in this process (bootstrap intervals, the figure, the TensorBoard image). The
breakdown separates the runs (their own wall times, from status.json) from that fixed part, which
`--jobs` cannot shorten: with CI-sized runs of a few seconds it is comparable to the runs, which
bounds the ratio (Amdahl); `--set gps.iterations=6` (any `--set`, repeatable) makes the runs
longer. The two study.csv files must agree (but for the wall-time column): each run uses one
thread, so results do not depend on --jobs.

The target of issue 13 is a ratio of at least 1.8 on 2 cores; measure on an otherwise idle
machine (other processes on the cores lower the ratio).

    python benchmarks/bench_study.py [--seeds 0-3] [--set key=value ...] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = str(ROOT / "experiments" / "peg_robust")
SMALL = [
    "task.T=20",
    "task.heldout_conditions=(4,)",
    "gps.iterations=2",
    "gps.num_samples=3",
    "gps.sstep.iterations=150",
    "gps.dynamics.prior.max_clusters=4",
    "gps.policy_prior.gmm.max_clusters=4",
    "gps.video_every=0",
    "robustness.gammas=(1e-2, 1e2)",
    "robustness.adversary.iterations=1",
    "robustness.adversary.num_samples=2",
    "robustness.adversary.dynamics.prior.max_clusters=4",
]


def _cpu() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _study(out: Path, seeds: str, jobs: int, overrides: list[str]) -> tuple[float, float, int, list[float]]:
    """(wall s, CPU s, exit code, the runs' own wall times) of one study (its summary swallowed)."""
    from gps_idg import study

    sets = [a for o in overrides for a in ("--set", o)]
    cpu, tic = _cpu(), time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = study.main([EXPERIMENT, "--seeds", seeds, "--jobs", str(jobs), "--out", str(out), "--quiet", *sets])
    wall, cpu = time.perf_counter() - tic, _cpu() - cpu
    runs = [json.loads(p.read_text())["wall_time_s"] for p in sorted(out.glob("*/seed*/status.json"))]
    return wall, cpu, rc, runs


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("wall_time_s")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0-3", help="seeds of the timed studies (default 0-3: 4 runs)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="extra override on top of the CI-sized settings (repeatable)")
    parser.add_argument("--keep", default=None, help="keep the study directories under DIR")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    overrides = SMALL + args.overrides
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_study_"))
    base.mkdir(parents=True, exist_ok=True)
    try:
        print(f"study: {Path(EXPERIMENT).name} --seeds {args.seeds}, CI-sized"
              + (f" + {' '.join(args.overrides)}" if args.overrides else ""))
        print(f"cores: {os.cpu_count()}   load average before: {os.getloadavg()[0]:.2f} "
              "(other processes on the cores lower the ratio)")
        print("warm-up (numba cache, untimed) ...", flush=True)
        _study(base / "warmup", "100", 1, overrides)
        results = {}
        print()
        print("         wall (s)   CPU (s)   runs: n, mean wall (s)   outside the runs (s)")
        for jobs in (1, 2):
            wall, cpu, rc, runs = _study(base / f"jobs{jobs}", args.seeds, jobs, overrides)
            if rc != 0:
                print(f"error: the --jobs {jobs} study failed (exit {rc}); see {base / f'jobs{jobs}'}")
                return 1
            results[jobs] = (wall, cpu)
            outside = wall - sum(runs) / min(jobs, len(runs))
            print(f"--jobs {jobs}  {wall:8.1f}  {cpu:8.1f}   {len(runs):2d}, {sum(runs) / len(runs):6.2f}"
                  f"             {outside:6.1f}", flush=True)
        same = _rows(base / "jobs1" / "study.csv") == _rows(base / "jobs2" / "study.csv")
        ratio = results[1][0] / results[2][0]
        print()
        print(f"speed-up, wall time --jobs 1 / --jobs 2:  {ratio:.2f}x   "
              f"(target >= 1.8x on 2 idle cores: {'met' if ratio >= 1.8 else 'NOT met'})")
        print(f"CPU time --jobs 2 / --jobs 1:            {results[2][1] / results[1][1]:.2f}")
        print(f"load average after:                      {os.getloadavg()[0]:.2f}")
        print(f"study.csv identical (but wall time):     {same}")
        print("'outside the runs' = study wall - (sum of the runs' wall times) / jobs: worker start-up,")
        print("first-run warm-up and the final aggregation, which --jobs does not shorten.")
        return 0 if same else 1
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
