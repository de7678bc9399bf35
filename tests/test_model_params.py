"""Parameters: YAML in the ROS 2 parameter-file format, validation, derived values."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from preterm_lung_sim.model.params import ParameterError, PatientParams, load_params
from preterm_lung_sim.model.scenarios import config_dir, preset_params
from preterm_lung_sim.model.static_curves import resting_point

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n" + body)
    return path


def test_presets_are_table3_columns() -> None:
    assert config_dir().resolve() == (REPO / "config").resolve()
    expected = {  # d_w, A_mus, expiratory R_u,m (Table 3)
        "high_cw": (0.48, 1.85, 20.0), "high_cw_braking": (0.48, 3.2, 200.0),
        "low_cw": (2.4, 2.78, 20.0), "low_cw_braking": (2.4, 3.8, 200.0),
    }
    for name, (d_w, a_mus, r_e) in expected.items():
        p = preset_params(name)
        assert p.chest_wall.d_w_cmh2o == d_w
        assert p.breathing.a_mus_cmh2o == a_mus
        assert p.upper_airway.expiratory_r_u_m_cmh2o_s_l == r_e
        assert p.upper_airway.r_u_m_cmh2o_s_l == 20.0  # inspiration unchanged


def test_override_any_constitutive_parameter(tmp_path: Path) -> None:
    path = write(tmp_path, "    lung:\n      gamma: 0.9\n      c_f_cmh2o: 0.5\n"
                           "    chest_wall:\n      v0_ml: 35.0\n"
                           "    volume_loss:\n      enabled: false\n")
    p = load_params(path)
    assert p.lung.gamma == 0.9 and p.lung.c_f_cmh2o == 0.5
    assert p.v0_ml == 35.0
    assert p.b_w_ml == pytest.approx((35.0 - 23.0) / math.log(2.0))  # derived, not typed
    assert p.volume_loss.enabled is False


def test_dotted_names_work_like_ros_parameters(tmp_path: Path) -> None:
    path = write(tmp_path, "    lung.k_per_cmh2o: 0.08\n")
    assert load_params(path).lung.k_per_cmh2o == 0.08


@pytest.mark.parametrize(("body", "needle"), [
    ("    lung:\n      k_per_cmh2o: -1.0\n", "lung.k_per_cmh2o"),
    ("    volumes:\n      rv_ml: 70.0\n", "volumes.rv_ml"),
    ("    viscoelastic:\n      c_ve_l_cmh2o: .nan\n", "viscoelastic.c_ve_l_cmh2o"),
    ("    lung:\n      stiffnes: 1.0\n", "unknown parameter 'lung.stiffnes'"),
    ("    breathing:\n      rate_mode: fast\n", "constant, variable"),
    ("    volume_loss:\n      enabled: 3\n", "true or false"),
])
def test_bad_values_name_parameter_value_and_range(tmp_path: Path, body: str,
                                                   needle: str) -> None:
    with pytest.raises(ParameterError) as info:
        load_params(write(tmp_path, body))
    message = str(info.value)
    assert needle in message
    assert str(tmp_path / "p.yaml") in message


def test_range_message_shows_allowed_interval(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match=r"outside the allowed range \(0, "):
        load_params(write(tmp_path, "    lung:\n      k_per_cmh2o: 0.0\n"))


def test_unreadable_and_invalid_yaml(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="cannot read"):
        load_params(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**: [unclosed\n")
    with pytest.raises(ParameterError, match="not valid YAML"):
        load_params(bad)
    bad.write_text("lung: 3\n")
    with pytest.raises(ParameterError, match="ros__parameters"):
        load_params(bad)


@pytest.mark.parametrize(("preset", "frc", "p_el0"), [
    ("high_cw", 24.9, 0.954), ("low_cw", 28.1, 2.015),
])
def test_frc_and_p_el0_within_5_percent_of_tables_3_and_6(preset: str, frc: float,
                                                          p_el0: float) -> None:
    rest = resting_point(preset_params(preset))
    assert rest.frc_ml == pytest.approx(frc, rel=0.05)
    assert rest.p_el_cmh2o == pytest.approx(p_el0, rel=0.05)


def test_v0_choice_printed_35ml_would_move_frc() -> None:
    """Evidence for V_0 = nu*VC + RV = 33 ml over the printed 35 ml (docs/model.md)."""
    derived = resting_point(PatientParams()).frc_ml
    printed = resting_point(PatientParams().replace(chest_wall={"v0_ml": 35.0})).frc_ml
    assert abs(derived - 24.9) < abs(printed - 24.9)


@pytest.mark.parametrize(("setter", "value"), [
    ("set_cpap_pressure", -1.0), ("set_cpap_pressure", float("nan")),
    ("set_cpap_pressure", 31.0), ("set_larynx_resistance", 0.5),
    ("set_larynx_resistance", float("inf")),
])
def test_commands_outside_allowed_range_are_rejected(setter: str, value: float) -> None:
    """The core's command check (the node uses the same one); the state is untouched."""
    from preterm_lung_sim.model.patient import Patient

    patient = Patient(preset_params("high_cw"))
    before = patient.state.tobytes()
    with pytest.raises(ParameterError, match=r"outside the allowed range|is not a number"):
        getattr(patient, setter)(value)
    assert patient.state.tobytes() == before


@pytest.mark.parametrize("c_w", [-2.0, 0.0, 0.7, 3.0])
def test_derived_b_w_puts_v0_at_zero_chest_wall_pressure(c_w: float) -> None:
    """b_w = (V_0 - RV)/ln(1 + exp(-c_w/d_w)): Eq 9 gives V_cw(0) = V_0 for any c_w."""
    from preterm_lung_sim.model.constitutive import chest_wall_volume

    p = PatientParams().replace(chest_wall={"c_w_cmh2o": c_w})
    v_at_zero = chest_wall_volume.py_func(0.0, p.a_w_ml, p.b_w_ml, c_w, p.chest_wall.d_w_cmh2o)
    assert v_at_zero == pytest.approx(p.v0_ml, rel=1e-12)


def test_explicit_recruitment_offset() -> None:
    """alpha_from_beta false: alpha is the given constant (0: F_rec = gamma/(1 + e^...))."""
    p = PatientParams().replace(lung={"alpha_from_beta": False, "alpha_value": 0.0})
    assert p.alpha == 0.0
    assert PatientParams().alpha == pytest.approx(-0.76, abs=0.005)  # Table 2
    with pytest.raises(ParameterError, match="lung.alpha_value"):
        PatientParams().replace(lung={"alpha_from_beta": False, "alpha_value": 1.0})
