"""Config overrides and validation, atomic weights-only checkpoints, documented TensorBoard tags."""

from __future__ import annotations

import dataclasses
import json
import pickle
from typing import Literal

import numpy as np
import pytest
import torch

from gps_idg import checkpoint
from gps_idg.config import ConfigError, apply_overrides, from_dict, require, to_dict, to_text_table
from gps_idg.monitor import TAGS, Monitor, tag_is_documented


@dataclasses.dataclass(frozen=True)
class Inner:
    rate: float = 1e-3
    """A learning rate."""
    sizes: tuple[int, ...] = (42, 42)
    """Hidden sizes."""

    def __post_init__(self):
        require(self.rate > 0, "rate", f"must be > 0, got {self.rate}")


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    """A name."""
    steps: int = 3
    """Steps."""
    mode: Literal["a", "b"] = "a"
    """A mode."""
    inner: Inner = Inner()
    """A section."""
    optional: Inner | None = None
    """An optional section."""


def test_overrides_parse_literals_and_nested_paths():
    cfg = apply_overrides(Outer(), ["steps=7", "inner.rate=0.5", "inner.sizes=(8,8,8)", "mode=b", "name=hello world"])
    assert cfg.steps == 7 and cfg.inner.rate == 0.5 and cfg.inner.sizes == (8, 8, 8)
    assert cfg.mode == "b" and cfg.name == "hello world"
    assert isinstance(apply_overrides(Outer(), ["inner.rate=1"]).inner.rate, float)


@pytest.mark.parametrize(
    "override, field",
    [
        ("stepz=1", "stepz"),
        ("steps=1.5", "steps"),
        ("mode=c", "mode"),
        ("inner.rate=-1", "inner.rate"),
        ("inner.nope=1", "inner.nope"),
        ("steps", "steps"),
    ],
)
def test_bad_overrides_name_the_field(override, field):
    with pytest.raises(ConfigError) as info:
        apply_overrides(Outer(), [override])
    assert info.value.field == field
    assert str(info.value).startswith(field + ":")


def test_dict_roundtrip_validates():
    cfg = Outer(optional=Inner(rate=2.0))
    data = json.loads(json.dumps(to_dict(cfg)))
    assert from_dict(Outer, data) == cfg
    data["inner"]["rate"] = 0.0
    with pytest.raises(ConfigError, match="inner.rate"):
        from_dict(Outer, data)
    assert "| inner.rate | 0.001 |" in to_text_table(Outer())


def test_checkpoint_roundtrip_is_weights_only(tmp_path):
    state = {
        "a": np.arange(6, dtype=np.float64).reshape(2, 3),
        "b": (1, 2.5, "s", None),
        "c": [np.zeros(2, dtype=np.int64), {"t": torch.ones(3)}],
        "rng": np.random.default_rng(3).bit_generator.state,
    }
    path = tmp_path / "ck.pt"
    checkpoint.save(path, state)
    back = checkpoint.load(path)
    np.testing.assert_array_equal(back["a"], state["a"])
    assert back["a"].dtype == np.float64 and back["b"] == state["b"]
    assert back["c"][0].dtype == np.int64 and torch.equal(back["c"][1]["t"], torch.ones(3))
    rng = np.random.default_rng()
    rng.bit_generator.state = back["rng"]
    assert rng.random() == np.random.default_rng(3).random()
    assert not list(tmp_path.glob(".*tmp")), "no temporary file left behind"


class Foo:
    """A picklable object that a weights-only load must refuse."""


def test_checkpoint_refuses_pickled_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"x": Foo()}, path)
    with pytest.raises(pickle.UnpicklingError):
        checkpoint.load(path)


def test_monitor_documents_tags(tmp_path):
    assert tag_is_documented("cost/condition_3")
    assert tag_is_documented("adversary_1e-05/objective")
    assert not tag_is_documented("cost/condition_x")
    monitor = Monitor(tmp_path)
    monitor.scalars({"cost/mean": 1.0}, 0)
    with pytest.raises(KeyError):
        monitor.scalars({"made/up": 1.0}, 0)
    monitor.close()
    assert list(tmp_path.glob("events.out.tfevents.*"))
    assert len(TAGS) > 20
