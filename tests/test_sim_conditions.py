"""The simulator's optional harder conditions: actuation latency (lockstep), a lateral grip limit
(understeer), other looks (colours/lighting) -- and that the defaults are unchanged."""
import math

import numpy as np
import pytest
from test_sim_wire import scripted_server  # noqa: F401  (fixture: a scripted Socket.IO server)

from drive_server.sim import PHYSICS_DT_S
from drive_server.sim.conditions import Conditions
from drive_server.sim.car import MPS_PER_MPH, WHEELBASE_M, Car
from drive_server.sim.looks import LOOKS, Look, get_look
from drive_server.sim.render import Renderer, WorldTexture
from drive_server.sim.session import drive_session
from drive_server.sim.track import Track
from drive_server.sim.world import World


def circle_track(radius_m: float, name: str) -> Track:
    a = np.linspace(0, 2 * math.pi, int(2 * math.pi * radius_m / 0.5), endpoint=False)
    return Track(name, np.stack([radius_m * np.cos(a), radius_m * np.sin(a)], axis=1))   # CCW


@pytest.fixture(scope="module")
def circle15():
    return circle_track(15.0, "circle15")


# ----------------------------------------------------------------------------- latency
@pytest.mark.parametrize("latency_ms, steps", [(0, 0), (50, 5), (100, 10), (104, 10), (126, 13)])
def test_latency_delays_command_by_whole_steps(circle15, latency_ms, steps):
    w = World(circle15, conditions=Conditions(latency_ms=latency_ms))
    assert w.latency_steps == steps
    frame = w.step_count
    w.command_for_frame(frame, 1.0, 0.0)
    for _ in range(steps):
        w.step_physics()
        assert w.car.state.wheel_angle_deg == 0.0     # the old command (none) still acts
    w.step_physics()
    assert w.car.state.wheel_angle_deg > 0.0           # the new one took effect on this step


def test_latency_counts_from_the_frame_not_from_the_reply(circle15):
    w = World(circle15, conditions=Conditions(latency_ms=100))
    frame = w.step_count
    w.advance(0.05)                                    # the reply comes 5 steps after its frame
    w.command_for_frame(frame, -1.0, 0.0)
    w.advance(0.05)
    assert w.car.state.wheel_angle_deg == 0.0
    w.step_physics()                                   # step 10 after the frame
    assert w.car.state.wheel_angle_deg < 0.0
    # a command whose due time has passed acts at once; commands keep their order
    w.command_for_frame(0, 0.5, 0.0)
    w.step_physics()
    assert w.car.steering_cmd == 0.5


def test_latency_rejects_bad_values(circle15):
    with pytest.raises(ValueError):
        Conditions(latency_ms=-1)
    w = World(circle15, conditions=Conditions(latency_ms=100))
    with pytest.raises(ValueError):
        w.command_for_frame(0, float("nan"), 0.0)


# ----------------------------------------------------------------------------- grip
def _drive_circle(track: Track, speed_mph: float, duration_s: float, **car_kw) -> World:
    """A good driver (feed-forward + P on cte/heading) at a constant speed on a circle."""
    w = World(track, conditions=Conditions(**car_kw))
    v = speed_mph * MPS_PER_MPH
    w.car.state.speed_mps = v
    ff = -math.degrees(math.atan(WHEELBASE_M / 15.0)) / 25.0     # CCW: steer left
    for _ in range(int(round(duration_s / PHYSICS_DT_S))):
        steer = ff - 0.3 * w.cte_m + 1.0 * w.heading_error_rad()
        w.car.command(steer, 0.0)
        w.car.state.speed_mps = v
        w.step_physics()
        if w.off_track:
            break
    return w


def test_grip_limit_too_fast_car_runs_wide_slow_one_stays(circle15):
    # 15 m bend: 10 mph needs 1.3 m/s^2 of lateral grip, 20 mph 5.3 m/s^2
    slow = _drive_circle(circle15, 10, 15.0, grip_mps2=4.0)
    assert not slow.off_track and slow.car.slide_steps == 0
    fast = _drive_circle(circle15, 20, 15.0, grip_mps2=4.0)
    assert fast.off_track and fast.time_s < 10.0
    assert fast.cte_m > 0                                # left the road on the outside (right)
    assert fast.car.slide_steps > 0
    # the default grip (9 m/s^2) holds the fast car on this bend, as before
    default = _drive_circle(circle15, 20, 15.0)
    assert not default.off_track and default.car.slide_steps == 0


def test_sliding_grip_is_lower_until_the_demand_drops():
    car = Car(grip_mps2=5.0, slide_grip_fraction=0.5)
    car.reset(0.0, 0.0, 0.0, speed_mph=20)
    car.state.wheel_angle_deg = -25.0
    car.command(-1.0, 0.0)
    car.state.speed_mps = 20 * MPS_PER_MPH
    car.step()
    assert car.sliding
    h0 = car.state.heading_rad
    car.step()
    yaw_rate = (car.state.heading_rad - h0) / car.dt_s
    assert yaw_rate * car.state.speed_mps == pytest.approx(2.5, rel=0.02)   # half the grip
    with pytest.raises(ValueError):
        Car(grip_mps2=0.0)
    with pytest.raises(ValueError):
        Car(slide_grip_fraction=1.5)


# ----------------------------------------------------------------------------- looks
def _edge_similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Correlation of the two frames' edge maps (|grad| of the grey level) over the road rows:
    near 1 when the road, lines and curbs are drawn in the same places."""
    import cv2

    def edges(x):
        g = cv2.GaussianBlur(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 1.0)
        m = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))[62:125]
        m = m - m.mean()
        return m / np.linalg.norm(m)
    return float((edges(a) * edges(b)).sum())


@pytest.fixture(scope="module")
def circle40():
    return circle_track(40.0, "circle40")


def test_look_changes_colours_not_geometry(circle40):
    base = Renderer(circle40, look="default")
    assert Renderer(circle40).texture is base.texture         # default look = the usual texture
    pose = circle40.pose_at(30.0)
    img0 = base.render(*pose)
    for name in ("overcast", "dusk", "desert"):
        r = Renderer(circle40, look=name)
        assert r.texture.w == base.texture.w and r.texture.h == base.texture.h
        assert np.array_equal(r.texture.tex_from_world, base.texture.tex_from_world)
        img = r.render(*pose)
        assert np.abs(img.astype(int) - img0.astype(int)).mean() > 10, name    # other colours
        assert _edge_similarity(img0, img) > 0.85, name                       # same geometry
    # the check can fail: the same look 0.3 m to the side moves the edges (measured 0.60)
    shifted = base.render(*circle40.pose_at(30.0, cte_m=0.3))
    assert _edge_similarity(img0, shifted) < 0.75


def test_default_look_is_the_identity(circle40):
    a = WorldTexture(circle40)
    b = WorldTexture(circle40, look=Look("plain"))              # a look with no changes
    assert all(np.array_equal(x, y) for x, y in zip(a.levels, b.levels))
    assert get_look(None) is LOOKS["default"] and LOOKS["default"].is_identity
    with pytest.raises(ValueError):
        get_look("neon")


# ----------------------------------------------------------------------------- defaults
def test_default_run_equals_explicit_zero_conditions(scripted_server):  # noqa: F811
    port, _ = scripted_server("steer")          # a constant command: the run is deterministic
    kw = dict(duration_s=20.0, track="lake", reply_timeout_s=10.0)
    keys = ("run_time_s", "end_reason", "mean_abs_cte_m", "max_abs_cte_m", "distance_m", "frames",
            "replies", "mean_speed_mph")
    a = drive_session("127.0.0.1", port, **kw)
    b = drive_session("127.0.0.1", port, conditions=Conditions(latency_ms=0.0, look="default", grip_mps2=9.0,
                                                                slide_grip_fraction=1.0), **kw)
    assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    assert a["actuation_latency_ms"] == 0.0 and a["look"] == "default"
    c = drive_session("127.0.0.1", port, conditions=Conditions(latency_ms=150.0), **kw)
    assert c["actuation_latency_ms"] == 150.0
    assert {k: a[k] for k in keys} != {k: c[k] for k in keys}     # the latency has an effect
    with pytest.raises(ValueError):
        drive_session("127.0.0.1", port, conditions=Conditions(latency_ms=100.0), realtime=True, **kw)


def test_conditions_travel_as_one_value_and_come_back_in_the_metrics():
    c = Conditions(latency_ms=150.0, look="dusk", grip_mps2=6.0, slide_grip_fraction=0.8)
    assert Conditions.from_metrics(c.as_metrics()) == c
    assert Conditions.from_metrics({}) == Conditions()                 # a run from before conditions
    w = World("lake", conditions=c)
    assert (w.latency_ms, w.look.name, w.car.grip_mps2, w.car.slide_grip_fraction) == (150.0, "dusk", 6.0, 0.8)
    import argparse
    p = argparse.ArgumentParser()
    Conditions.add_arguments(p)
    assert Conditions.from_args(p.parse_args(["--latency-ms", "150", "--look", "dusk", "--grip", "6",
                                              "--slide-grip", "0.8"])) == c
    with pytest.raises(ValueError):
        Conditions(grip_mps2=0.0)
