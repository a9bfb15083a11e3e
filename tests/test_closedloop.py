"""The real-frame closed loop (models.closedloop) and the calibrated view synthesis behind it
(models.camera), on real Unity frames from tests/fixtures."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from models.augment import AugmentConfig
from models.calibrate import ROAD_ROWS, fit_side_cameras, side_error_ratio, side_triplets
from models.camera import UNITY_CAMERA, ViewSynthesizer, road_error
from models.closedloop import (ClosedLoop, constant_policy, evaluate_closed_loop, human_policy, pilot_policy,
                               prepare_reference)
from models.pilot import Pilot
from models.preprocess import read_image
from models.recordings import image_file_name, read_recording
from models.train import TrainConfig, train

FIX = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]
CURVE = FIX / "jungle_curve_120"          # 12 s of right-hand jungle bends at 30 mph
SIDE_FIXTURES = [FIX / "lake_a_40", FIX / "lake_w_10", FIX / "jungle_a_20"]
KEYS = {"checkpoint", "recording", "frames", "elapsed_s", "interventions", "autonomy_pct",
        "first_intervention_s", "mean_abs_offset_m"}


# --- the synthesized view ------------------------------------------------------------------------

def test_center_frame_warped_to_the_side_camera_offset_matches_the_side_frame():
    triplets = side_triplets(SIDE_FIXTURES, every=1)
    assert len(triplets) == 70
    warped, unwarped = side_error_ratio(UNITY_CAMERA, triplets)
    print("road error, warped / unwarped:", warped / unwarped)
    assert warped / unwarped < 0.6
    # and per frame: the warped center is closer to its own side frame than to the other side's
    vs = ViewSynthesizer(UNITY_CAMERA)
    closer = 0
    for c, left, right in triplets:
        to_left = vs.warp(c, lateral_m=-UNITY_CAMERA.side_offset_m).copy()
        closer += road_error(to_left, left, ROAD_ROWS) < road_error(to_left, right, ROAD_ROWS)
    assert closer >= 0.9 * len(triplets)


def test_side_camera_fit_on_fixture_frames_finds_the_stored_calibration():
    horizon, offset_heights, ratio = fit_side_cameras(UNITY_CAMERA.focal_px, side_triplets(SIDE_FIXTURES, every=2))
    assert abs(horizon - UNITY_CAMERA.horizon_row) < 4
    assert abs(offset_heights - UNITY_CAMERA.side_offset_heights) < 0.15
    assert ratio < 0.6


def test_zero_pose_is_the_recorded_frame_and_hood_rows_are_never_warped():
    frame = read_image(read_recording(FIX / "lake_a_40").rows[0].center)
    vs = ViewSynthesizer(UNITY_CAMERA)
    assert (vs.warp(frame) == frame).all()
    moved = vs.warp(frame, lateral_m=0.5, yaw_rad=0.05)
    assert (moved[UNITY_CAMERA.hood_row:] == frame[UNITY_CAMERA.hood_row:]).all()
    assert (moved[70:130] != frame[70:130]).mean() > 0.5


# --- the loop is honest --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def curve():
    return prepare_reference(CURVE)


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop()


def test_zero_steering_on_a_curvy_recording_needs_interventions(curve, loop):
    r = loop.drive(constant_policy(0.0), curve, "zero")
    assert r.interventions >= 5 and r.autonomy_pct < 50
    assert r.first_intervention_s is not None and 0 < r.first_intervention_s < 5
    assert r.max_abs_offset_m > 0.5


def test_replaying_the_human_steering_never_leaves_the_reference(curve, loop):
    r = loop.drive(human_policy, curve, "human")
    assert (r.interventions, r.autonomy_pct, r.first_intervention_s) == (0, 100.0, None)
    assert r.max_abs_offset_m == 0.0
    assert r.frames == 120 and 11 < r.elapsed_s < 13


def test_constant_bias_drifts_and_is_reset_again_and_again(loop):
    ref = prepare_reference(FIX / "lake_a_40")           # mostly straight lake road
    times = loop.drive(constant_policy(0.3), ref, "bias").intervention_times_s
    assert len(times) >= 2
    gaps = [b - a for a, b in zip([0.0] + times, times)]
    assert min(gaps) > 0.2                               # each time it drifts again from the reference
    assert loop.drive(constant_policy(-0.3), ref, "bias").interventions >= 2


def test_feedback_on_the_pose_holds_a_biased_driver_on_the_path(loop):
    """Without synthesized views the policy reads the loop's pose: the human's steering with a
    wrong trim drifts off again and again; with feedback on offset and heading it stays on."""
    ref = prepare_reference(FIX / "lake_a_40")
    seen = []

    def biased(view, row):
        seen.append(view)
        return row.steering + 0.15

    def corrected(view, row):
        offset, heading = loop.pose
        return row.steering + 0.15 - 0.6 * offset - 2.0 * heading

    drifting = loop.drive(biased, ref, "biased", views=False)
    held = loop.drive(corrected, ref, "corrected", views=False)
    assert drifting.interventions >= 2 and held.interventions == 0
    assert 0.05 < held.max_abs_offset_m < 1.0            # it did leave the path, and was brought back
    assert all(v is None for v in seen)


@pytest.fixture(scope="module")
def trained_on_curve(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ckpt") / "curve.pt"
    train(TrainConfig(data=[str(CURVE)], arch="laksnet", arch_args={"dropout": 0.0}, epochs=25, batch_size=16,
                      lr=1e-3, out=str(out), seed=0, val_fraction=0.2, block_rows=10, guard_rows=1,
                      augment=AugmentConfig.none(), progress=False))
    return out


def test_a_model_trained_on_the_recording_beats_zero_steering(curve, loop, trained_on_curve):
    zero = loop.drive(constant_policy(0.0), curve, "zero")
    model = loop.drive(pilot_policy(Pilot(trained_on_curve, device="cpu")), curve, "model")
    print("interventions: zero", zero.interventions, "model", model.interventions)
    assert model.interventions < zero.interventions
    assert model.autonomy_pct >= zero.autonomy_pct


def test_two_runs_give_the_same_numbers(curve, trained_on_curve):
    a = evaluate_closed_loop([trained_on_curve], [CURVE])
    b = evaluate_closed_loop([trained_on_curve], [CURVE])
    strip = lambda rs: [{k: v for k, v in r.items() if k != "frames_per_s"} for r in rs]  # noqa: E731
    assert strip(a) == strip(b)
    assert [r["checkpoint"] for r in a] == ["zero", "bias", str(trained_on_curve)]


# --- the recording's clock -----------------------------------------------------------------------

def _copy_recording(src: Path, dst: Path, lines: list[str]) -> Path:
    (dst / "IMG").mkdir(parents=True)
    for name in {image_file_name(line.split(",")[0]) for line in lines}:
        shutil.copy(src / "IMG" / name, dst / "IMG" / name)
    (dst / "driving_log.csv").write_text("".join(lines))
    return dst


def test_duplicated_backwards_and_missing_time_is_counted_not_driven_through(tmp_path):
    src = FIX / "lake_a_40"
    lines = (src / "driving_log.csv").read_text().splitlines(keepends=True)
    edited = lines[:5] + [lines[4]] + lines[6:10] + [lines[8]] + lines[10:15] + lines[30:]   # dup, back, gap
    ref = prepare_reference(_copy_recording(src, tmp_path / "rec", edited))
    rep = ref.report()
    assert rep["duplicated_timestamps"] == 1
    assert rep["backwards_timestamps"] == 1
    assert rep["gaps"] == 1 and rep["gap_total_s"] > 1.0
    assert rep["segments"] == 3
    full = prepare_reference(src)
    assert ref.elapsed_s < full.elapsed_s - 1.5         # the gap's time is not driven
    r = ClosedLoop().drive(human_policy, ref, "human")
    assert r.interventions == 0


# --- the command -----------------------------------------------------------------------------------

def test_command_writes_json_and_a_video(tmp_path, trained_on_curve):
    out, video = tmp_path / "cl.json", tmp_path / "cl.mp4"
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", str(trained_on_curve), "--data", str(CURVE),
                           str(FIX / "lake_a_40"), "--json", str(out), "--video", str(video)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    assert len(results) == 6
    assert all(KEYS <= set(r) for r in results)
    assert {r["checkpoint"] for r in results} == {"zero", "bias", str(trained_on_curve)}
    assert "| curve.pt | jungle_curve_120 |" in proc.stdout
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 120
    ok, frame = cap.read()
    assert ok and frame.shape[:2] == (320, 760)


def test_command_refuses_a_missing_recording_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", "--data", str(tmp_path / "nope")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "does not exist" in proc.stderr
