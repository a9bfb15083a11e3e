"""Where the car is on the road: the camera's offset from the road's centre line, its heading
relative to the road and the road's width, read from one recorded frame (or a whole recording).

    python -m models.road REC [REC ...] [--camera center|left|right] --json OUT
        [--estimator lines|net] [--road-net CKPT [CKPT ...]] [--road-mirror] [--road-filter straight|curves]

How a frame is read (`estimate_frame`):
1. Painted lines and curbs are picked out by colour: yellow edge lines (lake, and the
   mountain-style jungle recordings), white lines brighter than the asphalt beside them (the
   jungle's edge lines and dashed centre line; top-hat filter along each image row) and the
   red stripes of the lake's curbs.
2. Each such pixel below the horizon is put on the road plane through the calibrated camera
   (`models.evaluation.camera.ground_points`): a bird's-eye view of the road rows, 3-12 m ahead.
3. The road's lines are near-parallel curves X = a + b Z + c Z^2 (X right, Z ahead of the
   camera, metres). A search over a shared slope b and curvature c finds the (b, c) under which
   the points pile up on the fewest lateral positions a (a Hough transform); each pile is a
   line, then refitted on its own pixels (its own a and b, `_refine`).
4. The two lines that bound the road are chosen (the nearest strong line left and right of the
   camera whose distance is a plausible road width; a white line with asphalt on both sides is
   the jungle's centre line, and then the centre). offset = -(centre at Z = 0) cos(heading)
   (the camera is that far right of the centre), heading = -atan(mean slope of the two edges)
   (road lines that lean left mean the car is yawed right), width = (a_right - a_left)
   cos(heading). One edge only: the recording's own median two-edge width, at a lower confidence.
5. Frames without two consistent lines (the lake's bridge, dirt shoulders, sharp curves with a
   single edge in view, no road) are unknown: offset None, confidence 0.

A single frame knows where the road's centre passes a few metres ahead far better than the
direction it runs in (its heading is off by ~0.08 rad, and the offset at the camera by 2-3 m
times that). `estimate_recording` therefore smooths the readings over the recording with the
car's own motion (models.evaluation.road_filter: the heading is what makes the offset move,
v sin(heading)), and reports a row as known only when the smoothed offset's standard deviation
is at most UNKNOWN_SD_M; the confidence falls from 1 to 0.5 as that deviation grows to it.
--road-filter picks the filter's settings (models.evaluation.road_filter.ROAD_FILTERS: straight,
the default, or curves, which follows a bend the driver steers through).

Accuracy (benchmarks/road_validation.py, docs/closedloop.md): see there; single frames
(`estimate_frame`, --raw) are several times less accurate than the smoothed estimate.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M, CameraModel, ground_points
from models.evaluation.road_filter import ROAD_FILTERS, RoadFilter
from models.core.preprocess import FRAME_HEIGHT, FRAME_WIDTH, read_image
from models.recordings.drivelog import CAMERAS, frame_timestamp_s, read_recording
from models.core.vehicle import MAX_STEER_ANGLE_DEG, MPS_PER_MPH, clamp_steering

log = logging.getLogger(__name__)

NEAR_M, FAR_M = 3.0, 12.0        # ground band used (distance ahead of the camera)
MAX_LATERAL_M = 12.0              # lateral half-width of the bird's-eye view
BIN_M = 0.1                       # lateral histogram bin
MIN_LINE_PIXELS = 12              # a line needs at least this many pixels...
MIN_LINE_SPAN_M = 2.5             # ...spread over at least this much road length
ROAD_WIDTH_RANGE_M = (5.0, 13.0)  # plausible road widths between the two edge lines
DEFAULT_WIDTH_M = 8.0             # one-edge frames without a recording median
WIDTH_TOLERANCE_M = 1.5           # two edges this much wider or narrower than the recording's median: not the road
UNKNOWN_SD_M = 0.3                # a smoothed offset less sure than this (its sd) is unknown
_OWN_CURVATURE_SPAN_M = math.inf  # lines keep the Hough curvature: own ones made the heading noisier
MAX_WHITE_LINES = 5               # more strong white "lines" within 6 m than this: a texture
MAX_HEADING_RAD = 0.35            # a larger heading reading is taken as a misread (or a sharp curve)


@dataclass(frozen=True)
class RoadPose:
    """The camera's pose relative to the road (None = unknown)."""

    offset_m: float | None      # lateral offset from the road centre line, + = right
    heading_rad: float | None   # car heading relative to the road, + = yawed right (clockwise from above)
    road_width_m: float | None
    confidence: float           # 0..1

    @property
    def known(self) -> bool:
        return self.offset_m is not None


UNKNOWN = RoadPose(None, None, None, 0.0)


@dataclass(frozen=True)
class Line:
    a_m: float          # lateral position at the camera (Z = 0)
    pixels: int
    span_m: float       # road length it covers
    fill: float         # share of the image rows it spans that hold its pixels (dashed ~0.5, solid ~1)
    yellow: float       # share of yellow pixels
    red: float          # share of red (curb) pixels
    road_left: float    # share of asphalt-grey pixels in the band 0.4-1.5 m left of it
    road_right: float   # ... and right of it
    slope: float = 0.0  # dX/dZ at the camera (its own fit; the frame's shared one before that)

    @property
    def is_centre_line(self) -> bool:
        """A white line with road on both sides (the jungle's dashed centre line)."""
        return self.yellow < 0.5 and self.red < 0.3 and min(self.road_left, self.road_right) >= 0.6


@dataclass(frozen=True)
class FrameLines:
    """What one frame shows: the lines and their shared slope and curvature."""

    lines: tuple[Line, ...]
    slope: float         # b: dX/dZ at the camera
    curvature: float     # c: X = a + bZ + cZ^2 (1/m, half the road's curvature)


# --- step 1 and 2: line pixels on the road plane ------------------------------------------------

class _Grid:
    """The ground coordinates of every road pixel of the frame, for one camera (cached)."""

    def __init__(self, cam: CameraModel):
        v, u = np.mgrid[0:FRAME_HEIGHT, 0:FRAME_WIDTH].astype(float)
        x, z = ground_points(cam, u, v)
        ok = np.isfinite(z) & (z >= NEAR_M) & (z <= FAR_M) & (np.abs(x) <= MAX_LATERAL_M)
        ok[cam.hood_row - 2:] = False
        rows = np.nonzero(ok.any(axis=1))[0]
        self.r0, self.r1 = int(rows[0]), int(rows[-1]) + 1
        self.ok = ok[self.r0:self.r1]
        self.x = x[self.r0:self.r1]
        self.z = z[self.r0:self.r1]
        self.v = v[self.r0:self.r1].astype(np.int16)


_GRIDS: dict[CameraModel, _Grid] = {}


def _grid(cam: CameraModel) -> _Grid:
    g = _GRIDS.get(cam)
    if g is None:
        g = _GRIDS[cam] = _Grid(cam)
    return g


def line_masks(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yellow, white, red) boolean masks of painted lines and curb stripes: thin structures
    (top-hat along the row) that stand out from the surface beside them, so that yellow grass
    and bright sand are not taken for lines."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    thin = cv2.getStructuringElement(cv2.MORPH_RECT, (_TOPHAT_PX, 1))
    yellowish = np.where((h >= 15) & (h <= 32), s, 0).astype(np.uint8)
    yellow = (cv2.morphologyEx(yellowish, cv2.MORPH_TOPHAT, thin) >= 30) & (s >= 50) & (v >= 90)
    red = ((h <= 8) | (h >= 170)) & (s >= 80) & (v >= 70)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    white = (cv2.morphologyEx(gray, cv2.MORPH_TOPHAT, thin) >= 40) & (s <= 45) & (v >= 170)
    return yellow, white, red


_TOPHAT_PX = 21


def line_points(rgb: np.ndarray, cam: CameraModel):
    """(X_m, Z_m, kind, image row) of every line pixel on the road plane (kind 0 white,
    1 yellow, 2 red), and (X_m, Z_m, asphalt) of every road-plane pixel (asphalt: grey, not a
    line)."""
    g = _grid(cam)
    band = rgb[g.r0:g.r1]
    yellow, white, red = (m & g.ok for m in line_masks(band))
    kind = np.full(yellow.shape, -1, np.int8)
    kind[white] = 0
    kind[red] = 2
    kind[yellow] = 1
    sel = kind >= 0
    hsv = cv2.cvtColor(np.ascontiguousarray(band), cv2.COLOR_RGB2HSV)
    asphalt = (hsv[..., 1] <= 45) & (hsv[..., 2] >= 40) & ~sel
    return (g.x[sel], g.z[sel], kind[sel], g.v[sel]), (g.x[g.ok], g.z[g.ok], asphalt[g.ok])


# --- step 3: the parallel lines -------------------------------------------------------------------

_SLOPES = np.arange(-0.6, 0.6001, 0.03)
_CURVS = np.arange(-0.02, 0.02001, 0.002)
_NBINS = int(round(2 * MAX_LATERAL_M / BIN_M))


def _best_slope_curvature(x: np.ndarray, z: np.ndarray, slopes: np.ndarray, curvs: np.ndarray):
    """(b, c, histogram of a) maximizing the histogram's sum of squares (the peakiest piles)."""
    bb, cc = np.meshgrid(slopes, curvs, indexing="ij")
    bb, cc = bb.ravel(), cc.ravel()
    a = x[None, :] - bb[:, None] * z[None, :] - cc[:, None] * (z * z)[None, :]
    idx = np.floor((a + MAX_LATERAL_M) / BIN_M).astype(np.int64)
    ok = (idx >= 0) & (idx < _NBINS)
    flat = (np.arange(len(bb))[:, None] * _NBINS + idx)[ok]
    hist = np.bincount(flat, minlength=len(bb) * _NBINS).reshape(len(bb), _NBINS).astype(float)
    # smooth by 3 bins so a line that straddles two bins scores as one
    sm = hist[:, :-2] + hist[:, 1:-1] + hist[:, 2:]
    score = (sm * sm).sum(axis=1)
    k = int(np.argmax(score))
    return float(bb[k]), float(cc[k]), hist[k]


def find_lines(rgb: np.ndarray, cam: CameraModel | None = None) -> FrameLines | None:
    """The frame's painted lines (step 3), or None when too few line pixels are seen."""
    cam = cam or UNITY_CAMERA
    (x, z, kind, vrow), (gx, gz, asphalt) = line_points(rgb, cam)
    if len(x) < 2 * MIN_LINE_PIXELS:
        return None
    if len(x) > 3000:   # plenty: subsample for the search (the refit below uses all)
        pick = np.random.default_rng(0).choice(len(x), 3000, replace=False)
        xs, zs = x[pick], z[pick]
    else:
        xs, zs = x, z
    b, c, _ = _best_slope_curvature(xs, zs, _SLOPES, _CURVS)
    b, c, _ = _best_slope_curvature(xs, zs, b + np.arange(-0.03, 0.0301, 0.006),
                                    c + np.arange(-0.004, 0.00401, 0.001))
    a = x - b * z - c * z * z
    idx = np.floor((a + MAX_LATERAL_M) / BIN_M).astype(np.int64)
    ok = (idx >= 0) & (idx < _NBINS)
    hist = np.bincount(idx[ok], minlength=_NBINS).astype(float)
    sm = np.convolve(hist, np.ones(3), mode="same")
    ga = gx - b * gz - c * gz * gz
    lines: list[Line] = []
    members: list[np.ndarray] = []
    taken = np.zeros(_NBINS, bool)
    for i in np.argsort(-sm):
        if sm[i] < MIN_LINE_PIXELS:
            break
        if taken[max(0, i - 5):i + 6].any():
            continue
        taken[i] = True
        centre = -MAX_LATERAL_M + (i + 0.5) * BIN_M
        near = np.abs(a - centre) <= 0.3
        if near.sum() < MIN_LINE_PIXELS:
            continue
        zs_line = z[near]
        span = float(zs_line.max() - zs_line.min())
        if span < MIN_LINE_SPAN_M:
            continue
        rows_hit = vrow[near]
        fill = np.unique(rows_hit).size / float(rows_hit.max() - rows_hit.min() + 1)
        k = kind[near]
        a_line = float(np.median(a[near]))
        in_span = (gz >= zs_line.min()) & (gz <= zs_line.max())
        sides = []
        for lo, hi in ((a_line - 1.5, a_line - 0.4), (a_line + 0.4, a_line + 1.5)):
            m = in_span & (ga >= lo) & (ga <= hi)
            sides.append(float(asphalt[m].mean()) if m.sum() >= 20 else 0.0)
        lines.append(Line(a_m=a_line, pixels=int(near.sum()), span_m=span,
                          fill=fill,
                          yellow=float(np.mean(k == 1)), red=float(np.mean(k == 2)),
                          road_left=sides[0], road_right=sides[1]))
        members.append(np.nonzero(near)[0])
    if lines:
        lines, b, c = _refine(lines, members, x, z, b, c)
    lines.sort(key=lambda ln: ln.a_m)
    return FrameLines(tuple(lines), b, c)


def _refine(lines: list[Line], members: list[np.ndarray], x: np.ndarray, z: np.ndarray,
            b: float, c: float) -> tuple[list[Line], float, float]:
    """Each strong line refitted on its own pixels, X = a_k + b_k Z + c_k Z^2, three times over:
    its pixels are re-collected within 0.3 m of its own curve each time, so the fit converges
    to the whole line whatever the Hough grid's shared (b, c) was (the road's lines are not
    exactly parallel curves in the bird's-eye view, and a shared slope would make each line's
    position at the camera depend on which part of it is in view). Lines spanning less than
    _OWN_CURVATURE_SPAN_M keep the shared curvature (all of them: a line's own curvature made
    the side cameras' headings disagree more, 0.065 against 0.055 rad median). The frame's
    slope and curvature are the pixel-weighted means."""
    out = list(lines)
    bs, cs, ws = [], [], []
    for k, ln in enumerate(lines):
        m = members[k]
        if ln.pixels < 25:
            out[k] = replace(ln, a_m=float(np.median(x[m] - b * z[m] - c * z[m] ** 2)), slope=b)
            continue
        coef = (float(np.median(x[m] - b * z[m] - c * z[m] ** 2)), b, c)
        for _ in range(3):
            zz, xx = z[m], x[m]
            if len(m) < 8:
                break
            if zz.max() - zz.min() >= _OWN_CURVATURE_SPAN_M:
                A = np.stack([np.ones_like(zz), zz, zz * zz], axis=1)
                coef = tuple(np.linalg.lstsq(A, xx, rcond=None)[0])
            else:
                A = np.stack([np.ones_like(zz), zz], axis=1)
                a_k, b_k = np.linalg.lstsq(A, xx - coef[2] * zz * zz, rcond=None)[0]
                coef = (a_k, b_k, coef[2])
            pred = coef[0] + coef[1] * z + coef[2] * z * z
            m = np.nonzero(np.abs(x - pred) <= 0.3)[0]
        out[k] = replace(ln, a_m=float(coef[0]), slope=float(coef[1]))
        bs.append(coef[1])
        cs.append(coef[2])
        ws.append(ln.pixels)
    if ws:
        w = np.asarray(ws, float)
        b = float(np.dot(bs, w) / w.sum())
        c = float(np.dot(cs, w) / w.sum())
    return out, b, c


# --- step 4 and 5: the road from its lines --------------------------------------------------------

def _colour(ln: Line) -> str:
    return "yellow" if ln.yellow >= 0.5 else "red" if ln.red >= 0.3 else "white"


def _side(edges: list[Line], sign: int) -> list[Line]:
    """The edge candidates on one side of the camera, nearest first, without fragments: a line
    with less than 40 % of the pixels of the strongest line of its own colour on that side (a
    lake curb's red stripes outnumber the yellow line inside it, which is the edge)."""
    side = [ln for ln in edges if ln.a_m * sign > 0]
    top: dict[str, int] = {}
    for ln in side:
        top[_colour(ln)] = max(top.get(_colour(ln), 0), ln.pixels)
    return sorted((ln for ln in side if ln.pixels >= 0.4 * top[_colour(ln)]), key=lambda ln: abs(ln.a_m))


def pose_from_lines(fl: FrameLines | None, width_prior_m: float | None = None,
                    width_range_m: tuple[float, float] = ROAD_WIDTH_RANGE_M) -> RoadPose:
    """The road's centre, heading and width from a frame's lines (UNKNOWN when they do not
    bound a road).

    Edges are the nearest strong lines left and right of the camera whose distance is a
    plausible road width (yellow ones only when yellow lines are seen on both sides: the lake's
    asphalt texture makes weak white streaks); a white line with asphalt on both sides is a
    centre line (the jungle's). The centre is, in this order: a centre line between two edges;
    the middle of two edges; a centre line half a plausible lane from an edge; one edge and the
    width prior (if given). width_range_m: the widths taken as plausible."""
    if fl is None or not fl.lines:
        return UNKNOWN
    heading = -math.atan(fl.slope)
    if abs(heading) > MAX_HEADING_RAD:
        return UNKNOWN
    cos_h = math.cos(heading)
    strong = [ln for ln in fl.lines if ln.pixels >= 25 and ln.span_m >= 3.0 and ln.fill >= 0.5]
    if sum(_colour(ln) == "white" and abs(ln.a_m) < 6.0 for ln in strong) > MAX_WHITE_LINES:
        return UNKNOWN      # a texture, not lines: the lake bridge's cobbles
    yellow = [ln for ln in strong if ln.yellow >= 0.5 or ln.red >= 0.3]
    if any(ln.a_m < 0 for ln in yellow) and any(ln.a_m > 0 for ln in yellow):
        strong = yellow
    centres = [ln for ln in strong if ln.is_centre_line]
    edges = [ln for ln in strong if not ln.is_centre_line]
    lo, hi = width_range_m
    # nearest first, skipping fragments (a line with less than 40 % of the pixels of the
    # strongest one on its side)
    left = _side(edges, -1)
    right = _side(edges, +1)
    L = R = None
    for cand_l in left[:3]:
        for cand_r in right[:3]:
            if lo <= (cand_r.a_m - cand_l.a_m) * cos_h <= hi:
                L, R = cand_l, cand_r
                break
        if L is not None:
            break
    if L is not None:
        w = (R.a_m - L.a_m) * cos_h
        mid = [m for m in centres if L.a_m + 0.3 * (R.a_m - L.a_m) < m.a_m < R.a_m - 0.3 * (R.a_m - L.a_m)]
        centre = mid[0].a_m if mid else 0.5 * (L.a_m + R.a_m)
        conf = min(1.0, 0.5 + 0.5 * min(L.span_m, R.span_m) / 12.0)
        # the road's direction is the mean of its two edges' (not weighted by pixels: a curb's
        # many pixels would pull it to one side's misfit)
        heading = -math.atan(0.5 * (L.slope + R.slope))
        cos_h = math.cos(heading)
        return RoadPose(offset_m=-centre * cos_h, heading_rad=heading, road_width_m=w, confidence=conf)
    for c in sorted(centres, key=lambda ln: -ln.pixels):
        near = [e for e in edges if lo / 2 <= abs(e.a_m - c.a_m) * cos_h <= hi / 2
                and (e.a_m - c.a_m) * e.a_m > 0]          # the edge lies beyond the centre line
        if near:
            e = min(near, key=lambda ln: abs(ln.a_m))
            return RoadPose(offset_m=-c.a_m * cos_h, heading_rad=heading,
                            road_width_m=2 * abs(e.a_m - c.a_m) * cos_h, confidence=0.6)
    if width_prior_m is None:
        return UNKNOWN
    solid = [ln for ln in edges if ln.span_m >= 5.0 and ln.fill >= 0.7]
    if not solid:
        return UNKNOWN
    e = max(solid, key=lambda ln: ln.pixels)
    # which side of the road is it: the side its asphalt lies on
    if e.road_right > e.road_left:
        centre = e.a_m + 0.5 * width_prior_m / cos_h
    else:
        centre = e.a_m - 0.5 * width_prior_m / cos_h
    return RoadPose(offset_m=-centre * cos_h, heading_rad=heading, road_width_m=None, confidence=0.3)


def estimate_frame(rgb_320x160: np.ndarray, camera: CameraModel | None = None,
                   width_prior_m: float | None = None) -> RoadPose:
    """The road-relative pose of one 320x160 RGB frame, no time filter."""
    rgb = np.asarray(rgb_320x160)
    if rgb.ndim != 3 or rgb.shape[:2] != (FRAME_HEIGHT, FRAME_WIDTH) or rgb.shape[2] != 3:
        raise ValueError(f"expected a {FRAME_HEIGHT}x{FRAME_WIDTH}x3 RGB frame, got shape {rgb.shape}")
    return pose_from_lines(find_lines(np.ascontiguousarray(rgb, np.uint8), camera), width_prior_m)


# --- a recording: per-frame readings filtered with the car's motion --------------------------------

def read_shifted_views(rgb_320x160: np.ndarray, shifts_m, synthesizer) -> dict:
    """The offset change read on views of one frame synthesized `shift` metres to the side (a
    models.evaluation.camera.ViewSynthesizer): {shift: estimate(view).offset - estimate(frame).offset, or None
    where either reading is unknown}. Geometry makes it read `shift`; what it reads otherwise is the
    estimator's own error (benchmarks/road_validation.py, tests/test_road.py)."""
    base = estimate_frame(rgb_320x160)
    out = {}
    for shift in shifts_m:
        moved = estimate_frame(synthesizer.warp(rgb_320x160, lateral_m=shift).copy()) if base.known else None
        out[shift] = moved.offset_m - base.offset_m if moved is not None and moved.known else None
    return out

def motion_per_row(rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed (m/s), front wheel angle (rad) and time step (s, from the image names; 0.1 s where
    they do not say) of every row."""
    speeds = np.array([max(0.0, r.speed_mph) * MPS_PER_MPH for r in rows])
    steer = np.array([clamp_steering(r.steering) * math.radians(MAX_STEER_ANGLE_DEG) for r in rows])
    ts = [frame_timestamp_s(r.center) for r in rows]
    dts = np.zeros(len(rows))
    for i in range(1, len(rows)):
        dt = None if ts[i] is None or ts[i - 1] is None else ts[i] - ts[i - 1]
        dts[i] = dt if dt is not None and 0.0 < dt < 2.0 else 0.1
    return speeds, steer, dts


def smooth(readings: list[RoadPose], rows, filt: RoadFilter | None = None) -> list[RoadPose]:
    """The readings smoothed over time with the car's motion (models.evaluation.road_filter): a
    row is known when the smoothed offset's standard deviation is at most UNKNOWN_SD_M, and its
    confidence is 1 - 0.5 sd / UNKNOWN_SD_M (1 = certain, 0.5 = as unsure as a known row gets;
    benchmarks/road_validation.py shows how the error grows as it falls)."""
    if len(readings) != len(rows):
        raise ValueError(f"{len(readings)} readings for {len(rows)} rows")
    filt = filt or RoadFilter(wheelbase_m=UNITY_WHEELBASE_M)
    speeds, steer, dts = motion_per_row(rows)
    offs = np.array([np.nan if z.offset_m is None else z.offset_m for z in readings], float)
    hdgs = np.array([0.0 if z.heading_rad is None else z.heading_rad for z in readings], float)
    wts = np.array([z.confidence for z in readings], float)
    off, hdg, sd = filt.smooth(offs, hdgs, wts, speeds, steer, dts)
    out = []
    for i, z in enumerate(readings):
        if not math.isfinite(sd[i]) or sd[i] > UNKNOWN_SD_M:
            out.append(UNKNOWN)
            continue
        out.append(RoadPose(offset_m=float(off[i]), heading_rad=float(hdg[i]), road_width_m=z.road_width_m,
                            confidence=round(1.0 - 0.5 * float(sd[i]) / UNKNOWN_SD_M, 3)))
    return out


ESTIMATORS = ("lines", "net")


def estimate_recording(path, camera: str = "center", calibration: CameraModel | None = None,
                       filtered: bool = True, estimator: str = "lines", road_net=None,
                       road_filter: RoadFilter | None = None) -> list[RoadPose]:
    """One RoadPose per row of models.recordings.drivelog.read_recording(path), in that order (see
    estimate_rows)."""
    return estimate_rows(read_recording(path).rows, camera, calibration, filtered, estimator, road_net, road_filter)


def estimate_rows(rows, camera: str = "center", calibration: CameraModel | None = None,
                  filtered: bool = True, estimator: str = "lines", road_net=None,
                  road_filter: RoadFilter | None = None) -> list[RoadPose]:
    """One RoadPose per row, in order: every frame of the named camera read (`find_lines`,
    estimator="lines"; or the learned reader models.evaluation.road_net, estimator="net", with
    `road_net` a loaded RoadNet, by default checkpoints/road_net.pt), one-edge frames placed with
    these rows' own median width, then filtered over time (`smooth`; filtered=False: the raw
    readings). Rows without that camera's image, or whose image cannot be read, are unknown. The
    side cameras use the same camera model: their offset is what the validation checks."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    frames = []
    for r in rows:
        p = r.camera(camera)
        if p is None:
            frames.append(None)
            continue
        try:
            frames.append(read_image(p))
        except (OSError, ValueError) as e:
            log.warning("%s: %s", p, e)
            frames.append(None)
    readings = read_frames_by(frames, estimator, road_net, calibration)
    return smooth(readings, rows, road_filter) if filtered else readings


def add_estimator_args(ap: argparse.ArgumentParser, flag: str = "--estimator") -> None:
    """The command-line choice of estimator (`flag`, dest "estimator") and --road-net CKPT."""
    ap.add_argument(flag, dest="estimator", choices=ESTIMATORS, default="lines",
                    help="lines: painted lines and curbs (default); net: the learned RoadNet (models.road_net)")
    ap.add_argument("--road-net", metavar="CKPT", nargs="+", help="RoadNet checkpoint for the net estimator "
                    "(default checkpoints/road_net.pt); several: read as one ensemble (their mean, unsure "
                    "where they disagree: models.evaluation.road_net.EnsembleRoadNet)")
    ap.add_argument("--road-filter", choices=sorted(ROAD_FILTERS), default="straight",
                    help="the time filter's settings (models.evaluation.road_filter.ROAD_FILTERS): straight, "
                         "the settings of record (default), or curves, for roads that bend (the jungle)")
    ap.add_argument("--road-mirror", action="store_true",
                    help="the net estimator reads every frame and its mirror image and averages the two "
                         "(models.evaluation.road_net.MirroredRoadNet; two forward passes per frame)")


def estimator_from_args(args) -> dict:
    """estimate_rows / read_frames_by keywords from add_estimator_args' options, RoadNet loaded once
    (OSError / ValueError for a missing or wrong checkpoint)."""
    if args.estimator != "net":
        if getattr(args, "road_mirror", False):
            raise ValueError("--road-mirror reads frames with RoadNet: give the net estimator too")
        return {"estimator": "lines", "road_net": None}
    from models.evaluation.road_net import load_road_net
    return {"estimator": "net", "road_net": load_road_net(args.road_net, mirror=getattr(args, "road_mirror", False))}


def road_net_named(args):
    """The RoadNet checkpoint(s) --road-net names, as a run's record keeps them: None (the default
    one), one path, or a list of an ensemble's paths."""
    names = getattr(args, "road_net", None)
    if isinstance(names, list) and len(names) == 1:
        return names[0]
    return names


def estimate_keywords_from_args(args) -> dict:
    """estimate_rows' keywords from add_estimator_args' options: the estimator and its RoadNet
    (estimator_from_args) and the time filter (road_filter_from_args)."""
    return {**estimator_from_args(args), "road_filter": road_filter_from_args(args)}


def road_filter_named(name: str = "straight") -> RoadFilter:
    """The time filter `--road-filter NAME` means (models.evaluation.road_filter.ROAD_FILTERS), on
    the Unity car's wheelbase (as smooth's default)."""
    return replace(ROAD_FILTERS[name], wheelbase_m=UNITY_WHEELBASE_M)


def road_filter_from_args(args) -> RoadFilter:
    """The time filter named by add_estimator_args' --road-filter (straight where a parser has none)."""
    return road_filter_named(getattr(args, "road_filter", "straight"))


def read_frames_by(frames, estimator: str = "lines", road_net=None,
                   calibration: CameraModel | None = None) -> list[RoadPose]:
    """The per-frame readings of consecutive frames by the named estimator (see estimate_rows)."""
    if estimator == "net":
        from models.evaluation.road_net import load_road_net, read_frames_net
        readings = read_frames_net(frames, road_net if road_net is not None else load_road_net())
        return [UNKNOWN if z is None else RoadPose(*z) for z in readings]
    if estimator != "lines":
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    return read_frames(frames, calibration)


def read_frames(frames, calibration: CameraModel | None = None) -> list[RoadPose]:
    """The per-frame readings of consecutive 320x160 RGB frames (None: unknown). With at least 10
    two-edge frames, their median width W is the road's: every frame is read again taking only
    edge pairs within WIDTH_TOLERANCE_M of W (a lake road's yellow line and the outer line of the
    pale shoulder beyond it make a 10.8 m "road" otherwise), and one-edge frames are placed with
    W (DEFAULT_WIDTH_M when there are fewer)."""
    cam = calibration or UNITY_CAMERA
    found = [find_lines(np.ascontiguousarray(f, np.uint8), cam)
             if f is not None and f.shape == (FRAME_HEIGHT, FRAME_WIDTH, 3) else None for f in frames]
    first = [pose_from_lines(fl) for fl in found]
    widths = [p.road_width_m for p in first if p.road_width_m is not None]
    if len(widths) < 10:
        return [p if p.known else pose_from_lines(fl, DEFAULT_WIDTH_M) for p, fl in zip(first, found)]
    w = float(np.median(widths))
    span = (w - WIDTH_TOLERANCE_M, w + WIDTH_TOLERANCE_M)
    return [pose_from_lines(fl, w, span) for fl in found]


# --- the --json format ---------------------------------------------------------------------------

def _num(x: float | None, nd: int) -> float | None:
    return None if x is None else round(float(x), nd)


def write_json(poses: list[RoadPose], rows, out_path, camera: str = "center") -> None:
    """One object per CSV row, in order: image (file name of that camera's frame), offset_m
    (null when unknown), heading_rad, road_width_m, confidence."""
    Path(out_path).write_text(json.dumps(to_records(poses, rows, camera), indent=0) + "\n")


def to_records(poses: list[RoadPose], rows, camera: str = "center") -> list[dict]:
    """The --json objects of poses for rows (same length, same order)."""
    if len(poses) != len(rows):
        raise ValueError(f"{len(poses)} poses for {len(rows)} rows")
    out = []
    for p, r in zip(poses, rows):
        img = r.camera(camera) or r.center
        out.append({"image": Path(img).name, "offset_m": _num(p.offset_m, 3),
                    "heading_rad": _num(p.heading_rad, 4), "road_width_m": _num(p.road_width_m, 2),
                    "confidence": round(float(p.confidence), 3)})
    return out


def read_json(path) -> list[dict]:
    """The list written by write_json (or one recording's list from a several-recording file)."""
    data = json.loads(Path(path).read_text())
    if isinstance(data, dict):
        raise ValueError(f"{path} holds several recordings ({', '.join(data)}): read it with json and pick one")
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of per-row objects")
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.road", description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", metavar="REC", help="recording folder(s) or driving_log.csv")
    ap.add_argument("--camera", choices=CAMERAS, default="center")
    ap.add_argument("--json", required=True, metavar="OUT",
                    help="one REC: a list with one object per CSV row; several: a dict keyed by REC as given")
    ap.add_argument("--raw", action="store_true", help="per-frame readings, no time filter")
    add_estimator_args(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = {}
    try:
        how = estimate_keywords_from_args(args)
    except (OSError, ValueError) as e:
        print(f"models.evaluation.road: {e}", file=sys.stderr)
        return 2
    for rec in args.recordings:
        try:
            rows = read_recording(rec).rows
            poses = estimate_rows(rows, args.camera, filtered=not args.raw, **how)
        except (OSError, ValueError) as e:
            print(f"models.evaluation.road: {rec}: {e}", file=sys.stderr)
            return 2
        result[rec] = to_records(poses, rows, args.camera)
        known = sum(p.known for p in poses)
        log.info("%s: %d rows, offset known on %d (%.0f%%)", rec, len(rows), known, 100.0 * known / max(1, len(rows)))
    out = result[args.recordings[0]] if len(args.recordings) == 1 else result
    Path(args.json).write_text(json.dumps(out, indent=0) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
