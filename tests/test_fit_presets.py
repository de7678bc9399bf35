"""The four Table 3 infants, recorded by ``preterm-lung simulate --record`` and fitted.

Each preset is recorded as a batch bag (0.02 h, the node's format) and fitted
blind with ``--prior auto`` (the fit picks the Table 3 prior whose pre-fit
matches best): the fit must name the right infant and every fitted parameter's
95% interval must hold the preset's value. A cross fit (low C_w from the high
C_w prior, d_w five-fold off) must find it too.
"""

from __future__ import annotations

import json

import pytest

from preterm_lung_sim.cli.main import main
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model.params import to_flat_dict

PRESETS = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")


def _fit(capsys, bag, out, *extra: str) -> dict:
    capsys.readouterr()
    assert main(["fit", str(bag), "--out", str(out), "--profile", "0", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("presets")
    out = {}
    for name in PRESETS:
        bag = root / name
        assert main(["simulate", name, "--record", str(bag), "--max-hours", "0.02"]) == 0
        out[name] = bag
    return out


def _within(result: dict, preset: str) -> list[str]:
    truth = to_flat_dict(load_scenario(preset).params)
    bad = []
    for e in result["estimates"]:
        if e["name"] in truth and not e["lower"] <= truth[e["name"]] <= e["upper"]:
            bad.append(f"{e['name']} {e['value']:.6g} [{e['lower']:.6g}, {e['upper']:.6g}] "
                       f"vs {truth[e['name']]:.6g}")
    return bad


@pytest.mark.parametrize("preset", PRESETS)
def test_preset_comes_back_within_its_intervals(bags, preset, tmp_path, capsys):
    result = _fit(capsys, bags[preset], tmp_path / "fit")
    assert result["prior"] == preset, result["prior_costs"]
    assert not _within(result, preset)
    assert result["residual_rms"]["flow"] < 1e-3  # the engine's own recording
    html = (tmp_path / "fit" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "Identifiability" in html
    again = load_scenario(str(tmp_path / "fit" / "fitted_infant.yaml")).params
    truth = to_flat_dict(load_scenario(preset).params)
    for e in result["estimates"]:
        if e["name"] in truth:
            assert abs(to_flat_dict(again)[e["name"]] - e["value"]) <= 1e-12 * abs(e["value"])


def test_low_cw_from_the_high_cw_prior(bags, tmp_path, capsys):
    result = _fit(capsys, bags["low_cw"], tmp_path / "fit", "--prior", "high_cw")
    assert result["prior"] == "high_cw"
    d_w = next(e for e in result["estimates"] if e["name"] == "chest_wall.d_w_cmh2o")
    assert abs(d_w["value"] / 2.4 - 1.0) < 1e-3
    assert not _within(result, "low_cw")
