"""The real-frame closed loop (models.evaluation.closedloop) and the calibrated view synthesis behind it
(models.evaluation.camera), on real Unity frames from tests/fixtures."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models.training.augment import AugmentConfig
from models.evaluation.calibrate import ROAD_ROWS, fit_side_cameras, side_error_ratio, side_triplets
from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer, road_error
from models.evaluation.closedloop import (ClosedLoop, constant_policy, evaluate_closed_loop, human_policy, pilot_policy,
                               prepare_reference)
from models.core.pilot import Pilot
from models.core.preprocess import read_image
from models.recordings.drivelog import image_file_name, read_recording
from models.training.train import TrainConfig, train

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


# --- the Unity car, the server's speed, the road judges ------------------------------------------

from models.evaluation.closedloop import (JUDGES, UNITY_CAMERA_AHEAD_M, UNKNOWN_ROAD, UNITY_PREFAB_WHEELBASE_M, LoopConfig,  # noqa: E402
                               RecordingFrames, RoadTruth, _LoopCar, reference_policy, road_servo_policy)
from models.core.vehicle import MPS_PER_MPH, SteeringActuator, corrective_steering  # noqa: E402

JUDGE_KEYS = {"interventions", "interventions_per_km", "autonomy_pct", "first_intervention_s", "fallback_frames",
              "view_limit_resets", "view_heading_resets", "excused_view_resets"}


def _truth(ref, offset_m, heading_rad=0.0, width_m=8.0):
    n = len(ref.rows)
    return RoadTruth(np.full(n, float(offset_m)), np.full(n, float(heading_rad)), np.full(n, float(width_m)))


@pytest.fixture(scope="module")
def loop10():
    return ClosedLoop(config=LoopConfig(speed_mph=10.0))


def test_the_loop_s_car_is_the_unity_car_of_the_simulator_source():
    loop = ClosedLoop()
    assert loop.wheelbase_m == UNITY_PREFAB_WHEELBASE_M == 2.87
    assert loop.camera_m == UNITY_CAMERA_AHEAD_M == 2.6
    builtin = ClosedLoop(config=LoopConfig(car="builtin"))
    assert builtin.wheelbase_m == pytest.approx(2.93, abs=0.01) and builtin.camera_m == 0.0
    with pytest.raises(ValueError, match="recorded speed"):
        ClosedLoop(config=LoopConfig(car="builtin", speed_mph=10.0))
    with pytest.raises(ValueError, match="30"):
        ClosedLoop(config=LoopConfig(speed_mph=45.0))


def test_at_10_mph_the_car_covers_the_recorded_path_in_three_times_the_time(curve, loop10):
    at_recorded = ClosedLoop()
    recorded = at_recorded.drive(reference_policy(at_recorded), curve, "human", views=False)
    r = loop10.drive(reference_policy(loop10), curve, "human", views=False)
    assert (r.interventions, r.speed_mph, recorded.max_abs_offset_m) == (0, 10.0, 0.0)
    assert r.max_abs_offset_m < 1e-9
    assert r.distance_km == pytest.approx(recorded.distance_km, rel=1e-6)      # the same path
    assert r.elapsed_s == pytest.approx(r.distance_km * 1000 / (10 * 0.44704), rel=1e-6)
    assert r.elapsed_s > 2.5 * recorded.elapsed_s                               # recorded at ~30 mph
    assert r.steps == pytest.approx(r.elapsed_s / curve.typical_dt_s, abs=2)


def test_the_view_at_10_mph_is_the_frame_behind_warped_forward(curve, loop10):
    steps = loop10.steps(curve)
    assert (np.diff(steps.frame) >= 0).all() and (steps.delta_m >= 0).all()
    assert 2.5 < len(steps.frame) / len(curve.rows) < 3.5                      # each frame seen about 3 times
    # on a straight path the camera moves straight ahead; on a curve it also turns by kappa * delta
    lat, fwd, yaw = loop10.view_pose(0.0, 0.0, 0.0, 0.4)
    assert (lat, fwd, yaw) == pytest.approx((0.0, 0.4, 0.0))
    lat, fwd, yaw = loop10.view_pose(0.0, 0.0, 0.1, 0.4)
    assert yaw == pytest.approx(0.04) and lat > 0 and fwd == pytest.approx(0.4, abs=0.01)
    # the camera sits ahead of the rear axle: a heading error moves it sideways by 2.6 sin(psi)
    lat, _, yaw = loop10.view_pose(0.0, 0.05, 0.0, 0.0)
    assert lat == pytest.approx(2.6 * math.sin(0.05)) and yaw == 0.05


def test_the_view_from_one_frame_s_arc_ahead_looks_like_the_next_frame(curve, loop10):
    """The loop's view from frame k at the arc of frame k + 1 (warped forward by the distance the car
    drove, turned by the path's curvature from the recorded steering) is closer to the recorded
    frame k + 1 than frame k is, on the jungle bends (road rows, blurred gray)."""
    vs = ViewSynthesizer(UNITY_CAMERA)
    frames = [read_image(r.center) for r in curve.rows]
    better = 0
    for k in range(len(frames) - 1):
        ahead_m = curve.rows[k].speed_mph * 0.44704 * curve.dt_s[k]
        lat, fwd, yaw = loop10.view_pose(0.0, 0.0, loop10._curvature(curve.rows[k].steering), ahead_m)
        warped = vs.warp(frames[k], lateral_m=lat, forward_m=fwd, yaw_rad=yaw).copy()
        better += road_error(warped, frames[k + 1], ROAD_ROWS) < road_error(frames[k], frames[k + 1], ROAD_ROWS)
    assert better >= 0.7 * (len(frames) - 1)


def test_a_driver_off_the_road_centre_is_judged_by_the_road_not_by_the_driver(loop10):
    """The driver keeps the road centre, then drifts to 1.5 m right of it: replaying the driver never
    leaves the driver's path, but the road-centre judge intervenes there once and puts the car 0.8 m
    towards the centre, where it stays 0.7 m off; the road-centre servo drives the centre (1.5 m
    from the driver's path, which the driver's-path judge counts against it)."""
    ref = prepare_reference(FIX / "lake_a_40")
    drift = np.clip((np.arange(len(ref.rows)) - 10) / 15.0, 0.0, 1.0) * 1.5     # frames 10 to 25: 0 to 1.5 m
    truth = _truth(ref, 0.0)
    truth.offset_m[:] = drift
    half_s = float(ref.dt_s[:20].sum()) * ref.rows[0].speed_mph / 10.0    # when the car reaches frame 20 (1 m)
    human = reference_policy(loop10)
    assert loop10.drive(human, ref, "human", views=False, judge="driver_path", road=truth).interventions == 0
    centre = loop10.drive(human, ref, "human", views=False, judge="road_centre", road=truth)
    assert centre.interventions == 1 and abs(centre.first_intervention_s - half_s) < 1.0
    assert 0.2 < centre.mean_abs_road_offset_m < 0.7
    servo = road_servo_policy(loop10)
    on_road = loop10.drive(servo, ref, "servo", views=False, judge="road_centre", road=truth)
    assert on_road.interventions == 0 and on_road.mean_abs_road_offset_m < 0.2
    assert loop10.drive(servo, ref, "servo", views=False, judge="driver_path", road=truth).interventions >= 1
    # a 4.5 m road leaves 1.25 m from the centre to a wheel over its edge: the driver's 1.5 m is a departure
    narrow = _truth(ref, 0.0, width_m=4.5)
    narrow.offset_m[:] = drift
    assert loop10.drive(human, ref, "human", views=False, judge="road_departure", road=narrow).interventions == 1
    assert loop10.drive(servo, ref, "servo", views=False, judge="road_departure", road=narrow).interventions == 0
    # a judge starts the car where it would put it back: towards the centre, at most 0.8 m from the driver
    start_off = loop10.drive(human, ref, "human", views=False, judge="road_centre", road=_truth(ref, 1.5))
    assert start_off.interventions == 0 and start_off.mean_abs_road_offset_m == pytest.approx(0.7, abs=0.05)


def test_a_traced_departure_says_where_the_car_and_the_driver_were(loop10):
    """--trace-interventions: the driver drifts 1.5 m right on a 4.5 m road (a wheel 0.25 m over
    its edge): the replayed driver's one departure is traced as the judge's own rule, the car's axle
    and the driver's own at the same offset, past the 1.25 m edge; where the road is unknown the
    events are the driver's-path rule. Untraced drives carry no events."""
    traced = ClosedLoop(config=LoopConfig(speed_mph=10.0, trace_interventions=True))
    ref = prepare_reference(FIX / "lake_a_40")
    narrow = _truth(ref, 0.0, width_m=4.5)
    narrow.offset_m[:] = np.clip((np.arange(len(ref.rows)) - 10) / 15.0, 0.0, 1.0) * 1.5
    human = reference_policy(traced)
    r = traced.drive(human, ref, "human", views=False, judge="road_departure", road=narrow)
    assert r.interventions == 1 and len(r.intervention_events) == 1
    ev = r.intervention_events[0]
    assert ev["kind"] == "rule" and ev["frame"] == r.intervention_frames[0]
    assert ev["limit_m"] == pytest.approx(1.25) and ev["car_road_offset_m"] > 1.25
    assert ev["driver_road_offset_m"] == pytest.approx(ev["car_road_offset_m"], abs=0.05)
    assert r.judge_summary()["intervention_events"] == r.intervention_events
    untraced = loop10.drive(reference_policy(loop10), ref, "human", views=False, judge="road_departure", road=narrow)
    assert untraced.interventions == 1 and untraced.intervention_events == []
    assert "intervention_events" not in untraced.judge_summary()
    curve = prepare_reference(FIX / "jungle_curve_120")
    half = _truth(curve, 0.0, width_m=40.0)
    half.offset_m[60:] = np.nan
    drift = traced.drive(lambda view, row: row.steering + 0.15, curve, "drift", views=False,
                         judge="road_departure", road=half)
    kinds = [e["kind"] for e in drift.intervention_events]
    assert len(kinds) == drift.interventions and kinds.count("fallback") == drift.fallback_interventions > 0
    assert all(e["car_road_offset_m"] is None for e in drift.intervention_events if e["kind"] == "fallback")


def test_the_road_offset_minds_the_lever_arm_from_camera_to_axles(loop10):
    ref = prepare_reference(FIX / "lake_a_40")
    truth = _truth(ref, 0.0, heading_rad=0.05)          # camera on the centre line, yawed right of the road
    rear = loop10.road_offset_m(truth, 0, 0.0, 0.0, 0.0, 0.0)
    front = loop10.road_offset_m(truth, 0, 0.0, 0.0, 0.0, UNITY_PREFAB_WHEELBASE_M)
    assert rear == pytest.approx(-2.6 * math.sin(0.05)) and front == pytest.approx(0.27 * math.sin(0.05))


def test_frames_without_road_truth_fall_back_to_the_driver_s_path_and_are_counted(loop10):
    ref = prepare_reference(FIX / "lake_a_40")
    truth = _truth(ref, 2.5)                            # the driver is 2.5 m off centre ...
    truth.offset_m[20:] = np.nan                         # ... then unknown
    human = reference_policy(loop10)
    r = loop10.drive(human, ref, "human", views=False, judge="road_centre", road=truth)
    assert 15 <= r.fallback_frames <= 20
    # started 0.8 m from the driver, still 1.7 m off: held, not counted; then on the driver's rule
    assert r.interventions == 0 and r.held_steps > 0
    zero = loop10.drive_judged(constant_policy(0.0), ref, "zero", road=None, views=False)
    assert set(zero["judges"]) == set(JUDGES)
    assert all(JUDGE_KEYS <= set(j) for j in zero["judges"].values())
    assert zero["judges"]["road_centre"]["interventions"] == zero["interventions"]
    assert zero["judges"]["road_centre"]["fallback_frames"] == len(ref.rows)    # every frame driven over


def test_a_model_trained_on_the_recording_beats_zero_steering_at_10_mph(curve, loop10, trained_on_curve):
    zero = loop10.drive(constant_policy(0.0), curve, "zero", views=False)
    model = loop10.drive(pilot_policy(Pilot(trained_on_curve, device="cpu")), curve, "model")
    print("at 10 mph, interventions per km: zero", zero.interventions_per_km, "model", model.interventions_per_km)
    assert model.interventions < zero.interventions


def test_command_at_10_mph_reports_every_judge(tmp_path):
    out = tmp_path / "cl.json"
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", "--data", str(FIX / "lake_a_40"),
                           "--speed-mph", "10", "--baselines", "zero,human,road_servo", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    assert [r["checkpoint"] for r in results] == ["zero", "human", "road_servo"]
    for r in results:
        assert KEYS <= set(r) and r["speed_mph"] == 10.0 and r["distance_km"] > 0.07
        assert set(r["judges"]) == set(JUDGES) and all(JUDGE_KEYS <= set(j) for j in r["judges"].values())
        # the result file says how it was made: the options as given, and the defaults that applied
        assert r["run"]["command"] == "python -m models.closedloop"
        assert r["run"]["speed_mph"] == 10.0 and r["run"]["baselines"] == "zero,human,road_servo"
        assert r["run"]["data"] == [str(FIX / "lake_a_40")] and r["run"]["road_jump_guard"] is False
        assert r["run"]["view_resets"] == "counted"
    assert results[1]["interventions"] == 0


@pytest.mark.parametrize("args, message", [(["--speed-mph", "0"], "must be in (0, 30]"),
                                           (["--car", "builtin", "--speed-mph", "10"], "recorded speed"),
                                           (["--judges", "lane"], "unknown judge"),
                                           (["--view-resets", "ignored"], "use one of counted, excused")])
def test_command_refuses_bad_loop_options_in_one_line(args, message):
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", "--data", str(FIX / "lake_a_40"), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and message in proc.stderr


def test_a_driver_at_a_known_constant_offset_gives_that_road_offset(loop10):
    ref = prepare_reference(FIX / "lake_a_40")
    r = loop10.drive(reference_policy(loop10), ref, "human", views=False, judge="driver_path",
                     road=_truth(ref, -0.6))
    assert r.interventions == 0 and r.mean_abs_road_offset_m == pytest.approx(0.6, abs=1e-6)


def test_command_reads_road_truth_from_models_road_json(tmp_path):
    from models.evaluation.road import RoadPose, write_json

    rows = read_recording(FIX / "lake_a_40").rows
    road = tmp_path / "road.json"
    # the driver 1.5 m right of the centre on a 6 m road; the first 10 frames unknown
    write_json([RoadPose(1.5, 0.0, 6.0, 1.0) if i >= 10 else RoadPose(None, None, None, 0.0) for i in range(len(rows))],
               rows, road)
    out = tmp_path / "cl.json"
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", "--data", str(FIX / "lake_a_40"),
                           "--speed-mph", "10", "--baselines", "human,road_servo", "--road-json", str(road),
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    human, servo = json.loads(out.read_text())
    assert human["road_coverage_pct"] == 75.0
    # the truth appears at frame 10 with the car 1.5 m off centre: the rule switched under it, so the
    # judge holds (counts nothing) until the car is inside, which the replayed driver never is
    centre = human["judges"]["road_centre"]
    assert centre["interventions"] == 0 and centre["held_steps"] > 0
    assert centre["mean_abs_road_offset_m"] == pytest.approx(1.5, abs=0.01)
    assert 5 <= human["judges"]["road_centre"]["fallback_frames"] <= 10
    assert servo["judges"]["road_departure"]["interventions"] == 0 and servo["judges"]["driver_path"]["interventions"] >= 1
    wrong = tmp_path / "short.json"
    wrong.write_text(json.dumps(json.loads(road.read_text())[:20]))
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", "--data", str(FIX / "lake_a_40"),
                           "--road-json", str(wrong)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "20 entries for 40 rows" in proc.stderr


def test_without_the_drivers_feed_forward_the_servo_lags_the_road_centre_in_the_bends(loop10):
    """The driver drives the road centre through the jungle's bends. The servo, with the driver's
    steering as feed-forward, stays on it; its feedback alone (the `road_feedback` baseline) only
    reacts once the car is off the centre, so it sits farther from it and is put back in the bends."""
    ref = prepare_reference(FIX / "jungle_curve_120")
    truth = _truth(ref, 0.0)
    servo = loop10.drive(road_servo_policy(loop10), ref, "servo", views=False, judge="road_departure", road=truth)
    feedback = loop10.drive(road_servo_policy(loop10, feedforward=0.0), ref, "feedback", views=False,
                            judge="road_departure", road=truth)
    assert servo.mean_abs_road_offset_m < 0.1 and servo.interventions == 0
    assert feedback.mean_abs_road_offset_m > 2 * servo.mean_abs_road_offset_m + 0.05
    assert feedback.interventions > 0


def test_the_feed_forward_ladder_needs_fewer_interventions_the_more_of_the_curve_it_reads(tmp_path):
    """benchmarks/servo_feedforward_scale.py on the jungle's bends with the driver on the road centre:
    with the whole feed-forward nothing intervenes, with none of it the most, and between them the
    count does not rise as the share read grows."""
    from benchmarks.servo_feedforward_scale import run, table
    rec = FIX / "jungle_curve_120"
    rows = read_recording(rec).rows
    (tmp_path / f"{rec.name}.json").write_text(json.dumps(
        [{"image": r.center.name, "offset_m": 0.0, "heading_rad": 0.0, "road_width_m": 8.0, "confidence": 1.0}
         for r in rows]))
    ladder = run([rec], tmp_path, None)
    counts = [r["road_centre"] for r in sorted(ladder, key=lambda r: r["feedforward_scale"])]
    assert counts[-1] == 0 and counts[0] > 0
    assert all(a >= b for a, b in zip(counts, counts[1:]))
    assert "| 0.5 |" in table(ladder) and all(r["track"] == "jungle" for r in ladder)


def test_the_roads_curvature_feeds_the_servo_forward_where_a_two_second_average_of_the_driver_blurs_the_bends(tmp_path):
    """benchmarks/servo_feedforward_scale.py --road-curvature-m / --smooth-window on the jungle's bends,
    the driver on the road centre: the road's curvature over 10 m (models.evaluation.road_curvature)
    keeps the car on the road as the driver's own steering does; the driver's steering averaged over
    31 rows (2 s) cuts the bends and is put back."""
    from benchmarks.servo_feedforward_scale import run
    rec = FIX / "jungle_curve_120"
    rows = read_recording(rec).rows
    (tmp_path / f"{rec.name}.json").write_text(json.dumps(
        [{"image": r.center.name, "offset_m": 0.0, "heading_rad": 0.0, "road_width_m": 8.0, "confidence": 1.0}
         for r in rows]))
    road = {r["feedforward_scale"]: r for r in run([rec], tmp_path, None, (0.0, 1.0), road_curvature_m=10.0)}
    smooth = {r["feedforward_scale"]: r for r in run([rec], tmp_path, None, (1.0,), smooth_window=31)}
    assert road[1.0]["road_centre"] == 0 and road[1.0]["mean_abs_road_offset_m"] < 0.2
    assert road[0.0]["road_centre"] > 0                         # scale 0 is the feedback alone, as before
    assert smooth[1.0]["road_centre"] > 0
    assert smooth[1.0]["mean_abs_road_offset_m"] > road[1.0]["mean_abs_road_offset_m"] + 0.1


def test_where_the_road_is_unknown_a_departure_is_the_drivers_rule_and_is_counted_apart(loop10):
    """A car that steers away from the driver on a road 40 m wide never reaches its edge; where the
    road truth is unknown the departure judge falls back to the driver's 1 m rule, and those
    interventions are counted as fallback_interventions, not as wheels over the edge."""
    ref = prepare_reference(FIX / "jungle_curve_120")
    known = _truth(ref, 0.0, width_m=40.0)
    half = _truth(ref, 0.0, width_m=40.0)
    half.offset_m[60:] = np.nan
    drift = lambda view, row: row.steering + 0.15  # noqa: E731
    everywhere = loop10.drive(drift, ref, "drift", views=False, judge="road_departure", road=known)
    partly = loop10.drive(drift, ref, "drift", views=False, judge="road_departure", road=half)
    assert everywhere.fallback_interventions == 0
    assert partly.fallback_interventions > 0
    assert partly.interventions - partly.view_limit_resets - partly.fallback_interventions == \
        everywhere.interventions - everywhere.view_limit_resets == 0
    assert partly.judge_summary()["fallback_interventions"] == partly.fallback_interventions


def test_with_unknown_road_unjudged_a_road_centred_car_is_not_judged_by_the_drivers_path_where_the_road_is_unknown():
    """--unknown-road unjudged: the driver drives 1.5 m left of the road centre and a car holds the
    centre (1.5 m right of the driver). Where the road truth is unknown the road judge of record
    falls back to the driver's 1 m rule and resets it again and again; unjudged, it is not judged
    there, and a car that swerves away is still put back where the view cannot follow it."""
    ref = prepare_reference(FIX / "jungle_curve_120")
    half = _truth(ref, -1.5, width_m=8.0)
    half.offset_m[:60] = np.nan               # unknown first: the car starts on the driver's path

    def run(mode, steer_past_m):
        loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, unknown_road=mode, trace_interventions=True))

        def hold(view, row):
            e, psi = loop.rear_pose
            return corrective_steering(loop.step_steering, e - steer_past_m(row), psi, loop.wheelbase_m, 10.0)
        return loop.drive(hold, ref, "centre", views=False, judge="road_centre", road=half)

    centre = lambda row: 1.5  # noqa: E731
    driver, unjudged = run("driver_path", centre), run("unjudged", centre)
    assert driver.fallback_interventions > 0 and driver.interventions == driver.fallback_interventions
    assert unjudged.interventions == 0 and unjudged.fallback_frames >= 55
    away = [e for e in run("unjudged", lambda row: 3.5).intervention_events if e["frame"] < 60]
    assert away and all(e["kind"] == "view" for e in away)     # 3.5 m out: past the 2 m view limit
    with pytest.raises(ValueError, match="unknown_road"):
        LoopConfig(unknown_road="skip")


def test_road_truth_vanishing_under_the_servo_is_not_an_intervention(loop10):
    """The servo drives the centre, 1.5 m from the driver; then the road is unknown and the judge
    falls back to the driver's 1 m rule, which the car breaks the moment the rule switches: that is
    the judge's switch, not the driving, so it holds instead of counting."""
    ref = prepare_reference(FIX / "lake_a_40")
    truth = _truth(ref, 1.5, width_m=8.0)
    truth.offset_m[20:] = np.nan
    r = loop10.drive(road_servo_policy(loop10), ref, "servo", views=False, judge="road_centre", road=truth)
    assert r.interventions == 0 and r.held_steps > 0 and r.fallback_frames >= 15


def test_with_view_resets_excused_a_car_nearer_the_road_than_a_yawed_driver_is_not_reset():
    """--view-resets excused. The driver weaves across the road, up to 0.45 rad from its direction
    (every 25 m; the road truth is made to agree with the recorded path: the offset is the heading
    integrated). A quick road-centre servo (3 m) keeps nearer the road's direction, so it is often more
    than the 0.3 rad view limit from the driver's camera. Counted (of record), those are view resets;
    excused, most are not counted. The ones still counted are where the car overshot: at least as
    yawed from the road as the driver. A car steering hard off a road the driver follows is reset and
    counted, excused or not."""
    ref = prepare_reference(FIX / "jungle_curve_120")
    ds = np.array([r.speed_mph * MPS_PER_MPH for r in ref.rows]) * ref.dt_s
    heading = 0.45 * np.sin(2 * np.pi * np.concatenate([[0.0], np.cumsum(ds)[:-1]]) / 25.0)
    offset = np.concatenate([[0.0], np.cumsum(ds[:-1] * np.sin(heading[:-1]))])
    weave = RoadTruth(offset - offset.mean(), heading, np.full(len(ref.rows), 8.0))

    def run(mode, policy_of, truth):
        loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, heading_limit_rad=0.3, view_resets=mode,
                                            trace_interventions=True))
        return loop.drive(policy_of(loop), ref, "p", views=False, judge="road_centre", road=truth)

    quick = lambda loop: road_servo_policy(loop, return_distance_m=3.0)  # noqa: E731
    counted, excused = run("counted", quick, weave), run("excused", quick, weave)
    assert counted.view_heading_resets > 20 and counted.interventions == counted.view_limit_resets
    assert counted.excused_view_resets == 0
    assert excused.excused_view_resets > 50 and excused.interventions < counted.interventions / 2
    assert excused.judge_summary()["excused_view_resets"] == excused.excused_view_resets
    for ev in excused.intervention_events:
        h = float(heading[ev["frame"]])
        assert ev["kind"] == "view" and abs(h + ev["car_heading_rad"]) >= abs(h) - 2e-3, ev
    hard = lambda loop: constant_policy(1.0)  # noqa: E731  (25 degrees right: past 0.3 rad within 2 m)
    for mode in ("counted", "excused"):
        off = run(mode, hard, _truth(ref, 0.0))
        assert off.view_heading_resets > 5 and off.excused_view_resets == 0, mode
    with pytest.raises(ValueError, match="view_resets"):
        LoopConfig(view_resets="ignored")


def test_with_view_resets_excused_a_car_nearer_the_road_centre_is_moved_back_to_the_view_limit():
    """The driver keeps 2.5 m right of the road centre. The servo heads for the centre; past 2 m from
    the driver's camera the view cannot follow (no side views). Counted, that is a view reset each
    time; excused, the car is held at the 2 m view limit, 0.5 m from the centre, inside the 1 m rule."""
    ref = prepare_reference(FIX / "lake_a_40")
    far = _truth(ref, 2.5)
    results = {}
    for mode in ("counted", "excused"):
        loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, view_resets=mode))
        results[mode] = loop.drive(road_servo_policy(loop), ref, "servo", views=False, judge="road_centre", road=far)
    assert results["counted"].interventions > 0
    assert results["counted"].interventions == results["counted"].view_limit_resets
    assert results["excused"].interventions == 0 and results["excused"].excused_view_resets > 0
    assert results["excused"].mean_abs_road_offset_m == pytest.approx(0.5, abs=0.2)
    # with side views the view follows to 2 m beyond the left camera (0.806 m left of the centre one):
    # a driver 3.5 m right of the centre leaves the excused car held 0.7 m from it
    loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, side_views=True, view_resets="excused"))
    side = loop.drive(road_servo_policy(loop), ref, "servo", views=False, judge="road_centre", road=_truth(ref, 3.5))
    assert side.interventions == 0 and side.excused_view_resets > 0
    assert side.mean_abs_road_offset_m == pytest.approx(3.5 - 0.806 - 2.0, abs=0.2)


# --- views from the nearest recorded camera (--side-views) ---------------------------------------

def test_with_side_views_a_car_at_the_left_camera_sees_the_recorded_left_frame():
    """The side cameras are the center camera moved sideways: a car whose camera sits where the left
    camera was sees that camera's own frame, not the center frame warped 0.8 m."""
    ref = prepare_reference(FIX / "lake_a_40")
    side = ClosedLoop(config=LoopConfig(speed_mph=10.0, side_views=True))
    plain = ClosedLoop(config=LoopConfig(speed_mph=10.0))
    left_m = side.camera.camera_offset_m("left")
    assert left_m == pytest.approx(-0.806)                 # the simulator source's left camera
    seen = {}
    for name, loop in (("side", side), ("plain", plain)):
        car = _LoopCar(SteeringActuator(), e=left_m)       # the car's camera where the left camera was
        seen[name] = loop._view(None, ref.rows[0], 0, car, 0.0)
    left = read_image(ref.rows[0].left)
    assert side.view_source(ref.rows[0], left_m) == ("left", left_m)
    assert (seen["side"] == left).all()
    assert (seen["plain"] != left).mean() > 0.3            # the warped center frame is only an approximation
    assert side.view_source(ref.rows[0], 0.3) == ("center", 0.0) and side.view_source(ref.rows[0], 0.6)[0] == "right"


def test_with_side_views_the_servo_follows_a_road_centre_2_6_m_from_the_driver():
    """The driver drifts to 2.6 m right of the road centre. The road-centre servo drives the centre:
    from the center camera alone that view is 2.6 m away, beyond the 2 m a frame can be warped, so
    the road judges reset the car there; from the left camera it is 1.8 m, and nothing intervenes."""
    ref = prepare_reference(FIX / "lake_a_40")
    drift = np.clip((np.arange(len(ref.rows)) - 5) / 20.0, 0.0, 1.0) * 2.6
    truth = _truth(ref, 0.0)
    truth.offset_m[:] = drift
    for side_views, resets in ((False, True), (True, False)):
        loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, side_views=side_views))
        r = loop.drive(road_servo_policy(loop), ref, "servo", views=False, judge="road_departure", road=truth)
        assert (r.view_limit_resets > 0) == resets, (side_views, r.view_limit_resets)
        assert (r.interventions > 0) == resets
        if not resets:                                   # it lags the drift a little (10 m pure pursuit)
            assert r.mean_abs_road_offset_m < 0.5
    # and a judge puts the car back as far as the side cameras let the view follow: 0.8 m beyond them
    far = _truth(ref, 2.5)
    loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, side_views=True))
    r = loop.drive(reference_policy(loop), ref, "human", views=False, judge="road_centre", road=far)
    assert r.interventions == 0 and r.held_steps == 0
    assert r.mean_abs_road_offset_m == pytest.approx(2.5 - 0.806 - 0.8, abs=0.05)


def test_command_with_side_views_drives_a_checkpoint_on_the_side_frames(tmp_path, trained_on_curve):
    """`--side-views` on the command line: a checkpoint driven at 10 mph through a recording with side
    cameras, judged by estimated road truth; every judge reports its view-limit resets by cause."""
    out = tmp_path / "side.json"
    proc = subprocess.run([sys.executable, "-m", "models.closedloop", str(trained_on_curve), "--data",
                           str(FIX / "lake_a_40"), "--speed-mph", "10", "--side-views", "--road-estimate",
                           "--baselines", "road_servo", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    results = json.loads(out.read_text())
    assert [Path(r["checkpoint"]).name for r in results] == ["road_servo", Path(trained_on_curve).name]
    for r in results:
        for j in r["judges"].values():
            assert JUDGE_KEYS <= set(j) and 0 <= j["view_heading_resets"] <= j["view_limit_resets"]


def test_a_recordings_frames_are_decoded_once_and_the_views_are_the_same():
    """RecordingFrames is the loop's one frame cache: the center frames up front, a side frame on
    first use and then the same array (read-only) for every later policy and judge; the views it
    gives are the views read straight from the files."""
    ref = prepare_reference(FIX / "lake_a_40")
    frames = RecordingFrames(ref)
    assert len(frames.center) == len(ref.rows) and (frames.frame(3, "center") == read_image(ref.rows[3].center)).all()
    left = frames.frame(0, "left")
    assert left is frames.frame(0, "left") and not left.flags.writeable
    assert (left == read_image(ref.rows[0].left)).all()
    loop = ClosedLoop(config=LoopConfig(speed_mph=10.0, side_views=True))
    car = _LoopCar(SteeringActuator(), e=loop.camera.camera_offset_m("left") + 0.1)
    assert (loop._view(frames, ref.rows[0], 0, car, 0.0) == loop._view(None, ref.rows[0], 0, car, 0.0)).all()
    with pytest.raises(ValueError, match="center frames for"):
        RecordingFrames(ref, frames.center[:-1])



# --- the driver's path as geometry (benchmarks/forward_warp_check.py) ------------------------------

def _turning(ref, steering: float):
    """The reference with every row's steering set to `steering` (a driver on a circle)."""
    import dataclasses
    return dataclasses.replace(ref, rows=[dataclasses.replace(r, steering=steering) for r in ref.rows])


def test_the_driver_s_path_as_geometry_straight_and_on_a_circle(curve):
    loop = ClosedLoop(config=LoopConfig(speed_mph=10.0))
    straight = loop.path_geometry(_turning(curve, 0.0))
    j, k = 3, 10
    lat, fwd, yaw = loop.camera_from_frame(straight, j, loop.camera_in_segment(straight, k))
    assert (lat, yaw) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert fwd == pytest.approx(straight.arc_m[k] - straight.arc_m[j])
    circle_ref = _turning(curve, 0.3)
    circle = loop.path_geometry(circle_ref)
    kappa = loop._curvature(0.3)
    assert np.allclose(circle.heading_rad, kappa * circle.arc_m)
    # frame j's camera sees frame k's camera where the circle puts it: the rear axle moves along
    # the chord, the camera 2.6 m ahead of it turns with it (view_pose's warp, from farther back)
    lat, fwd, yaw = loop.camera_from_frame(circle, j, loop.camera_in_segment(circle, k))
    turn = kappa * (circle.arc_m[k] - circle.arc_m[j])
    assert yaw == pytest.approx(turn)
    assert lat == pytest.approx((1 - math.cos(turn)) / kappa + 2.6 * math.sin(turn), rel=1e-6)
    assert fwd == pytest.approx(math.sin(turn) / kappa + 2.6 * (math.cos(turn) - 1), rel=1e-6)
    assert (lat, fwd, yaw) == pytest.approx(loop.view_pose(0.0, 0.0, kappa, circle.arc_m[k] - circle.arc_m[j]))
    # a camera placed by a warp from frame k is found again from frame k
    pose = loop.camera_in_segment(circle, k, 0.4, 0.3, 0.05)
    assert loop.camera_from_frame(circle, k, pose) == pytest.approx((0.4, 0.3, 0.05))


def test_the_speed_steps_advance_along_the_path_geometry(curve, loop10):
    """The 10 mph steps and the path geometry are one path: each step's turn is the geometry's
    heading change between its start and its end."""
    path = loop10.path_geometry(curve)
    st = loop10.steps(curve)
    kappa = np.array([loop10._curvature(r.steering) for r in curve.rows])
    assert np.array_equal(path.curvature_per_m, kappa)
    th0 = path.heading_rad[st.frame] + kappa[st.frame] * st.delta_m
    th1 = path.heading_rad[st.end_frame] + kappa[st.end_frame] * st.end_delta_m
    assert np.allclose(st.turn_rad, th1 - th0)
    assert np.allclose(path.arc_m[st.end_frame] + st.end_delta_m - path.arc_m[st.frame] - st.delta_m,
                       st.v_mps * st.dt_s)


def test_the_cli_refuses_a_heading_limit_beyond_what_the_views_can_show(capsys):
    """models.closedloop --heading-limit-rad is bounded like the training loop's: past 0.5 rad a quarter
    of the view is made up, and the loop would judge a car on it."""
    from models.evaluation.closedloop import MAX_HEADING_LIMIT_RAD, main

    for bad in ("0.9", "0", "-0.1"):
        with pytest.raises(SystemExit) as exc:
            main([str(FIX / "lake_a_40"), "--data", str(FIX / "lake_a_40"), "--heading-limit-rad", bad])
        assert exc.value.code == 2
        assert f"--heading-limit-rad {float(bad):g}: must be in (0, {MAX_HEADING_LIMIT_RAD:g}]" in capsys.readouterr().err
