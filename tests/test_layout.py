"""Checks of the built workspace layout (run after scripts/setup.sh)."""
import os
import subprocess
import xml.etree.ElementTree as ET

import pytest
from conftest import REPO, WS_INSTALL

SIM = WS_INSTALL / "preterm_lung_sim"
MSGS = WS_INSTALL / "preterm_lung_msgs"
NODES = ["patient_node", "cpap_controller_node", "recorder_node", "replay_node"]

RESPIRATORY_STATE_FIELDS = [
    "header", "breath_index", "p_ao_cmh2o", "p_a_cmh2o", "p_pl_cmh2o", "p_el_cmh2o",
    "p_ve_cmh2o", "p_ldyn_cmh2o", "p_tm_cmh2o", "p_cw_cmh2o", "p_mus_cmh2o",
    "flow_ml_s", "alveolar_flow_ml_s", "v_a_ml", "v_c_ml", "volume_ml", "f_rec",
    "r_u_cmh2o_s_l", "r_c_cmh2o_s_l", "r_s_cmh2o_s_l",
]
BREATH_METRICS_FIELDS = [
    "header", "breath_index", "start_time_s", "duration_s", "rate_br_min", "apnea",
    "tidal_volume_ml", "eelv_ml", "eilv_ml", "pip_cmh2o", "f_rec_ei", "c_l_ml_cmh2o",
    "c_w_ml_cmh2o", "c_rs_ml_cmh2o", "r_rs_min_cmh2o_s_l", "r_rs_max_cmh2o_s_l",
    "minute_ventilation_ml_min", "c_f_cmh2o", "d_f_cmh2o", "gamma",
    "volume_loss_fraction", "p_ao_cmh2o", "larynx_resistance_cmh2o_s_l", "failed",
]


def test_ament_index_marker():
    marker = SIM / "share/ament_index/resource_index/packages/preterm_lung_sim"
    assert marker.is_file(), marker


@pytest.mark.parametrize("node", NODES)
def test_node_executables(node):
    exe = SIM / "lib" / "preterm_lung_sim" / node
    assert exe.is_file(), exe
    assert os.access(exe, os.X_OK), exe


def test_console_script_in_venv():
    exe = REPO / ".venv" / "bin" / "preterm-lung"
    assert exe.is_file() and os.access(exe, os.X_OK), exe


@pytest.mark.parametrize("pkg", ["preterm_lung_sim", "preterm_lung_msgs"])
def test_package_xml_format3(pkg):
    root = ET.parse(REPO / "src" / pkg / "package.xml").getroot()
    assert root.tag == "package"
    assert root.get("format") == "3"
    assert root.findtext("name") == pkg
    installed = WS_INSTALL / pkg / "share" / pkg / "package.xml"
    assert installed.is_file(), installed


def test_sim_package_xml_depends():
    root = ET.parse(REPO / "src/preterm_lung_sim/package.xml").getroot()
    deps = {e.text for e in root.findall("exec_depend")}
    for d in ["rclpy", "std_msgs", "std_srvs", "rosgraph_msgs", "diagnostic_msgs",
              "builtin_interfaces", "preterm_lung_msgs", "python3-numpy",
              "python3-scipy", "python3-yaml"]:
        assert d in deps, d
    assert root.find("export/build_type").text == "ament_python"


def test_msgs_in_ament_index():
    marker = MSGS / "share/ament_index/resource_index/packages/preterm_lung_msgs"
    assert marker.is_file(), marker
    ifaces = MSGS / "share/ament_index/resource_index/rosidl_interfaces/preterm_lung_msgs"
    text = ifaces.read_text()
    assert "msg/RespiratoryState.msg" in text and "msg/BreathMetrics.msg" in text
    from ament_index_python.packages import get_package_share_directory
    assert get_package_share_directory("preterm_lung_msgs") == str(MSGS / "share/preterm_lung_msgs")


def test_msgs_installed_msg_files_documented():
    for name in ["RespiratoryState", "BreathMetrics"]:
        text = (MSGS / "share/preterm_lung_msgs/msg" / f"{name}.msg").read_text()
        assert text.startswith("#"), name  # leading documentation comment kept


def _fields(msg_cls):
    return list(msg_cls.get_fields_and_field_types().keys())


def test_msgs_python_module(ros_env):
    # In a subprocess with the full overlay env (LD_LIBRARY_PATH matters for
    # type support), including a serialisation round trip.
    code = (
        "import preterm_lung_msgs.msg as m\n"
        "from rclpy.serialization import serialize_message, deserialize_message\n"
        "s = m.RespiratoryState(); s.volume_ml = 42.5; s.breath_index = 3\n"
        "b = deserialize_message(serialize_message(s), m.RespiratoryState)\n"
        "assert b.volume_ml == 42.5 and b.breath_index == 3\n"
        "bm = m.BreathMetrics(); bm.failed = True\n"
        "assert deserialize_message(serialize_message(bm), m.BreathMetrics).failed\n"
        "print(','.join(m.RespiratoryState.get_fields_and_field_types()))\n"
        "print(','.join(m.BreathMetrics.get_fields_and_field_types()))\n"
    )
    out = subprocess.run([str(REPO / ".venv/bin/python"), "-c", code], env=ros_env,
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    rs, bm = out.stdout.strip().splitlines()[-2:]
    assert rs.split(",") == RESPIRATORY_STATE_FIELDS
    assert bm.split(",") == BREATH_METRICS_FIELDS


def test_msgs_types_in_process():
    import preterm_lung_msgs.msg as m
    assert _fields(m.RespiratoryState) == RESPIRATORY_STATE_FIELDS
    assert _fields(m.BreathMetrics) == BREATH_METRICS_FIELDS
    types = m.BreathMetrics.get_fields_and_field_types()
    assert types["header"] == "std_msgs/Header"
    assert types["breath_index"] == "uint32"
    assert types["apnea"] == "boolean" and types["failed"] == "boolean"


def test_config_yaml_installed():
    src = sorted(p.name for p in (REPO / "config").glob("*.yaml"))
    if not src:
        pytest.skip("no config/*.yaml yet")
    dst = SIM / "share/preterm_lung_sim/config"
    installed = sorted(p.name for p in dst.glob("*.yaml"))
    missing = set(src) - set(installed)
    assert not missing, f"not installed (re-run scripts/setup.sh): {sorted(missing)}"


def test_config_symlink():
    link = REPO / "src/preterm_lung_sim/config"
    assert link.is_symlink() and os.readlink(link) == "../../config"


def test_discovery_env_is_localhost():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 0 < int(os.environ["ROS_DOMAIN_ID"]) <= 232
