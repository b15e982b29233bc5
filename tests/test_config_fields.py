"""Every config dataclass of gps_idg, walked field by field: a value that fits no annotation, and
values that break each `require` of `__post_init__`, raise the one-line ConfigError naming the
field.

The config dataclasses are the frozen dataclasses named `...Config` under gps_idg/ (found in the
source, so a new one is walked without being listed here). For the checks, each field is tried
with values of its type (`_values`: numbers around the usual bounds, empty and repeated tuples,
text for a Literal, None for an optional section, a section with one of its fields changed), and
every `require(...)` call in a `__post_init__` must be the one that raised for some of them
(found by the call's line in the traceback). `EXTRA` holds the cases that one changed field
cannot reach (a check that depends on another field's value).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import json
import textwrap
import types
import typing
from pathlib import Path

import pytest

from gps_idg.config import ConfigError, apply_overrides, from_dict, to_dict
from gps_idg.experiment import ExperimentConfig
from gps_idg.loop.configs import GPSConfig
from gps_idg.stages.trajopt import TrajOptStageConfig

PACKAGE = Path(__file__).resolve().parents[1] / "gps_idg"


def _config_classes() -> list[type]:
    """The frozen dataclasses named `...Config` defined under gps_idg/, in file order."""
    found = []
    for path in sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts):
        for node in ast.walk(ast.parse(path.read_text())):
            frozen = isinstance(node, ast.ClassDef) and any(
                isinstance(d, ast.Call) and any(k.arg == "frozen" and getattr(k.value, "value", None) is True
                                                for k in d.keywords)
                for d in node.decorator_list)
            if frozen and node.name.endswith("Config"):
                module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
                found.append(getattr(importlib.import_module(module), node.name))
    return found


CONFIGS = _config_classes()


def _example(cls: type) -> object:
    """A valid instance of a config class (its defaults; ExperimentConfig needs a name and a stage)."""
    return ExperimentConfig(name="x", gps=GPSConfig()) if cls is ExperimentConfig else cls()


def _is_section(annotation: object) -> bool:
    return isinstance(annotation, type) and dataclasses.is_dataclass(annotation)


INTS = (-1, 0, 1, 2, 3, 5, 2**40)
FLOATS = (-1.0, 0.0, 1e-300, 0.5, 1.0, 1.5, 6.0, 1e300)
TEXTS = ("", "zz", "a/b", "../x", "p*")


def _values(annotation: object, default: object) -> list:
    """Values of a field's type (text for a Literal too) to try against its checks."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return [v for a in args for v in _values(a, default)]
    if annotation is type(None):
        return [None]
    if annotation is bool:
        return [True, False]
    if annotation in (int, float):
        return list(INTS if annotation is int else FLOATS)
    if annotation is str or origin is typing.Literal:
        return list(TEXTS)
    if origin is tuple:
        items = _values(args[0], None)
        sizes = sorted({1, 2, len(args) if args[-1] is not Ellipsis else 1,
                        len(default) if isinstance(default, tuple) else 1})
        return [(), *(tuple([v] * n) for v in items for n in sizes)]
    if _is_section(annotation):
        section = default if isinstance(default, annotation) else _example(annotation)
        out = []
        for f in dataclasses.fields(annotation):
            for v in _values(typing.get_type_hints(annotation)[f.name], getattr(section, f.name)):
                try:
                    out.append(dataclasses.replace(section, **{f.name: v}))
                except ConfigError:  # the section's own check: not this field's
                    pass
        return out
    raise AssertionError(f"no test values for the annotation {annotation}")


def _requires(cls: type) -> list[tuple[int, str | None]]:
    """(line, field) of every `require(...)` / `check(...)` in `cls`'s own `__post_init__`
    (field None: a name computed there, as in a loop over fields)."""
    post_init = cls.__dict__.get("__post_init__")
    if post_init is None:
        return []
    lines, start = inspect.getsourcelines(post_init)
    calls = [node for node in ast.walk(ast.parse(textwrap.dedent("".join(lines))))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
             and node.func.id in ("require", "check")]
    return [(start + c.lineno - 1, c.args[1].value if isinstance(c.args[1], ast.Constant) else None)
            for c in calls]


def _raising_line(err: BaseException, cls: type) -> int | None:
    """The line of `cls.__post_init__` that raised `err` (None: raised before it ran)."""
    code, tb, line = cls.__dict__["__post_init__"].__code__, err.__traceback__, None
    while tb is not None:
        if tb.tb_frame.f_code is code:
            line = tb.tb_lineno
        tb = tb.tb_next
    return line


EXTRA: list[tuple[type, dict, str]] = [
    # (class, kwargs, the field named): checks that depend on another field's value.
    (GPSConfig, {"algorithm": "traj_opt", "sample_on_policy": True}, "sample_on_policy"),
    (TrajOptStageConfig, {"solver": "idg", "gammas": ()}, "gammas"),
]


def _cases(cls: type) -> list[dict]:
    """The kwargs (over the example's) of every value tried on `cls`."""
    example, hints = _example(cls), typing.get_type_hints(cls)
    cases = [{f.name: v} for f in dataclasses.fields(cls) for v in _values(hints[f.name], getattr(example, f.name))]
    return cases + [kwargs for klass, kwargs, _ in EXTRA if klass is cls]


def test_the_walk_finds_every_config_of_an_experiment():
    reachable, todo = set(), [ExperimentConfig]
    while todo:
        cls = todo.pop()
        reachable.add(cls)
        for annotation in typing.get_type_hints(cls).values():
            members = typing.get_args(annotation) or (annotation,)
            todo += [m for m in members if _is_section(m) and m not in reachable]
    assert reachable <= set(CONFIGS), reachable - set(CONFIGS)
    assert len(CONFIGS) == len(set(CONFIGS)) >= 20


@pytest.mark.parametrize("cls", CONFIGS, ids=[c.__name__ for c in CONFIGS])
def test_every_field_refuses_a_value_of_no_type(cls):
    """Through config.json (`from_dict`) and `--set` alike; the example itself round-trips (so
    every annotation is one the loader validates)."""
    example = _example(cls)
    assert from_dict(cls, json.loads(json.dumps(to_dict(example)))) == example
    for f in dataclasses.fields(cls):
        data = to_dict(example)
        data[f.name] = [["?"]]
        override = f"{f.name}=[['?']]"
        for attempt in (lambda: from_dict(cls, data), lambda: apply_overrides(example, [override])):
            with pytest.raises(ConfigError) as info:
                attempt()
            assert info.value.field == f.name and "\n" not in str(info.value), str(info.value)
            assert "cannot validate" not in info.value.problem


@pytest.mark.parametrize("cls", [c for c in CONFIGS if _requires(c)],
                         ids=[c.__name__ for c in CONFIGS if _requires(c)])
def test_every_check_raises_the_one_line_config_error_naming_its_field(cls):
    example, hit, names = _example(cls), set(), {f.name for f in dataclasses.fields(cls)}
    fields = dict(_requires(cls))
    for kwargs in _cases(cls):
        try:
            dataclasses.replace(example, **kwargs)
        except ConfigError as err:
            line = _raising_line(err, cls)
            if line not in fields:  # a base class's check (its super().__post_init__ call)
                continue
            named = fields[line] or err.field
            assert err.field == named and named.split(".")[0] in names, str(err)
            assert str(err) == f"{err.field}: {err.problem}", str(err)
            assert "\n" not in str(err), str(err)
            hit.add(line)
    missed = {line: field for line, field in fields.items() if line not in hit}
    assert not missed, f"{cls.__name__}: no value tried breaks the checks of {missed} (add one to EXTRA)"
