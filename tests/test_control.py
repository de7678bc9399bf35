"""The controller protocol (control/): module:Class loading, parameters, the in-process loop."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from preterm_lung_sim.control import Command, PolicyParameterError, load_controller, make_policy
from preterm_lung_sim.control.loop import run_policy
from preterm_lung_sim.interface.scenario import load_scenario

USER_MODULE = '''
from preterm_lung_sim.control import Command

class Halver:
    """A plain class (no base): CPAP 4 once the measured V_T halves; larynx on apnea."""
    PARAMETERS = {"cpap_pressure_cmh2o": (4.0, 0.0, 30.0, False)}
    OBSERVATIONS = ("device", "truth")

    def __init__(self, cpap_pressure_cmh2o=4.0):
        self.cpap = cpap_pressure_cmh2o

    def reset(self, context):
        self.first = None
        self.context = context

    def decide(self, obs):
        vt = obs["tidal_volume_ml"]
        if self.first is None:
            self.first = vt
            return Command(larynx_resistance_cmh2o_s_l=25.0)
        if vt < 0.95 * self.first:
            return self.cpap
        return None

class NoDecide:
    def reset(self, context):
        pass
'''


@pytest.fixture
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    (tmp_path / "my_cpap_pkg").mkdir()
    (tmp_path / "my_cpap_pkg" / "__init__.py").write_text("")
    (tmp_path / "my_cpap_pkg" / "ctl.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "my_cpap_pkg.ctl"


def test_load_references_and_user_classes(user_module: str) -> None:
    th = load_controller("threshold", "trigger_frec=0.95,cpap_pressure_cmh2o=6")
    assert th.params == {"trigger_frec": 0.95, "cpap_pressure_cmh2o": 6.0}
    assert load_controller("pi", "{kp: 100}").params["kp"] == 100.0
    halver = load_controller(f"{user_module}:Halver", {"cpap_pressure_cmh2o": 7})
    assert halver.cpap == 7.0


@pytest.mark.parametrize(("spec", "params", "message"), [
    ("nomodule_xyz:Ctl", None, r"cannot import module 'nomodule_xyz'"),
    ("math:pi", None, r"'pi' is not a class"),
    ("{mod}:Missing", None, r"has no 'Missing'"),
    ("{mod}:NoDecide", None, r"lacks decide\(\)"),
    ("{mod}:Halver", "cpap_pressure_cmh2o=31",
     r"^parameter 'cpap_pressure_cmh2o' = 31 is outside the allowed range \[0, 30\]$"),
    ("{mod}:Halver", "gain=1", r"unknown parameter\(s\) gain"),
    ("threshold", "trigger_frec=0", r"'trigger_frec' = 0 is outside the allowed range \(0, 1\]"),
    ("threshold", "trigger_frec", r"expected name=value"),
    ("nonsense", None, r"expected package.module:Class or one of none, fixed"),
])
def test_bad_controller_is_one_line(user_module: str, spec: str, params: str | None,
                                    message: str) -> None:
    with pytest.raises(PolicyParameterError, match=message) as info:
        load_controller(spec.format(mod=user_module), params)
    assert "\n" not in str(info.value)


def test_truth_loop_equals_the_batch_loop_and_the_core_trigger() -> None:
    """run_policy (one breath per step): 'none' = run_batch bit for bit; 'threshold' at
    F_rec,EI < 0.9 = the core's own CPAP trigger (Table 5 s11), command for command."""
    from preterm_lung_sim.model import breath_loop as bl
    from preterm_lung_sim.runner.engine import BreathCollector, run_batch
    from preterm_lung_sim.trial.suite import load_suite

    scen = next(s for s in load_suite("smoke").scenarios if s.name == "high_cw_s11")
    horizon = 0.35 * 3600.0
    collector = BreathCollector()
    none = run_policy(make_policy("none"), scen.resolved(), horizon_s=horizon,
                      sinks=[collector])
    _, reference = run_batch(scen.resolved(), max_hours=horizon / 3600.0)
    assert (collector.metrics == reference).all() and none.cpap_commands == []
    result = run_policy(make_policy("threshold"), scen.resolved(), horizon_s=horizon)
    core, metrics = run_batch(load_scenario("s11"), max_hours=horizon / 3600.0)
    onset = core.cpap_start_s
    assert result.cpap_commands == [(onset, 5.0)] == [(1002.0, 5.0)]
    assert result.outcome.ttf_s is None and core.ttf_s is None
    assert metrics[-1, bl.M_PAO] == 5.0


def test_device_loop_commands_and_reset(user_module: str) -> None:
    scen = load_scenario("s3")
    ctl = load_controller(f"{user_module}:Halver")
    a = run_policy(ctl, scen, "device", seed=3, horizon_s=400.0)
    b = run_policy(ctl, scen, "device", seed=3, horizon_s=400.0)  # reset() between infants
    assert a.commands == b.commands and a.outcome.ttf_s == b.outcome.ttf_s
    assert a.commands[0] == (pytest.approx(1.0, abs=0.05), "larynx_resistance", 25.0)
    assert any(n == "cpap_pressure" and v == 4.0 for _, n, v in a.commands)
    assert ctl.context.observation == "device" and ctl.context.seed == 3
    c = run_policy(ctl, scen, "device", seed=4, horizon_s=400.0)
    assert c.commands != a.commands  # another infant's noise


def test_command_stop_and_bad_return() -> None:
    class Stopper:
        def reset(self, context: object) -> None:
            self.n = 0

        def decide(self, obs: object) -> Command | None:
            self.n += 1
            return Command(stop=True) if self.n == 10 else None

    r = run_policy(Stopper(), load_scenario("s3"), horizon_s=600.0)
    assert r.outcome.stop == "controller" and r.outcome.breaths == 10

    class Bad:
        def reset(self, context: object) -> None:
            pass

        def decide(self, obs: object) -> str:
            return "five"

    with pytest.raises(TypeError, match="expected a Command"):
        run_policy(Bad(), load_scenario("s3"), horizon_s=5.0)


def test_truth_observation_is_the_node_dict_read_on_demand() -> None:
    """What run_policy hands decide() in truth mode (a BreathObservation over the row)
    holds the keys, order, values and types of truth_observation, the policy_node's dict."""
    from preterm_lung_sim.control.loop import BreathObservation, truth_observation
    from preterm_lung_sim.model import breath_loop as bl

    class Keep:
        def reset(self, context: object) -> None:
            self.seen: list[object] = []

        def decide(self, obs: object) -> None:
            self.seen.append(obs)

    ctl = Keep()
    r = run_policy(ctl, load_scenario("s3"), horizon_s=20.0, keep_observations=True)
    assert len(ctl.seen) == len(r.breaths) == len(r.observations) == 20
    for obs, row, kept in zip(ctl.seen, r.breaths, r.observations, strict=True):
        assert isinstance(obs, BreathObservation)
        node = truth_observation(dict(zip(bl.METRIC_NAMES, row.tolist(), strict=True)))
        assert dict(obs) == obs.to_dict() == kept == node and list(obs) == list(node)
        assert [type(obs[k]) for k in node] == [type(v) for v in node.values()]
        assert obs == node and len(obs) == len(node) and "f_rec_ei" in obs
        assert obs.get("no_such_field", 7) == 7 and "no_such_field" not in obs
        with pytest.raises(KeyError):
            obs["no_such_field"]
        with pytest.raises(TypeError):
            obs["f_rec_ei"] = 0.0  # type: ignore[index]
