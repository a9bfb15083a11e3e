"""One simulated world: a track, a car on it, its cameras and the run's metrics."""
from __future__ import annotations

import logging
from collections import deque

import numpy as np

from drive_server.sim import PHYSICS_DT_S
from drive_server.sim.car import Car
from drive_server.sim.conditions import Conditions
from drive_server.sim.metrics import INTERVENTION_CTE_M, RunMetrics
from drive_server.sim.profile import get_profile
from drive_server.sim.render import Renderer
from drive_server.sim.track import Track, get_track

log = logging.getLogger(__name__)

def resolve_track(track: str | Track | None = None, seed: int | None = None) -> Track:
    """A Track object from a name, a seed (procedural track) or nothing (the default track)."""
    if isinstance(track, Track):
        return track
    if track is None and seed is not None:
        return get_track(None, int(seed))
    return get_track(track)


class World:
    """Track + car + cameras. advance() runs physics and keeps the metrics and the end state.

    conditions: the harder conditions (drive_server.sim.conditions; all off by default). With
    latency_ms, a command given with command_for_frame() takes effect that much simulated time
    after the frame it answers, rounded to whole physics steps. The car and its cameras are the
    conditions' profile, else the track's (drive_server.sim.profile: 'unity' on unity_lake,
    'builtin' on the invented tracks)."""

    def __init__(self, track: str | Track | None = None, seed: int | None = None,
                 start_s_m: float = 0.0, start_speed_mph: float = 0.0, mode: str = "time-on-track",
                 conditions: Conditions = Conditions()):
        self.conditions = conditions
        self.track = resolve_track(track, seed)
        self.profile = get_profile(conditions.profile or self.track.profile)
        self.cameras = self.profile.cameras
        self.renderer = Renderer(self.track, look=conditions.look, cameras=self.cameras)
        self.look = self.renderer.look
        p = self.profile
        self.car = Car(grip_mps2=conditions.grip_mps2, slide_grip_fraction=conditions.slide_grip_fraction,
                       wheelbase_m=p.wheelbase_m, steer_tau_s=p.steer_tau_s, steer_rate_deg_s=p.steer_rate_deg_s)
        self._wheel_reach_m = p.wheel_reach_m
        self.latency_ms = float(conditions.latency_ms)
        self.latency_steps = int(round(self.latency_ms / 1000.0 / self.car.dt_s))
        self.mode = mode
        self.seed = seed
        self.reset(start_s_m, start_speed_mph)

    def reset(self, start_s_m: float = 0.0, start_speed_mph: float = 0.0, cte_m: float = 0.0,
              heading_error_rad: float = 0.0) -> None:
        x, y, h = self.track.pose_at(start_s_m, cte_m, heading_error_rad)
        self.car.reset(x, y, h, start_speed_mph)
        tp = self.track.locate(x, y)
        self.s_m = tp.s_m
        self.cte_m = tp.cte_m
        self.index = tp.index
        self.off_track = False
        self.time_s = 0.0
        self.step_count = 0                       # physics steps since reset
        self._pending: deque[tuple[int, float, float]] = deque()   # (due step, steering, throttle)
        self.metrics = RunMetrics(self.track.name, self.track.seed if self.seed is None else self.seed,
                                  mode=self.mode)

    # ------------------------------------------------------------------ physics
    def step_physics(self) -> None:
        """One physics step; updates cross-track error, progress, off-track and metrics."""
        pending = self._pending
        while pending and pending[0][0] <= self.step_count:
            _, steering, throttle = pending.popleft()
            self.car.command(steering, throttle)
        self.car.step()
        self.step_count += 1
        st = self.car.state
        s, cte, idx = self.track.locate_many(np.array([[st.x_m, st.y_m]]), self.index)
        s_new, self.cte_m, self.index = float(s[0]), float(cte[0]), int(idx[0])
        progress = self.track.progress_delta(self.s_m, s_new)
        self.s_m = s_new
        self.time_s += self.car.dt_s
        self.metrics.add_sample(self.car.dt_s, progress, self.cte_m, st.speed_mph, st.x_m, st.y_m,
                                self.track.length_m)
        if self.mode == "autonomy":
            if abs(self.cte_m) > INTERVENTION_CTE_M:
                self.metrics.intervention()
                x, y, h = self.track.pose_at(self.s_m)
                st.x_m, st.y_m, st.heading_rad = x, y, h
                self.cte_m = 0.0
            return
        if abs(self.cte_m) > self.track.half_width_m - self._wheel_reach_m:
            if self.track.is_off_track(st.x_m, st.y_m, st.heading_rad, self.index, self.profile.wheel_points_m):
                self.off_track = True
                self.metrics.off_track = True

    def command_for_frame(self, frame_step: int, steering: float, throttle: float) -> None:
        """A command answering the frame rendered at physics step frame_step: it takes effect
        latency_steps after that frame (at once if that time has passed)."""
        if not (np.isfinite(steering) and np.isfinite(throttle)):
            raise ValueError(f"non-finite command steering={steering} throttle={throttle}")
        due = int(frame_step) + self.latency_steps
        if due <= self.step_count and not self._pending:
            self.car.command(steering, throttle)
        else:
            self._pending.append((max(due, self.step_count), float(steering), float(throttle)))

    def advance(self, duration_s: float, stop_when_off: bool = True) -> int:
        """Run whole physics steps for duration_s (stops early once off track); returns steps."""
        n = max(0, int(round(duration_s / self.car.dt_s)))
        for i in range(n):
            self.step_physics()
            if stop_when_off and self.off_track:
                return i + 1
        return n

    # ------------------------------------------------------------------ sensors
    def heading_error_rad(self) -> float:
        return self.track.heading_error(self.car.state.heading_rad, self.index)

    def lap(self) -> int:
        return self.metrics.laps

    def frame_bgr(self, camera: str = "center") -> np.ndarray:
        st = self.car.state
        return self.renderer.render(st.x_m, st.y_m, st.heading_rad, camera)

    def frame_rgb(self, camera: str = "center") -> np.ndarray:
        return self.frame_bgr(camera)[:, :, ::-1].copy()

    def info(self) -> dict:
        st = self.car.state
        return {"speed_mph": st.speed_mph, "cte_m": self.cte_m, "lap": self.lap(),
                "off_track": self.off_track, "s_m": self.s_m, "time_s": self.time_s,
                "heading_error_rad": self.heading_error_rad(),
                "wheel_angle_deg": st.wheel_angle_deg, "distance_m": self.metrics.distance_m}


__all__ = ["World", "resolve_track", "PHYSICS_DT_S"]
