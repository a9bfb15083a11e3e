"""Road truth in built-in recordings, the wandering expert, and labels anchored on the road.

The recorder's road.json must be the simulator's own pose of each row (checked by rendering
the pose it states and comparing with the recorded frame); the wandering expert must wander
about +-1 m and stay on the road; road-anchored labels must steer a frame whose driver sat
right of centre back to the left where driver-anchored ones do not; a real training run with
--label-anchor road must work on real fixture frames.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from drive_server.sim.expert import KEY_RAMP_PER_STEP, ExpertDriver
from drive_server.sim.recorder import record, road_direction_rad, road_pose
from drive_server.sim.render import encode_jpeg
from drive_server.sim.world import World
from models.training.augment import Anchor, AugmentConfig, anchored_steering, augment
from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M
from models.core.checkpoint import load_checkpoint
from models.training.dataset import make_samples, read_road_json, road_truth
from models.core.preprocess import decode_jpeg
from models.recordings.drivelog import RecordingRow, read_recording
from models.core.registry import get_preprocess
from models.training.train import main as train_main
from models.core.vehicle import corrective_steering

FIX = Path(__file__).parent / "fixtures"
TRACK = "meadow"


@pytest.fixture(scope="module")
def wander_rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("wander")
    summary = record(out, track=TRACK, duration_s=6.0, expert_seed=2, line="wander")
    return out, summary


def _car_pose_from_road(world: World, entry: dict) -> tuple[float, float, float]:
    """The car pose whose center camera has the road pose `entry` states."""
    x, y, _ = world.track.pose_at(entry["s_m"], entry["offset_m"])
    h = road_direction_rad(world.track, entry["s_m"]) - entry["heading_rad"]
    cam = world.cameras["center"]
    c, s = math.cos(h), math.sin(h)
    return x - (c * cam.forward_m - s * cam.lateral_m), y - (s * cam.forward_m + c * cam.lateral_m), h


def test_road_json_has_one_entry_per_csv_row_in_order(wander_rec):
    out, summary = wander_rec
    entries = json.loads((out / "road.json").read_text())
    rows = read_recording(out).rows
    assert len(entries) == len(rows) == summary["rows"] > 80
    assert [e["image"] for e in entries] == [r.center.name for r in rows]
    for e in entries:
        assert set(e) >= {"image", "offset_m", "heading_rad", "road_width_m", "confidence"}
        assert e["confidence"] == 1.0 and e["road_width_m"] == 8.0 and abs(e["offset_m"]) < 3.5
    assert summary["road_json"] == str(out / "road.json")


def test_recorded_frame_is_the_frame_of_the_stated_road_pose(wander_rec):
    out, _ = wander_rec
    entries = json.loads((out / "road.json").read_text())
    rows = read_recording(out).rows
    world = World(TRACK)
    for k in (10, len(rows) // 2, len(rows) - 5):
        recorded = decode_jpeg(rows[k].center.read_bytes()).astype(np.float32)
        x, y, h = _car_pose_from_road(world, entries[k])
        same = decode_jpeg(encode_jpeg(world.renderer.render(x, y, h, "center"))).astype(np.float32)
        e = dict(entries[k], offset_m=entries[k]["offset_m"] + 0.3)
        x2, y2, h2 = _car_pose_from_road(world, e)
        shifted = decode_jpeg(encode_jpeg(world.renderer.render(x2, y2, h2, "center"))).astype(np.float32)
        err_same = float(np.abs(recorded - same).mean())
        err_shifted = float(np.abs(recorded - shifted).mean())
        assert err_same < 1.5 and err_same < 0.3 * err_shifted, (k, err_same, err_shifted)


def test_road_pose_reads_a_known_offset_and_heading():
    world = World(TRACK)
    world.reset(120.0, cte_m=0.7)
    p = road_pose(world)
    assert p["offset_m"] == pytest.approx(0.7, abs=0.02) and p["heading_rad"] == pytest.approx(0.0, abs=0.01)
    # yawed 0.1 rad left (the simulator's heading error > 0): the road pose says -0.1 (yawed left),
    # and the camera 0.4 m ahead of the car's reference point sits 0.04 m further left
    world.reset(120.0, cte_m=0.7, heading_error_rad=0.1)
    p = road_pose(world)
    assert p["heading_rad"] == pytest.approx(-0.1, abs=0.01)
    assert p["offset_m"] == pytest.approx(0.7 - world.cameras["center"].forward_m * math.sin(0.1), abs=0.02)


def test_appending_keeps_road_json_in_step_with_the_csv(tmp_path):
    record(tmp_path, track=TRACK, duration_s=1.0, expert_seed=1, line="centre")
    (tmp_path / "road.json").unlink()              # a recording made before road.json existed
    record(tmp_path, track=TRACK, duration_s=1.0, expert_seed=2, line="centre")
    rows = read_recording(tmp_path).rows
    entries = json.loads((tmp_path / "road.json").read_text())
    assert [e["image"] for e in entries] == [r.center.name for r in rows]
    n_old = sum(e["offset_m"] is None for e in entries)
    assert n_old == 15 and all(e["offset_m"] is not None for e in entries[n_old:])
    poses = read_road_json(tmp_path / "road.json", rows)
    assert sum(p is None for p in poses.values()) == n_old


def _drive(line: str, seconds: float, keyboard: bool = False, seed: int = 3):
    world = World(TRACK)
    world.reset(0.0, start_speed_mph=8.0)
    expert = ExpertDriver(seed=seed, perturb=False, line=line, keyboard=keyboard)
    cte, steer = [], []
    for _ in range(int(seconds / 0.05)):
        s, t = expert.act(world, 0.05)
        world.car.command(s, t)
        for _ in range(5):
            world.step_physics()
        cte.append(world.cte_m)
        steer.append(s)
    return np.asarray(cte), np.asarray(steer), world


def test_wandering_expert_wanders_about_a_metre_and_stays_on_the_road():
    cte, _, world = _drive("wander", 300.0)
    assert 0.7 < cte.std() < 1.3 and np.abs(cte).max() < 3.0
    assert not world.metrics.off_track
    centred, _, _ = _drive("centre", 60.0)
    assert centred.std() < 0.15


def test_keyboard_expert_steers_in_pulses_whose_mean_is_the_wanted_steering():
    cte, steer, world = _drive("centre", 60.0, keyboard=True)
    assert not world.metrics.off_track and np.abs(cte).max() < 1.5
    assert np.mean(steer == 0.0) > 0.3                          # released between pulses
    ramp = KEY_RAMP_PER_STEP * 0.05 / 0.02 / 3                  # three 1/60 s sub-steps per 0.05 s tick
    nonzero = np.abs(steer[steer != 0.0])
    assert np.allclose(nonzero / ramp, np.round(nonzero / ramp), atol=1e-6)   # whole ramp steps


def _row(steering: float, index: int, recording: str = "r") -> RecordingRow:
    p = Path(f"/x/IMG/center_{index}.jpg")
    return RecordingRow(p, p.with_name(f"left_{index}.jpg"), p.with_name(f"right_{index}.jpg"), steering,
                        0.2, 0.0, 10.0, index, index + 1, recording)


def test_a_driver_right_of_centre_gets_a_left_pulling_road_label_and_not_a_driver_label():
    from models.training.dataset import RoadPose
    rows = [_row(0.0, 0), _row(0.0, 1)]
    road = {("r", 0): RoadPose(0.8, 0.0, 8.0), ("r", 1): None}
    anchored = make_samples(rows, side_offset_m=0.9, return_distance_m=10.0, road=road)
    driver = make_samples(rows, side_offset_m=0.9, return_distance_m=10.0)
    a_center = next(s for s in anchored if s.row_index == 0 and s.camera == "center")
    d_center = next(s for s in driver if s.row_index == 0 and s.camera == "center")
    assert a_center.steering == pytest.approx(corrective_steering(0.0, 0.8, 0.0, UNITY_WHEELBASE_M, 10.0))
    assert a_center.steering < -0.05 and d_center.steering == 0.0
    # the left camera is 0.9 m left of the center one: 0.1 m left of the road centre, a slight right pull
    a_left = next(s for s in anchored if s.row_index == 0 and s.camera == "left")
    assert a_left.anchor.lateral_m == pytest.approx(-0.1) and a_left.steering > 0
    # a view synthesized 0.8 m left of this frame is on the centre line: straight ahead again
    assert anchored_steering(a_center.anchor, -0.8, 0.0, 10.0) == pytest.approx(0.0, abs=1e-9)
    # frames without road truth: driver labels by default, left out with "drop"
    unknown = [s for s in anchored if s.row_index == 1]
    assert len(unknown) == 3 and all(s.anchor is None for s in unknown)
    assert unknown[0].steering == 0.0
    dropped = make_samples(rows, side_offset_m=0.9, return_distance_m=10.0, road=road, road_unknown="drop")
    assert {s.row_index for s in dropped} == {0}
    with pytest.raises(ValueError):
        make_samples(rows, road=road, road_unknown="guess")


def test_frames_without_road_truth_can_be_left_out_on_one_track_only():
    """--road-unknown-track jungle=drop: a jungle recording's frames without truth go, a lake
    recording's keep their driver labels, and the frames with truth of both stay."""
    from models.training.dataset import RoadPose
    from models.training.train import parse_track_policies
    rows = [_row(0.1, 0, "lake_x"), _row(0.1, 1, "lake_x"), _row(0.1, 0, "jungle_x"), _row(0.1, 1, "jungle_x")]
    road = {("lake_x", 0): RoadPose(0.5, 0.0, 7.0), ("lake_x", 1): None,
            ("jungle_x", 0): RoadPose(2.0, 0.0, 9.0), ("jungle_x", 1): None}
    kept = {(s.recording, s.row_index) for s in make_samples(
        rows, side_offset_m=0.9, return_distance_m=7.0, road=road, road_unknown="driver",
        road_unknown_by_recording={"jungle_x": "drop"})}
    assert kept == {("lake_x", 0), ("lake_x", 1), ("jungle_x", 0)}
    # and the other way round: everything dropped but the lake recording's unknown frames
    kept = {(s.recording, s.row_index) for s in make_samples(
        rows, road=road, road_unknown="drop", road_unknown_by_recording={"lake_x": "driver"})}
    assert kept == {("lake_x", 0), ("lake_x", 1), ("jungle_x", 0)}
    with pytest.raises(ValueError, match="road_unknown"):
        make_samples(rows, road=road, road_unknown_by_recording={"jungle_x": "guess"})
    assert parse_track_policies(["jungle=drop", "lake=driver"]) == {"jungle": "drop", "lake": "driver"}
    for bad in (["jungle"], ["jungle=guess"], ["=drop"], ["jungle=drop", "jungle=driver"]):
        with pytest.raises(ValueError, match="--road-unknown-track"):
            parse_track_policies(bad)


def test_views_of_an_anchored_image_are_labelled_toward_the_road_centre():
    spec = get_preprocess("laksnet")
    img = np.full((*spec.input_hw, 3), 100, np.uint8)
    cfg = AugmentConfig(**{**AugmentConfig.none().to_dict(), "view_prob": 1.0})
    anchor = Anchor(0.05, 0.8, 0.02)
    _, label = augment(img, 0.0, cfg, np.random.default_rng(5), spec=spec, anchor=anchor)
    rng = np.random.default_rng(5)
    rng.random()
    lat, yaw = rng.uniform(-1.0, 1.0), rng.uniform(-0.1, 0.1)
    assert label == pytest.approx(anchored_steering(anchor, lat, yaw, 10.0), abs=1e-6)
    _, driver_label = augment(img, 0.05, cfg, np.random.default_rng(5), spec=spec)
    assert driver_label == pytest.approx(corrective_steering(0.05, lat, yaw, UNITY_WHEELBASE_M, 10.0), abs=1e-6)


def test_views_drawn_around_the_road_centre_show_a_lane_driver_s_frames_from_the_centre():
    """--view-around road: a driver 2.35 m right of the centre line (the jungle's lane drivers'
    median) gives views whose poses are drawn within 1 m / 0.1 rad of the centre and taken as far
    as the 2 m / 0.3 rad warp allows, labelled toward the centre; drawn around the recorded pose
    they never come within 1.35 m of it. Without road truth the draw stays around the recorded pose."""
    from models.training.augment import augment_with_pose
    spec = get_preprocess("laksnet")
    img = np.full((*spec.input_hw, 3), 100, np.uint8)
    base = {**AugmentConfig.none().to_dict(), "view_prob": 1.0}
    road, recorded = AugmentConfig(**{**base, "view_around": "road"}), AugmentConfig(**base)
    anchor = Anchor(0.05, 2.35, 0.05)
    poses, near_centre = [], 0
    for seed in range(200):
        _, label, pose = augment_with_pose(img, 0.0, road, np.random.default_rng(seed), spec=spec, anchor=anchor)
        warp_m, warp_rad = pose.lateral_m - anchor.lateral_m, pose.yaw_rad - anchor.yaw_rad
        assert abs(warp_m) <= 2.0 + 1e-9 and abs(warp_rad) <= 0.3 + 1e-9
        assert label == pytest.approx(float(np.clip(anchored_steering(anchor, warp_m, warp_rad, 10.0), -1, 1)), abs=1e-6)
        # drawn in [-1, 1] m of the centre; the 2 m warp reaches no closer than 0.35 m
        assert 0.35 - 1e-9 <= pose.lateral_m <= 1.0 + 1e-9 and abs(pose.yaw_rad) <= 0.1 + 1e-9
        near_centre += pose.lateral_m < 0.36
        rng = np.random.default_rng(seed)
        _, _, around = augment_with_pose(img, 0.0, recorded, rng, spec=spec, anchor=anchor)
        poses.append(around.lateral_m)
    assert 100 < near_centre < 170                        # two thirds of the draws ask for more than 2 m
    assert min(poses) >= 2.35 - 1.0 - 1e-9                # the recorded draw never comes within 1.35 m
    _, label_none, _ = augment_with_pose(img, 0.05, road, np.random.default_rng(5), spec=spec)
    _, label_rec, _ = augment_with_pose(img, 0.05, recorded, np.random.default_rng(5), spec=spec)
    assert label_none == label_rec                        # no anchor: around the recorded pose
    with pytest.raises(ValueError, match="view_around"):
        AugmentConfig(view_around="centre")
    with pytest.raises(ValueError, match="must be > 0"):
        AugmentConfig(view_max_lateral_m=-2.0)


def test_road_json_of_another_recording_is_refused(tmp_path):
    rec = read_recording(FIX / "lake_w_10")
    bad = [{"image": "center_1999.jpg", "offset_m": 0.1, "heading_rad": 0.0, "road_width_m": 8, "confidence": 1}
           for _ in rec.rows]
    (tmp_path / "road.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="entry 0"):
        read_road_json(tmp_path / "road.json", rec.rows)
    (tmp_path / "short.json").write_text(json.dumps(bad[:3]))
    with pytest.raises(ValueError, match="entries"):
        road_truth([rec], [str(tmp_path / "short.json")])


def _fixture_road_json(path: Path, rec_dir: Path) -> int:
    """A road.json for a fixture: every 4th frame unknown (as a real estimator has them)."""
    rows = read_recording(rec_dir).rows
    entries = [{"image": r.center.name, "offset_m": None if i % 4 == 0 else 0.5 * math.sin(i / 5),
                "heading_rad": 0.01, "road_width_m": 8.0, "confidence": 0.9} for i, r in enumerate(rows)]
    path.write_text(json.dumps(entries))
    return sum(e["offset_m"] is not None for e in entries)


def test_tiny_training_run_with_road_anchored_labels(tmp_path):
    torch.set_num_threads(1)
    road = tmp_path / "road.json"
    known = _fixture_road_json(road, FIX / "lake_a_40")
    common = ["--data", str(FIX / "lake_a_40"), "--road-json", str(road), "--label-anchor", "road",
              "--epochs", "1", "--no-progress", "--threads", "1", "--cache-dir", "memory", "--val-fraction", "0",
              "--side-labels", "geometric", "--batch-size", "16"]
    out = tmp_path / "road.pt"
    assert train_main(common + ["--out", str(out), "--view-around", "road"]) == 0
    p = load_checkpoint(out).provenance
    assert p["label_anchor"] == "road" and p["road_unknown"] == "driver" and p["road_json"] == [str(road)]
    assert p["augment"]["view_around"] == "road" and p["augment"]["view_max_lateral_m"] == 2.0
    no_anchor = [a for a in common if a not in ("--label-anchor", "road")]
    assert train_main(no_anchor + ["--view-around", "road", "--out", str(tmp_path / "no.pt")]) == 2
    assert not (tmp_path / "no.pt").exists()       # refused, not trained around the recorded pose
    assert train_main(no_anchor + ["--road-unknown", "drop", "--out", str(tmp_path / "no.pt")]) == 2
    assert not (tmp_path / "no.pt").exists()       # refused, not a run that drops nothing
    assert p["road_truth_samples"] == 3 * known and p["train_samples"] == 3 * 40
    assert math.isfinite(p["final_train_loss"])
    out2 = tmp_path / "drop.pt"
    assert train_main(common + ["--road-unknown", "drop", "--out", str(out2)]) == 0
    p2 = load_checkpoint(out2).provenance
    assert p2["train_samples"] == p2["road_truth_samples"] == 3 * known
    # the same, asked for the fixture's track only (lake_a_40 is a lake recording)
    out_track = tmp_path / "drop_lake.pt"
    assert train_main(common + ["--road-unknown-track", "lake=drop", "--out", str(out_track)]) == 0
    p_track = load_checkpoint(out_track).provenance
    assert p_track["road_unknown_track"] == {"lake": "drop"} and p_track["road_unknown"] == "driver"
    assert p_track["train_samples"] == p_track["road_truth_samples"] == 3 * known
    assert train_main(common + ["--road-unknown-track", "moon=drop", "--out", str(tmp_path / "moon.pt")]) == 2
    # poses below --road-min-confidence (the fixture's are all 0.9) count as unknown: driver labels
    out3 = tmp_path / "confident.pt"
    assert train_main(common + ["--road-min-confidence", "0.95", "--out", str(out3)]) == 0
    p3 = load_checkpoint(out3).provenance
    assert p3["road_min_confidence"] == 0.95 and p3["road_truth_samples"] == 0 and p3["train_samples"] == 3 * 40
    assert UNITY_CAMERA.side_offset_m > 0


def test_road_truth_below_the_minimum_confidence_is_unknown(tmp_path):
    rec = read_recording(FIX / "lake_w_10")
    confidences = [0.3, 0.5, 0.79, 0.8, 0.95] * (len(rec.rows) // 5 + 1)
    entries = [{"image": r.center.name, "offset_m": 0.2, "heading_rad": 0.0, "road_width_m": 8.0,
                "confidence": confidences[i]} for i, r in enumerate(rec.rows)]
    (tmp_path / "road.json").write_text(json.dumps(entries))
    everything = road_truth([rec], [str(tmp_path / "road.json")])
    confident = road_truth([rec], [str(tmp_path / "road.json")], min_confidence=0.8)
    assert all(pose is not None for pose in everything.values())
    known = {k[1] for k, pose in confident.items() if pose is not None}
    assert known == {r.row_index for r in rec.rows if confidences[r.row_index] >= 0.8}
    assert all(pose.confidence >= 0.8 for pose in confident.values() if pose is not None)
