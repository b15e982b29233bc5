"""`python -m gps_idg.run EXPERIMENT_DIR`: run an experiment into a run directory.

    python -m gps_idg.run experiments/peg_mdgps [--logdir DIR] [--seed N] [--set key=value ...]
                                                [--resume] [--workers N] [--quiet]

A run directory holds:

- `config.json`: the resolved config (after `--seed` and `--set`), reloaded by `--resume` (which
  refuses `--seed`/`--set` values that would change it);
- `tb/`: TensorBoard event files (`tensorboard --logdir DIR`);
- `checkpoint.pt`: the full state after the last finished iteration (weights-only, atomic);
- `results.json`: per-iteration and final metrics (keys in `docs/results.md`);
- stage outputs such as `robustness.csv` and `robustness.png`;
- `overrides.json`: the dotted keys that `--set` overrode (kept across `--resume`), logged with
  their values, the experiment name and the seed as the run's TensorBoard hyperparameters.

An invalid config or override stops before any work with one line naming the field and the
problem, and exit code 2.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from pathlib import Path

from gps_idg.config import ConfigError, apply_overrides, from_dict, load_experiment, to_dict

__all__ = ["main", "resolve_config", "prepare_run_dir", "record_overrides", "hparams_of"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m gps_idg.run", description=__doc__.split("\n")[0])
    parser.add_argument("experiment", help="experiment directory holding config.py")
    parser.add_argument("--logdir", default=None, help="run directory (default: runs/<name>-seed<N>-<time>)")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field by its dotted path (repeatable)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --logdir (or the newest run of this experiment)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for independent work (gamma sweeps); default: config")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def resolve_config(experiment: str, seed: int | None, overrides: list[str], workers: int | None = None):
    """The experiment's CONFIG with `--seed`, `--workers` and `--set` applied and validated."""
    config = load_experiment(experiment)
    extra = list(overrides)
    if seed is not None:
        extra.insert(0, f"seed={seed}")
    if workers is not None:
        extra.insert(0, f"workers={workers}")
    return apply_overrides(config, extra)


def _newest_run(root: Path, name: str) -> Path | None:
    runs = sorted(p for p in root.glob(f"{name}-seed*") if (p / "config.json").is_file())
    return runs[-1] if runs else None


def _differences(a, b, prefix: str = "") -> list[str]:
    """Dotted paths at which two nested dicts differ."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [] if a == b else [prefix.rstrip(".")]
    out = []
    for key in sorted(set(a) | set(b)):
        out += _differences(a.get(key), b.get(key), f"{prefix}{key}.")
    return out


def prepare_run_dir(config, logdir: str | None, resume: bool,
                    changed: bool = False) -> tuple[object, Path, bool]:
    """Create (or reopen, with `resume`) the run directory; returns (config, run_dir, resuming).

    A resumed run takes its saved config. With ``changed`` (the command gave --seed or --set),
    a config that differs from the saved one in anything but ``workers`` is an error rather
    than silently ignored.
    """
    from gps_idg import checkpoint

    if resume:
        run_dir = Path(logdir) if logdir else _newest_run(Path("runs"), config.name)
        if run_dir is None or not (run_dir / "config.json").is_file():
            raise ConfigError("--resume", f"no run to resume (looked in {logdir or 'runs/'})")
        saved = json.loads((run_dir / "config.json").read_text())
        if changed:
            diff = [d for d in _differences(saved, to_dict(config)) if d != "workers"]
            if diff:
                raise ConfigError("--resume", f"--seed/--set change the saved config of {run_dir} "
                                  f"at {', '.join(diff)}; a resumed run keeps its config (start a "
                                  "new run to change it)")
        config = from_dict(type(config), saved)
        return config, run_dir, True
    if logdir:
        run_dir = Path(logdir)
        if (run_dir / "config.json").exists():
            raise ConfigError("--logdir", f"{run_dir} already holds a run; use --resume or another --logdir")
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path("runs") / f"{config.name}-seed{config.seed}-{stamp}"
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint.atomic_write_json(run_dir / "config.json", to_dict(config))
    return config, run_dir, False


def record_overrides(run_dir: Path, overrides: list[str]) -> list[str]:
    """The dotted keys overridden in this run: those of `overrides` (``key=value``) and those
    saved in the run directory's `overrides.json` by an earlier start (a resumed run)."""
    from gps_idg import checkpoint

    path = Path(run_dir) / "overrides.json"
    saved = json.loads(path.read_text())["keys"] if path.is_file() else []
    keys = sorted(set(saved) | {item.split("=", 1)[0].strip() for item in overrides})
    if keys != saved or not path.is_file():
        checkpoint.atomic_write_json(path, {"keys": keys})
    return keys


def hparams_of(config, keys: list[str]) -> dict:
    """The values of the dotted `keys` in `config` (the run's overridden hyperparameters)."""
    out = {}
    for key in keys:
        node = config
        for part in key.split("."):
            node = getattr(node, part, None)
        out[key] = node
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        config = resolve_config(args.experiment, args.seed, args.overrides, args.workers)
        config, run_dir, resuming = prepare_run_dir(
            config, args.logdir, args.resume, changed=bool(args.overrides) or args.seed is not None)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    os.environ.setdefault("MUJOCO_GL", "egl")
    from gps_idg.experiment import run_experiment

    print(f"run directory: {run_dir}" + (" (resuming)" if resuming else ""), flush=True)
    keys = record_overrides(run_dir, args.overrides)
    results = run_experiment(config, run_dir, resume=resuming, progress=not args.quiet,
                             hparams=hparams_of(config, keys))
    summary = results.get("summary", {})
    if summary:
        print(json.dumps(summary, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
