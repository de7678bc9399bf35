"""The launch files' logic, called the way ``launch`` calls it (no ``launch`` install needed).

``launch`` hands an ``OpaqueFunction`` a context whose ``launch_configurations``
are plain strings (``launch_ros`` adds non-string entries such as
``global_params``).  Each launch file is executed here and its whole path run:
``generate_launch_description()`` -> the ``OpaqueFunction``'s function with
such a context -> the ``Node`` actions and their ``OnProcessExit`` handlers.
Where ``launch`` / ``launch_ros`` are not importable (this repo's wheel
environment) they are replaced by recorders of the documented constructor
keywords; on a full ROS 2 install the real classes are used.  That the files
run under the real ``ros2 launch`` is checked by hand (docs/ros.md "Launch
files").
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.tools import launch_plan as common

LAUNCH_DIR = REPO / "src/preterm_lung_sim/launch"


def load(path: Path, name: str) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module




def context(**values: str) -> types.SimpleNamespace:
    """What ``launch`` hands an OpaqueFunction: configurations are plain strings."""
    configs: dict[str, Any] = dict(values)
    configs["global_params"] = [("use_sim_time", True)]  # launch_ros keeps lists there too
    return types.SimpleNamespace(launch_configurations=configs, is_shutdown=False)


def plan(kind: str, **values: str) -> list[Any]:
    return common.setup(kind, context(**values), build=list)


class Recorded:
    """Stands in for a launch class: keeps its constructor arguments."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


class FakeLaunchDescription(Recorded):
    @property
    def entities(self) -> list[Any]:
        return list(self.args[0])


class FakeDeclareLaunchArgument(Recorded):
    @property
    def name(self) -> str:
        return str(self.args[0])


class FakeOpaqueFunction(Recorded):
    def execute(self, ctx: Any) -> Any:  # what launch calls: function(context)
        return self.kwargs["function"](ctx)


def _launch_importable() -> bool:
    try:
        import launch  # noqa: F401
        import launch_ros  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture
def launch_api(monkeypatch: pytest.MonkeyPatch) -> bool:
    """The real ``launch`` if installed (True), else recorders of its classes (False)."""
    if _launch_importable():
        return True
    mods = {name: types.ModuleType(name) for name in (
        "launch", "launch.actions", "launch.event_handlers", "launch_ros", "launch_ros.actions")}
    classes = {"LaunchDescription": FakeLaunchDescription,
               "DeclareLaunchArgument": FakeDeclareLaunchArgument,
               "OpaqueFunction": FakeOpaqueFunction}
    for module, names in (("launch", ["LaunchDescription"]),
                          ("launch.actions", ["DeclareLaunchArgument", "OpaqueFunction",
                                              "RegisterEventHandler", "Shutdown"]),
                          ("launch.event_handlers", ["OnProcessExit"]),
                          ("launch_ros.actions", ["Node"])):
        for name in names:
            setattr(mods[module], name, classes.get(name) or type(name, (Recorded,), {}))
    for name, fake in mods.items():
        monkeypatch.setitem(sys.modules, name, fake)
    return False


def run_launch_file(filename: str, **values: str) -> tuple[list[str], list[Any]]:
    """Execute a launch file as ``ros2 launch`` does: its arguments and the actions its
    OpaqueFunction returns for ``values``."""
    module = load(LAUNCH_DIR / filename, f"launch_file_{filename.split('.')[0]}")
    entities = module.generate_launch_description().entities
    names = [e.name for e in entities if type(e).__name__.endswith("DeclareLaunchArgument")]
    opaque = [e for e in entities if type(e).__name__.endswith("OpaqueFunction")]
    assert len(opaque) == 1
    return names, opaque[0].execute(context(**values))


# ------------------------------------------------------------------ item 1: the files run
@pytest.mark.parametrize(("filename", "values", "nodes"), [
    ("patient.launch.py", {"preset": "high_cw", "real_time_factor": "10.0"}, ["/patient"]),
    ("patient_with_controller.launch.py", {"scenario": "s13", "trigger_frec": "0.95"},
     ["/patient", "/cpap_controller"]),
    ("beds.launch.py", {"beds": "3", "params_file": "config/low_cw.yaml",
                        "record_path": "bags/ward"},
     [f"/bed{i}/{n}" for i in (1, 2, 3) for n in ("patient", "cpap_controller")]),
])
def test_readme_launch_commands_build_their_nodes(launch_api: bool, monkeypatch: pytest.MonkeyPatch,
                                                  filename: str, values: dict[str, str],
                                                  nodes: list[str]) -> None:
    monkeypatch.chdir(REPO)
    names, actions = run_launch_file(filename, **values)
    assert set(values) <= set(names)
    node_actions = [a for a in actions if type(a).__name__ == "Node"]
    handlers = [a for a in actions if type(a).__name__ == "RegisterEventHandler"]
    assert len(node_actions) == len(nodes) == len(handlers)
    if launch_api:
        return  # the real classes: their attributes are launch's business
    labels = [f"{(a.kwargs['namespace'] or '').rstrip('/')}/{a.kwargs['name']}"
              for a in node_actions]
    assert labels == nodes
    for node, handler in zip(node_actions, handlers, strict=True):
        assert node.kwargs["package"] == "preterm_lung_sim"
        on_exit = handler.args[0]
        assert on_exit.kwargs["target_action"] is node  # item 3: each node is required
        with pytest.raises(common.RequiredNodeExited, match="exited with code 2"):
            on_exit.kwargs["on_exit"](types.SimpleNamespace(returncode=2), context())


def test_configurations_are_the_plain_strings() -> None:
    ctx = context(preset="high_cw", real_time_factor="10.0")
    assert common.configurations(ctx) == {"preset": "high_cw", "real_time_factor": "10.0"}


def test_patient_values_are_typed_from_the_contract() -> None:
    [spec] = plan("patient", preset="high_cw", real_time_factor="10.0", breath_sync="TRUE",
                  scenario="", namespace="/bed7")
    assert spec.executable == "patient_node" and spec.label == "/bed7/patient"
    assert spec.parameter_dict() == {"preset": "high_cw", "real_time_factor": 10.0,
                                     "breath_sync": True}


def test_beds_have_own_clock_record_path_and_lockstep(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)
    specs = plan("beds", beds="2", params_file="config/low_cw.yaml", record_path="bags/ward")
    patients = [s for s in specs if s.executable == "patient_node"]
    ctrls = [s for s in specs if s.executable == "cpap_controller_node"]
    assert [s.label for s in patients] == ["/bed1/patient", "/bed2/patient"]
    for i, (p, k) in enumerate(zip(patients, ctrls, strict=True), start=1):
        # the file first, so launch arguments override what it says
        assert p.parameters[0] == str(REPO / "config/low_cw.yaml")
        assert p.parameter_dict() == {"record_path": f"bags/ward_bed{i}", "breath_sync": True}
        assert k.remappings == (("/clock", f"/bed{i}/clock"),)
        assert k.parameter_dict() == {"use_sim_time": True}
    [patient, ctrl] = plan("patient_with_controller", breath_sync="false", cpap_pressure_cmh2o="6")
    assert patient.parameter_dict() == {"breath_sync": False}
    assert ctrl.parameter_dict() == {"cpap_pressure_cmh2o": 6.0, "use_sim_time": True}
    assert ctrl.remappings == ()  # root namespace: /clock is the patient's clock


# ------------------------------------------------- item 3: a required node's exit ends it
def test_required_node_exit_ends_the_launch() -> None:
    reasons: list[str] = []
    def shutdown(reason: str) -> str:
        reasons.append(reason)
        return reason

    callback = common.on_required_exit("/bed2/patient", shutdown)
    running = types.SimpleNamespace(is_shutdown=False)
    with pytest.raises(common.RequiredNodeExited,
                       match=r"^required node /bed2/patient exited with code 2 "):
        callback(types.SimpleNamespace(returncode=2), running)
    with pytest.raises(common.RequiredNodeExited, match="was killed by signal 9"):
        callback(types.SimpleNamespace(returncode=-9), running)
    assert callback(types.SimpleNamespace(returncode=0), running) == [
        "required node /bed2/patient exited: stopping the launch"]
    assert reasons == ["required node /bed2/patient exited: stopping the launch"]
    # during the launch's own shutdown (Ctrl-C) every exit is expected
    stopping = types.SimpleNamespace(is_shutdown=True)
    assert callback(types.SimpleNamespace(returncode=-2), stopping) is None
    assert callback(types.SimpleNamespace(returncode=1), stopping) is None


# ------------------------------------------------------------ item 4: bad launch arguments
def one_line_exit_2(capsys: pytest.CaptureFixture[str], kind: str, **values: str) -> str:
    with pytest.raises(SystemExit) as exc:
        plan(kind, **values)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_missing_params_file_is_one_line_exit_2(capsys: pytest.CaptureFixture[str],
                                                tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    err = one_line_exit_2(capsys, "beds", params_file="config/nope.yaml")
    assert "'params_file' = 'config/nope.yaml': no such file" in err
    assert str(tmp_path / "config/nope.yaml") in err


@pytest.mark.parametrize("beds", ["0", "-1", "abc", "1.5", "", "65"])
def test_bad_beds_name_the_argument_and_range(capsys: pytest.CaptureFixture[str],
                                              beds: str) -> None:
    err = one_line_exit_2(capsys, "beds", beds=beds)
    assert f"launch argument 'beds' = {beds!r}: must be an integer in [1, 64]" in err


@pytest.mark.parametrize(("name", "value", "message"), [
    ("real_time_factor", "abc", "is not a number (allowed [0, 1e+06])"),
    ("real_time_factor", "2e6", "is outside the allowed range [0, 1e+06]"),
    ("start_paused", "yes", "must be true or false"),
    ("publish_mode", "fast", "must be one of samples, breaths"),
    ("trigger_frec", "0", "is outside the allowed range (0, 1]"),
])
def test_bad_node_values_stop_before_any_node(capsys: pytest.CaptureFixture[str], name: str,
                                              value: str, message: str) -> None:
    err = one_line_exit_2(capsys, "patient_with_controller", **{name: value})
    assert f"launch argument '{name}' = {value!r} {message}".replace(" must", ": must") in err


def test_every_node_parameter_is_a_launch_argument() -> None:
    for kind in common.KINDS:
        args = common.arguments(kind)
        assert set(c.PATIENT_PARAM_BY_NAME) <= set(args), kind
        launch_only = set(args) - set(c.PATIENT_PARAM_BY_NAME) - {
            s.name for s in c.CONTROLLER_PARAMETERS}
        assert launch_only == ({"beds", "params_file"} if kind == "beds"
                               else {"namespace", "params_file"})
    assert {s.name for s in c.CONTROLLER_PARAMETERS} <= set(common.arguments("beds"))
    [spec] = plan("patient", start_paused="true", breath_sync_timeout_s="2",
                  publish_mode="breaths", horizon_h="0.5")
    assert spec.parameter_dict() == {"start_paused": True, "breath_sync_timeout_s": 2.0,
                                     "publish_mode": "breaths", "horizon_h": 0.5}


def test_launch_files_do_not_substitute_strings() -> None:
    """Item 1's bug: configurations are strings, never ``perform_substitution``'d."""
    for path in LAUNCH_DIR.glob("*.py"):
        assert "perform_substitution" not in path.read_text(), path.name

def test_launch_files_are_one_call_of_the_installed_plan() -> None:
    """The logic lives in the package (imported, type-checked, tested); a launch file
    only names its kind, so the three cannot drift apart."""
    for path in sorted(LAUNCH_DIR.glob("*.launch.py")):
        kind = path.name.removesuffix(".launch.py")
        assert kind in common.KINDS, path.name
        assert f'return description("{kind}")' in path.read_text(), path.name
    assert sorted(p.name for p in LAUNCH_DIR.iterdir() if p.suffix == ".py") == sorted(
        f"{k}.launch.py" for k in common.KINDS)
