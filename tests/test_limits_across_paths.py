"""Every limit agrees with itself on every path (issue 14: one range type).

The same quantity entered through different doors -- a model parameter, a ROS
command, a scenario event, a trial-suite event, a cohort arm, a controller's
output -- is checked by the same :class:`~preterm_lung_sim.model.ranges.Range`,
so each door accepts exactly the same values and rejects the same ones.
"""

from __future__ import annotations

import math

import pytest

from preterm_lung_sim.control.protocol import CPAP_MAX_CMH2O, CPAP_MIN_CMH2O
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import parse_events
from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
from preterm_lung_sim.model.patient import check_apnea_duration, check_command
from preterm_lung_sim.model.ranges import (
    APNEA_DURATION,
    CPAP_PRESSURE,
    LARYNX_RESISTANCE,
    Range,
    all_ranges,
)
from preterm_lung_sim.trial.suite import SuiteError, parse_event


def _accepts(fn, value) -> bool:
    try:
        fn(value)
    except (ParameterError, SuiteError):
        return False
    return True


def _probes(r: Range) -> list[float]:
    """Values at, just inside and just outside each finite end."""
    out = []
    for end in (r.low, r.high):
        if math.isfinite(end):
            step = max(abs(end), 1.0) * 1e-9
            out += [end - step, end, end + step]
    return out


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
