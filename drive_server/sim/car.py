"""The car: a kinematic bicycle with the Unity car's units and limits.

Inputs as the Unity CarController takes them: steering -1..1 (+ = right) maps to a wheel angle
of +-25 degrees; throttle 0..1 is acceleration; a negative throttle is the foot brake.
Speed in mph, top speed 30 mph. In the built-in profile the wheel angle follows the command with
a first-order lag (plus a rate limit); in the Unity profile (drive_server.sim.profile) at once,
with the Unity car's 2.87 m wheelbase. The drive force follows the throttle with a first-order
lag. Integrated with a fixed step (PHYSICS_DT_S).

State pose: (x, y) of the car's reference point (midway between the axles), heading
counter-clockwise from +x, in the world frame of drive_server.sim.track.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drive_server.sim import PHYSICS_DT_S
# the Unity car's units (steering ±1 = ±25°) and steering response, shared with models.evaluation.closedloop
from models.core.vehicle import (MAX_SPEED_MPH, MAX_STEER_ANGLE_DEG, MPS_PER_MPH, STEER_RATE_DEG_S,  # noqa: F401
                            STEER_TAU_S, clamp_steering)
WHEELBASE_M = 2.6
DRIVE_TAU_S = 0.25            # engine response lag
MAX_ACCEL_MPS2 = 5.0          # full throttle at standstill
MAX_BRAKE_MPS2 = 9.0          # full foot brake
ROLLING_DRAG_MPS2 = 0.3       # coasting: rolling resistance ...
AIR_DRAG_PER_M = 0.005        # ... plus air drag k*v^2 (0.4 m/s^2 in all at 10 mph)
MAX_LATERAL_ACCEL_MPS2 = 9.0  # tyre grip: the yaw rate cannot exceed a_lat / v
SLIDE_GRIP_FRACTION = 1.0     # grip left while sliding, as a fraction of the limit (1: no slide)


@dataclass
class CarState:
    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0
    speed_mps: float = 0.0
    wheel_angle_deg: float = 0.0    # current wheel angle (+ = right), what telemetry reports
    drive_accel_mps2: float = 0.0   # lagged drive force
    throttle: float = 0.0           # last throttle command, clamped to [0, 1] (telemetry value)
    brake: float = 0.0              # last brake command, 0..1

    @property
    def speed_mph(self) -> float:
        return self.speed_mps / MPS_PER_MPH

    @property
    def steering_norm(self) -> float:
        return self.wheel_angle_deg / MAX_STEER_ANGLE_DEG


class Car:
    """Kinematic bicycle with lagged steering and drive; step() advances one physics step."""

    def __init__(self, state: CarState | None = None, dt_s: float = PHYSICS_DT_S,
                 grip_mps2: float = MAX_LATERAL_ACCEL_MPS2,
                 slide_grip_fraction: float = SLIDE_GRIP_FRACTION, wheelbase_m: float = WHEELBASE_M,
                 steer_tau_s: float | None = STEER_TAU_S, steer_rate_deg_s: float | None = STEER_RATE_DEG_S):
        """grip_mps2: the most lateral acceleration the tyres give (default 9 m/s^2, a dry
        road). Asking for more (too fast for the steering angle) makes the car understeer: it
        turns only as much as the grip allows and so runs wide, outwards of the bend.
        slide_grip_fraction < 1: once the limit is exceeded the tyres slide and give only that
        fraction of the grip until the demand falls below it again (kinetic < static friction),
        so brushing the limit costs more than reaching it. Both deterministic.
        wheelbase_m, steer_tau_s, steer_rate_deg_s: the car of a profile (drive_server.sim.profile;
        defaults: the built-in car); steer_tau_s / steer_rate_deg_s None: the wheel angle follows
        the command at once, as the Unity CarController sets it (no lag, no rate limit)."""
        if not (grip_mps2 > 0 and math.isfinite(grip_mps2)):
            raise ValueError(f"grip_mps2 must be positive, got {grip_mps2}")
        if not 0 < slide_grip_fraction <= 1:
            raise ValueError(f"slide_grip_fraction must be in (0, 1], got {slide_grip_fraction}")
        if not (wheelbase_m > 0 and math.isfinite(wheelbase_m)):
            raise ValueError(f"wheelbase_m must be positive, got {wheelbase_m}")
        self.state = state or CarState()
        self.dt_s = float(dt_s)
        self.wheelbase_m = float(wheelbase_m)
        self.steer_tau_s = steer_tau_s
        self.steer_rate_deg_s = steer_rate_deg_s
        self.grip_mps2 = float(grip_mps2)
        self.slide_grip_fraction = float(slide_grip_fraction)
        self.sliding = False
        self.slide_steps = 0           # physics steps spent sliding (limit exceeded), this run
        self.steering_cmd = 0.0
        self.throttle_cmd = 0.0

    def reset(self, x_m: float, y_m: float, heading_rad: float, speed_mph: float = 0.0) -> None:
        self.state = CarState(x_m, y_m, heading_rad, speed_mph * MPS_PER_MPH)
        self.sliding = False
        self.slide_steps = 0
        self.steering_cmd = 0.0
        self.throttle_cmd = 0.0

    def command(self, steering: float, throttle: float) -> None:
        """Set the command as the simulator applies it: steering clamped to [-1, 1], throttle to
        [-1, 1] (negative: foot brake)."""
        if not (math.isfinite(steering) and math.isfinite(throttle)):
            raise ValueError(f"non-finite command steering={steering} throttle={throttle}")
        self.steering_cmd = clamp_steering(steering)
        self.throttle_cmd = min(1.0, max(-1.0, float(throttle)))

    def step(self) -> None:
        st = self.state
        dt = self.dt_s
        # steering: first-order lag toward the commanded angle, rate-limited (or at once)
        target_deg = self.steering_cmd * MAX_STEER_ANGLE_DEG
        if self.steer_tau_s is None:
            d_deg = target_deg - st.wheel_angle_deg
        else:
            d_deg = (target_deg - st.wheel_angle_deg) * min(1.0, dt / self.steer_tau_s)
        if self.steer_rate_deg_s is not None:
            max_d = self.steer_rate_deg_s * dt
            d_deg = max(-max_d, min(max_d, d_deg))
        st.wheel_angle_deg += d_deg
        # drive: throttle 0..1 is acceleration, negative brakes; top speed is a hard limit (Unity)
        st.throttle = max(0.0, self.throttle_cmd)
        st.brake = max(0.0, -self.throttle_cmd)
        v_top = MAX_SPEED_MPH * MPS_PER_MPH
        target_acc = MAX_ACCEL_MPS2 * st.throttle
        st.drive_accel_mps2 += (target_acc - st.drive_accel_mps2) * min(1.0, dt / DRIVE_TAU_S)
        drag = (ROLLING_DRAG_MPS2 + AIR_DRAG_PER_M * st.speed_mps ** 2) if st.speed_mps > 0 else 0.0
        acc = st.drive_accel_mps2 - drag - MAX_BRAKE_MPS2 * st.brake
        st.speed_mps = min(v_top, max(0.0, st.speed_mps + acc * dt))
        # kinematic bicycle about the mid-axle point (slip angle beta), + wheel angle = right
        delta = math.radians(st.wheel_angle_deg)
        beta = math.atan(0.5 * math.tan(delta))
        yaw_rate = -st.speed_mps * math.cos(beta) * math.tan(delta) / self.wheelbase_m
        if st.speed_mps > 0.5:
            grip = self.grip_mps2 * self.slide_grip_fraction if self.sliding else self.grip_mps2
            lim = grip / st.speed_mps
            # understeer: beyond the grip the car turns only at the limit and runs wide
            self.sliding = abs(yaw_rate) > lim
            if self.sliding:
                self.slide_steps += 1
            yaw_rate = max(-lim, min(lim, yaw_rate))
        else:
            self.sliding = False
        move = st.heading_rad - beta
        st.x_m += st.speed_mps * math.cos(move) * dt
        st.y_m += st.speed_mps * math.sin(move) * dt
        st.heading_rad = (st.heading_rad + yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi

    def advance(self, duration_s: float) -> int:
        """Run whole physics steps covering duration_s; returns the number of steps."""
        n = max(0, int(round(duration_s / self.dt_s)))
        for _ in range(n):
            self.step()
        return n
