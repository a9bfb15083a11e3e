"""Per-connection run logs: runs/<timestamp>-<n>/telemetry.csv + summary.json (+ frames/).

Each row is formatted completely and written with one write() followed by flush(), so a crash
or a signal never leaves half a row. summary.json is written atomically (temp file + rename)
when the connection ends or the server stops.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MPH_TO_M_PER_S = 0.44704

CSV_COLUMNS = (
    "frame", "time_s", "event", "speed_mph", "telemetry_steering_deg", "telemetry_throttle",
    "predicted_steering", "sent_steering", "sent_throttle", "p_term", "i_term",
    "latency_ms", "decode_ms", "preprocess_ms", "inference_ms", "frame_file", "error",
)

#: The car counts as stuck when it is slower than this ...
STUCK_SPEED_MPH = 0.5
#: ... for this long, while the throttle sent is at least STUCK_THROTTLE.
STUCK_AFTER_S = 5.0
STUCK_THROTTLE = 0.1

_counter = itertools.count(1)


@dataclass
class FrameRecord:
    """One answered telemetry. Fields that could not be read are None."""
    time_s: float
    event: str                            # 'steer' or 'manual'
    speed_mph: float | None = None
    telemetry_steering_deg: float | None = None
    telemetry_throttle: float | None = None
    predicted_steering: float | None = None
    sent_steering: float | None = None
    sent_throttle: float | None = None
    p_term: float | None = None
    i_term: float | None = None
    latency_ms: float | None = None
    decode_ms: float | None = None
    preprocess_ms: float | None = None
    inference_ms: float | None = None
    error: str = ""
    jpeg: bytes | None = None             # kept as frames/NNNNNN.jpg with --record-frames


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def new_run_dir(log_dir: str | Path) -> Path:
    """A fresh, unique folder log_dir/<YYYYmmdd-HHMMSS>-<n>."""
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    while True:
        path = log_dir / f"{stamp}-{next(_counter)}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue


class RunLog:
    """The log of one connection. add() one FrameRecord per answered telemetry; close() once."""

    def __init__(self, log_dir: str | Path, record_frames: bool = False, meta: dict | None = None):
        self.dir = new_run_dir(log_dir)
        self.record_frames = record_frames
        self.meta = dict(meta or {})
        self.started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.started_monotonic_s = time.monotonic()
        if record_frames:
            (self.dir / "frames").mkdir()
        self._csv = open(self.dir / "telemetry.csv", "w", newline="", encoding="utf-8")
        self._buf = io.StringIO()
        self._writer = csv.writer(self._buf, lineterminator="\n")
        self._write_row(CSV_COLUMNS)
        self.closed = False
        self.summary: dict | None = None
        # running statistics
        self.frames = 0
        self.steer_frames = 0
        self.manual_frames = 0
        self.errors = 0
        self.error_kinds: dict[str, int] = {}
        self.latencies_ms: list[float] = []
        self.stage_ms: dict[str, list[float]] = {"decode": [], "preprocess": [], "inference": []}
        self.distance_m = 0.0
        self.max_speed_mph = 0.0
        self.first_time_s: float | None = None
        self.last_time_s: float | None = None
        self._last_speed_mph: float | None = None
        self._slow_since_s: float | None = None
        self.stuck_at_s: float | None = None

    def _write_row(self, row) -> None:
        self._buf.seek(0)
        self._buf.truncate()
        self._writer.writerow(row)
        self._csv.write(self._buf.getvalue())   # one complete line per write
        self._csv.flush()

    def add(self, rec: FrameRecord) -> None:
        if self.closed:
            return
        self.frames += 1
        frame_file = ""
        if self.record_frames and rec.jpeg:
            frame_file = f"frames/{self.frames:06d}.jpg"
            (self.dir / frame_file).write_bytes(rec.jpeg)
        self._write_row([self.frames, _fmt(rec.time_s), rec.event] + [
            _fmt(getattr(rec, name)) for name in CSV_COLUMNS[3:-2]] + [frame_file, rec.error])
        if rec.event == "manual":
            self.manual_frames += 1
        else:
            self.steer_frames += 1
        if rec.error:
            self.errors += 1
            kind = rec.error.split(":", 1)[0]
            self.error_kinds[kind] = self.error_kinds.get(kind, 0) + 1
        if rec.latency_ms is not None:
            self.latencies_ms.append(rec.latency_ms)
        for stage in self.stage_ms:
            value = getattr(rec, f"{stage}_ms")
            if value is not None:
                self.stage_ms[stage].append(value)
        self._track_motion(rec)

    def _track_motion(self, rec: FrameRecord) -> None:
        t = rec.time_s
        if self.first_time_s is None:
            self.first_time_s = t
        speed = rec.speed_mph
        if speed is not None:
            if self._last_speed_mph is not None and self.last_time_s is not None:
                dt_s = max(0.0, t - self.last_time_s)
                self.distance_m += 0.5 * (speed + self._last_speed_mph) * MPH_TO_M_PER_S * dt_s
            self._last_speed_mph = speed
            self.max_speed_mph = max(self.max_speed_mph, speed)
            throttle = rec.sent_throttle or 0.0
            if speed < STUCK_SPEED_MPH and throttle >= STUCK_THROTTLE:
                if self._slow_since_s is None:
                    self._slow_since_s = t
                elif self.stuck_at_s is None and t - self._slow_since_s >= STUCK_AFTER_S:
                    self.stuck_at_s = self._slow_since_s
                    log.warning("run %s: car stuck (speed < %.1f mph for %.0f s with throttle)",
                                self.dir.name, STUCK_SPEED_MPH, STUCK_AFTER_S)
            else:
                self._slow_since_s = None
        self.last_time_s = t

    @property
    def duration_s(self) -> float:
        if self.first_time_s is None or self.last_time_s is None:
            return 0.0
        return self.last_time_s - self.first_time_s

    def close(self, end_reason: str = "disconnected", extra: dict | None = None) -> dict:
        """Close the CSV and write summary.json. Idempotent: later calls return the summary."""
        if self.closed:
            return self.summary or {}
        self.closed = True
        self._csv.close()
        duration_s = self.duration_s
        if self.stuck_at_s is not None:
            run_time_s = self.stuck_at_s - (self.first_time_s or 0.0)
            end_reason = (f"stuck: speed below {STUCK_SPEED_MPH} mph for {STUCK_AFTER_S:.0f} s "
                          "with throttle applied")
        else:
            run_time_s = duration_s
        summary = {
            "run_dir": str(self.dir),
            "started_at": self.started_at,
            "frames": self.frames,
            "steer_frames": self.steer_frames,
            "manual_frames": self.manual_frames,
            "errors": self.errors,
            "error_kinds": self.error_kinds,
            "duration_s": round(duration_s, 4),
            "distance_m": round(self.distance_m, 3),
            "mean_speed_mph": round(self.distance_m / MPH_TO_M_PER_S / duration_s, 4) if duration_s > 0 else 0.0,
            "max_speed_mph": round(self.max_speed_mph, 4),
            "latency_ms": percentiles(self.latencies_ms),
            "stage_ms_p50": {k: round(float(np.median(v)), 4) if v else None for k, v in self.stage_ms.items()},
            "run_time_s": round(run_time_s, 4),
            "end_reason": end_reason,
            "stuck": self.stuck_at_s is not None,
            "record_frames": self.record_frames,
        }
        summary.update(self.meta)
        if extra:
            summary.update(extra)
        write_summary(self.dir, summary)
        self.summary = summary
        return summary


def percentiles(values_ms: list[float]) -> dict:
    if not values_ms:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    arr = np.asarray(values_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    return {"p50": round(float(p50), 4), "p90": round(float(p90), 4), "p99": round(float(p99), 4),
            "max": round(float(arr.max()), 4), "mean": round(float(arr.mean()), 4)}


def write_summary(run_dir: str | Path, summary: dict) -> Path:
    path = Path(run_dir) / "summary.json"
    tmp = path.with_name("summary.json.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=2, sort_keys=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return path


def merge_summary(run_dir: str | Path, metrics: dict) -> dict:
    """Merge another component's metrics (the built-in simulator's) into summary.json.

    Keys that both define keep the server's value as server_<key>.
    """
    path = Path(run_dir) / "summary.json"
    summary = json.loads(path.read_text(encoding="utf-8"))
    for key, value in metrics.items():
        if key in summary and summary[key] != value and not key.startswith("server_"):
            summary[f"server_{key}"] = summary[key]
        summary[key] = value
    write_summary(run_dir, summary)
    return summary


def read_rows(run_dir: str | Path) -> list[dict]:
    """telemetry.csv rows as dicts of strings (for replay and tests)."""
    with open(Path(run_dir) / "telemetry.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
