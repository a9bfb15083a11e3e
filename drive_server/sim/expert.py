"""The expert driver that produces training data: pure pursuit on the center line.

To teach a model to come back to the center (the classic weakness of imitation data that only
ever shows a perfect driver), the expert
- weaves gently: its pursuit target slides sideways by a slow random offset (up to ~0.7 m);
- recovers: every few seconds the car is displaced (cross-track up to +-2.2 m, heading up to
  +-10 degrees) and the expert's corrections back to the center are what gets recorded;
- varies its target speed around ~10 mph (default 8-13 mph, new value every few seconds).
Everything is drawn from one seeded generator, so a recording is reproducible.

Two options make it drive like the keyboard drivers of the public Unity recordings (off by
default; today's expert is unchanged, and its random draws are the same with or without them):
- line="wander": instead of the gentle weave, the pursuit target drifts slowly across the lane:
  an Ornstein-Uhlenbeck process with a standard deviation of `wander_std_m` (1.3 m) and a
  correlation time of `wander_tau_s` (5 s), clipped to +-`wander_max_m` (2.5 m, so the wheels
  stay on the 8 m road). Pure pursuit follows it with some lag, so the car's own offset has a
  standard deviation of about 0.9-1 m (measured over 300 s on the training tracks). line="centre": no weave at all (the car follows the centre line).
- keyboard=True: the command is a pulse train as Unity's Steering.cs makes it from a held key:
  while a key is held the steering ramps by 0.05 per 0.02 s step (towards +-1); on release it
  drops to 0. The expert holds the key whenever the time integral of (wanted - given) steering
  calls for it (a sigma-delta modulator), so the local mean of the pulses is the wanted steering.
The wander draws from its own generator (seeded from the same seed); the key presses are
deterministic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models.core.vehicle import MAX_STEER_ANGLE_DEG, MPS_PER_MPH, clamp_steering
from drive_server.sim.world import World


def pure_pursuit_steering(world: World, lookahead_m: float, lateral_offset_m: float = 0.0) -> float:
    """Normalized steering (-1..1, + = right) that steers toward the center line point
    lookahead_m ahead (shifted lateral_offset_m to the right)."""
    st = world.car.state
    x, y, _ = world.track.pose_at(world.s_m + lookahead_m, lateral_offset_m)
    dx, dy = x - st.x_m, y - st.y_m
    c, s = math.cos(st.heading_rad), math.sin(st.heading_rad)
    fwd = c * dx + s * dy
    left = -s * dx + c * dy
    ld = math.hypot(fwd, left)
    alpha = math.atan2(left, fwd)
    kappa = 2.0 * math.sin(alpha) / max(ld, 1e-3)
    delta_left_deg = math.degrees(math.atan(kappa * world.car.wheelbase_m))   # the profile's car
    return clamp_steering(-delta_left_deg / MAX_STEER_ANGLE_DEG)


@dataclass
class ExpertConfig:
    speed_min_mph: float = 8.0
    speed_max_mph: float = 13.0
    speed_change_s: float = 6.0
    weave_amp_m: float = 0.7
    weave_period_s: float = 7.0
    perturb_every_s: tuple[float, float] = (3.0, 7.0)
    perturb_cte_m: float = 2.2
    perturb_heading_deg: float = 10.0
    recover_s: float = 2.5          # after a perturbation: no weaving while it recovers
    wander_std_m: float = 1.3       # line="wander": std of the target line's offset from the centre
    wander_tau_s: float = 5.0       # its correlation time (slow drift)
    wander_max_m: float = 2.5       # clipped here: the wheels stay on the road


LINES = ("weave", "centre", "wander")
KEY_STEP_S = 0.02                   # Steering.cs: one FixedUpdate
KEY_RAMP_PER_STEP = 0.05            # steering gained per step while a key is held


class ExpertDriver:
    """Call act(world, dt_s) every control tick; returns (steering, throttle)."""

    def __init__(self, seed: int = 0, config: ExpertConfig | None = None, perturb: bool = True,
                 line: str = "weave", keyboard: bool = False):
        if line not in LINES:
            raise ValueError(f"line must be one of {', '.join(LINES)}, got {line!r}")
        self.cfg = config or ExpertConfig()
        self.rng = np.random.default_rng(seed)
        self.perturb = perturb
        self.line = line
        self.keyboard = keyboard
        self._rng_drive = np.random.default_rng((seed, 1))   # wander + keys: today's draws untouched
        self.wander_m = float(np.clip(self._rng_drive.normal(0.0, self.cfg.wander_std_m),
                                      -self.cfg.wander_max_m, self.cfg.wander_max_m))
        self.key_output = 0.0
        self._key_error = 0.0
        self.t_s = 0.0
        self.target_mph = self._draw_speed()
        self.next_speed_s = self.cfg.speed_change_s
        self.next_perturb_s = self._draw_perturb_gap()
        self.recovering_until_s = 0.0
        self.weave_phase = float(self.rng.uniform(0, 2 * math.pi))
        self.weave_amp_m = float(self.rng.uniform(0.0, self.cfg.weave_amp_m))

    def _draw_speed(self) -> float:
        return float(self.rng.uniform(self.cfg.speed_min_mph, self.cfg.speed_max_mph))

    def _draw_perturb_gap(self) -> float:
        lo, hi = self.cfg.perturb_every_s
        return self.t_s + float(self.rng.uniform(lo, hi))

    def maybe_perturb(self, world: World) -> bool:
        """Displace the car now and then (a recovery scenario). True when it did."""
        if not self.perturb or self.t_s < self.next_perturb_s:
            return False
        self.next_perturb_s = self._draw_perturb_gap()
        cte = float(self.rng.uniform(-self.cfg.perturb_cte_m, self.cfg.perturb_cte_m))
        # mostly heading away from the center (the dangerous case), sometimes toward it
        sign = -1.0 if cte > 0 else 1.0
        if self.rng.random() < 0.3:
            sign = -sign
        herr = math.radians(float(self.rng.uniform(0.0, self.cfg.perturb_heading_deg))) * sign
        speed = world.car.state.speed_mph
        wheel = world.car.state.wheel_angle_deg
        x, y, h = world.track.pose_at(world.s_m, cte, herr)
        st = world.car.state
        st.x_m, st.y_m, st.heading_rad = x, y, h
        st.wheel_angle_deg = wheel
        st.speed_mps = speed * MPS_PER_MPH
        tp = world.track.locate(x, y)
        world.cte_m, world.index, world.s_m = tp.cte_m, tp.index, tp.s_m
        self.recovering_until_s = self.t_s + self.cfg.recover_s
        return True

    def act(self, world: World, dt_s: float) -> tuple[float, float]:
        self.t_s += dt_s
        if self.t_s >= self.next_speed_s:
            self.target_mph = self._draw_speed()
            self.next_speed_s = self.t_s + self.cfg.speed_change_s
            self.weave_amp_m = float(self.rng.uniform(0.0, self.cfg.weave_amp_m))
        st = world.car.state
        v = st.speed_mps
        lookahead = max(5.0, 0.9 * v + 3.0)
        steering = pure_pursuit_steering(world, lookahead, self.target_offset_m(dt_s))
        if self.keyboard:
            steering = self.key_pulses(steering, dt_s)
        err = self.target_mph - st.speed_mph
        throttle = max(-1.0, min(1.0, 0.08 * self.target_mph / 10.0 + 0.25 * err))
        return steering, throttle

    def target_offset_m(self, dt_s: float) -> float:
        """Where the pursuit target sits across the road now (m, + = right of the centre)."""
        if self.line == "wander":
            # exact OU update over dt_s; it drifts on during recoveries too (a driver's own line)
            c = self.cfg
            a = math.exp(-dt_s / c.wander_tau_s)
            self.wander_m = a * self.wander_m + c.wander_std_m * math.sqrt(1 - a * a) * float(
                self._rng_drive.standard_normal())
            self.wander_m = max(-c.wander_max_m, min(c.wander_max_m, self.wander_m))
            return 0.0 if self.t_s < self.recovering_until_s else self.wander_m
        if self.line == "centre" or self.t_s < self.recovering_until_s:
            return 0.0
        return self.weave_amp_m * math.sin(2 * math.pi * self.t_s / self.cfg.weave_period_s + self.weave_phase)

    def key_pulses(self, wanted: float, dt_s: float) -> float:
        """The keyboard's steering over the next dt_s for a wanted steering (Steering.cs: ramps
        while a key is held, drops to 0 on release); returns the value at the end of dt_s."""
        n = max(1, math.ceil(dt_s / KEY_STEP_S - 1e-9))
        h = dt_s / n                                  # sub-steps no longer than Steering.cs's
        ramp = KEY_RAMP_PER_STEP * h / KEY_STEP_S
        for _ in range(n):
            self._key_error += (wanted - self.key_output) * h
            direction = 0.0
            if abs(wanted) > 1e-3 and self._key_error * wanted > 0:
                direction = 1.0 if wanted > 0 else -1.0
            if direction == 0.0 or self.key_output * direction < 0:
                self.key_output = 0.0                     # released (or the other key): back to 0
            if direction:
                self.key_output = clamp_steering(self.key_output + direction * ramp)
        return self.key_output
