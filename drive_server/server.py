"""The drive server: connections, run logs and the HTTP side around the frame path.

Rooms (docs/server.md, "A frame's journey"):
- drive_server.transport: the pinned Socket.IO stack (python-socketio 4.6.1 + engineio 3.13.2 +
  eventlet), joining clients that never send CONNECT, the capped WebSocket with whole-buffer
  unmasking; per-server TransportSettings.
- drive_server.httpguard: the WSGI middleware that refuses cross-site browser requests (403).
- drive_server.pipeline: FrameHandler, one telemetry in, one reply and one FrameRecord out.
- drive_server.runlog / stats / status: the run folder, the run statistics, the status page.
DriveServer wires them: one FrameHandler, one Connection (frame-path state + run log) per
simulator, replies sent to the asking sid only, and a clean close of every run log on stop.
"""
from __future__ import annotations

import gc
import logging
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import eventlet
import eventlet.wsgi
import socketio

from drive_server.dashboard import Dashboard
from drive_server.faults import BAD_PACKET, SEND
from drive_server.httpguard import OriginGuard
from drive_server.pipeline import ConnectionState, FrameHandler, Reply
from drive_server.runlog import FrameRecord, RunLog
from drive_server.snapshot import ModelFacts, ServerSnapshot
from drive_server.stats import RunStats
from drive_server.status import status_app
from drive_server.transport import (DEFAULT_MAX_MESSAGE_BYTES, SimulatorSocketServer, TransportSettings,
                                    http_protocol_class)
from models.core.pilot import Pilot

log = logging.getLogger("drive_server")

#: A frame whose handling costs more CPU time than this, the model's inference aside, counts as
#: a bad packet for the connection's rate limit (transport.BadPacketPacer): a valid JPEG can be
#: made slow to handle, and one client sending such frames back to back must not take the CPU
#: from the others. CPU time of this thread, not wall time: on a loaded machine a simulator's
#: ~1 ms frame often takes 10+ ms of wall time (the first version, on wall time, paused the
#: simulator itself 0.2 s several times a second at load ~10); a large model's inference is not
#: held against the frame either.
SLOW_FRAME_MS = 10.0
#: A run log that cannot open (a full or unwritable disk) is tried again after this long.
LOG_RETRY_S = 1.0


@dataclass
class Connection:
    """One connected simulator: its frame-path state (its RunStats included) and its run log."""
    sid: str
    state: ConnectionState
    runlog: RunLog | None
    remote_addr: str = ""
    log_pending: bool = False      # the run log opens at the first telemetry (no folder for a silent socket)
    log_retry_s: float = 0.0       # time.monotonic() before which a run log that could not open is not retried

    @property
    def stats(self) -> RunStats:
        """The run's statistics: the one count of this connection's answered frames."""
        return self.state.stats


class DriveServer:
    """One pilot, one controller per connection, one run log per connection."""

    def __init__(self, pilot: Pilot, *, target_speed_mph: float = 10.0, log_dir: str | Path = "runs",
                 record_frames: bool = False, fixed_dt_s: float | None = None,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, fast_unmask: bool = True,
                 allowed_origins: tuple[str, ...] = (), write_logs: bool = True):
        self.pilot = pilot
        self.model_facts = ModelFacts.of(pilot)
        self.target_speed_mph = float(target_speed_mph)
        self.log_dir = Path(log_dir)
        self.record_frames = record_frames
        self.write_logs = write_logs
        self.frame_handler = FrameHandler(pilot, target_speed_mph=self.target_speed_mph,
                                          fixed_dt_s=fixed_dt_s, record_frames=record_frames)
        self.connections: dict[str, Connection] = {}
        self.closed_runs: list[Path] = []
        self.totals = RunStats("server", keep_all=False)   # every frame of every connection
        self.connections_total = 0
        self.bound_host = "127.0.0.1"
        self.bound_port = 0
        self._stop_requested = False
        self.stop_reason = ""
        self.closing = False          # set when stopping: no new connection, no new frame
        self._in_flight = 0           # telemetries being answered right now
        self.log_faults_total = 0     # writes the disk refused, all run logs together (/status)
        self.last_log_fault = ""
        self.transport = TransportSettings(max_message_bytes=int(max_message_bytes), fast_unmask=fast_unmask)
        self.sio = SimulatorSocketServer(self.transport, on_unparseable_telemetry=self.answer_broken_packet,
                                         on_websocket_open=self.on_websocket_open)
        self.sio.on("connect", self.on_connect)
        self.sio.on("disconnect", self.on_disconnect)
        self.sio.on("telemetry", self.on_telemetry)
        # GET /: keeps references on the frame path, works on request; reads the server through snapshot()
        self.dashboard = Dashboard(self.snapshot, pilot.spec)
        self.http_guard = OriginGuard(socketio.WSGIApp(self.sio, status_app(self.status_snapshot, self.dashboard)),
                                      allowed_origins=tuple(allowed_origins))
        self.wsgi_app = self.http_guard

    def snapshot(self, latency_points: int = 0) -> ServerSnapshot:
        """The server's facts, one read-only copy (drive_server.snapshot): /status, the run logs'
        metadata and the dashboard all read this; latency_points: how many recent latencies."""
        return ServerSnapshot.build(
            model=self.model_facts, target_speed_mph=self.target_speed_mph,
            listening=f"{self.bound_host}:{self.bound_port}", log_dir=str(self.log_dir),
            connections=list(self.connections.values()), connections_total=self.connections_total,
            totals=self.totals.snapshot(),
            recent_latencies_ms=self.totals.recent_latencies_ms(latency_points) if latency_points else (),
            log_faults_total=self.log_faults_total, last_log_fault=self.last_log_fault)

    def status_snapshot(self) -> dict:
        """What the status page shows: the server's totals, its connections, the static facts."""
        return self.snapshot().status()

    def _log_fault(self, message: str) -> None:
        self.log_faults_total += 1
        self.last_log_fault = message

    # ------------------------------------------------------------------ Socket.IO side
    def on_connect(self, sid, environ):
        """Socket.IO's connect: at the engine handshake, before any WebSocket is up (a run log
        then waits for on_websocket_open), or a client joining '/' again on its open WebSocket."""
        if sid not in self.connections and self.sio.websocket_is_open(sid):
            self._open_connection(sid, environ)
        return True

    def on_websocket_open(self, sid, environ):
        """The WebSocket of sid is up: its connection and run log begin."""
        self._open_connection(sid, environ)

    def _open_connection(self, sid, environ) -> "Connection | None":
        if sid in self.connections:     # a client that does send CONNECT gets here twice
            return self.connections[sid]
        if self.closing:
            return None
        remote = f"{environ.get('REMOTE_ADDR', '?')}:{environ.get('REMOTE_PORT', '?')}"
        state = self.frame_handler.new_connection(time.perf_counter(), name=sid)
        self.connections[sid] = Connection(sid=sid, state=state, runlog=None, remote_addr=remote,
                                           log_pending=self.write_logs)
        self.connections_total += 1
        log.info("simulator connected: %s (sid %s)", remote, sid)
        return self.connections[sid]

    def _start_log(self, conn: Connection) -> None:
        """The run log of conn, at its first telemetry; when the disk refuses it, tried again
        LOG_RETRY_S later (the frames meanwhile are counted in conn.stats, hence in its summary)."""
        try:
            conn.runlog = RunLog(self.log_dir, conn.stats, record_frames=self.record_frames,
                                 on_fault=self._log_fault, meta=self.snapshot().run_meta(conn.remote_addr))
        except OSError as exc:
            if conn.log_retry_s == 0.0:
                log.error("cannot create a run log under %s: %s (frames are counted; retried every %g s)",
                          self.log_dir, exc.strerror or exc, LOG_RETRY_S)
            self._log_fault(f"run log not created: {exc.strerror or exc}")
            conn.log_retry_s = time.monotonic() + LOG_RETRY_S
            return
        conn.log_pending = False
        log.info("%s: run log %s", conn.sid, conn.runlog.dir)

    def on_disconnect(self, sid):
        conn = self.connections.pop(sid, None)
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

    def close_all(self, end_reason: str, drain_s: float = 2.0) -> None:
        """Stop taking frames, let the ones being answered finish (each lands in its run log),
        then close every run log."""
        self.closing = True
        deadline = time.monotonic() + drain_s
        while self._in_flight and time.monotonic() < deadline:
            eventlet.sleep(0.001)
        for sid in list(self.connections):
            self._close_connection(self.connections.pop(sid), end_reason)

    def on_telemetry(self, sid, *args):
        """Answer one telemetry. Never raises: every telemetry gets exactly one reply."""
        t0 = time.perf_counter()
        conn = self._connection(sid)
        if conn is None:
            return
        cpu0 = time.thread_time()
        reply = self.frame_handler.handle(conn.state, args, t0)
        cost_ms = (time.thread_time() - cpu0) * 1e3     # CPU time: a busy machine's preemption is not the frame's
        fault = reply.record.fault          # the frame's own fault (a failed send may take its place)
        self._send(conn, reply, t0)
        self.dashboard.observe(sid, args, reply.record, self.totals.frames)   # after the reply: references only
        rec = reply.record          # the input's own cost: the model's inference is not the client's doing
        if (fault is not None and fault.paces) or cost_ms - (rec.inference_ms or 0.0) > SLOW_FRAME_MS:
            self.sio.pace_bad_packet(sid)       # after the reply: a flood of bad or slow frames is slowed down

    def answer_broken_packet(self, sid: str, why: str) -> None:
        """A telemetry packet Socket.IO could not parse (why: its reason): a faults.BAD_PACKET."""
        t0 = time.perf_counter()
        conn = self._connection(sid)
        if conn is None:
            if BAD_PACKET.paces:        # not answered while stopping, still paced
                self.sio.pace_bad_packet(sid)
            return
        reply = self.frame_handler.handle_unparseable(conn.state, why, t0)
        fault = reply.record.fault
        self._send(conn, reply, t0)
        self.dashboard.observe(sid, None, reply.record, self.totals.frames)
        if fault is not None and fault.paces:
            self.sio.pace_bad_packet(sid)

    def _connection(self, sid: str) -> "Connection | None":
        """The connection of sid; None when stopping (the run logs are closing: a frame now
        would be answered but logged nowhere, so it gets no reply)."""
        if self.closing:
            return None
        conn = self.connections.get(sid)
        if conn is None:      # an event before connect (e.g. after a '41' left the namespace)
            conn = self._open_connection(sid, self.sio.environ.get(sid, {}))
        if conn is not None and conn.log_pending and time.monotonic() >= conn.log_retry_s:
            self._start_log(conn)
        return conn

    def _send(self, conn: "Connection", reply: Reply, t0: float) -> None:
        self._in_flight += 1       # close_all waits for it: an answered frame is always logged
        try:
            failed = self._reply(conn.sid, reply.event, reply.payload)
            if failed:        # the row says the reply did not reach the client whole
                rec = reply.record
                rec.error = SEND.message(failed) + (f"; {rec.error}" if rec.error else "")
                rec.fault = SEND
            reply.record.latency_ms = (time.perf_counter() - t0) * 1e3
            self._account(conn, reply.record)
        finally:
            self._in_flight -= 1

    def _reply(self, sid: str, event: str, payload: dict) -> str:
        """Send the reply; '' when it went out, else why not (a WebSocket that failed a send
        has been closed: transport.SendError)."""
        try:
            if self.sio.send_event_now(sid, event, payload):
                return ""             # on the wire already, before any other connection's work
            self.sio.emit(event, payload, room=sid)
        except OSError as exc:      # the client left meanwhile (reset, broken pipe), or does not read
            log.warning("%s: could not send %s: %s", sid, event, exc)
            return str(exc)
        except Exception as exc:  # noqa: BLE001 - e.g. the client left meanwhile; nothing to answer
            log.warning("%s: could not send %s", sid, event, exc_info=True)
            return f"{type(exc).__name__}: {exc}"
        # emit() only queues the packet for engineio's writer greenlet. Yield once so it goes
        # out now: otherwise, with the simulator's second request already buffered, this
        # greenlet would read and process that one first and the reply would wait for it.
        eventlet.sleep(0)
        return ""

    def _account(self, conn: Connection, rec: FrameRecord) -> None:
        """The one place an answered frame is counted: in its run's RunStats and the server's
        totals; then its row is written (the run log only writes; disk faults: counted, retried)."""
        conn.stats.add(rec)
        self.totals.add(rec)
        if conn.runlog is not None:
            conn.runlog.write(rec)

    # ------------------------------------------------------------------ running
    def listen(self, host: str = "127.0.0.1", port: int = 4567):
        """Bind the listening socket (raises OSError, e.g. port in use).

        Without SO_REUSEPORT: eventlet.listen turns it on by default for a fixed port, and then a
        second drive server on the same port starts too and the kernel splits the simulator's
        connections between the two. SO_REUSEADDR stays on (a restart right after a stop binds
        at once); on Linux it never lets two sockets listen on one port."""
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = eventlet.listen((host, port), family=family, reuse_port=False)
        self.bound_host, self.bound_port = sock.getsockname()[:2]
        self.http_guard.bound_host = self.bound_host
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
        # Sized on purpose (TransportSettings): max_connections served, the rest refused with 503;
        # the HTTP phase has timeouts, a WebSocket engineio's ping timeout (docs/server.md, Limits).
        settings = self.transport
        pool = eventlet.GreenPool(settings.pool_size)
        server_gt = eventlet.spawn(eventlet.wsgi.server, sock, self.wsgi_app, log=wsgi_log,
                                   log_output=False, custom_pool=pool, socket_timeout=settings.socket_timeout_s,
                                   protocol=http_protocol_class(settings), debug=False)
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
            self.closing = True
            try:                   # no new connection from here on
                sock.close()
            except OSError:
                pass
            self.close_all(end_reason=f"server stopped ({self.stop_reason or 'exception'})")
        # eventlet.wsgi.server waits for open connections when it exits: end them first.
        with eventlet.Timeout(2.0, False):
            for gt in list(pool.coroutines_running):
                gt.kill()
            server_gt.kill()
        return self.stop_reason
