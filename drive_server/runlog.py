"""Per-connection run logs: runs/<timestamp>-<n>/telemetry.csv + summary.json (+ frames/).

Each row is formatted completely and written with one write() followed by flush(), so a crash
or a signal never leaves half a row. summary.json is written atomically (temp file + rename)
when the connection ends or the server stops. The numbers of the summary come from the run's
drive_server.stats.RunStats; the run log only writes.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import logging
import math
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from drive_server.stats import RunStats

log = logging.getLogger(__name__)

CSV_COLUMNS = (
    "frame", "time_s", "event", "speed_mph", "telemetry_steering_deg", "telemetry_throttle",
    "predicted_steering", "sent_steering", "sent_throttle", "p_term", "i_term",
    "latency_ms", "decode_ms", "preprocess_ms", "inference_ms", "frame_file", "error",
)

#: The built-in simulator's metrics that go into summary.json, and under which key (keys not
#: listed are left out). The server's own numbers keep their keys: `distance_m` is the distance
#: integrated from the telemetry's speed, the simulator's distance along the track is
#: `track_distance_m`; `frames` are the telemetries answered, `telemetry_sent` the simulator's.
#: `run_time_s` and `end_reason` become the simulator's (time on track, why the run ended): the
#: simulator knows when a wheel left the road, the server only sees the connection end.
SIMULATOR_SUMMARY_KEYS = {
    "run_time_s": "run_time_s", "end_reason": "end_reason", "off_track": "off_track", "laps": "laps",
    "mean_abs_cte_m": "mean_abs_cte_m", "max_abs_cte_m": "max_abs_cte_m", "autonomy_pct": "autonomy_pct",
    "interventions": "interventions", "metrics_mode": "metrics_mode", "track": "track", "seed": "seed",
    "track_length_m": "track_length_m", "distance_m": "track_distance_m", "frames": "telemetry_sent",
    "replies": "replies", "clock": "clock", "duration_s": "sim_duration_s", "wall_time_s": "sim_wall_time_s",
    "actuation_latency_ms": "actuation_latency_ms", "look": "look", "grip_mps2": "grip_mps2",
    "slide_grip_fraction": "slide_grip_fraction", "sliding_s": "sliding_s", "png": "png", "video": "video",
}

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
    """The log of one connection. add() one FrameRecord per answered telemetry; close() once.

    stats: the run's RunStats, which add() feeds and close() summarizes (a new one by default).
    """

    def __init__(self, log_dir: str | Path, record_frames: bool = False, meta: dict | None = None,
                 stats: RunStats | None = None):
        self.dir = new_run_dir(log_dir)
        self.record_frames = record_frames
        self.meta = dict(meta or {})
        self.stats = stats if stats is not None else RunStats()
        self.stats.name = self.dir.name
        self.started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
        if record_frames:
            (self.dir / "frames").mkdir()
        self._csv = open(self.dir / "telemetry.csv", "w", newline="", encoding="utf-8")
        self._buf = io.StringIO()
        self._writer = csv.writer(self._buf, lineterminator="\n")
        self._write_row(CSV_COLUMNS)
        self.rows = 0
        self.closed = False
        self.summary: dict | None = None

    def _write_row(self, row) -> None:
        self._buf.seek(0)
        self._buf.truncate()
        self._writer.writerow(row)
        self._csv.write(self._buf.getvalue())   # one complete line per write
        self._csv.flush()

    def add(self, rec: FrameRecord) -> None:
        """Count rec in the run's stats, then write its row (and its JPEG with record_frames)."""
        if self.closed:
            return
        self.stats.add(rec)
        self.rows += 1
        frame_file = ""
        if self.record_frames and rec.jpeg:
            frame_file = f"frames/{self.rows:06d}.jpg"
            (self.dir / frame_file).write_bytes(rec.jpeg)
        self._write_row([self.rows, _fmt(rec.time_s), rec.event] + [
            _fmt(getattr(rec, name)) for name in CSV_COLUMNS[3:-2]] + [frame_file, rec.error])

    def close(self, end_reason: str = "disconnected", extra: dict | None = None) -> dict:
        """Close the CSV and write summary.json. Idempotent: later calls return the summary."""
        if self.closed:
            return self.summary or {}
        self.closed = True
        self._csv.close()
        summary = {"run_dir": str(self.dir), "started_at": self.started_at}
        summary.update(self.stats.summary(end_reason))
        summary["record_frames"] = self.record_frames
        summary.update(self.meta)
        if extra:
            summary.update(extra)
        write_summary(self.dir, summary)
        self.summary = summary
        return summary


def strict_json_data(value):
    """value with every non-finite float (NaN, Infinity) replaced by None, so that it can be
    written as strict JSON (json.dump(..., allow_nan=False) never raises on it)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json_data(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json_data(v) for v in value]
    return value


def write_summary(run_dir: str | Path, summary: dict) -> Path:
    """summary.json, atomically, strict JSON (a non-finite number is written as null)."""
    path = Path(run_dir) / "summary.json"
    tmp = path.with_name("summary.json.tmp")
    data = strict_json_data(summary)
    if data != summary:
        log.warning("%s: non-finite numbers in the summary written as null", run_dir)
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=False, allow_nan=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return path


def merge_simulator_metrics(run_dir: str | Path, metrics: dict) -> dict:
    """Merge the built-in simulator's metrics into summary.json under SIMULATOR_SUMMARY_KEYS;
    returns the merged summary."""
    path = Path(run_dir) / "summary.json"
    summary = json.loads(path.read_text(encoding="utf-8"))
    for key, value in metrics.items():
        if key in SIMULATOR_SUMMARY_KEYS:
            summary[SIMULATOR_SUMMARY_KEYS[key]] = value
        else:
            log.debug("simulator metric %r not merged into the summary", key)
    write_summary(run_dir, summary)
    return summary


def read_rows(run_dir: str | Path) -> list[dict]:
    """telemetry.csv rows as dicts of strings (for replay and tests)."""
    with open(Path(run_dir) / "telemetry.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
