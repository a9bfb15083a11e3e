"""Measure the Unity simulator's camera and car from its own recordings.

    python -m models.calibrate REC [REC ...] [--out models/evaluation/unity_camera.json]

Nothing here is guessed; each number comes from frames:
1. focal length: distant scenery slides sideways by f * tan(yaw) between consecutive center
   frames (phase correlation of the rows above the horizon). Over a recording that ends where it
   began (a closed lap: the last frame matches the first), the yaw adds up to 2*pi, so
   sum(atan(du / f)) = 2*pi gives f.
2. horizon row and side-camera offset (in camera heights): the left and right cameras are the
   center camera moved sideways, so warping the center frame by -/+ offset must reproduce them
   (road rows, blurred); both are fitted by minimizing that photometric error.
3. camera height in meters: between consecutive center frames the car moved speed * dt
   forward (speed from the CSV, dt from the image names), so warping frame k forward by that
   distance (and by its measured yaw) must reproduce frame k+1; the ground-plane homography
   depends on distance / height, which gives the height.
4. the car's effective wheelbase and steering delay: yaw rate = speed * tan(wheel angle) / L;
   the measured yaw per frame against the recorded steering (through the built-in car's
   steering lag; a delay in whole frames is fitted too) gives L by least squares.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from models.evaluation.camera import CALIBRATION_FILE, CameraModel, ViewSynthesizer, road_error
from models.core.preprocess import read_image
from models.recordings.drivelog import frame_timestamp_s, read_recording
from models.core.vehicle import MAX_STEER_ANGLE_DEG, MPS_PER_MPH, SteeringActuator

log = logging.getLogger(__name__)

FAR_ROWS = (0, 55)          # rows that show distant scenery in every Unity frame seen
ROAD_ROWS = (70, 134)       # road rows used for photometric errors (below horizon, above hood)
HOOD_ROW = 137              # the center camera's hood starts below this row


def far_shift_px(frames_gray_far: list[np.ndarray]) -> np.ndarray:
    """Horizontal shift (px, + = scenery moved right = car turned left) between consecutive
    frames of distant scenery, by phase correlation."""
    h, w = frames_gray_far[0].shape
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    out = np.empty(len(frames_gray_far) - 1)
    for i, (a, b) in enumerate(zip(frames_gray_far[:-1], frames_gray_far[1:])):
        (dx, _dy), _resp = cv2.phaseCorrelate(a, b, win)
        out[i] = dx
    return out


def _gray_far(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb[FAR_ROWS[0]:FAR_ROWS[1]]), cv2.COLOR_RGB2GRAY).astype(np.float32)


def _thumb(rgb: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.resize(g, (32, 16), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()


@dataclass
class LapFit:
    recording: str
    frames: int
    closing_error: float        # thumbnail distance last-vs-first, relative to first-vs-second
    sum_shift_px: float
    focal_px: float


def fit_focal_from_lap(rec_dir: str | Path) -> LapFit | None:
    """Focal length from a recording that closes a lap (None when its last frame does not look
    like its first one)."""
    rec = read_recording(rec_dir)
    rgbs = [read_image(r.center) for r in rec.rows]
    thumbs = [_thumb(x) for x in rgbs]
    d_close = float(np.abs(thumbs[-1] - thumbs[0]).mean())
    d_next = float(np.abs(thumbs[1] - thumbs[0]).mean())
    closing = d_close / max(d_next, 1e-6)
    du = far_shift_px([_gray_far(x) for x in rgbs])
    total = float(du.sum())
    if closing > 1.5 or abs(total) < 100:
        return None
    # solve sum(atan(du / f)) = 2*pi by bisection (sign: counter-clockwise laps give du > 0)
    target = 2 * math.pi * np.sign(total)
    lo, hi = 20.0, 2000.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if abs(np.arctan(du / mid).sum()) > abs(target):
            lo = mid
        else:
            hi = mid
    return LapFit(rec.name, len(rgbs), closing, total, 0.5 * (lo + hi))


def _minimize(fun, x0: list[float], steps: list[float], sweeps: int = 6) -> tuple[list[float], float]:
    """Coordinate descent with shrinking steps (a few smooth parameters, no SciPy needed)."""
    x = list(x0)
    best = fun(x)
    for _ in range(sweeps):
        for i in range(len(x)):
            improved = True
            while improved:
                improved = False
                for sign in (-1, 1):
                    cand = list(x)
                    cand[i] += sign * steps[i]
                    v = fun(cand)
                    if v < best:
                        x, best, improved = cand, v, True
                        break
        steps = [s / 2 for s in steps]
    return x, best


def side_triplets(rec_dirs, every: int, limit: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(center, left, right) frames of every `every`-th row that has both side frames, at most
    `limit` per recording (None: all)."""
    out = []
    for d in rec_dirs:
        rows = [r for r in read_recording(d).rows[::every] if r.left is not None and r.right is not None]
        out += [(read_image(r.center), read_image(r.left), read_image(r.right)) for r in rows[:limit]]
    return out


def side_error_ratio(cam: CameraModel, triplets, offset_heights: float | None = None) -> tuple[float, float]:
    """(warped, unwarped) mean road error of center->left and center->right over triplets."""
    s = cam.side_offset_heights if offset_heights is None else offset_heights
    unit = cam.with_(height_m=1.0, side_offset_m=s)
    vs = ViewSynthesizer(unit, rows=ROAD_ROWS)
    e = e0 = 0.0
    for c, left, right in triplets:
        e += road_error(vs.warp(c, lateral_m=-s), left, ROAD_ROWS)
        e += road_error(vs.warp(c, lateral_m=+s), right, ROAD_ROWS)
        e0 += road_error(c, left, ROAD_ROWS) + road_error(c, right, ROAD_ROWS)
    return e, e0


def fit_side_cameras(focal_px: float, triplets) -> tuple[float, float, float]:
    """(horizon_row, side offset in camera heights, error ratio warped/unwarped)."""
    def fun(x):
        cam = CameraModel(focal_px=focal_px, horizon_row=x[0], height_m=1.0, side_offset_m=x[1], hood_row=HOOD_ROW)
        e, e0 = side_error_ratio(cam, triplets)
        return e / e0
    (horizon, s), ratio = _minimize(fun, [60.0, 0.6], [4.0, 0.2])
    return horizon, s, ratio


def forward_pairs(rec_dirs, every: int, max_abs_steering: float = 0.05, min_speed_mph: float = 10.0):
    """(frame k, frame k+1, forward distance m, yaw rad) for straight-ish, moving pairs."""
    out = []
    for d in rec_dirs:
        rows = read_recording(d).rows
        for k in range(0, len(rows) - 1, every):
            a, b = rows[k], rows[k + 1]
            ta, tb = frame_timestamp_s(a.center), frame_timestamp_s(b.center)
            if ta is None or tb is None or not 0.02 < tb - ta < 0.5:
                continue
            if abs(a.steering) > max_abs_steering or a.speed_mph < min_speed_mph:
                continue
            fa, fb = read_image(a.center), read_image(b.center)
            out.append((fa, fb, 0.5 * (a.speed_mph + b.speed_mph) * MPS_PER_MPH * (tb - ta),
                        float(far_shift_px([_gray_far(fa), _gray_far(fb)])[0])))
    return out


def forward_error(cam: CameraModel, pairs, height_m: float) -> tuple[float, float]:
    c = cam.with_(height_m=height_m)
    vs = ViewSynthesizer(c, rows=ROAD_ROWS)
    e = e0 = 0.0
    for fa, fb, dist_m, du in pairs:
        yaw = -math.atan(du / c.focal_px)
        e += road_error(vs.warp(fa, forward_m=dist_m, yaw_rad=yaw), fb, ROAD_ROWS)
        e0 += road_error(fa, fb, ROAD_ROWS)
    return e, e0


def fit_height(cam: CameraModel, pairs) -> tuple[float, float]:
    """(camera height m, error ratio warped/unwarped) from forward motion."""
    grid = np.arange(0.5, 4.01, 0.1)
    errs = [forward_error(cam, pairs, h)[0] for h in grid]
    i = int(np.argmin(errs))
    (h,), _ = _minimize(lambda x: forward_error(cam, pairs, x[0])[0] if x[0] > 0.1 else 1e18,
                        [float(grid[i])], [0.05], sweeps=4)
    e, e0 = forward_error(cam, pairs, h)
    return h, e / e0


def fit_wheelbase(rec_dirs, focal_px: float, smooth_frames: int = 5, delays=range(-3, 7)) -> dict:
    """Effective wheelbase (m) and steering delay (frames) that best explain the measured yaw
    per frame by the recorded steering through the built-in car's actuator.

    yaw_k = v_k * integral(tan(wheel)) / L + c, least squares on both series smoothed over
    `smooth_frames` (the per-frame yaw and keyboard steering are both noisy). The intercept c
    absorbs a slow drift seen at zero recorded steering; the closed loop only needs the
    response to steering differences (1/L), where c cancels.
    """
    kernel = np.ones(smooth_frames) / smooth_frames
    yaws, drives = [], []
    for d in rec_dirs:
        rows = read_recording(d).rows
        ts = np.array([frame_timestamp_s(r.center) for r in rows], dtype=float)
        du = far_shift_px([_gray_far(read_image(r.center)) for r in rows])
        dt = np.diff(ts)
        v = np.array([r.speed_mph for r in rows]) * MPS_PER_MPH
        steer = np.array([r.steering for r in rows])
        act = SteeringActuator()
        act.reset(steer[0])
        drive = np.empty(len(rows) - 1)                   # v * integral tan(wheel) dt, per frame
        for i in range(len(rows) - 1):
            _, integral = act.advance_tan(steer[i], max(0.0, min(dt[i], 0.5)))
            drive[i] = v[i] * integral
        ok = (dt > 0.02) & (dt < 0.5) & (v[:-1] > 3.0)
        yaws.append(np.convolve(-np.arctan(du / focal_px), kernel, "same")[ok])
        drives.append([np.convolve(np.roll(drive, lag), kernel, "same")[ok] for lag in delays])
    yaw = np.concatenate(yaws)
    fits = []
    for j, lag in enumerate(delays):
        x = np.concatenate([dr[j] for dr in drives])
        A = np.vstack([x, np.ones_like(x)]).T
        (slope, intercept), *_ = np.linalg.lstsq(A, yaw, rcond=None)
        r = float(np.corrcoef(x, yaw)[0, 1])
        fits.append((r, lag, float(slope), float(intercept)))
    r, lag, slope, intercept = max(fits)
    return {"wheelbase_m": 1.0 / slope if slope > 0 else None, "delay_frames": lag,
            "correlation": r, "intercept_rad_per_frame": intercept, "pairs": int(yaw.size),
            "smooth_frames": smooth_frames,
            "correlation_by_delay": {str(f[1]): round(f[0], 4) for f in fits}}


def calibrate(rec_dirs, every: int = 20) -> dict:
    started = time.perf_counter()
    laps = [fit for fit in (fit_focal_from_lap(d) for d in rec_dirs) if fit is not None]
    if not laps:
        raise SystemExit("calibrate: no recording closes a lap (its last frame must match its first); "
                         "the focal length needs one")
    focal = float(np.median([lap.focal_px for lap in laps]))
    triplets = side_triplets(rec_dirs, every)
    horizon, s_heights, side_ratio = fit_side_cameras(focal, triplets)
    cam = CameraModel(focal_px=focal, horizon_row=horizon, height_m=1.0, side_offset_m=s_heights, hood_row=HOOD_ROW)
    pairs = forward_pairs(rec_dirs, every=max(1, every // 4))
    height_m, fwd_ratio = fit_height(cam, pairs)
    cam = cam.with_(height_m=height_m, side_offset_m=s_heights * height_m)
    wheel = fit_wheelbase(rec_dirs, focal)
    return {
        "camera": cam.to_dict(),
        "car": {"wheelbase_m": wheel["wheelbase_m"], "delay_frames": wheel["delay_frames"]},
        "fit": {
            "recordings": [str(Path(d).name) for d in rec_dirs],
            "laps": [lap.__dict__ for lap in laps],
            "side_cameras": {"triplets": len(triplets), "error_ratio_warped_vs_unwarped": side_ratio,
                             "offset_camera_heights": s_heights},
            "forward_motion": {"pairs": len(pairs), "error_ratio_warped_vs_unwarped": fwd_ratio},
            "wheelbase": wheel,
            "seconds": time.perf_counter() - started,
        },
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.calibrate", description=__doc__.split("\n\n")[0])
    p.add_argument("recordings", nargs="+", help="recording folders (driving_log.csv + IMG/)")
    p.add_argument("--out", default=str(CALIBRATION_FILE), help="JSON to write (default: the package's calibration)")
    p.add_argument("--every", type=int, default=20, help="use every N-th row for the photometric fits")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = calibrate(args.recordings, every=args.every)
    text = json.dumps(result, indent=2, allow_nan=False)
    tmp = Path(args.out).with_suffix(".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(args.out)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
