"""Closed loop on real Unity frames: drive a checkpoint through a recording (NVIDIA DAVE-2's
evaluation, "End to End Learning for Self-Driving Cars", 2016, section 6).

    python -m models.closedloop CKPT [CKPT ...] --data REC [REC ...] [--speed-mph 10]
        [--road-json ROAD.json ...] [--json OUT] [--video OUT.mp4]

The recording is the reference path: the human's steering through the car's bicycle model,
the recorded speed and the time between frames (from the image names) give the path's
curvature along its arc length. A simulated car starts on that path. At every control step it
sees the recorded center frame at or behind it along the path, warped (ground-plane homography
of the calibrated Unity camera, models.evaluation.camera) forward, sideways and in heading to where the
car's camera is; the checkpoint steers it through the same preprocessing and inference code the
drive server uses (models.core.pilot).

The car is the Unity car of the simulator's source (`Car.prefab`, `CarController.cs`,
`CarRemoteControl.cs`): in autonomous mode the steering is applied at once, wheelbase 2.87 m,
camera 2.6 m ahead of the rear axle. Its error from the reference is kept at the rear axle, in
path coordinates (offset e, + right; heading error psi, + yawed right):

    d(psi) = (v tan(delta_model) / L - kappa_path) ds / v,     d(e) = v sin(psi) dt

and the camera sees the road from e + 2.6 sin(psi). `--car builtin` is the loop before the
Unity car: the built-in simulator's steering lag and rate limit (models.core.vehicle), a point car,
the calibration's fitted wheelbase; it reproduces the earlier published numbers.

Views from the nearest camera (`--side-views`): the view is warped from the recorded camera nearest
to the car's camera, left (0.806 m left of the centre one), centre or right (0.825 m right; the
side cameras share the centre one's height, pitch and yaw), so a real frame is never farther than
needed; the view limit below and a road judge's reset are then taken from that camera (the view
follows the car 2.8 m to either side of the driver's path instead of 2 m). Off by default, so that
the earlier results stay reproducible; the held-out road judges since 2026-12-21 use it.

Speed: the recorded one (the car keeps pace with the recording, one step per frame), or
`--speed-mph V` (the car advances V * dt of arc length per control step of the recording's
own frame interval; the drive server holds 10 mph, so 10 mph is what users get).

Judges, each its own run (an intervention puts the car back, so the runs diverge):
- `driver_path`: DAVE-2's rule, the car's centre more than 1 m from the driver's path or its
  heading more than 0.2 rad off it (at 0.2 rad, f tan(0.2) = 28 px, 9 % of the view, come from
  outside the recorded picture).
- `road_centre`: the car's centre more than 1 m from the road's centre (road truth per frame:
  models.evaluation.road, or `--road-json`).
- `road_departure`: a wheel over the road's edge: |offset of an axle from the centre| > road
  width / 2 - 1.0 m (the Unity car's track is +-1.0 m).
Frames without road truth fall back to the driver's path and are counted; with
`--unknown-road unjudged` they are not judged at all (only the view limit below resets the car
there), so that a road-centred car is not judged by where a wandering driver was. The road judges also
reset the car where the view cannot follow (heading error > 0.2 rad or the camera more than
2 m from the driver's path), counted as interventions and reported apart. They start the car,
and put it back, on the road centre (at most 0.8 m from the driver's path, for the view); where
even that breaks the rule (the driver was farther off), the judge holds until the car is inside
again, and counts those steps.

Reported per checkpoint and recording: DAVE-2 autonomy (1 - interventions * 6 s / elapsed) * 100
(floored at 0), time to the first intervention (the paper's "seconds on track"), interventions
per minute and per km, mean and max |offset|; and the same for the zero-steering, constant-bias
and road-centre-servo baselines (and `road_feedback`, the servo without the driver's feed-forward).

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
from typing import Callable, Sequence

import cv2
import numpy as np

from models.evaluation.autonomy import INTERVENTION_OFFSET_M, INTERVENTION_PENALTY_S, autonomy_pct
from models.evaluation.camera import CALIBRATION_FILE, CameraModel, ViewSynthesizer
from models.evaluation.cli import report_command
from models.core.preprocess import FRAME_HEIGHT, FRAME_WIDTH, read_image
from models.recordings.drivelog import RecordingRow, frame_timestamp_s, read_recording
from models.core.vehicle import MAX_SPEED_MPH, MAX_STEER_ANGLE_DEG, MPS_PER_MPH, SteeringActuator, clamp_steering, corrective_steering

log = logging.getLogger(__name__)

OFFSET_LIMIT_M = INTERVENTION_OFFSET_M   # NVIDIA's intervention rule (models.evaluation.autonomy)
HEADING_LIMIT_RAD = 0.2         # beyond it 9 % of the synthesized view is invented (see above)
MAX_HEADING_LIMIT_RAD = 0.5     # the largest limit taken: at 0.5 rad a quarter of the view is made up (76 of 320
                                # columns); 0.3 is measured in docs/closedloop.md, "The view's heading limit, measured"
GAP_S = 1.0                     # a longer gap between frames starts a new segment
DEFAULT_BIAS = 0.1              # the constant-bias baseline: 2.5 degrees of wrong trim
VIEW_LIMIT_M = 2.0              # camera farther than this from the driver's path: the view is too invented
RESET_LIMIT_M = 0.8             # a road judge puts the car back at most this far from the driver's path
SERVO_RETURN_DISTANCE_M = 10.0  # the road-centre servo's pure-pursuit distance (the labels' default)
ROAD_MIN_CONFIDENCE = 0.5       # road estimates less sure than this are treated as unknown
# The jump guard (--road-jump-guard): between two consecutive frames the driver's camera moves
# sideways on the road by about its travel x sin(heading), and turns by at most its travel x
# tan(25 deg) / wheelbase (0.16 rad in a frame at 30 mph). A truth that moves more than
# JUMP_OFFSET_M beyond that, or turns more than JUMP_HEADING_RAD, has misread one side of the
# jump; the rows within JUMP_GUARD_ROWS of it count as unknown.
JUMP_OFFSET_M = 0.5
JUMP_HEADING_RAD = 0.3
JUMP_GUARD_ROWS = 5

# The Unity car (Assets/1_SelfDrivingCar/Prefabs/Car.prefab): wheels at z +1.27 / -1.60 m over the
# car's origin, the centre camera at z +1.0 m, track +-1.0 m. The prefab's axle distance drives the
# loop's car; models.evaluation.camera.UNITY_WHEELBASE_M is another quantity, the *effective*
# wheelbase (yaw rate against steering) that models.calibrate measured on recordings (2.93 m).
UNITY_PREFAB_WHEELBASE_M = 2.87
UNITY_CAMERA_AHEAD_M = 2.6      # camera ahead of the rear axle
UNITY_HALF_TRACK_M = 1.0        # a wheel's distance from the car's centre line
CARS = ("unity", "builtin")

JUDGES = ("driver_path", "road_centre", "road_departure")
# Where a road judge has no road truth: judge the car by the driver's 1 m rule (of record), or
# not at all (the view limit still resets it: docs/closedloop.md, "What the lake's remaining interventions are").
UNKNOWN_ROAD = ("driver_path", "unjudged")
# Where the view cannot follow the car: count the reset (of record), or, where the road is known and
# the car was nearer the road than the recorded driver, move it just inside the view's limits and
# count nothing (docs/closedloop.md, "Excused view resets").
VIEW_RESETS = ("counted", "excused")

# A policy sees the synthesized view (160x320x3 uint8 RGB) and the recorded row, and steers.
Policy = Callable[[np.ndarray, RecordingRow], float]


@dataclass(frozen=True)
class LoopConfig:
    offset_limit_m: float = OFFSET_LIMIT_M
    heading_limit_rad: float = HEADING_LIMIT_RAD
    penalty_s: float = INTERVENTION_PENALTY_S
    gap_s: float = GAP_S
    wheelbase_m: float | None = None      # None: the car's (unity: 2.87 m; builtin: the calibration's)
    delay_frames: int | None = None       # None: the calibration's (steering takes effect later)
    car: str = "unity"                    # "unity": steering at once, lever arms; "builtin": the older loop
    speed_mph: float | None = None        # None: the recorded speed, one step per frame
    control_period_s: float | None = None  # with speed_mph; None: the recording's typical frame interval
    view_limit_m: float = VIEW_LIMIT_M
    half_track_m: float = UNITY_HALF_TRACK_M
    max_rows: int | None = None           # drive only the first rows of each recording
    road_min_confidence: float = ROAD_MIN_CONFIDENCE   # road truth below it counts as unknown
    road_jump_guard: bool = False         # the rows around a jump of the truth no car could make count as unknown
    side_views: bool = False              # warp the nearest recorded camera (left, center, right), not always the center
    trace_interventions: bool = False     # each counted intervention's circumstances in LoopResult.intervention_events
    unknown_road: str = "driver_path"     # a road judge without truth: the driver's rule, or "unjudged" (UNKNOWN_ROAD)
    view_resets: str = "counted"          # "excused": see VIEW_RESETS and ClosedLoop._excused

    def __post_init__(self):
        if self.unknown_road not in UNKNOWN_ROAD:
            raise ValueError(f"unknown_road {self.unknown_road!r}: use one of {', '.join(UNKNOWN_ROAD)}")
        if self.view_resets not in VIEW_RESETS:
            raise ValueError(f"view_resets {self.view_resets!r}: use one of {', '.join(VIEW_RESETS)}")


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
    typical_dt_s: float = 1.0 / 15.0      # the median frame interval
    max_rows: int | None = None           # only the first rows were taken

    @property
    def elapsed_s(self) -> float:
        return float(self.dt_s.sum())

    def report(self) -> dict:
        return {"frames": len(self.rows), "elapsed_s": round(self.elapsed_s, 3),
                "segments": int(self.segment_start.sum()), "duplicated_timestamps": self.duplicated_timestamps,
                "backwards_timestamps": self.backwards_timestamps, "gaps": self.gaps,
                "gap_total_s": round(self.gap_total_s, 3), "missing_timestamps": self.missing_timestamps,
                "rows_skipped": self.rows_skipped}


def prepare_reference(rec_dir: str | Path, gap_s: float = GAP_S, max_rows: int | None = None) -> Reference:
    rec = read_recording(rec_dir)
    rows = rec.rows[:max_rows] if max_rows else rec.rows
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
                    missing_timestamps=sum(s is None for s in stamps), typical_dt_s=typical, max_rows=max_rows)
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


@dataclass(frozen=True)
class RoadTruth:
    """Where the recorded (driver's) camera was on the road, one entry per reference row: offset
    from the road centre (m, + right), heading relative to the road (rad, + yawed right), road
    width (m); NaN where unknown."""

    offset_m: np.ndarray
    heading_rad: np.ndarray
    width_m: np.ndarray

    @classmethod
    def from_poses(cls, poses: Sequence, ref: Reference, source: str = "road truth",
                   min_confidence: float = 0.0, jump_guard: bool = False) -> "RoadTruth":
        """From models.evaluation.road.RoadPose objects or models.evaluation.road.read_json dicts, in the reference's row
        order (a dict's `image`, if present, must name the row's center frame; entries past the
        reference's rows are ignored when it drives only the first rows); entries with a
        confidence below min_confidence count as unknown; with jump_guard, so do the rows around
        a jump no car could make (jumps())."""
        if ref.max_rows and len(poses) > len(ref.rows):
            poses = poses[:len(ref.rows)]
        if len(poses) != len(ref.rows):
            raise ValueError(f"{source}: {len(poses)} entries for {len(ref.rows)} rows of {ref.name}")
        cols = {k: np.full(len(poses), np.nan) for k in ("offset_m", "heading_rad", "road_width_m")}
        for i, (p, row) in enumerate(zip(poses, ref.rows)):
            get = p.get if isinstance(p, dict) else lambda k, d=None, p=p: getattr(p, k, d)
            image = get("image")
            if image is not None and Path(str(image)).name != row.center.name:
                raise ValueError(f"{source}: entry {i} is {Path(str(image)).name}, row {i} of {ref.name} "
                                 f"is {row.center.name}")
            confidence = get("confidence")
            if confidence is not None and float(confidence) < min_confidence:
                continue
            for k, col in cols.items():
                v = get(k)
                if v is not None and math.isfinite(float(v)):
                    col[i] = float(v)
        cols["heading_rad"][np.isfinite(cols["offset_m"]) & ~np.isfinite(cols["heading_rad"])] = 0.0
        truth = cls(cols["offset_m"], cols["heading_rad"], cols["road_width_m"])
        if jump_guard:
            for i in truth.jumps(ref):
                lo, hi = max(0, i - JUMP_GUARD_ROWS), min(len(ref.rows), i + JUMP_GUARD_ROWS)
                for col in (truth.offset_m, truth.heading_rad, truth.width_m):
                    col[lo:hi] = np.nan
        return truth

    def jumps(self, ref: Reference) -> list[int]:
        """Rows i whose truth moved from row i-1's (the same segment, both known) by more than
        JUMP_OFFSET_M beyond the camera's travel x sin(mean heading), or turned by more than
        JUMP_HEADING_RAD: a misread on one side (the recorded speed and frame times give the travel)."""
        out = []
        for i in range(1, len(ref.rows)):
            dt = float(ref.dt_s[i - 1])
            if dt <= 0 or not (self.known(i) and self.known(i - 1)):
                continue
            travel = ref.rows[i - 1].speed_mph * MPS_PER_MPH * dt
            h0, h1 = float(self.heading_rad[i - 1]), float(self.heading_rad[i])
            moved = float(self.offset_m[i] - self.offset_m[i - 1]) - travel * math.sin(0.5 * (h0 + h1))
            if abs(moved) > JUMP_OFFSET_M or abs(h1 - h0) > JUMP_HEADING_RAD:
                out.append(i)
        return out

    def known(self, k: int) -> bool:
        return bool(np.isfinite(self.offset_m[k]))

    def coverage(self) -> float:
        return float(np.isfinite(self.offset_m).mean())


@dataclass
class Steps:
    """The control steps of one drive, fixed in advance (the car advances v * dt of arc length per
    step whatever it does, to first order in its error): the frame at or behind the car, the arc
    past it, the step's time, speed and the reference path's heading change, the frame and arc
    at the step's end, the human wheel there (builtin car), and segment starts."""

    frame: np.ndarray
    delta_m: np.ndarray
    dt_s: np.ndarray
    v_mps: np.ndarray
    turn_rad: np.ndarray
    end_frame: np.ndarray
    end_delta_m: np.ndarray
    human_wheel: np.ndarray
    segment_start: np.ndarray


@dataclass(frozen=True)
class PathGeometry:
    """The driver's path through one reference, per row: the segment it belongs to, the arc from
    the segment's start (m), the path's heading (rad, + right) and the rear axle's position
    (x m right, z m forward) in the segment's first pose; constant-curvature arcs between frames
    (the Unity car's curvature from the recorded steering, curvature_per_m)."""

    segment: np.ndarray
    arc_m: np.ndarray
    heading_rad: np.ndarray
    x_m: np.ndarray
    z_m: np.ndarray
    curvature_per_m: np.ndarray           # of the arc from each frame to the next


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
    intervention_frames: list[int] = field(default_factory=list)   # the recorded frame at each
    reference: dict = field(default_factory=dict)
    frames_per_s: float = 0.0
    judge: str = "driver_path"
    speed_mph: float | None = None        # None: the recorded speed
    car: str = "unity"
    steps: int = 0
    distance_km: float = 0.0
    interventions_per_km: float = 0.0
    fallback_frames: int = 0              # road judges: driven frames without road truth
    view_limit_resets: int = 0            # road judges: interventions where the view could not follow
    view_heading_resets: int = 0          # of those, the ones where the heading (not the offset) was too far off
    held_steps: int = 0                   # steps after a reset that could not bring the car inside the rule
    mean_abs_road_offset_m: float | None = None   # the car's centre from the road centre, where known
    fallback_interventions: int = 0       # road judges: interventions by the driver's-path rule, where the road was unknown
    excused_view_resets: int = 0          # view_resets "excused": steps the car was moved back into the view, not counted
    intervention_events: list[dict] = field(default_factory=list)   # LoopConfig.trace_interventions: ClosedLoop._event

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = round(v, 4)
        d["intervention_times_s"] = [round(t, 3) for t in self.intervention_times_s]
        if not self.intervention_events:
            del d["intervention_events"]      # traced drives only (LoopConfig.trace_interventions)
        return d

    @property
    def rule_interventions(self) -> int:
        """The interventions the judge's own rule made where the road was known and the view
        followed: not the view running out, not the driver's 1 m rule where the road was unknown.
        On the road-departure judge, a wheel over a known edge; on the road-centre judge, "the rule
        itself" of the held-out tables."""
        return rule_count(vars(self))

    def judge_summary(self) -> dict:
        """The judge's numbers; with LoopConfig.trace_interventions also its intervention_events
        (the key is there only where the drive had an event)."""
        d = self.to_dict()
        keys = ("interventions", "interventions_per_km", "interventions_per_min", "autonomy_pct",
                "first_intervention_s", "fallback_frames", "view_limit_resets", "view_heading_resets",
                "held_steps", "fallback_interventions", "excused_view_resets",
                "mean_abs_offset_m", "mean_abs_road_offset_m", "intervention_frames", "intervention_events")
        return {k: d[k] for k in keys if k in d}


def rule_count(judge: dict) -> int:
    """A judge's interventions by its own rule (LoopResult.rule_interventions; a stored judge
    summary's too): not the view running out, not the driver's rule where the road was unknown (0 of
    those in results written before the loop counted them)."""
    return judge["interventions"] - judge.get("view_limit_resets", 0) - judge.get("fallback_interventions", 0)


@dataclass
class _LoopCar:
    """The car in one drive: its rear axle's error from the driver's path (e m, psi rad), its
    wheel (the builtin car's actuator), the commands not yet applied (delay_frames), and the
    judge's hold (a reset that could not bring it inside the rule; the rule fell back before)."""
    actuator: SteeringActuator
    e: float = 0.0
    psi: float = 0.0
    pending: list[float] = field(default_factory=list)
    held: bool = False
    was_fallback: bool = False
    steps_since_switch: int = 0          # judged steps since the rule last switched (truth appeared or vanished)


@dataclass
class _Tally:
    """What one drive adds up, for its LoopResult."""
    elapsed: float = 0.0
    distance: float = 0.0
    times: list[float] = field(default_factory=list)      # of each intervention, s
    where: list[int] = field(default_factory=list)        # the recorded frame at each
    abs_off_sum: float = 0.0
    abs_head_sum: float = 0.0
    max_off: float = 0.0
    road_sum: float = 0.0
    road_time: float = 0.0
    fallback: set[int] = field(default_factory=set)
    view_resets: int = 0
    view_heading_resets: int = 0
    held_steps: int = 0
    fallback_interventions: int = 0
    excused_view_resets: int = 0
    events: list[dict] = field(default_factory=list)      # with LoopConfig.trace_interventions


class ClosedLoop:
    """Drives policies through prepared references with one calibrated camera and car."""

    def __init__(self, calibration: str | Path = CALIBRATION_FILE, config: LoopConfig = LoopConfig(),
                 rows: tuple[int, int] = (0, FRAME_HEIGHT)):
        data = json.loads(Path(calibration).read_text())
        self.camera = CameraModel.from_dict(data["camera"])
        car = data.get("car", {})
        if config.car not in CARS:
            raise ValueError(f"unknown car {config.car!r} ({', '.join(CARS)})")
        if config.speed_mph is not None and not 0 < config.speed_mph <= MAX_SPEED_MPH:
            raise ValueError(f"speed {config.speed_mph} mph: must be in (0, {MAX_SPEED_MPH:g}] (the Unity car's top speed)")
        if config.speed_mph is not None and config.car == "builtin":
            raise ValueError("the builtin car drives the recorded speed only (it reproduces the earlier results)")
        if config.control_period_s is not None and not 0 < config.control_period_s <= 1:
            raise ValueError(f"control period {config.control_period_s} s: must be in (0, 1]")
        unity = config.car == "unity"
        self.wheelbase_m = config.wheelbase_m or (UNITY_PREFAB_WHEELBASE_M if unity else float(car["wheelbase_m"]))
        # points along the car, metres ahead of the rear axle: camera, centre (the 1 m rules), axles
        self.camera_m = UNITY_CAMERA_AHEAD_M if unity else 0.0
        self.centre_m = 0.5 * self.wheelbase_m if unity else 0.0
        self.axles_m = (0.0, self.wheelbase_m) if unity else (0.0,)
        self.delay_frames = int(config.delay_frames if config.delay_frames is not None else car.get("delay_frames", 0))
        self.config = config
        self.synth = ViewSynthesizer(self.camera, rows=rows)
        self.pose = (0.0, 0.0)            # the camera's (offset m, heading error rad) from the driver's path
        self.rear_pose = (0.0, 0.0)       # the same at the rear axle
        self.step_steering = 0.0          # the steering that follows the driver's path over this step exactly
        self.road_pose: tuple[float, float] | None = None   # the rear axle's (offset, heading) from the road centre
        self.put_backs = 0     # times any drive put the car back (a policy with state restarts on a change)
        self.view_warp = (0.0, 0.0, 0.0)  # the last view's (lateral m, forward m, yaw rad) from its recorded camera
        self.view_camera = "center"       # and that camera
        # the recorded cameras a view may be warped from, lateral m from the center one (+ right)
        self.source_offsets_m = {c: self.camera.camera_offset_m(c) for c in ("left", "center", "right")}

    # --- the path ---------------------------------------------------------------------------------

    def _curvature(self, steering: float) -> float:
        return math.tan(math.radians(clamp_steering(steering) * MAX_STEER_ANGLE_DEG)) / self.wheelbase_m

    def steps(self, ref: Reference) -> Steps:
        if self.config.speed_mph is None:
            return self._recorded_steps(ref)
        return self._speed_steps(ref)

    def _recorded_steps(self, ref: Reference) -> Steps:
        """One step per frame at the recorded speed; the car keeps pace with the reference."""
        n = len(ref.rows)
        v = np.array([r.speed_mph * MPS_PER_MPH for r in ref.rows])
        dt = ref.dt_s.copy()
        dt[-1] = 0.0
        turn = np.zeros(n)
        wheel = np.zeros(n)
        human = SteeringActuator()
        for k, row in enumerate(ref.rows):
            if ref.segment_start[k]:
                human.reset(row.steering)
            if dt[k] <= 0.0:
                wheel[k] = human.wheel
                continue
            if self.config.car == "builtin":
                _, tan_h = human.advance_tan(row.steering, dt[k])
            else:
                tan_h = math.tan(math.radians(clamp_steering(row.steering) * MAX_STEER_ANGLE_DEG)) * dt[k]
            turn[k] = v[k] * tan_h / self.wheelbase_m
            wheel[k] = human.wheel
        frames = np.arange(n)
        return Steps(frames, np.zeros(n), dt, v, turn, np.minimum(frames + 1, n - 1), np.zeros(n), wheel,
                     ref.segment_start.copy())

    def _speed_steps(self, ref: Reference) -> Steps:
        """Steps of the control period at speed_mph along each segment's arc length (the last one
        of a segment shorter, ending at the segment's last frame)."""
        cfg = self.config
        v_set = cfg.speed_mph * MPS_PER_MPH
        step_m = v_set * (cfg.control_period_s or ref.typical_dt_s)
        n = len(ref.rows)
        starts = [k for k in range(n) if ref.segment_start[k]] + [n]
        path = self.path_geometry(ref)
        kappa = path.curvature_per_m
        parts: dict[str, list] = {k: [] for k in ("frame", "delta", "end_frame", "end_delta", "turn", "dt", "start")}
        for a, b in zip(starts[:-1], starts[1:]):
            s_arr, theta = path.arc_m[a:b], path.heading_rad[a:b]    # each frame's arc and the path's heading
            total = float(s_arr[-1])
            if total <= 0.0:
                continue
            s = np.arange(0.0, total, step_m)
            s_end = np.minimum(s + step_m, total)
            k0 = np.searchsorted(s_arr, s, side="right") - 1
            k1 = np.searchsorted(s_arr, s_end, side="right") - 1
            th0 = theta[k0] + kappa[a + k0] * (s - s_arr[k0])
            th1 = theta[k1] + kappa[a + k1] * (s_end - s_arr[k1])
            start = np.zeros(len(s), dtype=bool)
            start[0] = True
            for key, val in (("frame", a + k0), ("delta", s - s_arr[k0]), ("end_frame", a + k1),
                             ("end_delta", s_end - s_arr[k1]), ("turn", th1 - th0), ("dt", (s_end - s) / v_set),
                             ("start", start)):
                parts[key].append(val)
        if not parts["frame"]:
            raise ValueError(f"{ref.name}: the recorded car never moves; nothing to drive at {cfg.speed_mph} mph")
        c = {k: np.concatenate(v) for k, v in parts.items()}
        m = len(c["frame"])
        return Steps(c["frame"].astype(int), c["delta"], c["dt"], np.full(m, v_set), c["turn"],
                     c["end_frame"].astype(int), c["end_delta"], np.zeros(m), c["start"])

    def path_geometry(self, ref: Reference) -> PathGeometry:
        """The driver's path through `ref` (PathGeometry): the arc and heading the speed steps
        advance along, and the positions that relate any two frames' cameras (camera_from_frame)."""
        n = len(ref.rows)
        ds = np.array([r.speed_mph * MPS_PER_MPH for r in ref.rows]) * ref.dt_s      # to the next frame
        kappa = np.array([self._curvature(r.steering) for r in ref.rows])
        arc, heading, x, z = (np.zeros(n) for _ in range(4))
        for i in range(1, n):
            if ref.segment_start[i]:
                continue
            d, kap = float(ds[i - 1]), float(kappa[i - 1])
            turn = kap * d
            chord = d if abs(turn) < 1e-9 else 2.0 * math.sin(0.5 * turn) / kap
            mid = heading[i - 1] + 0.5 * turn
            arc[i], heading[i] = arc[i - 1] + d, heading[i - 1] + turn
            x[i], z[i] = x[i - 1] + chord * math.sin(mid), z[i - 1] + chord * math.cos(mid)
        return PathGeometry(np.cumsum(ref.segment_start) - 1, arc, heading, x, z, kappa)

    # --- the car on the path ----------------------------------------------------------------------

    def view_pose(self, e: float, psi: float, kappa: float, delta_m: float) -> tuple[float, float, float]:
        """(lateral_m, forward_m, yaw_rad) of the car's camera relative to the recorded camera of the
        frame delta_m of arc behind the car, for rear-axle path error (e, psi) and the path's
        curvature kappa there."""
        phi = kappa * delta_m                                  # the path's turn since the frame
        if abs(kappa) > 1e-9:
            z, x = math.sin(phi) / kappa, (1.0 - math.cos(phi)) / kappa
        else:
            z, x = delta_m, 0.0
        heading = phi + psi
        lateral = x + e * math.cos(phi) + self.camera_m * math.sin(heading)
        forward = z - e * math.sin(phi) + self.camera_m * math.cos(heading) - self.camera_m
        return lateral, forward, heading

    def _side_views_at(self, row: RecordingRow) -> bool:
        """Whether a row's view may come from a side camera (side_views, and the row has both)."""
        return self.config.side_views and row.left is not None and row.right is not None

    def view_source(self, row: RecordingRow, lateral_m: float) -> tuple[str, float]:
        """The recorded camera of `row` the view is warped from and its lateral offset (m, + right)
        from the center one: the center camera, or with side_views the camera nearest to lateral_m
        (where the row has both side frames)."""
        if not self._side_views_at(row):
            return "center", 0.0
        name = min(self.source_offsets_m, key=lambda c: abs(lateral_m - self.source_offsets_m[c]))
        return name, self.source_offsets_m[name]

    def camera_in_segment(self, path: PathGeometry, k: int, lateral_m: float = 0.0, forward_m: float = 0.0,
                          yaw_rad: float = 0.0) -> tuple[float, float, float]:
        """(x m, z m, heading rad) in the segment's coordinates of a camera at (lateral_m, forward_m,
        yaw_rad) from frame k's recorded center camera (all 0: that camera itself)."""
        th = float(path.heading_rad[k])
        ahead = self.camera_m + forward_m
        return (float(path.x_m[k]) + ahead * math.sin(th) + lateral_m * math.cos(th),
                float(path.z_m[k]) + ahead * math.cos(th) - lateral_m * math.sin(th), th + yaw_rad)

    def camera_from_frame(self, path: PathGeometry, j: int, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        """(lateral_m, forward_m, yaw_rad) of a camera at `pose` (camera_in_segment) from frame j's
        recorded center camera: the warp that shows frame j from there."""
        x, z, heading = pose
        th = float(path.heading_rad[j])
        dx = x - float(path.x_m[j]) - self.camera_m * math.sin(th)
        dz = z - float(path.z_m[j]) - self.camera_m * math.cos(th)
        return dx * math.cos(th) - dz * math.sin(th), dx * math.sin(th) + dz * math.cos(th), heading - th

    def view_follows(self, row: RecordingRow, e: float, psi: float) -> bool:
        """Whether the view of a car at rear-axle error (e, psi) from the driver's path can come from
        this row's frames: the heading error within the heading limit and the camera within the
        view limit of the nearest recorded camera (the center one without side_views). Warping an
        earlier frame farther forward instead was measured and is not faithful (docs/closedloop.md,
        "How far forward a frame can be warped")."""
        return not any(self.view_limits_passed(row, e, psi))

    def view_limits_passed(self, row: RecordingRow, e: float, psi: float) -> tuple[bool, bool]:
        """(past the heading limit, past the offset limit) for a car at rear-axle error (e, psi): its
        heading error beyond heading_limit_rad; its camera beyond view_limit_m of the nearest
        recorded camera (view_follows)."""
        cfg = self.config
        cam = e + self.camera_m * math.sin(psi)
        return abs(psi) > cfg.heading_limit_rad, abs(cam - self.view_source(row, cam)[1]) > cfg.view_limit_m

    def road_offset_m(self, road: RoadTruth, k: int, delta_m: float, e: float, psi: float, ahead_m: float) -> float:
        """Offset from the road centre of the car's point ahead_m ahead of its rear axle, delta_m of
        arc past frame k: the driver's camera offset there, moved along its heading relative to the
        road to that point, plus the car's offset from the driver's path at that point."""
        h = road.heading_rad[k]
        return float(road.offset_m[k] + (delta_m + ahead_m - self.camera_m) * math.sin(h) + e
                     + ahead_m * math.sin(psi))

    def _has_truth(self, judge: str, road: RoadTruth | None, k: int) -> bool:
        if judge == "driver_path" or road is None or not road.known(k):
            return False
        return judge != "road_departure" or bool(np.isfinite(road.width_m[k]))

    def _violations(self, judge: str, road: RoadTruth | None, row: RecordingRow, k: int, delta_m: float,
                    e: float, psi: float) -> tuple[bool, bool, bool]:
        """(the judge's rule is broken, the view cannot follow, the judge fell back: to the driver's
        path, or with unknown_road "unjudged" to no rule at all)."""
        cfg = self.config
        if not self._has_truth(judge, road, k):
            if judge != "driver_path" and cfg.unknown_road == "unjudged":
                return False, not self.view_follows(row, e, psi), True
            off = e + self.centre_m * math.sin(psi)
            return abs(off) > cfg.offset_limit_m or abs(psi) > cfg.heading_limit_rad, False, judge != "driver_path"
        view = not self.view_follows(row, e, psi)
        if judge == "road_centre":
            rule = abs(self.road_offset_m(road, k, delta_m, e, psi, self.centre_m)) > cfg.offset_limit_m
        else:
            edge = 0.5 * road.width_m[k] - cfg.half_track_m
            rule = max(abs(self.road_offset_m(road, k, delta_m, e, psi, a)) for a in self.axles_m) > edge
        return rule, view, False

    def _reset_pose(self, judge: str, road: RoadTruth | None, row: RecordingRow, k: int,
                    delta_m: float) -> tuple[float, float]:
        """Where an intervention puts the car: on the driver's path, or (road judges, with truth)
        on the road centre along the road, at most RESET_LIMIT_M and half the heading limit from
        the driver's path (well inside what the driver's-path judge accepts: the view must follow)."""
        if not self._has_truth(judge, road, k):
            return 0.0, 0.0
        cfg = self.config
        h = road.heading_rad[k]
        psi = max(-0.5 * cfg.heading_limit_rad, min(0.5 * cfg.heading_limit_rad, -h))
        e = -(road.offset_m[k] + (delta_m + self.centre_m - self.camera_m) * math.sin(h)) - self.centre_m * math.sin(psi)
        lo, hi = -RESET_LIMIT_M, RESET_LIMIT_M
        if self._side_views_at(row):
            lo, hi = lo + self.source_offsets_m["left"], hi + self.source_offsets_m["right"]
        cam = max(lo, min(hi, e + self.camera_m * math.sin(psi)))
        return cam - self.camera_m * math.sin(psi), psi

    def drive(self, policy: Policy, ref: Reference, name: str = "", video: "LoopVideo | None" = None,
              frames: "RecordingFrames | list[np.ndarray] | None" = None, views: bool = True, judge: str = "driver_path",
              road: RoadTruth | None = None, steps: Steps | None = None) -> LoopResult:
        """Drive `policy` through `ref` under one judge. views=False: no view is synthesized and the
        policy gets None (for policies that do not look: the baselines, and analysis policies that
        read `self.pose`, the camera's (offset m, heading error rad) from the driver's path,
        `self.rear_pose`, the same at the rear axle, or `self.road_pose`, the rear axle's from the
        road centre, None where the road is unknown). `frames`: the recording's decoded frames
        (RecordingFrames, or a list of its center frames); None decodes each view's frame anew.

        Each control step: put the car back at a segment's start, show the policy where the car
        is (its view), delay its command, move the car, add the step up, and let the judge decide
        whether it intervenes."""
        if judge not in JUDGES:
            raise ValueError(f"unknown judge {judge!r} ({', '.join(JUDGES)})")
        st = steps if steps is not None else self.steps(ref)
        if frames is not None and not isinstance(frames, RecordingFrames):
            frames = RecordingFrames(ref, frames)      # a caller's list of center frames
        car = _LoopCar(SteeringActuator())
        tally = _Tally()
        started = time.perf_counter()
        for j in range(len(st.frame)):
            k = int(st.frame[j])
            row = ref.rows[k]
            if st.segment_start[j]:          # the car starts where the judge would put it back
                car.held, _, car.was_fallback = self._put_back(car, judge, road, row, k, 0.0, row.steering, row.steering)
            delta = float(st.delta_m[j])
            self._expose_pose(st, j, row, car, road, k, delta)
            view = self._view(frames, row, k, car, delta) if views else None
            steering = float(policy(view, row))
            if not math.isfinite(steering):
                raise FloatingPointError(f"{name}: steering {steering!r} at frame {k}")
            if video is not None and view is not None:
                video.add(view, k, row, steering, self.pose[0], car.psi, len(tally.times))
            car.pending.append(steering)
            command = car.pending.pop(0)
            dt = float(st.dt_s[j])
            if dt <= 0.0:
                continue
            self._move(car, command, float(st.v_mps[j]), dt, float(st.turn_rad[j]))
            k2, d2 = int(st.end_frame[j]), float(st.end_delta_m[j])
            self._add_step(tally, car, float(st.v_mps[j]), dt, road, k2, d2)
            self._judge_step(tally, car, judge, road, ref.rows[k2], k2, d2, st.human_wheel[j], row.steering)
        return self._result(tally, name, ref, st, judge, time.perf_counter() - started)

    # --- the steps of a drive ---------------------------------------------------------------------

    def _put_back(self, car: "_LoopCar", judge: str, road: RoadTruth | None, row: RecordingRow, k: int,
                  delta_m: float, wheel: float, steering: float) -> tuple[bool, bool, bool]:
        """Put the car where the judge wants it (delta_m past frame k), its wheel at `wheel` and the
        delayed commands at `steering`; the judge's _violations() there."""
        self.put_backs += 1
        car.e, car.psi = self._reset_pose(judge, road, row, k, delta_m)
        car.actuator.reset(wheel)
        car.pending = [steering] * self.delay_frames
        return self._violations(judge, road, row, k, delta_m, car.e, car.psi)

    def _expose_pose(self, st: Steps, j: int, row: RecordingRow, car: "_LoopCar", road: RoadTruth | None,
                     k: int, delta: float) -> None:
        """What analysis policies read: step_steering, pose, rear_pose, road_pose (see drive())."""
        arc = float(st.v_mps[j] * st.dt_s[j])
        self.step_steering = (math.degrees(math.atan(float(st.turn_rad[j]) * self.wheelbase_m / arc)) / MAX_STEER_ANGLE_DEG
                              if arc > 0 and self.config.speed_mph is not None else row.steering)
        e, psi = car.e, car.psi
        self.rear_pose = (e, psi)
        self.pose = (e + self.camera_m * math.sin(psi), psi)
        self.road_pose = None
        if road is not None and road.known(k):
            self.road_pose = (self.road_offset_m(road, k, delta, e, psi, 0.0), float(road.heading_rad[k]) + psi)

    def _view(self, frames: "RecordingFrames | None", row: RecordingRow, k: int, car: "_LoopCar",
              delta: float) -> np.ndarray:
        """The recorded frame k (row) warped to where the car's camera is, delta m past it (from the
        nearest recorded camera with side_views: the side cameras share the center one's height,
        pitch and yaw)."""
        lateral, forward, yaw = self.view_pose(car.e, car.psi, self._curvature(row.steering), delta)
        source, source_m = self.view_source(row, lateral)
        self.view_warp = (lateral - source_m, forward, yaw)
        self.view_camera = source
        rgb = frames.frame(k, source) if frames is not None else read_image(row.camera(source))
        return self.synth.warp(rgb, lateral_m=lateral - source_m, forward_m=forward, yaw_rad=yaw)

    def _move(self, car: "_LoopCar", command: float, v: float, dt: float, turn_rad: float) -> None:
        """One control step of dt at speed v under `command`, against the path's turn_rad."""
        if self.config.car == "builtin":
            _, tan_model = car.actuator.advance_tan(command, dt)
        else:                            # the Unity car: the wheel is at the command at once
            tan_model = math.tan(math.radians(clamp_steering(command) * MAX_STEER_ANGLE_DEG)) * dt
        new_psi = car.psi + v * tan_model / self.wheelbase_m - turn_rad
        car.e += v * dt * math.sin(0.5 * (car.psi + new_psi))
        car.psi = new_psi

    def _add_step(self, tally: "_Tally", car: "_LoopCar", v: float, dt: float, road: RoadTruth | None,
                  k2: int, d2: float) -> None:
        """The step's time, distance and offsets (the car's centre; from the road centre where known)."""
        tally.elapsed += dt
        tally.distance += v * dt
        off = car.e + self.centre_m * math.sin(car.psi)
        tally.abs_off_sum += abs(off) * dt
        tally.abs_head_sum += abs(car.psi) * dt
        tally.max_off = max(tally.max_off, abs(off))
        if road is not None and road.known(k2):
            tally.road_sum += abs(self.road_offset_m(road, k2, d2, car.e, car.psi, self.centre_m)) * dt
            tally.road_time += dt

    def _judge_step(self, tally: "_Tally", car: "_LoopCar", judge: str, road: RoadTruth | None,
                    row2: RecordingRow, k2: int, d2: float, human_wheel: float, steering: float) -> None:
        """The judge at the step's end (delta d2 past frame k2): an intervention puts the car back
        (counted unless the car was held: a reset that could not bring it inside the rule)."""
        rule, view_lost, fell_back = self._violations(judge, road, row2, k2, d2, car.e, car.psi)
        if fell_back:
            tally.fallback.add(k2)
        switched = fell_back != car.was_fallback
        car.steps_since_switch = 0 if switched else car.steps_since_switch + 1
        if switched and rule and not view_lost:
            car.held = True                  # the rule switched under the car (truth appeared or vanished)
        car.was_fallback = fell_back
        if car.held and not rule:
            car.held = False
        if view_lost and not rule and not car.held and self._excused(judge, road, row2, k2, d2, car):
            self._into_view(car, row2)
            tally.excused_view_resets += 1
            return
        if view_lost or (rule and not car.held):
            if not car.held:
                tally.times.append(tally.elapsed)
                tally.where.append(k2)
                tally.view_resets += int(view_lost and not rule)
                heading_reset = view_lost and not rule and self.view_limits_passed(row2, car.e, car.psi)[0]
                tally.view_heading_resets += int(heading_reset)
                tally.fallback_interventions += int(fell_back and rule)
                if self.config.trace_interventions:
                    kind = "fallback" if fell_back and rule else "rule" if rule else "view"
                    view_limit = None if kind != "view" else "heading" if heading_reset else "offset"
                    tally.events.append(self._event(tally, car, judge, road, k2, d2, kind, view_limit))
            car.held = self._put_back(car, judge, road, row2, k2, d2, human_wheel, steering)[0]
        elif car.held:
            tally.held_steps += 1

    def _excused(self, judge: str, road: RoadTruth | None, row: RecordingRow, k: int, delta_m: float,
                 car: "_LoopCar") -> bool:
        """With view_resets "excused": whether a view reset (the judge's rule kept) is the recorded
        driver's, not the car's: the road is known and, for each view limit the car passed, it was
        nearer the road than the driver: its heading nearer the road's direction (the heading limit),
        its centre nearer the road centre (the offset limit)."""
        cfg = self.config
        if cfg.view_resets != "excused" or not self._has_truth(judge, road, k):
            return False
        heading_passed, offset_passed = self.view_limits_passed(row, car.e, car.psi)
        h = float(road.heading_rad[k])
        if heading_passed and not abs(h + car.psi) < abs(h):
            return False
        if offset_passed:
            car_off = self.road_offset_m(road, k, delta_m, car.e, car.psi, self.centre_m)
            driver_off = self.road_offset_m(road, k, delta_m, 0.0, 0.0, self.centre_m)
            if not abs(car_off) < abs(driver_off):
                return False
        return True

    def _into_view(self, car: "_LoopCar", row: RecordingRow) -> None:
        """Move the car the least back inside the view's limits: its heading error to the heading
        limit (its centre kept), then its camera to the view limit of the outermost recorded camera
        on its side. It moves toward the recorded driver's pose, which is farther from the road,
        except where the car had crossed past the road's centre or direction to the other side."""
        cfg = self.config
        if abs(car.psi) > cfg.heading_limit_rad:
            centre = car.e + self.centre_m * math.sin(car.psi)
            car.psi = math.copysign(cfg.heading_limit_rad, car.psi)
            car.e = centre - self.centre_m * math.sin(car.psi)
        cameras = ("left", "center", "right") if self._side_views_at(row) else ("center",)
        sources = [self.source_offsets_m[c] for c in cameras]
        lo, hi = min(sources) - cfg.view_limit_m, max(sources) + cfg.view_limit_m
        cam = car.e + self.camera_m * math.sin(car.psi)
        car.e = max(lo, min(hi, cam)) - self.camera_m * math.sin(car.psi)

    def _event(self, tally: "_Tally", car: "_LoopCar", judge: str, road: RoadTruth | None, k: int,
               delta_m: float, kind: str, view_limit: str | None = None) -> dict:
        """One counted intervention, for a trace: the recorded frame and time; `kind` "rule" (the
        judge's own rule where its truth was known), "fallback" (the driver's 1 m rule where the
        road was unknown) or "view" (the view could not follow), and for a view reset which limit
        it passed, `view_limit` "heading" (the car yawed beyond the heading limit) or "offset" (its
        camera too far from every recorded one; None for the other kinds); the steps since the rule last
        switched between the driver's path and the road truth; the car's centre from the driver's
        path and its heading there; and, on a road judge with truth, the judged point's offset from
        the road centre (the centre; on road_departure, the axle farthest out), the same point of
        the driver's own recorded pose, and the rule's limit (offset_limit_m, or the road's half
        width less half_track_m)."""
        def r(v):
            return None if v is None else round(float(v), 3)
        ev = {"frame": k, "time_s": r(tally.elapsed), "kind": kind, "view_limit": view_limit,
              "steps_since_switch": car.steps_since_switch,
              "car_path_offset_m": r(car.e + self.centre_m * math.sin(car.psi)), "car_heading_rad": r(car.psi),
              "car_road_offset_m": None, "driver_road_offset_m": None, "limit_m": self.config.offset_limit_m}
        if self._has_truth(judge, road, k):
            points = (self.centre_m,) if judge == "road_centre" else self.axles_m
            car_off = max((self.road_offset_m(road, k, delta_m, car.e, car.psi, a) for a in points), key=abs)
            driver_off = max((self.road_offset_m(road, k, delta_m, 0.0, 0.0, a) for a in points), key=abs)
            limit = (self.config.offset_limit_m if judge == "road_centre"
                     else 0.5 * float(road.width_m[k]) - self.config.half_track_m)
            ev.update(car_road_offset_m=r(car_off), driver_road_offset_m=r(driver_off), limit_m=r(limit))
        return ev

    def _result(self, tally: "_Tally", name: str, ref: Reference, st: Steps, judge: str,
                seconds: float) -> LoopResult:
        cfg = self.config
        n, elapsed, distance = len(tally.times), tally.elapsed, tally.distance
        return LoopResult(
            checkpoint=name, recording=ref.name, frames=len(ref.rows), elapsed_s=elapsed, interventions=n,
            autonomy_pct=autonomy_pct(n, elapsed, cfg.penalty_s),
            first_intervention_s=tally.times[0] if tally.times else None,
            interventions_per_min=n / (elapsed / 60.0) if elapsed > 0 else 0.0,
            mean_abs_offset_m=tally.abs_off_sum / elapsed if elapsed > 0 else 0.0, max_abs_offset_m=tally.max_off,
            mean_abs_heading_deg=math.degrees(tally.abs_head_sum / elapsed) if elapsed > 0 else 0.0,
            intervention_times_s=tally.times, intervention_frames=tally.where, reference=ref.report(),
            frames_per_s=len(st.frame) / seconds if seconds > 0 else 0.0,
            judge=judge, speed_mph=cfg.speed_mph, car=cfg.car, steps=len(st.frame), distance_km=distance / 1000.0,
            interventions_per_km=n / (distance / 1000.0) if distance > 0 else 0.0,
            fallback_frames=len(tally.fallback), view_limit_resets=tally.view_resets,
            view_heading_resets=tally.view_heading_resets, held_steps=tally.held_steps,
            fallback_interventions=tally.fallback_interventions, intervention_events=tally.events,
            excused_view_resets=tally.excused_view_resets,
            mean_abs_road_offset_m=tally.road_sum / tally.road_time if tally.road_time > 0 else None)

    def drive_judged(self, policy: Policy, ref: Reference, name: str = "", road: RoadTruth | None = None,
                     judges: Sequence[str] = JUDGES, frames: "RecordingFrames | list[np.ndarray] | None" = None, views: bool = True,
                     video: "LoopVideo | None" = None) -> dict:
        """One run per judge; the driver's-path run gives the top-level fields, all of them sit side
        by side under `judges`. Without road truth every road judge falls back to the driver's
        path on every frame: its run would be the same, so it is copied."""
        unknown = [j for j in judges if j not in JUDGES]
        if unknown:
            raise ValueError(f"unknown judge {unknown[0]!r} ({', '.join(JUDGES)})")
        st = self.steps(ref)
        base = self.drive(policy, ref, name, video=video, frames=frames, views=views, road=road, steps=st)
        runs = {"driver_path": base}
        driven = len(np.unique(st.end_frame[st.dt_s > 0]))
        for judge in judges:
            if judge == "driver_path":
                continue
            if road is None:
                runs[judge] = LoopResult(**{**asdict(base), "judge": judge, "fallback_frames": driven})
            else:
                runs[judge] = self.drive(policy, ref, name, frames=frames, views=views, judge=judge, road=road, steps=st)
        out = base.to_dict()
        out.pop("intervention_events", None)      # judges["driver_path"] has them
        out["road_coverage_pct"] = round(100.0 * road.coverage(), 2) if road is not None else 0.0
        out["judges"] = {j: r.judge_summary() for j, r in runs.items()}
        return out


class RecordingFrames:
    """The decoded frames of one reference, the one frame cache of a drive: every center frame,
    decoded up front (a policy that looks reads them all), and the side frames the views come from
    with side_views, decoded on first use and kept for the other policies and judges of the same
    recording (freed with it)."""

    def __init__(self, ref: Reference, center: Sequence[np.ndarray] | None = None):
        self.rows = ref.rows
        self.center = list(center) if center is not None else [read_image(r.center) for r in ref.rows]
        if len(self.center) != len(self.rows):
            raise ValueError(f"{ref.name}: {len(self.center)} center frames for {len(self.rows)} rows")
        self._side: dict[tuple[int, str], np.ndarray] = {}

    def frame(self, k: int, camera: str) -> np.ndarray:
        """Row k's frame from `camera` (center, left, right)."""
        if camera == "center":
            return self.center[k]
        key = (k, camera)
        if key not in self._side:
            rgb = read_image(self.rows[k].camera(camera))
            rgb.setflags(write=False)
            self._side[key] = rgb
        return self._side[key]


def constant_policy(value: float) -> Policy:
    return lambda view, row: value


def human_policy(view: np.ndarray, row: RecordingRow) -> float:
    """The recorded steering: replaying it must never leave the reference (a self-check)."""
    return row.steering


def reference_policy(loop: ClosedLoop) -> Policy:
    """The driver's path, followed exactly at any speed: the recorded steering integrated over each
    control step (at the recorded speed, the recorded steering itself). The `human` self-check."""
    return lambda view, row: loop.step_steering


def pilot_policy(pilot) -> Policy:
    return lambda view, row: pilot.predict_frame(view)


def road_servo_policy(loop: ClosedLoop, return_distance_m: float = SERVO_RETURN_DISTANCE_M,
                      feedforward: float = 1.0,
                      feedforward_of: Callable[[RecordingRow], float | None] | None = None,
                      pose_error: Callable[[], tuple[float, float]] | None = None) -> Policy:
    """The road-centre servo: the driver's steering (over the control step) as feed-forward, and
    pure pursuit back to the road centre from the known road pose (to the driver's path where the
    road is unknown). `feedforward` scales the feed-forward: 0 (the `road_feedback` baseline) is
    the pursuit alone, as if the road were straight, which says how much of the servo's driving
    is the road's curvature.

    For the analysis benchmarks (benchmarks/servo_feedforward_scale.py, servo_pose_noise.py):
    feedforward_of(row), where it gives a number, is the feed-forward in place of the step's
    steering (one a frame could show: a smoothed steering, the road's curvature); pose_error(),
    called once per step, is added to the (offset m, heading rad) the servo steers back on."""
    def policy(view, row) -> float:
        offset, heading = loop.road_pose if loop.road_pose is not None else loop.rear_pose
        if pose_error is not None:
            de, dh = pose_error()
            offset, heading = offset + de, heading + dh
        ff = feedforward_of(row) if feedforward_of is not None else None
        ff = loop.step_steering if ff is None else ff
        return corrective_steering(feedforward * ff, offset, heading, loop.wheelbase_m, return_distance_m)
    return policy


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


BASELINES = ("zero", "bias", "human", "road_servo", "road_feedback")


def evaluate_closed_loop(checkpoints, recordings, baselines=("zero", "bias"), bias: float = DEFAULT_BIAS,
                         device: str = "cpu", runtime: str = "auto", threads: int | None = None,
                         video_path: str | None = None, config: LoopConfig = LoopConfig(),
                         calibration: str | Path = CALIBRATION_FILE, road: Sequence | None = None,
                         judges: Sequence[str] = JUDGES,
                         servo_return_distance_m: float = SERVO_RETURN_DISTANCE_M,
                         pilots: dict | None = None) -> list[dict]:
    """Every checkpoint and baseline through every recording; one dict per pair. `road`: one entry
    per recording, each None or its road truth (a sequence with one models.evaluation.road.RoadPose or
    read_json dict per row). `pilots`: checkpoint -> models.core.pilot.Pilot already loaded (to
    reuse them across calls)."""
    from models.core.pilot import Pilot

    loop = ClosedLoop(calibration, config)
    refs = [prepare_reference(r, config.gap_s, config.max_rows) for r in recordings]
    if road is not None and len(road) != len(refs):
        raise ValueError(f"road truth for {len(road)} recordings, {len(refs)} given")
    truths = [None if road is None or road[i] is None else RoadTruth.from_poses(road[i], ref, f"road truth of {ref.name}",
                                                                              config.road_min_confidence,
                                                                              config.road_jump_guard)
              for i, ref in enumerate(refs)]
    baseline_policies = {"zero": constant_policy(0.0), "bias": constant_policy(bias), "human": reference_policy(loop),
                         "road_servo": road_servo_policy(loop, servo_return_distance_m),
                         "road_feedback": road_servo_policy(loop, servo_return_distance_m, feedforward=0.0)}
    unknown = [b for b in baselines if b not in baseline_policies]
    if unknown:
        raise ValueError(f"unknown baseline {unknown[0]!r} ({', '.join(BASELINES)})")
    # each checkpoint is loaded (and exported to ONNX) once, whatever the number of recordings
    policies: list[tuple[str, Policy]] = [(b, baseline_policies[b]) for b in baselines]
    pilots = pilots or {}
    policies += [(str(c), pilot_policy(pilots.get(str(c)) or Pilot(c, device=device, runtime=runtime, threads=threads)))
                 for c in checkpoints]
    results = []
    video = None
    for ref, truth in zip(refs, truths):
        frames = RecordingFrames(ref) if checkpoints else None   # decoded once per recording
        for name, policy in policies:
            looks = name not in baseline_policies
            if video_path and video is None and looks:
                period = config.control_period_s or ref.typical_dt_s
                fps = 1.0 / period if config.speed_mph is not None else (
                    1.0 / float(np.median(ref.dt_s[ref.dt_s > 0])) if (ref.dt_s > 0).any() else 15.0)
                video = LoopVideo(video_path, fps)
                video.label = f"{Path(name).name} on {ref.name}"
                res = loop.drive_judged(policy, ref, name, truth, judges, frames=frames, video=video)
                video.close()
            else:
                res = loop.drive_judged(policy, ref, name, truth, judges, frames=frames, views=looks)
            j = res["judges"]
            log.info("%s on %s: %d interventions (%.1f /km), autonomy %.1f %%, first at %s s; road centre %s, "
                     "departures %s (%.0f steps/s)", name, ref.name, res["interventions"], res["interventions_per_km"],
                     res["autonomy_pct"], None if res["first_intervention_s"] is None else
                     round(res["first_intervention_s"], 2),
                     j.get("road_centre", {}).get("interventions"), j.get("road_departure", {}).get("interventions"),
                     res["frames_per_s"])
            results.append(res)
    return results


def format_table(results: list[dict]) -> str:
    lines = ["| checkpoint | recording | frames | elapsed s | interventions | per min | autonomy % | first intervention s | mean abs offset m | max abs offset m | speed mph | km | per km | road centre per km | road departures per km | fallback frames |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        first = "none" if r["first_intervention_s"] is None else f"{r['first_intervention_s']:.1f}"
        speed = "recorded" if r.get("speed_mph") is None else f"{r['speed_mph']:g}"
        j = r.get("judges", {})
        per_km = lambda name: "n/a" if name not in j else f"{j[name]['interventions_per_km']:.2f}"  # noqa: E731
        fallback = j.get("road_departure", j.get("road_centre", {})).get("fallback_frames", "n/a")
        lines.append(f"| {Path(r['checkpoint']).name} | {r['recording']} | {r['frames']} | {r['elapsed_s']:.1f} | "
                     f"{r['interventions']} | {r['interventions_per_min']:.2f} | {r['autonomy_pct']:.1f} | {first} | "
                     f"{r['mean_abs_offset_m']:.3f} | {r['max_abs_offset_m']:.2f} | {speed} | {r['distance_km']:.2f} | "
                     f"{r['interventions_per_km']:.2f} | {per_km('road_centre')} | {per_km('road_departure')} | {fallback} |")
    return "\n".join(lines)


def load_road(recordings, road_json=None, estimate: bool = False, calibration=None) -> list | None:
    """Road truth per recording: from `python -m models.road ... --json` files (one per recording,
    in order), or estimated now (models.evaluation.road.estimate_recording), or None."""
    if road_json and estimate:
        raise ValueError("give either --road-json or --road-estimate")
    if road_json:
        if len(road_json) != len(recordings):
            raise ValueError(f"--road-json: {len(road_json)} files for {len(recordings)} recordings (one each, in order)")
        from models.evaluation.road import read_json
        return [read_json(p) for p in road_json]
    if estimate:
        from models.evaluation.road import estimate_recording
        return [estimate_recording(r, calibration=calibration) for r in recordings]
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.closedloop", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="*", help="checkpoint files (none: baselines only)")
    p.add_argument("--data", nargs="+", required=True, help="recording folders (driving_log.csv + IMG/)")
    p.add_argument("--json", help="write the results here (a list, one object per checkpoint and recording)")
    p.add_argument("--video", help="MP4 of the first checkpoint's drive through the first recording")
    p.add_argument("--baselines", default="zero,bias", help="comma list of zero, bias, human, road_servo, road_feedback ('' for none)")
    p.add_argument("--bias", type=float, default=DEFAULT_BIAS, help="the constant-bias baseline's steering")
    p.add_argument("--speed-mph", type=float, default=None,
                   help="drive the recorded path at this speed (the drive server holds 10); default: the recorded speed")
    p.add_argument("--control-hz", type=float, default=None,
                   help="with --speed-mph: control steps per second (default: the recording's frame rate)")
    p.add_argument("--car", default="unity", choices=CARS,
                   help="unity: the simulator's car (steering at once, 2.87 m, camera 2.6 m ahead of the rear axle); "
                        "builtin: the earlier loop (the built-in car's steering lag, a point car, the calibration's wheelbase)")
    p.add_argument("--wheelbase-m", type=float, default=None, help="override the car's wheelbase")
    p.add_argument("--road-json", nargs="+", help="road truth per recording (python -m models.road ... --json), in --data order")
    p.add_argument("--road-estimate", action="store_true", help="estimate the road truth now (models.evaluation.road)")
    p.add_argument("--judges", default=",".join(JUDGES), help=f"comma list of {', '.join(JUDGES)}")
    p.add_argument("--servo-return-distance-m", type=float, default=SERVO_RETURN_DISTANCE_M)
    p.add_argument("--road-min-confidence", type=float, default=ROAD_MIN_CONFIDENCE,
                   help="road truth less confident than this counts as unknown")
    p.add_argument("--road-jump-guard", action="store_true",
                   help="the rows around a jump of the road truth that no car could make count as unknown")
    p.add_argument("--unknown-road", default="driver_path", choices=UNKNOWN_ROAD,
                   help="a road judge where the road truth is unknown: the driver's 1 m rule (default, of record), "
                        "or unjudged (only the view limit resets the car there)")
    p.add_argument("--view-resets", default="counted", metavar="{" + ",".join(VIEW_RESETS) + "}",
                   help="a road judge where the view cannot follow the car: count the reset (default, of record), "
                        "or excused: where the road is known and the car was nearer the road than the recorded driver, "
                        "move it just inside the view's limits and count nothing (excused_view_resets)")
    p.add_argument("--trace-interventions", action="store_true",
                   help="in --json, each judge's intervention_events: frame, kind (and for a view reset which "
                        "limit it passed), the car's and the driver's offsets from the road centre, the rule's limit")
    p.add_argument("--max-rows", type=int, default=None, help="drive only the first rows of each recording")
    p.add_argument("--offset-limit-m", type=float, default=OFFSET_LIMIT_M)
    p.add_argument("--heading-limit-rad", type=float, default=HEADING_LIMIT_RAD)
    p.add_argument("--view-limit-m", type=float, default=VIEW_LIMIT_M)
    p.add_argument("--side-views", action="store_true",
                   help="warp the view from the nearest recorded camera (left, center or right) instead of always "
                        "the center one: the view follows the car 0.8 m farther to each side")
    p.add_argument("--calibration", default=str(CALIBRATION_FILE), help="camera and car calibration JSON")
    p.add_argument("--device", default="cpu")
    p.add_argument("--runtime", default="auto", choices=("auto", "torch", "onnx"))
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(message)s")
    baselines = tuple(b for b in args.baselines.split(",") if b)
    judges = tuple(j for j in args.judges.split(",") if j)
    bad = [j for j in judges if j not in JUDGES]
    if bad:
        print(f"closedloop: unknown judge {bad[0]!r} ({', '.join(JUDGES)})", file=sys.stderr)
        return 2
    if args.view_resets not in VIEW_RESETS:
        print(f"closedloop: --view-resets {args.view_resets!r}: use one of {', '.join(VIEW_RESETS)}", file=sys.stderr)
        return 2
    if args.control_hz is not None and args.control_hz <= 0:
        p.error(f"--control-hz {args.control_hz}: must be > 0")
    if not 0 < args.heading_limit_rad <= MAX_HEADING_LIMIT_RAD:
        p.error(f"--heading-limit-rad {args.heading_limit_rad:g}: must be in (0, {MAX_HEADING_LIMIT_RAD:g}] "
                "(the view's made-up border grows with it)")
    cfg = LoopConfig(offset_limit_m=args.offset_limit_m, heading_limit_rad=args.heading_limit_rad,
                     view_limit_m=args.view_limit_m, car=args.car, speed_mph=args.speed_mph,
                     control_period_s=1.0 / args.control_hz if args.control_hz else None, wheelbase_m=args.wheelbase_m,
                     max_rows=args.max_rows, road_min_confidence=args.road_min_confidence, side_views=args.side_views,
                     road_jump_guard=args.road_jump_guard, trace_interventions=args.trace_interventions,
                     unknown_road=args.unknown_road, view_resets=args.view_resets)

    def compute():
        road = load_road(args.data, args.road_json, args.road_estimate)
        return evaluate_closed_loop(args.checkpoints, args.data, baselines=baselines, bias=args.bias,
                                    device=args.device, runtime=args.runtime, video_path=args.video, config=cfg,
                                    calibration=args.calibration, road=road, judges=judges,
                                    servo_return_distance_m=args.servo_return_distance_m)

    return report_command("closedloop", [*args.checkpoints, *args.data, *(args.road_json or [])], compute,
                          format_table, args.json, options=args)


if __name__ == "__main__":
    sys.exit(main())
