"""One telemetry in, one reply out: the drive server's work on a frame, without sockets.

    handler = FrameHandler(pilot, target_speed_mph=10.0)
    conn = handler.new_connection(now_s=time.perf_counter())
    reply = handler.handle(conn, args, now_s=time.perf_counter())   # args: the event's arguments
    reply.event, reply.payload, reply.record      # 'steer' | 'manual', the dict to send, the run-log row
    conn.stats.add(reply.record)                  # the caller counts each answered frame (the server does)

FrameHandler does everything between the Socket.IO event and the reply: it reads the payload
(drive_server.protocol), asks the pilot for a steering angle, steps the speed controller **once**
and keeps each connection's clock (run-log time and the controller's dt; the lockstep clock reads
the frames answered so far from the connection's RunStats). It never raises: every
telemetry gets exactly one reply, a safe one (straight wheel, coast, or brake when far too fast)
for anything that cannot be used: a check that fails raises a drive_server.faults.FrameFault,
handle() answers it by its kind's safe action, with the kind in FrameRecord.fault and the
message in FrameRecord.error. It knows nothing of
sockets, eventlet or the run log; the server sends the reply, then fills FrameRecord.latency_ms,
counts the record in the connection's RunStats and hands it to the run log. See docs/server.md ("A frame's
journey").
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Protocol

from drive_server import protocol
from drive_server.controller import SpeedController
from drive_server.faults import BAD_PACKET, IMAGE, INTERNAL, MODEL, PROTOCOL, FrameFault, SafeAction
from drive_server.runlog import FrameRecord
from drive_server.stats import RunStats
from models.core.preprocess import ImageDecodeError

log = logging.getLogger("drive_server")


class SteeringSource(Protocol):
    """What the handler needs of a pilot (models.core.pilot.Pilot; tests use a stand-in)."""

    def predict_jpeg(self, jpeg: bytes):  # -> models.core.pilot.Prediction
        ...


@dataclass(frozen=True)
class Reply:
    """What to send for one telemetry, and the run-log row that describes it."""
    event: str                 # 'steer' or 'manual'
    payload: dict
    record: FrameRecord


@dataclass
class ConnectionState:
    """The per-connection state of the frame path: the controller, the connection's clock and its
    run statistics (the one count of its answered frames, drive_server.stats)."""
    name: str                              # for log lines (the Socket.IO sid)
    controller: SpeedController
    started_s: float                       # when the connection began (the server's clock)
    stats: RunStats                        # counted by the caller, once per answered frame
    decimal_comma: bool = False            # the client's culture writes "12,3456": answer in kind
    last_frame_s: float | None = None      # arrival of the previous telemetry

    def advance_clock(self, now_s: float, fixed_dt_s: float | None) -> tuple[float, float]:
        """A telemetry arrives at now_s: return (run-log time_s, controller dt_s).

        With a fixed step (a lockstep simulator) both are simulated time: the frame answered
        after k others (stats.frames == k: the caller counts each reply before the next frame of
        the connection is handled) is at k * fixed_dt_s, and every step is fixed_dt_s. Otherwise
        time_s is wall time since the connection and dt_s the time since the previous telemetry
        (0 for the first one).
        """
        previous, self.last_frame_s = self.last_frame_s, now_s
        if fixed_dt_s is not None:
            return self.stats.frames * fixed_dt_s, fixed_dt_s
        return now_s - self.started_s, 0.0 if previous is None else now_s - previous


class FrameHandler:
    """The frame path of one drive server: one pilot, one controller per connection."""

    def __init__(self, pilot: SteeringSource, *, target_speed_mph: float = 10.0,
                 fixed_dt_s: float | None = None, record_frames: bool = False,
                 make_controller: Callable[[], SpeedController] | None = None):
        self.pilot = pilot
        self.target_speed_mph = float(target_speed_mph)
        self.fixed_dt_s = fixed_dt_s
        self.record_frames = record_frames
        self._make_controller = make_controller or (lambda: SpeedController(target_speed_mph=self.target_speed_mph))

    def new_connection(self, now_s: float, name: str = "") -> ConnectionState:
        controller = self._make_controller()
        controller.reset()
        return ConnectionState(name=name, controller=controller, started_s=now_s, stats=RunStats(name))

    # ------------------------------------------------------------------ entry points
    def handle(self, conn: ConnectionState, args: tuple, now_s: float) -> Reply:
        """Answer one `telemetry` event whose arguments (after the event name) are args."""
        time_s, dt_s = conn.advance_clock(now_s, self.fixed_dt_s)
        try:
            return self._handle(conn, args, time_s, dt_s)
        except FrameFault as fault:
            return self._safe(conn, time_s, fault, dt_s=dt_s)
        except Exception as exc:  # noqa: BLE001 - the simulator's chain must not stall
            log.exception("%s: unexpected error on a frame; sending a safe command", conn.name)
            return self._safe(conn, time_s, FrameFault(INTERNAL, f"{type(exc).__name__}: {exc}"), quiet=True)

    def handle_unparseable(self, conn: ConnectionState, why: str, now_s: float) -> Reply:
        """Answer a telemetry packet that Socket.IO itself could not parse (why: its reason)."""
        time_s, _ = conn.advance_clock(now_s, self.fixed_dt_s)
        return self._safe(conn, time_s, FrameFault(BAD_PACKET, why))

    # ------------------------------------------------------------------ the branches
    def _handle(self, conn: ConnectionState, args: tuple, time_s: float, dt_s: float) -> Reply:
        if len(args) != 1:
            raise FrameFault(PROTOCOL, f"telemetry with {len(args)} payloads, expected 1")
        data = args[0]
        if protocol.is_empty_telemetry(data):
            return Reply("manual", protocol.format_manual(), FrameRecord(time_s=time_s, event="manual"))
        try:
            tel = protocol.parse_telemetry(data)
        except protocol.ProtocolError as exc:
            raise FrameFault(PROTOCOL, str(exc), speed_mph=_readable_speed(data)) from None
        conn.decimal_comma = tel.decimal_comma
        try:
            pred = self.pilot.predict_jpeg(tel.jpeg)
        except ImageDecodeError as exc:
            raise FrameFault(IMAGE, str(exc), speed_mph=tel.speed_mph, tel=tel) from None
        except FloatingPointError as exc:
            raise FrameFault(MODEL, str(exc), speed_mph=tel.speed_mph, tel=tel) from None
        controller = conn.controller
        throttle = controller.update(tel.speed_mph, dt_s)
        payload = protocol.format_steer(pred.steering, throttle, tel.decimal_comma)
        rec = FrameRecord(time_s=time_s, event="steer", speed_mph=tel.speed_mph,
                          telemetry_steering_deg=tel.steering_deg, telemetry_throttle=tel.throttle,
                          predicted_steering=pred.steering, sent_steering=pred.steering,
                          sent_throttle=throttle, p_term=controller.p_term, i_term=controller.i_term,
                          decode_ms=pred.decode_ms, preprocess_ms=pred.preprocess_ms,
                          inference_ms=pred.inference_ms, jpeg=tel.jpeg if self.record_frames else None)
        return Reply("steer", payload, rec)

    def _safe(self, conn: ConnectionState, time_s: float, fault: FrameFault, dt_s: float = 0.0,
              quiet: bool = False) -> Reply:
        """The fault's safe action (SafeAction.STRAIGHT_COAST): straight wheel; coast, or brake
        when far above the target speed.

        When the speed is known the controller takes this frame's one step with its integrator
        frozen (a frame we could not steer on must not wind it up), and only a braking output is
        sent: the car never accelerates blind.
        """
        if fault.kind.action is not SafeAction.STRAIGHT_COAST:     # a kind the frame path never raises
            log.error("%s: a %r fault raised on the frame path; answered with the safe reply",
                      conn.name, fault.kind.name)
        error = protocol.printable(fault.message, 300)     # client text: one line in the log and the CSV
        speed_mph, tel = fault.speed_mph, fault.tel
        if not quiet:
            log.warning("%s: unusable frame, safe command sent: %s", conn.name, error)
        throttle = 0.0
        if speed_mph is not None and math.isfinite(speed_mph):
            throttle = min(0.0, conn.controller.update(speed_mph, dt_s, freeze_integrator=True))
        rec = FrameRecord(time_s=time_s, event="steer", speed_mph=speed_mph,
                          telemetry_steering_deg=tel.steering_deg if tel else None,
                          telemetry_throttle=tel.throttle if tel else None,
                          sent_steering=0.0, sent_throttle=throttle, error=error, fault=fault.kind)
        return Reply("steer", protocol.format_steer(0.0, throttle, conn.decimal_comma), rec)


def _readable_speed(data: object) -> float | None:
    """The speed of a telemetry that is otherwise unusable, when it can still be read."""
    if isinstance(data, dict) and "speed" in data:
        try:
            return protocol.parse_field("speed", data["speed"])[0]
        except protocol.ProtocolError:
            return None
    return None
