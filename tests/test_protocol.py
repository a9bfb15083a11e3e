"""Wire-format parsing and formatting (pure functions)."""
import base64
import json
import math

import pytest

from drive_server import protocol
from drive_server.protocol import ProtocolError


@pytest.mark.parametrize("text, value, comma", [
    ("12.3456", 12.3456, False),
    ("12,3456", 12.3456, True),         # de-DE, fr-FR ...
    ("-0,5000", -0.5, True),
    ("\u22121,2500", -1.25, True),       # Unicode minus sign (some cultures)
    ("1,234.5678", 1234.5678, False),    # en-US group separator
    ("1.234,5678", 1234.5678, True),     # de-DE group separator
    ("1 234,5678", 1234.5678, True),     # fr-FR (narrow no-break space)
    ("7.843922E-05", 7.843922e-05, False),
    (" 0.0000 ", 0.0, False),
    (3, 3.0, False),
])
def test_parse_number_cultures(text, value, comma):
    got, got_comma = protocol.parse_number(text)
    assert got == pytest.approx(value)
    assert got_comma == comma


@pytest.mark.parametrize("bad", ["NaN", "nan", "Infinity", "-inf", "abc", "", "1,2,3.4.5", None, True, [1], {}])
def test_parse_number_rejects(bad):
    with pytest.raises(ProtocolError):
        protocol.parse_number(bad)


def test_telemetry_roundtrip_with_n4_strings(fixture_frames):
    jpeg = fixture_frames[0]
    fields = protocol.format_telemetry(-12.5, 0.25, 9.87654, jpeg)
    assert fields["steering_angle"] == "-12.5000" and fields["speed"] == "9.8765"
    assert all(isinstance(v, str) for v in fields.values())
    tel = protocol.parse_telemetry(fields)
    assert tel.jpeg == jpeg
    assert tel.steering_deg == -12.5 and tel.steering_norm == pytest.approx(-0.5)
    assert tel.speed_mph == pytest.approx(9.8765) and not tel.decimal_comma


def test_decimal_comma_telemetry(fixture_frames):
    fields = protocol.format_telemetry(3.25, 0.5, 12.3456, fixture_frames[0], decimal_comma=True)
    assert fields["speed"] == "12,3456" and fields["steering_angle"] == "3,2500"
    tel = protocol.parse_telemetry(fields)
    assert tel.speed_mph == pytest.approx(12.3456) and tel.steering_deg == pytest.approx(3.25)
    assert tel.decimal_comma
    assert protocol.format_n4(1234.5, decimal_comma=True) == "1.234,5000"
    assert protocol.format_n4(1234.5) == "1,234.5000"


@pytest.mark.parametrize("payload, reason", [
    ("not an object", "expected an object"),
    ([1, 2], "expected an object"),
    ({"steering_angle": "0", "throttle": "0", "speed": "0"}, r"lacks field\(s\) image"),
    ({"steering_angle": "0", "throttle": "0", "speed": "NaN", "image": "AAAA"}, "speed"),
    ({"steering_angle": "x", "throttle": "0", "speed": "1", "image": "AAAA"}, "steering_angle"),
    ({"steering_angle": "0", "throttle": "0", "speed": "1", "image": "***"}, "base64"),
    ({"steering_angle": "0", "throttle": "0", "speed": "1", "image": 5}, "image"),
])
def test_parse_telemetry_errors_are_clear(payload, reason):
    with pytest.raises(ProtocolError, match=reason):
        protocol.parse_telemetry(payload)


def test_empty_telemetry_is_a_manual_request():
    assert protocol.is_empty_telemetry({})
    assert not protocol.is_empty_telemetry({"speed": "1"})
    assert protocol.format_manual() == {}


def test_steer_values_are_json_strings_and_clamped():
    data = protocol.format_steer(1.7, -3.0)
    assert data == {"steering_angle": "1.000000", "throttle": "-1.000000"}
    wire = json.dumps(["steer", protocol.format_steer(0.123456789, 0.5)])
    assert '"steering_angle": "0.123457"' in wire            # a string, not a JSON number
    assert protocol.parse_steer(protocol.format_steer(-0.25, 0.3)) == (-0.25, 0.3)
    assert protocol.format_steer(-1e-9, 0.0)["steering_angle"] == "0.000000"   # no "-0.000000"
    assert protocol.format_steer(0.5, 0.25, decimal_comma=True) == {"steering_angle": "0,500000",
                                                                    "throttle": "0,250000"}
    with pytest.raises(ValueError):
        protocol.format_steer(math.nan, 0.0)


def test_parse_steer_refuses_numbers_like_the_simulator():
    with pytest.raises(ProtocolError, match="JSON string"):
        protocol.parse_steer({"steering_angle": 0.1, "throttle": "0.2"})
    with pytest.raises(ProtocolError):
        protocol.parse_steer({"throttle": "0.2"})


def test_event_packets():
    text = protocol.encode_event("telemetry", {"speed": "1.0000"})
    assert text == '42["telemetry",{"speed":"1.0000"}]'
    assert protocol.decode_event(text) == ("telemetry", {"speed": "1.0000"})
    assert protocol.decode_event('42["manual"]') == ("manual", {})
    assert protocol.decode_event('42/ns,["steer",{}]') == ("steer", {})
    assert protocol.decode_event("3") is None and protocol.decode_event("40") is None
    with pytest.raises(ProtocolError):
        protocol.decode_event('42[1,2,3]')
    with pytest.raises(ProtocolError):
        protocol.decode_event('42["x",{')


def test_base64_is_strict(fixture_frames):
    fields = protocol.format_telemetry(0, 0, 0, fixture_frames[0])
    fields["image"] = fields["image"][:-3] + "!!="
    with pytest.raises(ProtocolError, match="base64"):
        protocol.parse_telemetry(fields)
    assert base64.b64decode(protocol.format_telemetry(0, 0, 0, b"\x00\x01")["image"]) == b"\x00\x01"
