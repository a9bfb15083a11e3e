"""An MP4 of a run recorded with --record-frames, with the numbers drawn on it.

Like Udacity's video.py (frames -> MP4 at the recorded rate) but each frame shows a steering bar
(sent steering as a bar from the center, the simulator's reported wheel angle as a tick), the
speed against the target, the frame number and time, and a red ERROR flag with the error kind on
frames the server could not use. A row whose JPEG is missing or broken becomes a dark frame with
its flag, so the video keeps the run's timing and one video frame per CSV row.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drive_server.reporting.rundata import RunData
from models.core.vehicle import FRAME_HEIGHT as FRAME_H, FRAME_WIDTH as FRAME_W, MAX_STEER_ANGLE_DEG, clamp_steering

FOURCC = "mp4v"
#: MPEG-4 part 2 allows at most 65535 ticks a second; OpenCV uses 1000 ticks a frame, so <= 65 fps
MIN_FPS, MAX_FPS = 1.0, 60.0


class VideoError(Exception):
    """Cannot make a video of this run (one line for the user)."""


@dataclass
class VideoResult:
    path: Path
    frames: int
    fps: float
    size: tuple[int, int]               # (width, height)
    missing_frames: int
    seconds: float                      # wall time spent encoding


def recorded_fps(run: RunData) -> float:
    """Frames per second of the run as recorded: (N - 1) / (last time_s - first time_s), in
    [MIN_FPS, MAX_FPS] (a replay sent as fast as the server answers plays at MAX_FPS), 2 decimals."""
    t = run.num["time_s"]
    t = t[np.isfinite(t)]
    if t.size >= 2 and t[-1] > t[0]:
        fps = (t.size - 1) / float(t[-1] - t[0])
    else:
        fps = 20.0
    return round(float(min(MAX_FPS, max(MIN_FPS, fps))), 2)


def _safe_frame_path(run: RunData, name: str) -> Path | None:
    """run.dir / name, only if it stays inside the run folder (frame_file is data, not a path to trust)."""
    if not name:
        return None
    try:
        root = run.dir.resolve()
        path = (run.dir / name).resolve()
        path.relative_to(root)
    except (ValueError, OSError):
        return None
    return path if path.is_file() else None


def _text(img, text: str, org, scale: float, color=(255, 255, 255), thick: int = 1) -> None:
    import cv2
    # a dark outline behind the text keeps it readable on sky and on asphalt
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def _ascii(text: str, limit: int) -> str:
    """OpenCV's Hershey fonts draw ASCII only."""
    text = "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))
    return text[:limit]


def draw_overlay(img: np.ndarray, *, frame: int, t_s: float, steering: float, wheel: float,
                 speed: float, target: float | None, fault: str) -> np.ndarray:
    """Draw the numbers on a BGR frame (in place; returns it); fault: the frame's fault kind ('' if none)."""
    import cv2

    h, w = img.shape[:2]
    s = w / FRAME_W                                         # 1 at 320 px, 2 at 640 px
    # top-left: frame, time; top-right: speed
    _text(img, f"#{frame}  {t_s:6.2f} s", (int(6 * s), int(16 * s)), 0.42 * s)
    sp = "--.-" if not math.isfinite(speed) else f"{speed:4.1f}"
    tg = f" / {target:g}" if target is not None else ""
    label = f"{sp}{tg} mph"
    (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.42 * s, 1)
    _text(img, label, (w - tw - int(6 * s), int(16 * s)), 0.42 * s)
    # bottom: steering bar, -1 .. +1
    bar_y0, bar_y1 = h - int(14 * s), h - int(6 * s)
    x0, x1 = int(20 * s), w - int(20 * s)
    cx = (x0 + x1) // 2
    sub = img[bar_y0 - int(2 * s):bar_y1 + int(2 * s), x0 - int(2 * s):x1 + int(2 * s)]
    sub[:] = (sub * 0.35).astype(np.uint8)
    if math.isfinite(steering):
        xs = int(round(cx + clamp_steering(steering) * (x1 - cx)))
        cv2.rectangle(img, (min(cx, xs), bar_y0), (max(cx, xs), bar_y1), (0, 200, 255), -1)
    if math.isfinite(wheel):
        xw = int(round(cx + clamp_steering(wheel / MAX_STEER_ANGLE_DEG) * (x1 - cx)))
        cv2.line(img, (xw, bar_y0 - int(3 * s)), (xw, bar_y1 + int(3 * s)), (80, 255, 80), max(1, int(2 * s)))
    cv2.line(img, (cx, bar_y0 - int(2 * s)), (cx, bar_y1 + int(2 * s)), (255, 255, 255), 1)
    st = "--" if not math.isfinite(steering) else f"{steering:+.3f}"
    _text(img, f"steer {st}", (x0, bar_y0 - int(5 * s)), 0.38 * s)
    if fault:
        kind = _ascii(fault, 28)
        cv2.rectangle(img, (0, 0), (w - 1, h - 1), (0, 0, 255), max(2, int(3 * s)))
        _text(img, f"ERROR {kind}", (int(6 * s), int(34 * s)), 0.45 * s, color=(60, 60, 255))
    return img


def make_video(run: RunData, out: str | Path, scale: int = 2, fps: float | None = None) -> VideoResult:
    """Write the MP4; VideoError when the run has no recorded frames or the writer cannot open."""
    import cv2

    if not run.has("frame_file"):
        raise VideoError(f"{run.dir}: telemetry.csv has no frame_file column (recorded by an older version)")
    if not any(run.text["frame_file"]):
        raise VideoError(f"{run.dir}: no recorded frames (run the server with --record-frames)")
    if scale < 1 or scale > 4:
        raise VideoError(f"--video-scale must be 1..4, got {scale}")
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VideoError(f"cannot create {out.parent}: {exc.strerror or exc}") from None
    fps = float(fps) if fps else recorded_fps(run)
    size = (FRAME_W * scale, FRAME_H * scale)
    t0 = time.perf_counter()
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*FOURCC), fps, size)
    if not writer.isOpened():
        raise VideoError(f"cannot open an MP4 writer ({FOURCC}) for {out}")
    target = run.summary.get("target_speed_mph")
    target = float(target) if isinstance(target, (int, float)) else None
    t = run.t()
    num = run.num
    missing = 0
    written = 0
    try:
        for k in range(run.n):
            path = _safe_frame_path(run, run.text["frame_file"][k])
            img = None
            if path is not None:
                img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                missing += 1
                img = np.full((FRAME_H, FRAME_W, 3), 24, np.uint8)
            if (img.shape[1], img.shape[0]) != size:
                img = cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)
            frame = num["frame"][k]
            draw_overlay(img, frame=int(frame) if math.isfinite(frame) else k + 1, t_s=float(t[k]),
                         steering=float(num["sent_steering"][k]), wheel=float(num["telemetry_steering_deg"][k]),
                         speed=float(num["speed_mph"][k]), target=target,
                         fault=run.fault_kind(k) if run.text["error"][k] else "")
            writer.write(img)
            written += 1
    finally:
        writer.release()
    return VideoResult(out, written, fps, size, missing, time.perf_counter() - t0)
