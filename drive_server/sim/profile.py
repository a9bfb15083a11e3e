"""Car and camera profiles of the built-in simulator: which car drives and where its cameras sit.

- ``builtin``: the simulator's own car and cameras, unchanged since the built-in checkpoints
  were recorded and trained (wheelbase 2.6 m, steering with a 0.08 s lag and a 250 deg/s rate
  limit, cameras 1.6 m above the road, 0.4 m ahead of the mid-axle point, pitched 9 deg down,
  side cameras 1.0 m to either side, wheels 1.3 m ahead/behind and 0.8 m either side).
- ``unity``: the Unity car (``CarWaypointBased.prefab``, whose three cameras record the training
  data), every number read from the prefab into drive_server/sim/data/unity_lake.json by
  drive_server.sim.unity_source: wheelbase 2.87 m and track 2.0 m from the wheel colliders,
  steering applied at once (CarController sets the wheel colliders' steer angle to
  steering x 25 deg each physics step: no lag, no rate limit), the three cameras' positions and
  their rotation (a quaternion: 9.5 deg pitch, 0.7 deg yaw, 1.2 deg roll), 60 deg vertical field
  of view. The camera height above the road follows from the wheel colliders
  (unity_ground_contact): see docs/simulator.md.

The car's reference point (the pose the simulator integrates) is the mid-axle point in both
profiles; the Unity car's origin lies 0.165 m ahead of it (front axle +1.27 m, rear -1.60 m).
Each track names its default profile (Track.profile: ``unity`` for unity_lake, ``builtin`` for
the invented tracks); Conditions(profile=...) / ``--car-profile`` choose another.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from drive_server.sim.render import CAMERAS, Camera
from drive_server.sim.track import WHEEL_POINTS_M
from models.core.vehicle import STEER_RATE_DEG_S, STEER_TAU_S

GRAVITY_MPS2 = 9.81
PROFILES = ("builtin", "unity")


@dataclass(frozen=True)
class CarProfile:
    name: str
    wheelbase_m: float
    steer_tau_s: float | None          # None: the wheel angle follows the command at once
    steer_rate_deg_s: float | None     # None: no rate limit
    wheel_points_m: tuple[tuple[float, float], ...]   # (forward, left) of the wheel contact points
    cameras: dict                      # name -> drive_server.sim.render.Camera
    origin_forward_m: float = 0.0      # where the source car's origin is, ahead of the mid-axle point

    @property
    def wheel_reach_m(self) -> float:
        """The farthest wheel contact point from the reference point."""
        return max(math.hypot(f, l) for f, l in self.wheel_points_m)

    @property
    def track_width_m(self) -> float:
        lat = [l for _f, l in self.wheel_points_m]
        return max(lat) - min(lat)


BUILTIN = CarProfile("builtin", wheelbase_m=2.6, steer_tau_s=STEER_TAU_S, steer_rate_deg_s=STEER_RATE_DEG_S,
                     wheel_points_m=WHEEL_POINTS_M, cameras=dict(CAMERAS))


def unity_ground_contact(car: dict) -> dict:
    """Where the road is under the Unity car at rest, in the car's frame, from its wheel colliders.

    Unity's WheelCollider hangs its wheel below the collider's position: the wheel centre moves
    from the collider's y (fully compressed) down to y - suspensionDistance (fully extended), and
    its spring pushes it toward targetPosition (0 = fully extended, 1 = fully compressed; Unity's
    scripting reference), with a force spring x (compression - target). At rest each wheel carries
    its share of the car's weight: the centre of mass is the car's origin (CarController sets it
    to m_CentreOfMassOffset = 0), between the axles, so the front axle carries
    |z_rear| / wheelbase of it. The wheel centre then sits at
        y_c - d (1 - target) + load / spring    (clamped to the travel)
    and the road at that centre minus the wheel radius. Returns the road's height (car frame, y up)
    under each axle, the body pitch those imply, and the road height under a point (z) by
    interpolating between the axles."""
    wheels = car["wheels"]
    z = {name: w["position_xyz"][2] for name, w in wheels.items()}
    z_front = max(z.values())
    z_rear = min(z.values())
    wheelbase = z_front - z_rear
    com_z = car["centre_of_mass_offset_xyz"][2]
    weight_n = car["mass_kg"] * GRAVITY_MPS2
    ground = {}
    for name, w in wheels.items():
        front = w["position_xyz"][2] == z_front
        share = (com_z - z_rear) / wheelbase if front else (z_front - com_z) / wheelbase
        load_n = weight_n * share / 2.0           # two wheels per axle
        y_c, d = w["position_xyz"][1], w["suspension_distance_m"]
        centre = y_c - d * (1.0 - w["target_position"]) + load_n / w["spring_n_per_m"]
        centre = min(y_c, max(y_c - d, centre))
        ground[name] = centre - w["radius_m"]
    g_front = sum(v for k, v in ground.items() if "Front" in k) / 2.0
    g_rear = sum(v for k, v in ground.items() if "Rear" in k) / 2.0
    return {"road_y_front_m": g_front, "road_y_rear_m": g_rear, "z_front_m": z_front, "z_rear_m": z_rear,
            "wheelbase_m": wheelbase,
            "body_pitch_nose_up_deg": math.degrees(math.atan2(g_rear - g_front, wheelbase)),
            "road_y_at": lambda zz: g_rear + (g_front - g_rear) * (zz - z_rear) / wheelbase}


def unity_quaternion_euler_deg(q) -> tuple[float, float, float]:
    """Unity's Euler angles (x pitch, y yaw, z roll; applied z, x, y) of a quaternion (x, y, z, w)."""
    x, y, z, w = q
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * x - y * z))))
    yaw = math.atan2(2 * (w * y + x * z), 1 - 2 * (x * x + y * y))
    roll = math.atan2(2 * (w * z + x * y), 1 - 2 * (x * x + z * z))
    return math.degrees(pitch), math.degrees(yaw), math.degrees(roll)


@lru_cache(maxsize=1)
def unity_profile() -> CarProfile:
    """The Unity car and its recording cameras, from the committed data file."""
    from drive_server.sim.unity_source import load

    car = load()["car"]
    gc = unity_ground_contact(car)
    mid_z = 0.5 * (gc["z_front_m"] + gc["z_rear_m"])       # the reference point: mid-axle
    wheels = tuple((w["position_xyz"][2] - mid_z, -w["position_xyz"][0]) for w in car["wheels"].values())
    cams = {}
    for name, c in car["cameras"].items():
        x, y, z = c["position_xyz"]
        q = tuple(c["rotation_xyzw"])
        pitch, yaw, roll = unity_quaternion_euler_deg(q)
        cams[name] = Camera(name, lateral_m=-x, forward_m=z - mid_z, height_m=y - gc["road_y_at"](z),
                            pitch_deg=pitch, fov_v_deg=c["fov_v_deg"], yaw_deg=yaw, roll_deg=roll,
                            unity_rotation_xyzw=q)
    return CarProfile("unity", wheelbase_m=gc["wheelbase_m"], steer_tau_s=None, steer_rate_deg_s=None,
                      wheel_points_m=wheels, cameras=cams, origin_forward_m=-mid_z)


def get_profile(name: str | None) -> CarProfile:
    if name in (None, "builtin"):
        return BUILTIN
    if name == "unity":
        return unity_profile()
    raise KeyError(f"unknown car profile {name!r}; known: {', '.join(PROFILES)}")
