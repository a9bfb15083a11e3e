"""benchmarks/feedforward_gain.py: the slopes of a steering on feed-forward, offset and heading are read
back where they are known, and only confident road poses of the right rows are used;
benchmarks/steering_variants.py: each variant changes the output or the loop as it says."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.feedforward_gain import fit, known_frames, label_of
from models.recordings.drivelog import read_recording
from models.training.dataset import smooth_steering

FIX = Path(__file__).parent / "fixtures"


def test_the_labels_slopes_are_the_taught_gains_and_a_linear_policy_reads_back_exactly():
    rng = np.random.default_rng(0)
    ff, off, head = rng.uniform(-0.3, 0.3, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(-0.1, 0.1, 400)
    got = fit(0.02 + 0.5 * ff - 0.07 * off - 0.9 * head, ff, off, head)
    assert got["feedforward"] == pytest.approx(0.5) and got["offset_per_m"] == pytest.approx(-0.07)
    assert got["heading_per_rad"] == pytest.approx(-0.9) and got["r2"] == pytest.approx(1.0)
    labels = fit(label_of(ff, off, head, 10.0), ff, off, head)
    assert labels["feedforward"] == pytest.approx(1.0, abs=0.1)          # near-linear in the feed-forward
    assert labels["offset_per_m"] == pytest.approx(-0.134, abs=0.01)     # the labels' taught gains
    assert labels["heading_per_rad"] == pytest.approx(-1.34, abs=0.1)


def test_the_table_gives_a_models_error_against_the_label_in_metres_of_offset():
    from benchmarks.feedforward_gain import table

    base = {"track": "lake", "frames": 10, "feedforward": 0.8, "offset_per_m": -0.11, "heading_per_rad": -0.7,
            "r2": 0.8}
    text = table([{**base, "policy": "labels", "offset_per_m": -0.15},
                  {**base, "policy": "m.pt", "feedforward_share": 0.9, "offset_per_m_share": 0.7,
                   "heading_per_rad_share": 0.5, "residual_sd": 0.105, "residual_sd_m": 0.70}])
    assert "| m.pt | lake | 10 | 0.80 (90 %) | -0.110 (70 %) | -0.70 (50 %) | 0.80 | 0.105 / 0.70 m |" in text
    assert "| labels | lake | 10 | 0.80 | -0.150 | -0.70 | 0.80 | |" in text


def test_only_confident_known_poses_are_used_with_their_own_rows_feed_forward(tmp_path):
    rec = FIX / "lake_a_40"
    rows = read_recording(rec).rows
    entries = [{"image": r.center.name, "offset_m": None if i % 3 == 0 else 0.1 * i, "heading_rad": 0.0,
                "road_width_m": 8.0, "confidence": 0.5 if i % 4 == 0 else 0.9} for i, r in enumerate(rows)]
    (tmp_path / "road.json").write_text(json.dumps(entries))
    frames = known_frames(rec, tmp_path / "road.json", every=2)
    ff = smooth_steering([r.steering for r in rows], 5)
    want = [i for i in range(0, len(rows), 2) if i % 3 != 0 and i % 4 != 0]
    assert [f[0] for f in frames] == [rows[i].center for i in want]
    assert [f[1] for f in frames] == pytest.approx([ff[i] for i in want])
    assert [f[2] for f in frames] == pytest.approx([0.1 * i for i in want])


def test_the_regressor_can_be_the_drivers_steering_smoothed_longer_than_the_label(tmp_path):
    """--regressor-window: the fit's feed-forward regressor is the steering smoothed over more rows;
    the label keeps its own 5-row feed-forward."""
    rec = FIX / "lake_a_40"
    rows = read_recording(rec).rows
    (tmp_path / "road.json").write_text(json.dumps(
        [{"image": r.center.name, "offset_m": 0.0, "heading_rad": 0.0, "road_width_m": 8.0, "confidence": 0.9}
         for r in rows]))
    frames = known_frames(rec, tmp_path / "road.json", every=1, regressor_window=15)
    steering = [r.steering for r in rows]
    assert [f[1] for f in frames] == pytest.approx(list(smooth_steering(steering, 5)))
    assert [f[4] for f in frames] == pytest.approx(list(smooth_steering(steering, 15)))
    assert [f[4] for f in known_frames(rec, tmp_path / "road.json", every=1)] == pytest.approx([f[1] for f in frames])


def test_the_low_pass_variant_smooths_the_output_and_starts_again_per_drive():
    from benchmarks.steering_variants import variant
    from models.evaluation.closedloop import LoopConfig

    cfg = LoopConfig(speed_mph=10.0)
    outputs = iter([1.0, 0.0, 0.0, 1.0])
    ema, same = variant("ema:0.5", lambda v, row: next(outputs), cfg)
    assert same is cfg
    assert [ema(None, None) for _ in range(3)] == pytest.approx([1.0, 0.5, 0.25])
    ema.reset()
    assert ema(None, None) == pytest.approx(1.0)                # no memory of the last drive
    with pytest.raises(SystemExit, match="0 <= A < 1"):
        variant("ema:1", lambda v, row: 0.0, cfg)


def test_steering_variants_change_the_output_or_the_loop_and_nothing_else():
    from benchmarks.steering_variants import variant
    from models.evaluation.closedloop import LoopConfig

    cfg = LoopConfig(speed_mph=10.0)
    view = np.zeros((160, 320, 3), np.uint8)
    view[:, :100] = 200                                    # brighter on the left
    lean = lambda v, row: 0.8 * (float(v[:, :160].mean()) - float(v[:, 160:].mean())) / 200.0  # noqa: E731
    assert variant("plain", lean, cfg) == (lean, cfg)
    half, same = variant("scale:0.5", lean, cfg)
    assert same is cfg and half(view, None) == pytest.approx(0.5 * lean(view, None))
    assert variant("scale:4", lean, cfg)[0](view, None) == 1.0          # clamped to the steering range
    mirror, _ = variant("mirror", lean, cfg)
    assert mirror(view, None) == pytest.approx(lean(view, None))      # an antisymmetric policy is its own mirror mean
    biased, _ = variant("mirror", lambda v, row: lean(v, row) + 0.1, cfg)
    assert biased(view, None) == pytest.approx(lean(view, None))      # a constant bias cancels
    policy, tight = variant("view-limit:1", lean, cfg)
    assert policy is lean and tight.view_limit_m == 1.0 and cfg.view_limit_m == 2.0
    with pytest.raises(SystemExit, match="unknown variant"):
        variant("smooth", lean, cfg)


def test_the_held_out_table_splits_the_judges_by_track():
    """benchmarks/heldout_drivers.road_markdown: the per-track table divides each track's counts by
    that track's kilometres (a wheel over the edge = departures less the view-limit resets)."""
    from benchmarks.heldout_drivers import road_markdown

    def row(rec, km, centre, dep, resets):
        judge = lambda n, v=0: {"interventions": n, "interventions_per_km": n / km, "interventions_per_min": 0.0,  # noqa: E731
                                "autonomy_pct": 0.0, "first_intervention_s": None, "fallback_frames": 0,
                                "view_limit_resets": v, "mean_abs_road_offset_m": 0.5}
        return {"label": "m", "recording": rec, "distance_km": km, "road_coverage_pct": 90.0,
                "interventions_per_min": 0.0, "recorded_builtin_per_min": None, "recorded_unity_per_min": None,
                "judges": {"driver_path": judge(0), "road_centre": judge(centre), "road_departure": judge(dep, resets)}}
    rows = [row("lake_w_150", 2.0, 10, 6, 2), row("12-0xR4Y-Track", 2.0, 2, 2, 0), row("15-b-sh-track2_new", 0.5, 5, 4, 1)]
    text = road_markdown(rows, [], 10.0)
    assert "| m | lake | 4.00 | 3.0 | n/a | 2.0 | 1.5 | n/a |" in text          # written before the loop counted them
    assert "| m | jungle | 0.50 | 10.0 | n/a | 8.0 | 6.0 | n/a |" in text
    # with the driver's-path interventions where the road was unknown counted, they leave the edge column,
    # and the road-centre rule itself leaves out them and the view-limit resets
    for r, n in zip(rows, (3, 1, 2)):
        r["judges"]["road_departure"]["fallback_interventions"] = n
        r["judges"]["road_centre"]["fallback_interventions"] = 1
        r["judges"]["road_centre"]["view_limit_resets"] = 1
        r["elapsed_s"] = 600.0
    text = road_markdown(rows, [], 10.0)
    assert "| m | lake | 4.00 | 3.0 | 2.0 | 2.0 | 0.5 | 1.0 |" in text          # (10 + 2 - 4) road centre of its own
    assert "| m | jungle | 0.50 | 10.0 | 6.0 | 8.0 | 2.0 | 4.0 |" in text
    assert "| 4.0 / 92 |" in text                                          # lake_w_150: 8 in 2 km, 8 x 6 s of 600 s
    assert "| 0.67 / 1.33 / 0.67 |" in text                              # all tracks: 3 edge, 6 rule, 3 view in 4.5 km
    assert "wheel over a known edge (--trace-interventions)" not in text
    # traced: only the departure judge's own rule is listed, with whether the driver was over the edge too
    ev = {"time_s": 12.34, "steps_since_switch": 3, "car_road_offset_m": -2.9, "limit_m": 2.75}
    rows[0]["judges"]["road_departure"]["intervention_events"] = [
        {**ev, "frame": 40, "kind": "rule", "driver_road_offset_m": -2.8},
        {**ev, "frame": 50, "kind": "fallback", "car_road_offset_m": None, "driver_road_offset_m": None},
        {**ev, "frame": 30, "kind": "rule", "driver_road_offset_m": 1.0}]
    traced = road_markdown(rows, [], 10.0).split("(--trace-interventions)")[1]
    assert traced.count("| lake_w_150 | m |") == 2
    assert traced.index("| lake_w_150 | m | 30 | 12.3 | -2.90 | +1.00 | 2.75 | no | 3 |") < \
        traced.index("| lake_w_150 | m | 40 | 12.3 | -2.90 | -2.80 | 2.75 | yes | 3 |")


def test_the_servos_pose_error_has_the_asked_size_and_memory():
    """benchmarks/servo_pose_noise.py: an AR(1) error with sd sigma (heading sigma * 0.1 rad/m) whose
    lag-one correlation is exp(-dt / correlation)."""
    from benchmarks.servo_pose_noise import HEADING_RAD_PER_M, PoseError

    err = PoseError(0.4, correlation_s=1.0, seed=3)
    x = np.array([err.step(0.1) for _ in range(40000)])
    assert x[:, 0].std() == pytest.approx(0.4, rel=0.05)
    assert x[:, 1].std() == pytest.approx(0.4 * HEADING_RAD_PER_M, rel=0.05)
    assert np.corrcoef(x[1:, 0], x[:-1, 0])[0, 1] == pytest.approx(np.exp(-0.1), abs=0.01)
    assert np.all(PoseError(0.0, 1.0, 0).step(0.1) == 0.0)


def test_a_servo_that_misreads_its_pose_needs_more_interventions(tmp_path):
    """The ladder on the jungle's bends, the driver on the road centre: a metre of pose error puts the
    car back at least twice as often as none (seeds 0-5: 6-13 against 2), and the same seed gives
    the same drive."""
    from benchmarks.servo_pose_noise import run

    rec = FIX / "jungle_curve_120"
    rows = read_recording(rec).rows
    (tmp_path / f"{rec.name}.json").write_text(json.dumps(
        [{"image": r.center.name, "offset_m": 0.0, "heading_rad": 0.0, "road_width_m": 8.0, "confidence": 1.0}
         for r in rows]))
    ladder = {r["sigma_m"]: r for r in run([rec], tmp_path, None, (0.0, 1.0))}
    assert ladder[1.0]["road_centre"] >= 2 * ladder[0.0]["road_centre"] > 0
    again = {r["sigma_m"]: r for r in run([rec], tmp_path, None, (1.0,))}
    assert again[1.0] == ladder[1.0]
    # the servo's return distance: a 5 m pursuit holds the exact pose nearer the centre than 10 m
    (hard,) = run([rec], tmp_path, None, (0.0,), return_distance_m=5.0)
    assert hard["return_distance_m"] == 5.0 and ladder[0.0]["return_distance_m"] == 10.0
    assert hard["mean_abs_road_offset_m"] < ladder[0.0]["mean_abs_road_offset_m"]


def test_stored_closed_loop_results_render_as_the_held_out_tables(tmp_path):
    """benchmarks/heldout_drivers.py --render: a models.closedloop --json list (labelled by checkpoint
    file name) or this script's own {"rows": ...} gives the same markdown, and a file without the road
    judges is refused."""
    import subprocess
    import sys

    judge = {"interventions": 2, "interventions_per_km": 2.0, "interventions_per_min": 0.7, "autonomy_pct": 80.0,
             "first_intervention_s": 3.0, "fallback_frames": 0, "view_limit_resets": 1, "fallback_interventions": 0,
             "mean_abs_road_offset_m": 0.4}
    row = {"checkpoint": "data/x/laksnet_try.pt", "recording": "lake_w_150", "distance_km": 1.0, "elapsed_s": 180.0,
           "road_coverage_pct": 95.0, "interventions_per_min": 0.7, "speed_mph": 10.0,
           "judges": {"driver_path": judge, "road_centre": judge, "road_departure": judge}}
    (tmp_path / "list.json").write_text(json.dumps([row]))
    (tmp_path / "rows.json").write_text(json.dumps({"speed_mph": 10.0, "rows": [{**row, "label": "laksnet_try.pt"}]}))
    (tmp_path / "bad.json").write_text(json.dumps([{"checkpoint": "a.pt"}]))
    root = Path(__file__).resolve().parents[1]

    def rendered(*names: str) -> list[str]:
        texts = []
        for name in names:
            proc = subprocess.run([sys.executable, "benchmarks/heldout_drivers.py", "--data", "x", "--render",
                                   str(tmp_path / f"{name}.json"), "--out", str(tmp_path / name), "--old", ""],
                                  cwd=root, capture_output=True, text=True, timeout=120)
            assert proc.returncode == 0, proc.stderr
            texts.append((tmp_path / f"{name}.md").read_text())
        return texts

    texts = rendered("list", "rows")
    assert texts[0] == texts[1]
    assert "| laksnet_try.pt | lake | 1.00 | 2.0 | 1.0 | 2.0 | 1.0 | 0.0 |" in texts[0]
    # the options a run was judged with reach the title, from either file's record of them
    (tmp_path / "guarded_list.json").write_text(json.dumps([{**row, "run": {"road_jump_guard": True,
                                                                         "road_min_confidence": 0.75}}]))
    (tmp_path / "guarded_rows.json").write_text(json.dumps({"speed_mph": 10.0, "road_jump_guard": True,
                                                            "road_min_confidence": 0.75,
                                                            "rows": [{**row, "label": "laksnet_try.pt"}]}))
    guarded = rendered("guarded_list", "guarded_rows")
    assert guarded[0] == guarded[1]
    assert "--road-jump-guard" in guarded[0] and "--road-min-confidence 0.75" in guarded[0]
    assert "--road-jump-guard" not in texts[0]
    proc = subprocess.run([sys.executable, "benchmarks/heldout_drivers.py", "--data", "x", "--render",
                           str(tmp_path / "bad.json"), "--out", str(tmp_path / "bad")],
                          cwd=root, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no road-judge results" in proc.stderr
