"""Closed loop on real Unity frames: drive a checkpoint through a recording (NVIDIA DAVE-2's
evaluation, "End to End Learning for Self-Driving Cars", 2016, section 6).

    python -m models.closedloop CKPT [CKPT ...] --data REC [REC ...] [--json OUT] [--video OUT.mp4]

The recording is the reference path: the human's steering through the car's bicycle model
(wheelbase and steering response measured by models.calibrate), at the recorded speed, with
the time between frames from the image names. A simulated car starts on that path. At every
frame it sees the recorded center frame warped to its own lateral offset and heading error
relative to the reference pose (ground-plane homography of the calibrated Unity camera,
models.camera); the checkpoint steers it through the same preprocessing and inference code
the drive server uses (models.pilot). The model's command and the human's pass through the
same steering lag and rate limit as the built-in simulator's car, and the offset and heading
error evolve by the difference of the two curvatures:

    d(heading_error) = v * (integral tan(wheel_model) - integral tan(wheel_human)) / L
    d(offset)        = v * sin(heading_error) * dt

When |offset| > 1 m or |heading error| > 0.2 rad the car is put back on the reference pose and
an intervention is counted. 0.2 rad: at that yaw f * tan(0.2) = 28 px (9 %) of the 320 px wide
view come from outside the recorded picture, and at ~30 mph the car would pass 1 m of offset
within 0.4 s anyway. Reported per checkpoint and recording:
DAVE-2 autonomy (1 - interventions * 6 s / elapsed) * 100 (floored at 0), time to the first
intervention (the paper's "seconds on track"), interventions per minute, mean and max |offset|,
and the same for a zero-steering and a constant-bias baseline.

Frames are taken in recorded (CSV) order. A repeated time stamp advances no time; a time stamp
that goes backwards or a gap longer than `gap_s` (the recorder was paused, or rows are missing)
starts a new segment: the car is put back on the reference without counting an intervention.
All of these are counted in the result.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from models.camera import CALIBRATION_FILE, CameraModel, ViewSynthesizer
from models.cli import report_command
from models.preprocess import FRAME_HEIGHT, FRAME_WIDTH, read_image
from models.recordings import RecordingRow, frame_timestamp_s, read_recording
from models.vehicle import MPS_PER_MPH, SteeringActuator

log = logging.getLogger(__name__)

OFFSET_LIMIT_M = 1.0            # NVIDIA's intervention rule
HEADING_LIMIT_RAD = 0.2         # beyond it 9 % of the synthesized view is invented (see above)
INTERVENTION_PENALTY_S = 6.0    # DAVE-2: an intervention costs 6 s of human driving
GAP_S = 1.0                     # a longer gap between frames starts a new segment
DEFAULT_BIAS = 0.1              # the constant-bias baseline: 2.5 degrees of wrong trim

# A policy sees the synthesized view (160x320x3 uint8 RGB) and the recorded row, and steers.
Policy = Callable[[np.ndarray, RecordingRow], float]


@dataclass(frozen=True)
class LoopConfig:
    offset_limit_m: float = OFFSET_LIMIT_M
    heading_limit_rad: float = HEADING_LIMIT_RAD
    penalty_s: float = INTERVENTION_PENALTY_S
    gap_s: float = GAP_S
    wheelbase_m: float | None = None      # None: the calibration's
    delay_frames: int | None = None       # None: the calibration's (steering takes effect later)


@dataclass
class Reference:
    """A recording prepared as a reference path: rows in recorded order and the time to the
    next frame of each (0 at a segment end)."""

    name: str
    rows: list[RecordingRow]
    dt_s: np.ndarray
    segment_start: np.ndarray             # bool per row
    duplicated_timestamps: int = 0
    backwards_timestamps: int = 0
    gaps: int = 0
    gap_total_s: float = 0.0
    missing_timestamps: int = 0
    rows_skipped: int = 0                 # rows the reader dropped (missing images, broken lines)

    @property
    def elapsed_s(self) -> float:
        return float(self.dt_s.sum())

    def report(self) -> dict:
        return {"frames": len(self.rows), "elapsed_s": round(self.elapsed_s, 3),
                "segments": int(self.segment_start.sum()), "duplicated_timestamps": self.duplicated_timestamps,
                "backwards_timestamps": self.backwards_timestamps, "gaps": self.gaps,
                "gap_total_s": round(self.gap_total_s, 3), "missing_timestamps": self.missing_timestamps,
                "rows_skipped": self.rows_skipped}


def prepare_reference(rec_dir: str | Path, gap_s: float = GAP_S) -> Reference:
    rec = read_recording(rec_dir)
    rows = rec.rows
    if len(rows) < 2:
        raise ValueError(f"{rec_dir}: {len(rows)} usable rows; the closed loop needs at least 2")
    stamps = [frame_timestamp_s(r.center) for r in rows]
    known = np.array([s for s in stamps if s is not None])
    diffs = np.diff(known) if known.size > 1 else np.array([])
    positive = diffs[(diffs > 0) & (diffs <= gap_s)]
    typical = float(np.median(positive)) if positive.size else 1.0 / 15.0
    n = len(rows)
    dt = np.zeros(n)
    start = np.zeros(n, dtype=bool)
    start[0] = True
    ref = Reference(rec.name, rows, dt, start, rows_skipped=rec.report.rows_skipped,
                    missing_timestamps=sum(s is None for s in stamps))
    for i in range(n - 1):
        a, b = stamps[i], stamps[i + 1]
        if a is None or b is None:
            d = typical                      # no time in the name: the recording's typical step
        else:
            d = b - a
            if d < -43200:                   # passed midnight
                d += 86400
        if d == 0:
            ref.duplicated_timestamps += 1
        elif d < 0:
            ref.backwards_timestamps += 1
            start[i + 1] = True
            continue
        elif d > gap_s:
            ref.gaps += 1
            ref.gap_total_s += d
            start[i + 1] = True
            continue
        dt[i] = d
    return ref


@dataclass
class LoopResult:
    checkpoint: str
    recording: str
    frames: int
    elapsed_s: float
    interventions: int
    autonomy_pct: float
    first_intervention_s: float | None
    interventions_per_min: float
    mean_abs_offset_m: float
    max_abs_offset_m: float
    mean_abs_heading_deg: float
    intervention_times_s: list[float] = field(default_factory=list)
    reference: dict = field(default_factory=dict)
    frames_per_s: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = round(v, 4)
        d["intervention_times_s"] = [round(t, 3) for t in self.intervention_times_s]
        return d


class ClosedLoop:
    """Drives policies through prepared references with one calibrated camera and car."""

    def __init__(self, calibration: str | Path = CALIBRATION_FILE, config: LoopConfig = LoopConfig(),
                 rows: tuple[int, int] = (0, FRAME_HEIGHT)):
        data = json.loads(Path(calibration).read_text())
        self.camera = CameraModel.from_dict(data["camera"])
        car = data.get("car", {})
        self.wheelbase_m = config.wheelbase_m or float(car["wheelbase_m"])
        self.delay_frames = int(config.delay_frames if config.delay_frames is not None else car.get("delay_frames", 0))
        self.config = config
        self.synth = ViewSynthesizer(self.camera, rows=rows)
        self.pose = (0.0, 0.0)

    def drive(self, policy: Policy, ref: Reference, name: str = "", video: "LoopVideo | None" = None,
              frames: list[np.ndarray] | None = None, views: bool = True) -> LoopResult:
        """Drive `policy` through `ref`. views=False: no view is synthesized and the policy gets
        None (for policies that do not look: the baselines, and analysis policies that read
        `self.pose`, the (offset m, heading error rad) the current view is seen from)."""
        cfg = self.config
        model_act, human_act = SteeringActuator(), SteeringActuator()
        offset = heading = 0.0
        elapsed = 0.0
        times: list[float] = []
        abs_off_sum = abs_head_sum = 0.0
        max_off = 0.0
        pending: list[float] = []            # commands not yet applied (delay_frames)
        started = time.perf_counter()
        n = len(ref.rows)
        for k, row in enumerate(ref.rows):
            if ref.segment_start[k]:
                offset = heading = 0.0
                human_act.reset(row.steering)
                model_act.reset(row.steering)
                pending = [row.steering] * self.delay_frames
            self.pose = (offset, heading)
            view = None
            if views:
                rgb = frames[k] if frames is not None else read_image(row.center)
                view = self.synth.warp(rgb, lateral_m=offset, yaw_rad=heading)
            steering = float(policy(view, row))
            if not math.isfinite(steering):
                raise FloatingPointError(f"{name}: steering {steering!r} at frame {k}")
            if video is not None and view is not None:
                video.add(view, k, row, steering, offset, heading, len(times))
            pending.append(steering)
            command = pending.pop(0)
            dt = float(ref.dt_s[k])
            if dt <= 0.0 or k == n - 1:
                continue
            v = row.speed_mph * MPS_PER_MPH
            _, tan_model = model_act.advance_tan(command, dt)
            _, tan_human = human_act.advance_tan(row.steering, dt)
            new_heading = heading + v * (tan_model - tan_human) / self.wheelbase_m
            offset += v * dt * math.sin(0.5 * (heading + new_heading))
            heading = new_heading
            elapsed += dt
            abs_off_sum += abs(offset) * dt
            abs_head_sum += abs(heading) * dt
            max_off = max(max_off, abs(offset))
            if abs(offset) > cfg.offset_limit_m or abs(heading) > cfg.heading_limit_rad:
                times.append(elapsed)
                offset = heading = 0.0
                model_act.reset(human_act.wheel)
                pending = [row.steering] * self.delay_frames
        seconds = time.perf_counter() - started
        autonomy = max(0.0, (1.0 - len(times) * cfg.penalty_s / elapsed) * 100.0) if elapsed > 0 else 0.0
        return LoopResult(
            checkpoint=name, recording=ref.name, frames=n, elapsed_s=elapsed, interventions=len(times),
            autonomy_pct=autonomy, first_intervention_s=times[0] if times else None,
            interventions_per_min=len(times) / (elapsed / 60.0) if elapsed > 0 else 0.0,
            mean_abs_offset_m=abs_off_sum / elapsed if elapsed > 0 else 0.0, max_abs_offset_m=max_off,
            mean_abs_heading_deg=math.degrees(abs_head_sum / elapsed) if elapsed > 0 else 0.0,
            intervention_times_s=times, reference=ref.report(), frames_per_s=n / seconds if seconds > 0 else 0.0)


def constant_policy(value: float) -> Policy:
    return lambda view, row: value


def human_policy(view: np.ndarray, row: RecordingRow) -> float:
    """The recorded steering: replaying it must never leave the reference (a self-check)."""
    return row.steering


def pilot_policy(pilot) -> Policy:
    return lambda view, row: pilot.predict_frame(view)


class LoopVideo:
    """An MP4 of the views the model saw, with the reference (center) and the driven offset in a
    top-down strip beside them, and the numbers."""

    SCALE = 2
    STRIP_W = 120

    def __init__(self, path: str | Path, fps: float, meters_per_px: float = 0.02):
        self.path = str(path)
        self.size = (FRAME_WIDTH * self.SCALE + self.STRIP_W, FRAME_HEIGHT * self.SCALE)
        self.writer = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), fps, self.size)
        if not self.writer.isOpened():
            raise OSError(f"cannot write video {self.path}")
        self.meters_per_px = meters_per_px
        self.history: list[float] = []
        self.label = ""

    def add(self, view, k, row, steering, offset, heading, interventions) -> None:
        img = cv2.resize(cv2.cvtColor(view, cv2.COLOR_RGB2BGR), None, fx=self.SCALE, fy=self.SCALE,
                         interpolation=cv2.INTER_NEAREST)
        strip = np.full((self.size[1], self.STRIP_W, 3), 40, np.uint8)
        cx = self.STRIP_W // 2
        lim = int(OFFSET_LIMIT_M / self.meters_per_px / 2)
        cv2.line(strip, (cx, 0), (cx, self.size[1]), (0, 200, 0), 1)             # reference
        for x in (cx - lim, cx + lim):
            cv2.line(strip, (x, 0), (x, self.size[1]), (0, 0, 200), 1)           # 1 m limits
        self.history = (self.history + [offset])[-self.size[1]:]
        pts = [(int(cx + o / self.meters_per_px / 2), self.size[1] - 1 - i)
               for i, o in enumerate(reversed(self.history))]
        if len(pts) > 1:
            cv2.polylines(strip, [np.array(pts, np.int32)], False, (0, 220, 255), 2)   # driven
        frame = np.hstack([img, strip])
        for i, text in enumerate([self.label, f"frame {k}  interventions {interventions}",
                                  f"model {steering:+.2f}  human {row.steering:+.2f}",
                                  f"offset {offset:+.2f} m  heading {math.degrees(heading):+.1f} deg"]):
            y = 16 + 16 * i
            cv2.putText(frame, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(frame, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        self.writer.write(frame)

    def close(self) -> None:
        self.writer.release()


def evaluate_closed_loop(checkpoints, recordings, baselines=("zero", "bias"), bias: float = DEFAULT_BIAS,
                         device: str = "cpu", runtime: str = "auto", threads: int | None = None,
                         video_path: str | None = None, config: LoopConfig = LoopConfig(),
                         calibration: str | Path = CALIBRATION_FILE) -> list[dict]:
    """Every checkpoint and baseline through every recording; one dict per pair."""
    from models.pilot import Pilot

    loop = ClosedLoop(calibration, config)
    refs = [prepare_reference(r, config.gap_s) for r in recordings]
    baseline_policies = {"zero": constant_policy(0.0), "bias": constant_policy(bias), "human": human_policy}
    unknown = [b for b in baselines if b not in baseline_policies]
    if unknown:
        raise ValueError(f"unknown baseline {unknown[0]!r} (zero, bias, human)")
    # each checkpoint is loaded (and exported to ONNX) once, whatever the number of recordings
    policies: list[tuple[str, Policy]] = [(b, baseline_policies[b]) for b in baselines]
    policies += [(str(c), pilot_policy(Pilot(c, device=device, runtime=runtime, threads=threads)))
                 for c in checkpoints]
    results = []
    video = None
    for ref in refs:
        frames = [read_image(r.center) for r in ref.rows]   # decoded once per recording
        for name, policy in policies:
            if video_path and video is None and name not in ("zero", "bias", "human"):
                fps = 1.0 / float(np.median(ref.dt_s[ref.dt_s > 0])) if (ref.dt_s > 0).any() else 15.0
                video = LoopVideo(video_path, fps)
                video.label = f"{Path(name).name} on {ref.name}"
                res = loop.drive(policy, ref, name, video=video, frames=frames)
                video.close()
            else:
                res = loop.drive(policy, ref, name, frames=frames, views=name not in baseline_policies)
            log.info("%s on %s: %d interventions, autonomy %.1f %%, first at %s s (%.0f frames/s)",
                     name, ref.name, res.interventions, res.autonomy_pct, res.first_intervention_s, res.frames_per_s)
            results.append(res.to_dict())
    return results


def format_table(results: list[dict]) -> str:
    lines = ["| checkpoint | recording | frames | elapsed s | interventions | per min | autonomy % | first intervention s | mean abs offset m | max abs offset m |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        first = "none" if r["first_intervention_s"] is None else f"{r['first_intervention_s']:.1f}"
        lines.append(f"| {Path(r['checkpoint']).name} | {r['recording']} | {r['frames']} | {r['elapsed_s']:.1f} | "
                     f"{r['interventions']} | {r['interventions_per_min']:.2f} | {r['autonomy_pct']:.1f} | {first} | "
                     f"{r['mean_abs_offset_m']:.3f} | {r['max_abs_offset_m']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.closedloop", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="*", help="checkpoint files (none: baselines only)")
    p.add_argument("--data", nargs="+", required=True, help="recording folders (driving_log.csv + IMG/)")
    p.add_argument("--json", help="write the results here (a list, one object per checkpoint and recording)")
    p.add_argument("--video", help="MP4 of the first checkpoint's drive through the first recording")
    p.add_argument("--baselines", default="zero,bias", help="comma list of zero, bias, human ('' for none)")
    p.add_argument("--bias", type=float, default=DEFAULT_BIAS, help="the constant-bias baseline's steering")
    p.add_argument("--offset-limit-m", type=float, default=OFFSET_LIMIT_M)
    p.add_argument("--heading-limit-rad", type=float, default=HEADING_LIMIT_RAD)
    p.add_argument("--calibration", default=str(CALIBRATION_FILE), help="camera and car calibration JSON")
    p.add_argument("--device", default="cpu")
    p.add_argument("--runtime", default="auto", choices=("auto", "torch", "onnx"))
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(message)s")
    baselines = tuple(b for b in args.baselines.split(",") if b)
    cfg = LoopConfig(offset_limit_m=args.offset_limit_m, heading_limit_rad=args.heading_limit_rad)
    return report_command("closedloop", [*args.checkpoints, *args.data],
                          lambda: evaluate_closed_loop(args.checkpoints, args.data, baselines=baselines, bias=args.bias,
                                                       device=args.device, runtime=args.runtime,
                                                       video_path=args.video, config=cfg,
                                                       calibration=args.calibration),
                          format_table, args.json)

if __name__ == "__main__":
    sys.exit(main())
