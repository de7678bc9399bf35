"""Fault matrix, parameter and scenario files given to the CLI (issue 8 items 5-7).

Each bad input gives one line naming the input and exit 2, never a traceback;
loading time grows linearly with the file size.  (Empty files and ``/**: {}``
are the lead's choice of behaviour, shared with the node: not tested here.)
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO

from preterm_lung_sim.model.params import MAX_PARAMETER_FILE_BYTES, ParameterError, load_params

_SCRIPT = REPO / ".venv" / "bin" / "preterm-lung"
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "preterm_lung_sim.cli.main"]
HEAD = "/**:\n  ros__parameters:\n"


def run_cli(env: dict[str, str], *args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env=env)


def one_error_line(out: subprocess.CompletedProcess, command: str) -> str:
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr[-2000:])
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"preterm-lung {command}: error: "), (
        out.stderr[-2000:])
    assert "Traceback" not in out.stderr
    return lines[0]


def _deep(levels: int) -> str:
    return HEAD + "".join("  " * (i + 2) + f"g{i}:\n" for i in range(levels)) + (
        "  " * (levels + 2) + "leaf: 1\n")


#: (name, file content, text the one-line error must contain)
PARAM_FILES = [
    ("binary", b"\x7fELF\x02\x01\x01\x00\xff\xfe" + bytes(range(256)),
     r"not a text \(UTF-8\) file"),
    ("deep_nesting_1200", _deep(1200).encode(), "nested too deeply|not valid YAML"),
    ("deep_nesting_3000", _deep(3000).encode(), "nested too deeply|not valid YAML"),
    ("huge_list_value", (HEAD + "    lung:\n      gamma: [" + ", ".join(["1.0"] * 50000)
                         + "]\n").encode(), "must be a number"),
    # held before issue 8, kept in the matrix:
    ("invalid_yaml", b"/**: [unclosed\n", "not valid YAML"),
    ("no_ros_parameters", b"lung: 3\n", "ros__parameters|unknown parameter 'lung'"),
    ("out_of_range", (HEAD + "    chest_wall:\n      d_w_cmh2o: -1.0\n").encode(),
     r"outside the allowed range \(0, 100\]"),
    ("unknown_parameter", (HEAD + "    lung:\n      gama: 1.0\n").encode(),
     "unknown parameter 'lung.gama'"),
    ("wrong_type", (HEAD + "    lung:\n      gamma: 'high'\n").encode(), "must be a number"),
    ("other_node", b"/cpap_controller:\n  ros__parameters:\n    trigger_frec: 0.9\n",
     "unknown parameter 'trigger_frec'"),
]


#: ``simulate FILE`` reads scenario files through its own loader: the new cases again.
SCENARIO_CASES = ("binary", "deep_nesting_3000", "huge_list_value", "invalid_yaml", "other_node")
CASES = [("steady-state", *p) for p in PARAM_FILES] + [
    ("simulate", *p) for p in PARAM_FILES if p[0] in SCENARIO_CASES
]


@pytest.mark.parametrize("command,name,content,needle", CASES,
                         ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_bad_parameter_file_one_line(command: str, name: str, content: bytes, needle: str,
                                     ros_env: dict[str, str], tmp_path: Path) -> None:
    path = tmp_path / f"{name}.yaml"
    path.write_bytes(content)
    line = one_error_line(run_cli(ros_env, command, path), command)
    assert re.search(needle, line), line
    assert str(path) in line


def test_huge_value_is_not_echoed_whole(tmp_path: Path) -> None:
    """A 250 kB value in the message is cut (``load_params``; the CLI's scenario resolver
    ``interface.scenario`` builds its own message)."""
    path = tmp_path / "huge.yaml"
    path.write_text(HEAD + "    lung:\n      gamma: [" + ", ".join(["1.0"] * 50000) + "]\n")
    with pytest.raises(ParameterError) as info:
        load_params(path)
    assert len(str(info.value)) < 400 and str(path) in str(info.value)


def test_missing_and_directory_inputs(ros_env: dict[str, str], tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    line = one_error_line(run_cli(ros_env, "steady-state", missing), "steady-state")
    assert line.endswith(f"cannot read '{missing}': no such file")
    line = one_error_line(run_cli(ros_env, "simulate", missing), "simulate")
    assert line.endswith(f"cannot read '{missing}': no such file")  # one resolver, one message
    line = one_error_line(run_cli(ros_env, "simulate", tmp_path), "simulate")
    assert f"scenario '{tmp_path}' is a directory" in line
    line = one_error_line(run_cli(ros_env, "steady-state", tmp_path), "steady-state")
    assert f"'{tmp_path}' is a directory" in line
    line = one_error_line(run_cli(ros_env, "simulate", "s99"), "simulate")
    assert "unknown scenario 's99'" in line  # (held before)


def test_oversized_file_refused_before_reading(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    with open(path, "wb") as fp:
        fp.truncate(MAX_PARAMETER_FILE_BYTES + 1)  # sparse: refused from its size alone
    t0 = time.monotonic()
    with pytest.raises(ParameterError, match="parameter files are limited to"):
        load_params(path)
    assert time.monotonic() - t0 < 1.0


def _many_nodes(path: Path, n: int) -> Path:
    """n valid node sections (all merged and validated)."""
    with open(path, "w") as fp:
        for i in range(n):
            fp.write(f"/bed{i}:\n  ros__parameters:\n    lung:\n      gamma: 1.0\n"
                     f"    chest_wall:\n      d_w_cmh2o: 0.48\n")
    return path


def _one_node_many_keys(path: Path, n: int) -> Path:
    """One node with n keys in one flow mapping (the shape rcl's parser is quadratic in)."""
    path.write_text(HEAD + "    lung: {" + ", ".join(f"k{i}: {i}" for i in range(n)) + "}\n")
    return path


def _load_time(path: Path) -> float:
    best = float("inf")
    for _ in range(2):
        t0 = time.perf_counter()
        try:
            load_params(path)
        except ParameterError:
            pass  # the many-keys file is invalid: loading + validation up to the first key
        best = min(best, time.perf_counter() - t0)
    return best


@pytest.mark.slow
@pytest.mark.parametrize("make", [_many_nodes, _one_node_many_keys])
def test_loading_time_is_linear_in_file_size(make, tmp_path: Path) -> None:
    """~2 MB vs ~200 KB: about 10x the time (it was quadratic: 100x would fail this)."""
    n_small = 2500 if make is _many_nodes else 14000
    small = make(tmp_path / "small.yaml", n_small)
    large = make(tmp_path / "large.yaml", n_small * 10)
    assert 1.5e5 < small.stat().st_size < 3e5 and 1.5e6 < large.stat().st_size < 3e6
    if make is _many_nodes:
        assert load_params(large).lung.gamma == 1.0  # valid: merged and validated
    ratio = _load_time(large) / _load_time(small)
    assert ratio < 30, ratio
