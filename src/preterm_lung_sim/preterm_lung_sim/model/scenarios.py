"""The 14 simulations of Table 5 and how to build their parameters.

Each simulation is a Table 3 preset (config/*.yaml) plus an intervention
(CPAP trigger), a permanent-closure assumption (variable gamma: 10% of the
closed fraction per breath) and one of three breathing variants: constant f,
variable f, variable f with one 20 s apnea at 2 min.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .params import (
    ParameterError,
    PatientParams,
    load_params,
    params_from_mapping,
)

VARIANTS = ("constant", "variable", "variable_apnea")


@dataclass(frozen=True)
class Table5Row:
    """One row of Table 5."""

    number: int
    preset: str  # config file stem
    permanent_closure: bool
    cpap_trigger_f_rec: float  # 0 = no CPAP
    paper_ttf_hours: tuple[float, float, float]  # constant f, variable f, variable f + AE

    @property
    def name(self) -> str:
        return f"s{self.number}"

    def describe(self) -> str:
        cw = "high C_w" if self.preset.startswith("high") else "low C_w"
        parts = [cw]
        if "braking" in self.preset:
            parts.append("laryngeal braking")
        if self.cpap_trigger_f_rec:
            parts.append(f"CPAP at F_rec,EI<{self.cpap_trigger_f_rec:g}")
        if self.permanent_closure:
            parts.append("10% permanent closure")
        return ", ".join(parts)


TABLE5: dict[str, Table5Row] = {
    s.name: s
    for s in (
        Table5Row(1, "low_cw", False, 0.0, (2.49, 2.53, 2.51)),
        Table5Row(2, "low_cw", True, 0.0, (2.25, 2.28, 2.26)),
        Table5Row(3, "high_cw", False, 0.0, (0.30, 0.32, 0.30)),
        Table5Row(4, "high_cw", True, 0.0, (0.27, 0.29, 0.27)),
        Table5Row(5, "low_cw_braking", False, 0.0, (24.7, 24.7, 24.5)),
        Table5Row(6, "low_cw_braking", True, 0.0, (22.2, 22.2, 21.9)),
        Table5Row(7, "high_cw_braking", False, 0.0, (18.5, 18.4, 17.3)),
        Table5Row(8, "high_cw_braking", True, 0.0, (16.6, 16.5, 15.0)),
        Table5Row(9, "low_cw", False, 0.9, (2.56, 2.61, 2.60)),
        Table5Row(10, "low_cw", True, 0.9, (2.32, 2.36, 2.34)),
        Table5Row(11, "high_cw", False, 0.9, (0.83, 0.79, 0.76)),
        Table5Row(12, "high_cw", True, 0.9, (0.83, 0.80, 0.77)),
        Table5Row(13, "high_cw", False, 0.95, (2.94, 2.50, 2.46)),
        Table5Row(14, "high_cw", False, 0.97, (8.57, 6.89, 6.83)),
    )
}

PERMANENT_CLOSURE_FRACTION = 0.1  # "10% permanently closed alveoli per breath"

#: (no closure, 10% permanent closure) pairs; the paper's TTF ratio is 0.89-0.91
#: in each ("time to failure is ~10% faster with the permanent collapse"). s11/s12
#: is not one: the paper has them equal (0.83, 0.83).
CLOSURE_PAIRS = (("s1", "s2"), ("s3", "s4"), ("s5", "s6"), ("s7", "s8"), ("s9", "s10"))

#: Every ordering the paper's effects imply, as (a, b) with TTF(a) < TTF(b); each
#: holds in all three columns of Table 5. High C_w fails sooner; braking, CPAP
#: and earlier CPAP extend; permanent closure shortens.
PAPER_ORDERINGS = (
    ("s3", "s1"), ("s4", "s2"), ("s7", "s5"), ("s8", "s6"), ("s11", "s9"), ("s12", "s10"),
    ("s1", "s5"), ("s3", "s7"), ("s2", "s6"), ("s4", "s8"),
    ("s2", "s1"), ("s4", "s3"), ("s6", "s5"), ("s8", "s7"), ("s10", "s9"),
    ("s1", "s9"), ("s2", "s10"), ("s3", "s11"), ("s4", "s12"), ("s11", "s13"), ("s13", "s14"),
)


def config_dir() -> Path:
    """The presets: repo-root config/ in a checkout, share/ in an install."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "config"
        if (candidate / "high_cw.yaml").is_file():
            return candidate
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("preterm_lung_sim")) / "config"
    except Exception:  # noqa: BLE001 - any failure means "not installed"
        raise ParameterError("cannot find the config/ presets directory") from None


def preset_params(preset: str) -> PatientParams:
    """Parameters of a Table 3 preset (config/<preset>.yaml)."""
    return load_params(config_dir() / f"{preset}.yaml")


def variant_overrides(variant: str) -> dict[str, Any]:
    """Breathing overrides of one Table 5 column."""
    if variant not in VARIANTS:
        raise ParameterError(f"unknown rate variant '{variant}' (allowed: {', '.join(VARIANTS)})")
    return {
        "breathing": {
            "rate_mode": "constant" if variant == "constant" else "variable",
            "apnea": variant == "variable_apnea",
        }
    }


def scenario_params(
    scenario: Table5Row, variant: str = "constant", overrides: dict[str, Any] | None = None
) -> PatientParams:
    """Full parameters of one Table 5 cell, optionally with extra overrides."""
    base = preset_params(scenario.preset)
    mapping: dict[str, Any] = variant_overrides(variant)
    mapping["interventions"] = {"cpap_trigger_f_rec": scenario.cpap_trigger_f_rec}
    mapping["volume_loss"] = {
        "permanent_closure_fraction": (
            PERMANENT_CLOSURE_FRACTION if scenario.permanent_closure else 0.0
        )
    }
    params = params_from_mapping(mapping, base)
    return params_from_mapping(overrides, params) if overrides else params


def resolve(name: str) -> tuple[str, Table5Row | None]:
    """'s3' / 'S3' / '3' -> Table 5 row; anything else is taken as a path."""
    key = name.lower()
    if key.isdigit():
        key = f"s{key}"
    if key in TABLE5:
        return key, TABLE5[key]
    path = Path(name)
    if path.is_file():
        return name, None
    if path.is_dir():
        raise ParameterError(
            f"scenario '{name}' is a directory: give a scenario YAML file or s1..s14 (Table 5)"
        )
    if path.exists():
        raise ParameterError(f"scenario '{name}' is not a regular file")
    if path.suffix.lower() in (".yaml", ".yml") or "/" in name:
        raise ParameterError(f"no such scenario file: '{name}'")
    raise ParameterError(
        f"unknown scenario '{name}': use s1..s14 (Table 5) or the path of a scenario YAML"
    )
