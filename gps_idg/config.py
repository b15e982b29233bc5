"""Experiment configs: loading `experiments/<name>/config.py`, `--set` overrides, validation.

An experiment directory holds a `config.py` that defines `CONFIG`, an instance of a frozen
dataclass (usually `gps_idg.experiment.ExperimentConfig`). Overrides are dotted paths into that
tree: `--set gps.iterations=3 --set task.T=20`. Values are parsed as Python literals
(`3`, `1e-3`, `(1.0, 2.0)`, `True`, `'mdgps'`); anything that is not a literal stays a string.

Every config dataclass validates itself in `__post_init__` with `require(...)`, which raises
`ConfigError(field, problem)` (both live in the dependency-free `gps_idg.errors`, so the maths
modules use them without importing this loader; they are re-exported here). The loader prefixes
the field with its path, so a user sees one line such as `gps.kl_step: must be > 0, got -1.0`.
Values are checked against the fields' annotations on the way in (`--set`, a saved config.json):
a float field takes finite numbers only, a section only its own fields.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, Iterable

from gps_idg.errors import ConfigError, check, require

__all__ = [
    "ConfigError",
    "require",
    "check",
    "load_experiment",
    "apply_overrides",
    "to_dict",
    "from_dict",
    "to_text_table",
    "field_docs",
    "describe",
]


def load_experiment(experiment_dir: str | Path) -> Any:
    """Import `experiment_dir/config.py` and return its `CONFIG` (a frozen dataclass).

    Every failure is a one-line `ConfigError`: a missing directory or config.py, a syntax or
    import error in it (its path and line), an invalid value of a config built there, no CONFIG.
    """
    directory = Path(experiment_dir)
    path = directory / "config.py"
    if not directory.is_dir():
        raise ConfigError("experiment", f"no such experiment directory: {experiment_dir}")
    if not path.is_file():
        raise ConfigError("experiment", f"no config.py in {experiment_dir}")
    name = f"_gps_idg_experiment_{path.parent.name}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    # Registered while it runs (dataclasses defined in it look their module up by name).
    previous = sys.modules.get(name)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as err:
        if previous is None:
            sys.modules.pop(name, None)
        else:
            sys.modules[name] = previous
        if isinstance(err, ConfigError):  # a config built in config.py is invalid
            raise ConfigError(f"{path}: {err.field}", err.problem) from None
        if isinstance(err, SyntaxError):
            raise ConfigError(str(err.filename or path), f"syntax error at line {err.lineno}: {err.msg}") from None
        if isinstance(err, ImportError):
            raise ConfigError(str(path), f"import failed: {err}") from None
        raise ConfigError(str(path), f"raised {type(err).__name__}: {err}") from None
    config = getattr(module, "CONFIG", None)
    if config is None or not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ConfigError("CONFIG", f"{path} must define CONFIG, a config dataclass instance")
    return config


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except Exception:  # ValueError, SyntaxError, TypeError, MemoryError, RecursionError
        return text


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and dataclasses.is_dataclass(annotation)


def _coerce_union(value: Any, args: tuple, field: str) -> Any:
    options = [a for a in args if a is not type(None)]
    if value is None:
        if type(None) in args:
            return None
        raise ConfigError(field, "must not be None")
    if len(options) == 1:  # X | None: X's own error (with its own field, inside a section)
        return _coerce(value, options[0], field)
    for arg in options:
        if _is_section(arg) and isinstance(value, arg):
            return value
    sections = [a for a in options if _is_section(a)]
    if isinstance(value, dict) and sections:
        # The section whose fields hold every key given; its errors are the user's.
        fitting = [a for a in sections if set(value) <= {f.name for f in dataclasses.fields(a)}]
        if fitting:
            return _coerce(value, fitting[0], field)
        raise ConfigError(field, f"the keys {sorted(value)} fit none of "
                                 f"{', '.join(a.__name__ for a in sections)}")
    errors = []
    for arg in options:
        try:
            return _coerce(value, arg, field)
        except ConfigError as err:
            errors.append(err.problem)
    raise ConfigError(field, "; ".join(errors))


def _coerce(value: Any, annotation: Any, field: str) -> Any:
    """Check `value` against a field's type annotation, converting where it is lossless."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(value, args, field)
    if origin is typing.Literal:
        if value not in args or isinstance(value, bool) != any(isinstance(a, bool) for a in args):
            raise ConfigError(field, f"must be one of {list(args)}, got {value!r}")
        return value
    if origin is tuple:
        if isinstance(value, (int, float, str)) and not isinstance(value, bool):
            value = (value,)
        if not isinstance(value, (tuple, list)):
            raise ConfigError(field, f"must be a tuple, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], field) for v in value)
        if args and len(args) != len(value):
            raise ConfigError(field, f"must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(v, a, field) for v, a in zip(value, args)) if args else tuple(value)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(field, f"must be a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond the floats
            number = math.inf
        if not math.isfinite(number):
            raise ConfigError(field, f"must be a finite number, got {value!r}")
        return number
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(field, f"must be an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(field, f"must be True or False, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(field, f"must be a string, got {value!r}")
        return value
    if _is_section(annotation):
        if isinstance(value, annotation):
            return value
        if isinstance(value, dict):
            return from_dict(annotation, value, prefix=field)
        raise ConfigError(field, f"must be a {annotation.__name__} section, got {value!r}")
    return value


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _replace_path(config: Any, path: list[str], value: Any, prefix: str) -> Any:
    name, rest = path[0], path[1:]
    full = f"{prefix}.{name}" if prefix else name
    names = {f.name for f in dataclasses.fields(config)}
    if name not in names:
        raise ConfigError(full, f"unknown field (known: {', '.join(sorted(names))})")
    current = getattr(config, name)
    if rest:
        if current is None:
            raise ConfigError(full, "is None in this experiment; cannot set its sub-fields")
        if not dataclasses.is_dataclass(current):
            raise ConfigError(full, "is not a section; cannot set sub-fields")
        new = _replace_path(current, rest, value, full)
    else:
        new = _coerce(value, _field_types(type(config))[name], full)
    try:
        return dataclasses.replace(config, **{name: new})
    except ConfigError as err:
        raise err.prefixed(prefix) from None
    except (TypeError, ValueError) as err:  # a check that is not a ConfigError: name the field set
        raise ConfigError(full, str(err)) from None


def apply_overrides(config: Any, overrides: Iterable[str]) -> Any:
    """Apply `key=value` overrides (dotted keys) to a frozen config; raise ConfigError on misuse."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "override must look like key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if not key or any(not part.strip() for part in key.split(".")):
            raise ConfigError(item, "override has an empty key")
        config = _replace_path(config, key.split("."), _parse_value(text.strip()), "")
    return config


def to_dict(config: Any) -> Any:
    """A JSON-ready nested dict of a config tree (tuples become lists)."""
    if dataclasses.is_dataclass(config):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [to_dict(v) for v in config]
    return config


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Rebuild a config dataclass from `to_dict` output, validating every field."""
    if not isinstance(data, dict):
        raise ConfigError(prefix or cls.__name__,
                          f"must be a JSON object of {cls.__name__} fields, got {type(data).__name__}")
    hints = _field_types(cls)
    kwargs = {}
    known = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            full = f"{prefix}.{key}" if prefix else str(key)
            raise ConfigError(full, "unknown field")
    for f in dataclasses.fields(cls):
        full = f"{prefix}.{f.name}" if prefix else f.name
        if f.name in data:
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], full)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(full, "missing (the field has no default)")
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise err.prefixed(prefix) from None
    except (TypeError, ValueError) as err:  # a check that is not a ConfigError
        raise ConfigError(prefix or cls.__name__, str(err)) from None


def to_text_table(config: Any) -> str:
    """The config as a two-column markdown table of dotted keys (for TensorBoard text)."""
    rows = ["| key | value |", "|---|---|"]

    def walk(node: Any, prefix: str) -> None:
        for f in dataclasses.fields(node):
            value = getattr(node, f.name)
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
            else:
                rows.append(f"| {key} | {json.dumps(to_dict(value))} |")

    walk(config, "")
    return "\n".join(rows)


_DOCS: dict[type, dict[str, str]] = {}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a config dataclass (and of its dataclass bases), read
    from the class source: the string literal that follows the field's annotated assignment."""
    if cls in _DOCS:
        return _DOCS[cls]
    import inspect
    import textwrap

    docs: dict[str, str] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):  # no source (built dynamically, say)
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body, body[1:] + [None]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    _DOCS[cls] = docs
    return docs


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def describe(config: Any, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Every settable field of a config tree: (dotted path, type, current value, docstring),
    sections first-level in field order (what `python -m gps_idg.run EXPERIMENT --help` lists)."""
    rows: list[tuple[str, str, str, str]] = []
    hints, docs = _field_types(type(config)), field_docs(type(config))
    for f in dataclasses.fields(config):
        value, path = getattr(config, f.name), f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            rows.append((path, type(value).__name__, "(section)", docs.get(f.name, "")))
            rows += describe(value, path + ".")
        else:
            rows.append((path, _type_name(hints[f.name]), repr(value), docs.get(f.name, "")))
    return rows
