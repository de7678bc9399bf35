"""The house rules that code review alone would let slip.

* The floors (``.importlinter``, run by ``make gate``): the repository keeps
  them, and an import that runs back up a floor breaks the gate.
* The one loop: nothing but :class:`preterm_lung_sim.runner.engine.Engine`
  builds a :class:`~preterm_lung_sim.model.patient.Patient` (by its name, an alias
  or ``module.Patient``) or moves one through time (``advance``, ``run_breaths``),
  outside the model's own file.
* Imports at module top, unless a written reason applies; a function-level import
  of a library that importing the module loads anyway has none.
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


def _patient_calls(path: Path, root: Path = PACKAGE) -> list[str]:
    """``Patient(...)`` (or an alias, or ``module.Patient(...)``) and ``x.advance(...)`` /
    ``x.run_breaths(...)`` calls in a module."""
    found = []
    tree = ast.parse(path.read_text(), str(path))
    names = {"Patient"} | {a.asname for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                           for a in n.names if a.name == "Patient" and a.asname}
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if (isinstance(func, ast.Name) and func.id in names) or (
                isinstance(func, ast.Attribute) and func.attr == "Patient"):
            found.append(f"{path.relative_to(root)}:{node.lineno} Patient(...)")
        elif isinstance(func, ast.Attribute) and func.attr in TIME_METHODS:
            found.append(f"{path.relative_to(root)}:{node.lineno} .{func.attr}(...)")
    return found


def test_the_patient_scan_sees_aliases(tmp_path: Path) -> None:
    module = tmp_path / "probe.py"
    module.write_text("from .model.patient import Patient as P\nfrom .model import patient"
                      "\n\nP(None)\npatient.Patient(None)\n")
    assert [c.split(" ")[1] for c in _patient_calls(module, tmp_path)] == ["Patient(...)"] * 2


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


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _top_level_imports(name: str) -> tuple[set[str], set[str]]:
    """(package modules, external top-level packages) imported when ``name`` is imported:
    module-level statements only (also in ``try``/``if``), not under TYPE_CHECKING."""
    path = MODULES[name]
    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    internal: set[str] = set()
    external: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or (
                    isinstance(node, ast.If) and isinstance(node.test, ast.Name)
                    and node.test.id == "TYPE_CHECKING"):
                continue
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[:len(here) - node.level + 1] + [node.module or ""]) \
                    if node.level else (node.module or "")
                base = base.rstrip(".")
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            for full in names:
                if full.split(".")[0] != PACKAGE.name:
                    external.add(full.split(".")[0])
                    continue
                parts = full.split(".")
                internal.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
            for field in ("body", "orelse", "handlers", "finalbody"):
                sub = getattr(node, field, None)
                if isinstance(sub, list) and sub and isinstance(sub[0], ast.AST):
                    visit(sub)  # type: ignore[arg-type]

    visit(ast.parse(path.read_text()).body)
    return {m for m in internal if m in MODULES}, external


def _loaded_by_import(name: str) -> set[str]:
    """The external packages importing module ``name`` loads (through the package)."""
    parts = name.split(".")
    todo = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
    seen: set[str] = set()
    external: set[str] = set()
    while todo:
        module = todo.pop()
        if module in seen or module not in MODULES:
            continue
        seen.add(module)
        internal, ext = _top_level_imports(module)
        external |= ext
        todo += internal
    return external


def test_no_function_level_import_of_a_library_the_module_loads_anyway() -> None:
    """A lazy import saves start-up time only if importing the module does not load that
    library already (e.g. rclpy inside a function of a module whose imports pull it in)."""
    offenders = []
    for name, path in sorted(MODULES.items()):
        lazy = {top for _, top, guarded in _function_imports(path)
                if not guarded and top not in (".", PACKAGE.name)}
        if lazy and not path.relative_to(PACKAGE).as_posix().startswith("cli/"):
            loaded = _loaded_by_import(name)
            offenders += [f"{path.relative_to(PACKAGE)} ({top})" for top in lazy & loaded]
    assert offenders == []


def test_the_lazy_import_scan_sees_what_a_module_loads() -> None:
    assert "rclpy" in _loaded_by_import("preterm_lung_sim.trial.bed")  # via nodes._qos
    assert "rclpy" not in _loaded_by_import("preterm_lung_sim.model.patient")
