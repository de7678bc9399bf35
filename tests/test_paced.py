"""The ROS-free patient runner: pacing, lockstep, commands, events, modes (no DDS)."""

from __future__ import annotations

import numpy as np
import pytest

from preterm_lung_sim.interface.scenario import Event, Scenario, load_scenario
from preterm_lung_sim.model.breath_loop import METRIC_NAMES
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.runner.engine import run_batch
from preterm_lung_sim.runner.paced import ERROR, OK, WARN, PatientRunner, Settings

TTF = METRIC_NAMES.index("start_time_s")
P_AO = METRIC_NAMES.index("p_ao_cmh2o")
LARYNX = METRIC_NAMES.index("larynx_resistance_cmh2o_s_l")


class ListSink:
    """Collects what the runner publishes."""

    def __init__(self, peers: int = 0) -> None:
        self.sample_rows: list[np.ndarray] = []
        self.breath_rows: list[np.ndarray] = []
        self.waveforms: list[np.ndarray] = []
        self.clocks: list[float] = []
        self.reports: list = []
        self.commands: list[tuple[str, float, float]] = []
        self.logs: list[tuple[int, str]] = []
        self.peers = peers

    def samples(self, rows, offset_s, clock):
        self.sample_rows.append(rows.copy())
        if clock:
            self.clocks.append(offset_s + rows[-1, 0])

    def breaths(self, rows, offset_s, waveforms):
        self.breath_rows.append(rows.copy())
        if waveforms:
            self.waveforms.extend(w.copy() for w in waveforms)

    def clock(self, t_s):
        self.clocks.append(t_s)

    def diagnostics(self, report):
        self.reports.append(report)

    def applied(self, name, value, t_s):
        self.commands.append((name, value, t_s))

    def log(self, level, message):
        self.logs.append((level, message))

    def ack_peers(self):
        return self.peers

    @property
    def all_breaths(self) -> np.ndarray:
        return np.concatenate(self.breath_rows) if self.breath_rows else np.empty((0, 0))


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def runner(scenario: Scenario | str = "s3", sink: ListSink | None = None,
           clock=None, **settings) -> PatientRunner:
    scen = load_scenario(scenario) if isinstance(scenario, str) else scenario
    kwargs = {"real_time_factor": 0.0, **settings}
    args = (scen, Settings.from_values(kwargs), sink or ListSink())
    return PatientRunner(*args, monotonic=clock) if clock else PatientRunner(*args)


def run_until(r: PatientRunner, t_s: float) -> None:
    while r.patient.t_s < t_s - 1e-9 and r.integrating:
        r.run_once()


def test_breaths_mode_equals_samples_mode_and_batch() -> None:
    a, b = ListSink(), ListSink()
    ra = runner("s3", a, stop_on_failure=True, publish_mode="breaths")
    rb = runner("s3", b, stop_on_failure=True)
    run_until(ra, 1e9)
    run_until(rb, 1e9)
    assert ra.patient.failed and rb.patient.failed
    assert ra.patient.failure_time_s == rb.patient.failure_time_s
    # sampling stops the adaptive integrator at sample times: same breaths within the
    # solver tolerance (rtol 3e-4), not bit-identical
    np.testing.assert_allclose(a.all_breaths, b.all_breaths, rtol=2e-3, atol=1e-6)
    outcome, metrics = run_batch(load_scenario("s3"))
    assert outcome.ttf_s == ra.patient.failure_time_s
    np.testing.assert_array_equal(metrics, a.all_breaths)
    # breaths mode publishes no samples and one clock per breath
    assert not a.sample_rows and len(a.clocks) == len(a.all_breaths)
    assert b.sample_rows and sum(len(s) for s in b.sample_rows) == rb.samples_published


def test_breath_waveforms_carry_that_breaths_samples() -> None:
    sink = ListSink()
    r = runner("s3", sink, publish_mode="breaths", breath_waveforms=True)
    run_until(r, 10.0)
    breaths = sink.all_breaths
    assert len(sink.waveforms) == len(breaths) >= 9
    for row, wave in zip(breaths, sink.waveforms, strict=True):
        start, end = row[TTF], row[TTF] + row[METRIC_NAMES.index("duration_s")]
        assert np.all(wave[:, 0] >= start - 1e-9) and np.all(wave[:, 0] <= end + 1e-9)
        assert np.all(wave[:, 1] == row[0])  # breath index column
        assert len(wave) == pytest.approx((end - start) * 100, abs=1.01)


def test_events_apply_exactly_at_their_time_as_in_batch() -> None:
    scen = load_scenario({"preset": "high_cw", "horizon_h": 0.05, "events": [
        {"at_s": 30.25, "larynx_resistance_cmh2o_s_l": 200.0},
        {"at_s": 60.0, "set": {"breathing.a_mus_cmh2o": 1.5}},
        {"at_s": 90.0, "apnea_s": 15.0},
        {"at_s": 120.0, "cpap_pressure_cmh2o": 4.0}]})
    _, expected = run_batch(scen)
    for mode in ("samples", "breaths"):
        sink = ListSink()
        r = runner(scen, sink, publish_mode=mode)
        run_until(r, 1e9)
        assert r.horizon_reached and r.patient.t_s == pytest.approx(180.0)
        assert r.events_applied == 4
        got = sink.all_breaths
        if mode == "breaths":  # the same integration as the batch run: bit-identical
            np.testing.assert_array_equal(got, expected)
        else:
            np.testing.assert_allclose(got, expected, rtol=2e-3, atol=1e-6)
    ends = got[:, TTF] + got[:, METRIC_NAMES.index("duration_s")]
    assert np.all(got[ends <= 30.25, LARYNX] == pytest.approx(20.0))
    assert np.all(got[ends > 31.5, LARYNX] == pytest.approx(200.0))
    assert np.all(got[ends > 121.5, P_AO] == 4.0) and np.all(got[ends < 120.0, P_AO] == 0.0)
    assert got[:, METRIC_NAMES.index("apnea")].any()
    status = r.status()
    assert status[0] == OK and "horizon reached" in status[1]


def test_commands_once_with_history_and_rejections() -> None:
    sink = ListSink()
    r = runner("high_cw", sink, publish_mode="breaths")
    run_until(r, 5.0)
    r.command("cpap_pressure", 5.0)
    r.command("cpap_pressure", 5.0)  # the same value again: applied, not a change
    r.command("cpap_pressure", float("nan"))
    r.command("larynx_resistance", -1.0)
    run_until(r, 10.0)
    assert r.commands_rejected == 2 and r.patient.p_ao_cmh2o == 5.0
    changes = [h for h in r.command_history if h["topic"] == "cpap_pressure"]
    assert len(changes) == 1 and changes[0]["value"] == 5.0 and changes[0]["old"] == 0.0
    assert [c[:2] for c in sink.commands] == [("cpap_pressure", 5.0)] * 2
    assert any(level == WARN and "rejected cpap_pressure" in m for level, m in sink.logs)
    assert r.status()[0] == WARN  # held for WARN_HOLD_S of wall time


def test_lockstep_holds_until_ack_then_times_out() -> None:
    clock = FakeClock()
    sink = ListSink(peers=1)
    r = runner("high_cw", sink, clock=clock, publish_mode="breaths", breath_sync=True,
               breath_sync_timeout_s=2.0)
    r.run_once()
    assert r.patient.breath_index == 1
    for _ in range(5):  # no ack: held
        r.run_once()
    assert r.patient.breath_index == 1
    r.ack(0)
    r.run_once()  # the ack is taken, the next breath integrated
    assert r.patient.breath_index == 2
    clock.t += 2.5  # no ack for breath 1 within the timeout: run free
    r.run_once()
    assert r.patient.breath_index == 3
    r.run_once()  # free running: no hold after breath 2
    assert r.patient.breath_index == 4
    assert any("no breath_ack for breath 1" in m for _, m in sink.logs)
    assert r.report().values["breath_sync"] == "lost (no breath_ack)"


def test_pacing_never_early_and_reanchors() -> None:
    clock = FakeClock()
    sink = ListSink()
    r = runner("high_cw", sink, clock=clock, real_time_factor=2.0, chunk_s=0.5,
               publish_rate_hz=10.0)
    waits: list[float] = []
    published: list[tuple[float, float]] = []  # (wall time, simulated end of the chunk)

    def wait(timeout: float | None = None) -> bool:
        waits.append(timeout or 0.0)
        clock.t += timeout or 0.0
        return False

    def samples(rows, offset_s, with_clock):
        published.append((clock.t, offset_s + rows[-1, 0]))
        ListSink.samples(sink, rows, offset_s, with_clock)

    r._wake.wait = wait  # type: ignore[method-assign]
    sink.samples = samples  # type: ignore[method-assign]

    def run_chunks(n: int) -> None:
        goal = len(published) + n
        while len(published) < goal:
            r.run_once()

    run_chunks(4)
    # 0.5 s simulated per chunk at r = 2 -> 0.25 s wall each, never published early
    assert [wall - 100.0 for wall, _ in published] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert all(wall - 100.0 >= sim / 2.0 - 1e-9 for wall, sim in published)
    assert sum(waits) == pytest.approx(1.0) and max(waits) <= 0.25 + 1e-9
    assert r.patient.t_s == pytest.approx(2.0)
    clock.t += 5.0  # far behind (> MAX_LAG_S): re-anchor, no burst
    n = len(waits)
    run_chunks(2)
    assert sum(waits[n:]) == pytest.approx(0.5)


def test_pause_reset_and_failure_status() -> None:
    sink = ListSink()
    r = runner("s3", sink, publish_mode="breaths", stop_on_failure=True)
    message = r.pause(True)
    assert "paused at sim_time_s=0.000000" in message and not r.integrating
    r.pause(False)
    run_until(r, 1e9)
    level, text = r.status()
    assert level == ERROR and "TTF = 1" in text
    t_end = r.sim_time_s
    message = r.reset()
    assert "breath_index restarts at 0" in message
    assert r.patient.breath_index == 0 and r.sim_time_s > t_end  # published time goes on
    assert r.status()[0] == OK


def test_settings_reject_huge_chunk_buffers() -> None:
    with pytest.raises(ParameterError, match="samples per chunk"):
        Settings.from_values({"publish_rate_hz": 10000.0, "chunk_s": 60.0})
    with pytest.raises(ParameterError, match=r"real_time_factor.*\[0, 1e\+06\]"):
        Settings.from_values({"real_time_factor": 2e6})


def test_event_is_plain_data() -> None:
    e = Event(5.0, "apnea_s", 20.0)
    assert e.describe() == "t = 5 s: apnea of 20 s"


def test_breaths_mode_pacing_holds_each_breath_until_due() -> None:
    clock = FakeClock()
    sink = ListSink()
    r = runner("high_cw", sink, clock=clock, real_time_factor=10.0, publish_mode="breaths")
    waits: list[float] = []
    seen_at_wait: list[int] = []

    def wait(timeout: float | None = None) -> bool:
        seen_at_wait.append(len(sink.breath_rows))  # nothing published before it is due
        waits.append(timeout or 0.0)
        clock.t += timeout or 0.0
        return False

    r._stop_event.wait = wait  # type: ignore[method-assign]
    for _ in range(3):
        before = len(sink.breath_rows)
        r.run_once()
        assert len(sink.breath_rows) == before + 1
        assert seen_at_wait[-1] == before
    # one breath = 1 s simulated at 60/min; at r = 10 it is due 0.1 s after the last
    assert sum(waits) == pytest.approx(r.patient.t_s / 10.0, rel=1e-6)


@pytest.mark.parametrize("mode", ["samples", "breaths"])
def test_a_signal_stops_the_loop_without_taking_a_lock(mode: str) -> None:
    """SIGINT's handler runs between two bytecodes of the main thread, possibly
    inside ``Event.wait`` with the event's lock held (the CI hang of stop 19):
    the signal path must not take that lock, and the loop must see it within a
    wait slice even at a slow real-time factor (chunk 1 s at 0.01x = 100 s)."""
    import threading
    import time

    from preterm_lung_sim.runner.paced import IDLE_SLICE_S

    r = runner("s3", real_time_factor=0.01, publish_mode=mode, chunk_s=1.0)
    held = [r._wake._cond, r._stop_event._cond]  # what the main thread may hold
    for cond in held:
        cond.acquire()
    try:
        done = threading.Event()
        threading.Thread(target=lambda: (r.stop_from_signal(), done.set()), daemon=True).start()
        assert done.wait(2.0), "stop_from_signal blocked on a lock the loop holds"
    finally:
        for cond in held:
            cond.release()
    r2 = runner("s3", real_time_factor=0.01, publish_mode=mode, chunk_s=1.0)
    t = threading.Thread(target=r2.run, daemon=True)
    t.start()
    time.sleep(0.3)  # the loop is inside its paced wait
    t0 = time.monotonic()
    r2.stop_from_signal()
    t.join(timeout=5.0)
    assert not t.is_alive() and time.monotonic() - t0 < 5 * IDLE_SLICE_S + 1.0
