"""Model parameters: dataclasses loaded from ROS 2 parameter YAML and validated.

One file configures both the ROS node and the batch CLI::

    /**:
      ros__parameters:
        chest_wall:
          d_w_cmh2o: 0.48
        breathing:
          a_mus_cmh2o: 1.85

Every group below is a dataclass; its fields are the parameter names
(``chest_wall.d_w_cmh2o`` as a ROS parameter), each declared with its allowed
:class:`~.ranges.Range` (``ranged(default, Range(...))``). Values keep the
paper's units (Tables 2, 3, 6); :func:`.state.constants` converts them once
(see :mod:`units`). Derived values (VC, V_0, b_w, a_w, alpha, FRC, P_el(0))
are computed, never typed twice. The core knows only its own names: node
parameters (``real_time_factor``, ``use_sim_time``, ...) are the caller's to
strip (``interface.contract.split_parameters``).
"""

from __future__ import annotations

import dataclasses
import gc
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .ranges import APNEA_DURATION, CPAP_PRESSURE, LARYNX_RESISTANCE, ParameterError, Range
from .volume_loss import DRIVES, GAMMA_UPDATES, OPEN_FRACTIONS, RULES

_T = TypeVar("_T")


def ranged(default: _T, allowed: Range) -> _T:
    """A parameter field: its default and its allowed range (read by :func:`check_value`)."""
    return field(default=default, metadata={"range": allowed})


@dataclass(frozen=True)
class Volumes:
    """Lung volumes (Table 2)."""

    tlc_ml: float = ranged(63.0, Range(0.0, 10000.0, low_open=True))
    rv_ml: float = ranged(23.0, Range(0.0, 10000.0, low_open=True))


@dataclass(frozen=True)
class Lung:
    """Alveolar compliance curve V_A(P_el), Eqs (10)-(12), Table 2.

    c_F/d_F = 0.125/0.5 cmH2O (Table 2 prints 0.1/0.4, the ratio and alpha =
    -0.76 are the same): Tables 4-6 are reproduced with 0.5 (V_E 359.5 and
    358.2 against 359.2 and 358.2, P_el(FRC) 0.954), and so are Table 5's TTF
    ratios (docs/model.md, "d_F"). Set 0.1/0.4 for the printed values (the
    authors' later parameter set).

    The recruitment offset alpha of Eq (12) is derived from beta (F_rec(0) =
    beta, Table 2) and re-derived whenever volume loss moves c_F, d_F, gamma
    (``alpha_from_beta`` true, the default), or is the constant ``alpha_value``
    (``alpha_from_beta`` false; 0 gives the authors' later F_rec =
    gamma/(1 + exp(-(P_el - c_F)/d_F))).
    """

    k_per_cmh2o: float = ranged(0.07, Range(0.0, 10.0, low_open=True))
    beta: float = ranged(0.01, Range(0.0, 1.0, low_open=True, high_open=True))
    gamma: float = ranged(1.0, Range(0.0, 1.0, low_open=True))
    c_f_cmh2o: float = ranged(0.125, Range(0.0, 100.0, low_open=True))
    d_f_cmh2o: float = ranged(0.5, Range(0.0, 100.0, low_open=True))
    alpha_from_beta: bool = ranged(True, Range.boolean())
    alpha_value: float = ranged(0.0, Range(-10.0, 1.0, high_open=True))


@dataclass(frozen=True)
class ChestWall:
    """Softplus chest-wall curve V_cw(P_cw), Eq (9), Tables 2-3.

    ``v0_ml`` and ``b_w_ml`` are 0 to mean "derive": V_0 = nu*VC + RV and
    b_w = (V_0 - RV)/ln(1 + exp(-c_w/d_w)) (Eq 9 at P_cw = 0, V = V_0; ln 2
    for c_w = 0; see docs/model.md, "V_0 and b_w").
    """

    nu: float = ranged(0.25, Range(0.0, 1.0, low_open=True, high_open=True))
    v0_ml: float = ranged(0.0, Range(0.0, 10000.0))
    b_w_ml: float = ranged(0.0, Range(0.0, 10000.0))
    c_w_cmh2o: float = ranged(0.0, Range(-50.0, 50.0))
    d_w_cmh2o: float = ranged(0.48, Range(0.0, 100.0, low_open=True))


@dataclass(frozen=True)
class CollapsibleAirway:
    """Collapsible airway, Eqs (6) and (8), Table 2."""

    v_c_max_ml: float = ranged(2.5, Range(0.0, 1000.0, low_open=True))
    c_c_cmh2o: float = ranged(4.4, Range(-100.0, 100.0))
    d_c_cmh2o: float = ranged(4.4, Range(0.0, 100.0, low_open=True))
    k_c_cmh2o_s_l: float = ranged(0.1, Range(0.0, 1e4, low_open=True))


@dataclass(frozen=True)
class SmallAirways:
    """Small-airway resistance R_s(V_A), Eq (7), Table 2."""

    r_s_m_cmh2o_s_l: float = ranged(12.0, Range(0.0, 1e4))
    r_s_d_cmh2o_s_l: float = ranged(20.0, Range(0.0, 1e4))
    k_s: float = ranged(-15.0, Range(-1000.0, 0.0))


@dataclass(frozen=True)
class UpperAirway:
    """Upper airway: inertance and Rohrer resistance, Eq (5), Tables 2-3.

    ``expiratory_r_u_m_cmh2o_s_l`` is the laminar resistance during
    expiration (flow < 0): 20 normally, 200 for laryngeal braking. The
    turbulent coefficient during expiration is scaled by the same factor
    (Table 3: R_u,m 20 -> 200, K_u 60 -> 600).
    """

    i_u_cmh2o_s2_l: float = ranged(0.33, Range(0.0, 100.0, low_open=True))
    r_u_m_cmh2o_s_l: float = ranged(20.0, Range(0.0, 1e5, low_open=True))
    k_u_cmh2o_s2_l2: float = ranged(60.0, Range(0.0, 1e6))
    expiratory_r_u_m_cmh2o_s_l: float = ranged(20.0, LARYNX_RESISTANCE)


@dataclass(frozen=True)
class Viscoelastic:
    """Kelvin-Voigt lung tissue, Table 2."""

    c_ve_l_cmh2o: float = ranged(0.005, Range(0.0, 10.0, low_open=True))
    r_ve_cmh2o_s_l: float = ranged(20.0, Range(0.0, 1e5, low_open=True))


@dataclass(frozen=True)
class Breathing:
    """Muscle pressure Eq (13) and the breathing pattern (Computational procedures)."""

    a_mus_cmh2o: float = ranged(1.85, Range(0.0, 50.0))
    rate_br_min: float = ranged(60.0, Range(1.0, 300.0))
    rate_mode: str = ranged("constant", Range.choice("constant", "variable"))
    target_minute_ventilation_ml_min: float = ranged(360.0, Range(1.0, 1e5))
    rate_window_breaths: int = ranged(60, Range(1, 10000, kind="int"))
    apnea: bool = ranged(False, Range.boolean())
    apnea_start_s: float = ranged(120.0, Range(0.0, 1e7))
    apnea_duration_s: float = ranged(20.0, APNEA_DURATION)


@dataclass(frozen=True)
class Interventions:
    """CPAP (airway-opening pressure) and its automatic trigger."""

    p_ao_cmh2o: float = ranged(0.0, CPAP_PRESSURE)
    cpap_trigger_f_rec: float = ranged(0.0, Range(0.0, 1.0, high_open=True))
    cpap_trigger_pressure_cmh2o: float = ranged(5.0, CPAP_PRESSURE)


@dataclass(frozen=True)
class VolumeLoss:
    """Progressive volume loss (section "Progressive volume loss"; docs/model.md).

    ``rule`` (family): ``brown_ratio`` (c_F, d_F multiplied by 1 + gain (m - 1),
    m the Brown radius proportion, "this proportion applied to c_F and d_F"),
    ``brown_pip`` (c_F shifted by gain (m - 1) PIP, "increase with PIP"),
    ``brown_cf`` (c_F only). ``drive``: where the open fraction entering m is
    read: ``ei`` (F_rec at end-inspiration), ``ee`` (end-expiration) or ``mid``
    (mid-tidal P_el). ``open_fraction``: F = ``f_rec`` or ``f_rec_over_gamma``.
    ``gamma_update``: ``newly_closed``, ``follows_closed`` or ``all_closed``
    (:func:`volume_loss.permanent_closure`). ``d_f_rate``: d_F grows at this
    multiple of c_F's relative rate (1 = "this proportion applied to c_F and
    d_F"). ``gain`` scales m - 1 (1 = the literal proportion).
    Defaults: the calibrated reading of docs/model.md, "Volume-loss rule".
    """

    enabled: bool = ranged(True, Range.boolean())
    rule: str = ranged("brown_ratio", Range.choice(*RULES))
    drive: str = ranged("ei", Range.choice(*DRIVES))
    open_fraction: str = ranged("f_rec", Range.choice(*OPEN_FRACTIONS))
    gamma_update: str = ranged("follows_closed", Range.choice(*GAMMA_UPDATES))
    d_f_rate: float = ranged(1.0, Range(0.0, 10.0))
    brown_volume_ratio: float = ranged(2.0, Range(1.0, 100.0, low_open=True))
    gain: float = ranged(0.07608, Range(0.0, 1e4))
    permanent_closure_fraction: float = ranged(0.0, Range(0.0, 1.0))
    failure_volume_loss: float = ranged(0.9, Range(0.0, 1.0, low_open=True, high_open=True))


@dataclass(frozen=True)
class Initial:
    """Initial conditions, Table 6. P_el(0) = P_el at FRC unless overridden."""

    flow_ml_s: float = ranged(0.0, Range(-1e4, 1e4))
    v_c_ml: float = ranged(0.0001, Range(0.0, 1000.0, low_open=True))
    p_el_from_frc: bool = ranged(True, Range.boolean())
    p_el_cmh2o: float = ranged(0.954, Range(0.0, 100.0, low_open=True))
    p_ve_cmh2o: float = ranged(0.0, Range(-100.0, 100.0))


@dataclass(frozen=True)
class Solver:
    """Integrator tolerances (Rodas4, analytic Jacobian)."""

    rtol: float = ranged(3e-4, Range(1e-14, 1e-2))
    atol: float = ranged(3e-6, Range(1e-16, 1e-2))
    max_step_s: float = ranged(0.1, Range(1e-5, 10.0))


@dataclass(frozen=True)
class PatientParams:
    """All parameters of one virtual patient."""

    volumes: Volumes = field(default_factory=Volumes)
    lung: Lung = field(default_factory=Lung)
    chest_wall: ChestWall = field(default_factory=ChestWall)
    collapsible_airway: CollapsibleAirway = field(default_factory=CollapsibleAirway)
    small_airways: SmallAirways = field(default_factory=SmallAirways)
    upper_airway: UpperAirway = field(default_factory=UpperAirway)
    viscoelastic: Viscoelastic = field(default_factory=Viscoelastic)
    breathing: Breathing = field(default_factory=Breathing)
    interventions: Interventions = field(default_factory=Interventions)
    volume_loss: VolumeLoss = field(default_factory=VolumeLoss)
    initial: Initial = field(default_factory=Initial)
    solver: Solver = field(default_factory=Solver)

    # ---- derived values (never typed twice) ---------------------------------
    @property
    def vc_ml(self) -> float:
        """Vital capacity VC = TLC - RV (Table 2)."""
        return self.volumes.tlc_ml - self.volumes.rv_ml

    @property
    def v0_ml(self) -> float:
        """Chest-wall relaxation volume V_0 = nu*VC + RV unless given."""
        if self.chest_wall.v0_ml > 0.0:
            return self.chest_wall.v0_ml
        return self.chest_wall.nu * self.vc_ml + self.volumes.rv_ml

    @property
    def b_w_ml(self) -> float:
        """b_w = (V_0 - RV)/ln(1 + exp(-c_w/d_w)) (Eq 9 at P_cw = 0, V = V_0) unless given."""
        if self.chest_wall.b_w_ml > 0.0:
            return self.chest_wall.b_w_ml
        cw = self.chest_wall
        return (self.v0_ml - self.volumes.rv_ml) / math.log1p(math.exp(-cw.c_w_cmh2o
                                                                        / cw.d_w_cmh2o))

    @property
    def a_w_ml(self) -> float:
        """a_w = RV (Table 2): the chest wall's asymptote at large negative P_cw."""
        return self.volumes.rv_ml

    @property
    def alpha(self) -> float:
        """alpha of Eq (12): from beta, gamma, c_F, d_F, or ``lung.alpha_value``."""
        if not self.lung.alpha_from_beta:
            return self.lung.alpha_value
        return recruitment_alpha(
            self.lung.beta, self.lung.gamma, self.lung.c_f_cmh2o, self.lung.d_f_cmh2o
        )

    def replace(self, **groups: Any) -> PatientParams:
        """Copy with whole groups or ``group={field: value}`` dicts replaced."""
        kwargs = {}
        for name, value in groups.items():
            current = getattr(self, name)
            if isinstance(value, dict):
                value = dataclasses.replace(current, **value)
            kwargs[name] = value
        out = dataclasses.replace(self, **kwargs)
        validate(out)
        return out


def recruitment_alpha(beta: float, gamma: float, c_f: float, d_f: float) -> float:
    """alpha = ((1 + e^{c_F/d_F}) beta - gamma) / e^{c_F/d_F}, Eq (12)."""
    e = math.exp(c_f / d_f)
    return ((1.0 + e) * beta - gamma) / e


_GROUP_CLASSES = {
    "volumes": Volumes,
    "lung": Lung,
    "chest_wall": ChestWall,
    "collapsible_airway": CollapsibleAirway,
    "small_airways": SmallAirways,
    "upper_airway": UpperAirway,
    "viscoelastic": Viscoelastic,
    "breathing": Breathing,
    "interventions": Interventions,
    "volume_loss": VolumeLoss,
    "initial": Initial,
    "solver": Solver,
}

#: Every parameter's allowed range, from the field declarations ('group.field' -> Range).
PARAMETER_RANGES: dict[str, Range] = {
    f"{gname}.{f.name}": f.metadata["range"]
    for gname, cls in _GROUP_CLASSES.items() for f in fields(cls)
}


def parameter_range(name: str) -> Range:
    """The allowed range of parameter ``group.field``; ParameterError if unknown."""
    allowed = PARAMETER_RANGES.get(name)
    if allowed is None:
        raise ParameterError(f"unknown parameter '{name}'")
    return allowed


def describe_range(name: str) -> str:
    """Human-readable allowed values of a parameter (``(0, 100]``, ``one of a, b``)."""
    return parameter_range(name).describe()


def check_value(name: str, value: Any) -> Any:
    """Validate one parameter value; return it coerced to the declared type."""
    return parameter_range(name).check(f"parameter '{name}'", value)


def validate(p: PatientParams) -> None:
    """Range-check every field and the relations between them."""
    for gname, cls in _GROUP_CLASSES.items():
        group = getattr(p, gname)
        for f in fields(cls):
            check_value(f"{gname}.{f.name}", getattr(group, f.name))
    v = p.volumes
    if v.rv_ml >= v.tlc_ml:
        raise ParameterError(
            f"parameter 'volumes.rv_ml' = {v.rv_ml:g} must be below volumes.tlc_ml = {v.tlc_ml:g}"
        )
    if p.chest_wall.v0_ml > 0.0 and p.chest_wall.v0_ml <= v.rv_ml:
        raise ParameterError(
            f"parameter 'chest_wall.v0_ml' = {p.chest_wall.v0_ml:g} must exceed volumes.rv_ml "
            f"= {v.rv_ml:g} (or be 0 to derive nu*VC+RV)"
        )
    if p.lung.beta >= p.lung.gamma:
        raise ParameterError(
            f"parameter 'lung.beta' = {p.lung.beta:g} must be below lung.gamma = {p.lung.gamma:g}"
        )
    if not p.lung.alpha_from_beta and p.lung.alpha_value >= p.lung.gamma:
        raise ParameterError(
            f"parameter 'lung.alpha_value' = {p.lung.alpha_value:g} must be below lung.gamma = "
            f"{p.lung.gamma:g}"
        )
    if p.initial.v_c_ml >= p.collapsible_airway.v_c_max_ml:
        raise ParameterError(
            f"parameter 'initial.v_c_ml' = {p.initial.v_c_ml:g} must be below "
            f"collapsible_airway.v_c_max_ml = {p.collapsible_airway.v_c_max_ml:g}"
        )


def flatten(mapping: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1} (ROS 2 parameter naming)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def params_from_mapping(
    overrides: dict[str, Any], base: PatientParams | None = None
) -> PatientParams:
    """Build parameters from nested or dotted overrides on top of ``base``."""
    base = base or PatientParams()
    per_group: dict[str, dict[str, Any]] = {}
    for name, value in flatten(overrides).items():
        per_group.setdefault(name.partition(".")[0], {})[name.partition(".")[2]] = check_value(
            name, value
        )
    return base.replace(**per_group)


def ros_parameters(document: Any, source: str = "parameter file") -> dict[str, Any]:
    """Extract the ``ros__parameters`` mapping from a ROS 2 parameter YAML document."""
    if not isinstance(document, dict) or not document:
        raise ParameterError(f"{source}: expected a ROS 2 parameter file ('/**: ros__parameters:')")
    merged: dict[str, Any] = {}
    for node_name, body in document.items():
        name = _short_message(str(node_name))
        if not isinstance(body, dict) or "ros__parameters" not in body:
            raise ParameterError(f"{source}: entry '{name}' has no 'ros__parameters' mapping")
        params = body["ros__parameters"] or {}
        if not isinstance(params, dict):
            raise ParameterError(f"{source}: 'ros__parameters' of '{name}' must be a mapping")
        merged.update(params)
    return merged


#: Largest parameter file read (a full parameter set is a few KB; bigger files are mistakes).
MAX_PARAMETER_FILE_BYTES = 16 * 1024 * 1024
#: Longest error message quoted from a parameter file (values can be megabytes long).
_MAX_MESSAGE_CHARS = 300


def _yaml_loader() -> type:
    """libyaml's C loader when PyYAML has it (5-10x faster, linear), else the Python one."""
    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _short_message(text: str) -> str:
    """``text`` cut to :data:`_MAX_MESSAGE_CHARS` (a huge value must not flood the terminal)."""
    if len(text) <= _MAX_MESSAGE_CHARS:
        return text
    return text[: _MAX_MESSAGE_CHARS - 25] + f"... ({len(text)} characters)"


def read_yaml(path: str | Path) -> Any:
    """Read a YAML file, turning I/O, encoding and syntax problems into ParameterError.

    Missing files, directories, binary (non-UTF-8) files, files over
    :data:`MAX_PARAMETER_FILE_BYTES` and YAML too deeply nested to parse each
    give a one-line message naming the file.  Parsing is linear in the file
    size (libyaml when available).
    """
    file = Path(path)
    try:
        if file.is_dir():
            raise ParameterError(f"'{path}' is a directory, not a parameter file")
        size = file.stat().st_size
        if size > MAX_PARAMETER_FILE_BYTES:
            raise ParameterError(
                f"'{path}' is {size / 1e6:.1f} MB; parameter files are limited to "
                f"{MAX_PARAMETER_FILE_BYTES / 1e6:.0f} MB (a full parameter set is a few KB)"
            )
        raw = file.read_bytes()
    except FileNotFoundError:
        raise ParameterError(f"cannot read '{path}': no such file") from None
    except OSError as exc:
        raise ParameterError(f"cannot read '{path}': {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError(
            f"'{path}' is not a text (UTF-8) file: byte 0x{raw[exc.start]:02x} at offset "
            f"{exc.start}"
        ) from None
    collecting = gc.isenabled()
    gc.disable()  # the cyclic GC rescans the growing tree: superlinear (2x at 2 MB); no cycles
    try:
        return yaml.load(text, Loader=_yaml_loader())  # a safe loader (C or Python)
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ParameterError(f"'{path}' is not valid YAML: {_short_message(first)}") from None
    except RecursionError:
        raise ParameterError(f"'{path}' is nested too deeply to be a parameter file") from None
    finally:
        if collecting:
            gc.enable()


def load_params(path: str | Path, base: PatientParams | None = None) -> PatientParams:
    """Load and validate a ROS 2 parameter YAML file."""
    mapping = ros_parameters(read_yaml(path), source=str(path))
    mapping.pop("scenario", None)
    try:
        return params_from_mapping(mapping, base)
    except ParameterError as exc:
        raise ParameterError(_short_message(f"{path}: {exc}")) from None
    except RecursionError:
        raise ParameterError(f"{path}: parameters nested too deeply") from None


def to_flat_dict(p: PatientParams) -> dict[str, Any]:
    """Every parameter as ``{'group.field': value}`` (for ROS declare_parameter)."""
    out: dict[str, Any] = {}
    for gname in _GROUP_CLASSES:
        for key, value in dataclasses.asdict(getattr(p, gname)).items():
            out[f"{gname}.{key}"] = value
    return out
