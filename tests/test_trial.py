"""Controller trials without ROS: suites, scoring, policies, report, CLI input errors."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from types import SimpleNamespace as E

import numpy as np
import pytest
from conftest import REPO

from preterm_lung_sim.control import policies
from preterm_lung_sim.control.loop import run_policy
from preterm_lung_sim.control.protocol import PolicyParameterError
from preterm_lung_sim.interface import contract
from preterm_lung_sim.trial.bed import truth_readers
from preterm_lung_sim.trial.score import BedData, cpap_trace, score_bed, time_gained
from preterm_lung_sim.trial.suite import SuiteError, load_suite, parse_suite

CLI = REPO / ".venv" / "bin" / "preterm-lung"


def test_builtin_suites_load() -> None:
    smoke = load_suite("smoke")
    assert [s.name for s in smoke.scenarios] == ["high_cw_s11", "low_cw_fatigue",
                                                 "high_cw_braking_bout"]
    assert all(s.horizon_s <= 0.4 * 3600 for s in smoke.scenarios)
    table5 = load_suite("table5")
    assert len(table5.scenarios) == 14
    s13 = next(s for s in table5.scenarios if s.name == "s13")
    assert s13.controller_parameters == {"trigger_frec": 0.95}
    assert s13.trigger_frec == 0.95
    # the controller replaces the paper's rule: the patient's own trigger is off
    assert s13.patient_params().interventions.cpap_trigger_f_rec == 0.0
    assert s13.patient_params().volume_loss.permanent_closure_fraction == 0.0
    assert next(s for s in table5.scenarios if s.name == "s12") \
        .patient_params().volume_loss.permanent_closure_fraction == pytest.approx(0.1)


def _one(**entry: object) -> dict[str, object]:
    return {"scenarios": [{"name": "a", "preset": "high_cw", "horizon_h": 0.1, **entry}]}


@pytest.mark.parametrize(("entry", "message"), [
    ({"horizon_h": -1},
     "scenario 1 ('a'): horizon_h = -1 h is outside the allowed range (0, 1000]"),
    ({"preset": "nope"}, "preset = 'nope' must be one of"),
    ({"table5": "s3"}, "give exactly one of preset or table5"),
    ({"colour": 1}, "unknown key(s) colour"),
    ({"variant": "fast"}, "variant = 'fast' must be one of constant, variable, variable_apnea"),
    ({"parameters": {"chest_wall.d_w_cmh2o": -1.0}},
     "parameters: parameter 'chest_wall.d_w_cmh2o' = -1.0 is outside the allowed range"),
    ({"events": [{"at_s": 10, "apnea_s": 0}]},
     "event 1.apnea_s = 0 s is outside the allowed range (0, 600]"),
    ({"events": [{"at_s": 10, "snore": 1}]}, "expected exactly one of apnea_s, set, "
                                               "larynx_resistance_cmh2o_s_l, cpap_pressure_cmh2o"),
    ({"events": [{"at_s": 10, "cpap_pressure_cmh2o": 5}]}, "controller under test sets CPAP"),
    ({"events": [{"at_s": 10, "larynx_resistance_cmh2o_s_l": 0.0}]},
     "larynx_resistance = 0.0 cmH2O s/L is outside the allowed range [1, 5000]"),
    ({"controller_parameters": {"x": [1, 2]}}, "controller_parameters must map"),
])
def test_bad_suites_fail_at_load_naming_the_entry(entry: dict[str, object], message: str
                                                  ) -> None:
    with pytest.raises(SuiteError) as err:
        parse_suite(_one(**entry), "mine.yaml")
    text = str(err.value)
    assert "\n" not in text and text.startswith("suite 'mine.yaml': scenario 1")
    assert message in text


def test_duplicate_names_and_unknown_suite(tmp_path: Path) -> None:
    doc = {"scenarios": [{"name": "a", "preset": "high_cw", "horizon_h": 1},
                         {"name": "a", "preset": "low_cw", "horizon_h": 1}]}
    with pytest.raises(SuiteError, match="scenario 2: duplicate name 'a'"):
        parse_suite(doc, "x")
    with pytest.raises(SuiteError, match="unknown suite 'nosuch'"):
        load_suite("nosuch")
    bad = tmp_path / "bad.yaml"
    bad.write_text("scenarios: [1, 2")
    with pytest.raises(SuiteError, match="cannot read"):
        load_suite(str(bad))


def test_suite_events_reach_the_node_resolver() -> None:
    s = parse_suite(_one(events=[{"at_s": 600, "apnea_s": 20},
                                 {"at_s": 60, "set": {"breathing": {"a_mus_cmh2o": 1.5}}}]),
                    "x").scenarios[0]
    resolved = s.resolved()
    assert [e.at_s for e in resolved.events] == [60.0, 600.0]
    assert resolved.horizon_s == pytest.approx(360.0)
    assert resolved.params.interventions.cpap_trigger_f_rec == 0.0


def _data(t_end: list[float], f_rec: list[float], ve: list[float] | None = None,
          failed_at: int | None = None, cmds: list[tuple[float, float]] | None = None,
          rejections: list[tuple[float, int]] | None = None) -> BedData:
    n = len(t_end)
    t = np.array(t_end, dtype=float)
    failed = np.zeros(n, dtype=bool)
    if failed_at is not None:
        failed[failed_at:] = True
    return BedData(t, np.diff(np.concatenate([[0.0], t])), np.array(f_rec),
                   np.full(n, 25.0), np.array(ve if ve is not None else [360.0] * n),
                   np.zeros(n, dtype=bool), failed,
                   {"/cpap_pressure": cmds or [], "/larynx_resistance": []}, rejections or [])


def test_score_from_breaths_and_commands() -> None:
    t = [float(i) for i in range(1, 101)]  # 100 breaths of 1 s
    f = [0.99] * 49 + [0.85] + [0.8] * 50  # below 0.9 from the breath ending at 50 s
    ve = [360.0] * 60 + [200.0] * 40  # 40 s below 2/3 of 360
    cmds = [(50.0, 5.0), (80.0, 10.0), (90.0, 10.0)]
    d = _data(t, f, ve, failed_at=99, cmds=cmds, rejections=[(70.0, 1), (71.0, 3)])
    s = score_bed(d, horizon_s=1000.0, trigger_frec=0.9)
    assert s["status"] == "failed" and s["ttf_s"] == 100.0
    assert s["cpap_onset_s"] == 50.0 and s["f_rec_ei_at_onset"] == 0.85
    assert s["reaction_time_s"] == 0.0 and s["trigger_time_s"] == 50.0
    # 5 cmH2O for 30 s + 10 cmH2O for 20 s over 100 s
    assert s["pressure_time_product_cmh2o_h"] == pytest.approx(round(350.0 / 3600, 4))
    assert s["cpap_mean_cmh2o"] == pytest.approx(3.5)
    assert s["cpap_max_cmh2o"] == 10.0 and s["time_above_8_cmh2o_s"] == pytest.approx(20.0)
    assert s["command_changes"] == 2 and s["commands_applied"] == 3
    assert s["rejected_commands"] == 3 and s["first_rejection_s"] == 70.0
    assert s["baseline_minute_ventilation_ml_min"] == 360.0
    assert s["min_minute_ventilation_ml_min"] == 200.0
    assert s["time_below_two_thirds_baseline_s"] == pytest.approx(40.0)


def test_score_truncates_at_the_horizon_and_censors() -> None:
    t = [float(i) for i in range(1, 101)]
    d = _data(t, [0.99] * 100, failed_at=90, cmds=[(95.0, 5.0)])
    s = score_bed(d, horizon_s=80.0, trigger_frec=0.9, reached_horizon=True)
    assert s["status"] == "censored" and s["ttf_s"] is None and s["scored_span_s"] == 80.0
    assert s["breaths"] == 80 and s["cpap_onset_s"] is None and s["command_changes"] == 0


def test_time_gained_kinds() -> None:
    failed = {"status": "failed", "ttf_s": 100.0, "scored_span_s": 100.0}
    later = {"status": "failed", "ttf_s": 160.0, "scored_span_s": 160.0}
    cens = {"status": "censored", "ttf_s": None, "scored_span_s": 200.0}
    assert time_gained(later, failed) == {"seconds": 60.0, "kind": "exact"}
    assert time_gained(cens, failed) == {"seconds": 100.0, "kind": "at_least"}
    assert time_gained(failed, cens) == {"seconds": -100.0, "kind": "at_most"}
    assert time_gained(cens, cens) == {"seconds": None, "kind": "both_censored"}
    assert time_gained({"status": "fault"}, failed) is None


def test_cpap_trace_steps() -> None:
    times, values = cpap_trace([(0.0, 2.0), (10.0, 5.0), (10.0, 6.0), (50.0, 1.0)], 0.0, 30.0)
    assert times.tolist() == [0.0, 10.0, 30.0] and values.tolist() == [2.0, 6.0, 6.0]


def test_policies() -> None:
    th = policies.make_policy("threshold", trigger_frec=0.95)
    assert th.decide({"f_rec_ei": 0.96}) is None
    assert th.decide({"f_rec_ei": 0.94}) == 5.0
    assert th.decide({"f_rec_ei": 0.5}) is None  # once
    fixed = policies.make_policy("fixed", cpap_pressure_cmh2o=4)
    assert fixed.decide({"f_rec_ei": 1.0}) == 4.0 and fixed.decide({"f_rec_ei": 1.0}) is None
    assert policies.make_policy("none").decide({"f_rec_ei": 0.0}) is None
    pi = policies.make_policy("pi", slew_cmh2o_per_breath=0.5)
    out = [pi.decide({"f_rec_ei": f, "duration_s": 1.0}) for f in [0.999] * 3 + [0.9] * 30]
    sent = [v for v in out if v is not None]
    assert out[:3] == [None] * 3  # not engaged above engage_frec
    assert all(3.0 <= v <= 8.0 for v in sent) and max(sent) == 8.0
    assert all(abs(b - a) <= 0.5 + 1e-9 for a, b in zip(sent, sent[1:], strict=False))
    with pytest.raises(PolicyParameterError, match="'trigger_frec' = 0 is outside"):
        policies.make_policy("threshold", trigger_frec=0)
    with pytest.raises(PolicyParameterError, match="must not exceed"):
        policies.make_policy("pi", cpap_min=9, cpap_max=8)


def test_pi_beats_threshold_in_process() -> None:
    """The threshold policy is the paper's rule; the closed-loop design outlasts it (s11)."""
    from preterm_lung_sim.interface.scenario import load_scenario
    from preterm_lung_sim.runner.engine import run_scenario

    scenario = load_suite("smoke").scenarios[0].resolved()
    th = run_policy(policies.make_policy("threshold"), scenario, horizon_s=4 * 3600.0).outcome
    core = run_scenario(load_scenario("s11"), max_hours=4.0)  # the core's own trigger
    assert th.failed and core.failed and th.ttf_s == core.ttf_s
    pi = run_policy(policies.make_policy("pi"), scenario, horizon_s=2 * (th.ttf_s or 0.0))
    assert not pi.outcome.failed and pi.cpap_commands
    assert max(v for _, v in pi.cpap_commands) <= 8.0


@pytest.mark.parametrize(("args", "message"), [
    (["--ros-run", "preterm_lung_sim", "threshold_controller", "--rtf", "-1"],
     "--rtf = -1.0 is outside the allowed range [0, 1e6]"),
    (["--controller", "x", "--suite", "nosuch"], "unknown suite 'nosuch'"),
    (["--controller", "x", "--base-domain-id", "300"], "--base-domain-id = 300 is outside"),
    (["--ros-run", "no_such_pkg", "x"], "package 'no_such_pkg' not found"),
    (["--controller", "x", "--references", "none,bogus"], "unknown reference 'bogus'"),
])
def test_cli_input_errors_are_one_line(args: list[str], message: str, tmp_path: Path,
                                       ros_env: dict[str, str]) -> None:
    proc = subprocess.run([str(CLI), "trial", *args, "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, env=ros_env, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_report_from_a_scorecard(tmp_path: Path) -> None:
    from preterm_lung_sim.trial.report import write_reports

    entry = score_bed(_data([1.0, 2.0, 3.0], [0.99, 0.95, 0.9], failed_at=2), 10.0, 0.9)
    card = {
        "suite": {"name": "x"}, "mode": {"mode": "lockstep", "real_time_factor": 0.0},
        "controller": {"label": "mine", "command": "my_node"}, "references": [],
        "scenarios": [{"name": "a", "description": "", "horizon_h": 1.0,
                       "results": {"mine": {**entry, "notes": []}}}],
        "overall": {"mine": {"scenarios": 1}}, "faults": [],
        "timing": {"started_utc": "now", "wall_s": 1.0, "interrupted": False, "beds": []},
    }
    series = {"t_h": np.array([0.0, 1.0]), "f_rec_ei": np.array([1.0, 0.5]),
              "eelv_ml": np.array([25.0, 24.0]), "cpap_t_h": np.array([0.0, 1.0]),
              "cpap_pressure_cmh2o": np.array([0.0, 0.0])}
    write_reports(tmp_path, card, {("a", "mine"): series})
    html = (tmp_path / "report.html").read_text()
    assert "data:image/png;base64," in html and "src=\"plots/" not in html
    assert "(plots/a.png)" in (tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "scorecard.json").read_text())["scenarios"][0]["name"] == "a"


def test_the_bedside_view_is_not_a_truth_reader() -> None:
    """A monitor opened on a device trial's bed reads ``breath`` but is not the controller:
    only other readers make the fault ``controller_reads_truth``."""
    assert truth_readers([E(node_name=contract.MONITOR_NODE_NAME)]) == []
    assert truth_readers([E(node_name=contract.MONITOR_NODE_NAME), E(node_name="cheat"),
                          E(node_name="cheat")]) == ["cheat"]
    assert truth_readers([]) == []
