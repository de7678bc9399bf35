"""The house rules that code review alone would let slip.

* The floors (``.importlinter``, run by ``make gate``): the repository keeps
  them, and an import that runs back up a floor breaks the gate.
* The one loop: nothing but :class:`preterm_lung_sim.runner.engine.Engine`
  builds a :class:`~preterm_lung_sim.model.patient.Patient` or moves one
  through time (``advance``, ``run_breaths``, ``run``), outside the model's
  own file.
* Each package's errors live in its own errors module: no command module
  imports ``CliError`` from ``cli.main``.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO

PACKAGE = REPO / "src" / "preterm_lung_sim" / "preterm_lung_sim"
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
#: The only module besides model/patient.py that may create or advance a Patient.
ENGINE = PACKAGE / "runner" / "engine.py"
TIME_METHODS = frozenset({"advance", "run_breaths"})


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--config", str(REPO / ".importlinter"),
                           "--no-cache"], capture_output=True, text=True, cwd=root, env=env,
                          timeout=300)


def test_the_floors_hold() -> None:
    out = _lint(PACKAGE.parent)
    assert out.returncode == 0, out.stdout[-3000:]


def test_an_import_back_up_a_floor_breaks_the_gate(tmp_path: Path) -> None:
    copy = tmp_path / "preterm_lung_sim"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    units = copy / "model" / "units.py"
    units.write_text(units.read_text() + "\nfrom preterm_lung_sim.runner import engine\n")
    out = _lint(tmp_path)
    assert out.returncode != 0
    assert "preterm_lung_sim.model is not allowed to import preterm_lung_sim.runner" \
        in " ".join(out.stdout.split())


def _patient_calls(path: Path) -> list[str]:
    """``Patient(...)`` and ``x.advance(...)`` / ``x.run_breaths(...)`` calls in a module."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Name) and func.id == "Patient":
            found.append(f"{path.relative_to(PACKAGE)}:{node.lineno} Patient(...)")
        elif isinstance(func, ast.Attribute) and func.attr in TIME_METHODS:
            found.append(f"{path.relative_to(PACKAGE)}:{node.lineno} .{func.attr}(...)")
    return found


def test_only_the_engine_moves_a_patient_through_time() -> None:
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path in (ENGINE, PACKAGE / "model" / "patient.py"):
            continue
        offenders += _patient_calls(path)
    assert offenders == []
    assert _patient_calls(ENGINE), "the engine itself must be found by the scan"


def test_command_modules_take_errors_from_the_errors_module() -> None:
    for path in sorted((PACKAGE / "cli").glob("*_cmds.py")):
        text = path.read_text()
        assert "cli.main import CliError" not in text \
            and "from .main import CliError" not in text, path.name


#: Where an import may sit inside a function (docs/architecture.md, "Imports"): the
#: measured start-up cost of a heavy library that only one command or function needs ...
LAZY_LIBRARIES = frozenset({
    "rclpy", "matplotlib", "statsmodels", "distributed", "dask", "SALib", "foxglove",
    "websockets", "pyarrow", "pandas", "scipy", "numba", "playwright", "launch", "launch_ros",
    "diagnostic_msgs", "std_srvs", "std_msgs", "preterm_lung_msgs", "rosgraph_msgs",
    "builtin_interfaces", "mcap_ros2", "bokeh", "ctypes"})
#: ... the command modules (``preterm-lung --help`` would load rclpy, Dask, pandas and
#: pyarrow: 3.5 s instead of 2.2 s, measured), and three import cycles, each named.
LAZY_MODULES = {
    "cli/": "start-up of every command",
    "model/ranges.py": "params imports ranges (Range); all_ranges() reads params",
    "control/protocol.py": "policies subclass protocol.Policy; make_policy reads policies",
}


def _function_imports(path: Path) -> list[tuple[int, str, bool]]:
    """(line, top module, inside try/TYPE_CHECKING) of every import inside a function."""
    found: list[tuple[int, str, bool]] = []

    def walk(node: ast.AST, in_function: bool, guarded: bool) -> None:
        for child in ast.iter_child_nodes(node):
            fn = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            guard = guarded or isinstance(child, ast.Try) or (
                isinstance(child, ast.If) and isinstance(child.test, ast.Name)
                and child.test.id == "TYPE_CHECKING")
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                if isinstance(child, ast.Import):
                    top = child.names[0].name.split(".")[0]
                else:
                    top = "." if child.level else (child.module or "").split(".")[0]
                found.append((child.lineno, top, guarded))
            walk(child, fn, guard)

    walk(ast.parse(path.read_text()), False, False)
    return found


def test_imports_sit_at_module_top_unless_a_reason_is_written() -> None:
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if any(rel.startswith(k) for k in LAZY_MODULES):
            continue
        for line, top, guarded in _function_imports(path):
            if not guarded and top not in LAZY_LIBRARIES:
                offenders.append(f"{rel}:{line} ({top})")
    assert offenders == []
