"""Speed control, in the style of openpilot (common/pid.py + controls/lib/longcontrol.py).

PIController is generic: error in, output out, limits, anti-windup and a freeze_integrator input;
it knows nothing about speed or cars. SpeedController is the longitudinal policy around it:
hold target_speed_mph, and brake when the car is far above the target.

No clock inside: the caller passes dt_s with every update (a fixed step in lockstep simulation,
the measured time between telemetry frames otherwise). reset() clears the state (call it on
every new connection); the P and I terms of the last step are kept for the run log.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class PIController:
    """output = kp * error + integral of ki * error dt, limited to [neg_limit, pos_limit].

    Anti-windup: a step takes the new integrator value only when that does not push the output
    further into a limit it is already beyond; freeze_integrator=True keeps it as it is. The
    integrator itself never leaves the limits.
    """
    kp: float
    ki: float
    neg_limit: float = -1.0
    pos_limit: float = 1.0

    p: float = field(default=0.0, init=False)
    i: float = field(default=0.0, init=False)
    control: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not self.neg_limit <= 0.0 <= self.pos_limit:
            raise ValueError("need neg_limit <= 0 <= pos_limit")
        if self.kp < 0 or self.ki < 0:
            raise ValueError("gains must be >= 0")

    def reset(self) -> None:
        self.p = self.i = self.control = 0.0

    def update(self, error: float, dt_s: float, freeze_integrator: bool = False) -> float:
        self.p = self.kp * error
        i_next = self.i + self.ki * error * dt_s
        control = self.p + i_next
        winding_up = (control > self.pos_limit and error > 0) or (control < self.neg_limit and error < 0)
        if freeze_integrator or winding_up:
            control = self.p + self.i
        else:
            self.i = clip(i_next, self.neg_limit, self.pos_limit)
        self.control = clip(control, self.neg_limit, self.pos_limit)
        return self.control


@dataclass
class SpeedController:
    """Throttle in [throttle_min, throttle_max] (negative = brake) that holds target_speed_mph."""
    target_speed_mph: float = 10.0
    kp: float = 0.1                # throttle per mph of error
    ki: float = 0.04               # throttle per (mph * s) of integrated error (Udacity drive.py: 0.002 per frame at ~20 Hz)
    throttle_min: float = -1.0     # negative = brake
    throttle_max: float = 1.0
    brake_margin_mph: float = 3.0  # brake (throttle <= 0) when faster than target + margin
    brake_gain: float = 0.2        # brake per mph above target + margin
    max_dt_s: float = 0.5          # a longer gap (pause, reconnect) counts as this long

    throttle: float = field(default=0.0, init=False)
    braking: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        self.pi = PIController(self.kp, self.ki, self.throttle_min, self.throttle_max)

    @property
    def p_term(self) -> float:
        return self.pi.p

    @property
    def i_term(self) -> float:
        return self.pi.i

    def reset(self) -> None:
        self.pi.reset()
        self.throttle = 0.0
        self.braking = False

    def update(self, speed_mph: float, dt_s: float, freeze_integrator: bool = False) -> float:
        """One control step: the throttle command in [throttle_min, throttle_max]."""
        if not math.isfinite(speed_mph):
            raise ValueError(f"speed is not finite: {speed_mph!r}")
        dt_s = min(max(float(dt_s), 0.0), self.max_dt_s) if math.isfinite(dt_s) else 0.0
        error_mph = self.target_speed_mph - speed_mph
        overspeed_mph = -error_mph - self.brake_margin_mph
        self.braking = overspeed_mph > 0
        if self.braking:
            # Far above the target: brake, and keep the integrator from fighting it later.
            self.pi.i = min(self.pi.i, 0.0)
            out = min(self.pi.update(error_mph, dt_s, freeze_integrator=True), -self.brake_gain * overspeed_mph)
        else:
            out = self.pi.update(error_mph, dt_s, freeze_integrator=freeze_integrator)
        self.throttle = clip(out, self.throttle_min, self.throttle_max)
        return self.throttle


def clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
