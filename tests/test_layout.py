"""The layout's contract (docs/architecture.md): import layering, light configs, module sizes.

- `gps_idg.maths` is pure numerics: it imports nothing of the loop, the stages, the envs, the
  policies or the runners, nor torch; `gps_idg.loop` imports no stage.
- Loading every experiment's config leaves torch, scikit-learn and numba unimported.
- Every module of the package stays within 500 lines and every function within 80, except the
  exact allowlists below (so a listed one that shrinks, or a new one that grows, fails here).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "gps_idg"

MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80  # end_lineno - lineno of a def, its docstring included

LONG_MODULES: set[str] = set()
"""Modules allowed over MAX_MODULE_LINES (none: every module is within the limit)."""

LONG_FUNCTIONS: set[tuple[str, str]] = set()
"""Functions allowed over MAX_FUNCTION_LINES, as (module path under gps_idg/, qualified name): none."""

HEAVY = ("torch", "sklearn", "numba")

STUDY = ("study", "study_runs", "study_report")
"""The modules of `python -m gps_idg.study` (above the experiments: nothing below imports them)."""


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _name(path: Path) -> str:
    return path.relative_to(PACKAGE).as_posix()


def _imports(path: Path) -> set[str]:
    """Every module `path` imports, at module level or inside functions (`from a import b`
    counts as both a and a.b: b may be a submodule)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import"
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def _under(name: str, packages: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def test_maths_imports_no_loop_stage_env_policy_runner_or_torch():
    forbidden = tuple(f"gps_idg.{p}" for p in ("loop", "stages", "envs", "policies", "config",
                                                "experiment", "run") + STUDY) + ("torch",)
    bad = {}
    for path in _modules():
        if _name(path).startswith("maths/"):
            ours = {n for n in _imports(path) if _under(n, ("gps_idg",))}
            wrong = {n for n in _imports(path) if _under(n, forbidden)}
            wrong |= {n for n in ours if not _under(n, ("gps_idg.maths", "gps_idg.errors"))}
            if wrong:
                bad[_name(path)] = sorted(wrong)
    assert not bad, bad


def test_loop_imports_no_stage():
    forbidden = ("gps_idg.stages", "gps_idg.experiment", "gps_idg.run") + tuple(f"gps_idg.{m}" for m in STUDY)
    bad = {_name(p): sorted(n for n in _imports(p) if _under(n, forbidden))
           for p in _modules() if _name(p).startswith("loop/")}
    assert not {k: v for k, v in bad.items() if v}, bad


def test_loading_every_experiment_config_imports_no_torch_sklearn_or_numba():
    experiments = sorted(str(p.parent) for p in (ROOT / "experiments").glob("*/config.py"))
    assert experiments
    code = (
        "import json, sys\n"
        "from gps_idg.config import load_experiment\n"
        "import gps_idg.experiment, gps_idg.loop.configs, gps_idg.policies.neural_config\n"
        "import gps_idg.stages.robustness, gps_idg.stages.trajopt\n"
        f"for d in {experiments!r}:\n"
        "    load_experiment(d)\n"
        f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))\n"
    )
    path = [str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_module_lengths_within_the_limit_or_listed():
    over = {_name(p) for p in _modules() if len(p.read_text().splitlines()) > MAX_MODULE_LINES}
    assert over == LONG_MODULES, {"over, not listed": sorted(over - LONG_MODULES),
                                  "listed, no longer over": sorted(LONG_MODULES - over)}


def _long_functions(path: Path) -> set[tuple[str, str]]:
    out = set()

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if child.end_lineno - child.lineno > MAX_FUNCTION_LINES:
                    out.add((_name(path), prefix + child.name))
                walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")

    walk(ast.parse(path.read_text()), "")
    return out


def test_function_lengths_within_the_limit_or_listed():
    over = set().union(*(_long_functions(p) for p in _modules()))
    assert over == LONG_FUNCTIONS, {"over, not listed": sorted(over - LONG_FUNCTIONS),
                                    "listed, no longer over": sorted(LONG_FUNCTIONS - over)}

