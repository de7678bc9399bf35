"""The patient's topics on a Foxglove WebSocket server (``foxglove-sdk``), as ROS sees them.

Each topic is a channel under its ROS name (``/state``, ``/bed1/breath``) with
its ROS type as the schema name, the full ``ros2msg`` definition as rosbag2
writes it (:func:`~preterm_lung_sim.recording.definitions.schema_text`) and
message encoding ``cdr``: the bytes relayed are the very CDR bytes the monitor's
raw subscriptions receive, so Foxglove decodes them as it decodes a bag.  Log
times are simulated time (the messages' stamps); the server's time follows the
patient's clock (``Capability.Time``), so Foxglove's plots run on simulated time.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.recording.definitions import schema_text

from .view import DEVICE_LABELS, NUMERIC_LABELS, WAVE_LABELS, WINDOW_S, resolve, unit_of

TIME_BROADCAST_S = 0.05  # wall seconds between server time broadcasts


class FoxgloveRelay:
    """A Foxglove server in its own context; :meth:`add` a topic, :meth:`log` its bytes."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="preterm-lung-sim monitor", host=host, port=port, context=self.context,
            capabilities=[foxglove.Capability.Time])
        self.port = int(self.server.port)
        self.host = host
        self.channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._time_wall = 0.0
        self.messages = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def add(self, topic: str, msgtype: str) -> None:
        """Advertise ``topic`` (idempotent)."""
        with self._lock:
            if topic in self.channels:
                return
            schema = self._fg.Schema(name=msgtype, encoding="ros2msg",
                                     data=schema_text(msgtype).encode("utf-8"))
            self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="cdr",
                                                    context=self.context)

    def log(self, topic: str, data: bytes, t_ns: int | None) -> None:
        """Relay one CDR message (log time = simulated ns; None: now)."""
        channel = self.channels.get(topic)
        if channel is None:
            return
        channel.log(bytes(data), log_time=t_ns)
        self.messages += 1

    def time(self, t_ns: int) -> None:
        """The server's time (simulated), at most every :data:`TIME_BROADCAST_S` wall s."""
        now = time.monotonic()
        if now - self._time_wall >= TIME_BROADCAST_S:
            self._time_wall = now
            self.server.broadcast_time(int(t_ns))

    def stop(self) -> None:
        for channel in list(self.channels.values()):
            channel.close()
        self.server.stop()


#: The shipped layouts (Foxglove: Layout -> Import from file; Lichtblick: the same), each
#: this module's :func:`patient_layout` output: the waveforms over the whole run (bags and
#: live), and over the last :data:`~.view.WINDOW_S` s of a live connection.
LAYOUT_PATH = "config/foxglove/patient_layout.json"
LIVE_LAYOUT_PATH = "config/foxglove/patient_layout_live.json"
#: Classic Studio panel-title keys: the Foxglove app's and Lichtblick's (both written).
TITLE_KEYS = ("foxglovePanelTitle", "lichtblickPanelTitle")


def patient_layout(namespace: str = "/", follow_s: float | None = None) -> str:
    """A Foxglove / Lichtblick layout of one bed (JSON text, the classic Studio format).

    The format the Foxglove app exports and imports (*Layout -> Import from file*) and
    Lichtblick reads: ``configById`` (panel id ``Type!name`` -> panel config),
    ``layout`` (binary split tree of those ids), ``globalVariables``, ``userNodes``,
    ``playbackConfig``.  Left, the waveforms of ``state`` (header stamps): P_ao / P_A /
    P_pl, flow, volume; right, the per-breath trends of ``breath`` over the run (EELV
    and V_T, F_rec,EI, applied CPAP), what the device measures (``device_breath``: V_T,
    PEEP, leak; empty unless a sensor node publishes it) and the last breath.  Topic
    names are the contract's.  ``follow_s``: the waveforms show the last ``follow_s``
    s (the plots' following view width) instead of the whole run; Lichtblick v1.19
    moves that window only while new data extend the time range (a live connection),
    not while a bag plays, whose range is fixed.
    """
    state, breath, device = (resolve(namespace, c.topic(name).name)
                             for name in ("state", "breath", "device_breath"))
    config_by_id: dict[str, dict[str, Any]] = {}

    def series(topic: str, field: str, label: str) -> dict[str, Any]:
        return {"value": f"{topic}.{field}", "label": label, "enabled": True,
                "timestampMethod": "headerStamp"}

    def titled(title: str) -> dict[str, str]:
        return dict.fromkeys(TITLE_KEYS, title)

    def plot(key: str, title: str, paths: list[dict[str, Any]], wave: bool) -> str:
        config: dict[str, Any] = {
            **titled(title), "paths": paths, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "showXAxisLabels": True, "showYAxisLabels": True,
            "xAxisVal": "timestamp", "isSynced": wave}
        if wave and follow_s is not None:
            config["followingViewWidth"] = follow_s
        config_by_id[f"Plot!{key}"] = config
        return f"Plot!{key}"

    def label(field: str, names: dict[str, str]) -> str:
        unit = unit_of(field)
        return f"{names[field]} ({unit})" if unit else names[field]

    waves = [plot("pressures", "Pressures (cmH2O)", [series(state, f, WAVE_LABELS[f]) for f in
                                                     ("p_ao_cmh2o", "p_a_cmh2o", "p_pl_cmh2o")],
                  True),
             plot("flow", label("flow_ml_s", WAVE_LABELS), [series(state, "flow_ml_s", "Flow")],
                  True),
             plot("volume", label("volume_ml", WAVE_LABELS),
                  [series(state, "volume_ml", "Volume")], True)]
    trends = [plot("eelv_vt", "EELV and V_T (ml)", [series(breath, "eelv_ml", "EELV"),
                                                   series(breath, "tidal_volume_ml", "V_T")],
                   False),
              plot("f_rec_ei", label("f_rec_ei", NUMERIC_LABELS),
                   [series(breath, "f_rec_ei", "F_rec,EI")], False),
              plot("cpap", "CPAP applied (cmH2O)", [series(breath, "p_ao_cmh2o", "CPAP")], False),
              plot("device", "Measured by the device", [
                  series(device, f, f"{DEVICE_LABELS[f]} ({unit_of(f)})")
                  for f in ("tidal_volume_ml", "peep_cmh2o", "leak_l_min")], False)]
    config_by_id["RawMessages!last_breath"] = {
        **titled("Last breath"), "topicPath": breath, "diffEnabled": False,
        "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False}
    trends.append("RawMessages!last_breath")

    def split(direction: str, ids: list[Any]) -> Any:
        """Equal shares of ``ids`` as a binary tree: first = 1/n, second = the rest."""
        if len(ids) == 1:
            return ids[0]
        return {"direction": direction, "first": ids[0], "second": split(direction, ids[1:]),
                "splitPercentage": round(100.0 / len(ids), 3)}

    layout = {"configById": config_by_id, "globalVariables": {}, "userNodes": {},
              "playbackConfig": {"speed": 1.0},
              "layout": {"direction": "row", "first": split("column", waves),
                         "second": split("column", trends), "splitPercentage": 60.0}}
    return json.dumps(layout, indent=2) + "\n"


def shipped_layouts() -> dict[str, str]:
    """The shipped layout files (repository paths) and their content."""
    return {LAYOUT_PATH: patient_layout(), LIVE_LAYOUT_PATH: patient_layout(follow_s=WINDOW_S)}
