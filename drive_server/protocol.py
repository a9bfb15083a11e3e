"""The Udacity simulator's wire format: pure parsing and formatting, no I/O.

See docs/simulator-protocol.md. The simulator sends `telemetry` with string values
formatted by C# ``ToString("N4")`` in the machine's culture (``"12.3456"`` or ``"12,3456"``),
the wheel angle in degrees, speed in mph and a base64 320x160 JPEG. It expects ``steer`` with
``steering_angle`` and ``throttle`` as JSON *strings* (a JSON number makes its handler throw
and stalls that request chain), or ``manual`` with ``{}``.
"""
from __future__ import annotations

import base64
import binascii
import json
import math
import re
from dataclasses import dataclass

# -1..1 steering maps to -25..25 degrees of wheel angle in the simulator (m_MaximumSteerAngle);
# the car's facts have their one home in models.core.vehicle (re-exported here).
from models.core.vehicle import MAX_SPEED_MPH, MAX_STEER_ANGLE_DEG, clamp_steering  # noqa: F401

TELEMETRY_FIELDS = ("steering_angle", "throttle", "speed", "image")

#: Physical ranges of the telemetry numbers; a value outside is refused (a safe reply), never
#: used: the car's top speed is 30 mph, its wheel turns 25 degrees, its throttle input is -1..1.
#: The bounds are generous (a modified simulator may go faster), and keep every number the run
#: log integrates or summarizes finite (1.7e308 mph would make summary.json hold Infinity).
TELEMETRY_RANGES = {"speed": (-200.0, 200.0), "steering_angle": (-90.0, 90.0), "throttle": (-2.0, 2.0)}

# Engine.IO / Socket.IO packet prefixes used on this wire (EIO 3 framing, Socket.IO 2 packets).
EIO_OPEN = "0"
EIO_CLOSE = "1"
EIO_PING = "2"
EIO_PONG = "3"
EIO_MESSAGE = "4"
SIO_EVENT = "2"
EVENT_PREFIX = EIO_MESSAGE + SIO_EVENT  # "42"


class ProtocolError(ValueError):
    """A message that does not follow the simulator's wire format (the text says what is wrong)."""


_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\\]")


def printable(text: object, limit: int = 200) -> str:
    """Client text made safe for one log line or CSV cell: control characters (newlines
    included), backslashes and Unicode line separators escaped as \\xNN / \\uNNNN, cut to
    `limit` characters (marked with ...). The one helper for text a client chose."""
    text = text if isinstance(text, str) else repr(text)
    cut = len(text) > limit
    text = _UNPRINTABLE.sub(_escape_char, text[:limit])
    return text + "..." if cut else text


def _escape_char(m: "re.Match[str]") -> str:
    c = m.group(0)
    if c == "\\":
        return "\\\\"
    return f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}"


@dataclass(frozen=True)
class Telemetry:
    """One parsed camera frame from the simulator."""

    steering_deg: float      # current wheel angle in degrees (what the simulator reports)
    throttle: float          # current acceleration input, 0..1 (negative: braking)
    speed_mph: float
    jpeg: bytes              # the center camera frame, still JPEG-encoded
    decimal_comma: bool      # the sender's culture writes "12,3456"

    @property
    def steering_norm(self) -> float:
        """Wheel angle mapped to the -1..1 command scale."""
        return self.steering_deg / MAX_STEER_ANGLE_DEG


_GROUPED_DOT = re.compile(r"^[+-]?\d{1,3}(\.\d{3})+(,\d*)?$")     # 1.234,5678 (de-DE)
_GROUPED_COMMA = re.compile(r"^[+-]?\d{1,3}(,\d{3})+(\.\d*)?$")   # 1,234.5678 (en-US)
_SPACE_CHARS = dict.fromkeys(map(ord, " \u00a0\u202f\u2009'"), None)  # fr-FR, de-CH group separators


def parse_number(value: object) -> tuple[float, bool]:
    """Parse one telemetry number as C# formats it; returns (value, used_decimal_comma).

    Accepts "12.3456", "12,3456", "1,234.5678", "1.234,5678", "7.843922E-05", a Unicode minus
    sign, and JSON numbers. Raises ProtocolError for anything else, NaN and infinities.
    """
    if isinstance(value, bool):
        raise ProtocolError(f"expected a number, got {value!r}")
    if isinstance(value, (int, float)):
        number, comma = float(value), False
    elif isinstance(value, str):
        text = value.strip().translate(_SPACE_CHARS).replace("\u2212", "-")
        comma = False
        if "," in text:
            if _GROUPED_COMMA.match(text) and "." in text:
                text = text.replace(",", "")
            elif _GROUPED_DOT.match(text) or text.count(",") == 1:
                text = text.replace(".", "").replace(",", ".")
                comma = True
            elif _GROUPED_COMMA.match(text):
                text = text.replace(",", "")
            else:
                raise ProtocolError(f"not a number: {value[:40]!r}")
        if not text or text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
            raise ProtocolError(f"not a finite number: {value[:40]!r}")
        try:
            number = float(text)
        except ValueError:
            raise ProtocolError(f"not a number: {value[:40]!r}") from None
    else:
        raise ProtocolError(f"expected a number string, got {type(value).__name__}")
    if not math.isfinite(number):
        raise ProtocolError(f"not a finite number: {value!r}")
    return number, comma


def parse_field(key: str, value: object) -> tuple[float, bool]:
    """parse_number for the telemetry field `key`, refusing values outside TELEMETRY_RANGES;
    the ProtocolError names the field."""
    try:
        number, comma = parse_number(value)
    except ProtocolError as exc:
        raise ProtocolError(f"field {key!r}: {exc}") from None
    low, high = TELEMETRY_RANGES[key]
    if not low <= number <= high:
        raise ProtocolError(f"field {key!r}: {number:.6g} is outside the physical range [{low:g}, {high:g}]")
    return number, comma


def is_empty_telemetry(data: object) -> bool:
    """The simulator sends {} while the user drives with the keyboard: answer `manual`."""
    return isinstance(data, dict) and not data


def parse_telemetry(data: object) -> Telemetry:
    """Validate and convert one telemetry payload. Raises ProtocolError with a clear reason.

    The image is base64-decoded here (strictly); decoding the JPEG is the pilot's job.
    Call is_empty_telemetry() first: an empty object is a valid request for `manual`.
    """
    if not isinstance(data, dict):
        raise ProtocolError(f"telemetry payload is {type(data).__name__}, expected an object")
    missing = [k for k in TELEMETRY_FIELDS if k not in data]
    if missing:
        raise ProtocolError(f"telemetry lacks field(s) {', '.join(missing)}")
    values = {}
    comma = False
    for key in ("steering_angle", "throttle", "speed"):
        values[key], c = parse_field(key, data[key])
        comma = comma or c
    image = data["image"]
    if not isinstance(image, str) or not image:
        raise ProtocolError("field 'image' is not a non-empty base64 string")
    try:
        jpeg = base64.b64decode(image, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ProtocolError(f"field 'image' is not valid base64: {exc}") from None
    if not jpeg:
        raise ProtocolError("field 'image' is empty")
    return Telemetry(steering_deg=values["steering_angle"], throttle=values["throttle"],
                     speed_mph=values["speed"], jpeg=jpeg, decimal_comma=comma)


def format_float(value: float, decimal_comma: bool = False, digits: int = 6) -> str:
    """Fixed-point text the simulator's float.Parse reads in its culture (never exponents)."""
    if not math.isfinite(value):
        raise ValueError(f"refusing to send a non-finite number: {value!r}")
    text = f"{value:.{digits}f}"
    if text.startswith("-") and float(text) == 0.0:
        text = text[1:]
    return text.replace(".", ",") if decimal_comma else text


def format_steer(steering: float, throttle: float, decimal_comma: bool = False) -> dict[str, str]:
    """Payload of the `steer` event: both values as JSON strings.

    steering is clamped to [-1, 1] (the simulator clamps too) and throttle to [-1, 1]
    (negative = foot brake). Use decimal_comma=True for a simulator in a comma-decimal culture.
    """
    steering, throttle = float(steering), float(throttle)
    if not (math.isfinite(steering) and math.isfinite(throttle)):
        raise ValueError(f"refusing to send a non-finite command: {steering!r}, {throttle!r}")
    steering = clamp_steering(steering)
    throttle = min(1.0, max(-1.0, throttle))
    return {"steering_angle": format_float(steering, decimal_comma),
            "throttle": format_float(throttle, decimal_comma)}


def format_manual() -> dict:
    """Payload of the `manual` event."""
    return {}


def parse_steer(data: object) -> tuple[float, float]:
    """Read a `steer` payload as the simulator does: (steering, throttle) floats.

    Like the Unity client, refuses values that are not strings (a JSON number has no .str).
    """
    if not isinstance(data, dict):
        raise ProtocolError(f"steer payload is {type(data).__name__}, expected an object")
    out = []
    for key in ("steering_angle", "throttle"):
        if key not in data:
            raise ProtocolError(f"steer lacks field {key!r}")
        if not isinstance(data[key], str):
            raise ProtocolError(f"steer field {key!r} is {type(data[key]).__name__}, "
                                "the simulator needs a JSON string")
        out.append(parse_number(data[key])[0])
    return out[0], out[1]


def format_n4(value: float, decimal_comma: bool = False) -> str:
    """C# ToString("N4"): 4 decimals with group separators, in en-US or a comma-decimal culture."""
    text = f"{float(value):,.4f}"
    if decimal_comma:
        text = text.replace(",", "\0").replace(".", ",").replace("\0", ".")
    return text


def format_telemetry(steering_deg: float, throttle: float, speed_mph: float, jpeg: bytes,
                     decimal_comma: bool = False) -> dict[str, str]:
    """A telemetry payload exactly as the Unity simulator writes it (for simulator-side clients)."""
    return {"steering_angle": format_n4(steering_deg, decimal_comma),
            "throttle": format_n4(throttle, decimal_comma),
            "speed": format_n4(speed_mph, decimal_comma),
            "image": base64.b64encode(jpeg).decode("ascii")}


def encode_event(event: str, data: object | None = None) -> str:
    """Engine.IO message + Socket.IO event text: 42["event",{...}] (for raw-WebSocket clients)."""
    items = [event] if data is None else [event, data]
    return EVENT_PREFIX + json.dumps(items, separators=(",", ":"))


def decode_event(text: str) -> tuple[str, object] | None:
    """Parse an Engine.IO text frame; returns (event, payload) for a Socket.IO event, else None.

    Accepts arrays of one or two items with a string first, like the Unity client
    (payload {} when there is no second item). Raises ProtocolError on a broken event.
    """
    if not text.startswith(EVENT_PREFIX):
        return None
    body = text[len(EVENT_PREFIX):]
    if body.startswith("/"):                      # namespaced: 42/ns,[...]
        comma = body.find(",")
        body = body[comma + 1:] if comma >= 0 else ""
    i = 0
    while i < len(body) and body[i].isdigit():    # ack id
        i += 1
    try:
        items = json.loads(body[i:])
    except ValueError as exc:
        raise ProtocolError(f"event is not JSON: {exc}") from None
    if not isinstance(items, list) or not 1 <= len(items) <= 2 or not isinstance(items[0], str):
        raise ProtocolError(f"event is not [name, object]: {body[:60]!r}")
    payload = items[1] if len(items) == 2 else {}
    return items[0], payload
