"""README "Judge your controller on a population": its commands, run verbatim on a small
population.

The fenced block under that heading is parsed and run with bash from the repository
root; the only changes: ``--patients 64`` -> ``--patients 2`` and ``--max-horizon-h 1``
-> ``0.25`` (cost), ``trials/`` -> a temporary directory, and every ``preterm-lung trial``
gets ``--base-domain-id 222 --domain-span 2 --no-progress`` (the test's own ROS domains).
Checks: the ROS arm (the plain rclpy example on ``device_breath``) runs, one bed per infant;
the ranking line ranks it against ``threshold``; the same class in process gives the same
TTF, failure and CPAP onset per infant; the README's comparison command says so.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
from conftest import REPO, ProcessGroup

pytestmark = pytest.mark.ros

HEADING = "## Judge your controller on a population"
PATIENTS, HORIZON_H = 2, 0.25
DOMAINS = "--base-domain-id 222 --domain-span 2 --no-progress"


def readme_block() -> list[str]:
    """The section's first ```bash block, continuation lines joined: one command a line."""
    text = (REPO / "README.md").read_text()
    assert HEADING in text, "README lost its population section"
    section = text[text.index(HEADING):]
    m = re.search(r"^```bash\n(.*?)^```", section, re.M | re.S)
    assert m, "no ```bash block in the README's population section"
    return [c.strip() for c in m.group(1).replace("\\\n", " ").splitlines() if c.strip()]


def small(commands: list[str], out: Path) -> str:
    """The README's commands with the test's overrides (see the module docstring)."""
    lines = []
    for c in commands:
        if "preterm-lung trial" in c:
            assert "--patients 64" in c and "--max-horizon-h 1 " in c and "#" not in c, c
            c = c.replace("--patients 64", f"--patients {PATIENTS}")
            c = c.replace("--max-horizon-h 1 ", f"--max-horizon-h {HORIZON_H} ") + f" {DOMAINS}"
        lines.append(c.replace("trials/", f"{out}/"))
    return "set -euo pipefail\n" + "\n".join(lines) + "\n"


def test_the_overrides_touch_only_size_horizon_output_and_domains(tmp_path: Path) -> None:
    commands = readme_block()
    trials = [c for c in commands if "preterm-lung trial" in c]
    assert len(trials) == 2 and "--controller" in trials[0] and "--policy" in trials[1]
    script = small(commands, tmp_path)
    undo = (script.replace(f"--patients {PATIENTS}", "--patients 64")
            .replace(f"--max-horizon-h {HORIZON_H} ", "--max-horizon-h 1 ")
            .replace(f" {DOMAINS}", "").replace(f"{tmp_path}/", "trials/"))
    assert undo == "set -euo pipefail\n" + "\n".join(commands) + "\n"


def test_readme_population_commands_run_and_agree(ros_env: dict[str, str],
                                                  tmp_path: Path) -> None:
    import pandas as pd

    script = small(readme_block(), tmp_path)
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start(["bash", "-c", script], cwd=str(REPO), stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE, text=True)
        stdout, stderr = proc.communicate(timeout=400)
    assert proc.returncode == 0, f"{stdout}\n{stderr}"

    ros_dir, cls_dir = tmp_path / "pop_ros", tmp_path / "pop_class"
    ros_summary = json.loads((ros_dir / "summary.json").read_text())
    arms = {a["label"]: a for a in ros_summary["trial"]["arms"]}
    under_test = next(a for a in arms.values() if not a["reference"])
    assert under_test["command"] and under_test["observation"] == "device", under_test
    assert {"none", "threshold"} <= set(arms) and ros_summary["reference"] == "threshold"
    label = under_test["label"]
    for s in range(PATIENTS):  # one ROS bed per infant, recorded
        assert (ros_dir / "beds" / label / str(s) / "bag").is_dir(), s

    # the ranking: every arm once, the ROS arm against threshold (the reference)
    ranking = [line for line in stdout.splitlines() if line.startswith("ranking by RMST")]
    assert len(ranking) == 2, stdout
    ranked = re.findall(r"\d+\. (\S+) ", ranking[0])
    assert sorted(ranked) == sorted(arms), ranking[0]
    rmst = {n: a["rmst"]["rmst_h"] for n, a in ros_summary["arms"].items()}
    assert [rmst[n] for n in ranked] == sorted(rmst.values(), reverse=True)
    assert "threshold" in ranking[0] and "(reference)" in ranking[0]
    assert re.search(rf"{re.escape(label)} [\d.]+ h \([-+][\d.e-]+ h vs threshold", ranking[0])

    # the same class in process: the same result per infant
    ros = pd.read_parquet(ros_dir / "results.parquet")
    cls = pd.read_parquet(cls_dir / "results.parquet")
    cls_label = next(a["label"] for a in json.loads((cls_dir / "summary.json").read_text())
                     ["trial"]["arms"] if not a["reference"])
    a = ros[ros["arm"] == label].set_index("sample_index").sort_index()
    b = cls[cls["arm"] == cls_label].set_index("sample_index").sort_index()
    assert list(a.index) == list(b.index) == list(range(PATIENTS))
    assert (a["status"] == "ok").all() and (b["status"] == "ok").all(), a["message"].tolist()
    assert a["cpap_start_s"].notna().any(), "the rule should fire within the horizon"
    assert (a["failed"] == b["failed"]).all()
    assert a["observed_s"].to_numpy() == pytest.approx(b["observed_s"].to_numpy(), abs=1e-6)
    assert a["cpap_start_s"].to_numpy() == pytest.approx(b["cpap_start_s"].to_numpy(),
                                                         abs=1e-6, nan_ok=True)
    assert a["seed"].tolist() == b["seed"].tolist()
    assert "max |TTF difference| 0 s; 0 disagree" in stdout, stdout


def test_patients_out_of_range_is_one_line(ros_env: dict[str, str]) -> None:
    proc = subprocess.run([str(REPO / ".venv" / "bin" / "preterm-lung"), "trial", "--cohort",
                           "config/cohorts/high_cw_population.yaml", "--patients", "0",
                           "--policy", "none"], cwd=REPO, env=ros_env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].endswith(
        "--patients = 0 is outside the allowed range [1, 100000000]"), proc.stderr
    assert "Traceback" not in proc.stderr
