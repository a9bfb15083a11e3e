"""models.evaluation.road_net_rig, RoadNet taught by the camera rig: one row's three frames get one
view and one flip, the targets follow the flip as the real frames do, the loss pulls the readings
toward the rig's spacing, and training with it runs end to end."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.preprocess import crop_resize, read_image
from models.evaluation import road, road_net
from models.evaluation.camera import UNITY_CAMERA, warp_model_image
from models.evaluation.road_net_rig import RigDataset, augment_rig, rig_loss, rig_rows, rig_targets
from models.recordings.drivelog import read_recording
from models.training.augment import AugmentConfig

FIX = Path(__file__).parent / "fixtures"
SPEC = road_net.ROAD_NET_PREPROCESS


def _rig_images(row):
    return [crop_resize(read_image(p), SPEC) for p in (row.left, row.center, row.right)]


def test_one_view_moves_the_whole_rig_and_one_flip_turns_the_targets():
    row = read_recording(FIX / "lake_w_10").rows[0]
    images = _rig_images(row)
    only_view = road_net.PoseAugment(view_prob=1.0, flip_prob=0.0, photometric=AugmentConfig.none())
    out, flipped = augment_rig(images, only_view, np.random.default_rng(5), SPEC)
    rng = np.random.default_rng(5)
    rng.random()
    lat, yaw = rng.uniform(-1.5, 1.5), rng.uniform(-0.12, 0.12)
    assert not flipped
    for got, img in zip(out, images):
        assert np.array_equal(got, warp_model_image(img, SPEC, UNITY_CAMERA, lat, yaw))
    only_flip = road_net.PoseAugment(view_prob=0.0, flip_prob=1.0, photometric=AugmentConfig.none())
    out, flipped = augment_rig(images, only_flip, np.random.default_rng(0), SPEC)
    assert flipped and all(np.array_equal(got, img[:, ::-1]) for got, img in zip(out, images))
    assert rig_targets(False) == (UNITY_CAMERA.camera_offset_m("left"), UNITY_CAMERA.camera_offset_m("right"))
    assert rig_targets(True) == (-UNITY_CAMERA.camera_offset_m("left"), -UNITY_CAMERA.camera_offset_m("right"))


def test_mirrored_real_frames_read_the_mirrored_spacing():
    """The flip's targets are what real frames show: the shipped net (trained on centre frames of
    other recordings) reads the mirrored left frame about 0.8 m right of the mirrored centre one."""
    net = road_net.load_road_net()
    d_left, d_right = [], []
    for row in read_recording(FIX / "lake_a_40").rows[::2]:
        imgs = np.stack([np.ascontiguousarray(im[:, ::-1]) for im in _rig_images(row)])
        pred = road_net.predict_model_images(net, imgs)
        d_left.append(pred[0, 0] - pred[1, 0])
        d_right.append(pred[2, 0] - pred[1, 0])
    want_left, want_right = rig_targets(True)
    assert abs(np.median(d_left) - want_left) < 0.25 and abs(np.median(d_right) - want_right) < 0.25


def test_the_rig_loss_is_zero_on_the_rigs_geometry_and_pulls_a_wrong_spacing_back():
    tl, tr = rig_targets(False)
    good = torch.tensor([[0.3 + tl, 0.02], [0.3, 0.02], [0.3 + tr, 0.02]], requires_grad=True)
    loss = rig_loss(good, torch.tensor([[tl, tr]]), road_net.HEADING_SCALE)
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-9)
    # the left reading too near the centre one, the right one yawed: the gradient moves both back
    bad = torch.tensor([[0.3 + tl / 2, 0.02], [0.3, 0.02], [0.3 + tr, 0.08]], requires_grad=True)
    rig_loss(bad, torch.tensor([[tl, tr]]), road_net.HEADING_SCALE).backward()
    assert bad.grad[0, 0] > 0          # descending moves the left reading further left
    assert bad.grad[2, 1] > 0          # and the right camera's heading back to the centre's
    assert bad.grad[1, 0] < 0          # the centre one moves toward the spacing as well


def test_the_rig_dataset_keeps_rows_with_all_three_frames_in_camera_order(tmp_path):
    rows = read_recording(FIX / "lake_w_10").rows
    assert rig_rows(rows + [dataclasses.replace(rows[0], left=None)]) == rows
    ds = RigDataset(rows, SPEC, None, cache_dir=tmp_path)
    images, target = ds[3]
    assert images.shape == (3, *SPEC.input_hw, 3)
    assert np.array_equal(images.numpy(), np.stack(_rig_images(rows[3])))
    assert tuple(target.tolist()) == pytest.approx(rig_targets(False))


def test_training_with_the_rig_loss_records_it_and_models_road_reads_with_the_net(tmp_path):
    rec = FIX / "lake_a_40"
    truth = tmp_path / "road.json"
    road.write_json(road.estimate_recording(rec), read_recording(rec).rows, truth)
    ckpt = tmp_path / "road_net.pt"
    env = {**os.environ, "LAKSNET_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-m", "models.road_net", "train", "--data", str(rec),
                           "--road-json", str(truth), "--out", str(ckpt), "--epochs", "2", "--rows-every", "1",
                           "--min-confidence", "0.5", "--batch-size", "8", "--threads", "1",
                           "--rig-weight", "1", "--rig-rows-every", "2", "--rig-batch-rows", "4"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    prov = road_net.load_road_net(ckpt).provenance
    n_rows = len(read_recording(rec).rows)
    assert prov["rig_weight"] == 1.0 and 0 < prov["rig_rows"] <= n_rows // 2 + 1
    assert all(h["train"]["rig_loss"] >= 0 for h in prov["history"])
    out = tmp_path / "net.json"
    proc = subprocess.run([sys.executable, "-m", "models.road", str(FIX / "lake_w_10"), "--estimator", "net",
                           "--road-net", str(ckpt), "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(out.read_text())) == len(read_recording(FIX / "lake_w_10").rows)


def test_the_shipped_rig_net_reads_held_out_side_cameras_at_their_offsets():
    """checkpoints/road_net_rig.pt (trained with the rig loss on other recordings): the fixtures'
    left and right frames, each camera read and time-filtered on its own, sit the cameras' known
    spacing from the centre one, closer than the 0.10 m / 0.25 m of issue 15's targets."""
    ckpt = Path(__file__).parents[1] / "checkpoints" / "road_net_rig.pt"
    net = road_net.load_road_net(ckpt, mirror=True)
    assert net.provenance["rig_weight"] > 0
    assert not {"lake_a", "lake_w_150"} & {Path(d).name for d in net.provenance["data"]}
    errs = []
    for rec in (FIX / "lake_a_40", FIX / "lake_w_10"):
        rows = read_recording(rec).rows
        est = {c: road.estimate_rows(rows, c, estimator="net", road_net=net,
                                  road_filter=road.road_filter_named("curves"))
               for c in ("center", "left", "right")}
        for i in range(len(rows)):
            for side in ("left", "right"):
                if est["center"][i].known and est[side][i].known:
                    errs.append(abs(est[side][i].offset_m - est["center"][i].offset_m
                                    - UNITY_CAMERA.camera_offset_m(side)))
    assert len(errs) >= 40
    assert np.median(errs) < 0.10 and np.percentile(errs, 90) < 0.25


def test_too_few_rig_rows_for_one_batch_is_a_clear_error_not_a_stall(tmp_path):
    """A rig batch is never short (drop_last), so a rig set smaller than one batch would make no
    batch at all and the endless rig iterator would spin: refused before training, in one line."""
    rec = FIX / "lake_a_40"
    truth = tmp_path / "road.json"
    road.write_json(road.estimate_recording(rec), read_recording(rec).rows, truth)
    env = {**os.environ, "LAKSNET_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-m", "models.road_net", "train", "--data", str(rec),
                           "--road-json", str(truth), "--out", str(tmp_path / "x.pt"), "--epochs", "1",
                           "--min-confidence", "0.5", "--batch-size", "8", "--threads", "1",
                           "--rig-weight", "1", "--rig-rows-every", "1", "--rig-batch-rows", "500"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 2 and "fewer than one batch of 500" in proc.stderr
    assert not (tmp_path / "x.pt").exists()
    bad = subprocess.run([sys.executable, "-m", "models.road_net", "train", "--data", str(rec),
                          "--road-json", str(truth), "--out", str(tmp_path / "y.pt"), "--rig-weight", "1",
                          "--rig-rows-every", "0"], capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2 and "rig_rows_every >= 1" in bad.stderr
