"""``preterm-lung fit`` on files as a user has them: EDF written by pyedflib, CSV with gaps.

One noisy 24 s high-C_w recording from the engine (CPAP 4 cmH2O) is written

* as EDF (pyedflib): flow in L/min at 100 Hz, airway pressure in mbar at 25 Hz and
  P_es in cmH2O at 50 Hz (mismatched rates and foreign units), and
* as CSV with a NaN gap and the top of every inspiration clipped,

and each is fitted through the CLI (``--prior high_cw --profile 0``, a few seconds):
the units are converted, the slower channels resampled, the NaN and clipped samples
dropped, and the report says so; the CSV's fit also runs a small ``--forecast``. Bad
EDF input is one line and exit 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyedflib
import pytest

from preterm_lung_sim.cli.fit_cmds import _text as fit_text
from preterm_lung_sim.cli.main import main
from preterm_lung_sim.interface.scenario import Scenario, load_scenario
from preterm_lung_sim.model.params import to_flat_dict
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.runner.engine import Engine, SampleCollector, sampled

SECONDS = 24.0
CPAP_CMH2O = 4.0
NOISE_ML_S = 0.5
MBAR_PER_CMH2O = 1.0 / 1.0197162
COL = {n: i for i, n in enumerate(SAMPLE_COLUMNS)}
TRUTH = {"chest_wall.d_w_cmh2o": 0.6, "breathing.a_mus_cmh2o": 1.75,
         "interventions.p_ao_cmh2o": CPAP_CMH2O}


@pytest.fixture(scope="module")
def recording():
    truth = load_scenario("high_cw", TRUTH).params
    s = SampleCollector()
    Engine(Scenario("truth", truth, horizon_s=SECONDS), [s], sampled(100.0, SECONDS)).run()
    x = s.samples[: int(SECONDS * 100.0)]  # whole 1 s EDF data records
    rng = np.random.default_rng(5)
    flow = x[:, COL["flow_ml_s"]] + rng.normal(0.0, NOISE_ML_S, len(x))
    p_es = x[:, COL["p_pl_cmh2o"]] + rng.normal(0.0, 0.05, len(x))
    return truth, x[:, 0], flow, x[:, COL["p_ao_cmh2o"]], p_es


def _signal(label: str, unit: str, rate: float, values: np.ndarray) -> dict:
    span = round(float(np.max(np.abs(values))) * 1.2 + 1.0, 1)  # 8 characters in EDF
    return {"label": label, "dimension": unit, "sample_frequency": rate,
            "physical_max": span, "physical_min": -span, "digital_max": 32767,
            "digital_min": -32768, "transducer": "", "prefilter": ""}


def write_edf(path: Path, signals: list[tuple[str, str, float, np.ndarray]]) -> Path:
    writer = pyedflib.EdfWriter(str(path), len(signals), file_type=pyedflib.FILETYPE_EDFPLUS)
    try:
        writer.setSignalHeaders([_signal(*sig) for sig in signals])
        writer.writeSamples([np.ascontiguousarray(sig[3], dtype=float) for sig in signals])
    finally:
        writer.close()
    return path


def _edf_signals(recording, pes_rate_hz: float = 50.0):
    _, t, flow, p_ao, p_es = recording
    return [("Flow", "L/min", 100.0, flow * 60.0 / 1000.0),
            ("Paw", "mbar", 25.0, p_ao[::4] * MBAR_PER_CMH2O),
            ("Pes", "cmH2O", pes_rate_hz, p_es[::int(100 / pes_rate_hz)])]


def _fit(capsys, path: Path, out: Path, *extra: str) -> dict:
    capsys.readouterr()
    code = main(["fit", str(path), "--out", str(out), "--prior", "high_cw", "--profile", "0",
                 "--json", *extra])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


def _covers_truth(result: dict, truth) -> None:
    tf = to_flat_dict(truth)
    for e in result["estimates"]:
        if e["name"] in tf:
            assert e["lower_total"] <= tf[e["name"]] <= e["upper_total"], e


def test_edf_in_foreign_units_and_rates_fits(recording, tmp_path, capsys):
    truth = recording[0]
    edf = write_edf(tmp_path / "infant.edf", _edf_signals(recording))
    result = _fit(capsys, edf, tmp_path / "fit", "--pes-label", "pes")
    assert result["channels"] == ["flow", "p_es"]
    notes = " ".join(result["notes"])
    assert "P_ao resampled from 25 Hz" in notes and "P_es resampled from 50 Hz" in notes
    # mbar -> cmH2O: the CPAP level is the truth's (4 cmH2O read as mbar would be 3.92)
    assert [lv for _, lv in result["p_ao_levels"]] == [CPAP_CMH2O]
    # L/min -> ml/s: the residual is the noise (unconverted flow would not fit at all)
    assert abs(result["residual_rms"]["flow"] / NOISE_ML_S - 1.0) < 0.1, result["residual_rms"]
    _covers_truth(result, truth)
    html = (tmp_path / "fit" / "report.html").read_text()
    assert "P_ao resampled from 25 Hz" in html


def test_csv_with_a_nan_gap_and_clipping_fits_and_says_what_was_dropped(recording, tmp_path,
                                                                         capsys):
    truth, t, flow, p_ao, _ = recording
    flow = flow.copy()
    flow[800:850] = np.nan  # a 0.5 s gap
    top = float(np.nanpercentile(flow, 97))
    flow = np.where(flow > top, top, flow)  # the sensor saturates at the top of inspiration
    path = tmp_path / "gappy.csv"
    np.savetxt(path, np.column_stack([t, p_ao, flow]), delimiter=",", fmt="%.9g",
               header="time,P_ao,flow", comments="")
    result = _fit(capsys, path, tmp_path / "fit", "--forecast", "--cpap-fixed", "5",
                  "--infants", "2", "--max-hours", "0.05")
    notes = " ".join(result["notes"])
    assert "50 NaN samples" in notes and "clipped samples" in notes, notes
    html = (tmp_path / "fit" / "report.html").read_text()
    assert "50 NaN samples" in html and "clipped samples" in html
    assert abs(result["residual_rms"]["flow"] / NOISE_ML_S - 1.0) < 0.1
    _covers_truth(result, truth)
    # the user sees what the recording informs and what stays at the prior: the CLI text
    # (the same result as --json) and the report's identifiability table
    text = fit_text(result)
    assert "dropped/changed: flow: 50 NaN samples" in text
    at_prior = text.split("at prior (not informed by this recording): ")[1].split("\n")[0]
    assert sorted(at_prior.split(", ")) == sorted(result["at_prior"]) and result["at_prior"]
    for e in result["estimates"]:
        assert e["name"] in text and e["name"] not in at_prior
    assert "Brun, Reichert &amp; Kuensch (2001)" in html
    for name in result["at_prior"]:
        assert f"<td class='l'>{name}</td>" in html
    assert html.count("at prior: ") == len(result["at_prior"])
    # the forecast through the CLI: its files, its report section, its lines in the text
    fc = result["forecast"]
    assert list(fc["policies"]) == ["none", "cpap_fixed_5"] and fc["infants"] == 2
    for p in fc["policies"].values():
        assert p["failed"] + p["censored"] + p["invalid"] == 2
    assert json.loads((tmp_path / "fit" / "forecast.json").read_text())["policies"]
    assert (tmp_path / "fit" / "survival.png").stat().st_size > 0
    assert "Forecast: time to failure" in html and html.count("data:image/png;base64,") >= 4
    assert "forecast (median TTF h" in text and "cpap_fixed_5" in text


def _one_line_exit_2(capsys, *argv: str) -> str:
    capsys.readouterr()
    code = main(["fit", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("preterm-lung fit: error: "), err
    return lines[0]


@pytest.mark.parametrize("case, match", [
    ("no_flow", "no flow signal"),
    ("no_pressure", "no airway-pressure signal"),
    ("wrong_label", "no signal labelled 'nope'"),
    ("unit", "unit 'V' is not a flow unit"),
    ("slow_pes", "samples per breath"),
    ("discontinuous", "discontinuous EDF+D"),
    ("topic_option", "apply to bags"),
    ("not_edf", "cannot read"),
])
def test_bad_edf_is_one_line_exit_2(recording, tmp_path, capsys, case, match):
    signals = _edf_signals(recording)
    extra: list[str] = []
    if case == "no_flow":
        signals = signals[1:]
    elif case == "no_pressure":
        signals = [signals[0], signals[2]]
    elif case == "wrong_label":
        extra = ["--flow-label", "nope"]
    elif case == "unit":
        signals[0] = ("Flow", "V", *signals[0][2:])
    elif case == "slow_pes":  # 5 Hz: 5 samples per 1 s breath
        signals = _edf_signals(recording, pes_rate_hz=5.0)
        extra = ["--pes-label", "Pes"]
    elif case == "topic_option":
        extra = ["--flow-topic", "/flow"]
    path = write_edf(tmp_path / "x.edf", signals)
    if case == "discontinuous":
        raw = bytearray(path.read_bytes())
        raw[192:197] = b"EDF+D"
        path.write_bytes(bytes(raw))
    elif case == "not_edf":
        path.write_bytes(b"0       not an EDF header")
    line = _one_line_exit_2(capsys, str(path), "--out", str(tmp_path / "o"), *extra)
    assert match in line, line


def test_edf_labels_on_a_csv_are_one_line(tmp_path, capsys):
    path = tmp_path / "r.csv"
    path.write_text("time,P_ao,flow\n0,0,1\n")
    line = _one_line_exit_2(capsys, str(path), "--flow-label", "Flow")
    assert "apply to EDF files" in line
