"""HTTP + WebSocket server of the bedside page (``websockets``, asyncio, one port).

* ``GET /`` serves ``static/index.html``, ``GET /static/NAME`` the page's assets
  (a fixed list read at start; no directory walking), with a strict
  Content-Security-Policy and ``Referrer-Policy: no-referrer`` (the control token
  may be in the page's URL).
* ``/ws`` is the page's WebSocket: a ``hello`` (layout, beds, mode), a snapshot,
  then one ``frame`` per wall frame (:data:`FRAME_HZ`) in live mode, or a
  ``window`` per ``seek`` in bag mode.
* **Refused**: a request whose ``Host`` is not this server's address (DNS
  rebinding), a WebSocket whose ``Origin`` is another site's (403, one log line).
* **Input**: JSON objects only, at most :data:`MAX_MESSAGE_BYTES` (bigger closes
  that connection with 1009), at most :data:`INPUT_RATE_PER_S` per connection
  (the rest dropped); each problem is one (throttled) log line and a reply; the
  server, the page and the patient stay up.
* **Controls** (``control`` messages: CPAP, larynx resistance, pause/resume,
  reset) only when the server was started with them, and only with the per-run
  token (compared in constant time).
* A page that does not read its socket is skipped (its frames are not queued
  without bound) and resynchronised with a snapshot once it drains.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

STATIC_DIR = Path(__file__).resolve().parent / "static"
FRAME_HZ = 25.0
MAX_SAMPLES_PER_WALL_S = 2000      # per bed: beyond, a frame is thinned (every n-th sample)
MAX_MESSAGE_BYTES = 16 * 1024
INPUT_RATE_PER_S = 20.0            # messages per connection per wall second (burst: 2x)
WRITE_BUFFER_LIMIT = 4 * 1024 * 1024
#: wall seconds a closing connection may take (a client that keeps its socket after a
#: response, a browser's keep-alive, would otherwise hold the monitor's exit 10 s)
CLOSE_TIMEOUT_S = 1.0
CONTROL_ACTIONS = ("cpap", "larynx", "pause", "resume", "reset")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}
_CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'")


class Source(Protocol):
    """What the server shows: a live ward or a bag."""

    mode: str  # "live" | "bag"

    def hello(self) -> dict[str, Any]: ...
    def snapshot(self, max_points: int) -> dict[str, Any]: ...
    def frame(self, max_points: int) -> dict[str, Any] | None: ...
    def seek(self, t_s: float) -> dict[str, Any]: ...
    def control(self, bed: str, action: str, value: float | None) -> tuple[bool, str]: ...


class Log:
    """One line per event on stderr; the same key at most once per ``every_s``."""

    def __init__(self, write: Callable[[str], None] | None = None, every_s: float = 2.0) -> None:
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self._dropped: dict[str, int] = {}
        self.lines: list[str] = []

    def __call__(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self.every_s:
            self._dropped[key] = self._dropped.get(key, 0) + 1
            return
        more = self._dropped.pop(key, 0)
        self._last[key] = now
        line = f"[monitor] {text}" + (f" (+{more} more like it)" if more else "")
        self.lines = [*self.lines[-99:], line]
        self.write(line)


class Bucket:
    """Token bucket: ``rate`` per second, bursts of ``burst``."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic):
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens, self.t = burst, clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def check_control(msg: dict[str, Any], controls: bool, token: str | None,
                  beds: list[str], ranges: dict[str, tuple[float, float]]) -> str | None:
    """Why a control message is refused (None: accepted).  ``ranges``: cpap/larynx."""
    if not controls or not token:
        return "controls are off (start the monitor with --controls)"
    given = msg.get("token")
    if not isinstance(given, str) or not hmac.compare_digest(given.encode(), token.encode()):
        return "wrong or missing control token (the one the monitor printed at start)"
    action = msg.get("action")
    if action not in CONTROL_ACTIONS:
        return f"unknown action {str(action)[:40]!r} (one of {', '.join(CONTROL_ACTIONS)})"
    if msg.get("bed") not in beds:
        return f"unknown bed {str(msg.get('bed'))[:80]!r}"
    if action in ranges:
        value = msg.get("value")
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value):
            return f"{action}: value must be a number"
        lo, hi = ranges[action]
        if not lo <= value <= hi:
            return f"{action}: {value:g} is outside the allowed range [{lo:g}, {hi:g}]"
    return None


class MonitorServer:
    """The page's server (see the module docstring)."""

    def __init__(self, source: Source, *, host: str = "127.0.0.1", port: int = 0,
                 controls: bool = False, token: str | None = None,
                 ranges: dict[str, tuple[float, float]] | None = None,
                 log: Log | None = None, static_dir: Path = STATIC_DIR) -> None:
        self.source, self.host, self.port = source, host, port
        self.controls, self.token = controls, token
        self.ranges = ranges or {}
        self.log = log or Log()
        self.files = {p.name: p.read_bytes() for p in static_dir.iterdir() if p.is_file()}
        self.clients: dict[ServerConnection, dict[str, Any]] = {}
        self.allowed_hosts: set[str] = set()
        self.wildcard = False
        self.frames_sent = 0

    # ------------------------------------------------------------------- HTTP
    def _names(self, port: int) -> None:
        """The Host values this server answers to (any, when bound to every interface)."""
        self.wildcard = self.host in ("0.0.0.0", "::", "")
        hosts = {self.host, "127.0.0.1", "localhost"}
        self.allowed_hosts = {f"[{h}]:{port}" if ":" in h else f"{h}:{port}" for h in hosts}

    def _response(self, status: int, body: bytes, ctype: str) -> Response:
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                           ("Referrer-Policy", "no-referrer"), ("Content-Security-Policy", _CSP),
                           ("X-Frame-Options", "DENY"), ("Connection", "close")])
        reason = {200: "OK", 403: "Forbidden", 404: "Not Found"}.get(status, "Error")
        return Response(status, reason, headers, body)

    def process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """Host check, static files, and the WebSocket's Origin check."""
        hosts = request.headers.get_all("Host")
        host = hosts[0] if len(hosts) == 1 else ""
        if host not in self.allowed_hosts and not self.wildcard:
            self.log("host", f"refused a request for Host {host[:80]!r} (not this server)")
            return self._response(403, b"wrong Host\n", "text/plain")
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            origins = request.headers.get_all("Origin")
            origin = origins[0] if len(origins) == 1 else (None if not origins else "(several)")
            if origin is not None and origin != f"http://{host}":  # same origin only
                self.log("origin", f"refused a WebSocket from origin {origin[:80]!r}")
                return self._response(403, b"origin not allowed\n", "text/plain")
            return None
        name = "index.html" if path in ("/", "/index.html") else (
            path[len("/static/"):] if path.startswith("/static/") else "")
        body = self.files.get(name)
        if body is None:
            return self._response(404, b"not found\n", "text/plain")
        return self._response(200, body, _TYPES.get(Path(name).suffix, "application/octet-stream"))

    # -------------------------------------------------------------- WebSocket
    def _hello(self) -> str:
        hello = {"type": "hello", **self.source.hello(), "frame_hz": FRAME_HZ,
                 "controls": self.controls and self.source.mode == "live",
                 "ranges": {k: list(v) for k, v in self.ranges.items()}}
        return json.dumps(hello)

    @property
    def max_points(self) -> int:
        return max(1, int(MAX_SAMPLES_PER_WALL_S / FRAME_HZ))

    def _snapshot(self) -> str:
        return json.dumps({"type": "snapshot", **self.source.snapshot(self.max_points)})

    async def handler(self, ws: ServerConnection) -> None:
        info: dict[str, Any] = {"bucket": Bucket(INPUT_RATE_PER_S, 2 * INPUT_RATE_PER_S),
                                "stale": False}
        self.clients[ws] = info
        peer = "%s:%s" % (ws.remote_address[:2] if ws.remote_address else ("?", "?"))
        try:
            await ws.send(self._hello())
            await ws.send(self._snapshot())
            async for message in ws:
                await self._on_message(ws, info, message, peer)
        except ConnectionClosed as exc:
            if exc.rcvd is not None and exc.rcvd.code == 1009 or (
                    exc.sent is not None and exc.sent.code == 1009):
                self.log("size", f"closed the connection of {peer}: a message over "
                                 f"{MAX_MESSAGE_BYTES} bytes")
        finally:
            self.clients.pop(ws, None)

    async def _reply(self, ws: ServerConnection, payload: dict[str, Any]) -> None:
        try:
            await ws.send(json.dumps(payload))
        except ConnectionClosed:
            pass

    async def _on_message(self, ws: ServerConnection, info: dict[str, Any],
                          message: str | bytes, peer: str) -> None:
        if not info["bucket"].take():
            self.log("flood", f"dropping messages from {peer}: more than "
                              f"{INPUT_RATE_PER_S:g} per second")
            return
        if isinstance(message, bytes):
            self.log("binary", f"ignored a binary message from {peer}")
            await self._reply(ws, {"type": "error", "error": "binary messages are not accepted"})
            return
        try:
            msg = json.loads(message)
        except ValueError:
            msg = None
        if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
            self.log("malformed", f"ignored a malformed message from {peer}: "
                                  f"{message[:60]!r}")
            await self._reply(ws, {"type": "error", "error": "malformed message (expected a "
                                                             "JSON object with a 'type')"})
            return
        kind = msg["type"]
        if kind == "seek" and self.source.mode == "bag":
            t = msg.get("t_s")
            if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
                await self._reply(ws, {"type": "error", "error": "seek: t_s must be a number"})
                return
            await self._reply(ws, {"type": "window", "seq": msg.get("seq"),
                                   **self.source.seek(float(t))})
        elif kind == "control":
            await self._control(ws, msg, peer)
        elif kind == "ping":
            await self._reply(ws, {"type": "pong", "seq": msg.get("seq")})
        else:
            self.log("unknown", f"ignored a message of unknown type {kind[:40]!r} from {peer}")
            await self._reply(ws, {"type": "error", "error": f"unknown type {kind[:40]!r}"})

    async def _control(self, ws: ServerConnection, msg: dict[str, Any], peer: str) -> None:
        beds = list(self.source.hello().get("beds", []))
        reason = check_control(msg, self.controls and self.source.mode == "live", self.token,
                               beds, self.ranges)
        reply: dict[str, Any] = {"type": "control_reply", "id": msg.get("id"),
                                 "action": str(msg.get("action"))[:40]}
        if reason is not None:
            self.log("refused", f"refused a control from {peer}: {reason}")
            await self._reply(ws, {**reply, "ok": False, "message": "refused: " + reason})
            return
        value = msg.get("value")
        ok, text = await asyncio.to_thread(self.source.control, str(msg["bed"]), msg["action"],
                                           float(value) if value is not None else None)
        what = msg["action"] if value is None else f"{msg['action']} {value}"
        self.log(f"control-{msg['action']}", f"control from {peer}: {what} on {msg['bed']}: "
                                             f"{text}")
        await self._reply(ws, {**reply, "ok": ok, "message": text})

    # ------------------------------------------------------------- broadcast
    async def _broadcast(self, stop: asyncio.Event) -> None:
        period = 1.0 / FRAME_HZ
        next_t = time.monotonic()
        while not stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -1.0:
                next_t = time.monotonic()  # far behind (suspended): no burst to catch up
            try:
                await asyncio.wait_for(stop.wait(), timeout=max(0.0, delay))
                return
            except TimeoutError:
                pass
            frame = self.source.frame(self.max_points)
            if frame is None or not self.clients:
                continue
            text = json.dumps({"type": "frame", **frame})
            ready = []
            for ws, info in list(self.clients.items()):
                transport = ws.transport
                backlog = transport.get_write_buffer_size() if transport is not None else 0
                if backlog > WRITE_BUFFER_LIMIT:
                    if not info["stale"]:
                        self.log("slow", "a page is not reading its frames: skipping it")
                    info["stale"] = True
                    continue
                if info["stale"]:
                    info["stale"] = False
                    broadcast([ws], self._snapshot())
                ready.append(ws)
            broadcast(ready, text)
            self.frames_sent += 1

    async def run(self, stop: asyncio.Event,
                  ready: Callable[[str], None] | None = None) -> None:
        """Serve until ``stop`` is set; ``ready(url)`` once listening."""
        async with serve(self.handler, self.host, self.port,
                         process_request=self.process_request, max_size=MAX_MESSAGE_BYTES,
                         max_queue=16, server_header=None, compression=None,
                         close_timeout=CLOSE_TIMEOUT_S) as server:
            sock = next(iter(server.sockets))
            self.port = int(sock.getsockname()[1])
            self._names(self.port)
            host = f"[{self.host}]" if ":" in self.host else self.host
            if ready is not None:
                ready(f"http://{host}:{self.port}/")
            task = asyncio.create_task(self._broadcast(stop))
            try:
                await stop.wait()
            finally:
                task.cancel()
                try:
                    await task
                except asyncio.CancelledError:
                    pass
