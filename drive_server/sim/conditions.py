"""The built-in simulator's optional harder conditions, as one value (all off by default).

    Conditions(latency_ms=150, look="dusk", grip_mps2=6.0)

- latency_ms (lockstep clock only): a command takes effect that much simulated time after the
  frame it answers (rounded to 0.01 s physics steps), as in Unity, where physics runs on while
  the server thinks. Lockstep with two request chains already has 50 ms (one reply step) of it.
- look: 'default' | 'overcast' | 'dusk' | 'desert' (drive_server.sim.looks): other colours and
  lighting, never other geometry.
- grip_mps2: the lateral grip limit (default 9 m/s^2); beyond it the car understeers, runs wide.
- slide_grip_fraction: the grip left while sliding (default 1: no slide; see drive_server.sim.car).
- profile: the car and cameras, 'builtin' | 'unity' (drive_server.sim.profile); default None:
  the track's own (unity on unity_lake, builtin on the invented tracks).

The same value travels from the command line (add_arguments / from_args) through the session to
the World and its Car, and comes back in the run's metrics (as_metrics / from_metrics).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drive_server.sim.car import MAX_LATERAL_ACCEL_MPS2, SLIDE_GRIP_FRACTION


@dataclass(frozen=True)
class Conditions:
    latency_ms: float = 0.0
    look: str = "default"
    grip_mps2: float = MAX_LATERAL_ACCEL_MPS2
    slide_grip_fraction: float = SLIDE_GRIP_FRACTION
    profile: str | None = None

    def __post_init__(self) -> None:
        if self.profile not in (None, "builtin", "unity"):
            raise ValueError(f"profile must be 'builtin' or 'unity', got {self.profile!r}")
        if not (self.latency_ms >= 0 and math.isfinite(self.latency_ms)):
            raise ValueError(f"latency_ms must be >= 0, got {self.latency_ms}")
        if not (self.grip_mps2 > 0 and math.isfinite(self.grip_mps2)):
            raise ValueError(f"grip_mps2 must be positive, got {self.grip_mps2}")
        if not 0 < self.slide_grip_fraction <= 1:
            raise ValueError(f"slide_grip_fraction must be in (0, 1], got {self.slide_grip_fraction}")

    @staticmethod
    def add_arguments(parser) -> None:
        """--latency-ms, --look, --grip, --slide-grip, --car-profile (python -m drive_server and
        drive_server.sim)."""
        from drive_server.sim.looks import LOOKS
        parser.add_argument("--latency-ms", type=float, default=0.0, metavar="MS",
                            help="lockstep: a command takes effect MS of simulated time after its frame (default 0)")
        parser.add_argument("--look", default="default", choices=sorted(LOOKS),
                            help="colours and lighting of the world (default: the training look)")
        parser.add_argument("--grip", type=float, default=MAX_LATERAL_ACCEL_MPS2, metavar="MPS2",
                            help=f"lateral grip limit, m/s^2 (default {MAX_LATERAL_ACCEL_MPS2:g}); beyond it the car runs wide")
        parser.add_argument("--slide-grip", type=float, default=SLIDE_GRIP_FRACTION, metavar="F",
                            help="fraction of the grip left while sliding (default 1: no slide)")
        parser.add_argument("--car-profile", default=None, choices=["builtin", "unity"],
                            help="car and cameras (default: the track's: unity on unity_lake, builtin elsewhere)")

    @classmethod
    def from_args(cls, args) -> "Conditions":
        return cls(latency_ms=args.latency_ms, look=args.look, grip_mps2=args.grip,
                   slide_grip_fraction=args.slide_grip, profile=getattr(args, "car_profile", None))

    def as_metrics(self) -> dict:
        """The keys a run's metrics (and summary.json) carry."""
        return {"actuation_latency_ms": self.latency_ms, "look": self.look, "grip_mps2": self.grip_mps2,
                "slide_grip_fraction": self.slide_grip_fraction, "car_profile": self.profile}

    @classmethod
    def from_metrics(cls, metrics: dict) -> "Conditions":
        """The conditions of a finished run, from its metrics or summary.json (defaults for the
        keys it lacks, e.g. a run made before the conditions existed)."""
        d = cls()
        get = lambda key, default: default if metrics.get(key) is None else metrics[key]  # noqa: E731
        return cls(latency_ms=float(get("actuation_latency_ms", d.latency_ms)), look=str(get("look", d.look)),
                   grip_mps2=float(get("grip_mps2", d.grip_mps2)),
                   slide_grip_fraction=float(get("slide_grip_fraction", d.slide_grip_fraction)),
                   profile=get("car_profile", d.profile))
