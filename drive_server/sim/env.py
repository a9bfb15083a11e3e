"""A Gymnasium-style environment of the built-in simulator (Gymnasium itself is optional).

    env = SimEnv(track="lake")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step((steering, throttle))

- action: (steering -1..1, + = right; throttle -1..1, negative = brake), as the drive server sends;
- observation: the center camera, RGB uint8 (160, 320, 3);
- reward: metres of progress along the track in this step;
- terminated: a wheel left the asphalt; truncated: max_duration_s of simulated time reached;
- info: speed_mph, cte_m (+ = right of center), lap, off_track, s_m, time_s, heading_error_rad,
  wheel_angle_deg, distance_m.
Each step advances the world LOCKSTEP_DT_S (0.05 s), like one lockstep reply.
When gymnasium is installed, SimEnv is also a gymnasium.Env with matching spaces.
"""
from __future__ import annotations

import numpy as np

from drive_server.sim import LOCKSTEP_DT_S
from drive_server.sim.conditions import Conditions
from drive_server.sim.world import World
from models.core.vehicle import FRAME_HEIGHT, FRAME_WIDTH

try:  # optional
    import gymnasium as _gym
    from gymnasium import spaces as _spaces
    _Base = _gym.Env
except ImportError:  # gymnasium is optional: plain object base
    _gym = None
    _spaces = None
    _Base = object


class SimEnv(_Base):
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / LOCKSTEP_DT_S))}

    def __init__(self, track: str | None = None, seed: int | None = None,
                 max_duration_s: float = 150.0, dt_s: float = LOCKSTEP_DT_S,
                 start_speed_mph: float = 0.0, random_start: bool = False, camera: str = "center",
                 conditions: Conditions = Conditions()):
        # conditions: the optional harder conditions (drive_server.sim.conditions); default: off
        self.world = World(track, seed=seed, conditions=conditions)
        self.max_duration_s = float(max_duration_s)
        self.dt_s = float(dt_s)
        self.start_speed_mph = float(start_speed_mph)
        self.random_start = random_start
        self.camera = camera
        self._rng = np.random.default_rng(seed)
        if _spaces is not None:
            self.action_space = _spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)
            self.observation_space = _spaces.Box(low=0, high=255, shape=(FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        start = float(options.get("start_s_m", self._rng.uniform(0, self.world.track.length_m)
                                  if self.random_start else 0.0))
        self.world.reset(start, self.start_speed_mph, cte_m=float(options.get("cte_m", 0.0)),
                         heading_error_rad=float(options.get("heading_error_rad", 0.0)))
        return self.world.frame_rgb(self.camera), self.world.info()

    def step(self, action):
        steering, throttle = float(action[0]), float(action[1])
        # answers the frame returned last (rendered at the current step); with latency_ms it
        # reaches the car that much simulated time later
        self.world.command_for_frame(self.world.step_count, steering, throttle)
        d0 = self.world.metrics.distance_m
        self.world.advance(self.dt_s)
        reward = self.world.metrics.distance_m - d0
        terminated = bool(self.world.off_track)
        truncated = bool(not terminated and self.world.time_s >= self.max_duration_s - 1e-9)
        return self.world.frame_rgb(self.camera), float(reward), terminated, truncated, self.world.info()

    def render(self):
        return self.world.frame_rgb(self.camera)

    def metrics(self) -> dict:
        return self.world.metrics.summary()

    def close(self) -> None:
        pass
