"""The Socket.IO drive server (python-socketio 4.6.1 + engineio 3.13.2 + eventlet + flask).

What the simulator's client needs from it (../shared/docs/simulator-protocol.md):
- It never sends the Socket.IO CONNECT packet. python-socketio 4.6.1 joins every new Engine.IO
  session to the default namespace by itself (Server._handle_eio_connect calls
  _handle_connect(sid, '/')), so our `connect` handler runs and events are delivered.
- One reply per telemetry, always, to the asking sid only: `steer` with string values, `manual`
  for an empty telemetry, a safe `steer` (straight wheel, coast or brake) plus a logged warning
  for a frame that cannot be used. Handlers run synchronously (async_handlers=False: no greenlet
  per frame); a handler that raised would make engineio drop the connection, so nothing escapes
  on_telemetry, and packets socketio cannot even parse are answered too (_SimServer).
- Messages above max_message_bytes (1 MiB default, vs engineio's 100 MB) close that one
  connection with WebSocket status 1009; the server goes on. Cross-origin browser requests
  (an Origin header that is not this machine) and DNS-rebinding Host headers get 403.
"""
from __future__ import annotations

import gc
import logging
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import eventlet
import eventlet.wsgi
import socketio
from engineio.async_drivers import eventlet as _eio_eventlet
from flask import Flask, jsonify, request

from drive_server import protocol, wsfast
from drive_server.pipeline import ConnectionState, FrameHandler, Reply
from drive_server.runlog import FrameRecord, RunLog
from drive_server.status import Counters, render_html
from models.pilot import Pilot

log = logging.getLogger("drive_server")

LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "ip6-localhost"}


@dataclass
class Connection:
    """One connected simulator: its frame-path state and its run log."""
    sid: str
    state: ConnectionState
    runlog: RunLog | None
    remote_addr: str = ""


class _SimServer(socketio.Server):
    """socketio.Server that answers a telemetry even when the packet itself is broken."""

    drive_server: "DriveServer | None" = None

    def _handle_event(self, sid, namespace, id, data):
        # A client that left '/' (a '41' packet) and still sends telemetry is joined again, as
        # at connect: the simulator never sends CONNECT, and every telemetry gets a reply.
        if (namespace or "/") == "/" and not self.manager.is_connected(sid, "/") and sid in self.environ:
            log.info("%s: event outside the default namespace; joining it again", sid)
            self._handle_connect(sid, "/")
        return super()._handle_event(sid, namespace, id, data)

    def _handle_eio_message(self, sid, data):
        try:
            return super()._handle_eio_message(sid, data)
        except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
            # e.g. 42["telemetry",{broken json, 42{}, 42"x": socketio raises before any handler.
            text = data if isinstance(data, str) else repr(data)[:80]
            log.warning("%s: unparseable Socket.IO packet (%s: %s): %.80s", sid, type(exc).__name__, exc, text)
            if self.drive_server is not None and isinstance(data, str) and "telemetry" in data[:40]:
                self.drive_server.answer_broken_packet(sid, f"bad packet: {type(exc).__name__}: {exc}")


class DriveServer:
    """One pilot, one controller per connection, one run log per connection."""

    def __init__(self, pilot: Pilot, *, target_speed_mph: float = 10.0, log_dir: str | Path = "runs",
                 record_frames: bool = False, fixed_dt_s: float | None = None,
                 max_message_bytes: int = wsfast.DEFAULT_MAX_MESSAGE_BYTES, fast_unmask: bool = True,
                 allowed_origins: tuple[str, ...] = (), write_logs: bool = True):
        self.pilot = pilot
        self.target_speed_mph = float(target_speed_mph)
        self.log_dir = Path(log_dir)
        self.record_frames = record_frames
        self.max_message_bytes = int(max_message_bytes)
        self.allowed_origins = tuple(allowed_origins)
        self.write_logs = write_logs
        self.frame_handler = FrameHandler(pilot, target_speed_mph=self.target_speed_mph, fixed_dt_s=fixed_dt_s,
                                   record_frames=record_frames)
        self.connections: dict[str, Connection] = {}
        self.closed_runs: list[Path] = []
        self.counters = Counters()
        self.bound_host = "127.0.0.1"
        self.bound_port = 0
        self._stop_requested = False
        self.stop_reason = ""
        if fast_unmask:
            wsfast.install(self.max_message_bytes)

        self.sio = _SimServer(async_mode="eventlet", async_handlers=False, logger=False,
                              engineio_logger=False, cors_allowed_origins="*",  # origin_guard decides
                              max_http_buffer_size=self.max_message_bytes, allow_upgrades=True)
        self.sio.drive_server = self
        cap = self.max_message_bytes

        class CappedWebSocketWSGI(_eio_eventlet.WebSocketWSGI):
            """engineio's eventlet WebSocket with a frame cap and TCP_NODELAY."""

            def __init__(self, handler, *args, **kwargs):
                kwargs["max_frame_length"] = cap
                super().__init__(handler, *args, **kwargs)

            def __call__(self, environ, start_response):
                try:
                    environ["eventlet.input"].get_socket().setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                except (KeyError, AttributeError, OSError) as exc:
                    log.debug("TCP_NODELAY not set: %s", exc)
                return super().__call__(environ, start_response)

        # engineio keeps the driver table shared between servers: give this one its own copy.
        self.sio.eio._async = dict(self.sio.eio._async, websocket=CappedWebSocketWSGI)
        self.sio.on("connect", self.on_connect)
        self.sio.on("disconnect", self.on_disconnect)
        self.sio.on("telemetry", self.on_telemetry)

        # Explicit paths: Flask's own lookup fails when the package comes from an editable
        # install's import hook (namespace-like path), e.g. when run from a script elsewhere.
        here = Path(__file__).resolve().parent
        self.flask = Flask("drive_server", root_path=str(here), instance_path=str(here / "instance"))
        self.flask.add_url_rule("/", "index", self._index)
        self.flask.add_url_rule("/status", "status", self._status)
        self.wsgi_app = socketio.WSGIApp(self.sio, self.flask)

    # ------------------------------------------------------------------ HTTP side
    def status_snapshot(self) -> dict:
        return self.counters.snapshot(
            model=str(self.pilot.checkpoint.path), arch=self.pilot.arch, runtime=self.pilot.runtime,
            device=self.pilot.device, target_speed_mph=self.target_speed_mph,
            listening=f"{self.bound_host}:{self.bound_port}", log_dir=str(self.log_dir),
            active_runs=[str(s.runlog.dir) for s in self.connections.values() if s.runlog is not None])

    def _index(self):
        snap = self.status_snapshot()
        if request.accept_mimetypes.best == "application/json":
            return jsonify(snap)
        return render_html(snap)

    def _status(self):
        return jsonify(self.status_snapshot())

    def _host_allowed(self, hostname: str | None) -> bool:
        if not hostname:
            return False
        hostname = hostname.lower().strip("[]")
        if hostname in LOOPBACK_NAMES or hostname == self.bound_host:
            return True
        return self.bound_host not in LOOPBACK_NAMES  # listening on a LAN address on purpose

    def origin_guard(self, environ, start_response):
        """Refuse cross-origin browser requests and DNS-rebinding Host headers (403)."""
        origin = environ.get("HTTP_ORIGIN")
        host = environ.get("HTTP_HOST")
        reason = ""
        try:
            if origin and origin not in self.allowed_origins:
                if origin == "null" or not self._host_allowed(urlsplit(origin).hostname):
                    reason = f"cross-origin request from {origin[:100]!r} refused"
            if not reason and host and not self._host_allowed(urlsplit("//" + host).hostname):
                reason = f"request for host {host[:100]!r} refused"
        except ValueError:
            reason = "malformed Origin or Host header refused"
        if reason:
            log.warning("%s (%s)", reason, environ.get("REMOTE_ADDR", "?"))
            body = (reason + "\n").encode()
            start_response("403 Forbidden", [("Content-Type", "text/plain"), ("Content-Length", str(len(body)))])
            return [body]
        return self.wsgi_app(environ, start_response)

    # ------------------------------------------------------------------ Socket.IO side
    def on_connect(self, sid, environ):
        if sid in self.connections:     # a client that does send CONNECT gets here twice
            return True
        remote = f"{environ.get('REMOTE_ADDR', '?')}:{environ.get('REMOTE_PORT', '?')}"
        runlog = None
        if self.write_logs:
            try:
                runlog = RunLog(self.log_dir, record_frames=self.record_frames, meta={
                    "model": str(self.pilot.checkpoint.path), "arch": self.pilot.arch,
                    "runtime": self.pilot.runtime, "device": self.pilot.device,
                    "target_speed_mph": self.target_speed_mph, "client": remote})
            except OSError as exc:
                log.error("cannot create a run log under %s: %s (driving without a log)", self.log_dir, exc)
        state = self.frame_handler.new_connection(time.perf_counter(), name=sid)
        self.connections[sid] = Connection(sid=sid, state=state, runlog=runlog, remote_addr=remote)
        self.counters.connections_total += 1
        self.counters.connected_clients = len(self.connections)
        log.info("simulator connected: %s (sid %s), run log %s", remote, sid,
                 runlog.dir if runlog else "off")
        return True

    def on_disconnect(self, sid):
        conn = self.connections.pop(sid, None)
        self.counters.connected_clients = len(self.connections)
        if conn is not None:
            self._close_connection(conn, "disconnected")

    def _close_connection(self, conn: Connection, end_reason: str) -> None:
        if conn.runlog is None or conn.runlog.closed:
            return
        summary = conn.runlog.close(end_reason=end_reason)
        self.closed_runs.append(conn.runlog.dir)
        log.info("run %s ended (%s): %d frames, %.1f s, %.1f m, latency p50 %s ms", conn.runlog.dir,
                 summary["end_reason"], summary["frames"], summary["duration_s"], summary["distance_m"],
                 summary["latency_ms"]["p50"])

    def close_all(self, end_reason: str) -> None:
        for sid in list(self.connections):
            self._close_connection(self.connections.pop(sid), end_reason)
        self.counters.connected_clients = 0

    def on_telemetry(self, sid, *args):
        """Answer one telemetry. Never raises: every telemetry gets exactly one reply."""
        t0 = time.perf_counter()
        conn = self._connection(sid)
        self._send(conn, self.frame_handler.handle(conn.state, args, t0), t0)

    def answer_broken_packet(self, sid: str, error: str) -> None:
        t0 = time.perf_counter()
        conn = self._connection(sid)
        self._send(conn, self.frame_handler.handle_unparseable(conn.state, error, t0), t0)

    def _connection(self, sid: str) -> "Connection":
        conn = self.connections.get(sid)
        if conn is None:      # an event before connect (e.g. after a '41' left the namespace)
            self.on_connect(sid, self.sio.environ.get(sid, {}))
            conn = self.connections[sid]
        return conn

    def _send(self, conn: "Connection", reply: Reply, t0: float) -> None:
        self._reply(conn.sid, reply.event, reply.payload)
        reply.record.latency_ms = (time.perf_counter() - t0) * 1e3
        self._account(conn, reply.record)

    def _reply(self, sid: str, event: str, payload: dict) -> None:
        try:
            self.sio.emit(event, payload, room=sid)
        except Exception:  # noqa: BLE001 - e.g. the client left meanwhile; nothing to answer
            log.warning("%s: could not send %s", sid, event, exc_info=True)
            return
        # emit() only queues the packet for engineio's writer greenlet. Yield once so it goes
        # out now: otherwise, with the simulator's second request already buffered, this
        # greenlet would read and process that one first and the reply would wait for it.
        eventlet.sleep(0)

    def _account(self, conn: "Connection", rec: FrameRecord) -> None:
        c = self.counters
        c.telemetry_total += 1
        if rec.event == "manual":
            c.manual_replies += 1
        else:
            c.steer_replies += 1
        if rec.error:
            c.errors_total += 1
            c.last_error = rec.error
        c.last_speed_mph, c.last_steering, c.last_throttle = rec.speed_mph, rec.sent_steering, rec.sent_throttle
        c.recent_latency_ms.append(rec.latency_ms)
        if conn.runlog is not None:
            try:
                conn.runlog.add(rec)
            except OSError as exc:
                log.error("run log %s: write failed (%s); logging stops for this run", conn.runlog.dir, exc)
                conn.runlog = None

    # ------------------------------------------------------------------ running
    def listen(self, host: str = "127.0.0.1", port: int = 4567):
        """Bind the listening socket (raises OSError, e.g. port in use)."""
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = eventlet.listen((host, port), family=family)
        self.bound_host, self.bound_port = sock.getsockname()[:2]
        return sock

    def request_stop(self, reason: str) -> None:
        self.stop_reason = reason
        self._stop_requested = True

    def serve(self, sock, until=None, poll_s: float = 0.05) -> str:
        """Serve until request_stop() or until() returns True; close every run log; return why."""
        wsgi_log = logging.getLogger("drive_server.wsgi")
        # Everything loaded so far (torch, the model, the libraries) lives for the whole run:
        # keep it out of the garbage collector's scans, which otherwise add pauses to frames.
        gc.collect()
        gc.freeze()
        pool = eventlet.GreenPool(64)
        server_gt = eventlet.spawn(eventlet.wsgi.server, sock, self.origin_guard, log=wsgi_log,
                                   log_output=False, custom_pool=pool, socket_timeout=None, debug=False)
        try:
            while not self._stop_requested:
                if until is not None and until():
                    self.request_stop("finished")
                    break
                if server_gt.dead:
                    self.request_stop("the HTTP server stopped")
                    break
                eventlet.sleep(poll_s)
        finally:
            self.close_all(end_reason=f"server stopped ({self.stop_reason or 'exception'})")
        # eventlet.wsgi.server waits for open connections when it exits: end them first.
        with eventlet.Timeout(2.0, False):
            for gt in list(pool.coroutines_running):
                gt.kill()
            server_gt.kill()
        return self.stop_reason
