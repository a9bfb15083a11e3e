"""The real lake track's layout (unity_lake) and the Unity car/camera profile, against the numbers
of the Unity simulator's source (drive_server/sim/data/unity_lake.json, read from
udacity/self-driving-car-sim at the pinned commit by drive_server.sim.unity_source)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drive_server.sim.conditions import Conditions
from drive_server.sim.profile import get_profile, unity_ground_contact, unity_quaternion_euler_deg
from drive_server.sim.render import FRAME_H, FRAME_W, RayCastRenderer, Renderer, quaternion_matrix
from drive_server.sim.track import (catmull_rom_circuit, get_track, unity_plane, unity_yaw_to_heading,
                                    wrap_angle)
from drive_server.sim.unity_source import (COMMIT, DATA_FILE, car_start, lake_waypoints, load,
                                           read_source_file)
from drive_server.sim.world import World

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data():
    return load()


@pytest.fixture(scope="module")
def track():
    return get_track("unity_lake")


def _waypoints_world(data) -> np.ndarray:
    circ = data["circuit"]
    return np.array([w["local_xyz"] for w in circ["waypoints"]]) + np.array(circ["position_xyz"])


def test_data_file_is_the_pinned_scene(data):
    assert data["source"]["repository"] == "udacity/self-driving-car-sim"
    assert data["source"]["commit"] == COMMIT == "7aeb57cf0bae4737b334725bf6641b59de24eecb"
    circ = data["circuit"]
    assert circ["object"] == "Waypoints" and circ["smooth_route"] is True
    assert circ["position_xyz"] == pytest.approx([183.00827, 11.137922, 86.67102])
    names = [w["name"] for w in circ["waypoints"]]
    assert names == [f"Waypoint {k:03d}" for k in range(28)]
    assert circ["waypoints"][0]["local_xyz"] == pytest.approx([-3.7, -8.235, 12.0])
    assert circ["waypoints"][13]["local_xyz"] == pytest.approx([-341.35, -8.235, -105.35])
    assert data["start"]["object"] == "CarTraining"
    assert data["start"]["position_xyz"] == pytest.approx([179.81, 2.43, 89.86])


def test_polygon_and_interpolated_lengths(data, track):
    p = unity_plane(_waypoints_world(data))
    polygon_m = float(np.hypot(*(np.roll(p, -1, axis=0) - p).T).sum())
    assert polygon_m == pytest.approx(1131.5, abs=0.5)          # "about 1.13 km"
    # the Catmull-Rom route cuts no corner short: a little longer than the polygon
    assert track.length_m == pytest.approx(1138.9, abs=0.5)
    assert polygon_m < track.length_m < polygon_m * 1.02
    assert track.describe()["direction"] == "counter-clockwise"
    assert track.profile == "unity"
    # real sharp curves (the hairpin after the bridge) and real straights
    assert 10.0 < track.min_radius_m < 13.0
    straight = np.abs(track.curvature) < 1.0 / 500
    assert straight.mean() > 0.15


def test_route_passes_through_every_waypoint(data, track):
    w = _waypoints_world(data)
    route = catmull_rom_circuit(w, substeps=10)
    assert np.allclose(route[::10], w)                           # Catmull-Rom interpolates
    pts = unity_plane(w)
    for q in pts:
        assert abs(track.locate(*q).cte_m) < 0.05


def test_starts_at_the_scene_car_and_drives_the_circuit_order(data, track):
    car = unity_plane(np.array(data["start"]["position_xyz"]))
    heading = unity_yaw_to_heading(data["start"]["rotation_xyzw"])
    assert math.degrees(heading) == pytest.approx(90 - 7.1, abs=0.1)   # yaw 7.1 deg from +z
    x0, y0, h0 = track.pose_at(0.0)
    assert math.hypot(x0 - car[0], y0 - car[1]) < 0.6
    assert abs(math.degrees(wrap_angle(h0 - heading))) < 2.0
    # the next waypoint (000) lies ahead: increasing s is the circuit's order
    s_wp0 = track.locate(*unity_plane(_waypoints_world(data)[0])).s_m
    assert 5.0 < s_wp0 < 15.0


def test_unity_profile_is_the_prefab(data):
    p = get_profile("unity")
    assert p.wheelbase_m == pytest.approx(2.87)
    assert p.track_width_m == pytest.approx(2.0)
    assert p.steer_tau_s is None and p.steer_rate_deg_s is None
    c, left, right = p.cameras["center"], p.cameras["left"], p.cameras["right"]
    mid_ahead = 0.165                        # the origin is 0.165 m ahead of the mid-axle point
    assert p.origin_forward_m == pytest.approx(mid_ahead)
    assert (c.lateral_m, c.forward_m) == pytest.approx((0.0, 1.0 + mid_ahead))
    assert (left.lateral_m, left.forward_m) == pytest.approx((0.806, 0.984 + mid_ahead))
    assert (right.lateral_m, right.forward_m) == pytest.approx((-0.825, 0.999 + mid_ahead))
    for cam in (c, left, right):
        assert cam.fov_v_deg == 60.0
        assert cam.focal_px == pytest.approx(80 / math.tan(math.radians(30)))     # 138.56 px
        assert cam.pitch_deg == pytest.approx(9.5, abs=0.01)
        assert cam.yaw_deg == pytest.approx(0.72, abs=0.01)
        assert cam.roll_deg == pytest.approx(1.2, abs=0.01)
        # 1.2 m above the car's origin, which rests ~2 cm below the road (wheel colliders)
        assert cam.height_m == pytest.approx(1.18, abs=0.005)
    assert c.horizon_row == pytest.approx(79.5 - 138.564 * math.tan(math.radians(9.5)), abs=0.3)
    rows = c.horizon_rows()
    assert rows[0] < rows[-1]                # rolled: the horizon is tilted by ~1.2 deg
    assert math.degrees(math.atan((rows[-1] - rows[0]) / (FRAME_W - 1))) == pytest.approx(1.2, abs=0.05)


def test_ground_contact_from_the_wheel_colliders(data):
    gc = unity_ground_contact(data["car"])
    # front: 0.45 - 0.2 (1 - 0.1) + 2734 N / 35000 N/m - 0.335; rear: 0.58 - 0.18 + 2173 / 35000 - 0.37
    front = 0.45 - 0.18 + 1000 * 9.81 * 1.6 / 2.87 / 2 / 35000 - 0.335
    rear = 0.58 - 0.18 + 1000 * 9.81 * 1.27 / 2.87 / 2 / 35000 - 0.37
    assert gc["road_y_front_m"] == pytest.approx(front, abs=1e-6)
    assert gc["road_y_rear_m"] == pytest.approx(rear, abs=1e-6)
    assert gc["body_pitch_nose_up_deg"] == pytest.approx(1.57, abs=0.02)


def _unity_project(cam, profile, ground_xy_car):
    """Independent pinhole projection in Unity's conventions: a road point (sim car frame: X ahead
    of the mid-axle point, Y left) -> pixel of `cam`."""
    X, Y = ground_xy_car
    d = np.array([-(Y - cam.lateral_m), -cam.height_m, X - cam.forward_m])    # Unity axes, from the camera
    c = quaternion_matrix(cam.unity_rotation_xyzw).T @ d
    f = cam.focal_px
    return (FRAME_W - 1) / 2 + f * c[0] / c[2], (FRAME_H - 1) / 2 - f * c[1] / c[2]


def test_camera_homography_matches_unity_projection():
    p = get_profile("unity")
    for cam in p.cameras.values():
        H = np.linalg.inv(cam.ground_from_image())
        for X, Y in ((4.0, 0.0), (8.0, 2.5), (15.0, -3.0), (30.0, 1.0)):
            uvw = H @ np.array([X, Y, 1.0])
            u, v = uvw[:2] / uvw[2]
            assert (u, v) == pytest.approx(_unity_project(cam, p, (X, Y)), abs=1e-6)


def test_quaternion_euler_round_trip():
    q = load()["car"]["cameras"]["center"]["rotation_xyzw"]
    assert unity_quaternion_euler_deg(q) == pytest.approx((9.5, 0.7232, 1.2010), abs=1e-3)


def test_fast_renderer_matches_ray_cast_for_rolled_cameras(track):
    p = get_profile("unity")
    fast = Renderer(track, cameras=p.cameras)
    ref = RayCastRenderer(track, fast.texture, cameras=p.cameras)
    x, y, h = track.pose_at(300.0, 0.5)
    for name in ("center", "left"):
        a = fast.render(x, y, h, name).astype(int)
        b = ref.render(x, y, h, name).astype(int)
        rig = fast.cams[name]
        sky = slice(0, rig.sky_rows)
        assert np.array_equal(a[sky], b[sky])
        # ground: same geometry, the fast path samples blurred mip levels far away
        near = slice(100, rig.hood_r0)
        assert np.abs(a[near] - b[near]).mean() < 6.0


def test_unity_car_steers_at_once_and_default_tracks_keep_the_builtin_car():
    w = World("unity_lake")
    assert w.profile.name == "unity" and w.car.wheelbase_m == pytest.approx(2.87)
    w.car.command(0.4, 0.0)
    w.car.step()
    assert w.car.state.wheel_angle_deg == pytest.approx(10.0)
    lake = World("lake")
    assert lake.profile.name == "builtin" and lake.car.wheelbase_m == 2.6
    assert lake.renderer.cams["center"].cam.height_m == 1.6
    lake.car.command(0.4, 0.0)
    lake.car.step()
    assert 0 < lake.car.state.wheel_angle_deg < 10.0            # built-in: lagged
    chosen = World("lake", conditions=Conditions(profile="unity"))
    assert chosen.profile.name == "unity"
    with pytest.raises(ValueError):
        Conditions(profile="tesla")


def test_off_track_uses_the_unity_wheels(track):
    w = World("unity_lake")
    half = track.half_width_m
    # wheels 1.0 m either side: on the road until the reference point is 2.5 m from the center
    w.reset(100.0, cte_m=half - 1.0 - 0.05)
    w.step_physics()
    assert not w.off_track
    w.reset(100.0, cte_m=half - 1.0 + 0.05)
    w.step_physics()
    assert w.off_track


_SCENE = """%YAML 1.1
--- !u!1 &10
GameObject:
  m_Component:
  - component: {fileID: 11}
  m_Name: Waypoints
--- !u!114 &12
MonoBehaviour:
  m_GameObject: {fileID: 10}
  waypointList:
    circuit: {fileID: 12}
    items:
    - {fileID: 21}
    - {fileID: 31}
  smoothRoute: 1
--- !u!4 &11
Transform:
  m_GameObject: {fileID: 10}
  m_LocalRotation: {x: 0, y: 0, z: 0, w: 1}
  m_LocalPosition: {x: 1.5, y: 2, z: 3}
  m_Father: {fileID: 0}
--- !u!1 &30
GameObject:
  m_Name: Waypoint 001
--- !u!4 &31
Transform:
  m_GameObject: {fileID: 30}
  m_LocalPosition: {x: -1, y: 0, z: 5}
  m_Father: {fileID: 11}
--- !u!1 &20
GameObject:
  m_Name: Waypoint 000
--- !u!4 &21
Transform:
  m_GameObject: {fileID: 20}
  m_LocalPosition: {x: 4, y: 0, z: -2.5}
  m_Father: {fileID: 11}
--- !u!1001 &40
Prefab:
  m_Modification:
    m_Modifications:
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalPosition.x
      value: 1
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalPosition.y
      value: 2
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalPosition.z
      value: 3
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalRotation.x
      value: 0
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalRotation.y
      value: 0.7071068
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalRotation.z
      value: 0
      objectReference: {fileID: 0}
    - target: {fileID: 400064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_LocalRotation.w
      value: 0.7071068
      objectReference: {fileID: 0}
    - target: {fileID: 100064, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
      propertyPath: m_Name
      value: CarTraining
      objectReference: {fileID: 0}
  m_ParentPrefab: {fileID: 100100000, guid: 0fb4610dba67fc24cb2a6674fb155fc1, type: 2}
--- !u!4 &50
Transform:
  m_GameObject: {fileID: 99}
"""


def test_scene_reader_keeps_the_circuit_order_and_the_car(tmp_path):
    path = Path("Assets/1_SelfDrivingCar/Scenes/LakeTrackTraining.unity")
    (tmp_path / path.parent).mkdir(parents=True)
    (tmp_path / path).write_text(_SCENE)
    text = read_source_file(tmp_path, str(path))                    # a plain folder, no git
    c = lake_waypoints(text)
    assert c["position_xyz"] == [1.5, 2.0, 3.0]
    assert [w["name"] for w in c["waypoints"]] == ["Waypoint 000", "Waypoint 001"]   # list order
    assert c["waypoints"][0]["local_xyz"] == [4.0, 0.0, -2.5]
    car = car_start(text)
    assert car["position_xyz"] == [1.0, 2.0, 3.0]
    assert math.degrees(unity_yaw_to_heading(car["rotation_xyzw"])) == pytest.approx(0.0, abs=1e-4)  # +x
    with pytest.raises(ValueError):
        lake_waypoints("not a scene")


@pytest.mark.skipif(not os.environ.get("UNITY_SIM_SRC"), reason="set UNITY_SIM_SRC to a clone of "
                    "udacity/self-driving-car-sim to check the data file against it")
def test_data_file_matches_the_source():
    proc = subprocess.run([sys.executable, "-m", "drive_server.sim.unity_source", os.environ["UNITY_SIM_SRC"]],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert DATA_FILE.is_file()


def test_shipped_checkpoint_drives_unity_lake_through_the_main_command(tmp_path):
    ckpt = ROOT / "checkpoints" / "laksnet-builtin.pt"
    proc = subprocess.run(
        [sys.executable, "-m", "drive_server", "--model", str(ckpt), "--simulator", "builtin",
         "--track", "unity_lake", "--duration", "30", "--log-dir", str(tmp_path / "runs"),
         "--sim-out", str(tmp_path / "sim"), "--log-level", "WARNING"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads(proc.stdout[proc.stdout.index("\n{") + 1:])
    assert summary["track"] == "unity_lake" and summary["car_profile"] == "unity"
    assert summary["track_length_m"] == pytest.approx(1138.9, abs=0.5)
    assert summary["end_reason"] == "duration" and summary["off_track"] is False, summary
    assert summary["mean_abs_cte_m"] < 1.0
    assert (tmp_path / "sim" / "sim_track.png").exists()
