"""Experiment configs: loading `experiments/<name>/config.py`, `--set` overrides, validation.

An experiment directory holds a `config.py` that defines `CONFIG`, an instance of a frozen
dataclass (usually `gps_idg.experiment.ExperimentConfig`). Overrides are dotted paths into that
tree: `--set gps.iterations=3 --set task.T=20`. Values are parsed as Python literals
(`3`, `1e-3`, `(1.0, 2.0)`, `True`, `'mdgps'`); anything that is not a literal stays a string.

Every config dataclass validates itself in `__post_init__` with `require(...)`, which raises
`ConfigError(field, problem)` (both live in the dependency-free `gps_idg.errors`, so the maths
modules use them without importing this loader; they are re-exported here). The loader prefixes
the field with its path, so a user sees one line such as `gps.kl_step: must be > 0, got -1.0`.

Values are checked against the fields' annotations on the way in (`--set`, a saved config.json)
by pydantic: a `TypeAdapter` over each field's annotation, in strict mode (an int field takes no
2.0 or True, a string no 3) with finite floats only (`allow_inf_nan=False`); a `--set` value is
validated as the Python value it is (a tuple field takes a tuple), JSON data in pydantic's JSON
mode (an array is a tuple). Its errors become one `ConfigError` naming the dotted path
(`task.T: expected an int, got 'abc'`); an annotation pydantic cannot validate is a ConfigError
too, never a value let through. pydantic is imported on the first validation, not by loading.

Why `--set` over pydantic, not a CLI generated from the dataclasses (tyro): `--set
dotted.path=literal` is the interface of `gps_idg.run` and `gps_idg.study` (whose study_spec.json
records the overrides and checks them on `--resume`), of the docs and the tests; generated flags
(`--gps.kl-step 1.0`) would change all of them and bring errors in tyro's own format, while
`--help` already lists every field with its docstring (`describe`). Why the loader still walks
the sections itself: pydantic takes no strict/finite/no-extra config for a standard-library
dataclass from a TypeAdapter (only from a `__pydantic_config__` on each config class, which
would tie the light config modules to it), its strict mode refuses a dict for a dataclass, and
it reports `__post_init__` errors and union members in its own nested form. So sections, their
unknown and missing fields, a union's section picked by its keys and a section's own
ConfigError prefixed with its path are this module's; every other value is pydantic's.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, Iterable

from gps_idg.errors import ConfigError, check, one_line, require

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


_ADAPTERS: dict[Any, Any] = {}
_HINTS: dict[type, dict[str, Any]] = {}
_PROBLEMS = {  # pydantic's error types -> our wording (the others keep pydantic's message)
    "int_type": "expected an int",
    "float_type": "expected a number",
    "finite_number": "expected a finite number",
    "bool_type": "expected True or False",
    "string_type": "expected a string",
    "tuple_type": "expected a tuple",
    "missing": "has too few entries",
}


def _field_types(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _adapter(annotation: Any, field: str) -> Any:
    """The pydantic `TypeAdapter` of a (section-free) annotation: strict, floats finite.

    An annotation pydantic cannot validate (a class of its own, say) is a ConfigError naming
    the field, rather than a value let through unchecked."""
    if annotation not in _ADAPTERS:
        import pydantic  # here, not at module level: loading a config does not need it

        try:
            _ADAPTERS[annotation] = pydantic.TypeAdapter(
                annotation, config=pydantic.ConfigDict(strict=True, allow_inf_nan=False))
        except pydantic.PydanticUserError as err:  # PydanticSchemaGenerationError among them
            raise ConfigError(field, f"has the annotation {_type_name(annotation)}, which the config "
                                     f"loader cannot validate ({one_line(err).split('. ')[0]})") from None
    return _ADAPTERS[annotation]


def _problem(error: dict) -> str:
    """One of pydantic's errors as our wording, with the entry of a tuple it is about."""
    ctx = error.get("ctx", {})
    if error["type"] == "literal_error":
        text = f"expected {ctx['expected']}"
    elif error["type"] == "too_long":
        text = f"has more than {ctx['max_length']} entries"
    else:
        text = _PROBLEMS.get(error["type"]) or error["msg"][:1].lower() + error["msg"][1:]
    entries = [str(i) for i in error["loc"] if isinstance(i, int)]
    return f"{text} at entry {'.'.join(entries)}" if entries and error["type"] != "missing" else text


def _validate(value: Any, annotation: Any, field: str, from_json: bool) -> Any:
    """`value` checked and converted by pydantic against a section-free annotation; JSON data
    (`from_json`) in pydantic's JSON mode, where an array is a tuple."""
    adapter = _adapter(annotation, field)
    from pydantic import ValidationError

    try:
        text = json.dumps(value) if from_json else None
    except (TypeError, ValueError):  # a set, a numpy array, an object of its own
        raise ConfigError(field, f"expected a JSON value, got {value!r}") from None
    try:
        return adapter.validate_json(text) if from_json else adapter.validate_python(value)
    except ValidationError as err:
        problems = dict.fromkeys(_problem(e) for e in err.errors())
        raise ConfigError(field, f"{'; '.join(problems)}, got {value!r}") from None


def _field_value(value: Any, annotation: Any, field: str, from_json: bool) -> Any:
    """`value` checked against a field's annotation: a section (or a union of sections, or
    None) here, by its fields; any other annotation by pydantic (`_validate`)."""
    union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
    members = typing.get_args(annotation) if union else (annotation,)
    sections = [m for m in members if _is_section(m)]
    if not sections:
        return _validate(value, annotation, field, from_json)
    if any(not _is_section(m) and m is not type(None) for m in members):
        raise ConfigError(field, f"has the annotation {_type_name(annotation)}, which the config loader "
                                 "cannot validate (a section united with a value that is not one)")
    if value is None and type(None) in members:
        return None
    if isinstance(value, tuple(sections)):
        return value
    if isinstance(value, dict):
        # The section whose fields hold every key given; its errors are the user's.
        fitting = [s for s in sections if set(value) <= {f.name for f in dataclasses.fields(s)}]
        if fitting or len(sections) == 1:
            return from_dict((fitting or sections)[0], value, prefix=field)
        raise ConfigError(field, f"the keys {sorted(value)} fit none of "
                                 f"{', '.join(s.__name__ for s in sections)}")
    raise ConfigError(field, f"must be a {' or '.join(s.__name__ for s in sections)} section, got {value!r}")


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
        new = _field_value(value, _field_types(type(config))[name], full, from_json=False)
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
            kwargs[f.name] = _field_value(data[f.name], hints[f.name], full, from_json=True)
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
