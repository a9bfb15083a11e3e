"""models.road on real frames: the side cameras' known offsets, synthesized views, unknown
frames, the recording API and the CLI's JSON."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models import road
from models.camera import UNITY_CAMERA, ViewSynthesizer
from models.preprocess import read_image
from models.recordings import read_recording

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


def test_a_view_synthesized_at_a_known_offset_reads_that_offset():
    """Centre frames warped 0.8 m to either side (models.camera) read about 0.8 m to that side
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
