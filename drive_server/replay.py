"""Replay a recording against a drive server, behaving like the simulator.

    python -m drive_server.replay tests/fixtures/lake_a_40 [--host 127.0.0.1] [--port 4567]
    python -m drive_server.replay runs/20261212-203144-1      # a run saved with --record-frames

PATH is a Unity recording (driving_log.csv + IMG/) or a run folder (telemetry.csv + frames/).
Each center frame is sent as the simulator sends it (N4 strings, base64 JPEG) over a raw
WebSocket without a CONNECT packet, and the next one only after the reply, as the simulator's
request chain does (--chains 2 runs the two chains the Unity client opens at connect).
Prints round-trip latency p50/p90/p99, frames per second, and how far the predicted steering is
from the recorded steering (the human's for a recording, the server's own for a run folder).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drive_server import protocol
from drive_server.reporting.rundata import read_rows
from drive_server.stats import percentiles
from drive_server.simclient import SimulatorClient

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayFrame:
    jpeg: bytes
    recorded_steering: float | None     # normalized -1..1
    speed_mph: float
    throttle: float
    source: str                         # file it came from


@dataclass
class ReplayResult:
    frames_sent: int = 0
    replies: int = 0
    steer_replies: int = 0
    manual_replies: int = 0
    round_trip_ms: list[float] = field(default_factory=list)
    predicted_steering: list[float] = field(default_factory=list)
    sent_throttle: list[float] = field(default_factory=list)
    recorded_steering: list[float | None] = field(default_factory=list)
    wall_s: float = 0.0
    source: str = ""

    def latency(self) -> dict:
        return percentiles(self.round_trip_ms)

    def steering_error(self) -> dict:
        pairs = [(p, r) for p, r in zip(self.predicted_steering, self.recorded_steering)
                 if r is not None and math.isfinite(p)]
        if not pairs:
            return {"frames": 0, "mae": None, "rmse": None, "max_abs": None}
        diff = np.asarray([p - r for p, r in pairs])
        return {"frames": len(pairs), "mae": float(np.abs(diff).mean()),
                "rmse": float(np.sqrt((diff ** 2).mean())), "max_abs": float(np.abs(diff).max())}

    def to_dict(self) -> dict:
        return {"source": self.source, "frames_sent": self.frames_sent, "replies": self.replies,
                "steer_replies": self.steer_replies, "manual_replies": self.manual_replies,
                "round_trip_ms": self.latency(),
                "frames_per_s": self.replies / self.wall_s if self.wall_s > 0 else None,
                "steering_error": self.steering_error()}


def _read_recording_rows(path: Path) -> list[ReplayFrame]:
    from models.recordings.drivelog import read_recording

    rec = read_recording(path)
    if rec.report.rows_skipped:
        log.warning("%s", rec.report.summary())
    return [ReplayFrame(jpeg=row.center.read_bytes(), recorded_steering=row.steering,
                        speed_mph=row.speed_mph, throttle=row.throttle, source=str(row.center))
            for row in rec.rows]


def _num(text: str | None) -> float | None:
    if text is None or text == "":
        return None
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _read_run_folder(path: Path) -> list[ReplayFrame]:
    frames = []
    for row in read_rows(path):
        name = row.get("frame_file") or ""
        if not name:
            continue
        file = path / name
        if not file.is_file():
            log.warning("%s: frame file missing, skipped", file)
            continue
        recorded = _num(row.get("predicted_steering"))
        if recorded is None and _num(row.get("telemetry_steering_deg")) is not None:
            recorded = _num(row.get("telemetry_steering_deg")) / protocol.MAX_STEER_ANGLE_DEG
        frames.append(ReplayFrame(jpeg=file.read_bytes(), recorded_steering=recorded,
                                  speed_mph=_num(row.get("speed_mph")) or 0.0,
                                  throttle=_num(row.get("telemetry_throttle")) or 0.0, source=str(file)))
    return frames


def load_frames(path: str | Path) -> list[ReplayFrame]:
    """Frames of a Unity recording folder / driving_log.csv, or of a --record-frames run folder."""
    path = Path(path)
    if path.is_dir() and (path / "telemetry.csv").is_file():
        frames = _read_run_folder(path)
        if not frames:
            raise ValueError(f"{path} is a run folder without recorded frames (run the server with --record-frames)")
        return frames
    if path.is_file() and path.name == "telemetry.csv":
        return load_frames(path.parent)
    return _read_recording_rows(path)


def replay(frames: list[ReplayFrame], host: str = "127.0.0.1", port: int = 4567, *, timeout_s: float = 10.0,
           chains: int = 1, decimal_comma: bool = False, loops: int = 1, warmup: int = 0,
           settle_s: float = 0.0, skip_events: int = 0) -> ReplayResult:
    """Send every frame and wait for its reply (lockstep). Raises TimeoutError if a reply is missing.

    warmup: frames sent first whose round trips are not counted. settle_s: after connecting,
    read and drop events for this long first; skip_events: first wait for and drop this many
    events (a drive.py that sends a `steer` on connect).
    """
    result = ReplayResult()
    order = [frames[i % len(frames)] for i in range(warmup)] + list(frames) * loops
    if not order:
        return result
    payloads = [protocol.format_telemetry(f.recorded_steering * protocol.MAX_STEER_ANGLE_DEG
                                          if f.recorded_steering is not None else 0.0,
                                          f.throttle, f.speed_mph, f.jpeg, decimal_comma=decimal_comma)
                for f in order]
    with SimulatorClient(host, port, timeout_s=timeout_s) as sim:
        settle_until = time.monotonic() + settle_s
        while settle_s > 0 and time.monotonic() < settle_until:
            try:
                sim.receive_command(timeout_s=max(0.01, settle_until - time.monotonic()))
            except TimeoutError:
                break
        for _ in range(skip_events):
            sim.receive_command(timeout_s=timeout_s)
        started = time.perf_counter()
        in_flight: list[tuple[int, float]] = []
        next_i = 0
        for _ in range(min(chains, len(order))):
            in_flight.append((next_i, time.perf_counter()))
            sim.send_telemetry(payloads[next_i])
            next_i += 1
        while in_flight:
            event, data = sim.receive_command(timeout_s=timeout_s)
            if event not in ("steer", "manual"):
                continue
            i, sent_at = in_flight.pop(0)
            rtt_ms = (time.perf_counter() - sent_at) * 1e3
            if next_i < len(order):
                in_flight.append((next_i, time.perf_counter()))
                sim.send_telemetry(payloads[next_i])
                next_i += 1
            if i < warmup:
                if i == warmup - 1:
                    started = time.perf_counter()
                continue
            result.replies += 1
            result.round_trip_ms.append(rtt_ms)
            result.recorded_steering.append(order[i].recorded_steering)
            if event == "steer":
                result.steer_replies += 1
                steering, throttle = protocol.parse_steer(data)
                result.predicted_steering.append(steering)
                result.sent_throttle.append(throttle)
            else:
                result.manual_replies += 1
                result.predicted_steering.append(float("nan"))
                result.sent_throttle.append(float("nan"))
        result.wall_s = time.perf_counter() - started
        result.frames_sent = len(order) - warmup
    return result


def format_report(res: ReplayResult) -> str:
    d = res.to_dict()
    lat, err = d["round_trip_ms"], d["steering_error"]
    lines = [f"replayed {d['frames_sent']} frames from {d['source']}: {d['replies']} replies "
             f"({d['steer_replies']} steer, {d['manual_replies']} manual)"]
    if lat["p50"] is not None:
        lines.append(f"round trip: p50 {lat['p50']:.2f} ms, p90 {lat['p90']:.2f} ms, p99 {lat['p99']:.2f} ms, "
                     f"max {lat['max']:.2f} ms; {d['frames_per_s']:.0f} frames/s")
    if err["frames"]:
        lines.append(f"steering vs recorded ({err['frames']} frames): MAE {err['mae']:.4f}, "
                     f"RMSE {err['rmse']:.4f}, max |error| {err['max_abs']:.4f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drive_server.replay", description=__doc__.splitlines()[0])
    p.add_argument("path", help="recording folder / driving_log.csv, or a run folder saved with --record-frames")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=4567)
    p.add_argument("--limit", type=int, default=None, help="only the first N frames")
    p.add_argument("--loops", type=int, default=1, help="play the frames this many times")
    p.add_argument("--warmup", type=int, default=0, help="uncounted frames sent first")
    p.add_argument("--chains", type=int, default=1, choices=(1, 2),
                   help="request chains in flight (the Unity client opens 2 at connect)")
    p.add_argument("--decimal-comma", action="store_true", help="send numbers as a de-DE simulator does")
    p.add_argument("--timeout-s", type=float, default=10.0, help="wait at most this long for each reply")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON (- for stdout)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        frames = load_frames(args.path)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.limit:
        frames = frames[:args.limit]
    if not frames:
        print(f"error: no usable frames in {args.path}", file=sys.stderr)
        return 2
    try:
        res = replay(frames, args.host, args.port, timeout_s=args.timeout_s, chains=args.chains,
                     decimal_comma=args.decimal_comma, loops=args.loops, warmup=args.warmup)
    except ConnectionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TimeoutError as exc:
        print(f"error: the server stopped answering: {exc}", file=sys.stderr)
        return 1
    res.source = str(args.path)
    print(format_report(res))
    if args.json:
        from drive_server.runlog import strict_json_data
        text = json.dumps(strict_json_data(res.to_dict()), indent=2, allow_nan=False)   # strict JSON
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
