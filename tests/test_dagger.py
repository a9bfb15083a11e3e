"""DAgger views (`python -m models.dagger`, `models.train --dagger-states`): the states are where the
closed loop drove the model (a model that steers right leaves views warped to the right, from the
right camera once it is nearer); each becomes a sample of that camera's frame with that fixed view,
labelled toward the road centre, at training rows with road truth only; a states file from another
copy of a recording is refused; a real training run takes them in."""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.checkpoint import save_checkpoint
from models.core.registry import create_model, get_preprocess
from models.evaluation.camera import UNITY_CAMERA
from models.evaluation.closedloop import LoopConfig
from models.recordings.drivelog import read_recording
from models.training.augment import Anchor, AugmentConfig, anchored_steering, augment_with_pose, viewpoint
from models.training.dagger import collect_states, dagger_samples, main as dagger_main
from models.training.dataset import RoadPose, SteeringDataset
from models.training.train import TrainConfig, run_training

FIX = Path(__file__).parent / "fixtures"
REC = FIX / "lake_a_40"
LOOP = LoopConfig(speed_mph=10.0, side_views=True, heading_limit_rad=0.3)


def _road_json(path: Path, rec_dir: Path = REC) -> str:
    rows = read_recording(rec_dir).rows
    path.write_text(json.dumps([{"image": r.center.name, "offset_m": None if i % 5 == 0 else 0.2 * math.sin(i / 6),
                                 "heading_rad": 0.01, "road_width_m": 8.0, "confidence": 0.9}
                                for i, r in enumerate(rows)]))
    return str(path)


def _constant_model(path: Path, steering: float) -> str:
    """A LaksNet whose output is `steering` whatever it sees."""
    model = create_model("laksnet")
    last = model.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(steering)
    save_checkpoint(path, model, "laksnet", {}, get_preprocess("laksnet"), {"purpose": "test"})
    return str(path)


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dagger")
    road = _road_json(tmp / "road.json")
    return {s: collect_states(_constant_model(tmp / f"c{s}.pt", s), [str(REC)], [road], LOOP)
            for s in (-0.3, 0.3)}, road


def _camera_pose(state: dict) -> float:
    return UNITY_CAMERA.camera_offset_m(state["camera"]) + state["lateral_m"]


def test_the_states_are_where_the_model_drove_the_car(states):
    by_steering, _ = states
    rows = read_recording(REC).rows
    for steering, data in by_steering.items():
        rec = data["recordings"][REC.name]
        got = rec["states"]
        assert data["format"] == "laksnet-dagger-states" and data["judge"] == "road_centre"
        assert len(got) > 0.8 * len(rows)                     # one state per frame shown
        assert all(s["image"] == rows[s["row"]].center.name for s in got)
        side = np.sign(steering)
        places = np.array([_camera_pose(s) for s in got])
        # steering one way drives the car that way off the recorded path; the view comes from the
        # camera nearest to it, so no warp is much more than half the cameras' spacing
        assert side * places.mean() > 0.3, (steering, places.mean())
        assert {s["camera"] for s in got} >= {"center", "right" if side > 0 else "left"}
        span = (UNITY_CAMERA.camera_offset_m("left"), UNITY_CAMERA.camera_offset_m("right"))
        assert all(abs(s["lateral_m"]) <= 0.42 for s, x in zip(got, places) if span[0] <= x <= span[1])
        yaws = np.array([s["yaw_rad"] for s in got])
        assert side * yaws.mean() > 0.02                      # and yawed that way


def test_each_state_becomes_a_sample_of_its_camera_with_its_view_labelled_toward_the_road(states, tmp_path):
    by_steering, road_path = states
    path = tmp_path / "s.json"
    path.write_text(json.dumps(by_steering[0.3]))
    rows = read_recording(REC).rows
    train_rows = rows[::2]                                    # the others: validation or skipped rows
    road_list = json.loads(Path(road_path).read_text())
    road = {(REC.name, r.row_index): None if e["offset_m"] is None else RoadPose(e["offset_m"], e["heading_rad"])
            for r, e in zip(rows, road_list)}
    samples = dagger_samples([str(path)], train_rows, road, return_distance_m=7.0)
    states_by_row = {s["row"]: s for s in by_steering[0.3]["recordings"][REC.name]["states"]}
    expected = [k for k in states_by_row if k % 2 == 0 and road[(REC.name, k)] is not None]
    assert sorted(s.row_index for s in samples) == sorted(expected) and samples
    for s in samples:
        st = states_by_row[s.row_index]
        pose = road[(REC.name, s.row_index)]
        assert s.camera == st["camera"] and s.path == rows[s.row_index].camera(st["camera"])
        assert s.view == (st["lateral_m"], st["yaw_rad"])
        assert s.anchor.lateral_m == pytest.approx(pose.offset_m + UNITY_CAMERA.camera_offset_m(st["camera"]))
        assert s.steering == pytest.approx(anchored_steering(s.anchor, *s.view, return_distance_m=7.0))
    # a view moved and turned to the right of its frame is steered back left more than the frame itself
    right = [s for s in samples if s.view[0] > 0.1 and s.view[1] > 0.0]
    assert right and all(s.steering < anchored_steering(s.anchor, return_distance_m=7.0) for s in right)

    other = json.loads(path.read_text())
    other["recordings"][REC.name]["states"][0]["image"] = "center_other.jpg"
    other["recordings"][REC.name]["states"][0]["row"] = 0
    bad = tmp_path / "other.json"
    bad.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another copy of the recording"):
        dagger_samples([str(bad)], rows, road, 7.0)
    (tmp_path / "not.json").write_text("[]")
    with pytest.raises(ValueError, match="not a DAgger states file"):
        dagger_samples([str(tmp_path / "not.json")], rows, road, 7.0)


def test_a_fixed_view_is_synthesized_every_time_even_without_augmentation():
    spec = get_preprocess("laksnet")
    img = np.random.default_rng(0).integers(0, 255, (*spec.input_hw, 3), dtype=np.uint8)
    anchor = Anchor(0.05, 0.4, 0.02)
    cfg = AugmentConfig(**{**AugmentConfig.none().to_dict(), "return_distance_m": 7.0})
    out, label, pose = augment_with_pose(img, 0.0, cfg, np.random.default_rng(1), spec=spec, anchor=anchor,
                                         view=(0.3, -0.1))
    want, want_label = viewpoint(img, 0.0, spec, 0.3, -0.1, 7.0, anchor=anchor)
    assert np.array_equal(out, want) and label == pytest.approx(want_label)
    assert pose.lateral_m == pytest.approx(0.7) and pose.yaw_rad == pytest.approx(-0.08)
    assert not np.array_equal(out, img)


def _config(out: Path, road: str, **kw) -> TrainConfig:
    base = dict(data=[str(REC)], arch="laksnet", epochs=1, batch_size=16, out=str(out), seed=3,
                val_fraction=0.25, block_rows=5, guard_rows=1, threads=1, progress=False, plot=False,
                side_labels="geometric", label_anchor="road", road_json=[road])
    base.update(kw)
    return TrainConfig(**base)


def test_a_training_run_takes_the_views_in(states, tmp_path, caplog):
    by_steering, road = states
    path = tmp_path / "s.json"
    path.write_text(json.dumps(by_steering[-0.3]))
    torch.set_num_threads(1)
    plain = run_training(_config(tmp_path / "plain.pt", road))
    with caplog.at_level(logging.INFO, logger="models.training.train"):
        result = run_training(_config(tmp_path / "dagger.pt", road, dagger_states=[str(path)]))
    assert plain.finished and result.finished
    added = [int(r.getMessage().split()[1]) for r in caplog.records if r.getMessage().startswith("DAgger:")]
    assert added and added[0] > 5
    prov = [torch.load(p, weights_only=True)["provenance"] for p in (tmp_path / "plain.pt", tmp_path / "dagger.pt")]
    assert prov[1]["train_samples"] == prov[0]["train_samples"] + added[0]
    assert prov[1]["keys"]["data"] != prov[0]["keys"]["data"]
    with pytest.raises(ValueError, match="--dagger-states needs --label-anchor road"):
        run_training(_config(tmp_path / "x.pt", road, label_anchor="driver", road_json=[], dagger_states=[str(path)]))


def test_the_command_refuses_a_missing_checkpoint_in_one_line(tmp_path, capsys):
    road = _road_json(tmp_path / "road.json")
    assert dagger_main([str(tmp_path / "none.pt"), "--data", str(REC), "--road-json", road,
                        "--out", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("models.dagger:") and len(err.splitlines()) == 1
    assert not (tmp_path / "s.json").exists()


def test_a_dataset_sample_with_a_view_is_warped_in_the_dataset(tmp_path, states):
    by_steering, road_path = states
    path = tmp_path / "s.json"
    path.write_text(json.dumps(by_steering[0.3]))
    rows = read_recording(REC).rows
    road_list = json.loads(Path(road_path).read_text())
    road = {(REC.name, r.row_index): None if e["offset_m"] is None else RoadPose(e["offset_m"], e["heading_rad"])
            for r, e in zip(rows, road_list)}
    samples = dagger_samples([str(path)], rows, road, 7.0)[:3]
    spec = get_preprocess("laksnet")
    ds = SteeringDataset(samples, spec, AugmentConfig(**{**AugmentConfig.none().to_dict(), "return_distance_m": 7.0}))
    for i, s in enumerate(samples):
        img, label = ds[i]
        want, want_label = viewpoint(ds.images[i], 0.0, spec, *s.view, 7.0, anchor=s.anchor)
        assert np.array_equal(img.numpy(), want) and float(label) == pytest.approx(want_label, abs=1e-6)
