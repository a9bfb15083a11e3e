"""The frame faults: one typed table of what can be wrong with a telemetry, and what is done.

In the spirit of openpilot's events: each kind of fault has a name (telemetry.csv's `fault`
column, the `error_kinds` of summary.json and the report), a message template (the `error`
text users see, "image: cannot decode JPEG ..."), the safe action taken, and whether it counts
toward the connection's bad-frame rate limit (transport.BadPacketPacer).

    raise FrameFault(IMAGE, str(exc), speed_mph=tel.speed_mph, tel=tel)   # drive_server.pipeline
    rec.fault.name, rec.error                                           # 'image', 'image: ...'

drive_server.pipeline raises and answers them; the stats, the run log and the report read the
kind (FrameRecord.fault, the `fault` column) and never parse the message. Torch-free: the
wire path, the stats and the report import it. A new check: docs/server.md, "Where does a new X go".
"""
from __future__ import annotations

import enum
from dataclasses import dataclass


class SafeAction(enum.Enum):
    """What is sent for a frame that cannot be used."""
    #: straight wheel; coast, or brake when far above the target speed (the controller's one
    #: step with its integrator frozen): the car never accelerates blind
    STRAIGHT_COAST = "straight wheel, coast (brake when far too fast)"
    #: nothing more: the reply could not be delivered and the WebSocket is closed
    NONE = "nothing more (the WebSocket is closed)"


@dataclass(frozen=True)
class FaultKind:
    name: str                  # telemetry.csv `fault`, summary.json `error_kinds`
    template: str              # the `error` text, with {detail}
    action: SafeAction
    paces: bool                # counts toward the connection's bad-frame rate limit
    meaning: str               # one line for docs and the report

    def message(self, detail: str) -> str:
        return self.template.format(detail=detail)


PROTOCOL = FaultKind("protocol", "protocol: {detail}", SafeAction.STRAIGHT_COAST, True,
                     "the telemetry's payload is malformed (drive_server.protocol)")
BAD_PACKET = FaultKind("bad packet", "bad packet: {detail}", SafeAction.STRAIGHT_COAST, True,
                       "a Socket.IO packet naming telemetry that Socket.IO cannot parse (drive_server.transport)")
IMAGE = FaultKind("image", "image: {detail}", SafeAction.STRAIGHT_COAST, True,
                  "the JPEG cannot be decoded or has the wrong size (models.core.preprocess)")
MODEL = FaultKind("model", "model: {detail}", SafeAction.STRAIGHT_COAST, True,
                  "the model's output is not finite (models.core.pilot)")
INTERNAL = FaultKind("internal", "internal: {detail}", SafeAction.STRAIGHT_COAST, True,
                     "a bug in the server on this frame (logged with its traceback); a frame that "
                     "triggers one may be sent again, so it is paced too")
SEND = FaultKind("send", "send: {detail}", SafeAction.NONE, False,
                 "the reply could not be written whole to the client (drive_server.server)")

#: Every kind, by name.
KINDS: dict[str, FaultKind] = {k.name: k for k in (PROTOCOL, BAD_PACKET, IMAGE, MODEL, INTERNAL, SEND)}


class FrameFault(Exception):
    """A telemetry that cannot be steered on: its kind, the detail, and what could still be read
    (the speed lets the safe reply brake; tel the telemetry's own steering and throttle)."""

    def __init__(self, kind: FaultKind, detail: str, *, speed_mph: float | None = None, tel=None):
        super().__init__(kind.message(detail))
        self.kind = kind
        self.detail = detail
        self.speed_mph = speed_mph
        self.tel = tel

    @property
    def message(self) -> str:
        return str(self)


def kind_of_legacy_error(error: str) -> str:
    """The kind of an `error` text in a run folder written before telemetry.csv had a `fault`
    column (its prefix; 'error' when it has none). Only the report's reader of old folders uses it."""
    return error.split(":", 1)[0].strip() or "error"
