"""Do two versions of the code give the same numbers? CI-sized runs of every experiment, compared.

A structural change (moving modules, splitting functions, renaming) must change no number. This
script runs every experiment under `experiments/` with CI-sized settings (those of tests/: a few
GPS iterations, a two-gamma sweep, a short youBot trajopt) in two versions of the code and
compares each run's results.json byte for byte (results.json holds no wall times: those are in
timings.json).

    python benchmarks/same_results.py                       # HEAD against the working tree
    python benchmarks/same_results.py --base HEAD~3 --head HEAD
    python benchmarks/same_results.py --only peg_mdgps youbot_idg
    python benchmarks/same_results.py --base 4f0dca6 --cache /tmp/same_results_cache

With `--cache DIR` the base's results.json files are kept under DIR/<commit>/ and reused by later
calls with the same base commit (several checks against one base then run the base once).

A version is a git revision (exported with `git archive`) or `WORKTREE` (this checkout as it is,
uncommitted changes included). Each run is `python -m gps_idg.run` in its own process with that
version first on the path and one thread (BLAS, torch), so the comparison does not depend on the
machine's load. Exit code 0 when every results.json is identical, 1 otherwise (the differing
top-level keys are printed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ci_settings import CI_GPS, CI_SWEEP, sets  # noqa: E402

YOUBOT_GPS = {"task.T": 40, "task.heldout_conditions": (4, 5), "gps.iterations": 2, "gps.num_samples": 3,
              "gps.sstep.iterations": 150, "gps.dynamics.prior.max_clusters": 4,
              "gps.policy_prior.gmm.max_clusters": 4, "gps.video_every": 0}
"""The youBot GPS runs: the peg's CI settings but a 40-step horizon (the goals are 2.1 m away)."""

TRAJOPT = {"trajopt.T": 20, "trajopt.gammas": (3.0,), "trajopt.goals": (0,), "trajopt.max_iter": 4,
           "trajopt.render": False, "trajopt.random_seeds": 1}
"""A short youBot iLQG / iDG run (one goal, one gamma, four iterations, no video)."""


def ci_overrides(experiment: Path) -> list[str]:
    """The CI-sized `--set` arguments for the stages this experiment has."""
    from gps_idg.config import load_experiment

    config = load_experiment(experiment)
    parts: list[dict] = []
    if config.gps is not None:
        parts.append(YOUBOT_GPS if config.task.env == "youbot" else CI_GPS)
    if config.robustness is not None:
        parts.append(CI_SWEEP)
    if config.trajopt is not None:
        parts.append(TRAJOPT)
    return sets(*parts)


def export(version: str, into: Path) -> Path:
    """The code of `version` (a git revision or WORKTREE) in a fresh directory under `into`."""
    target = into / version.replace("/", "_").replace("~", "-")
    target.mkdir(parents=True)
    if version == "WORKTREE":
        files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                               cwd=ROOT, check=True, capture_output=True).stdout.split(b"\0")
        for name in filter(None, (f.decode() for f in files)):
            src = ROOT / name
            if src.is_file():
                (target / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, target / name)
    else:
        archive = subprocess.run(["git", "archive", version], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(target)], input=archive, check=True)
    return target


def run(code: Path, experiment: str, overrides: list[str], out: Path) -> tuple[int, str]:
    """Run one CI-sized experiment with `code` first on the path; (exit code, last lines of output)."""
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "gps_idg.run", str(code / "experiments" / experiment), "--quiet",
           "--workers", "1", "--logdir", str(out), *overrides]
    proc = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True)
    return proc.returncode, "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-3:])


def differing_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The paths (to depth 2) at which two results dicts differ."""
    keys = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict) and not prefix:
                keys += differing_keys(a[k], b[k], f"{k}.")
            else:
                keys.append(prefix + k)
    return keys


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", default="HEAD", help="the reference version (default HEAD)")
    parser.add_argument("--head", default="WORKTREE", help="the version to check (default WORKTREE)")
    parser.add_argument("--only", nargs="+", default=None, help="these experiments only")
    parser.add_argument("--cache", type=Path, default=None,
                        help="keep and reuse the base's results under DIR/<commit> (base must be a revision)")
    args = parser.parse_args()
    cache = None
    if args.cache is not None:
        if args.base == "WORKTREE":
            parser.error("--cache needs a revision as --base, not WORKTREE")
        sha = subprocess.run(["git", "rev-parse", args.base], cwd=ROOT, check=True, capture_output=True,
                             text=True).stdout.strip()
        cache = args.cache / sha
    experiments = args.only or sorted(p.name for p in (ROOT / "experiments").iterdir()
                                      if (p / "config.py").is_file())
    work = Path(tempfile.mkdtemp(prefix="same_results_"))
    failures = 0
    try:
        base, head = export(args.base, work / "code"), export(args.head, work / "code")
        print(f"{args.base} against {args.head}: {len(experiments)} CI-sized experiments")
        for name in experiments:
            overrides = ci_overrides(ROOT / "experiments" / name)
            outcome = {}
            for label, code in (("base", base), ("head", head)):
                out = work / "runs" / label / name
                kept = cache / name / "results.json" if cache is not None and label == "base" else None
                if kept is not None and kept.is_file():
                    outcome[label] = (0, "", kept)
                    continue
                rc, tail = run(code, name, overrides, out)
                outcome[label] = (rc, tail, out / "results.json")
                if kept is not None and rc == 0:
                    kept.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(out / "results.json", kept)
            (rc_a, tail_a, ra), (rc_b, tail_b, rb) = outcome["base"], outcome["head"]
            if rc_a != 0 or rc_b != 0:
                failures += 1
                print(f"  {name:18s} FAILED  (exit base {rc_a}, head {rc_b})\n{tail_a}\n{tail_b}")
                continue
            same = ra.read_bytes() == rb.read_bytes()
            failures += not same
            where = "" if same else "  differs at: " + ", ".join(
                differing_keys(json.loads(ra.read_text()), json.loads(rb.read_text()))[:8])
            print(f"  {name:18s} {'identical' if same else 'DIFFERENT'}{where}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print("all identical" if failures == 0 else f"{failures} experiment(s) differ or failed")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
