"""Run statistics: the counts, timings and distances of answered frames that summary.json,
/status and the dashboard report come from here (the run's facts, such
as the model and the client, come from drive_server.snapshot; the built-in simulator's metrics
are merged into summary.json by drive_server.runlog.merge_simulator_metrics).

RunStats.add(record) takes each answered frame (a drive_server.runlog.FrameRecord). Readers take
a copy: snapshot() (live counters, for the status page or a dashboard) and summary() (the
numbers of summary.json). Both hold the lock only while copying, so a second greenlet or thread
may read while frames are added. StuckDetector says when the car stopped moving for good.

The one counter of answered frames: one RunStats per connection (its run) and one for the whole
server (the status page's totals), both fed by one call site, DriveServer._account, once per
answered frame. Everything else reads them: the run log numbers its rows and writes
summary.json from its run's RunStats, the frame path's lockstep clock reads the frames answered
so far (drive_server.pipeline.ConnectionState), /status and the dashboard read copies
(drive_server.snapshot).
"""
from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from models.core.vehicle import MPS_PER_MPH

log = logging.getLogger(__name__)

#: The car counts as stuck when it is slower than this ...
STUCK_SPEED_MPH = 0.5
#: ... for this long, while the throttle sent is at least STUCK_THROTTLE.
STUCK_AFTER_S = 5.0
STUCK_THROTTLE = 0.1
STAGES = ("decode", "preprocess", "inference")
RECENT_FRAMES = 1000


class StuckDetector:
    """Below STUCK_SPEED_MPH for STUCK_AFTER_S with throttle >= STUCK_THROTTLE: stuck since when
    the stall began (stuck_at_s, in the records' time_s)."""

    def __init__(self) -> None:
        self._slow_since_s: float | None = None
        self.stuck_at_s: float | None = None

    def add(self, time_s: float, speed_mph: float, throttle: float) -> bool:
        """Account one frame; True on the frame where the car is first found stuck."""
        if speed_mph < STUCK_SPEED_MPH and throttle >= STUCK_THROTTLE:
            if self._slow_since_s is None:
                self._slow_since_s = time_s
            elif self.stuck_at_s is None and time_s - self._slow_since_s >= STUCK_AFTER_S:
                self.stuck_at_s = self._slow_since_s
                return True
        else:
            self._slow_since_s = None
        return False


def percentiles(values_ms, decimals: int | None = 4) -> dict:
    """p50, p90, p99, max and mean (rounded to `decimals`; None: unrounded, for a caller that rounds
    them itself: rounding twice can move the last printed digit), None for each when there are no
    values."""
    if len(values_ms) == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    arr = np.asarray(values_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    out = {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(arr.max()), "mean": float(arr.mean())}
    return out if decimals is None else {k: round(v, decimals) for k, v in out.items()}


class RunStats:
    """Statistics of the frames answered in one run (or, with keep_all=False, by the whole server:
    counters and the recent latencies only, so memory stays bounded)."""

    def __init__(self, name: str = "", keep_all: bool = True):
        self.name = name
        self.keep_all = keep_all
        self._lock = threading.Lock()
        self.started_monotonic_s = time.monotonic()
        self.frames = 0
        self.steer_frames = 0
        self.manual_frames = 0
        self.errors = 0
        self.error_kinds: dict[str, int] = {}
        self.last_error = ""
        self.last_speed_mph: float | None = None
        self.last_steering: float | None = None
        self.last_throttle: float | None = None
        self.latencies_ms: list[float] = []
        self.recent_latency_ms: collections.deque = collections.deque(maxlen=RECENT_FRAMES)
        self.stage_ms: dict[str, list[float]] = {s: [] for s in STAGES}
        self.distance_m = 0.0
        self.max_speed_mph = 0.0
        self.first_time_s: float | None = None
        self.last_time_s: float | None = None
        self._last_moving_speed_mph: float | None = None
        self.stuck = StuckDetector()

    def add(self, rec) -> None:
        with self._lock:
            self.frames += 1
            if rec.event == "manual":
                self.manual_frames += 1
            else:
                self.steer_frames += 1
            if rec.error:
                self.errors += 1
                kind = rec.fault.name if rec.fault is not None else "error"     # drive_server.faults
                self.error_kinds[kind] = self.error_kinds.get(kind, 0) + 1
                self.last_error = rec.error
            self.last_speed_mph, self.last_steering, self.last_throttle = rec.speed_mph, rec.sent_steering, rec.sent_throttle
            if rec.latency_ms is not None:
                self.recent_latency_ms.append(rec.latency_ms)
                if self.keep_all:
                    self.latencies_ms.append(rec.latency_ms)
            if self.keep_all:
                for stage in STAGES:
                    value = getattr(rec, f"{stage}_ms")
                    if value is not None:
                        self.stage_ms[stage].append(value)
                self._add_motion(rec)

    def _add_motion(self, rec) -> None:
        t = rec.time_s
        if self.first_time_s is None:
            self.first_time_s = t
        speed = rec.speed_mph
        if speed is not None:
            if self._last_moving_speed_mph is not None and self.last_time_s is not None:
                self.distance_m += 0.5 * (speed + self._last_moving_speed_mph) * MPS_PER_MPH * max(0.0, t - self.last_time_s)
            self._last_moving_speed_mph = speed
            self.max_speed_mph = max(self.max_speed_mph, speed)
            if self.stuck.add(t, speed, rec.sent_throttle or 0.0):
                log.warning("run %s: car stuck (speed < %.1f mph for %.0f s with throttle)",
                            self.name, STUCK_SPEED_MPH, STUCK_AFTER_S)
        self.last_time_s = t

    @property
    def duration_s(self) -> float:
        if self.first_time_s is None or self.last_time_s is None:
            return 0.0
        return self.last_time_s - self.first_time_s

    def recent_latencies_ms(self, n: int = RECENT_FRAMES) -> list[float]:
        """The last n latencies (oldest first), a copy (the dashboard's sparkline)."""
        with self._lock:
            recent = list(self.recent_latency_ms)
        return recent[-n:] if n > 0 else []

    def _run_time_locked_s(self) -> float:
        """How long the car drove: to the stall when it got stuck, else the whole run (the lock held)."""
        if self.stuck.stuck_at_s is not None:
            return self.stuck.stuck_at_s - (self.first_time_s or 0.0)
        return self.duration_s

    def run_time_s(self) -> float:
        """How long the car drove: to the stall when it got stuck (summary.json's run_time_s)."""
        with self._lock:
            return self._run_time_locked_s()

    def snapshot(self) -> dict:
        """Live counters (the status page's keys), a consistent copy."""
        with self._lock:
            recent = list(self.recent_latency_ms)
            out = {
                "uptime_s": round(time.monotonic() - self.started_monotonic_s, 3),
                "telemetry_total": self.frames,
                "steer_replies": self.steer_frames,
                "manual_replies": self.manual_frames,
                "errors_total": self.errors,
                "last_error": self.last_error,
                "last_speed_mph": self.last_speed_mph,
                "last_steering": self.last_steering,
                "last_throttle": self.last_throttle,
            }
        p = percentiles(recent)
        out["latency_ms_p50_recent"], out["latency_ms_p99_recent"] = p["p50"], p["p99"]
        return out

    def summary(self, end_reason: str) -> dict:
        """The run's numbers for summary.json; run_time_s ends where the car got stuck, if it did."""
        with self._lock:
            duration_s = self.duration_s
            stuck_at_s = self.stuck.stuck_at_s
            latencies = list(self.latencies_ms)
            stages = {k: list(v) for k, v in self.stage_ms.items()}
            out = {
                "frames": self.frames,
                "steer_frames": self.steer_frames,
                "manual_frames": self.manual_frames,
                "errors": self.errors,
                "error_kinds": dict(self.error_kinds),
                "duration_s": round(duration_s, 4),
                "distance_m": round(self.distance_m, 3),
                "mean_speed_mph": round(self.distance_m / MPS_PER_MPH / duration_s, 4) if duration_s > 0 else 0.0,
                "max_speed_mph": round(self.max_speed_mph, 4),
            }
            run_time_s = self._run_time_locked_s()
        if stuck_at_s is not None:
            end_reason = (f"stuck: speed below {STUCK_SPEED_MPH} mph for {STUCK_AFTER_S:.0f} s "
                          "with throttle applied")
        out.update({
            "latency_ms": percentiles(latencies),
            "stage_ms_p50": {k: round(float(np.median(v)), 4) if v else None for k, v in stages.items()},
            "run_time_s": round(run_time_s, 4),
            "end_reason": end_reason,
            "stuck": stuck_at_s is not None,
        })
        return out
