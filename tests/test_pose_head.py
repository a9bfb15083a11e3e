"""The training-only road-pose head (`models.train --aux-pose-weight`): each view's pose target is the
road truth plus the synthesized shift (mirrored by a flip); the head trains the shared layers but
stays out of the checkpoint; a run resumed from its state goes on with the same head."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.checkpoint import load_checkpoint, read_checkpoint_dict
from models.core.registry import create_model, get_preprocess
from models.recordings.drivelog import read_recording
from models.training.augment import Anchor, AugmentConfig, augment, augment_with_pose
from models.training.pose_head import POSE_SCALE, PoseAuxNet, pose_loss
from models.training.train import TrainConfig, read_state_file, run_training

FIX = Path(__file__).parent / "fixtures"
AUG = AugmentConfig(view_prob=0.5, jpeg_prob=0.3, blur_prob=0.2)


def test_a_views_pose_is_the_frames_road_pose_plus_its_shift_and_a_flip_mirrors_it():
    spec = get_preprocess("laksnet")
    img = np.random.default_rng(0).integers(0, 255, (*spec.input_hw, 3), dtype=np.uint8)
    anchor = Anchor(0.05, 0.8, 0.02)
    base = AugmentConfig.none().to_dict()
    view = AugmentConfig(**{**base, "view_prob": 1.0})
    out, label, pose = augment_with_pose(img, 0.0, view, np.random.default_rng(5), spec=spec, anchor=anchor)
    rng = np.random.default_rng(5)
    rng.random()
    lat, yaw = rng.uniform(-1.0, 1.0), rng.uniform(-0.1, 0.1)
    assert pose.lateral_m == pytest.approx(0.8 + lat) and pose.yaw_rad == pytest.approx(0.02 + yaw)
    out2, label2 = augment(img, 0.0, view, np.random.default_rng(5), spec=spec, anchor=anchor)
    assert np.array_equal(out, out2) and label == label2            # the same draws as augment()
    flipped = AugmentConfig(**{**base, "flip_prob": 1.0})
    _, _, mirrored = augment_with_pose(img, 0.0, flipped, np.random.default_rng(1), spec=spec, anchor=anchor)
    assert mirrored.lateral_m == pytest.approx(-0.8) and mirrored.yaw_rad == pytest.approx(-0.02)
    # a pixel shift moves the image by an amount the ground geometry does not give: pose unknown
    shifted = AugmentConfig(**{**base, "shift_px": 20.0})
    assert augment_with_pose(img, 0.0, shifted, np.random.default_rng(1), spec=spec, anchor=anchor)[2] is None
    assert augment_with_pose(img, 0.0, view, np.random.default_rng(1), spec=spec)[2] is None


@pytest.mark.parametrize("arch", ["laksnet", "nvidia"])
def test_the_pose_head_reads_the_output_layers_input_and_leaves_the_model_as_it_was(arch):
    model = create_model(arch)
    keys = set(model.state_dict())
    net = PoseAuxNet(model)
    h, w = get_preprocess(arch).input_hw
    x = torch.rand(4, 3, h, w)
    model.eval()
    net.eval()
    steering, pose = net(x)
    assert steering.shape == (4, 1) and pose.shape == (4, 2)
    assert torch.equal(steering, model(x))                          # the steering is the model's own
    assert set(model.state_dict()) == keys                          # the checkpoint's weights: unchanged
    assert net._features is None                                    # nothing kept between calls


def test_the_pose_loss_counts_only_known_poses_in_scaled_units():
    pred = torch.tensor([[0.5, 0.2], [9.0, 9.0]])
    target = torch.tensor([[1.0, 0.01], [math.nan, math.nan]])
    want = ((0.5 - 1.0 / POSE_SCALE[0]) ** 2 + (0.2 - 0.01 / POSE_SCALE[1]) ** 2) / 2
    assert float(pose_loss(pred, target)) == pytest.approx(want)
    unknown = torch.full((2, 2), math.nan)
    p = pred.clone().requires_grad_(True)
    loss = pose_loss(p, unknown)
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.equal(p.grad, torch.zeros_like(p))


def _road_json(path: Path, rec_dir: Path) -> str:
    rows = read_recording(rec_dir).rows
    path.write_text(json.dumps([{"image": r.center.name, "offset_m": None if i % 4 == 0 else 0.5 * math.sin(i / 5),
                                 "heading_rad": 0.01, "road_width_m": 8.0, "confidence": 0.9}
                                for i, r in enumerate(rows)]))
    return str(path)


def _config(out: Path, road: str, **kw) -> TrainConfig:
    base = dict(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=2, batch_size=16, out=str(out), seed=3,
                val_fraction=0.25, block_rows=5, guard_rows=1, augment=AUG, threads=1, progress=False, plot=False,
                side_labels="geometric", label_anchor="road", road_json=[road], aux_pose_weight=1.0)
    base.update(kw)
    return TrainConfig(**base)


def test_a_run_with_the_pose_head_trains_the_shared_layers_and_resumes_to_the_same_weights(tmp_path):
    torch.set_num_threads(1)
    road = _road_json(tmp_path / "road.json", FIX / "lake_a_40")
    ref = tmp_path / "ref.pt"
    assert run_training(_config(ref, road)).finished
    plain = tmp_path / "plain.pt"
    assert run_training(_config(plain, road, aux_pose_weight=0.0)).finished
    w_ref, w_plain = read_checkpoint_dict(ref)["state_dict"], read_checkpoint_dict(plain)["state_dict"]
    assert w_ref.keys() == w_plain.keys()                           # the head is not in the checkpoint
    assert not all(torch.equal(w_ref[k], w_plain[k]) for k in w_ref)   # but it trained the shared layers
    ckpt = load_checkpoint(ref)
    assert ckpt.provenance["aux_pose_weight"] == 1.0 and "road pose" in ckpt.provenance["loss"]
    assert read_state_file(ref.with_name("ref.state.pt"))["pose_head"]["weight"].shape == (2, 256)

    out = tmp_path / "pieces.pt"
    result = run_training(_config(out, road, time_budget_min=1e-9))   # one batch per session
    sessions = 1
    while not result.finished:
        result = run_training(_config(out, road, time_budget_min=1e-9, resume=str(result.state)))
        sessions += 1
    assert sessions >= 5
    got = read_checkpoint_dict(out)["state_dict"]
    assert all(torch.equal(got[k], w_ref[k]) for k in w_ref)
    heads = [read_state_file(p)["pose_head"] for p in (ref.with_name("ref.state.pt"), result.state)]
    assert all(torch.equal(heads[0][k], heads[1][k]) for k in heads[0])


def test_the_pose_head_needs_road_anchored_labels(tmp_path):
    with pytest.raises(ValueError, match="--label-anchor road"):
        run_training(_config(tmp_path / "x.pt", "unused", label_anchor="driver", road_json=[]))
