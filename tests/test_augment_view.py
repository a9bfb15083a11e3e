"""Viewpoint synthesis and photometric augmentation for training (models.training.augment), on real
frames: the synthesized views are the closed loop's geometry, and their labels steer back."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.training.augment import AugmentConfig, augment, blur, contrast, jpeg_roundtrip, saturation, viewpoint
from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M
from models.training.dataset import load_model_image, make_samples
from models.core.laksnet import LAKSNET_PREPROCESS
from models.core.nvidia import NVIDIA_PREPROCESS
from models.recordings.drivelog import read_recording
from models.core.vehicle import corrective_steering

FIX = Path(__file__).parent / "fixtures"


def _err(a, b):
    return float(np.abs(a.astype(np.float32) - b.astype(np.float32)).mean())


@pytest.mark.parametrize("spec", [LAKSNET_PREPROCESS, NVIDIA_PREPROCESS], ids=["laksnet", "nvidia"])
def test_viewpoint_on_the_model_crop_reproduces_the_side_cameras(spec):
    rows = read_recording(FIX / "lake_a_40").rows
    warped = unwarped = 0.0
    for r in rows:
        c, left = load_model_image(r.center, spec), load_model_image(r.left, spec)
        view, label = viewpoint(c, r.steering, spec, -UNITY_CAMERA.side_offset_m, 0.0, 10.0)
        warped += _err(view, left)
        unwarped += _err(c, left)
        assert label > r.steering or label == 1.0           # left of the path: steer right
    assert warped / unwarped < 0.75


def test_side_camera_labels_are_the_viewpoint_rule_at_the_measured_offset():
    rows = read_recording(FIX / "lake_a_40").rows[:5]
    samples = make_samples(rows, side_offset_m=UNITY_CAMERA.side_offset_m, return_distance_m=10.0)
    for r, (c, left, right) in zip(rows, zip(samples[0::3], samples[1::3], samples[2::3])):
        assert c.steering == r.steering
        assert left.steering == pytest.approx(corrective_steering(r.steering, -UNITY_CAMERA.side_offset_m, 0.0,
                                                                  UNITY_WHEELBASE_M, 10.0))
        assert right.steering == pytest.approx(-corrective_steering(-r.steering, -UNITY_CAMERA.side_offset_m, 0.0,
                                                                    UNITY_WHEELBASE_M, 10.0))


def test_corrective_steering_turns_back_toward_the_path_and_matches_the_classic_02_at_8_m():
    assert corrective_steering(0.0, 0.5, 0.0, 2.9, 10.0) < 0 < corrective_steering(0.0, -0.5, 0.0, 2.9, 10.0)
    assert corrective_steering(0.0, 0.0, 0.05, 2.9, 10.0) < 0           # yawed right: steer left
    # the usual +-0.2 side-camera correction is this rule with a return distance of about 7.4 m
    # (the side cameras sit 0.806 / 0.825 m from the centre one)
    assert corrective_steering(0.0, -UNITY_CAMERA.side_offset_m, 0.0, UNITY_WHEELBASE_M, 7.4) == pytest.approx(0.2, abs=0.01)
    # straight ahead on the path: the driver's own steering
    assert corrective_steering(0.3, 0.0, 0.0, 2.9, 10.0) == pytest.approx(0.3)
    assert corrective_steering(0.9, -3.0, 0.0, 2.9, 5.0) == 1.0          # clamped


def test_photometric_changes_do_what_their_names_say():
    img = load_model_image(next(iter(read_recording(FIX / "lake_a_40").rows)).center, LAKSNET_PREPROCESS)
    assert contrast(img, 0.5).std() < img.std() < contrast(img, 1.5).std()
    gray = saturation(img, 0.0).astype(int)
    assert np.abs(gray[..., 0] - gray[..., 1]).max() <= 1
    assert np.abs(np.diff(blur(img, 2.0).astype(np.float32), axis=1)).mean() < np.abs(np.diff(img.astype(np.float32), axis=1)).mean()
    low = jpeg_roundtrip(img, 20)
    assert low.shape == img.shape and 0 < _err(low, img) < 10


def test_default_augmentation_uses_views_and_keeps_labels_in_range():
    img = load_model_image(next(iter(read_recording(FIX / "lake_a_40").rows)).center, LAKSNET_PREPROCESS)
    cfg = AugmentConfig()
    assert cfg.shift_px == 0 and cfg.rotation_deg == 0 and cfg.view_prob > 0
    labels = []
    for seed in range(40):
        out, s = augment(img, 0.0, cfg, np.random.default_rng(seed), 200 / 320, "rgb", LAKSNET_PREPROCESS)
        assert out.shape == img.shape and out.dtype == np.uint8 and -1 <= s <= 1
        labels.append(s)
    assert sum(abs(x) > 0.01 for x in labels) >= 10          # views off the path got corrective labels
    assert not math.isnan(sum(labels))
