"""preterm-lung fit: reading and checking recordings; bad input is one line and exit 2."""

from __future__ import annotations

import numpy as np
import pytest

from preterm_lung_sim.cli.main import main
from preterm_lung_sim.fitting import data as fd
from preterm_lung_sim.fitting.errors import FitError

RATE_HZ = 100.0


def _breathing(seconds: float = 8.0, rate_hz: float = RATE_HZ) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    return t, 20.0 * np.sin(2.0 * np.pi * t) + 3.0 * np.sin(4.0 * np.pi * t + 0.3)


def _csv(path, t, p_ao, flow, p_es=None, header=True):  # type: ignore[no-untyped-def]
    cols = [t, p_ao, flow] + ([p_es] if p_es is not None else [])
    np.savetxt(path, np.column_stack(cols), delimiter=",", fmt="%.9g",
               header="time,P_ao,flow" + (",P_es" if p_es is not None else "") if header
               else "", comments="")
    return path


def test_csv_with_and_without_header(tmp_path):
    t, f = _breathing()
    a = fd.read_csv(_csv(tmp_path / "a.csv", t, 0 * t, f, -f / 10))
    b = fd.read_csv(_csv(tmp_path / "b.csv", t, 0 * t, f, header=False))
    assert a.p_es is not None and b.p_es is None
    np.testing.assert_allclose(a.flow.values, b.flow.values)
    prep = fd.prepare(a)
    assert prep.channels == ["flow", "p_es"]
    assert abs(prep.period_s - 1.0) < 1e-3
    assert prep.p_ao_levels == [(0.0, 0.0)]
    assert any("first" in n and "not fitted" in n for n in prep.notes)


def test_csv_missing_column_is_one_line(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("time,flow\n0,1\n0.01,2\n")
    with pytest.raises(FitError, match="no p_ao column"):
        fd.read_csv(path)


def test_nan_gaps_and_clipping_are_dropped_and_reported():
    t, f = _breathing(20.0)
    f = f.copy()
    f[300:340] = np.nan  # a 0.4 s gap
    top = np.percentile(f[np.isfinite(f)], 97)
    f = np.where(f > top, top, f)  # saturation at the top of inspiration
    rec = fd.Recording("mem", fd.Channel("flow", t, f), fd.Channel("p_ao", t, 0 * t))
    prep = fd.prepare(rec)
    assert not prep.flow_ok[np.isnan(prep.flow_ml_s)].any()
    notes = " ".join(prep.notes)
    assert "40 NaN samples" in notes and "1 gaps" in notes
    assert "clipped samples" in notes
    np.testing.assert_allclose(prep.flow_ml_s[~prep.flow_ok & np.isfinite(prep.flow_ml_s)], top)


def test_an_onset_lost_in_a_nan_gap_does_not_change_the_breath_period():
    t, f = _breathing(20.0)
    f = f.copy()
    f[470:560] = np.nan  # 4.7-5.6 s: the inspiration onset near 5 s is lost
    rec = fd.Recording("mem", fd.Channel("flow", t, f), fd.Channel("p_ao", t, 0 * t))
    prep = fd.prepare(rec)
    assert len(prep.onsets_s) == 18  # 19 breaths in the span, one onset lost
    assert abs(prep.period_s - 1.0) < 1e-3, prep.period_s  # (onsets - 1) gave 1.06 s


def test_pressure_at_another_rate_is_resampled_and_steps_become_levels():
    t, f = _breathing(20.0)
    tp = np.arange(0.0, 20.0, 0.1)  # 10 Hz pressure
    p = np.where(tp < 10.0, 0.0, 5.0)
    rec = fd.Recording("mem", fd.Channel("flow", t, f), fd.Channel("p_ao", tp, p))
    prep = fd.prepare(rec)
    assert any("P_ao resampled from 10 Hz" in n for n in prep.notes)
    assert prep.p_ao_levels[0][1] == 0.0 and prep.p_ao_levels[-1][1] == 5.0
    assert abs(prep.p_ao_levels[-1][0] + prep.t_origin_s - 10.0) < 0.6


@pytest.mark.parametrize("case, match", [
    ("short", "too short"),
    ("flat", "flat"),
    ("clipped", "missing or clipped"),
    ("all_nan", "no valid samples"),
    ("slow_pes", "samples per breath"),
    ("irregular", "irregular"),
])
def test_bad_input_raises_fit_error(case, match):
    t, f = _breathing(20.0)
    p_es = None
    if case == "short":
        t, f = t[:60], f[:60]
    elif case == "flat":
        f = np.full_like(f, 3.0)
    elif case == "clipped":
        f = np.clip(f, -1.0, 1.0)
    elif case == "all_nan":
        f = np.full_like(f, np.nan)
    elif case == "slow_pes":
        ts = np.arange(0.0, 20.0, 0.2)  # 5 Hz: 5 samples per 1 s breath
        p_es = fd.Channel("p_es", ts, np.sin(2 * np.pi * ts))
    elif case == "irregular":
        t = t + np.random.default_rng(0).uniform(0, 0.006, len(t))
    rec = fd.Recording("mem", fd.Channel("flow", t, f), fd.Channel("p_ao", t, 0 * t), p_es)
    with pytest.raises(FitError, match=match):
        fd.prepare(rec)


def _cli(capsys, *argv: str) -> tuple[int, str]:
    code = main(["fit", *argv])
    err = capsys.readouterr().err
    return code, err


@pytest.mark.parametrize("case, match", [
    ("short", "too short"), ("flat", "flat"), ("missing", "no such file"),
    ("edf", "as EDF/BDF"), ("header", "no time, p_ao, flow column"),
    ("clipped", "missing or clipped"), ("nan", "missing or clipped"),
    ("irregular", "irregular"), ("no_flow_column", "no flow column"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, case, match):
    t, f = _breathing(20.0)
    if case == "short":
        path = _csv(tmp_path / "s.csv", t[:50], 0 * t[:50], f[:50])
    elif case == "flat":
        path = _csv(tmp_path / "f.csv", t, 0 * t, 0 * t)
    elif case == "clipped":  # a saturated sensor: most samples at its two extremes
        path = _csv(tmp_path / "c.csv", t, 0 * t, np.clip(f, -1.0, 1.0))
    elif case == "nan":  # 60% of the flow samples missing
        path = _csv(tmp_path / "n.csv", t, 0 * t, np.where(t % 1.0 < 0.6, np.nan, f))
    elif case == "irregular":
        tj = t + np.random.default_rng(0).uniform(0, 0.006, len(t))
        path = _csv(tmp_path / "i.csv", tj, 0 * t, f)
    elif case == "no_flow_column":
        path = tmp_path / "p.csv"
        path.write_text("time,P_ao\n0,0\n0.01,0\n")
    elif case == "missing":
        path = tmp_path / "nope.csv"
    elif case == "edf":
        path = tmp_path / "x.edf"
        path.write_bytes(b"0       ")
    else:
        path = tmp_path / "h.csv"
        path.write_text("a,b\n1,2\n")
    code, err = _cli(capsys, str(path), "--out", str(tmp_path / "out"))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("preterm-lung fit: error: ")
    assert "Traceback" not in err
    assert match in lines[0], lines[0]


def test_cli_bag_without_the_topics_is_one_line(tmp_path, capsys):
    bag = tmp_path / "bag"
    assert main(["simulate", "high_cw", "--record", str(bag), "--max-hours", "0.001"]) == 0
    capsys.readouterr()
    for option, topic in (("--flow-topic", "/nope"), ("--pressure-topic", "/nope"),
                          ("--pes-topic", "/nope")):
        code, err = _cli(capsys, str(bag), option, topic, "--out", str(tmp_path / "o"))
        assert code == 2, option
        assert len(err.strip().splitlines()) == 1 and "/nope" in err
    code, err = _cli(capsys, str(bag), "--flow-topic", "/state:no_such_field",
                     "--out", str(tmp_path / "o"))
    assert code == 2 and "no_such_field" in err
    short = tmp_path / "short"  # 1.4 s: one inspiration onset, no complete breath
    assert main(["simulate", "high_cw", "--record", str(short), "--max-hours", "0.0004"]) == 0
    capsys.readouterr()
    code, err = _cli(capsys, str(short), "--out", str(tmp_path / "o"))
    assert code == 2 and "too short" in err, err


def test_bag_channels_match_the_state_topic(tmp_path, capsys):
    bag = tmp_path / "bag"
    assert main(["simulate", "high_cw", "--record", str(bag), "--max-hours", "0.002"]) == 0
    rec = fd.read_recording(bag, pes="/state:p_pl_cmh2o")
    alt = fd.read_recording(bag, flow="/flow", pes="/pleural_pressure")
    assert rec.flow is not None and alt.flow is not None and rec.p_es is not None
    np.testing.assert_array_equal(rec.flow.values, alt.flow.values)
    np.testing.assert_allclose(rec.flow.t_s, alt.flow.t_s, atol=1e-9)
    assert abs(rec.flow.rate_hz - 100.0) < 1e-6
    prep = fd.prepare(rec)
    assert prep.channels == ["flow", "p_es"]
