"""The road's own curvature under each recorded frame, as the steering that follows it.

The driver's steering is the curvature of the driver's path, not of the road: a keyboard driver's
pulses and drift across the lane are in it. The road truth (models.evaluation.road) says how the
car's heading relative to the road changed, and the path's heading follows from the recorded
steering (the loop's PathGeometry: bicycle model, arcs between frames). Their difference is the
road's heading:

    road heading(i) = path heading(i) - heading relative to the road(i)      (rad, + right)

and over the arc from frame j to frame k the road's mean curvature is the change of that heading
divided by the arc. Taken over a window of about `window_m` metres centred on each frame, between
the first and the last frame in it whose road heading is known and at least `min_span_m` apart (and
in the same recorded segment), and turned into steering (atan(L kappa) / 25 deg), that is a
feed-forward for the frame that has the road's bends and not the driver's wander. NaN where it
cannot be told. docs/closedloop.md, "What a picture can show of the feed-forward".
"""
from __future__ import annotations

import math

import numpy as np

from models.core.vehicle import MAX_STEER_ANGLE_DEG, clamp_steering

DEFAULT_WINDOW_M = 15.0


def road_curvature_steering(arc_m: np.ndarray, path_heading_rad: np.ndarray, segment: np.ndarray,
                            road_heading_rel_rad: np.ndarray, wheelbase_m: float,
                            window_m: float = DEFAULT_WINDOW_M, min_span_m: float | None = None) -> np.ndarray:
    """Per frame, the steering (normalized, +-1 = +-25 deg) that follows the road's mean curvature
    over the window centred on it; NaN where no two frames of its segment with a known road heading
    lie at least min_span_m (default half the window) apart within it.

    arc_m, path_heading_rad, segment: the driver's path per frame (PathGeometry.arc_m, .heading_rad,
    .segment: arc and heading from the segment's start). road_heading_rel_rad: the camera's heading
    relative to the road per frame (+ yawed right), NaN where unknown."""
    arc = np.asarray(arc_m, np.float64)
    theta = np.asarray(path_heading_rad, np.float64)
    seg = np.asarray(segment)
    psi = np.asarray(road_heading_rel_rad, np.float64)
    n = arc.size
    if not (theta.size == seg.size == psi.size == n):
        raise ValueError("road_curvature_steering: arc, heading, segment and road heading must have one entry per frame")
    if window_m <= 0:
        raise ValueError(f"window_m must be positive, got {window_m}")
    half = 0.5 * window_m
    min_span = half if min_span_m is None else float(min_span_m)
    road_theta = theta - psi                       # NaN where the road heading is unknown
    out = np.full(n, np.nan)
    known = np.isfinite(road_theta)
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    for a, b in zip(starts, np.r_[starts[1:], n]):
        s, idx = arc[a:b], np.flatnonzero(known[a:b])
        if idx.size < 2:
            continue
        ks = s[idx]                                # arcs of the known frames, increasing
        lo = np.searchsorted(ks, s - half, side="left")
        hi = np.searchsorted(ks, s + half, side="right") - 1
        for i in np.flatnonzero(hi > lo):         # at least two known frames in the window
            j, k = a + idx[lo[i]], a + idx[hi[i]]
            span = arc[k] - arc[j]
            if span < min_span:
                continue
            kappa = (road_theta[k] - road_theta[j]) / span
            out[a + i] = clamp_steering(math.degrees(math.atan(kappa * wheelbase_m)) / MAX_STEER_ANGLE_DEG)
    return out
