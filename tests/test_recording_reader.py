"""open_bag on truncated, killed and invalid files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from preterm_lung_sim.recording.bag_reader import BagError, open_bag
from preterm_lung_sim.recording.bag_writer import BagWriter

SRC = Path(__file__).resolve().parents[1] / "src" / "preterm_lung_sim"


def _write(bag_dir: Path, n: int = 3000) -> Path:
    with BagWriter(bag_dir, metadata={"scenario": "trunc"}, chunk_size=4096) as w:
        for i in range(n):
            w.write_dict("/volume", i * 10_000_000, {"data": float(i)})
    return w.mcap_path


def _chunk_starts(path: Path) -> list[tuple[int, int, int]]:
    with open(path, "rb") as fp:
        summary = make_reader(fp).get_summary()
    return [
        (c.chunk_start_offset, c.chunk_length, c.message_start_time) for c in summary.chunk_indexes
    ]


@pytest.mark.parametrize("which", [1, 5, -1])
def test_truncated_copy_recovers_complete_chunks(tmp_path: Path, which: int) -> None:
    src = _write(tmp_path / "full")
    chunks = _chunk_starts(src)
    assert len(chunks) > 6
    start, length, first_lost_ns = chunks[which]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: start + length // 2])
    bag = open_bag(cut)
    assert bag.truncated
    assert bag.metadata["run"]["scenario"] == "trunc"
    values = [m.data for _, _, m in bag.messages()]
    expected = first_lost_ns // 10_000_000
    assert values == [float(i) for i in range(expected)]


def test_cut_after_last_chunk_and_before_footer(tmp_path: Path) -> None:
    src = _write(tmp_path / "full", n=500)
    start, length, _ = _chunk_starts(src)[-1]
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + length])
    bag = open_bag(cut)
    assert bag.truncated
    assert len(list(bag.messages())) == 500


def test_sigkill_mid_write(tmp_path: Path) -> None:
    bag_dir = tmp_path / "killed"
    code = (
        "import sys, time\n"
        f"sys.path.insert(0, {str(SRC)!r})\n"
        "from preterm_lung_sim.recording.bag_writer import BagWriter\n"
        f"w = BagWriter({str(bag_dir)!r}, flush_interval_s=0.1)\n"
        "i = 0\n"
        "while True:\n"
        "    w.write_dict('/volume', i * 10_000_000, {'data': float(i)})\n"
        "    i += 1\n"
        "    if i % 200 == 0: time.sleep(0.01)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 20
        mcap = bag_dir / "killed_0.mcap"
        while time.monotonic() < deadline:
            if mcap.exists() and mcap.stat().st_size > 60_000:
                break
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    bag = open_bag(bag_dir)
    assert bag.truncated
    values = [m.data for _, _, m in bag.messages()]
    assert len(values) > 1000
    assert values == [float(i) for i in range(len(values))]
    assert (bag_dir / "metadata.yaml").is_file()


def test_background_flush_without_further_writes(tmp_path: Path) -> None:
    """Buffered messages reach the disk within the flush interval though nothing else comes."""
    w = BagWriter(tmp_path / "idle", flush_interval_s=0.2)
    try:
        for i in range(50):
            w.write_dict("/volume", i * 10_000_000, {"data": float(i)})
        deadline = time.monotonic() + 10
        got: list[float] = []
        while time.monotonic() < deadline:
            got = [m.data for _, _, m in open_bag(tmp_path / "idle").messages()]
            if len(got) == 50:  # (a write may flush the first ones itself when it is due)
                break
            time.sleep(0.05)
        assert got == [float(i) for i in range(50)]
        assert open_bag(tmp_path / "idle").truncated  # still being written
    finally:
        w.close()
    assert not open_bag(tmp_path / "idle").truncated


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such bag"):
        open_bag(tmp_path / "missing")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="empty file"):
        open_bag(tmp_path / "empty.mcap")
    (tmp_path / "random.mcap").write_bytes(os.urandom(4096))
    with pytest.raises(BagError, match="not an MCAP"):
        open_bag(tmp_path / "random.mcap")
    (tmp_path / "notes.txt").write_text("hello, not a bag\n")
    with pytest.raises(BagError, match="not an MCAP"):
        open_bag(tmp_path / "notes.txt")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(BagError, match="no .mcap"):
        open_bag(tmp_path / "emptydir")


def test_corrupt_header(tmp_path: Path) -> None:
    src = _write(tmp_path / "full", n=50)
    data = bytearray(src.read_bytes())
    data[8] = 0x77  # opcode of the first record is no longer Header
    (tmp_path / "bad.mcap").write_bytes(bytes(data[:200]))
    with pytest.raises(BagError, match="corrupt MCAP header"):
        open_bag(tmp_path / "bad.mcap")
    (tmp_path / "magic_only.mcap").write_bytes(bytes(data[:12]))
    with pytest.raises(BagError, match="corrupt MCAP header"):
        open_bag(tmp_path / "magic_only.mcap")


def test_foreign_mcap(tmp_path: Path) -> None:
    path = tmp_path / "json.mcap"
    with open(path, "wb") as fp:
        w = McapWriter(fp)
        w.start(profile="", library="test")
        sid = w.register_schema("Point", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/points", "json", sid)
        w.add_message(cid, 1, b'{"x": 1}', 1)
        w.finish()
    with pytest.raises(BagError, match="foreign"):
        open_bag(path)
    path2 = tmp_path / "json_ros2profile.mcap"
    with open(path2, "wb") as fp:
        w = McapWriter(fp)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("Point", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/points", "json", sid)
        w.add_message(cid, 1, b'{"x": 1}', 1)
        w.finish()
    with pytest.raises(BagError, match="foreign schema"):
        open_bag(path2)
