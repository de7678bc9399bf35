"""The bedside view: ``preterm-lung monitor`` (docs/monitor.md).

* :mod:`.view` -- what a bed shows (waveform window, numerics, trends, alarms) and
  how a frame is thinned, as plain data (no ROS, no network);
* :mod:`.bag` -- the same view of a recorded bag, scrubbed by simulated time;
* :mod:`.server` -- the HTTP + WebSocket server of the page (127.0.0.1, origin
  and host checks, per-run control token, bounded and rate-limited input);
* :mod:`.ros_source` -- the live patient(s) over rclpy (raw CDR subscriptions);
* :mod:`.foxglove_relay` -- the same CDR bytes on a Foxglove WebSocket server;
* ``static/`` -- the page (plain HTML/JS/CSS, canvas; no build step).
"""
