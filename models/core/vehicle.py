"""The car and camera facts of the Unity simulator, and the car's steering response: the one home
of the 25 degree wheel, the 30 mph top speed, the 320x160 frame, the steering clamp and the
steering actuator (torch-free: the drive server's wire path imports it). Shared by the wire
format (drive_server.protocol), the built-in simulator (drive_server.sim), the reports, the
preprocessing (models.core.preprocess re-exports the frame size) and the real-frame closed loop.

Steering on the wire and in recordings is normalized: +-1 = +-25 degrees of wheel angle,
+ = right. The wheel follows the command with a first-order lag and a rate limit, integrated
with a fixed physics step, so a command takes effect like a car's, not like a cursor's.
"""
from __future__ import annotations

import math

MAX_STEER_ANGLE_DEG = 25.0     # steering +-1 = +-25 degrees (the Unity car's max steer angle)
MAX_SPEED_MPH = 30.0           # the Unity car's top speed
FRAME_WIDTH = 320              # the center camera's frame, pixels (JPEG on the wire, IMG/ in recordings)
FRAME_HEIGHT = 160
MPS_PER_MPH = 0.44704
STEER_TAU_S = 0.08             # wheel angle lag
STEER_RATE_DEG_S = 250.0       # steering rack limit
PHYSICS_DT_S = 0.01            # fixed physics step


def clamp_steering(value: float) -> float:
    """Steering clamped to the simulator's [-1, 1]."""
    return -1.0 if value < -1.0 else 1.0 if value > 1.0 else float(value)


class SteeringActuator:
    """Wheel angle (normalized, +-1 = +-25 deg) following steering commands with the built-in
    car's lag and rate limit."""

    def __init__(self, tau_s: float = STEER_TAU_S, rate_deg_s: float = STEER_RATE_DEG_S,
                 dt_s: float = PHYSICS_DT_S):
        self.tau_s, self.rate_deg_s, self.dt_s = tau_s, rate_deg_s, dt_s
        self.wheel = 0.0

    def reset(self, wheel: float = 0.0) -> float:
        self.wheel = clamp_steering(wheel)
        return self.wheel

    def step(self, command: float, dt_s: float) -> float:
        """One physics step of dt_s toward the command."""
        target = clamp_steering(command)
        d = (target - self.wheel) * min(1.0, dt_s / self.tau_s)
        max_d = self.rate_deg_s * dt_s / MAX_STEER_ANGLE_DEG
        self.wheel += max(-max_d, min(max_d, d))
        return self.wheel

    def advance(self, command: float, duration_s: float) -> float:
        """Hold `command` for duration_s (whole physics steps, the last one shortened)."""
        left = duration_s
        while left > 1e-9:
            dt = min(self.dt_s, left)
            self.step(command, dt)
            left -= dt
        return self.wheel

    def advance_tan(self, command: float, duration_s: float) -> tuple[float, float]:
        """advance(), also returning the time integral of tan(wheel angle) over the interval
        (what a bicycle model's heading change needs: d(heading) = v * tan(delta) / L * dt)."""
        left = duration_s
        integral = 0.0
        while left > 1e-9:
            dt = min(self.dt_s, left)
            before = self.wheel
            self.step(command, dt)
            mid = 0.5 * (before + self.wheel)
            integral += math.tan(math.radians(mid * MAX_STEER_ANGLE_DEG)) * dt
            left -= dt
        return self.wheel, integral


def corrective_steering(steering: float, lateral_m: float, yaw_rad: float, wheelbase_m: float,
                        return_distance_m: float) -> float:
    """The steering that brings a car back to the path within return_distance_m (pure pursuit).

    The car sits lateral_m to the right of the path and is yawed yaw_rad to the right of it,
    where the driver steered `steering`. A path point return_distance_m ahead then lies
    -(lateral + D tan(yaw)) to the side; the arc through it has curvature 2 x / D^2, added to
    the path's own (tan(delta) / L):  tan(delta') = tan(delta) - 2 L (lateral + D tan(yaw)) / D^2.
    """
    d = float(return_distance_m)
    tan_new = (math.tan(math.radians(steering * MAX_STEER_ANGLE_DEG))
               - 2.0 * wheelbase_m * (lateral_m + d * math.tan(yaw_rad)) / (d * d))
    return clamp_steering(math.degrees(math.atan(tan_new)) / MAX_STEER_ANGLE_DEG)
