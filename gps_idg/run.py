"""`python -m gps_idg.run EXPERIMENT_DIR`: run an experiment into a run directory.

    python -m gps_idg.run experiments/peg_mdgps [--logdir DIR] [--seed N] [--set key=value ...]
                                                [--resume] [--workers N] [--quiet]

`python -m gps_idg.run EXPERIMENT_DIR --help` prints the usage and then every field of the
experiment's config tree (`config.describe`: dotted path, type, the experiment's value, the
field's docstring), the paths `--set` takes.

A run directory holds:

- `config.json`: the resolved config (after `--seed` and `--set`), reloaded by `--resume` (which
  refuses `--seed`/`--set` values that would change it);
- `tb/`: TensorBoard event files (`tensorboard --logdir DIR`);
- `checkpoint.pt`: the full state after the last finished iteration (weights-only, atomic);
- `results.json`: per-iteration and final metrics (keys in `docs/results.md`);
- stage outputs such as `robustness.csv` and `robustness.png`;
- `overrides.json`: the dotted keys that `--set` overrode (kept across `--resume`), logged with
  their values, the experiment name and the seed as the run's TensorBoard hyperparameters.

An invalid config, override, option, experiment file or run directory stops the command before
it creates or changes anything, with one line on stderr naming the field, option or file and
the problem (`error: gps.kl_step: must be > 0, got -1.0`), and exit code 2. Everything is checked
first: the config and overrides (`resolve_config`, including what only the environment knows:
its name, conditions, dU / dV sizes, and a robustness stage's policy checkpoint), then the run
directory (`prepare_run_dir`: a fresh one must be creatable; a resumed one must be a run of
this experiment whose config.json, checkpoints and JSON files read).

A run holds an exclusive lock on its directory (`fcntl.flock` on `<run dir>/.lock`,
`gps_idg.experiment.run_lock`)
from before its first write to its end: a second process on the same directory stops with one
line. `--resume` without `--logdir` continues the newest run of the experiment under `runs/`
(by the time its config.json was written); `--workers` applies to a resumed run as well (results
do not depend on it). A write that fails during the run (a full disk) stops it with one line
and exit code 1; `--resume` continues from its last checkpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import errno
import json
import os
import re
import sys
from pathlib import Path

from gps_idg.config import ConfigError, apply_overrides, from_dict, load_experiment, to_dict

__all__ = ["main", "resolve_config", "prepare_run_dir", "record_overrides", "hparams_of"]

_STORAGE_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO, errno.EACCES, errno.EPERM}
"""Write failures that stop a run with one line (the disk, not the code, is at fault)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, like every other input error
        self.exit(2, f"error: {message} (python -m gps_idg.run --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m gps_idg.run", description=__doc__.split("\n")[0])
    parser.add_argument("experiment", help="experiment directory holding config.py")
    parser.add_argument("--logdir", default=None, help="run directory (default: runs/<name>-seed<N>-<time>)")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field by its dotted path (repeatable)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --logdir (or the newest run of this experiment)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes for independent work (gamma sweeps); default: config "
                             "(a resumed run: the saved config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def resolve_config(experiment: str, seed: int | None, overrides: list[str], workers: int | None = None,
                   check_files: bool = False):
    """The experiment's CONFIG with `--seed`, `--workers` and `--set` applied and validated.

    Validated are every field (as a saved config.json would be: types, finite numbers, each
    section's own checks) and what the environment decides (`experiment.check_experiment`);
    with ``check_files`` also the files the config names (robustness.policy_checkpoint).
    Raises a one-line `ConfigError`.
    """
    config = load_experiment(experiment)
    from gps_idg.experiment import ExperimentConfig, check_experiment

    if not isinstance(config, ExperimentConfig):
        raise ConfigError("CONFIG", f"{Path(experiment) / 'config.py'} defines CONFIG as a "
                                    f"{type(config).__name__}; it must be a gps_idg.experiment.ExperimentConfig")
    # What a saved config.json would give back: every value type-checked, floats finite.
    try:
        config = from_dict(ExperimentConfig, to_dict(config))
    except ConfigError as err:
        raise ConfigError(f"{Path(experiment) / 'config.py'}: {err.field}", err.problem) from None
    extra = list(overrides)
    if seed is not None:
        extra.insert(0, f"seed={seed}")
    if workers is not None:
        extra.insert(0, f"workers={workers}")
    config = apply_overrides(config, extra)
    check_experiment(config, files=check_files)
    return config


# ------------------------------------------------------------------------- the run directory


def _run_name_pattern(name: str) -> re.Pattern:
    return re.compile(rf"{re.escape(name)}-seed\d+-\d{{8}}-\d{{6}}(-\d+)?")


def _newest_run(root: Path, name: str) -> Path | None:
    """The run of experiment `name` under `root` whose config.json was written last (not the
    last by name: seed10 is newer than seed2 when it was started later)."""
    if not root.is_dir():
        return None
    pattern = _run_name_pattern(name)
    runs = []
    for p in root.iterdir():
        config = p / "config.json"
        if pattern.fullmatch(p.name) and config.is_file():
            runs.append((config.stat().st_mtime_ns, p.name, p))
    return max(runs)[2] if runs else None


def _differences(a, b, prefix: str = "") -> list[str]:
    """Dotted paths at which two nested dicts differ."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [] if a == b else [prefix.rstrip(".")]
    out = []
    for key in sorted(set(a) | set(b)):
        out += _differences(a.get(key), b.get(key), f"{prefix}{key}.")
    return out


def _check_creatable(run_dir: Path, option: str) -> None:
    """`run_dir` is a directory or can be made one: no file on its path, its nearest existing
    ancestor writable."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(option, f"{run_dir} is a file, not a directory")
    existing = run_dir
    while not existing.exists() and not existing.is_symlink() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(option, f"cannot create {run_dir}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(option, f"cannot create {run_dir}: {existing} is not writable")


def _json_kind(value) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number")


def _check_run_files(config, run_dir: Path) -> None:
    """The files a resumed run reads back are readable and what they should be."""
    from gps_idg import checkpoint

    ck = run_dir / "checkpoint.pt"
    if ck.exists() and config.gps is not None:
        state = checkpoint.read_state(ck)
        gps = state.get("gps") if isinstance(state, dict) else None
        if not (isinstance(gps, dict) and isinstance(gps.get("iteration_index"), int)):
            raise ConfigError(str(ck), "holds no GPS state of a gps_idg run (a foreign checkpoint)")
    partial = run_dir / "robustness_partial.pt"
    if partial.exists() and config.robustness is not None:
        state = checkpoint.read_state(partial)
        if not (isinstance(state, dict) and isinstance(state.get("results"), list)):
            raise ConfigError(str(partial), "holds no robustness results of a gps_idg run (a foreign file)")
    for name, lists in (("results.json", ()), ("timings.json", ("gps", "sessions")), ("overrides.json", ("keys",))):
        path = run_dir / name
        if not path.exists():
            continue
        data = checkpoint.read_json(path)
        if not isinstance(data, dict):
            raise ConfigError(str(path), f"must hold a JSON object, holds {_json_kind(data)}")
        for key in lists:
            if key in data and not isinstance(data[key], list):
                raise ConfigError(str(path), f"{key} must be a list, is {_json_kind(data[key])}")
        if name == "overrides.json" and not all(isinstance(k, str) for k in data.get("keys", [None])):
            raise ConfigError(str(path), "keys must be a list of dotted field names")


def _resume_dir(config, logdir: str | None, changed: bool, workers: int | None, check_files: bool):
    from gps_idg import checkpoint
    from gps_idg.experiment import check_experiment

    if logdir:
        run_dir = Path(logdir)
        if not run_dir.exists():
            raise ConfigError("--logdir", f"{run_dir}: no such run directory to resume")
        if not run_dir.is_dir():
            raise ConfigError("--logdir", f"{run_dir} is a file, not a run directory")
    else:
        run_dir = _newest_run(Path("runs"), config.name)
        if run_dir is None:
            raise ConfigError("--resume", f"no run of {config.name} to resume in runs/ (give --logdir)")
    path = run_dir / "config.json"
    if not path.is_file():
        raise ConfigError("--resume", f"{run_dir} holds no run to resume (no config.json)")
    saved = checkpoint.read_json(path)
    if not isinstance(saved, dict):
        raise ConfigError(str(path), f"must hold a JSON object (the saved config), holds {_json_kind(saved)}")
    if saved.get("name") != config.name:
        raise ConfigError("--resume", f"{run_dir} is a run of experiment {saved.get('name')!r}, not "
                                      f"{config.name!r}; resume it with its own experiment directory")
    if changed:
        diff = [d for d in _differences(saved, to_dict(config)) if d != "workers"]
        if diff:
            raise ConfigError("--resume", f"--seed/--set change the saved config of {run_dir} "
                              f"at {', '.join(diff)}; a resumed run keeps its config (start a "
                              "new run to change it)")
    try:
        resumed = from_dict(type(config), saved)
        if workers is not None:  # results do not depend on it: this start's value wins
            resumed = dataclasses.replace(resumed, workers=workers)
        check_experiment(resumed, files=check_files)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err.field}", err.problem) from None
    _check_run_files(resumed, run_dir)
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise ConfigError("--resume", f"{run_dir} is not writable")
    return resumed, run_dir


def prepare_run_dir(config, logdir: str | None, resume: bool, changed: bool = False,
                    workers: int | None = None, lock: bool = False,
                    check_files: bool = False) -> tuple[object, Path, bool]:
    """Create (or reopen, with `resume`) the run directory; returns (config, run_dir, resuming).

    Everything is checked before anything is written; a refusal is a one-line `ConfigError`.
    A resumed run takes its saved config (validated as a fresh one, its files readable) and must
    be a run of the same experiment. With ``changed`` (the command gave --seed or --set), a
    config that differs from the saved one in anything but ``workers`` is an error rather than
    silently ignored; ``workers`` (given on this command line) replaces the saved value. With
    ``lock``, the directory's lock is taken (`acquire_run_lock`) and kept for the caller to
    release; ``check_files`` checks the files the saved config names (`resolve_config`).
    """
    from gps_idg import checkpoint
    from gps_idg.experiment import LOCK_FILE, acquire_run_lock, release_run_lock

    if resume:
        config, run_dir = _resume_dir(config, logdir, changed, workers, check_files)
        if lock:
            acquire_run_lock(run_dir)
        return config, run_dir, True
    option = "--logdir" if logdir else "run directory"
    if logdir:
        run_dir = Path(logdir)
        _check_creatable(run_dir, option)
        if (run_dir / "config.json").exists():
            raise ConfigError("--logdir", f"{run_dir} already holds a run; use --resume or another --logdir")
        created = not run_dir.exists()
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(option, f"cannot create {run_dir}: {err.strerror}") from None
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        base = Path("runs") / f"{config.name}-seed{config.seed}-{stamp}"
        _check_creatable(base, option)
        run_dir, n, created = base, 1, True
        while True:  # a run started in the same second gets a suffix, never the same directory
            try:
                run_dir.mkdir(parents=True, exist_ok=False)
                break
            except FileExistsError:
                n += 1
                run_dir = base.with_name(f"{base.name}-{n}")
            except OSError as err:
                raise ConfigError(option, f"cannot create {run_dir}: {err.strerror}") from None
    try:
        if lock:
            acquire_run_lock(run_dir)
        if (run_dir / "config.json").exists():  # another process got here first
            raise ConfigError("--logdir", f"{run_dir} already holds a run; use --resume or another --logdir")
        checkpoint.atomic_write_json(run_dir / "config.json", to_dict(config))
    except BaseException as err:
        if lock:
            release_run_lock(run_dir)
        if created:
            with contextlib.suppress(OSError):
                (run_dir / LOCK_FILE).unlink(missing_ok=True)
                run_dir.rmdir()
        if isinstance(err, OSError):
            raise ConfigError(option, f"cannot write {run_dir / 'config.json'}: {err.strerror}") from None
        raise
    return config, run_dir, False


def record_overrides(run_dir: Path, overrides: list[str]) -> list[str]:
    """The dotted keys overridden in this run: those of `overrides` (``key=value``) and those
    saved in the run directory's `overrides.json` by an earlier start (a resumed run)."""
    from gps_idg import checkpoint

    path = Path(run_dir) / "overrides.json"
    saved = checkpoint.read_json(path)["keys"] if path.is_file() else []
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


def field_help(experiment: str, width: int = 100) -> str:
    """Every field of the experiment's config: dotted path, type, the experiment's value and the
    field's docstring (what `python -m gps_idg.run EXPERIMENT --help` adds to the usage)."""
    import textwrap

    from gps_idg.config import describe

    config = load_experiment(experiment)
    lines = [f"fields of {experiment} (the experiment's values; set any with --set PATH=VALUE):", ""]
    for path, kind, value, doc in describe(config):
        lines.append(f"  {path}: {kind} = {value}" if value != "(section)" else f"  {path}: {kind} section")
        lines += textwrap.wrap(doc, width, initial_indent="      ", subsequent_indent="      ")
    return "\n".join(lines)


def _experiment_in(argv: list[str]) -> str | None:
    """The EXPERIMENT positional of a command line (None without one)."""
    scan = argparse.ArgumentParser(add_help=False)
    scan.add_argument("experiment", nargs="?")
    for option in ("--logdir", "--seed", "--set", "--workers"):
        scan.add_argument(option, action="append")
    known, _ = scan.parse_known_args([a for a in argv if a not in ("-h", "--help")])
    return known.experiment


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    experiment = _experiment_in(argv) if ("-h" in argv or "--help" in argv) else None
    if experiment:
        try:
            text = field_help(experiment)
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(_parser().format_help())
        print(text)
        return 0
    args = _parser().parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports dm_control
    try:
        config = resolve_config(args.experiment, args.seed, args.overrides, args.workers, check_files=True)
        config, run_dir, resuming = prepare_run_dir(
            config, args.logdir, args.resume, changed=bool(args.overrides) or args.seed is not None,
            workers=args.workers, lock=True, check_files=True)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from gps_idg.loop.faults import NoConditionLeftError
    from gps_idg.experiment import release_run_lock, run_experiment

    try:
        print(f"run directory: {run_dir}" + (" (resuming)" if resuming else ""), flush=True)
        keys = record_overrides(run_dir, args.overrides)
        results = run_experiment(config, run_dir, resume=resuming, progress=not args.quiet,
                                 hparams=hparams_of(config, keys))
    except OSError as err:
        if err.errno not in _STORAGE_ERRORS:
            raise
        print(f"error: {err.filename or run_dir}: cannot write: {err.strerror} (the run stopped; "
              "--resume continues it from its last checkpoint)", file=sys.stderr)
        return 1
    except NoConditionLeftError as err:  # every condition failed (docs/gps.md, "Faults")
        print(f"error: {err} (the run stopped; {run_dir} keeps its last checkpoint)", file=sys.stderr)
        return 1
    finally:
        release_run_lock(run_dir)
    summary = results.get("summary", {})
    if summary:
        print(json.dumps(summary, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
