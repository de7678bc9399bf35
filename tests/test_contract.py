"""The interface contract is the one source of truth (no DDS).

The ROS tables of docs/ros.md, package.xml dependencies, the layering of the packages and the
launch files are checked against the code here.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import REPO

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model.params import ParameterError

PKG = REPO / "src/preterm_lung_sim/preterm_lung_sim"

#: Python import name -> rosdep key (``-pip`` keys for packages only on PyPI).
ROSDEP_KEYS = {
    "numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml",
    "numba": "python3-numba", "mcap": "python3-mcap-pip",
    "mcap_ros2": "python3-mcap-ros2-support-pip", "zstandard": "python3-zstandard",
    "lz4": "python3-lz4", "matplotlib": "python3-matplotlib", "tqdm": "python3-tqdm",
    "dask": "python3-dask", "distributed": "python3-distributed",
    "pyarrow": "python3-pyarrow-pip", "SALib": "python3-salib-pip", "pandas": "python3-pandas",
    "statsmodels": "python3-statsmodels", "pyedflib": "python3-pyedflib-pip",
    "websockets": "python3-websockets", "foxglove": "python3-foxglove-sdk-pip",
}


def imports_of(path: Path) -> set[str]:
    """Top-level module names imported anywhere in a file (lazy imports included)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def package_imports(sub: str = "") -> dict[str, set[str]]:
    return {str(p.relative_to(PKG)): imports_of(p) for p in sorted((PKG / sub).rglob("*.py"))}


def test_package_xml_declares_every_runtime_import() -> None:
    root = ET.parse(REPO / "src/preterm_lung_sim/package.xml").getroot()
    declared = {e.text for e in root if e.tag in ("exec_depend", "depend")}
    used = set().union(*package_imports().values()) - set(sys.stdlib_module_names)
    used -= {"preterm_lung_sim", "launch", "launch_ros"}
    missing = sorted(ROSDEP_KEYS.get(m, m) for m in used if ROSDEP_KEYS.get(m, m) not in declared)
    assert not missing, f"package.xml lacks exec_depend for {missing}"
    launch = set().union(*(imports_of(p) for p in [
        *(REPO / "src/preterm_lung_sim/launch").glob("*.py"), PKG / "tools/launch_plan.py"]))
    assert {"launch", "launch_ros"} <= launch and {"launch", "launch_ros"} <= declared


@pytest.mark.parametrize("sub", ["model", "interface", "runner", "recording"])
def test_layers_without_rclpy(sub: str) -> None:
    """The core, the contract, the runner and the recording library never import rclpy
    at module level (recording's replay/ros_types import it lazily, inside functions)."""
    for name, path in ((n, PKG / n) for n in package_imports(sub)):
        top = {n.names[0].name.split(".")[0] if isinstance(n, ast.Import) else
               (n.module or "").split(".")[0]
               for n in ast.parse(path.read_text()).body
               if isinstance(n, (ast.Import, ast.ImportFrom))}
        assert "rclpy" not in top, name


def test_no_import_circle_between_cli_and_nodes() -> None:
    def refers(files: dict[str, set[str]], target: str) -> list[str]:
        out = []
        for name in files:
            text = (PKG / name).read_text()
            if re.search(rf"preterm_lung_sim\.{target}\b|from \.\.{target}\b", text):
                out.append(name)
        return out
    cli_to_nodes = refers(package_imports("cli"), "nodes")
    nodes_to_cli = refers(package_imports("nodes"), "cli")
    assert not (cli_to_nodes and nodes_to_cli), (cli_to_nodes, nodes_to_cli)


ROS_PAGE = REPO / "docs/ros.md"
TABLES_BEGIN = "<!-- contract tables: begin"
TABLES_END = "<!-- contract tables: end -->"


def contract_tables_on_page() -> str:
    """The text between the contract-table markers of docs/ros.md."""
    text = ROS_PAGE.read_text()
    assert TABLES_BEGIN in text and TABLES_END in text, f"{ROS_PAGE} lost its table markers"
    start = text.index("\n", text.index(TABLES_BEGIN)) + 1
    return text[start:text.index(TABLES_END, start)]


def test_ros_page_tables_are_the_contract() -> None:
    """docs/ros.md holds exactly ``markdown_tables()`` (scripts/update_ros_tables.py)."""
    assert contract_tables_on_page() == c.markdown_tables().rstrip("\n") + "\n", (
        "docs/ros.md contract tables are stale: run "
        ".venv/bin/python scripts/update_ros_tables.py")


def test_ros_page_topic_table_is_the_contract() -> None:
    section = contract_tables_on_page()
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `([^`]+)` \|.*$", section, re.M)}
    for spec in c.TOPICS:
        row = rows.get(spec.name)
        assert row is not None, f"docs/ros.md lacks topic {spec.name}"
        q = spec.qos
        for word in (spec.msg_type.split("/")[-1], q.reliability, q.durability, str(q.depth)):
            assert word in row, (spec.name, word, row)


def test_ros_page_parameter_table_is_the_contract() -> None:
    section = contract_tables_on_page()
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `([^`]+)` \|.*$", section, re.M)}
    for spec in c.PATIENT_PARAMETERS:
        row = rows.get(spec.name)
        assert row is not None, f"docs/ros.md lacks parameter {spec.name}"
        default = spec.default if not isinstance(spec.default, bool) else str(
            spec.default).lower()
        assert f"`{default!s}`" in row or (default == "" and '`""`' in row), (spec.name, row)
        if spec.type in ("double", "choice"):
            assert spec.allowed() in row, (spec.name, spec.allowed(), row)
        assert ("start only" in row) == spec.start_only, (spec.name, row)


def test_update_ros_tables_finds_and_fixes_a_stale_page(tmp_path: Path) -> None:
    """scripts/update_ros_tables.py --check fails on a stale copy; without it, it repairs it."""
    script = [sys.executable, str(REPO / "scripts/update_ros_tables.py")]
    ok = subprocess.run([*script, "--check"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    page = tmp_path / "ros.md"
    page.write_text(ROS_PAGE.read_text().replace("| `real_time_factor` | `1.0` |",
                                                 "| `real_time_factor` | `2.0` |"))
    stale = subprocess.run([*script, "--check", "--page", str(page)], capture_output=True,
                           text=True, timeout=60)
    assert stale.returncode == 1 and "stale" in stale.stderr
    subprocess.run([*script, "--page", str(page)], check=True, capture_output=True, timeout=60)
    assert page.read_text() == ROS_PAGE.read_text()


def test_launch_files_installed_and_use_contract_names() -> None:
    src = REPO / "src/preterm_lung_sim/launch"
    files = sorted(p.name for p in src.glob("*.launch.py"))
    assert files == ["beds.launch.py", "patient.launch.py", "patient_with_controller.launch.py"]
    for p in src.glob("*.py"):
        compile(p.read_text(), str(p), "exec")
    # the launch arguments are derived from the contract: tests/test_launch.py
    installed = REPO / "ros2_ws/install/preterm_lung_sim/share/preterm_lung_sim/launch"
    if installed.is_dir():
        assert {p.name for p in installed.glob("*.launch.py")} == set(files)


def test_parameter_specs_check_types_and_ranges() -> None:
    rtf = c.PATIENT_PARAM_BY_NAME["real_time_factor"]
    assert rtf.check(2) == 2.0 and rtf.check("2e2") == 200.0
    with pytest.raises(ParameterError, match=r"outside the allowed range \[0, 1e\+06\]"):
        rtf.check("2e6")
    with pytest.raises(ParameterError, match="true or false"):
        c.PATIENT_PARAM_BY_NAME["breath_sync"].check(1)
    trig = {s.name: s for s in c.CONTROLLER_PARAMETERS}["trigger_frec"]
    assert trig.allowed() == "(0, 1]" and trig.check(1) == 1.0
    with pytest.raises(ParameterError, match=r"\(0, 1\]"):
        trig.check(0.0)
    with pytest.raises(ParameterError, match="use_sim_time"):
        c.split_parameters({"use_sim_time": "maybe"})


def test_clock_rule() -> None:
    assert c.clock_topic("/") == "/clock" and c.clock_topic("") == "/clock"
    assert c.clock_topic("/bed1") == "/bed1/clock"


def test_scenario_resolver_forms(tmp_path: Path) -> None:
    assert load_scenario("s11").table5_row == "s11"
    assert load_scenario("high_cw").params.chest_wall == load_scenario("s3").params.chest_wall
    ros_file = tmp_path / "p.yaml"
    ros_file.write_text("/**:\n  ros__parameters:\n    preset: high_cw\n    breath_sync: true\n"
                        "    use_sim_time: false\n    chest_wall:\n      d_w_cmh2o: 4.0\n")
    scen = load_scenario(str(ros_file))
    assert scen.params.chest_wall.d_w_cmh2o == 4.0
    assert scen.node_parameters == {"breath_sync": True}  # node keys never reach the model
    plain = tmp_path / "s.yaml"
    plain.write_text("table5: s13\nvariant: variable\nhorizon_h: 1.5\n"
                     "events:\n  - {at_s: 10, apnea_s: 20}\n")
    scen = load_scenario(str(plain))
    assert scen.table5_row == "s13" and scen.params.breathing.rate_mode == "variable"
    assert scen.horizon_s == 5400.0 and scen.events[0].kind == "apnea_s"
    for bad, msg in (({"preset": "high_cw", "table5": "s1"}, "only one of"),
                     ({"events": [{"at_s": 1, "apnea_s": 900}]}, r"events\[0\]\.apnea_s"),
                     ({"events": [{"at_s": 1, "jump": 1}]}, r"events\[0\]"),
                     ({"events": [{"at_s": 1, "set": {"volumes.x": 1}}]}, "unknown parameter"),
                     ({"variant": "fast"}, "variant")):
        with pytest.raises(ParameterError, match=msg):
            load_scenario(bad)
    with pytest.raises(ParameterError, match="directory"):
        load_scenario(str(tmp_path))
    for text in ("", "/**: {}\n", "/patient:\n  use_sim_time: true\n"):
        empty = tmp_path / "empty.yaml"
        empty.write_text(text)
        with pytest.raises(ParameterError, match="holds no parameters"):
            load_scenario(str(empty))  # the CLI refuses what the node only warns about
    with pytest.raises(ParameterError, match="unknown scenario 'nope'"):
        load_scenario("nope")


def test_parameter_files_that_give_the_node_nothing_are_named(tmp_path: Path) -> None:
    from preterm_lung_sim.nodes._startup import parameter_file_warnings

    files = {"empty": "", "wild_empty": "/**: {}\n",
             "other": "/other:\n  ros__parameters:\n    a: 1\n",
             "mine": "/bed1/patient:\n  ros__parameters:\n    real_time_factor: 2.0\n",
             "wild": "/**:\n  ros__parameters:\n    real_time_factor: 2.0\n",
             "star": "/*/patient:\n  ros__parameters:\n    chunk_s: 0.02\n"}
    warned = {}
    for name, text in files.items():
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        warned[name] = parameter_file_warnings(["--ros-args", "--params-file", str(path)],
                                               "/bed1/patient")
    assert all(warned[k] for k in ("empty", "wild_empty", "other")), warned
    assert not any(warned[k] for k in ("mine", "wild", "star")), warned
    assert "running on defaults" in warned["other"][0] and "/other" in warned["other"][0]
