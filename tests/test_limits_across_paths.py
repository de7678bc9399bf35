"""Every limit agrees with itself on every path (issue 14: one range type).

The same quantity entered through different doors -- a model parameter, a ROS
command, a scenario event, a trial-suite event, a controller's parameter, a
node parameter, the in-process loop, a population trial -- is checked by the same
:class:`~preterm_lung_sim.model.ranges.Range`, so each door accepts exactly the
same values and rejects the same ones.
"""

from __future__ import annotations

import math

import pytest

from preterm_lung_sim.cohort.spec import load_cohort
from preterm_lung_sim.control.loop import run_policy
from preterm_lung_sim.control.protocol import (
    CPAP_MAX_CMH2O,
    CPAP_MIN_CMH2O,
    PolicyParameterError,
    load_controller,
)
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import load_scenario, parse_events
from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
from preterm_lung_sim.model.patient import check_apnea_duration, check_command
from preterm_lung_sim.model.ranges import (
    APNEA_DURATION,
    CPAP_PRESSURE,
    LARYNX_RESISTANCE,
    Range,
    all_ranges,
)
from preterm_lung_sim.trial.device_node import DEVICE_PARAM_BY_NAME
from preterm_lung_sim.trial.population import ArmSpec, make_population
from preterm_lung_sim.trial.suite import SuiteError, parse_event

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]
COHORT = load_cohort(REPO / "config" / "cohorts" / "high_cw_population.yaml")
SCENARIO = load_scenario("high_cw")


def _accepts(fn, value) -> bool:
    try:
        fn(value)
    except (ParameterError, SuiteError, PolicyParameterError):
        return False
    return True


def _probes(r: Range) -> list[float]:
    """Values at, just inside and just outside each finite end (integers: +-1)."""
    out = []
    for end in (r.low, r.high):
        if math.isfinite(end):
            step = 1 if r.kind == "int" else max(abs(end), 1.0) * 1e-9
            out += [end - step, end, end + step]
    return out


def _policy(name: str, parameter: str):
    return lambda v: load_controller(name, {parameter: v})


#: quantity -> (its range, the doors that take it: name -> check(value))
DOORS = {
    "cpap_pressure": (CPAP_PRESSURE, {
        "command": lambda v: check_command("cpap_pressure", v),
        "parameter interventions.p_ao_cmh2o":
            lambda v: params_from_mapping({"interventions.p_ao_cmh2o": v}, PatientParams()),
        "parameter interventions.cpap_trigger_pressure_cmh2o":
            lambda v: params_from_mapping({"interventions.cpap_trigger_pressure_cmh2o": v},
                                          PatientParams()),
        "scenario event": lambda v: parse_events([{"at_s": 1.0, "cpap_pressure_cmh2o": v}],
                                                 "t"),
        "cpap_controller node parameter": c.CPAP_LEVEL.check,
        "fixed policy": _policy("fixed", "cpap_pressure_cmh2o"),
        "threshold policy": _policy("threshold", "cpap_pressure_cmh2o"),
        "vt_drop policy": _policy("vt_drop", "cpap_pressure_cmh2o"),
    }),
    "trigger_frec": (c.TRIGGER_FREC.range, {
        "cpap_controller node parameter": c.TRIGGER_FREC.check,
        "threshold policy": _policy("threshold", "trigger_frec"),
    }),
    "decision_every_breaths": (c.DECISION_EVERY_BREATHS.range, {
        "patient and controller node parameter": c.DECISION_EVERY_BREATHS.check,
        "in-process loop": lambda v: run_policy(load_controller("none"), SCENARIO,
                                                horizon_s=0.01, decision_every_breaths=v),
        "population trial": lambda v: make_population(
            COHORT, [ArmSpec("none", "none", (), "truth", reference=True)], 0.01,
            decision_every_breaths=v),
    }),
    "infant seed": (c.INFANT_SEED.range, {
        "policy and sensor node parameter": c.INFANT_SEED.check,
        "trial device noise_seed": DEVICE_PARAM_BY_NAME["noise_seed"].check,
    }),
    "larynx_resistance": (LARYNX_RESISTANCE, {
        "command": lambda v: check_command("larynx_resistance", v),
        "scenario event": lambda v: parse_events(
            [{"at_s": 1.0, "larynx_resistance_cmh2o_s_l": v}], "t"),
        "suite event": lambda v: parse_event({"at_s": 1.0, "larynx_resistance_cmh2o_s_l": v},
                                             "t"),
    }),
    "apnea": (APNEA_DURATION, {
        "Patient.start_apnea": check_apnea_duration,
        "parameter breathing.apnea_duration_s":
            lambda v: params_from_mapping({"breathing.apnea_duration_s": v}, PatientParams()),
        "scenario event": lambda v: parse_events([{"at_s": 1.0, "apnea_s": v}], "t"),
        "suite event": lambda v: parse_event({"at_s": 1.0, "apnea_s": v}, "t"),
    }),
}


@pytest.mark.parametrize("quantity", sorted(DOORS))
def test_every_door_takes_the_same_values(quantity: str) -> None:
    allowed, doors = DOORS[quantity]
    for value in _probes(allowed):
        want = allowed.contains(value)
        got = {door: _accepts(fn, value) for door, fn in doors.items()}
        assert set(got.values()) == {want}, (quantity, value, got)


def test_the_contract_and_the_controllers_use_the_command_ranges() -> None:
    for name, allowed in (("cpap_pressure", CPAP_PRESSURE),
                          ("larynx_resistance", LARYNX_RESISTANCE)):
        assert c.topic(name).value_range == (allowed.low, allowed.high), name
    assert (CPAP_MIN_CMH2O, CPAP_MAX_CMH2O) == (CPAP_PRESSURE.low, CPAP_PRESSURE.high)


def test_all_ranges_names_the_shared_objects() -> None:
    ranges = all_ranges()
    assert ranges["interventions.p_ao_cmh2o"] is CPAP_PRESSURE
    assert ranges["breathing.apnea_duration_s"] is APNEA_DURATION
