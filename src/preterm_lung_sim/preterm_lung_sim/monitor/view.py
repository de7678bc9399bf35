"""What one bed shows, as plain data (no ROS, no network): the bedside view's model.

A :class:`BedState` is fed by the ROS side (executor thread) with decoded
samples, breaths, diagnostics and clock ticks, and read by the server (asyncio
thread) once per wall frame: :meth:`BedState.frame` returns what arrived since
the last frame, **thinned to at most ``max_points`` samples** (the patient is
never touched: at a real-time factor of 100 a 40 ms frame carries 400 samples
of simulated time and the page gets every n-th), the latest breath's numerics,
new trend points and the alarm states.  Everything kept is bounded (a window of
samples, a trend that halves its resolution when full), so memory is flat over
any run length.

Field names are the messages' own (``RespiratoryState`` / ``BreathMetrics``),
units in the names.  The F_rec,EI alarm levels are the paper's CPAP triggers
(Table 5: 0.97, 0.95, 0.9), read from :data:`~preterm_lung_sim.model.scenarios.TABLE5`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from preterm_lung_sim.model.scenarios import TABLE5
from preterm_lung_sim.sensors import DEVICE_FIELDS

#: Waveforms drawn (RespiratoryState fields = BreathWaveform arrays), sweep order.
WAVE_FIELDS: tuple[str, ...] = ("p_ao_cmh2o", "p_a_cmh2o", "p_pl_cmh2o", "flow_ml_s", "volume_ml")
WAVE_LABELS: dict[str, str] = {"p_ao_cmh2o": "P_ao", "p_a_cmh2o": "P_A", "p_pl_cmh2o": "P_pl",
                               "flow_ml_s": "Flow", "volume_ml": "Volume"}
#: Per-breath numerics shown (BreathMetrics fields) with their labels.
NUMERIC_LABELS: dict[str, str] = {
    "tidal_volume_ml": "V_T", "rate_br_min": "Rate", "minute_ventilation_ml_min": "MV",
    "eelv_ml": "EELV", "pip_cmh2o": "PIP", "p_ao_cmh2o": "PEEP / CPAP", "f_rec_ei": "F_rec,EI",
    "larynx_resistance_cmh2o_s_l": "R_larynx", "c_l_ml_cmh2o": "C_L",
    "volume_loss_fraction": "Volume loss", "breath_index": "Breath",
}
#: What the CPAP device measures of each breath (``device_breath``, DeviceBreath fields,
#: published by a sensor node beside the patient): shown beside the model's numerics
#: when present.
DEVICE_LABELS: dict[str, str] = {
    "tidal_volume_ml": "V_T", "rate_br_min": "Rate", "minute_ventilation_ml_min": "MV",
    "peep_cmh2o": "PEEP", "pressure_swing_cmh2o": "P swing", "cpap_set_cmh2o": "CPAP set",
    "leak_l_min": "Leak", "imposed_wob_j_per_l": "WOB imposed", "eit_eelv_rel_ml": "EIT EELV",
}
#: Trends over the run: (breath end time, these fields).
TREND_FIELDS: tuple[str, ...] = ("eelv_ml", "tidal_volume_ml", "f_rec_ei", "p_ao_cmh2o")

#: The paper's F_rec,EI levels (Table 5 CPAP triggers), highest first: low, medium, high.
FREC_LEVELS: tuple[float, ...] = tuple(sorted(
    {s.cpap_trigger_f_rec for s in TABLE5.values() if s.cpap_trigger_f_rec > 0}, reverse=True))
_FREC_SEVERITY = ("low", "medium", "high")

WINDOW_S = 15.0          # simulated seconds of waveform on screen
MISSING_S = 3.0          # wall seconds without any message: patient missing (diagnostics: 1 Hz)
STALL_S = 2.0            # wall seconds without simulated time advancing (not paused): stalled
TREND_MAX = 4096         # trend points kept; then every other one is dropped (resolution halves)
FRAME_TREND_MAX = 64     # trend points sent per frame (thinned beyond)
DIGITS = 4               # decimals sent to the page
#: The patient's ``breath_sync`` diagnostic (runner/paced.py): lockstep holding each
#: breath for its ack, and holding breath 0 until a controller is ready.
SYNC_ON, SYNC_GATE = "on", "waiting for peer"


def unit_of(name: str) -> str:
    """The unit in a field name: ``flow_ml_s`` -> ``ml/s``, ``p_a_cmh2o`` -> ``cmH2O``."""
    for suffix, unit in (("_cmh2o_s_l", "cmH2O s/L"), ("_ml_cmh2o", "ml/cmH2O"),
                         ("_j_per_l", "J/L"), ("_l_min", "L/min"),
                         ("_ml_min", "ml/min"), ("_br_min", "/min"), ("_cmh2o", "cmH2O"),
                         ("_ml_s", "ml/s"), ("_ml", "ml"), ("_s", "s")):
        if name.endswith(suffix):
            return unit
    return ""


def layout() -> dict[str, Any]:
    """Traces, numerics, trends and alarm levels as the page draws them (sent once)."""
    return {
        "window_s": WINDOW_S,
        "traces": [{"key": k, "label": WAVE_LABELS[k], "unit": unit_of(k)} for k in WAVE_FIELDS],
        "numerics": [{"key": k, "label": v, "unit": unit_of(k)} for k, v in
                     NUMERIC_LABELS.items()],
        "device": [{"key": k, "label": v, "unit": unit_of(k)} for k, v in
                   DEVICE_LABELS.items()],
        "trends": [{"key": k, "label": NUMERIC_LABELS.get(k, k), "unit": unit_of(k)}
                   for k in TREND_FIELDS],
        "frec_levels": list(FREC_LEVELS),
    }


def thin(rows: np.ndarray, max_points: int) -> np.ndarray:
    """Every n-th row so that at most ``max_points`` remain; the last row is always kept."""
    n = len(rows)
    if n <= max_points or max_points <= 0:
        return rows
    stride = math.ceil(n / max_points)
    idx = np.arange(n - 1, -1, -stride)[::-1]
    return rows[idx]


def rounded(values: np.ndarray) -> list[Any]:
    """A JSON-ready list (finite values rounded; NaN/inf -> None)."""
    arr = np.round(np.asarray(values, dtype=float), DIGITS)
    out: list[Any] = arr.tolist()
    if not np.all(np.isfinite(arr)):
        out = [v if math.isfinite(v) else None for v in out]
    return out


def columns(rows: np.ndarray) -> dict[str, list[Any]]:
    """Sample rows (t, *WAVE_FIELDS) -> {"t": [...], field: [...]} for the page."""
    out = {"t": rounded(rows[:, 0]) if len(rows) else []}
    for i, name in enumerate(WAVE_FIELDS, start=1):
        out[name] = rounded(rows[:, i]) if len(rows) else []
    return out


def clean(value: Any) -> Any:
    """A JSON-safe scalar (bools kept, non-finite floats -> None)."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    try:
        f = float(value)
    except (TypeError, ValueError):
        return str(value)
    return round(f, DIGITS) if math.isfinite(f) else None


class Trend:
    """Per-breath trend points, bounded: when full, every other point is dropped and
    only every 2nd (4th, ...) new breath is kept from then on."""

    def __init__(self, max_points: int = TREND_MAX) -> None:
        self.max_points = max_points
        self.points: list[list[Any]] = []
        self.stride = 1
        self._seen = 0

    def add(self, point: list[Any]) -> bool:
        """Add one breath's point; False if the current resolution skips it."""
        self._seen += 1
        if (self._seen - 1) % self.stride:
            return False
        self.points.append(point)
        if len(self.points) > self.max_points:
            self.points = self.points[::2]
            self.stride *= 2
        return True


@dataclass
class Alarm:
    """One alarm state: ``id`` (stable), ``level`` (high/medium/low/info), ``text``."""

    id: str
    level: str
    text: str

    def to_dict(self) -> dict[str, str]:
        return {"id": self.id, "level": self.level, "text": self.text}


def frec_alarm(f_rec_ei: float | None) -> Alarm | None:
    """The lowest paper level F_rec,EI is below (0.9 high, 0.95 medium, 0.97 low)."""
    if f_rec_ei is None or not math.isfinite(f_rec_ei):
        return None
    hit = None
    for i, level in enumerate(FREC_LEVELS):
        if f_rec_ei < level:
            hit = Alarm(f"frec_{level:g}", _FREC_SEVERITY[min(i, len(_FREC_SEVERITY) - 1)],
                        f"F_rec,EI {f_rec_ei:.3f} < {level:g}")
    return hit


@dataclass
class BedState:
    """One bed (a patient namespace): what arrived, bounded, thread-safe."""

    namespace: str
    window_s: float = WINDOW_S
    wall: Callable[[], float] = time.monotonic
    created_wall: float = field(default=-1.0)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        if self.created_wall < 0:
            self.created_wall = self.wall()
        self._pending: list[np.ndarray] = []
        self._window: deque[np.ndarray] = deque()
        self.breath: dict[str, Any] | None = None
        self._breath_new = False
        self.device: dict[str, Any] | None = None
        self._device_new = False
        self.trend = Trend()
        self._trend_new: list[list[Any]] = []
        self.diag: dict[str, str] = {}
        self.diag_level = -1
        self.diag_message = ""
        self.commanded: dict[str, float] = {}
        self.last_msg_wall: float | None = None
        self.sim_time_s: float | None = None
        self._advance_wall: float | None = None
        self.messages = 0
        self._missing = False
        self.epoch = 0  # +1 whenever the bed's simulated time starts again (a new patient)
        self._last_sample_t: float | None = None
        self._last_breath_t: float | None = None

    # ----------------------------------------------------------- feeding (ROS side)
    def _seen(self, t_s: float | None) -> None:
        now = self.wall()
        self.last_msg_wall = now
        self.messages += 1
        if t_s is not None and math.isfinite(t_s) and (self.sim_time_s is None
                                                        or t_s > self.sim_time_s + 1e-9):
            self.sim_time_s = t_s
            self._advance_wall = now

    def _restart(self) -> None:
        """Simulated time went back on an ordered stream: a new patient in this namespace
        (restarted, or a replay): forget the old run's window, trend and numerics."""
        self.epoch += 1
        self._pending, self._window = [], deque()
        self.trend, self._trend_new = Trend(), []
        self.breath = self.device = None
        self.sim_time_s = self._advance_wall = None
        self._last_sample_t = self._last_breath_t = None

    def add_samples(self, rows: np.ndarray) -> None:
        """Rows (t_s, *WAVE_FIELDS) in simulated time order."""
        if len(rows) == 0:
            return
        with self._lock:
            if self._last_sample_t is not None and rows[0, 0] < self._last_sample_t - 1e-6:
                self._restart()
            self._last_sample_t = float(rows[-1, 0])
            self._pending.append(np.asarray(rows, dtype=float))
            self._seen(float(rows[-1, 0]))

    def add_breath(self, metrics: dict[str, Any], t_end_s: float) -> None:
        """One BreathMetrics (as a field dict) stamped at the breath's end."""
        with self._lock:
            if self._last_breath_t is not None and t_end_s < self._last_breath_t - 1e-6:
                self._restart()
            self._last_breath_t = t_end_s
            self.breath = {**{k: clean(v) for k, v in metrics.items()}, "t_end_s": clean(t_end_s)}
            self._breath_new = True
            point = [clean(t_end_s), *(clean(metrics.get(k)) for k in TREND_FIELDS)]
            if self.trend.add(point):
                self._trend_new.append(point)
            self._seen(t_end_s)

    def add_device(self, measured: dict[str, Any], t_end_s: float) -> None:
        """One DeviceBreath (as a field dict): what the device measured of a breath."""
        with self._lock:
            self.device = {**{k: clean(measured.get(k)) for k in DEVICE_FIELDS},
                           "t_end_s": clean(t_end_s)}
            self._device_new = True
            self._seen(t_end_s)

    def add_diagnostics(self, level: int, message: str, values: dict[str, str]) -> None:
        with self._lock:
            self.diag_level, self.diag_message, self.diag = level, message, dict(values)
            t = values.get("sim_time_s")
            try:
                self._seen(float(t) if t else None)
            except ValueError:
                self._seen(None)

    def add_clock(self, t_s: float) -> None:
        with self._lock:
            self._seen(t_s)

    def add_command(self, name: str, value: float) -> None:
        """A command seen on the bed's command topics (from any publisher)."""
        with self._lock:
            self.commanded[name] = value

    # ------------------------------------------------------------ reading (server side)
    def _trim_window(self) -> None:
        if self.sim_time_s is None:
            return
        start = self.sim_time_s - self.window_s
        while self._window and self._window[0][-1, 0] < start:
            self._window.popleft()
        while self._window and (self._window[0][0, 0] > self.sim_time_s + 1.0):
            self._window.popleft()  # a reset or a replay restarted time: drop the old future

    def frame(self, max_points: int) -> dict[str, Any]:
        """What arrived since the last frame, thinned; alarms and status always."""
        with self._lock:
            pending, self._pending = self._pending, []
            rows = np.concatenate(pending) if pending else np.zeros((0, 1 + len(WAVE_FIELDS)))
            rows = thin(rows, max_points)
            if len(rows):
                self._window.append(rows)
                self._trim_window()
            trend_new, self._trend_new = self._trend_new, []
            out: dict[str, Any] = {"samples": columns(rows)}
            if self._breath_new:
                out["breath"] = self.breath
                self._breath_new = False
            if self._device_new:
                out["device"] = self.device
                self._device_new = False
            if trend_new:
                out["trend"] = trend_new[-FRAME_TREND_MAX:] if len(trend_new) > FRAME_TREND_MAX \
                    else trend_new
            out["status"] = self._status()
            return out

    def snapshot(self, max_points: int) -> dict[str, Any]:
        """Everything a newly connected page needs (window, numerics, full trend, status)."""
        with self._lock:
            self._trim_window()
            parts = list(self._window)
            rows = np.concatenate(parts) if parts else np.zeros((0, 1 + len(WAVE_FIELDS)))
            return {"samples": columns(thin(rows, max_points)), "breath": self.breath,
                    "device": self.device, "trend": list(self.trend.points),
                    "status": self._status()}

    def window_rows(self) -> int:
        """Samples held for the on-screen window (bounded by the window and the thinning)."""
        with self._lock:
            return sum(len(p) for p in self._window) + sum(len(p) for p in self._pending)

    def _status(self) -> dict[str, Any]:
        now = self.wall()
        return {"sim_time_s": clean(self.sim_time_s), "epoch": self.epoch,
                "diag_level": self.diag_level,
                "diag_message": self.diag_message,
                "paused": self.diag.get("paused") == "True",
                "achieved_real_time_factor": clean(self.diag.get("achieved_real_time_factor")),
                "cpap_pressure_cmh2o": clean(self.diag.get("cpap_pressure_cmh2o")),
                "larynx_resistance_cmh2o_s_l": clean(self.diag.get(
                    "larynx_resistance_cmh2o_s_l")),
                "breath_sync": self.diag.get("breath_sync", ""),
                "alarms": [a.to_dict() for a in self.alarms(now)]}

    def presence(self) -> str | None:
        """A log line when the patient goes missing (nothing for :data:`MISSING_S`) or
        comes back; None otherwise (call once per frame from one thread)."""
        now = self.wall()
        with self._lock:
            missing = [a for a in self.alarms(now) if a.id == "missing"]
        was, self._missing = self._missing, bool(missing)
        if missing and not was:
            return missing[0].text
        if was and not missing:
            return f"patient {self.namespace} is back"
        return None

    def alarms(self, now: float) -> list[Alarm]:
        """Alarm states at wall time ``now`` (call with the lock held or from one thread)."""
        out: list[Alarm] = []
        if self.last_msg_wall is None:
            if now - self.created_wall > MISSING_S:
                out.append(Alarm("missing", "high", f"no patient on {self.namespace}"))
            return out
        silent = now - self.last_msg_wall
        if silent > MISSING_S:
            out.append(Alarm("missing", "high",
                             f"patient {self.namespace} silent for {silent:.0f} s"))
        b = self.breath or {}
        failed = bool(b.get("failed")) or self.diag.get("failed") == "True"
        if failed:
            ttf = self.diag.get("ttf_s")
            out.append(Alarm("failure", "high", "failure: volume loss >= 0.9" + (
                f" (TTF {float(ttf) / 3600:.3f} h)" if ttf else "")))
        if b.get("apnea"):
            out.append(Alarm("apnea", "high", "apnea"))
        frec = frec_alarm(b.get("f_rec_ei"))
        if frec is not None:
            out.append(frec)
        paused = self.diag.get("paused") == "True"
        if paused:
            out.append(Alarm("paused", "info", "paused"))
        sync = self.diag.get("breath_sync", "")
        if sync.startswith("lost"):
            out.append(Alarm("lockstep_lost", "medium", f"lockstep {sync}"))
        if sync == SYNC_GATE and not paused:  # breath 0 held until a controller is ready
            out.append(Alarm("lockstep_waiting", "info",
                             "lockstep: breath 0 waits for a controller (breath_ack peer)"))
        elif (not paused and silent <= MISSING_S and self._advance_wall is not None
                and now - self._advance_wall > STALL_S and not failed):
            if sync == SYNC_ON:
                out.append(Alarm("lockstep_waiting", "info", "lockstep: waiting for breath_ack"))
            else:
                out.append(Alarm("stalled", "medium", "stalled: simulated time not advancing"))
        if self.diag_level >= 1 and self.diag_message and not failed:
            out.append(Alarm("diagnostics", "medium" if self.diag_level == 1 else "high",
                             self.diag_message))
        return out


def bed_key(namespace: str) -> str:
    """Canonical namespace: ``""``/``"/"`` -> ``"/"``, ``bed1`` -> ``"/bed1"``."""
    ns = "/" + namespace.strip().strip("/")
    return ns


def resolve(namespace: str, name: str) -> str:
    """A patient topic of a bed: relative names under the namespace, absolute ones as is."""
    if name.startswith("/"):
        return name
    ns = bed_key(namespace)
    return f"/{name}" if ns == "/" else f"{ns}/{name}"


def frames(beds: Iterable[BedState], max_points: int) -> dict[str, Any]:
    """One wall frame of every bed."""
    return {b.namespace: b.frame(max_points) for b in beds}
