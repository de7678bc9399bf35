"""analyze_bag / make_plots on synthetic recordings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from preterm_lung_sim.recording.analysis import analyze_bag
from preterm_lung_sim.recording.bag_reader import open_bag
from preterm_lung_sim.recording.plots import make_plots
from preterm_lung_sim.recording.synthetic import write_synthetic_bag

SCHEDULE = ((0.0, 5.0), (40.0, 7.0), (80.0, 4.0))
CURVES = {"p_cmh2o": "[0, 5, 10, 20]", "v_a_ml": "[5, 20, 35, 45]", "v_cw_ml": "[10, 25, 40, 60]"}


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    meta = {"scenario": "synthetic-decline", "static_curves": CURVES}
    kw = {"duration_s": 120.0, "decline_per_s": 0.008, "cpap_schedule": SCHEDULE, "metadata": meta}
    write_synthetic_bag(root / "full", **kw)
    write_synthetic_bag(root / "state_only", breaths=False, commands=False, **kw)
    return {"full": root / "full", "state_only": root / "state_only"}


def test_breath_series_and_ttf(bags: dict[str, Path]) -> None:
    r = analyze_bag(bags["full"])
    assert r.source == "breath" and r.breaths == 120
    # f_rec = 1 - 0.008 t, failure when loss >= 0.9 -> first breath ending after 112.5 s
    assert r.ttf_hours == pytest.approx(113.0 / 3600.0, abs=1.5 / 3600.0)
    cpap = [(e.time_s, e.value) for e in r.events if e.kind == "cpap"]
    assert cpap == [(0.0, 5.0), (40.0, 7.0), (80.0, 4.0)]
    d = r.to_json_dict()
    json.dumps(d)
    assert d["metadata"]["run"]["scenario"] == "synthetic-decline"
    assert d["series_summary"]["first_tidal_volume_ml"] == pytest.approx(6.0, rel=0.02)
    assert d["simulated_hours"] == pytest.approx(120.0 / 3600.0, rel=0.01)
    assert d["truncated"] is False


def test_recomputed_from_state(bags: dict[str, Path]) -> None:
    r = analyze_bag(bags["state_only"])
    assert r.source == "state"
    assert 115 <= r.breaths <= 120
    assert r.series["tidal_volume_ml"][0] == pytest.approx(6.0, rel=0.05)
    assert r.series["c_l_ml_cmh2o"][0] == pytest.approx(1.0, rel=0.05)  # 6 ml / 6 cmH2O
    assert r.ttf_hours == pytest.approx(113.0 / 3600.0, abs=2.0 / 3600.0)
    assert [(round(e.time_s, 2), e.value) for e in r.events] == [(40.0, 7.0), (80.0, 4.0)]


def test_plots(bags: dict[str, Path], tmp_path: Path) -> None:
    r = analyze_bag(bags["full"])
    paths = make_plots(r, open_bag(bags["full"]), tmp_path / "figs")
    names = sorted(p.name for p in paths)
    assert names == [
        "fig2_pv_curves.png",
        "fig3_waveforms.png",
        "fig4_volumes.png",
        "fig5_compliance.png",
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
