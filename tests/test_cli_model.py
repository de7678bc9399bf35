"""The ``preterm-lung`` console script: model commands, JSON contracts, errors."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from preterm_lung_sim.cli.main import main
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.paper.steady_state import KEYS
from preterm_lung_sim.runner.engine import run_scenario

REPO = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).parent / "preterm-lung"


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``preterm-lung ARGS`` run by its ``main()`` in this process, from the repo root.

    The same code path as the console script minus the interpreter's start-up (~3 s
    per call: numpy, numba's cached kernels); ``test_console_script_runs_with_one_line_errors``
    runs the installed script itself as a process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(REPO), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse: exit 2 after its usage line
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(["preterm-lung", *args], code, out.getvalue(),
                                       err.getvalue())


def test_console_script_is_installed_in_the_venv() -> None:
    assert SCRIPT.exists(), "make setup installs preterm-lung into .venv/bin"


def test_console_script_runs_with_one_line_errors() -> None:
    """The installed script as a process: output, exit code 2 and one line, no traceback."""
    ok = subprocess.run([str(SCRIPT), "simulate", "s1", "--max-hours", "0.001", "--json"],
                        capture_output=True, text=True, timeout=300, cwd=REPO)
    assert ok.returncode == 0 and json.loads(ok.stdout)["scenario"] == "s1", ok.stderr
    bad = subprocess.run([str(SCRIPT), "simulate", "s99"], capture_output=True, text=True,
                         timeout=300, cwd=REPO)
    assert bad.returncode == 2 and "unknown scenario 's99'" in bad.stderr
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_steady_state_json_keys_exactly() -> None:
    out = cli("steady-state", "config/high_cw.yaml", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert list(result) == list(KEYS)
    assert result["tidal_volume_ml"] == pytest.approx(6.0, rel=0.1)


def test_simulate_json_matches_in_process_patient() -> None:
    out = cli("simulate", "s3", "--json", "--max-hours", "2")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert set(result) == {"scenario", "rate", "apnea", "ttf_hours", "breaths",
                           "simulated_hours", "horizon_hours", "events_applied", "wall_s"}
    outcome = run_scenario(load_scenario("s3"), max_hours=2.0)
    assert result["scenario"] == "s3" and result["rate"] == "constant"
    assert result["apnea"] is False and result["horizon_hours"] == 2.0
    assert result["ttf_hours"] == outcome.ttf_hours
    assert result["breaths"] == outcome.breaths


def test_simulate_variable_rate_with_apnea_and_yaml_scenario(tmp_path: Path) -> None:
    scenario = tmp_path / "mine.yaml"
    scenario.write_text("/**:\n  ros__parameters:\n    preset: high_cw\n"
                        "    volume_loss:\n      gain: 0.2\n")
    out = cli("simulate", str(scenario), "--rate", "variable", "--apnea", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["rate"] == "variable" and result["apnea"] is True
    assert result["ttf_hours"] is not None and result["ttf_hours"] < 0.3


def test_simulate_reports_no_failure_as_null() -> None:
    out = cli("simulate", "s1", "--max-hours", "0.01", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["ttf_hours"] is None
    assert result["simulated_hours"] == pytest.approx(0.01, abs=1e-3)


@pytest.mark.parametrize(("args", "needle"), [
    (("simulate", "s99"), "unknown scenario 's99'"),
    (("steady-state", "no/such.yaml"), "cannot read"),
    (("simulate", "s3", "--max-hours", "-1"), "--max-hours"),
    (("table5", "--scenarios", "s0"), "s0"),
])
def test_errors_are_one_line_exit_2(args: tuple[str, ...], needle: str) -> None:
    out = cli(*args)
    assert out.returncode == 2
    assert needle in out.stderr
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_bad_value_in_yaml_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    chest_wall:\n      d_w_cmh2o: -2.0\n")
    out = cli("steady-state", str(bad))
    assert out.returncode == 2
    assert "chest_wall.d_w_cmh2o" in out.stderr and "-2.0" in out.stderr
    assert "Traceback" not in out.stderr


def test_table5_subset_json() -> None:
    out = cli("table5", "--scenarios", "s3", "s4", "--json", "--jobs", "2")
    assert out.returncode == 0, out.stderr
    cells = json.loads(out.stdout)["cells"]
    assert [(c["scenario"], c["variant"]) for c in cells] == [
        (s, v) for s in ("s3", "s4") for v in ("constant", "variable", "variable_apnea")]
    for c in cells:
        assert c["ratio"] == pytest.approx(c["ttf_hours"] / c["paper_hours"])


def test_stability_json() -> None:
    out = cli("stability", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    nominal = rows[0]
    assert nominal["parameter"] == "nominal" and nominal["stable"] is True
    assert len(nominal["eigenvalues"]) == 4
    assert len(rows) == 1 + 2 * 20


def test_simulate_record_then_analyze_reports_the_same_ttf(tmp_path: Path) -> None:
    scenario = tmp_path / "fast.yaml"
    scenario.write_text("/**:\n  ros__parameters:\n    preset: high_cw\n"
                        "    volume_loss:\n      gain: 0.5\n")
    bag = tmp_path / "bag"
    out = cli("simulate", str(scenario), "--record", str(bag), "--json")
    assert out.returncode == 0, out.stderr
    simulated = json.loads(out.stdout)
    assert simulated["ttf_hours"] is not None
    analysis = cli("analyze", str(bag), "--json")
    assert analysis.returncode == 0, analysis.stderr
    result = json.loads(analysis.stdout)
    assert result["ttf_hours"] == pytest.approx(simulated["ttf_hours"], rel=1e-9)
    assert result["breaths"] == simulated["breaths"]
    assert result["truncated"] is False


def test_steady_state_json_reports_end_expiratory_and_inspiratory_volume() -> None:
    out = cli("steady-state", "high_cw", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert 23.0 < result["eelv_ml"] < result["eilv_ml"] < 40.0


@pytest.mark.parametrize(("args", "needle"), [
    (("calibrate", "--free", "gain,k_u"), "--free"),
    (("calibrate", "--free", "gain,gain"), "--free"),
    (("calibrate", "--fit", "s99"), "cell 's99'"),
    (("calibrate", "--score", "s3:sometimes"), "unknown variant"),
    (("calibrate", "--candidates", "nonsense"), "--candidates"),
    (("calibrate", "--cap", "0.5"), "--cap"),
    (("calibrate", "--fit", "s3", "--free", "gain,d_f_rate"), "at least as many fit cells"),
])
def test_calibrate_errors_are_one_line_exit_2(args: tuple[str, ...], needle: str) -> None:
    out = cli(*args)
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_calibrate_lists_candidates() -> None:
    from preterm_lung_sim.paper.calibration import CANDIDATES, DEFAULT_CANDIDATE

    out = cli("calibrate", "--list")
    assert out.returncode == 0, out.stderr
    names = [line.split()[0] for line in out.stdout.splitlines()]
    assert names == list(CANDIDATES) and DEFAULT_CANDIDATE in names


@pytest.mark.slow
def test_calibrate_fits_on_fit_cells_and_scores_only_held_out_cells() -> None:
    out = cli("calibrate", "--candidates", "literal_ei", "--fit", "s3", "--score", "s3 s4",
              "--json", "--jobs", "2")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["held_out"] == ["s4:constant"]  # the fit cell is not scored
    (row,) = result["results"]
    assert row["fit_cells"]["s3:constant"] == pytest.approx(1.0, abs=0.005)
    assert list(row["score_cells"]) == ["s4:constant"]
    assert row["score_n"] == 1
