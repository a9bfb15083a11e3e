"""benchmarks/servo_pose_reader.py: the servo steering on a pose read from the view. A reader that
reads the loop's own pose drives exactly as the exact servo; RoadNet reads real fixture views and
their shifts with the loop's sign conventions; the causal filter averages noise and restarts."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from benchmarks.servo_feedforward_scale import judged_row, smoothed_feedforward
from benchmarks.servo_pose_reader import (CausalRoadFilter, ReadingLog, filtered_reader_servo_policy,
                                          reader_servo_policy, roadnet_reader)
from models.evaluation.closedloop import ClosedLoop, LoopConfig, RecordingFrames, RoadTruth, prepare_reference, road_servo_policy
from models.evaluation.road import read_json
from models.evaluation.road_filter import RoadFilter
from models.recordings.drivelog import read_recording

FIX = Path(__file__).parent / "fixtures"


def _centred_truth(tmp_path, rec):
    rows = read_recording(rec).rows
    path = tmp_path / f"{rec.name}.json"
    path.write_text(json.dumps([{"image": r.center.name, "offset_m": 0.0, "heading_rad": 0.0, "road_width_m": 8.0,
                                 "confidence": 1.0} for r in rows]))
    return path


def _loop_and_truth(tmp_path, rec):
    cfg = LoopConfig(speed_mph=10.0, side_views=True)
    loop = ClosedLoop(config=cfg)
    ref = prepare_reference(rec, cfg.gap_s)
    truth = RoadTruth.from_poses(read_json(_centred_truth(tmp_path, rec)), ref, min_confidence=cfg.road_min_confidence)
    return loop, ref, truth


def _true_camera_pose(loop):
    rear, heading = loop.road_pose
    return rear + loop.camera_m * math.sin(heading), heading, 0.05


def test_a_reader_of_the_loops_own_pose_drives_as_the_exact_servo(tmp_path):
    """The reader's camera pose is turned back into the rear axle's exactly: the same interventions
    and offsets as road_servo_policy on the same feed-forward, and a reading error of zero."""
    rec = FIX / "jungle_curve_120"
    loop, ref, truth = _loop_and_truth(tmp_path, rec)
    smooth = smoothed_feedforward(ref, 31)
    exact = judged_row(loop, lambda: road_servo_policy(loop, feedforward_of=smooth), ref, truth, rec)
    log = ReadingLog()

    def ff(view, row, offset_m, heading_rad):
        return smooth(row)
    read = judged_row(loop, lambda: reader_servo_policy(loop, lambda view: _true_camera_pose(loop), ff, log),
                      ref, truth, rec, views=True, frames=RecordingFrames(ref))
    assert exact["road_centre"] > 0           # the bends put the servo back: the comparison is not empty
    for key in ("road_centre", "departures", "over_the_edge", "mean_abs_road_offset_m"):
        assert read[key] == pytest.approx(exact[key]), key
    s = log.summary()
    assert s["reader_steps"] > 100 and s["reader_unsure_pct"] == 0.0
    assert s["reader_offset_err_p90_m"] == pytest.approx(0.0, abs=1e-9)


def test_a_reader_that_is_never_sure_steers_the_feed_forward_alone(tmp_path):
    rec = FIX / "jungle_curve_120"
    loop, ref, truth = _loop_and_truth(tmp_path, rec)
    log, got = ReadingLog(), []
    policy = reader_servo_policy(loop, lambda view: (3.0, 0.2, 9.0), lambda view, row, o, h: 0.125, log)
    loop.drive(lambda view, row: got.append(policy(view, row)) or got[-1], ref, "unsure", views=True,
               judge="road_centre", road=truth)
    assert got and set(got) == {0.125}
    assert log.summary()["reader_unsure_pct"] == 100.0


def test_roadnet_reads_a_real_view_and_its_shifts_with_the_loops_signs():
    """A lake frame warped 1 m right and 0.05 rad right reads about that much more (+ right); warped
    back by its own reading (the +pilot feed-forward's re-centring) it reads about the centre."""
    from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer
    from models.evaluation.road_net import load_road_net
    from models.core.preprocess import read_image

    read = roadnet_reader(load_road_net())
    synth = ViewSynthesizer(UNITY_CAMERA)
    rows = read_recording(FIX / "lake_a_40").rows
    d_off, d_hdg, centred = [], [], []
    for r in rows[::4]:
        rgb = read_image(r.center)
        off, hdg, sd = read(rgb)
        if sd > 0.3:
            continue
        off2, hdg2, _ = read(synth.warp(rgb, lateral_m=1.0, yaw_rad=0.05).copy())
        d_off.append(off2 - off)
        d_hdg.append(hdg2 - hdg)
        centred.append(read(synth.warp(rgb, lateral_m=-off, yaw_rad=-hdg).copy())[0])
    assert len(d_off) >= 3
    assert np.median(d_off) == pytest.approx(1.0, abs=0.3)
    assert np.median(d_hdg) == pytest.approx(0.05, abs=0.04)
    assert np.median(np.abs(centred)) < 0.3


def test_the_causal_filter_averages_noisy_readings_gates_an_outlier_and_restarts():
    kf = CausalRoadFilter(RoadFilter())
    rng = np.random.default_rng(0)
    raw, filtered = [], []
    for _ in range(300):                       # a car holding 0.5 m right, straight along the road
        kf.predict(4.47, 1 / 15, 0.0, 0.0)
        z = 0.5 + rng.normal(0, 0.3)
        kf.update(z, rng.normal(0, 0.05), 1.0, 0.3)
        raw.append(z - 0.5)
        filtered.append(kf.x[0] - 0.5)
    assert np.std(filtered[50:]) < 0.5 * np.std(raw[50:])
    before = kf.x.copy()
    kf.update(6.0, 0.0, 1.0, 0.3)             # a misread far off the prediction is rejected
    assert kf.x[0] == pytest.approx(before[0])
    for _ in range(10):                       # no reading for longer than max_coast_s: unknown, then
        kf.predict(4.47, 1 / 15, 0.0, 0.0)    # it restarts on the next reading
    assert kf.x is None
    kf.update(-1.0, 0.0, 1.0, 0.3)
    assert kf.x[0] + 3.0 * kf.x[1] == pytest.approx(-1.0)


def test_the_filtered_reader_restarts_when_the_loop_puts_the_car_back(tmp_path, monkeypatch):
    import benchmarks.servo_pose_reader as spr

    rec = FIX / "jungle_curve_120"
    loop, ref, truth = _loop_and_truth(tmp_path, rec)
    resets = []
    original = spr.CausalRoadFilter.reset
    monkeypatch.setattr(spr.CausalRoadFilter, "reset", lambda self: resets.append(loop.put_backs) or original(self))
    log = ReadingLog()
    smooth = smoothed_feedforward(ref, 31)
    policy = filtered_reader_servo_policy(loop, lambda view: _true_camera_pose(loop), lambda view, row, o, h: smooth(row),
                                          log, 4.47, 1 / 15)
    before = loop.put_backs
    result = loop.drive(policy, ref, "kf", views=True, judge="road_centre", road=truth)
    assert result.interventions > 0
    assert loop.put_backs - before == result.interventions + 1     # each drive starts with a put-back too
    # one restart per put-back (besides any after coasting), on the step after it
    assert set(range(before + 1, loop.put_backs + 1)) <= set(resets)
    # exact readings through the filter stay near the truth (its motion model lags on the bends)
    assert log.summary()["reader_offset_err_median_m"] < 0.2


def test_the_jump_guard_unknows_the_rows_around_a_jump_no_car_could_make(tmp_path):
    """RoadTruth.jumps: a 1.5 m sideways jump of the truth between two frames is found, a driver
    yawed 0.3 rad from the road sliding across it at its speed is not; with jump_guard the rows
    within JUMP_GUARD_ROWS of the jump count as unknown and the rest stay."""
    from models.evaluation.closedloop import JUMP_GUARD_ROWS

    rec = FIX / "jungle_curve_120"
    ref = prepare_reference(rec, LoopConfig().gap_s)
    rows = read_recording(rec).rows
    n = len(rows)
    # a driver yawed 0.3 rad to the right, moving across the road as its recorded speed says ...
    travel = np.array([r.speed_mph * 0.44704 for r in ref.rows]) * ref.dt_s
    offset = np.concatenate([[-2.0], -2.0 + np.cumsum(travel[:-1] * math.sin(0.3))])
    offset = np.clip(offset, -3.0, 3.0)
    heading = np.where(np.abs(offset) < 3.0, 0.3, 0.0)
    offset[60:] += 1.5                                   # ... and a misread 1.5 m jump at row 60
    poses = [{"image": r.center.name, "offset_m": float(o), "heading_rad": float(h), "road_width_m": 8.0,
              "confidence": 1.0} for r, o, h in zip(rows, offset, heading)]
    plain = RoadTruth.from_poses(poses, ref)
    assert plain.jumps(ref) == [60]
    guarded = RoadTruth.from_poses(poses, ref, jump_guard=True)
    assert not any(guarded.known(i) for i in range(60 - JUMP_GUARD_ROWS, 60 + JUMP_GUARD_ROWS))
    assert guarded.known(60 - JUMP_GUARD_ROWS - 1) and guarded.known(60 + JUMP_GUARD_ROWS)
    assert guarded.coverage() < plain.coverage() == 1.0


def test_the_jump_guard_spares_a_servo_a_wheel_over_an_edge_that_only_the_truth_crossed(tmp_path):
    """A truth that jumps 3 m sideways for a while puts the road-centre servo's wheel over the
    edge on the departure judge; with --road-jump-guard (LoopConfig.road_jump_guard) it does not."""
    import dataclasses

    rec = FIX / "jungle_curve_120"
    rows = read_recording(rec).rows
    offs = [0.0] * 50 + [3.0] * 8 + [0.0] * (len(rows) - 58)
    path = tmp_path / f"{rec.name}.json"
    path.write_text(json.dumps([{"image": r.center.name, "offset_m": o, "heading_rad": 0.0, "road_width_m": 7.0,
                                 "confidence": 1.0} for r, o in zip(rows, offs)]))
    from benchmarks.heldout_drivers import cached_loop_truth

    cfg = LoopConfig(speed_mph=10.0, side_views=True)
    counts = {}
    for guard in (False, True):
        c = dataclasses.replace(cfg, road_jump_guard=guard)
        loop = ClosedLoop(config=c)
        ref, truth = cached_loop_truth(rec, tmp_path, c)
        r = loop.drive(road_servo_policy(loop), ref, "servo", views=False, judge="road_departure", road=truth)
        counts[guard] = r.rule_interventions
    assert counts[False] >= 1 and counts[True] == 0
