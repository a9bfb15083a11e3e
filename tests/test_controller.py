"""PI speed controller on a simple longitudinal car model."""
import math
import random

import pytest

from drive_server.controller import SpeedController

DT_S = 0.05


def car_step(speed_mph: float, throttle: float, dt_s: float = DT_S) -> float:
    """Throttle 1 accelerates at 6 mph/s, drag 0.2/s (top speed 30 mph), braking up to 15 mph/s."""
    accel = 6.0 * throttle if throttle >= 0 else 15.0 * throttle
    speed_mph += (accel - 0.2 * speed_mph) * dt_s
    return max(0.0, speed_mph)


def drive(ctrl: SpeedController, speed_mph: float, seconds: float, blocked: bool = False):
    trace = []
    for _ in range(int(seconds / DT_S)):
        throttle = ctrl.update(speed_mph, DT_S)
        if not blocked:
            speed_mph = car_step(speed_mph, throttle)
        trace.append((speed_mph, throttle))
    return speed_mph, trace


def test_step_response_settles_near_target():
    ctrl = SpeedController(target_speed_mph=10.0)
    speed, trace = drive(ctrl, 0.0, 30.0)
    speeds = [s for s, _ in trace]
    assert max(speeds) < 12.5, f"overshoot to {max(speeds):.2f} mph"
    late = speeds[int(20 / DT_S):]
    assert all(abs(s - 10.0) < 0.3 for s in late), f"not settled: {min(late):.2f}..{max(late):.2f}"
    # holds a steady throttle that balances the drag (0.2 * 10 / 6)
    assert trace[-1][1] == pytest.approx(1 / 3, abs=0.02)


def test_no_windup_after_long_saturation():
    fresh = SpeedController(target_speed_mph=10.0)
    _, fresh_trace = drive(fresh, 0.0, 20.0)
    ctrl = SpeedController(target_speed_mph=10.0)
    _, blocked_trace = drive(ctrl, 0.0, 60.0, blocked=True)   # wheels held: full throttle for a minute
    assert all(t == 1.0 for _, t in blocked_trace[5:])
    assert ctrl.i_term <= ctrl.throttle_max
    _, trace = drive(ctrl, 0.0, 20.0)
    peak = max(s for s, _ in trace)
    fresh_peak = max(s for s, _ in fresh_trace)
    assert peak < fresh_peak + 0.5, f"windup: peak {peak:.2f} vs {fresh_peak:.2f} mph without the stall"
    assert abs(trace[-1][0] - 10.0) < 0.5


def test_limits_hold_for_any_input():
    rng = random.Random(0)
    ctrl = SpeedController(target_speed_mph=10.0, throttle_min=-0.5, throttle_max=0.6)
    for _ in range(5000):
        out = ctrl.update(rng.uniform(0, 40), rng.choice([0.0, 0.01, 0.05, 1.0, 100.0]))
        assert -0.5 <= out <= 0.6
        assert math.isfinite(ctrl.p_term) and math.isfinite(ctrl.i_term)


def test_brakes_when_far_above_target_and_coasts_near_it():
    ctrl = SpeedController(target_speed_mph=10.0)
    assert ctrl.update(20.0, DT_S) < 0          # foot brake
    assert ctrl.braking
    ctrl.reset()
    assert 0 < ctrl.update(9.0, DT_S) <= 1.0    # below target: accelerate


def test_reset_clears_state_and_no_clock_inside():
    ctrl = SpeedController(target_speed_mph=10.0)
    drive(ctrl, 0.0, 5.0)
    assert ctrl.i_term != 0
    ctrl.reset()
    assert (ctrl.p_term, ctrl.i_term, ctrl.throttle) == (0.0, 0.0, 0.0)
    # Same inputs, same dt -> same output: the controller keeps no clock of its own.
    a, b = SpeedController(), SpeedController()
    assert a.update(3.0, 0.05) == b.update(3.0, 0.05)
    assert a.update(3.0, 0.0) == a.update(3.0, 0.0)


def test_p_and_i_terms_exposed():
    ctrl = SpeedController(target_speed_mph=10.0, kp=0.1, ki=0.04)
    out = ctrl.update(8.0, 0.5)
    assert ctrl.p_term == pytest.approx(0.2)
    assert ctrl.i_term == pytest.approx(0.04 * 2.0 * 0.5)
    assert out == pytest.approx(ctrl.p_term + ctrl.i_term)


def test_rejects_bad_configuration():
    with pytest.raises(ValueError):
        SpeedController(throttle_min=0.2)
    with pytest.raises(ValueError):
        SpeedController().update(float("nan"), 0.05)
