"""Run metrics: time on track (the paper's headline number) and NVIDIA's autonomy score.

Mode "time-on-track" (default): the run ends when a wheel leaves the asphalt; run_time_s is the
simulated time until then. autonomy_pct is still reported, counting every excursion of more than
1 m from the center as one intervention (without resetting the car).
Mode "autonomy": NVIDIA's score, (1 - interventions * 6 s / elapsed) * 100, where an
intervention happens whenever the car is more than 1 m from the center; the car is then put
back on the center line (same arc length, road heading, same speed) and the run goes on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

# The score and the 1 m rule have their one home in models.evaluation.autonomy (re-exported here).
from models.evaluation.autonomy import INTERVENTION_OFFSET_M as INTERVENTION_CTE_M, INTERVENTION_PENALTY_S, autonomy_pct  # noqa: F401

MODES = ("time-on-track", "autonomy")


@dataclass
class RunMetrics:
    track: str
    seed: int | None
    mode: str = "time-on-track"
    run_time_s: float = 0.0
    distance_m: float = 0.0
    laps: int = 0
    off_track: bool = False
    interventions: int = 0
    _abs_cte_sum: float = 0.0
    _speed_sum_mph: float = 0.0
    _samples: int = 0
    max_abs_cte_m: float = 0.0
    _outside: bool = False
    path: list[tuple[float, float, float]] = field(default_factory=list)   # (x, y, cte) per sample

    def add_sample(self, dt_s: float, progress_m: float, cte_m: float, speed_mph: float,
                   x_m: float, y_m: float, track_length_m: float) -> None:
        """Account one physics step of dt_s that moved progress_m along the track."""
        self.run_time_s += dt_s
        self.distance_m += progress_m
        self.laps = max(self.laps, int(math.floor(self.distance_m / track_length_m)))
        a = abs(cte_m)
        self._abs_cte_sum += a
        self._speed_sum_mph += speed_mph
        self._samples += 1
        self.max_abs_cte_m = max(self.max_abs_cte_m, a)
        outside = a > INTERVENTION_CTE_M
        if outside and not self._outside and self.mode == "time-on-track":
            self.interventions += 1
        self._outside = outside
        if self._samples % 5 == 1:
            self.path.append((x_m, y_m, cte_m))

    def intervention(self) -> None:
        """Autonomy mode: the car was put back on the center line."""
        self.interventions += 1
        self._outside = False

    @property
    def mean_abs_cte_m(self) -> float:
        return self._abs_cte_sum / self._samples if self._samples else 0.0

    @property
    def mean_speed_mph(self) -> float:
        return self._speed_sum_mph / self._samples if self._samples else 0.0

    def summary(self) -> dict:
        return {
            "run_time_s": round(self.run_time_s, 3),
            "off_track": bool(self.off_track),
            "laps": int(self.laps),
            "mean_abs_cte_m": round(self.mean_abs_cte_m, 4),
            "max_abs_cte_m": round(self.max_abs_cte_m, 4),
            "distance_m": round(self.distance_m, 2),
            "mean_speed_mph": round(self.mean_speed_mph, 3),
            "autonomy_pct": round(autonomy_pct(self.interventions, self.run_time_s), 2),
            "interventions": int(self.interventions),
            "metrics_mode": self.mode,
            "track": self.track,
            "seed": self.seed,
        }
