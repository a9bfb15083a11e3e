"""Built-in simulator: track geometry, off-track detection, the car model's limits."""
import math

import numpy as np
import pytest

from drive_server.sim import PHYSICS_DT_S
from drive_server.sim.car import MAX_SPEED_MPH, Car
from drive_server.sim.track import (HALF_WIDTH_M, HELDOUT_TRACKS, MIN_RADIUS_M, MIN_SEPARATION_M,
                                    NAMED_TRACKS, REAL_TRACKS, TRAIN_TRACKS, generate_track, get_track,
                                    min_separation_m)
from drive_server.sim.world import World


@pytest.fixture(scope="module")
def lake():
    return get_track("lake")


@pytest.mark.parametrize("offset_m", [-3.0, -1.0, 0.0, 0.5, 2.5])
def test_cte_sign_and_size(lake, offset_m):
    # a point offset_m to the right of the center line (negative: left) at several places
    for s in (0.0, 123.4, 400.0, 777.7):
        x, y, heading = lake.pose_at(s, offset_m)
        tp = lake.locate(x, y)
        assert tp.cte_m == pytest.approx(offset_m, abs=0.02)
        ds = (tp.s_m - s + lake.length_m / 2) % lake.length_m - lake.length_m / 2
        assert abs(ds) < 0.3


def test_right_means_right_of_driving_direction(lake):
    # facing along the road, a point 2 m to the car's right (clockwise of the heading) has cte +2
    x, y, h = lake.pose_at(50.0)
    rx, ry = x + 2 * math.cos(h - math.pi / 2), y + 2 * math.sin(h - math.pi / 2)
    assert lake.locate(rx, ry).cte_m == pytest.approx(2.0, abs=0.05)


def test_heading_error_sign(lake):
    x, y, h = lake.pose_at(200.0, 0.0, math.radians(10))
    idx = lake.locate(x, y).index
    assert math.degrees(lake.heading_error(h, idx)) == pytest.approx(10.0, abs=1.0)


def test_off_track_when_a_wheel_leaves_the_asphalt(lake):
    # wheel centers are 0.8 m from the car's center line: a wheel is off beyond 4.0 - 0.8 m
    for side in (1, -1):
        x, y, h = lake.pose_at(300.0, side * (HALF_WIDTH_M - 0.9))
        assert not lake.is_off_track(x, y, h)
        x, y, h = lake.pose_at(300.0, side * (HALF_WIDTH_M - 0.7))
        assert lake.is_off_track(x, y, h)
    # turned 90 degrees across the road 2.9 m right of center: the front wheels (1.3 m ahead) stick out
    x, y, h = lake.pose_at(300.0, 2.9, math.radians(-90))
    assert lake.is_off_track(x, y, h)
    x, y, h = lake.pose_at(300.0, 0.0, math.radians(-90))
    assert not lake.is_off_track(x, y, h)


def test_hint_search_matches_global_search(lake):
    rng = np.random.default_rng(0)
    for _ in range(50):
        s = rng.uniform(0, lake.length_m)
        x, y, _ = lake.pose_at(s, rng.uniform(-5, 5))
        hint = lake.locate(*lake.point_at(s + rng.uniform(-20, 20))).index
        a = lake.locate_many(np.array([[x, y]]))
        b = lake.locate_many(np.array([[x, y]]), hint)
        assert a[1][0] == pytest.approx(b[1][0]) and a[0][0] == pytest.approx(b[0][0])


def test_named_tracks_are_valid_and_distinct():
    assert set(TRAIN_TRACKS).isdisjoint(HELDOUT_TRACKS)
    assert set(TRAIN_TRACKS) | set(HELDOUT_TRACKS) | set(REAL_TRACKS) == set(NAMED_TRACKS)
    lengths = set()
    for name in NAMED_TRACKS:
        t = get_track(name)
        assert 500 < t.length_m < 2000
        if name not in REAL_TRACKS:      # the real lake track has an 11 m hairpin
            assert t.min_radius_m >= MIN_RADIUS_M
        assert min_separation_m(t.points, t.s, t.length_m) >= MIN_SEPARATION_M
        lengths.add((round(t.length_m, 1), round(t.min_radius_m, 1)))
    assert len(lengths) == len(NAMED_TRACKS)
    # curves of varying radius: the default track has tight bends and long sweepers
    radii = 1 / np.maximum(np.abs(get_track("lake").curvature), 1e-6)
    assert radii.min() < 40 and np.median(radii) > 80


def test_generated_tracks_deterministic_and_seed_dependent():
    a, b, c = generate_track(5), generate_track(5), generate_track(6)
    assert np.array_equal(a.points, b.points)
    assert a.points.shape != c.points.shape or not np.allclose(a.points, c.points)


def test_car_limits():
    car = Car()
    car.reset(0, 0, 0)
    car.command(5.0, 1.0)          # clamped to full right, full throttle
    car.advance(60.0)
    assert car.state.wheel_angle_deg == pytest.approx(25.0, abs=0.01)
    assert car.state.speed_mph <= MAX_SPEED_MPH + 1e-9
    assert car.state.speed_mph > 25.0
    assert car.state.throttle == 1.0
    # full brake stops the car; speed never goes negative
    car.command(0.0, -1.0)
    car.advance(10.0)
    assert car.state.speed_mph == 0.0 and car.state.brake == 1.0 and car.state.throttle == 0.0
    with pytest.raises(ValueError):
        car.command(float("nan"), 0.0)


def test_car_lags_and_turns_the_right_way():
    car = Car()
    car.reset(0, 0, 0, speed_mph=10.0)
    car.command(1.0, 0.2)
    car.step()
    # first-order lag: one 10 ms step does not reach 25 degrees
    assert 0 < car.state.wheel_angle_deg < 10.0
    car.advance(2.0)
    # positive steering = right turn = clockwise = heading decreases, car moves to -y
    assert car.state.heading_rad < -0.5 and car.state.y_m < 0
    car.reset(0, 0, 0, speed_mph=0.0)
    car.command(0.0, 1.0)
    car.advance(0.1)
    fast_start = car.state.speed_mph
    assert 0 < fast_start < 2.0    # drive force builds up with a lag
    assert PHYSICS_DT_S == car.dt_s


def test_world_detects_leaving_the_road():
    w = World("lake")
    w.reset(100.0, start_speed_mph=10.0)
    w.car.command(1.0, 0.3)        # hard right until off the road
    w.advance(30.0)
    assert w.off_track and w.metrics.off_track
    assert 0.5 < w.metrics.run_time_s < 10.0
    assert w.cte_m > 0             # it left on the right
