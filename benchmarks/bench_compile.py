"""What a fresh install pays to compile the numba kernels: CI-sized runs from a clean cache.

Runs a CI-sized experiment (one GPS iteration and a one-gamma sweep, tests/ci_settings.py) twice
in fresh processes with the same, initially empty `NUMBA_CACHE_DIR`: the first run compiles
every kernel it uses, the second loads them from the cache. The difference is the compile cost
a first run pays (issue target: at most 10 s on a quiet machine), printed in wall and CPU time
(children's rusage) for the main job's kind of run (`peg_robust`: the LQR kernels and the S-step's) and for robust GPS
(`peg_robust_idg`: the game kernels as well).

The install commands (README, `.ci/run`) then run `python -m gps_idg.maths.kernels`, which
compiles all five kernels at once in two processes: the second table times that step on a clean
cache and then the first run after it, against a warm run; its last column is what the first run
after such an install still pays to compile (the issue's goal: at most 10 s).

    python benchmarks/bench_compile.py [--only peg_robust]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ci_settings import CI_GPS, CI_SWEEP, sets  # noqa: E402

SMALL = {**CI_GPS, **CI_SWEEP, "gps.iterations": 1, "robustness.gammas": (1.0,)}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _env(cache: Path) -> dict:
    return {**os.environ, "NUMBA_CACHE_DIR": str(cache), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _timed(cmd: list[str], cache: Path, what: str) -> tuple[float, float]:
    """(wall s, CPU s) of `cmd` in a fresh process using `cache`; exits with `what` failed."""
    cpu, tic = _children_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(cache), capture_output=True, text=True)
    wall, cpu = time.perf_counter() - tic, _children_cpu() - cpu
    if proc.returncode != 0:
        raise SystemExit(f"{what} failed: {proc.stderr.strip().splitlines()[-1:]}")
    return wall, cpu


def timed_install_compile(cache: Path) -> tuple[float, float]:
    """(wall s, CPU s) of `python -m gps_idg.maths.kernels` (the install step) using `cache`."""
    return _timed([sys.executable, "-m", "gps_idg.maths.kernels", "--quiet"], cache, "kernel compilation")


def timed_run(experiment: str, cache: Path, out: Path) -> tuple[float, float]:
    """(wall s, CPU s) of one CI-sized `gps_idg.run` in a fresh process using `cache`."""
    cmd = [sys.executable, "-m", "gps_idg.run", str(ROOT / "experiments" / experiment), "--quiet",
           "--workers", "1", "--logdir", str(out), *sets(SMALL)]
    return _timed(cmd, cache, experiment)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="+", default=["peg_robust", "peg_robust_idg"])
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_compile_"))
    try:
        print(f"cores: {os.cpu_count()}   load average before: {os.getloadavg()[0]:.2f}")
        print("without the install step (each kernel compiles on first use):")
        print("experiment         cold wall / CPU (s)   warm wall / CPU (s)   compile wall / CPU (s)")
        warm = {}
        for name in args.only:
            cache = work / f"cache_{name}"
            cold = timed_run(name, cache, work / f"{name}_cold")
            warm[name] = timed_run(name, cache, work / f"{name}_warm")
            w = warm[name]
            print(f"{name:18s} {cold[0]:8.1f} / {cold[1]:5.1f}      {w[0]:8.1f} / {w[1]:5.1f}"
                  f"       {cold[0] - w[0]:8.1f} / {cold[1] - w[1]:5.1f}", flush=True)
        cache = work / "cache_installed"
        install = timed_install_compile(cache)
        print(f"\ninstall step `python -m gps_idg.maths.kernels` on a clean cache: "
              f"{install[0]:.1f} s wall / {install[1]:.1f} s CPU (all five kernels)")
        print("experiment         first run after it wall / CPU (s)   still compiling wall / CPU (s)")
        for name in args.only:
            first = timed_run(name, cache, work / f"{name}_installed")
            w = warm[name]
            print(f"{name:18s} {first[0]:8.1f} / {first[1]:5.1f}                  "
                  f"{first[0] - w[0]:8.1f} / {first[1] - w[1]:5.1f}   (goal: <= 10 s)", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
