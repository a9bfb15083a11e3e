"""Closed-loop roads for the built-in simulator, modelled on the Udacity lake track.

World frame: x east, y north, metres; heading angles counter-clockwise from +x (radians).
A track is a closed center line sampled every ``SAMPLE_SPACING_M`` along its arc length,
driven in the direction of increasing arc length s. The asphalt is ``ROAD_WIDTH_M`` wide.

Sign convention (used everywhere in the simulator): the cross-track error is **positive when
the car is right of the center line** (looking along the driving direction), and a positive
heading error means the car points left of the road direction (counter-clockwise).

Named tracks: ``lake`` (the fixed default), ``unity_lake`` (the real lake track's layout, from the
Unity scene's waypoint circuit: see unity_lake_track) and tracks generated from fixed seeds. Training and
held-out sets are listed in TRAIN_TRACKS / HELDOUT_TRACKS so that a model can be tested on
roads it has never seen. ``make_track(seed=N)`` builds any other procedural track.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

ROAD_WIDTH_M = 8.0
HALF_WIDTH_M = ROAD_WIDTH_M / 2.0
SAMPLE_SPACING_M = 0.5
MIN_RADIUS_M = 14.0          # tightest bend a generated track may have
MIN_SEPARATION_M = 28.0      # distance between non-neighbouring parts of the road (center lines)
CURB_RADIUS_M = 80.0         # bends tighter than this get red-and-white curbs

# Wheel contact points in the car frame (forward, left), metres: the car is 1.8 m wide overall,
# wheel centers 0.8 m either side, axles 1.3 m ahead of / behind the car's reference point.
WHEEL_POINTS_M = ((1.3, 0.8), (1.3, -0.8), (-1.3, 0.8), (-1.3, -0.8))


HINT_WINDOW = 120            # samples searched either side of a hint (60 m)
_HINT_OFFSETS = np.arange(-HINT_WINDOW, HINT_WINDOW + 1)


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class TrackPoint:
    """Where a point lies relative to the track."""

    s_m: float            # arc length of the nearest center-line point, [0, length)
    cte_m: float          # signed cross-track error: + = right of center
    road_heading_rad: float
    index: int            # index of the nearest center-line sample
    curvature_1pm: float  # signed curvature at that point (+ = left turn)


class Track:
    """A closed center line with its geometry queries."""

    def __init__(self, name: str, points_m: np.ndarray, seed: int | None = None,
                 half_width_m: float = HALF_WIDTH_M, profile: str = "builtin"):
        """profile: the car/camera profile this track is driven with unless another is asked for
        (drive_server.sim.profile: 'builtin' for the invented tracks, 'unity' for unity_lake)."""
        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 16:
            raise ValueError("points_m must be an (N>=16, 2) array of a closed curve")
        self.name = name
        self.seed = seed
        self.profile = profile
        self.half_width_m = float(half_width_m)
        self.points = _resample_closed(pts, SAMPLE_SPACING_M)
        n = len(self.points)
        nxt = np.roll(self.points, -1, axis=0)
        seg = nxt - self.points
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.length_m = float(self.seg_len.sum())
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)[:-1]])
        # central-difference tangents
        d = np.roll(self.points, -1, axis=0) - np.roll(self.points, 1, axis=0)
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        self.tangent = np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)
        self.right = np.stack([self.tangent[:, 1], -self.tangent[:, 0]], axis=1)
        dh = wrap_angle(np.roll(self.heading, -1) - np.roll(self.heading, 1))
        self.curvature = dh / (2 * SAMPLE_SPACING_M)
        self.n = n
        self._seg_unit = seg / self.seg_len[:, None]

    # ------------------------------------------------------------------ geometry
    def locate(self, x_m: float, y_m: float) -> TrackPoint:
        """Nearest center-line point, signed cross-track error and road heading at (x, y)."""
        s, cte, idx = self.locate_many(np.array([[x_m, y_m]]))
        i = int(idx[0])
        return TrackPoint(float(s[0]), float(cte[0]), float(self.heading[i]), i,
                          float(self.curvature[i]))

    def locate_many(self, xy_m: np.ndarray, hint: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorized locate: (s_m, cte_m, index) arrays for an (M, 2) array of points.

        hint: index of a sample known to be near (the car's last one): only +-HINT_WINDOW
        samples around it are searched, which is exact for points on or near the road because
        other parts of the road are at least MIN_SEPARATION_M away.
        """
        q = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        if hint is None:
            d2 = ((q[:, None, :] - self.points[None, :, :]) ** 2).sum(axis=2)
            i = d2.argmin(axis=1)
        else:
            cand = (int(hint) + _HINT_OFFSETS) % self.n
            pc = self.points[cand]
            d2 = ((q[:, None, :] - pc[None, :, :]) ** 2).sum(axis=2)
            i = cand[d2.argmin(axis=1)]
        # refine on the two segments touching the nearest vertex
        best_s = np.empty(len(q))
        best_cte = np.empty(len(q))
        best_d = np.full(len(q), np.inf)
        for j in (i - 1) % self.n, i:
            a = self.points[j]
            u = self._seg_unit[j]
            rel = q - a
            t = np.clip((rel * u).sum(axis=1), 0.0, self.seg_len[j])
            foot = a + u * t[:, None]
            off = q - foot
            dist = np.hypot(off[:, 0], off[:, 1])
            better = dist < best_d
            right = np.stack([u[:, 1], -u[:, 0]], axis=1)
            cte = (off * right).sum(axis=1)
            best_d = np.where(better, dist, best_d)
            best_cte = np.where(better, cte, best_cte)
            best_s = np.where(better, (self.s[j] + t) % self.length_m, best_s)
        return best_s, best_cte, i

    def heading_error(self, heading_rad: float, index: int) -> float:
        """Car heading minus road heading, wrapped to [-pi, pi) (+ = pointing left of the road)."""
        return float(wrap_angle(heading_rad - self.heading[index]))

    def wheel_ctes(self, x_m: float, y_m: float, heading_rad: float, hint: int | None = None,
                   wheel_points_m=WHEEL_POINTS_M) -> np.ndarray:
        """Signed cross-track errors of the wheel contact points ((forward, left) in the car
        frame; default: the built-in car's four)."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        pts = np.array([[x_m + c * f - s * l, y_m + s * f + c * l] for f, l in wheel_points_m])
        return self.locate_many(pts, hint)[1]

    def is_off_track(self, x_m: float, y_m: float, heading_rad: float, hint: int | None = None,
                     wheel_points_m=WHEEL_POINTS_M) -> bool:
        """True when a wheel's contact point has left the asphalt."""
        return bool(np.abs(self.wheel_ctes(x_m, y_m, heading_rad, hint, wheel_points_m)).max()
                    > self.half_width_m)

    def pose_at(self, s_m: float, cte_m: float = 0.0, heading_error_rad: float = 0.0
                ) -> tuple[float, float, float]:
        """World pose (x, y, heading) at arc length s, offset cte_m to the right."""
        s_m = s_m % self.length_m
        i = int(np.searchsorted(self.s, s_m, side="right") - 1) % self.n
        t = s_m - self.s[i]
        p = self.points[i] + self._seg_unit[i] * t
        r = np.array([self._seg_unit[i][1], -self._seg_unit[i][0]])
        p = p + r * cte_m
        return float(p[0]), float(p[1]), float(self.heading[i] + heading_error_rad)

    def point_at(self, s_m: float) -> np.ndarray:
        x, y, _ = self.pose_at(s_m)
        return np.array([x, y])

    def progress_delta(self, s_prev_m: float, s_now_m: float) -> float:
        """Signed distance travelled along the track between two arc lengths (handles wrap)."""
        d = (s_now_m - s_prev_m) % self.length_m
        return d - self.length_m if d > self.length_m / 2 else d

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        (x0, y0), (x1, y1) = self.points.min(axis=0), self.points.max(axis=0)
        return float(x0), float(y0), float(x1), float(y1)

    @property
    def min_radius_m(self) -> float:
        return float(1.0 / max(np.abs(self.curvature).max(), 1e-9))

    def describe(self) -> dict:
        return {"name": self.name, "seed": self.seed, "length_m": round(self.length_m, 1),
                "min_radius_m": round(self.min_radius_m, 1), "road_width_m": round(2 * self.half_width_m, 2),
                "profile": self.profile,
                "direction": "counter-clockwise" if self.signed_area() > 0 else "clockwise"}

    def signed_area(self) -> float:
        x, y = self.points[:, 0], self.points[:, 1]
        return float(0.5 * (x * np.roll(y, -1) - np.roll(x, -1) * y).sum())

    def self_check(self) -> None:
        """Raise ValueError unless the road is smooth enough and never comes near itself."""
        if self.min_radius_m < MIN_RADIUS_M:
            raise ValueError(f"{self.name}: bend radius {self.min_radius_m:.1f} m < {MIN_RADIUS_M} m")
        sep = min_separation_m(self.points, self.s, self.length_m)
        if sep < MIN_SEPARATION_M:
            raise ValueError(f"{self.name}: road comes within {sep:.1f} m of itself")


def min_separation_m(points: np.ndarray, s: np.ndarray, length_m: float,
                     neighbour_arc_m: float = 60.0) -> float:
    """Smallest distance between center-line points more than neighbour_arc_m apart in arc length."""
    best = np.inf
    step = 4   # every 2 m is plenty for the check
    p = points[::step]
    ss = s[::step]
    for k in range(0, len(p), 256):
        blk = p[k:k + 256]
        d = np.hypot(blk[:, None, 0] - p[None, :, 0], blk[:, None, 1] - p[None, :, 1])
        ds = np.abs(ss[k:k + 256, None] - ss[None, :])
        ds = np.minimum(ds, length_m - ds)
        d[ds < neighbour_arc_m] = np.inf
        best = min(best, float(d.min()))
    return best


def _resample_closed(pts: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a closed polyline at (almost) equal arc-length spacing."""
    closed = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(closed, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    n = max(16, int(round(total / spacing_m)))
    t = np.arange(n) * (total / n)
    return np.stack([np.interp(t, cum, closed[:, 0]), np.interp(t, cum, closed[:, 1])], axis=1)


def polar_track(name: str, radius_m: float, harmonics: list[tuple[int, float, float]],
                seed: int | None = None, clockwise: bool = False, samples: int = 4096) -> Track:
    """r(theta) = radius * (1 + sum a_k cos(k theta + phi_k)): a star-shaped curve (never crosses
    itself while r > 0), squashed/rotated by the harmonics into bends of varying radius."""
    theta = np.linspace(0.0, 2 * math.pi, samples, endpoint=False)
    r = np.ones_like(theta)
    for k, a, phi in harmonics:
        r += a * np.cos(k * theta + phi)
    if r.min() <= 0.2:
        raise ValueError(f"{name}: polar radius not positive")
    r *= radius_m
    pts = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
    if clockwise:
        pts = pts[::-1].copy()
    return Track(name, pts, seed=seed)


# The default track: a lake-track-like loop (about 1.0 km, tightest bend 27 m) with sweepers,
# tight bends and S-sections. Counter-clockwise, like the lake track's usual direction.
LAKE_HARMONICS = [(2, 0.2215, 4.693), (3, 0.1644, 4.594), (4, 0.1230, 5.620), (5, 0.0924, 2.655)]
LAKE_RADIUS_M = 137.0


def generate_track(seed: int, name: str | None = None, max_tries: int = 200) -> Track:
    """A procedural closed track from a seed: same seed, same track. Bends of varying radius,
    no bend tighter than MIN_RADIUS_M, no part of the road near another; either direction."""
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        radius = rng.uniform(110.0, 170.0)
        harmonics = []
        for k in range(2, 7):
            amp = rng.uniform(0.0, 0.32 / (k - 1) ** 0.9)
            harmonics.append((k, float(amp), float(rng.uniform(0, 2 * math.pi))))
        clockwise = bool(rng.integers(0, 2))
        try:
            track = polar_track(name or f"seed{seed}", radius, harmonics, seed=seed,
                                clockwise=clockwise)
            track.self_check()
        except ValueError:
            continue
        if track.min_radius_m > 60.0:   # want at least one real bend
            continue
        return track
    raise RuntimeError(f"no valid track for seed {seed} in {max_tries} tries")


# The real lake track (unity_lake): 7 m of asphalt (the invented tracks have 8 m), measured on
# Unity recordings between the yellow edge lines (benchmarks/unity_road_width.py, docs/simulator.md).
UNITY_LAKE_ROAD_WIDTH_M = 7.0
UNITY_LAKE_SUBSTEPS = 200     # Catmull-Rom samples per waypoint segment (~0.2 m apart), then resampled


def catmull_rom_circuit(points: np.ndarray, substeps: int = UNITY_LAKE_SUBSTEPS) -> np.ndarray:
    """The closed route of Unity's WaypointCircuit with smoothRoute on (Standard Assets,
    WaypointCircuit.cs): between waypoints k and k+1 the uniform Catmull-Rom spline of waypoints
    k-1, k, k+1, k+2, its parameter running 0..1 over the segment (Unity maps the route distance
    to it linearly by the chord length; the curve is the same). points: (N, D), returns
    (N * substeps, D), starting at waypoint 0."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    i = np.arange(substeps, dtype=np.float64)[:, None] / substeps
    out = []
    for k in range(n):
        p0, p1, p2, p3 = p[(k - 1) % n], p[k], p[(k + 1) % n], p[(k + 2) % n]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * i + (2 * p0 - 5 * p1 + 4 * p2 - p3) * i * i
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * i * i * i))
    return np.concatenate(out)


def unity_plane(xyz: np.ndarray) -> np.ndarray:
    """Unity world (x right, y up, z forward; left-handed) -> the simulator's plane (x east,
    y north, right-handed with z up): (x, z). Seen from above with x to the right and z up the
    page Unity's world is not mirrored (a positive yaw about Unity's y, a right turn, is
    clockwise there, as in the simulator), so no axis flips."""
    a = np.asarray(xyz, dtype=np.float64)
    return np.stack([a[..., 0], a[..., 2]], axis=-1)


def unity_yaw_to_heading(rotation_xyzw) -> float:
    """Heading (counter-clockwise from +x, radians) of a Unity object rotated about y only."""
    x, y, z, w = (float(v) for v in rotation_xyzw)
    yaw = 2.0 * math.atan2(y, w)           # Unity yaw: + turns +z toward +x (clockwise from above)
    return float(wrap_angle(math.pi / 2 - yaw))


def unity_lake_track() -> Track:
    """The real lake track's layout: the 28-waypoint circuit of the Unity lake scene
    (drive_server/sim/data/unity_lake.json, read from the simulator's source by
    drive_server.sim.unity_source), interpolated as Unity's WaypointCircuit does, driven in the
    circuit's order (counter-clockwise), with s = 0 at the scene's training-car start pose."""
    from drive_server.sim.unity_source import load

    data = load()
    circ = data["circuit"]
    world = np.array([w["local_xyz"] for w in circ["waypoints"]]) + np.array(circ["position_xyz"])
    route = catmull_rom_circuit(world) if circ["smooth_route"] else world
    pts = unity_plane(route)
    # start the sampled center line at the foot of the scene's car position
    car = unity_plane(np.array(data["start"]["position_xyz"]))
    pts = np.roll(pts, -int(np.argmin(((pts - car) ** 2).sum(axis=1))), axis=0)
    return Track("unity_lake", pts, half_width_m=UNITY_LAKE_ROAD_WIDTH_M / 2, profile="unity")


#: name -> seed of the named procedural tracks (None: a fixed track: lake, unity_lake).
NAMED_TRACKS: dict[str, int | None] = {
    "lake": None, "unity_lake": None,
    "meadow": 11, "dunes": 23, "ridge": 37, "pines": 41,       # training tracks
    "canyon": 101, "valley": 113, "coast": 127,                # held out
}
DEFAULT_TRACK = "lake"
TRAIN_TRACKS = ("lake", "meadow", "dunes", "ridge", "pines")
HELDOUT_TRACKS = ("canyon", "valley", "coast")
REAL_TRACKS = ("unity_lake",)      # layouts read from the Unity simulator (no bend-radius rule)


@lru_cache(maxsize=16)
def get_track(name: str | None = None, seed: int | None = None) -> Track:
    """A named track (default: 'lake') or, with seed, the procedural track of that seed."""
    if seed is not None and name is None:
        return generate_track(int(seed))
    name = name or DEFAULT_TRACK
    if name not in NAMED_TRACKS:
        if name.startswith("seed") and name[4:].isdigit():
            return generate_track(int(name[4:]))
        raise KeyError(f"unknown track {name!r}; known: {', '.join(NAMED_TRACKS)} or seedN")
    s = NAMED_TRACKS[name]
    if name == "unity_lake":
        return unity_lake_track()
    if s is None:
        track = polar_track("lake", LAKE_RADIUS_M, LAKE_HARMONICS)
        track.self_check()
        return track
    return generate_track(s, name=name)


def list_tracks() -> list[dict]:
    """Describe every named track, with its role (train / held-out)."""
    out = []
    for name in NAMED_TRACKS:
        d = get_track(name).describe()
        d["role"] = "train" if name in TRAIN_TRACKS else "held-out" if name in HELDOUT_TRACKS else "real layout"
        out.append(d)
    return out
