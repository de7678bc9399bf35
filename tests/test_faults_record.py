"""Fault matrix, batch recording (``simulate --record``) on small, full and read-only disks.

Real processes writing to real file systems: a tmpfs mounted for the test
(skipped with the reason where the machine cannot mount one).  The node's own
recording faults are covered with the node's tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from conftest import REPO

_SCRIPT = REPO / ".venv" / "bin" / "preterm-lung"
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "preterm_lung_sim.cli.main"]


def run_cli(env: dict[str, str], *args: object) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=REPO, env=env)


def error_lines(out: subprocess.CompletedProcess, command: str) -> list[str]:
    """Exit 2, no traceback; the ``error:`` lines (warnings may precede them)."""
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert "Traceback" not in out.stderr
    return [line for line in out.stderr.splitlines()
            if line.startswith(f"preterm-lung {command}: error: ")]


@contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False) -> Iterator[Path]:
    """A tmpfs of ``size`` at ``path`` (skip the test where mounting is not possible)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_disk_full_mid_run_leaves_a_readable_bag(ros_env: dict[str, str],
                                                 tmp_path: Path) -> None:
    """20 MB for a 0.30 h run (~26 MB): one error line, exit 2, a readable bag, no temp files."""
    with tmpfs(tmp_path / "mnt", "20m") as mnt:
        bag = mnt / "bag"
        out = run_cli(ros_env, "simulate", "s3", "--record", bag)
        [line] = error_lines(out, "simulate")
        assert "No space left on device" in line
        assert "may need up to" in out.stderr  # warned at start: the run may not fit
        names = sorted(p.name for p in bag.iterdir())
        assert names == ["bag_0.mcap", "metadata.yaml"], names  # no .metadata.yaml.tmp
        analysed = run_cli(ros_env, "analyze", bag, "--json")
        assert analysed.returncode == 0, analysed.stderr
        got = json.loads(analysed.stdout)
        assert got["breaths"] > 500 and got["lost_spans"] == []
        assert got["truncated"] is False  # finalised: summary and footer after the last chunk
        assert "the bag was finalised with the data up to" in line
        assert got["metadata"]["parameters"]


def test_short_run_on_a_small_disk_is_not_refused(ros_env: dict[str, str],
                                                  tmp_path: Path) -> None:
    """The need is estimated from the run length: 3 simulated minutes fit in 20 MB."""
    with tmpfs(tmp_path / "mnt", "20m") as mnt:
        out = run_cli(ros_env, "simulate", "s3", "--max-hours", "0.05", "--record",
                      mnt / "bag", "--json")
        assert out.returncode == 0, out.stderr
        assert "may need" not in out.stderr
        assert json.loads(out.stdout)["breaths"] == 180


def test_disk_too_small_for_a_minute_is_refused_at_start(ros_env: dict[str, str],
                                                         tmp_path: Path) -> None:
    with tmpfs(tmp_path / "mnt", "1m") as mnt:
        out = run_cli(ros_env, "simulate", "s3", "--record", mnt / "bag")
        [line] = error_lines(out, "simulate")
        assert "MB free" in line and "less than one simulated minute needs" in line
        assert not (mnt / "bag").exists()


def test_read_only_file_system_is_named_as_such(ros_env: dict[str, str],
                                               tmp_path: Path) -> None:
    with tmpfs(tmp_path / "mnt", "20m", read_only=True) as mnt:
        out = run_cli(ros_env, "simulate", "s3", "--record", mnt / "bag")
        [line] = error_lines(out, "simulate")
        assert "read-only file system" in line.lower()
        assert "free" not in line


@pytest.mark.parametrize("kind", ["non_empty_dir", "file"])
def test_unusable_bag_path(kind: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    """(Held before issue 8; kept in the matrix.)"""
    target = tmp_path / "bag"
    if kind == "non_empty_dir":
        target.mkdir()
        (target / "keep.txt").write_text("x")
        needle = "already exists and is not empty"
    else:
        target.write_text("x")
        needle = "exists and is not a directory"
    out = run_cli(ros_env, "simulate", "s3", "--max-hours", "0.01", "--record", target)
    [line] = error_lines(out, "simulate")
    assert needle in line
