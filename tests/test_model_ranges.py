"""One range type: every limit of the model is declared once and checked the same way."""

from __future__ import annotations

import math
from typing import Any

import pytest

from preterm_lung_sim.interface import contract
from preterm_lung_sim.model.params import (
    PARAMETER_RANGES,
    ParameterError,
    PatientParams,
    check_value,
    params_from_mapping,
    to_flat_dict,
)
from preterm_lung_sim.model.patient import (
    APNEA_DURATION_RANGE_S,
    COMMAND_RANGES,
    Patient,
    check_apnea_duration,
    check_command,
)
from preterm_lung_sim.model.ranges import (
    APNEA,
    APNEA_DURATION,
    COMMANDS,
    CPAP_PRESSURE,
    LARYNX_RESISTANCE,
    Range,
    all_ranges,
)
from preterm_lung_sim.model.scenarios import preset_params

PRESETS = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")  # Table 3
ALL = all_ranges()
NUMERIC = {n: r for n, r in ALL.items() if r.kind in ("float", "int")}


def label(name: str) -> str:
    """How a limit names its input in the message."""
    return name if name in COMMANDS or name == APNEA else f"parameter '{name}'"


def check(name: str, value: Any) -> Any:
    """The check every caller uses for ``name`` (parameters, commands, the apnea)."""
    if name in COMMANDS:
        return check_command(name, value)
    if name == APNEA:
        return check_apnea_duration(value)
    return check_value(name, value)


def test_every_parameter_declares_its_range_at_the_field() -> None:
    assert set(PARAMETER_RANGES) == set(to_flat_dict(PatientParams()))
    assert set(ALL) == set(PARAMETER_RANGES) | set(COMMANDS) | {APNEA}
    assert all(isinstance(r, Range) for r in ALL.values())


@pytest.mark.parametrize("preset", [None, *PRESETS])
def test_every_default_and_preset_value_is_allowed(preset: str | None) -> None:
    params = preset_params(preset) if preset else PatientParams()
    for name, value in to_flat_dict(params).items():
        assert check_value(name, value) == value


def test_one_truth_per_physical_quantity() -> None:
    """The airway-opening pressure, the larynx and the apnea each have one range."""
    assert ALL["interventions.p_ao_cmh2o"] is ALL["cpap_pressure"] is CPAP_PRESSURE
    assert ALL["interventions.cpap_trigger_pressure_cmh2o"] is CPAP_PRESSURE
    assert ALL["upper_airway.expiratory_r_u_m_cmh2o_s_l"] is ALL["larynx_resistance"]
    assert ALL["breathing.apnea_duration_s"] is ALL[APNEA] is APNEA_DURATION
    assert CPAP_PRESSURE.interval() == "[0, 30]"
    assert LARYNX_RESISTANCE.interval() == "[1, 5000]"
    assert APNEA_DURATION.interval() == "(0, 600]"
    # The views other modules read agree with the ranges.
    assert COMMAND_RANGES == {"cpap_pressure": (0.0, 30.0, "cmH2O"),
                              "larynx_resistance": (1.0, 5000.0, "cmH2O s/L")}
    assert APNEA_DURATION_RANGE_S == (0.0, 600.0)
    topics = {t.name: t for t in contract.TOPICS}
    for name, allowed in COMMANDS.items():
        assert topics[name].value_range == (allowed.low, allowed.high)
        assert topics[name].unit == allowed.unit


def test_negative_airway_opening_pressure_refused_as_parameter_and_command() -> None:
    with pytest.raises(ParameterError, match=r"'interventions.p_ao_cmh2o' = -5.0 cmH2O is "
                                             r"outside the allowed range \[0, 30\]"):
        params_from_mapping({"interventions.p_ao_cmh2o": -5.0})
    with pytest.raises(ParameterError, match=r"^cpap_pressure = -5.0 cmH2O is outside the "
                                             r"allowed range \[0, 30\]$"):
        Patient(PatientParams()).set_cpap_pressure(-5.0)


def _inside(r: Range) -> float:
    lo = r.low if math.isfinite(r.low) else -1e3
    hi = r.high if math.isfinite(r.high) else 1e3
    return round((lo + hi) / 2) if r.kind == "int" else (lo + hi) / 2


@pytest.mark.parametrize("name", sorted(NUMERIC))
def test_each_numeric_limit_accepts_inside_and_refuses_outside(name: str) -> None:
    r = NUMERIC[name]
    assert check(name, _inside(r)) == _inside(r)
    for end, is_open, step in ((r.low, r.low_open, -1.0), (r.high, r.high_open, 1.0)):
        if not math.isfinite(end):
            continue
        if is_open:
            bad = end
        else:
            assert check(name, end) == end  # a closed end is allowed
            bad = end + step * max(abs(end), 1.0) * 1e-6
        with pytest.raises(ParameterError) as info:
            check(name, bad)
        message = str(info.value)
        assert "\n" not in message
        assert message.startswith(f"{label(name)} = {bad!r}")
        assert f"outside the allowed range {r.interval()}" in message
    for bad in ("5", None, True, math.nan, [1.0]):
        with pytest.raises(ParameterError) as info:
            check(name, bad)
        assert f"{label(name)} = {bad!r} is not a number" in str(info.value)
    with pytest.raises(ParameterError, match="outside the allowed range"):
        check(name, math.inf)


@pytest.mark.parametrize("name", sorted(n for n, r in ALL.items() if r.kind == "bool"))
def test_each_boolean_parameter_wants_true_or_false(name: str) -> None:
    assert check_value(name, True) is True and check_value(name, False) is False
    with pytest.raises(ParameterError, match=rf"^parameter '{name}' = 1: must be true or "
                                             r"false$"):
        check_value(name, 1)


@pytest.mark.parametrize("name", sorted(n for n, r in ALL.items() if r.kind == "choice"))
def test_each_choice_parameter_lists_the_choices(name: str) -> None:
    r = ALL[name]
    assert check_value(name, r.choices[0]) == r.choices[0]
    with pytest.raises(ParameterError) as info:
        check_value(name, "nope")
    assert str(info.value) == f"parameter '{name}' = 'nope': must be one of " + ", ".join(
        r.choices)


def test_integer_parameter_refuses_fractions() -> None:
    assert check_value("breathing.rate_window_breaths", 30.0) == 30
    with pytest.raises(ParameterError, match="is not an integer; must be an integer in "
                                             r"\[1, 10000\]"):
        check_value("breathing.rate_window_breaths", 30.5)


@pytest.mark.parametrize("name", ["use_sim_time", "real_time_factor", "qos_overrides.x.y"])
def test_the_core_knows_only_its_own_names(name: str) -> None:
    """Node parameters are the caller's to strip (interface.contract.split_parameters)."""
    with pytest.raises(ParameterError, match=f"unknown parameter '{name}'"):
        params_from_mapping({name: True})
    with pytest.raises(ParameterError, match=f"unknown parameter '{name}'"):
        Patient(PatientParams()).update_parameters({name: True})
    model, _ = contract.split_parameters({name: True, "lung.k_per_cmh2o": 0.08})
    assert params_from_mapping(model).lung.k_per_cmh2o == 0.08
