"""Experiment configs: loading `experiments/<name>/config.py`, `--set` overrides, validation.

An experiment directory holds a `config.py` that defines `CONFIG`, an instance of a frozen
dataclass (usually `gps_idg.experiment.ExperimentConfig`). Overrides are dotted paths into that
tree: `--set gps.iterations=3 --set task.T=20`. Values are parsed as Python literals
(`3`, `1e-3`, `(1.0, 2.0)`, `True`, `'mdgps'`); anything that is not a literal stays a string.

Every config dataclass validates itself in `__post_init__` with `require(...)`, which raises
`ConfigError(field, problem)`. The loader prefixes the field with its path, so a user sees one line
such as `gps.kl_step: must be > 0, got -1.0`.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import types
import typing
from pathlib import Path
from typing import Any, Iterable

__all__ = [
    "ConfigError",
    "require",
    "load_experiment",
    "apply_overrides",
    "to_dict",
    "from_dict",
    "to_text_table",
]


class ConfigError(ValueError):
    """An invalid config value: `field` names it (dotted path), `problem` says what is wrong."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    def prefixed(self, prefix: str) -> "ConfigError":
        return ConfigError(f"{prefix}.{self.field}" if prefix else self.field, self.problem)


def require(condition: bool, field: str, problem: str) -> None:
    """Raise `ConfigError(field, problem)` unless `condition` holds."""
    if not condition:
        raise ConfigError(field, problem)


def load_experiment(experiment_dir: str | Path) -> Any:
    """Import `experiment_dir/config.py` and return its `CONFIG` (a frozen dataclass)."""
    path = Path(experiment_dir) / "config.py"
    if not path.is_file():
        raise ConfigError("experiment", f"no config.py in {experiment_dir}")
    spec = importlib.util.spec_from_file_location(f"_gps_idg_experiment_{path.parent.name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ConfigError:
        raise
    config = getattr(module, "CONFIG", None)
    if config is None or not dataclasses.is_dataclass(config):
        raise ConfigError("CONFIG", f"{path} must define CONFIG, a config dataclass instance")
    return config


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _coerce(value: Any, annotation: Any, field: str) -> Any:
    """Check `value` against a field's type annotation, converting where it is lossless."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, field)
            except ConfigError as err:
                errors.append(err.problem)
        raise ConfigError(field, "; ".join(errors))
    if origin is typing.Literal:
        if value not in args:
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
        return float(value)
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
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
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
        if not dataclasses.is_dataclass(current):
            raise ConfigError(full, "is not a section; cannot set sub-fields")
        new = _replace_path(current, rest, value, full)
    else:
        new = _coerce(value, _field_types(type(config))[name], full)
    try:
        return dataclasses.replace(config, **{name: new})
    except ConfigError as err:
        raise err.prefixed(prefix) from None


def apply_overrides(config: Any, overrides: Iterable[str]) -> Any:
    """Apply `key=value` overrides (dotted keys) to a frozen config; raise ConfigError on misuse."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(item, "override must look like key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if not key:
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
    hints = _field_types(cls)
    kwargs = {}
    known = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in known:
            full = f"{prefix}.{key}" if prefix else key
            raise ConfigError(full, "unknown field")
    for f in dataclasses.fields(cls):
        if f.name in data:
            full = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], full)
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise err.prefixed(prefix) from None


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
