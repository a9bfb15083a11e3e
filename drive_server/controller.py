"""PI speed controller, in the style of openpilot's common/pid.py.

No clock inside: the caller passes dt_s with every update (a fixed step in lockstep simulation,
the measured time between telemetry frames otherwise). The output is limited to
[throttle_min, throttle_max]; the integrator is frozen while the output saturates in the
direction of the error (anti-windup); reset() clears it (call it on every new connection);
the P and I terms of the last step are kept for the run log.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class SpeedController:
    target_speed_mph: float = 10.0
    kp: float = 0.1                # throttle per mph of error
    ki: float = 0.04               # throttle per (mph * s) of integrated error (Udacity drive.py: 0.002 per frame at ~20 Hz)
    throttle_min: float = -1.0     # negative = brake
    throttle_max: float = 1.0
    brake_margin_mph: float = 3.0  # brake (throttle <= 0) when faster than target + margin
    brake_gain: float = 0.2        # brake per mph above target + margin
    max_dt_s: float = 0.5          # a longer gap (pause, reconnect) counts as this long

    p_term: float = field(default=0.0, init=False)
    i_term: float = field(default=0.0, init=False)
    throttle: float = field(default=0.0, init=False)
    braking: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if not self.throttle_min <= 0.0 <= self.throttle_max:
            raise ValueError("need throttle_min <= 0 <= throttle_max")
        if self.kp < 0 or self.ki < 0:
            raise ValueError("gains must be >= 0")

    def reset(self) -> None:
        self.p_term = 0.0
        self.i_term = 0.0
        self.throttle = 0.0
        self.braking = False

    def update(self, speed_mph: float, dt_s: float) -> float:
        """One control step: the throttle command in [throttle_min, throttle_max]."""
        if not math.isfinite(speed_mph):
            raise ValueError(f"speed is not finite: {speed_mph!r}")
        dt_s = min(max(float(dt_s), 0.0), self.max_dt_s) if math.isfinite(dt_s) else 0.0
        error_mph = self.target_speed_mph - speed_mph
        self.p_term = self.kp * error_mph
        overspeed_mph = -error_mph - self.brake_margin_mph
        if overspeed_mph > 0:
            # Far above the target: brake, and keep the integrator from fighting it later.
            self.braking = True
            self.i_term = min(self.i_term, 0.0)
            out = min(self.p_term + self.i_term, -self.brake_gain * overspeed_mph)
            self.throttle = _clip(out, self.throttle_min, self.throttle_max)
            return self.throttle
        self.braking = False
        i_next = self.i_term + self.ki * error_mph * dt_s
        out = self.p_term + i_next
        # Anti-windup: take the new integrator value only if it does not push the output
        # further into a limit it is already at.
        if (out > self.throttle_max and error_mph > 0) or (out < self.throttle_min and error_mph < 0):
            out = self.p_term + self.i_term
        else:
            self.i_term = _clip(i_next, self.throttle_min, self.throttle_max)
        self.throttle = _clip(out, self.throttle_min, self.throttle_max)
        return self.throttle


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
