"""The frame path in-process (drive_server.pipeline): every branch, exact reply strings.

No sockets and no model: a stand-in pilot returns a chosen steering (or raises what the real
one raises). tests/test_server.py drives the same paths over the real wire.
"""
from __future__ import annotations

import pytest

from drive_server import protocol
from drive_server.controller import SpeedController
from drive_server.pipeline import FrameHandler
from models.core.pilot import Prediction
from models.core.preprocess import ImageDecodeError

JPEG = b"\xff\xd8 not decoded by the stand-in pilot \xff\xd9"


class StandInPilot:
    def __init__(self, steering: float = 0.25, raises: Exception | None = None):
        self.steering = steering
        self.raises = raises
        self.calls: list[bytes] = []

    def predict_jpeg(self, jpeg: bytes) -> Prediction:
        self.calls.append(jpeg)
        if self.raises is not None:
            raise self.raises
        return Prediction(steering=self.steering, raw_steering=self.steering, decode_ms=0.1,
                          preprocess_ms=0.2, inference_ms=0.3)


class CountingController(SpeedController):
    steps = 0

    def update(self, speed_mph, dt_s, freeze_integrator=False):
        self.steps += 1
        return super().update(speed_mph, dt_s, freeze_integrator)


def telemetry(speed="5.0000", steering="-2.5000", throttle="0.2000", jpeg=JPEG, comma=False) -> dict:
    fields = protocol.format_telemetry(0.0, 0.0, 0.0, jpeg, decimal_comma=comma)
    fields.update(steering_angle=steering, throttle=throttle, speed=speed)
    return fields


def handler_for(pilot=None, **kwargs) -> tuple[FrameHandler, object]:
    h = FrameHandler(pilot or StandInPilot(), make_controller=CountingController, **kwargs)
    return h, h.new_connection(now_s=100.0, name="sid-1")


def answer(h, conn, args, now_s):
    """handle(), then the reply's record counted in the connection's RunStats, as the server does
    before it handles the connection's next frame (the lockstep clock reads that count)."""
    reply = h.handle(conn, args, now_s=now_s)
    conn.stats.add(reply.record)
    return reply


def test_good_frame_steers_with_the_pilot_and_the_controller():
    pilot = StandInPilot(steering=0.25)
    h, conn = handler_for(pilot)
    reply = h.handle(conn, (telemetry(speed="5.0000"),), now_s=100.0)
    # first frame: dt 0, throttle = kp * (10 - 5) = 0.5
    assert (reply.event, reply.payload) == ("steer", {"steering_angle": "0.250000", "throttle": "0.500000"})
    rec = reply.record
    assert (rec.time_s, rec.speed_mph, rec.telemetry_steering_deg, rec.telemetry_throttle) == (0.0, 5.0, -2.5, 0.2)
    assert (rec.predicted_steering, rec.sent_steering, rec.sent_throttle) == (0.25, 0.25, 0.5)
    assert (rec.p_term, rec.i_term, rec.error, rec.jpeg) == (0.5, 0.0, "", None)
    assert (rec.decode_ms, rec.preprocess_ms, rec.inference_ms) == (0.1, 0.2, 0.3)
    assert rec.latency_ms is None          # filled by the server once the reply is sent
    assert pilot.calls == [JPEG]
    # second frame 0.5 s later: the integrator adds ki * 5 mph * 0.5 s = 0.1
    reply = h.handle(conn, (telemetry(speed="5.0000"),), now_s=100.5)
    assert reply.payload == {"steering_angle": "0.250000", "throttle": "0.600000"}
    assert reply.record.time_s == 0.5 and reply.record.i_term == pytest.approx(0.1)


def test_fixed_step_gives_simulated_time_and_a_fixed_dt():
    h, conn = handler_for(fixed_dt_s=0.05)
    times = []
    for now in (100.0, 100.001, 107.0):      # wall time does not matter in lockstep
        reply = answer(h, conn, (telemetry(speed="10.0000"),), now)
        times.append(reply.record.time_s)
        assert reply.payload["throttle"] == "0.000000"
    assert times == [0.0, 0.05, 0.1] and conn.stats.frames == 3
    reply = h.handle(conn, (telemetry(speed="5.0000"),), now_s=100.0)
    assert reply.payload["throttle"] == "0.510000"          # 0.5 + 0.04 * 5 * 0.05


def test_empty_telemetry_gets_manual():
    h, conn = handler_for()
    reply = h.handle(conn, ({},), now_s=100.0)
    assert (reply.event, reply.payload) == ("manual", {})
    assert reply.record.event == "manual" and reply.record.error == "" and conn.controller.steps == 0


def test_decimal_comma_is_answered_in_kind_also_on_later_safe_replies():
    h, conn = handler_for(StandInPilot(steering=-0.125))
    reply = h.handle(conn, (telemetry(speed="5,0000", steering="0,0000", throttle="0,0000"),), now_s=100.0)
    assert reply.payload == {"steering_angle": "-0,125000", "throttle": "0,500000"}
    reply = h.handle(conn, ("not an object",), now_s=100.1)
    assert reply.payload == {"steering_angle": "0,000000", "throttle": "0,000000"}


def test_record_frames_keeps_the_jpeg_as_received():
    h, conn = handler_for(record_frames=True)
    assert h.handle(conn, (telemetry(),), now_s=100.0).record.jpeg == JPEG


@pytest.mark.parametrize("args, error", [
    (("hello",), "protocol: telemetry payload is str, expected an object"),
    (([1, 2],), "protocol: telemetry payload is list, expected an object"),
    ((), "protocol: telemetry with 0 payloads, expected 1"),
    (({}, {}), "protocol: telemetry with 2 payloads, expected 1"),
    (({"speed": "5.0"},), "protocol: telemetry lacks field(s) steering_angle, throttle, image"),
    (({**telemetry(), "image": "@@"},), "protocol: field 'image' is not valid base64"),
])
def test_unusable_payload_gets_a_straight_wheel_and_coasts(args, error):
    h, conn = handler_for()
    reply = h.handle(conn, args, now_s=100.0)
    assert (reply.event, reply.payload) == ("steer", {"steering_angle": "0.000000", "throttle": "0.000000"})
    assert reply.record.error.startswith(error), reply.record.error
    assert reply.record.sent_steering == 0.0 and reply.record.sent_throttle == 0.0


def test_unusable_frame_far_above_target_brakes():
    h, conn = handler_for(StandInPilot(raises=ImageDecodeError("not a decodable image (9 bytes)")))
    reply = h.handle(conn, (telemetry(speed="20.0000"),), now_s=100.0)
    # 7 mph above target + margin: brake, limited to -1
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "-1.000000"}
    assert reply.record.error == "image: not a decodable image (9 bytes)"
    assert reply.record.speed_mph == 20.0 and reply.record.telemetry_steering_deg == -2.5
    # a bad field but a readable speed: brakes too; just above the margin the P term
    # (0.1 * -3.5) asks for more than the brake policy (0.2 * 0.5)
    reply = h.handle(conn, ({**telemetry(speed="13.5000"), "throttle": "fast"},), now_s=100.1)
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "-0.350000"}
    assert reply.record.error == "protocol: field 'throttle': not a number: 'fast'"


def test_unusable_frame_below_target_never_accelerates():
    h, conn = handler_for(StandInPilot(raises=ImageDecodeError("empty image")))
    reply = h.handle(conn, (telemetry(speed="2.0000"),), now_s=100.0)
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "0.000000"}


def test_non_finite_model_output_is_a_model_error():
    h, conn = handler_for(StandInPilot(raises=FloatingPointError("model output is not finite: nan")))
    reply = h.handle(conn, (telemetry(),), now_s=100.0)
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "0.000000"}
    assert reply.record.error == "model: model output is not finite: nan"


def test_unexpected_error_still_gets_one_safe_reply():
    h, conn = handler_for(StandInPilot(raises=RuntimeError("boom")))
    reply = h.handle(conn, (telemetry(),), now_s=100.0)
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "0.000000"}
    assert reply.record.error == "internal: RuntimeError: boom"


def test_unparseable_packet_gets_a_safe_reply_and_counts_as_a_frame():
    h, conn = handler_for(fixed_dt_s=0.05)
    answer(h, conn, (telemetry(),), 100.0)
    reply = h.handle_unparseable(conn, "ValueError: broken", now_s=100.01)
    assert reply.payload == {"steering_angle": "0.000000", "throttle": "0.000000"}
    assert reply.record.error == "bad packet: ValueError: broken" and reply.record.time_s == 0.05


@pytest.mark.parametrize("case", ["good", "bad image", "bad field", "model", "no speed", "manual"])
def test_the_controller_steps_at_most_once_per_frame(case):
    raises = {"bad image": ImageDecodeError("x"), "model": FloatingPointError("x")}.get(case)
    h, conn = handler_for(StandInPilot(raises=raises))
    data = {"good": telemetry(), "bad image": telemetry(), "model": telemetry(),
            "bad field": {**telemetry(), "steering_angle": "NaN"},
            "no speed": {**telemetry(), "speed": "?"}, "manual": {}}[case]
    h.handle(conn, (data,), now_s=100.0)
    assert conn.controller.steps == (0 if case in ("no speed", "manual") else 1)


def test_a_safe_frame_does_not_wind_the_integrator_up():
    h, conn = handler_for(StandInPilot(raises=ImageDecodeError("x")))
    for k in range(20):
        h.handle(conn, (telemetry(speed="0.0000"),), now_s=100.0 + 0.5 * k)
    assert conn.controller.i_term == 0.0


def test_each_connection_has_its_own_controller_and_clock():
    h = FrameHandler(StandInPilot())
    a, b = h.new_connection(100.0, "a"), h.new_connection(101.0, "b")
    h.handle(a, (telemetry(speed="0.0000"),), now_s=102.0)
    h.handle(a, (telemetry(speed="0.0000"),), now_s=102.5)
    reply = h.handle(b, (telemetry(speed="5.0000"),), now_s=102.5)
    assert a.controller is not b.controller and b.controller.i_term == 0.0
    assert reply.record.time_s == 1.5 and reply.payload["throttle"] == "0.500000"
