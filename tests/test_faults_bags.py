"""Fault matrix, recordings: corrupt chunks, foreign bags, bad files, closed pipes (issue 8).

Real processes (``preterm-lung analyze`` / ``replay``) on real files: a bag
recorded by ``preterm-lung simulate s3 --record`` (about 0.30 h to failure,
19 chunks of 60 simulated seconds) with one bit flipped inside chunk k, bags
written by another tool, broken metadata.yaml files.  Expected figures come
from the intact recording itself (the model may change; the reader must not
lose or invent breaths).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import REPO
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from preterm_lung_sim.recording.bag_reader import open_bag
from preterm_lung_sim.recording.definitions import BREATH_METRICS, schema_text

_SCRIPT = REPO / ".venv" / "bin" / "preterm-lung"
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "preterm_lung_sim.cli.main"]
NS = 1_000_000_000


def run_cli(env: dict[str, str], *args: object,
            timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


def one_error_line(out: subprocess.CompletedProcess, command: str) -> str:
    """Exit 2, nothing on stdout, exactly one ``preterm-lung CMD: error:`` line."""
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"preterm-lung {command}: error: "), out.stderr
    return lines[0]


@dataclass
class Recorded:
    """The intact recording and what the run reported."""

    bag: Path
    breaths: int
    ttf_hours: float
    breath_ns: list[int]  # log time (= end) of every recorded breath
    breaths_in_chunk: dict[int, int]  # chunk start offset -> /breath messages it holds

    def lost(self, chunk_offset: int) -> int:
        return self.breaths_in_chunk[chunk_offset]


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory, ros_env: dict[str, str]) -> Recorded:
    """A real ``simulate s3 --record`` bag."""
    bag = tmp_path_factory.mktemp("faults") / "s3"
    out = run_cli(ros_env, "simulate", "s3", "--record", bag, "--json")
    assert out.returncode == 0, out.stderr
    run = json.loads(out.stdout)
    opened = open_bag(bag)
    times = [t for _, _, t, _ in opened.raw_messages(["/breath"])]
    assert len(times) == run["breaths"] > 600 and run["ttf_hours"] is not None
    chunks = _chunks(bag / "s3_0.mcap")
    views = list(opened.iter_chunks(["/breath"]))  # one per chunk index, in file order
    assert len(views) == len(chunks)
    per_chunk = {c.chunk_start_offset: sum(len(rows) for rows in v.index.values())
                 for c, v in zip(chunks, views, strict=True)}
    assert sum(per_chunk.values()) == len(times)
    return Recorded(bag, run["breaths"], run["ttf_hours"], times, per_chunk)


@pytest.fixture(scope="module")
def s3_bag(s3: Recorded) -> Path:
    return s3.bag


def _chunks(mcap: Path) -> list:
    with open(mcap, "rb") as fp:
        summary = make_reader(fp).get_summary()
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _flipped(src: Path, dst: Path, k: int, *, where: str = "data", cut_summary: bool = False
             ) -> tuple[Path, object]:
    """Copy of bag ``src`` with one bit flipped in chunk k; optionally without its summary."""
    shutil.copytree(src, dst)
    mcap = dst / f"{src.name}_0.mcap"
    chunks = _chunks(mcap)
    ci = chunks[k]
    data = bytearray(mcap.read_bytes())
    if where == "data":  # inside the compressed records
        off = ci.chunk_start_offset + ci.chunk_length // 2
    else:  # the record length: the framing breaks, the scan must resynchronise
        off = ci.chunk_start_offset + 1 + 5
    data[off] ^= 0x10
    if cut_summary:  # as if the recorder died after the last chunk: no summary, no footer
        last = chunks[-1]
        data = data[: last.chunk_start_offset + last.chunk_length + 10]
    mcap.write_bytes(bytes(data))
    return dst, ci


@pytest.mark.parametrize("k,where,cut", [(7, "data", False), (7, "data", True),
                                         (7, "length", True), (0, "data", True)],
                         ids=["crc-indexed", "crc-scan", "framing-scan", "first-chunk-scan"])
def test_corrupt_chunk_is_skipped_and_reported(s3: Recorded, ros_env: dict[str, str],
                                               tmp_path: Path, k: int, where: str,
                                               cut: bool) -> None:
    """A bit flipped in chunk k: every other chunk is read; the lost span is the chunk's.

    Without a summary the first chunk's loss must not take the schemas and
    channels with it (the writer also puts them outside the chunks).
    """
    bag, ci = _flipped(s3.bag, tmp_path / "bad", k, where=where, cut_summary=cut)
    out = run_cli(ros_env, "analyze", bag, "--json", "--csv", tmp_path / "series.csv")
    assert out.returncode == 0, out.stderr  # the failure is after the gap: the TTF is certain
    got = json.loads(out.stdout)
    lost_s = (ci.message_start_time * 1e-9, ci.message_end_time * 1e-9)
    # every breath of the other 18 chunks, including all those after the bad one
    lost = s3.lost(ci.chunk_start_offset)
    assert 50 <= lost <= 61  # ~1 breath per second in s3
    assert got["breaths"] == s3.breaths - lost
    [span] = got["lost_spans"]
    assert span["start_s"] == pytest.approx(lost_s[0], abs=0.02)
    assert span["end_s"] == pytest.approx(lost_s[1], abs=0.02)
    assert got["ttf_hours"] == pytest.approx(s3.ttf_hours, abs=1e-9)
    assert got["ttf_uncertain"] is False
    assert got["truncated"] is cut
    rows = (tmp_path / "series.csv").read_text().splitlines()[1:]
    header = (tmp_path / "series.csv").read_text().splitlines()[0].split(",")
    t_end = [float(r.split(",")[header.index("t_end_s")]) for r in rows]
    assert not any(lost_s[0] < t <= lost_s[1] for t in t_end)  # nothing invented in the gap
    assert max(t_end) == pytest.approx(s3.breath_ns[-1] / NS, abs=1e-6)  # up to the last
    assert f"lost simulated {lost_s[0]:.2f} s" in out.stderr
    assert "Traceback" not in out.stderr
    if k == 7 and where == "data" and not cut:  # figures: lost span shaded, lines broken
        plots = run_cli(ros_env, "analyze", bag, "--plot", tmp_path / "figs")
        assert plots.returncode == 0, plots.stderr
        assert len(list((tmp_path / "figs").glob("*.png"))) == 4


def test_corrupt_chunk_over_the_failure_makes_ttf_uncertain(s3: Recorded,
                                                            ros_env: dict[str, str],
                                                            tmp_path: Path) -> None:
    """The chunk holding the failing breath is lost: exit 3 and the interval, not 'not reached'."""
    chunks = _chunks(s3.bag / "s3_0.mcap")
    fail_ns = s3.breath_ns[-1]  # the run stops at the failing breath
    assert fail_ns / 3.6e12 == pytest.approx(s3.ttf_hours, abs=1e-9)
    k = next(i for i, c in enumerate(chunks)
             if c.message_start_time <= fail_ns <= c.message_end_time)
    bag, ci = _flipped(s3.bag, tmp_path / "bad", k)
    out = run_cli(ros_env, "analyze", bag, "--json")
    assert out.returncode == 3, out.stderr
    got = json.loads(out.stdout)
    assert got["ttf_uncertain"] is True and got["ttf_hours"] is None
    lo, hi = got["ttf_bounds_hours"]
    assert lo <= ci.message_start_time / 3.6e12 + 1e-9 and hi is None
    assert "time to failure uncertain" in out.stderr
    text = run_cli(ros_env, "analyze", bag)
    assert text.returncode == 3
    assert "UNCERTAIN" in text.stdout and "not reached" not in text.stdout


def test_corrupt_chunk_random_flips_never_lose_other_chunks(s3: Recorded,
                                                            tmp_path: Path) -> None:
    """Bits flipped anywhere in a chunk (header or data): at most that chunk is lost."""
    import random

    from preterm_lung_sim.recording.analysis import analyze_bag

    mcap = s3.bag / "s3_0.mcap"
    original = mcap.read_bytes()
    chunks = _chunks(mcap)
    rng = random.Random(8)
    for trial in range(8):
        ci = chunks[rng.randrange(1, len(chunks) - 2)]
        off = ci.chunk_start_offset + (rng.randrange(0, 60) if trial % 2 else
                                       rng.randrange(60, ci.chunk_length))
        data = bytearray(original)
        data[off] ^= 1 << rng.randrange(8)
        path = tmp_path / f"flip{trial}.mcap"
        path.write_bytes(bytes(data))
        result = analyze_bag(path)
        assert len(result.gaps) <= 1
        lost = sum(s3.lost(g.offset) for g in result.gaps)
        assert lost <= 61 and result.breaths == s3.breaths - lost, (trial, result.gaps)


# ------------------------------------------------------------------ foreign bags
def _cdr_float64(value: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", value)


def _cdr_string(text: str) -> bytes:
    raw = text.encode() + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw


def _write_foreign(path: Path, topics: dict[str, tuple[str, str, list[bytes]]]) -> Path:
    """An MCAP (profile ros2, ros2msg, cdr) as another tool would write it."""
    with open(path, "wb") as fp:
        w = McapWriter(fp)
        w.start(profile="ros2", library="another tool")
        for topic, (msgtype, text, payloads) in topics.items():
            sid = w.register_schema(msgtype, "ros2msg", text.encode())
            cid = w.register_channel(topic, "cdr", sid)
            for i, payload in enumerate(payloads):
                w.add_message(cid, (i + 1) * 10**9, payload, (i + 1) * 10**9, sequence=i)
        w.finish()
    return path


FLOAT64 = ("std_msgs/msg/Float64", "float64 data\n")


def test_float64_on_state_and_breath_is_refused(ros_env: dict[str, str], tmp_path: Path) -> None:
    bag = _write_foreign(tmp_path / "f64.mcap", {
        "/state": (*FLOAT64, [_cdr_float64(1.0)] * 5),
        "/breath": (*FLOAT64, [_cdr_float64(2.0)] * 5),
    })
    line = one_error_line(run_cli(ros_env, "analyze", bag), "analyze")
    assert "nothing to analyse" in line and "/state has type std_msgs/msg/Float64" in line
    assert "/breath has type std_msgs/msg/Float64" in line


def test_other_breathmetrics_definition_is_refused(ros_env: dict[str, str],
                                                   tmp_path: Path) -> None:
    """Our type name with another definition: refused, no invented TTF."""
    text = "float64 volume\nbool failed_flag\n"
    payload = b"\x00\x01\x00\x00" + struct.pack("<d?", 1.0, True)
    bag = _write_foreign(tmp_path / "other.mcap",
                         {"/breath": (BREATH_METRICS, text, [payload] * 10)})
    line = one_error_line(run_cli(ros_env, "analyze", bag, "--json"), "analyze")
    assert "definition differs from ours" in line and "missing" in line


def test_chatter_only_is_refused(ros_env: dict[str, str], tmp_path: Path) -> None:
    bag = _write_foreign(tmp_path / "chatter.mcap", {
        "/chatter": ("std_msgs/msg/String", "string data\n", [_cdr_string("hello")] * 3),
    })
    line = one_error_line(run_cli(ros_env, "analyze", bag), "analyze")
    assert "nothing to analyse" in line and "/chatter (std_msgs/msg/String)" in line


def test_foreign_topic_beside_ours_is_named(s3: Recorded, ros_env: dict[str, str],
                                            tmp_path: Path) -> None:
    """Our /breath plus someone's /chatter: analysed, with a warning naming what was skipped."""
    payloads = [data for _, _, _, data in open_bag(s3.bag).raw_messages(["/breath"])]
    bag = _write_foreign(tmp_path / "mixed.mcap", {
        "/breath": (BREATH_METRICS, schema_text(BREATH_METRICS), payloads),
        "/chatter": ("std_msgs/msg/String", "string data\n", [_cdr_string("hi")] * 3),
    })
    out = run_cli(ros_env, "analyze", bag, "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["breaths"] == s3.breaths and got["ttf_hours"] == pytest.approx(s3.ttf_hours)
    assert "ignored topics that are not the patient's: /chatter (std_msgs/msg/String)" in (
        out.stderr)


# ------------------------------------------------------------------ bad files
def _binary_metadata(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    (dst / "metadata.yaml").write_bytes(b"\xff\xfe\x00\x01" + os.urandom(2000))
    return dst


def test_binary_metadata_yaml(s3: Recorded, ros_env: dict[str, str], tmp_path: Path) -> None:
    bag = _binary_metadata(s3.bag, tmp_path / "binmeta")
    line = one_error_line(run_cli(ros_env, "analyze", bag), "analyze")
    assert "metadata.yaml is not a text file" in line
    line = one_error_line(run_cli(ros_env, "replay", bag), "replay")
    assert "metadata.yaml is not a text file" in line
    direct = run_cli(ros_env, "analyze", bag / "s3_0.mcap", "--json")  # the hint works
    assert direct.returncode == 0, direct.stderr
    assert json.loads(direct.stdout)["breaths"] == s3.breaths


@pytest.mark.parametrize("args,needle", [
    (("--delay", "inf"), "--delay must be between 0 and"),
    (("--delay", "nan"), "--delay must be between 0 and"),
    (("--delay", "-1"), "--delay must be between 0 and"),
    (("--rate", "inf"), "--rate must be a finite number > 0"),
    (("--rate", "nan"), "--rate must be a finite number > 0"),
    (("--rate", "0"), "--rate must be a finite number > 0"),
    (("--wait-for-subscribers", "-3"), "--wait-for-subscribers must be >= 0"),
    (("--topics", "/nope"), "topics not in"),
])
def test_replay_bad_options(args: tuple[str, ...], needle: str, s3_bag: Path,
                            ros_env: dict[str, str]) -> None:
    line = one_error_line(run_cli(ros_env, "replay", s3_bag, *args), "replay")
    assert needle in line


@pytest.mark.parametrize("kind", ["missing", "empty", "random", "text", "dir_without_mcap"])
def test_unusable_files_one_line(kind: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    """(Held before issue 8; kept in the matrix.)"""
    path = tmp_path / kind
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "random":
        path.write_bytes(os.urandom(4096))
    elif kind == "text":
        path.write_text("not a bag\n")
    elif kind == "dir_without_mcap":
        path.mkdir()
        (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    for command in ("analyze", "replay"):
        one_error_line(run_cli(ros_env, command, path), command)


def test_truncated_bag_reports_what_it_holds(s3: Recorded, ros_env: dict[str, str],
                                             tmp_path: Path) -> None:
    """(Held before issue 8.) Cut in the middle, as after kill -9: exit 0, says truncated."""
    data = (s3.bag / "s3_0.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    out = run_cli(ros_env, "analyze", tmp_path / "cut.mcap", "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["truncated"] is True and got["lost_spans"] == []
    assert 300 < got["breaths"] < s3.breaths
    assert "is truncated" in out.stderr


@pytest.mark.parametrize("fmt", [(), ("--json",)], ids=["text", "json"])
def test_analyze_into_closed_pipe_is_quiet(fmt: tuple[str, ...], s3_bag: Path,
                                           ros_env: dict[str, str]) -> None:
    """``analyze BAG | head`` when head has gone: no traceback, exit 141 (as coreutils)."""
    proc = subprocess.Popen([*CLI, "analyze", str(s3_bag), *fmt], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO, env=ros_env)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipe" not in err and "Exception" not in err


# ------------------------------------------------------------------ replay over a gap
@pytest.mark.ros
def test_replay_skips_corrupt_chunk_with_warning(s3: Recorded, ros_env: dict[str, str],
                                                 tmp_path: Path) -> None:
    """replay publishes every readable chunk and names the span it skips."""
    pytest.importorskip("rclpy")
    bag, ci = _flipped(s3.bag, tmp_path / "bad", 7)
    out = run_cli(ros_env, "replay", bag, "--topics", "/breath", "--rate", "20000",
                  "--delay", "0")
    assert out.returncode == 0, out.stderr
    lost_s = (ci.message_start_time * 1e-9, ci.message_end_time * 1e-9)
    expected = s3.breaths - s3.lost(ci.chunk_start_offset)
    assert out.stdout.startswith(f"replayed {expected} messages from {bag}; skipped 1 corrupt")
    assert f"skipping simulated {lost_s[0]:.2f}-{lost_s[1]:.2f} s" in out.stderr
    assert "Traceback" not in out.stderr


def test_cli_does_not_import_nodes_and_nodes_not_cli(ros_env: dict[str, str]) -> None:
    """The replay implementation lives in recording/: no import circle between cli and nodes."""
    code = ("import sys, importlib; importlib.import_module(sys.argv[1]); "
            "print(sorted({m.split('.')[1] for m in sys.modules "
            "if m.startswith('preterm_lung_sim.') and m.count('.') >= 1}))")
    for module, forbidden in (("preterm_lung_sim.cli.recording_cmds", "nodes"),
                              ("preterm_lung_sim.cli.main", "nodes"),
                              ("preterm_lung_sim.nodes.replay_node", "cli")):
        out = subprocess.run([sys.executable, "-c", code, module], capture_output=True,
                             text=True, env=ros_env, timeout=60, check=True)
        assert forbidden not in out.stdout, (module, out.stdout)


def test_state_only_bag_drops_the_breaths_cut_by_a_lost_span(tmp_path: Path) -> None:
    """Breaths recomputed from /state: the ones cut by the lost span are dropped, not half-read."""
    from preterm_lung_sim.model.scenarios import TABLE5, scenario_params
    from preterm_lung_sim.recording.analysis import analyze_bag
    from preterm_lung_sim.recording.batch import record_run

    record_run(scenario_params(TABLE5["s3"], "constant"), tmp_path / "b",
               max_hours=0.1, topics=["/state", "/clock"], chunk_s=90.25)  # cut mid-breath
    good = analyze_bag(tmp_path / "b")
    assert good.source == "state" and good.breaths > 300
    mcap = tmp_path / "b" / "b_0.mcap"
    ci = _chunks(mcap)[1]
    assert ci.message_start_time % NS and ci.message_end_time % NS  # not at breath ends
    data = bytearray(mcap.read_bytes())
    data[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x10
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    bad = analyze_bag(tmp_path / "bad.mcap")
    [gap] = bad.gaps
    assert (gap.start_ns, gap.end_ns) == (ci.message_start_time, ci.message_end_time)
    ref = {int(i): k for k, i in enumerate(good.series["breath_index"])}
    for name in ("tidal_volume_ml", "eelv_ml", "f_rec_ei", "t_end_s"):
        got = bad.series[name]
        want = good.series[name][[ref[int(i)] for i in bad.series["breath_index"]]]
        assert list(got) == list(want), name  # every breath kept is exactly the intact one
    lost = good.breaths - bad.breaths
    span_s = (ci.message_end_time - ci.message_start_time) / NS
    assert span_s - 1 <= lost <= span_s + 2  # the chunk's breaths plus the two it cut
