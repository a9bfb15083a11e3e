"""models.evaluation.road on real frames: the side cameras' known offsets, synthesized views, unknown
frames, the recording API and the CLI's JSON."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from models.evaluation import road
from models.evaluation.road_filter import RoadFilter
from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer
from models.core.preprocess import read_image
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"
LAKE_SIDE = [FIX / "lake_a_40", FIX / "lake_w_10"]     # fixtures with left/right images


@pytest.fixture(scope="module")
def side_differences():
    """(left - centre, right - centre) offsets of the per-frame estimates where both are known."""
    dl, dr = [], []
    for rec in LAKE_SIDE:
        for r in read_recording(rec).rows:
            p = {c: road.estimate_frame(read_image(r.camera(c))) for c in ("left", "center", "right")}
            if p["center"].known and p["left"].known:
                dl.append(p["left"].offset_m - p["center"].offset_m)
            if p["center"].known and p["right"].known:
                dr.append(p["right"].offset_m - p["center"].offset_m)
    return np.array(dl), np.array(dr)


def test_the_side_cameras_read_their_known_offsets(side_differences):
    """The left camera is 0.806 m left of the centre one, the right 0.825 m right (Unity prefab):
    the estimates on their frames differ from the centre frame's by that much."""
    dl, dr = side_differences
    assert len(dl) >= 15 and len(dr) >= 15
    assert UNITY_CAMERA.camera_offset_m("left") == -0.806 and UNITY_CAMERA.camera_offset_m("right") == 0.825
    err = np.abs(np.concatenate([dl + 0.806, dr - 0.825]))
    assert np.median(err) < 0.3
    # the sign and size: left reads left, right reads right, each about 0.8 m
    assert -1.1 < np.median(dl) < -0.5 and 0.5 < np.median(dr) < 1.1


@pytest.fixture(scope="module")
def smoothed_side_errors():
    """(smoothed, raw) errors of left/right minus centre against the cameras' known spacing, each
    camera read and time-filtered on its own (models.evaluation.road.estimate_rows)."""
    out = {"smoothed": [], "raw": []}
    for rec in LAKE_SIDE:
        rows = read_recording(rec).rows
        raw = {c: road.estimate_rows(rows, c, filtered=False) for c in ("center", "left", "right")}
        for kind, est in (("raw", raw), ("smoothed", {c: road.smooth(raw[c], rows) for c in raw})):
            for i in range(len(rows)):
                for side in ("left", "right"):
                    if est["center"][i].known and est[side][i].known:
                        out[kind].append(est[side][i].offset_m - est["center"][i].offset_m
                                         - UNITY_CAMERA.camera_offset_m(side))
    return {k: np.abs(np.array(v)) for k, v in out.items()}


def test_the_time_filter_reads_the_side_cameras_spacing_to_a_few_centimetres(smoothed_side_errors):
    """Smoothed with the car's motion, each camera on its own, the side cameras read their known
    spacing (measured on these fixtures: median 0.04-0.05 m, p90 0.08-0.09 m; single frames:
    median 0.16-0.20 m, p90 0.4-1.0 m)."""
    sm, raw = smoothed_side_errors["smoothed"], smoothed_side_errors["raw"]
    assert len(sm) >= 40
    assert np.median(sm) < 0.10 and np.percentile(sm, 90) < 0.20
    assert np.median(sm) < 0.6 * np.median(raw)


def _drive(n: int, speed_mps: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """A car weaving across the lane: true offset and heading per 0.1 s row."""
    t = np.arange(n) * 0.1
    heading = 0.06 * np.sin(2 * np.pi * t / 6.0)
    offset = np.concatenate([[0.3], 0.3 + np.cumsum(speed_mps * 0.1 * np.sin(heading[:-1]))])
    return offset, heading


def test_the_filter_takes_the_heading_from_the_motion_not_from_the_noisy_frames():
    """Readings as the frames give them: the heading off by ~0.08 rad and the offset off by
    3 m times that (the lines are seen 3-12 m ahead): the smoothed offset is several times
    closer to the truth than the readings."""
    rng = np.random.default_rng(1)
    n, v = 120, 13.0
    offset, heading = _drive(n, v, rng)
    e_h = rng.normal(0.0, 0.08, n)
    read_off = offset - 3.0 * e_h + rng.normal(0.0, 0.05, n)
    read_hdg = heading + e_h
    off, hdg, sd = RoadFilter().smooth(read_off, read_hdg, np.ones(n), np.full(n, v), np.zeros(n), np.full(n, 0.1))
    raw_err = np.median(np.abs(read_off - offset))
    err = np.median(np.abs(off - offset))
    assert np.all(np.isfinite(off)) and err < 0.35 * raw_err
    assert np.median(np.abs(hdg - heading)) < 0.5 * np.median(np.abs(e_h))


def test_on_a_bend_the_curves_filter_follows_the_readings_the_straight_one_runs_off():
    """A driver holding a 25 m bend: the steering turns the car as fast as the road turns, so its
    pose on the road stays put (0.4 m right, heading 0). The straight filter takes the steering
    as turning the car on the road and the road's own curve as 0.05 rad/s of noise, so it drifts
    off its readings; the curves filter (--road-filter curves) and one that takes the driver's
    running mean steering as the road's curve (curve_rows) stay on them."""
    from dataclasses import replace
    from models.evaluation.road_filter import ROAD_FILTERS
    n, v, dt, wheelbase = 200, 9.0, 0.1, 2.93
    rng = np.random.default_rng(0)
    steer = np.full(n, math.atan(wheelbase / 25.0))
    read_off, read_hdg = 0.4 + rng.normal(0.0, 0.05, n), rng.normal(0.0, 0.03, n)
    p90 = {}
    for name, filt in (("straight", ROAD_FILTERS["straight"]), ("curves", ROAD_FILTERS["curves"]),
                       ("curve_rows", RoadFilter(curve_rows=15))):
        off, _, _ = replace(filt, wheelbase_m=wheelbase).smooth(read_off, read_hdg, np.ones(n), np.full(n, v),
                                                                 steer, np.full(n, dt))
        assert np.all(np.isfinite(off))
        p90[name] = float(np.percentile(np.abs(off - 0.4), 90))
    assert p90["curves"] < 0.1 and p90["curve_rows"] < 0.1
    assert p90["straight"] > 4 * max(p90["curves"], p90["curve_rows"])
    # a run shorter than the steering window: the mean is over the rows there are
    short = ROAD_FILTERS["curves"].steering_on_road(np.full(5, 0.2))
    np.testing.assert_allclose(short, 0.0, atol=1e-12)


def test_a_parked_car_does_not_grow_sure_of_its_repeated_misreading():
    """A standing car sees the same frame again and again, with the same error: the filter counts
    those frames as one, so its uncertainty stays that of a single reading, while a moving car's
    independent frames shrink it."""
    n = 60
    rng = np.random.default_rng(2)
    args = (np.full(n, 0.4), np.full(n, 0.05), np.ones(n))
    _, _, sd_parked = RoadFilter().smooth(*args, np.zeros(n), np.zeros(n), np.full(n, 0.1))
    offset, heading = _drive(n, 13.0, rng)
    _, _, sd_moving = RoadFilter().smooth(offset, heading, np.ones(n), np.full(n, 13.0), np.zeros(n), np.full(n, 0.1))
    assert np.median(sd_parked) > 2.0 * np.median(sd_moving)
    assert np.median(sd_parked) > 0.5 * math.hypot(0.10, 3.0 * 0.15)     # about one reading's sd
    # the estimator turns that into low confidence or unknown
    rows = read_recording(FIX / "lake_w_10").rows
    parked = [replace(r, speed_mph=0.0) for r in rows]
    raw = road.estimate_rows(rows, filtered=False)
    moving_conf = [p.confidence for p in road.smooth(raw, rows) if p.known]
    parked_conf = [p.confidence if p.known else 0.0 for p in road.smooth(raw, parked)]
    assert np.mean(parked_conf) < np.mean(moving_conf) - 0.2


def test_a_view_synthesized_at_a_known_offset_reads_that_offset():
    """Centre frames warped 0.8 m to either side (models.evaluation.camera) read about 0.8 m to that side
    of the recorded frame's reading (measured: median error 0.23 m on these frames; the
    estimator's misreads, not the geometry, which is exact)."""
    vs = ViewSynthesizer(UNITY_CAMERA)
    moved = {-0.8: [], 0.8: []}
    for r in read_recording(FIX / "lake_w_10").rows:
        rgb = read_image(r.center)
        for d, offset_change_m in road.read_shifted_views(rgb, tuple(moved), vs).items():
            if offset_change_m is not None:
                moved[d].append(offset_change_m)
    assert len(moved[-0.8]) >= 5 and len(moved[0.8]) >= 5
    err = np.abs(np.concatenate([np.array(moved[-0.8]) + 0.8, np.array(moved[0.8]) - 0.8]))
    assert np.median(err) < 0.35
    assert -1.2 < np.median(moved[-0.8]) < -0.4 and 0.4 < np.median(moved[0.8]) < 1.2


def test_frames_without_a_road_are_unknown():
    # the lake's bridge (no painted lines) at the start of lake_a_40, a uniform grey frame, noise
    rows = read_recording(FIX / "lake_a_40").rows
    bridge = [road.estimate_frame(read_image(r.center)) for r in rows[:3]]
    assert not any(p.known for p in bridge)
    grey = np.full((160, 320, 3), 128, np.uint8)
    noise = np.random.default_rng(0).integers(0, 256, (160, 320, 3), dtype=np.uint8)
    for frame in (grey, noise):
        p = road.estimate_frame(frame)
        assert p == road.UNKNOWN and p.offset_m is None and p.confidence == 0.0


def test_a_frame_of_the_wrong_shape_is_refused_in_one_line():
    with pytest.raises(ValueError, match="expected a 160x320x3 RGB frame"):
        road.estimate_frame(np.zeros((66, 200, 3), np.uint8))


def test_a_recording_gets_one_pose_per_row_in_order_and_the_filter_keeps_it_on_the_road():
    rec = FIX / "lake_w_10"
    rows = read_recording(rec).rows
    raw = road.estimate_recording(rec, filtered=False)
    poses = road.estimate_recording(rec)
    assert len(poses) == len(raw) == len(rows)
    known = [p for p in poses if p.known]
    assert len(known) >= 8
    assert all(-4.0 < p.offset_m < 4.0 and abs(p.heading_rad) < 0.4 and 0.0 < p.confidence <= 1.0 for p in known)
    with pytest.raises(ValueError, match="camera must be one of"):
        road.estimate_recording(rec, camera="rear")


def test_the_command_writes_one_object_per_csv_row(tmp_path):
    out = tmp_path / "road.json"
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--camera", "left",
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    data = road.read_json(out)
    rows = read_recording(FIX / "lake_w_10").rows
    assert [d["image"] for d in data] == [r.left.name for r in rows]
    for d in data:
        assert set(d) == {"image", "offset_m", "heading_rad", "road_width_m", "confidence"}
        assert (d["offset_m"] is None) == (d["heading_rad"] is None)
    # several recordings: a dict keyed by each REC as given
    out2 = tmp_path / "two.json"
    recs = [str(FIX / "lake_w_10"), str(FIX / "jungle_a_20")]
    assert subprocess.run([sys.executable, "-m", "models.road", *recs, "--json", str(out2)],
                          capture_output=True, text=True, timeout=300).returncode == 0
    both = json.loads(out2.read_text())
    assert list(both) == recs and len(both[recs[1]]) == 20
    with pytest.raises(ValueError, match="several recordings"):
        road.read_json(out2)


def test_write_json_round_trips(tmp_path):
    rows = read_recording(FIX / "lake_w_10").rows
    poses = [road.RoadPose(0.5, -0.02, 7.1, 0.9)] + [road.UNKNOWN] * (len(rows) - 1)
    road.write_json(poses, rows, tmp_path / "p.json")
    data = road.read_json(tmp_path / "p.json")
    assert data[0] == {"image": rows[0].center.name, "offset_m": 0.5, "heading_rad": -0.02, "road_width_m": 7.1,
                       "confidence": 0.9}
    assert data[1]["offset_m"] is None and len(data) == len(rows)
    with pytest.raises(ValueError):
        road.write_json(poses[:3], rows, tmp_path / "bad.json")


def test_the_command_refuses_a_missing_recording_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "models.road", str(tmp_path / "nope"), "--json", str(tmp_path / "o.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "nope" in proc.stderr


def _line(a_m: float, pixels: int) -> road.Line:
    """A solid yellow edge line seen over 8 m, with asphalt on its road side."""
    inner = a_m > 0
    return road.Line(a_m=a_m, pixels=pixels, span_m=8.0, fill=1.0, yellow=1.0, red=0.0,
                     road_left=1.0 if inner else 0.0, road_right=0.0 if inner else 1.0, slope=0.0)


def test_an_edge_pair_much_wider_than_the_recordings_road_is_not_taken():
    """The outer line of a pale shoulder 7.2 m left of the camera and the road's right edge 3.6 m
    right make a plausible-looking 10.8 m road; the recording's roads are 7.2 m wide, so with that
    width the pair is refused and the right edge (the nearer, stronger line) alone places the
    centre 3.6 m left of it."""
    lines = road.FrameLines((_line(-7.2, 150), _line(3.6, 300)), slope=0.0, curvature=0.0)
    wide = road.pose_from_lines(lines)
    assert wide.road_width_m == pytest.approx(10.8) and wide.offset_m == pytest.approx(1.8)
    w = 7.2
    narrow = road.pose_from_lines(lines, w, (w - road.WIDTH_TOLERANCE_M, w + road.WIDTH_TOLERANCE_M))
    assert narrow.known and narrow.offset_m == pytest.approx(0.0, abs=1e-9) and narrow.confidence < wide.confidence


def test_a_run_shorter_than_the_ambiguity_window_counts_its_own_rejected_readings():
    """The ambiguity count (rejected readings within 10 rows) of a 12-row run must be the one the
    same rows get inside a longer recording: rows of unknown road after the run change nothing
    before them. np.convolve(mode="same") returned 21 values for 12 rows, misaligned by 4."""
    from dataclasses import replace
    n, v, dt = 12, 9.0, 0.1
    rng = np.random.default_rng(3)
    read_off, read_hdg = 0.3 + rng.normal(0.0, 0.03, n), rng.normal(0.0, 0.01, n)
    read_off[-2:] = 2.5                                  # a misread the gate rejects
    filt = RoadFilter(max_coast_s=0.2)
    args = (np.ones(n), np.full(n, v), np.zeros(n), np.full(n, dt))
    off, _, sd = filt.smooth(read_off, read_hdg, *args)
    pad = 30
    long_off = np.concatenate([read_off, np.full(pad, np.nan)])
    long_hdg = np.concatenate([read_hdg, np.full(pad, np.nan)])
    long_args = tuple(np.concatenate([a, np.full(pad, a[0])]) for a in args)
    off_long, _, sd_long = filt.smooth(long_off, long_hdg, *long_args)
    np.testing.assert_allclose(off, off_long[:n])
    np.testing.assert_allclose(sd, sd_long[:n])
    _, _, sd_no_count = replace(filt, ambiguity_gain=0.0).smooth(read_off, read_hdg, *args)
    assert np.all(sd[: n - 2] > 1.2 * sd_no_count[: n - 2])    # every row sees the rejected readings
    # from 21 rows on, the count is the one np.convolve(mode="same") gave: the numbers of record stand
    from models.evaluation.road_filter import _window_sum
    flags = rng.random(60) < 0.3
    for m in (21, 22, 60):
        np.testing.assert_array_equal(_window_sum(flags[:m], 10),
                                      np.convolve(flags[:m].astype(float), np.ones(21), mode="same"))
