"""Feedback gains (models.evaluation.feedback): how strongly a checkpoint steers back when the view says
it is off the path, on real Unity frames from tests/fixtures."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from models.training.augment import AugmentConfig
from models.evaluation.camera import UNITY_WHEELBASE_M
from models.evaluation.feedback import feedback_gains, label_gains, measure_gains
from models.core.preprocess import read_image
from models.recordings.drivelog import read_recording
from models.training.train import TrainConfig, train
from models.core.vehicle import MAX_STEER_ANGLE_DEG

FIX = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]
CURVE = FIX / "jungle_curve_120"


def test_label_gains_are_pure_pursuit_around_straight_driving():
    off, head = label_gains(10.0)
    # tan(delta) = 2 L x / D^2 for an offset x; 2 L tan(yaw) / D for a yaw, in units of 25 degrees
    assert off == pytest.approx(math.degrees(2 * UNITY_WHEELBASE_M / 100.0) / MAX_STEER_ANGLE_DEG, rel=0.01)
    assert head == pytest.approx(math.degrees(2 * UNITY_WHEELBASE_M / 10.0) / MAX_STEER_ANGLE_DEG, rel=0.02)
    off5, head5 = label_gains(5.0)
    assert off5 == pytest.approx(4 * off, rel=0.05) and head5 == pytest.approx(2 * head, rel=0.05)


def test_a_policy_blind_to_the_view_has_no_feedback():
    frames = [read_image(r.center) for r in read_recording(CURVE).rows[::20]]
    off, head = measure_gains(lambda rgb: 0.1, frames)
    assert off.shape == head.shape == (6,)
    assert np.all(off == 0.0) and np.all(head == 0.0)


def _train(out: Path, augment: AugmentConfig) -> Path:
    torch.set_num_threads(1)
    return train(TrainConfig(data=[str(CURVE)], arch="laksnet", arch_args={"dropout": 0.0}, epochs=25, batch_size=16,
                             lr=1e-3, out=str(out), seed=0, val_fraction=0.2, block_rows=10, guard_rows=1,
                             augment=augment, progress=False, plot=False))


def test_viewpoint_training_teaches_the_labels_feedback(tmp_path):
    """Trained on the same frames, a model that saw shifted and yawed views with corrective
    labels steers back about as hard as its labels; one that never saw them, far less."""
    plain = _train(tmp_path / "plain.pt", AugmentConfig.none())
    views = _train(tmp_path / "views.pt", AugmentConfig(flip_prob=0.0, brightness=0.0, shadow_prob=0.0, contrast=0.0,
                                                         saturation=0.0, blur_prob=0.0, jpeg_prob=0.0, view_prob=1.0))
    res = {Path(r["checkpoint"]).stem: r for r in feedback_gains([plain, views], [CURVE], every=4)}
    print({k: (round(r["offset_gain_per_m"], 3), round(r["heading_gain_per_rad"], 2)) for k, r in res.items()})
    v, p = res["views"], res["plain"]
    assert 0.5 * v["label_offset_gain_per_m"] < v["offset_gain_per_m"] < 1.5 * v["label_offset_gain_per_m"]
    assert v["heading_gain_per_rad"] > 0.4 * v["label_heading_gain_per_rad"]
    assert v["offset_gain_per_m"] > 1.5 * p["offset_gain_per_m"]
    assert v["heading_gain_per_rad"] > 1.5 * p["heading_gain_per_rad"]
    assert v["frames"] == 30 and v["offset_gain_q25"] <= v["offset_gain_per_m"] <= v["offset_gain_q75"]


def test_command_writes_json_and_refuses_a_missing_recording(tmp_path):
    ckpt = _train(tmp_path / "c.pt", AugmentConfig.none())
    out = tmp_path / "g.json"
    proc = subprocess.run([sys.executable, "-m", "models.feedback", str(ckpt), "--data", str(FIX / "lake_a_40"),
                           "--every", "8", "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (r,) = json.loads(out.read_text())
    assert r["recording"] == "lake_a_40" and r["frames"] == 5
    assert r["run"]["command"] == "python -m models.feedback" and r["run"]["every"] == 8
    assert "| c.pt | lake_a_40 | 5 |" in proc.stdout
    # a larger probe (does it still steer back 1.5 m off?) is recorded beside its own label gains
    (far,) = feedback_gains([ckpt], [FIX / "lake_a_40"], every=8, lateral_m=1.5, yaw_rad=0.15)
    assert (far["probe_lateral_m"], far["probe_yaw_rad"]) == (1.5, 0.15) and r["probe_lateral_m"] == 0.5
    assert (far["label_offset_gain_per_m"], far["label_heading_gain_per_rad"]) == pytest.approx(
        label_gains(AugmentConfig().return_distance_m, lateral_m=1.5, yaw_rad=0.15))
    assert far["offset_gain_per_m"] != pytest.approx(r["offset_gain_per_m"], abs=1e-6)
    with pytest.raises(ValueError, match="probe offsets must be positive"):
        feedback_gains([ckpt], [FIX / "lake_a_40"], lateral_m=0.0)
    proc = subprocess.run([sys.executable, "-m", "models.feedback", str(ckpt), "--data", str(tmp_path / "nope")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "does not exist" in proc.stderr
