"""Config overrides and validation, atomic weights-only checkpoints, documented TensorBoard tags."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
from pathlib import Path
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


# ------------------------------------------------------------------ one error for every check

def _config_classes():
    from gps_idg.maths.cstep import CStepConfig, StepSizeConfig
    from gps_idg.maths.dynamics import DynamicsConfig
    from gps_idg.maths.priors import GMMPriorConfig
    from gps_idg.maths.game_cstep import GameCStepConfig
    from gps_idg.loop.configs import AdversaryConfig, DisturbanceConfig, GameConfig, GPSConfig, GuardConfig
    from gps_idg.maths.ilqg import TrajOptConfig
    from gps_idg.stages.robustness import RobustnessConfig
    from gps_idg.experiment import ExperimentConfig
    from gps_idg.maths.linear_gaussian import InitLQRConfig
    from gps_idg.policies.neural_config import PolicyNetConfig, SStepConfig
    from gps_idg.policies.prior import PolicyPriorConfig
    from gps_idg.sampling import NoiseConfig
    from gps_idg.tasks import NavigationCostConfig, PegCostConfig, TaskConfig

    return [
        (CStepConfig, {"max_eta": -1.0}, "max_eta"),
        (CStepConfig, {"min_eta": 0.0}, "min_eta"),
        (CStepConfig, {"del0": 0.0}, "del0"),
        (CStepConfig, {"tolerance": 1.5}, "tolerance"),
        (CStepConfig, {"max_iterations": 0}, "max_iterations"),
        (CStepConfig, {"max_ent_weight": -1.0}, "max_ent_weight"),
        (StepSizeConfig, {"min_step_mult": 4.0}, "min_step_mult"),
        (StepSizeConfig, {"min_mult": 0.0}, "min_mult"),
        (StepSizeConfig, {"min_mult": 6.0}, "min_mult"),
        (StepSizeConfig, {"rule": "median"}, "rule"),
        (GameCStepConfig, {"u_covariance": "quu"}, "u_covariance"),
        (GameCStepConfig, {"adversary_covar": 0.0}, "adversary_covar"),
        (GameCStepConfig, {"max_eta": -1.0}, "max_eta"),
        (TrajOptConfig, {"mu_stop": -1.0}, "mu_stop"),
        (TrajOptConfig, {"mu_min": 0.0}, "mu_min"),
        (TrajOptConfig, {"mu_max": 1e-7}, "mu_max"),
        (TrajOptConfig, {"mu_init": -1.0}, "mu_init"),
        (TrajOptConfig, {"alphas": ()}, "alphas"),
        (TrajOptConfig, {"alphas": (2.0,)}, "alphas"),
        (TrajOptConfig, {"max_iter": 0}, "max_iter"),
        (TrajOptConfig, {"c_accept": 1.0}, "c_accept"),
        (TrajOptConfig, {"delta0": 1.0}, "delta0"),
        (TrajOptConfig, {"paper_decrease": 1.0}, "paper_decrease"),
        (TrajOptConfig, {"schedule": "other"}, "schedule"),
        (GMMPriorConfig, {"max_clusters": 1}, "max_clusters"),
        (GMMPriorConfig, {"tol": 0.0}, "tol"),
        (GMMPriorConfig, {"strength": -1.0}, "strength"),
        (DynamicsConfig, {"regularization": -1.0}, "regularization"),
        (DynamicsConfig, {"mean": "median"}, "mean"),
        (PolicyPriorConfig, {"regularization": -1.0}, "regularization"),
        (PolicyNetConfig, {"hidden": (0,)}, "hidden"),
        (PolicyNetConfig, {"init_var": 0.0}, "init_var"),
        (SStepConfig, {"batch_size": 0}, "batch_size"),
        (SStepConfig, {"lr": 0.0}, "lr"),
        (SStepConfig, {"iterations": 0}, "iterations"),
        (InitLQRConfig, {"init_var": 0.0}, "init_var"),
        (GPSConfig, {"noise": NoiseConfig(scale=-1.0)}, "noise.scale"),
        (AdversaryConfig, {"noise": NoiseConfig(scale=-1.0)}, "noise.scale"),
        (NoiseConfig, {"smooth_noise_var": -1.0}, "smooth_noise_var"),
        (GuardConfig, {"max_cost_ratio": 1.0}, "max_cost_ratio"),
        (DisturbanceConfig, {"penalty_weights": (-1.0,)}, "penalty_weights"),
        (GameConfig, {"gamma": 0.0}, "gamma"),
        (AdversaryConfig, {"disturbance_scale": (0.0,)}, "disturbance_scale"),
        (GPSConfig, {"init_gains": (0.0,)}, "init_gains"),
        (RobustnessConfig, {"gammas": ()}, "gammas"),
        (PegCostConfig, {"l2": -1.0}, "l2"),
        (NavigationCostConfig, {"control_weights": (0.0, 1.0, 1.0, 1.0)}, "control_weights"),
        (TaskConfig, {"train_conditions": (0, 0)}, "train_conditions"),
        (TaskConfig, {"heldout_conditions": (-1,)}, "heldout_conditions"),
        (ExperimentConfig, {"name": "a/b", "gps": GPSConfig()}, "name"),
        (ExperimentConfig, {"name": "a", "gps": GPSConfig(), "seed": -1}, "seed"),
    ]


@pytest.mark.parametrize("case", range(len(_config_classes())))
def test_every_config_check_raises_the_one_line_config_error(case):
    cls, kwargs, field = _config_classes()[case]
    with pytest.raises(ConfigError) as info:
        cls(**kwargs)
    assert info.value.field == field and "\n" not in str(info.value)
    assert str(info.value).startswith(f"{field}: ")


def test_errors_module_is_the_shared_dependency_free_home_of_config_error():
    import ast
    from pathlib import Path

    import gps_idg.config
    import gps_idg.errors

    assert gps_idg.config.ConfigError is gps_idg.errors.ConfigError
    assert gps_idg.config.require is gps_idg.errors.require is gps_idg.errors.check
    root = Path(gps_idg.errors.__file__).parent

    def imports(path: Path) -> set[str]:
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                names.add(node.module or "")
        return names

    assert imports(root / "errors.py") <= {"__future__"}
    for maths in ("costs", "lqr", "idg", "dynamics", "cstep", "game_cstep", "ilqg"):
        assert "gps_idg.config" not in imports(root / "maths" / f"{maths}.py"), maths
    err = ConfigError("a.b", "is\nwrong")
    assert str(err) == "a.b: is wrong"
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is ConfigError and (back.field, back.problem) == ("a.b", "is wrong")


@pytest.mark.parametrize("override, field", [
    ("inner.rate=1e999", "inner.rate"),
    ("inner.rate=-1e999", "inner.rate"),
    ("inner.rate=10**400", "inner.rate"),
    ("steps=True", "steps"),
    ("optional.rate=1.0", "optional"),
    ("inner..rate=1.0", "inner..rate=1.0"),
])
def test_non_finite_floats_and_other_bad_values_are_refused(override, field):
    with pytest.raises(ConfigError) as info:
        apply_overrides(Outer(), [override])
    assert info.value.field == field


def test_from_dict_names_the_field_inside_an_optional_section():
    data = to_dict(Outer(optional=Inner()))
    data["optional"]["rate"] = -1.0
    with pytest.raises(ConfigError) as info:
        from_dict(Outer, data)
    assert info.value.field == "optional.rate"
    data["optional"]["rate"] = float("nan")
    with pytest.raises(ConfigError, match="finite") as info:
        from_dict(Outer, data)
    assert info.value.field == "optional.rate"
    with pytest.raises(ConfigError) as info:
        from_dict(Outer, [1, 2])
    assert info.value.field == "Outer" and "got list" in info.value.problem


def test_from_dict_picks_the_section_of_a_union_by_its_keys():
    from gps_idg.tasks import NavigationCostConfig, PegCostConfig, TaskConfig

    task = TaskConfig(env="youbot", train_conditions=(0, 1), cost=NavigationCostConfig())
    data = to_dict(task)
    assert from_dict(TaskConfig, data) == task
    data["cost"]["control_alpha"] = -1.0
    with pytest.raises(ConfigError) as info:
        from_dict(TaskConfig, data)
    assert info.value.field == "cost.control_alpha"
    data["cost"] = {"l1": 0.5, "state_alpha": 1.0}
    with pytest.raises(ConfigError, match="fit none of PegCostConfig, NavigationCostConfig") as info:
        from_dict(TaskConfig, data)
    assert info.value.field == "cost"
    assert isinstance(from_dict(TaskConfig, {"cost": {"l1": 0.5}}).cost, PegCostConfig)


def test_from_dict_names_a_missing_required_field():
    from gps_idg.experiment import ExperimentConfig

    with pytest.raises(ConfigError) as info:
        from_dict(ExperimentConfig, {"gps": None})
    assert info.value.field == "name"


def test_read_state_and_read_json_name_the_file(tmp_path):
    good = tmp_path / "good.pt"
    checkpoint.save(good, {"a": np.ones(3)})
    np.testing.assert_array_equal(checkpoint.read_state(good)["a"], np.ones(3))
    cases = {
        "missing.pt": None,
        "truncated.pt": good.read_bytes()[:100],
        "garbage.pt": b"hello",
        "empty.pt": b"",
    }
    for name, content in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(ConfigError) as info:
            checkpoint.read_state(path)
        assert info.value.field == str(path) and "\n" not in str(info.value)
    evil = tmp_path / "evil.pt"
    torch.save({"x": Foo()}, evil)
    with pytest.raises(ConfigError, match="weights-only"):
        checkpoint.read_state(evil)
    for name, content, problem in [("a.json", b'{"a": ', "not valid JSON"), ("b.json", b"\xff\xfe", "not UTF-8"),
                                   ("c.json", None, "no such file")]:
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(ConfigError, match=problem) as info:
            checkpoint.read_json(path)
        assert info.value.field == str(path)


def test_stale_temporaries_are_only_those_of_atomic_writes(tmp_path):
    import tempfile

    fd, ours = tempfile.mkstemp(dir=tmp_path, prefix=".checkpoint.pt.", suffix=".tmp")
    os.close(fd)
    (tmp_path / "sub").mkdir()
    nested = tmp_path / "sub" / ".policy.pt.ab_cd123.tmp"
    nested.write_text("")
    for other in (".notes.tmp", "checkpoint.pt.abcdefgh.tmp", ".x.ABCDEFGH.tmp", ".x.abc.tmp"):
        (tmp_path / other).write_text("")
    assert checkpoint.stale_temporaries(tmp_path) == sorted([Path(ours), nested])


def test_a_failed_checkpoint_write_is_the_systems_error_naming_the_file(tmp_path):
    """A write beyond the disk's space (here: a 64 kB file-size limit) raises OSError with the
    errno and the checkpoint's path, not the serialiser's `unexpected pos`; no temporary stays."""
    import subprocess
    import sys

    path = tmp_path / "checkpoint.pt"
    code = ("import resource, signal, sys, numpy as np; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536)); from gps_idg import checkpoint\n"
            "try:\n    checkpoint.save(sys.argv[1], {'a': np.zeros(100000)})\n"
            "except OSError as err:\n    print(err.errno, err.filename, err.strerror)")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import errno

    assert proc.stdout.split(maxsplit=2)[:2] == [str(errno.EFBIG), str(path)], proc.stdout
    assert not path.exists() and not checkpoint.stale_temporaries(tmp_path)


def test_describe_error_is_one_line_and_cut_to_its_limit():
    from gps_idg.errors import describe_error

    err = ValueError("first line\n   second line  ")
    assert describe_error(err) == "ValueError: first line second line"
    long = describe_error(RuntimeError("x" * 1000), 400)
    assert len(long) == 400 and long.startswith("RuntimeError: xxx") and long.endswith("...")
