"""The package as committed at a git revision, beside the current one: same-run A/B benches.

``extract`` writes ``src/preterm_lung_sim/preterm_lung_sim`` at a revision (``git
archive``) to ``INTO/preterm_lung_sim`` and, with ``config=True``, the repository's
``config/`` to ``INTO/config`` (``model.scenarios.config_dir()`` finds it there).
``python_env`` is the environment whose Python imports that package first (PYTHONPATH
before the workspace's copies), so the CLI and the installed executables -- entry-point
scripts that import ``preterm_lung_sim.<module>`` -- run the extracted code;
``imported_from`` checks that they do.

Used by ``node_speed.py`` (``--baseline-rev``, ``--baseline-tree``), ``trial_speed.py``
(``--baseline-tree``) and ``population_trial.py`` (``--baseline-rev``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "src/preterm_lung_sim/preterm_lung_sim"


def _untar(rev: str, path: str, into: Path, strip: int) -> None:
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, path], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into), f"--strip-components={strip}"],
                   input=archive, check=True)


def extract(rev: str, into: Path, *, config: bool = False, folders: Iterable[str] = (),
            folders_rev: str | None = None) -> Path:
    """The package at ``rev`` under ``into`` (``into/preterm_lung_sim``); its ``folders``
    (e.g. ``nodes``) from ``folders_rev`` instead; ``config/`` at ``rev`` if ``config``.
    ``subprocess.CalledProcessError`` (``stderr``: git's message) for an unknown revision."""
    into.mkdir(parents=True)
    _untar(rev, PACKAGE, into, 2)
    if folders_rev is not None:
        for folder in folders:
            for f in (into / "preterm_lung_sim" / folder).glob("*.py"):
                f.unlink()
            _untar(folders_rev, f"{PACKAGE}/{folder}", into, 2)
    if config:
        _untar(rev, "config", into, 0)
    return into


def python_env(package_parent: Path, env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with ``package_parent`` first on PYTHONPATH."""
    out = dict(os.environ if env is None else env)
    out["PYTHONPATH"] = os.pathsep.join(p for p in (str(package_parent),
                                                    out.get("PYTHONPATH", "")) if p)
    return out


def imported_from(env: Mapping[str, str], *modules: str) -> list[Path]:
    """Where a Python started with ``env`` imports ``modules`` from (the files)."""
    code = ("import importlib, sys\n"
            "for m in sys.argv[1:]: print(importlib.import_module(m).__file__)")
    out = subprocess.run([sys.executable, "-c", code, *modules], env=dict(env), check=True,
                         capture_output=True, text=True).stdout
    return [Path(line) for line in out.splitlines()]


def check_imports(package_parent: Path, env: Mapping[str, str], *modules: str) -> None:
    """SystemExit unless ``modules`` come from ``package_parent`` under ``env``."""
    for path in imported_from(env, *modules):
        if package_parent.resolve() not in path.resolve().parents:
            raise SystemExit(f"{path} is not under {package_parent}: the build would not "
                             "run the extracted package")
