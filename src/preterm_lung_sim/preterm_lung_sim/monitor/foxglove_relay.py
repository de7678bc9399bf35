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


#: The shipped layout (Foxglove: Layout -> Import from file): this function's output.
LAYOUT_PATH = "config/foxglove/patient_layout.json"


def patient_layout(namespace: str = "/") -> str:
    """A Foxglove layout of one bed, built with the SDK's own layout model (JSON text).

    Left, the waveforms of ``state`` over the last 15 s of simulated time (header
    stamps): P_ao / P_A / P_pl, flow, volume; right, the per-breath trends of
    ``breath`` over the run (EELV and V_T, F_rec,EI, applied CPAP), what the device
    measures (``device_breath``: V_T, PEEP, leak; empty unless a sensor node publishes
    it) and the last breath.  Topic names are the contract's.
    """
    import foxglove.layouts as fl

    state, breath, device = (resolve(namespace, c.topic(name).name)
                             for name in ("state", "breath", "device_breath"))

    def series(topic: str, field: str, label: str) -> Any:
        return fl.PlotSeries(value=f"{topic}.{field}", label=label, enabled=True,
                             timestamp_method="headerStamp")

    def plot(title: str, paths: list[Any], window_s: float | None) -> Any:
        config = fl.PlotConfig(paths=paths, show_legend=True, legend_display="top",
                               show_x_axis_labels=True, show_y_axis_labels=True,
                               x_axis_val="timestamp", is_synced=window_s is not None)
        if window_s is not None:
            config.following_view_width = window_s
        return fl.PlotPanel(title=title, config=config)

    def label(field: str, names: dict[str, str]) -> str:
        return f"{names[field]} ({unit_of(field)})"

    waves = [plot("Pressures (cmH2O)", [series(state, f, WAVE_LABELS[f]) for f in
                                        ("p_ao_cmh2o", "p_a_cmh2o", "p_pl_cmh2o")], WINDOW_S),
             plot(label("flow_ml_s", WAVE_LABELS), [series(state, "flow_ml_s", "Flow")],
                  WINDOW_S),
             plot(label("volume_ml", WAVE_LABELS), [series(state, "volume_ml", "Volume")],
                  WINDOW_S)]
    trends = [plot("EELV and V_T (ml)", [series(breath, "eelv_ml", "EELV"),
                                         series(breath, "tidal_volume_ml", "V_T")], None),
              plot(label("f_rec_ei", NUMERIC_LABELS), [series(breath, "f_rec_ei", "F_rec,EI")],
                   None),
              plot("CPAP applied (cmH2O)", [series(breath, "p_ao_cmh2o", "CPAP")], None),
              plot("Measured by the device", [
                  series(device, f, f"{DEVICE_LABELS[f]} ({unit_of(f)})")
                  for f in ("tidal_volume_ml", "peep_cmh2o", "leak_l_min")], None),
              fl.RawMessagesPanel(title="Last breath",
                                  config=fl.RawMessagesConfig(topic_path=breath))]

    def column(panels: list[Any]) -> Any:
        return fl.SplitContainer(direction="column",
                                 items=[fl.SplitItem(content=p) for p in panels])

    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=column(waves)),
        fl.SplitItem(proportion=2, content=column(trends))]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
