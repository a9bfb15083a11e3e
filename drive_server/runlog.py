"""Per-connection run logs: runs/<timestamp>-<n>/telemetry.csv + summary.json (+ frames/).

Each row is formatted completely and written with one write call at the end of the last whole
row, so a crash, a signal or a full disk never leaves half a row (a short write is cut back).
A disk that refuses writes is a fault, counted and retried, never the end of the log (RunLog).
summary.json is written atomically (temp file + rename) when the connection ends or the server
stops. The run log only writes: the caller counts each frame in the run's
drive_server.stats.RunStats first, and the rows' numbers and the summary's come from there.
"""
from __future__ import annotations

import collections
import csv
import errno
import io
import itertools
import json
import logging
import math
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from drive_server.faults import FaultKind
from drive_server.reporting.rundata import read_rows  # noqa: F401  (re-exported: the one reader of telemetry.csv)
from drive_server.stats import RunStats

log = logging.getLogger(__name__)

CSV_COLUMNS = (
    "frame", "time_s", "event", "speed_mph", "telemetry_steering_deg", "telemetry_throttle",
    "predicted_steering", "sent_steering", "sent_throttle", "p_term", "i_term",
    "latency_ms", "decode_ms", "preprocess_ms", "inference_ms", "frame_file", "error", "fault",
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
    "car_profile": "car_profile",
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
    error: str = ""                       # the message users see (FaultKind.template)
    fault: FaultKind | None = None      # drive_server.faults: its kind (the `fault` column)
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


#: Rows kept in memory while the disk refuses them, retried at the next frames (~200 bytes each:
#: ~4 MB, 17 minutes at 20 frames/s); beyond, the oldest are dropped and counted (rows_lost).
MAX_PENDING_ROWS = 20_000
#: Held in the run folder while the run lasts and freed at close, so that summary.json can be
#: written even when the disk filled up meanwhile (a summary is ~2 KB). A run log opens only
#: when this and its header fit: every run folder gets its summary.json.
SUMMARY_RESERVE_BYTES = 16 * 1024
RESERVE_NAME = ".summary-reserve"


class RunLog:
    """The log of one connection. write() one FrameRecord per answered telemetry; close() once.

    stats: the run's RunStats, which the caller feeds (stats.add(rec) before write(rec)): a row's
    `frame` number is stats.frames, and close() summarizes it. The run log counts no frame itself.
    on_fault(message): called for each write the disk refused (the server counts them for /status).

    When the disk misbehaves (full, unwritable for a moment) the log degrades instead of giving up:
    every frame is still counted in stats, the CSV only ever ends at a row boundary (one write
    call per row at the file's known end; a short write is cut back), a refused row waits in
    memory and is written when the disk takes it again, a frame whose JPEG cannot be saved gets
    an empty frame_file (never a torn .jpg), and close() writes summary.json from the counters.
    Opening raises OSError and leaves no folder behind when the folder cannot be set up.
    """

    def __init__(self, log_dir: str | Path, stats: RunStats, *, record_frames: bool = False,
                 meta: dict | None = None, on_fault=None):
        self.dir = new_run_dir(log_dir)
        self.record_frames = record_frames
        self.meta = dict(meta or {})
        self.stats = stats
        self.stats.name = self.dir.name
        self.on_fault = on_fault
        self.started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.rows_written = 0
        self.rows_lost = 0              # dropped beyond MAX_PENDING_ROWS
        self.frames_not_saved = 0       # --record-frames JPEGs the disk refused
        self.faults = 0
        self.last_fault = ""
        self.closed = False
        self.summary: dict | None = None
        self._pending: collections.deque[bytes] = collections.deque()
        self._size = 0                  # bytes of whole rows in telemetry.csv
        self._fd = -1
        self._buf = io.StringIO()
        self._writer = csv.writer(self._buf, lineterminator="\n")
        try:
            if record_frames:
                (self.dir / "frames").mkdir()
            self._reserve = self.dir / RESERVE_NAME
            _write_file(self._reserve, b"\0" * SUMMARY_RESERVE_BYTES)
            self._fd = os.open(self.dir / "telemetry.csv", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            self._write_line(self._line(CSV_COLUMNS))
        except OSError:
            if self._fd >= 0:
                os.close(self._fd)
            shutil.rmtree(self.dir, ignore_errors=True)     # no empty run folder
            raise

    # ------------------------------------------------------------------ writing
    def _line(self, row) -> bytes:
        self._buf.seek(0)
        self._buf.truncate()
        self._writer.writerow(row)
        return self._buf.getvalue().encode("utf-8")

    def _write_line(self, line: bytes) -> None:
        """One row, one write call at the end of the last whole row; the file never ends mid-row
        (a short write is cut back). Raises OSError when the row is not written."""
        try:
            n = os.pwrite(self._fd, line, self._size)
        except OSError:
            self._cut_back()
            raise
        if n != len(line):
            self._cut_back()
            raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} (short write of {n} of {len(line)} bytes, "
                                        "cut back to the last row)")
        self._size += n

    def _cut_back(self) -> None:
        try:
            os.ftruncate(self._fd, self._size)
        except OSError as exc:
            log.error("run log %s: cannot cut telemetry.csv back to its last row: %s", self.dir, exc)

    def _fault(self, what: str, exc: OSError) -> None:
        self.faults += 1
        self.last_fault = f"{what}: {exc.strerror or exc}"
        if self.faults == 1 or self.faults % 1000 == 0:
            log.error("run log %s: %s (%d so far); frames are still counted, writes are retried",
                      self.dir, self.last_fault, self.faults)
        if self.on_fault is not None:
            self.on_fault(f"{self.dir.name}: {self.last_fault}")

    def _flush_pending(self) -> None:
        """Write the waiting rows in order; stop at the first the disk refuses (one failed call)."""
        retried = len(self._pending) > 1
        while self._pending:
            try:
                self._write_line(self._pending[0])
            except OSError as exc:
                self._fault("telemetry.csv row not written", exc)
                return
            self._pending.popleft()
            self.rows_written += 1
        if retried:
            log.warning("run log %s: rows are written again", self.dir)

    def _save_frame(self, jpeg: bytes) -> str:
        """frames/NNNNNN.jpg, whole or not at all (temporary name, then rename); '' if refused."""
        name = f"frames/{self.stats.frames:06d}.jpg"
        try:
            _write_file(self.dir / name, jpeg)
        except OSError as exc:
            self.frames_not_saved += 1
            self._fault(f"{name} not saved", exc)
            return ""
        return name

    def write(self, rec: FrameRecord) -> None:
        """Write the row of rec, which the caller has just counted in stats (its `frame` is
        stats.frames), and its JPEG with record_frames. Never raises for a disk that refuses
        writes: that is counted and retried."""
        if self.closed:
            return
        frame_file = self._save_frame(rec.jpeg) if self.record_frames and rec.jpeg else ""
        self._pending.append(self._line([self.stats.frames, _fmt(rec.time_s), rec.event] + [
            _fmt(getattr(rec, name)) for name in CSV_COLUMNS[3:-3]] + [frame_file, rec.error, rec.fault.name if rec.fault else ""]))
        if len(self._pending) > MAX_PENDING_ROWS:
            self._pending.popleft()
            self.rows_lost += 1
        self._flush_pending()

    def log_summary(self) -> dict:
        """The run log's own health, for summary.json and the status page."""
        return {"rows_written": self.rows_written, "rows_lost": self.rows_lost + len(self._pending),
                "frames_not_saved": self.frames_not_saved, "log_faults": self.faults,
                "last_log_fault": self.last_fault}

    def close(self, end_reason: str = "disconnected", extra: dict | None = None) -> dict:
        """Write the waiting rows if the disk takes them, close the CSV and write summary.json
        from the counters (every frame, written or not). Idempotent: later calls return the
        summary."""
        if self.closed:
            return self.summary or {}
        self.closed = True
        self._flush_pending()
        try:
            os.close(self._fd)
        except OSError as exc:
            self._fault("telemetry.csv not closed", exc)
        summary = {"run_dir": str(self.dir), "started_at": self.started_at}
        summary.update(self.stats.summary(end_reason))
        summary["record_frames"] = self.record_frames
        summary.update(self.meta)
        if extra:
            summary.update(extra)
        try:
            self._reserve.unlink(missing_ok=True)       # the room kept for summary.json
        except OSError as exc:
            log.warning("run log %s: %s not removed: %s", self.dir, RESERVE_NAME, exc)
        summary.update(self.log_summary())
        try:
            write_summary(self.dir, summary)
        except OSError as exc:
            self._fault("summary.json not written", exc)
            summary.update(self.log_summary())
        self.summary = summary
        return summary


def _write_file(path: Path, data: bytes) -> None:
    """path holding data, whole or not at all: written under a temporary name, then renamed
    (a failed write removes the temporary file)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        tmp.replace(path)
    except OSError:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise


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
