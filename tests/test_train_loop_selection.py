"""Epoch selection by the real-frame closed loop at the server's speed, judged by the road
(models.training.train --loop-data --loop-speed-mph --loop-road-json --loop-judge): each epoch's
score is in the checkpoint's history and the curve, the best epoch by that judge is the one kept,
and options that cannot work are refused before any data is read."""
from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from models.core.checkpoint import read_checkpoint_dict
from models.evaluation.road import estimate_recording, write_json
from models.recordings.drivelog import read_recording
from models.training.augment import AugmentConfig
from models.training.learning_curve import curve_path, read_curve
from models.training.train import TrainConfig, main, run_training

FIX = Path(__file__).parent / "fixtures"
LOOP = [FIX / "lake_w_10", FIX / "jungle_a_20"]


def _road_json(tmp: Path) -> list[str]:
    out = []
    for rec in LOOP:
        path = tmp / f"{rec.name}.road.json"
        write_json(estimate_recording(rec), read_recording(rec).rows, path)
        out.append(str(path))
    return out


def test_epochs_are_scored_at_10_mph_by_the_road_judge_and_the_best_is_kept(tmp_path):
    road = _road_json(tmp_path)
    out = tmp_path / "sel.pt"
    config = TrainConfig(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=2, batch_size=16, out=str(out),
                         seed=1, val_fraction=0.25, block_rows=5, guard_rows=1, augment=AugmentConfig(view_prob=0.5),
                         threads=1, progress=False, plot=False, loop_data=[str(p) for p in LOOP],
                         loop_speed_mph=10.0, loop_road_json=road, loop_judge="road_centre", keep_epochs=True)
    assert run_training(config).finished
    prov = read_checkpoint_dict(out)["provenance"]
    # --keep-epochs keeps the files the loop drove; the best one holds the checkpoint's weights
    assert sorted(p.name for p in tmp_path.glob("sel_epoch*.pt")) == ["sel_epoch01.pt", "sel_epoch02.pt"]
    best = read_checkpoint_dict(tmp_path / f"sel_epoch{prov['best_epoch']:02d}.pt")["state_dict"]
    assert all(torch.equal(best[k], v) for k, v in read_checkpoint_dict(out)["state_dict"].items())
    assert "road_centre judge" in prov["selected_by"] and "10 mph" in prov["selected_by"]
    scores = [h["closed_loop"] for h in prov["history"]]
    assert len(scores) == 2
    for s in scores:
        assert s["judge"] == "road_centre" and s["speed_mph"] == 10.0 and s["km"] > 0
        # km is stored rounded to 1 m; the rate uses the unrounded distance
        assert s["interventions_per_km"] == pytest.approx(s["interventions"] / s["km"], rel=0.0006 / s["km"])
        assert set(s["per_recording"]) == {p.name for p in LOOP}
        for rec in s["per_recording"].values():     # every judge's rate, side by side
            assert set(rec["per_km"]) == {"driver_path", "road_centre", "road_departure"}
        # the selecting count is the road-centre judge's, summed over the recordings
        assert s["interventions"] == sum(r["interventions"] for r in s["per_recording"].values())
        # and of those, the rule's own (not the view running out, not the fallback where the road is unknown)
        assert 0 <= s["rule_interventions"] <= s["interventions"]
        assert s["rule_interventions"] == sum(r["rule_interventions"] for r in s["per_recording"].values())
    rates = [s["interventions_per_min"] for s in scores]
    assert prov["best_epoch"] == 1 + rates.index(min(rates))
    curve = read_curve(curve_path(out))
    assert [c["closed_loop"]["judge"] for c in curve] == ["road_centre", "road_centre"]


@pytest.mark.parametrize("extra, message", [
    (["--loop-judge", "road_centre"], "needs --loop-road-json"),
    (["--loop-judge", "lane"], "--loop-judge 'lane'"),
    (["--loop-road-json", "a.json"], "1 files for 2 --loop-data recordings"),
    (["--loop-speed-mph", "45"], "--loop-speed-mph 45: must be in (0, 30]"),
    (["--loop-view-resets", "all"], "--loop-view-resets 'all': one of counted, excused"),
])
def test_loop_options_that_cannot_work_are_one_line_errors(tmp_path, caplog, extra, message):
    argv = ["--data", str(FIX / "lake_a_40"), "--epochs", "1", "--out", str(tmp_path / "x.pt"), "--no-progress",
            "--loop-data", *map(str, LOOP), *extra]
    with caplog.at_level(logging.ERROR):
        assert main(argv) == 2
    assert message in caplog.text
    assert not (tmp_path / "x.pt").exists()
    assert "Traceback" not in caplog.text


def test_two_processes_select_by_the_closed_loop_like_one(tmp_path):
    """--procs 2 with --loop-data: the main process drives the loop and every process gets its score,
    so all agree on the kept epoch (the other process once failed on a missing score)."""
    road = _road_json(tmp_path)
    out = tmp_path / "sel2.pt"
    config = TrainConfig(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=2, batch_size=16, out=str(out),
                         seed=1, val_fraction=0.25, block_rows=5, guard_rows=1, augment=AugmentConfig(view_prob=0.5),
                         threads=1, procs=2, progress=False, plot=False, loop_data=[str(p) for p in LOOP],
                         loop_speed_mph=10.0, loop_road_json=road, loop_judge="road_centre")
    assert run_training(config).finished
    prov = read_checkpoint_dict(out)["provenance"]
    scores = [h["closed_loop"] for h in prov["history"]]
    assert len(scores) == 2 and all(s["judge"] == "road_centre" and s["km"] > 0 for s in scores)
    rates = [s["interventions_per_min"] for s in scores]
    assert prov["best_epoch"] == 1 + rates.index(min(rates))


def test_the_selection_loop_can_take_its_views_from_the_nearest_camera():
    """--loop-side-views drives the selection loop as heldout_drivers.py --side-views does, and the
    checkpoint's provenance says so."""
    from models.training.train import _loop_selection, build_parser

    args = build_parser().parse_args(["--data", "x", "--loop-data", "y", "--loop-speed-mph", "10", "--loop-side-views"])
    assert args.loop_side_views
    on = TrainConfig(data=["x"], loop_data=["y"], loop_speed_mph=10.0, loop_side_views=True)
    off = TrainConfig(data=["x"], loop_data=["y"], loop_speed_mph=10.0)
    assert "nearest camera" in _loop_selection(on) and "nearest camera" not in _loop_selection(off)


def test_two_loop_recordings_of_one_folder_name_are_scored_apart(tmp_path):
    """Two drivers' recordings may both be called `track1`: the selection score files each under
    its own path then, so neither's counts overwrite the other's (the totals are their sum)."""
    import shutil

    from models.training.train import loop_recording_keys

    loop = []
    for who in ("driver_a", "driver_b"):
        shutil.copytree(FIX / "jungle_a_20", tmp_path / who / "track1")
        loop.append(str(tmp_path / who / "track1"))
    assert loop_recording_keys([str(p) for p in LOOP]) == [p.name for p in LOOP]
    assert loop_recording_keys(loop) == loop
    out = tmp_path / "same.pt"
    config = TrainConfig(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=1, batch_size=16, out=str(out),
                         seed=1, val_fraction=0.25, block_rows=5, guard_rows=1, threads=1, progress=False,
                         plot=False, loop_data=loop, loop_speed_mph=10.0)
    assert run_training(config).finished
    s = read_checkpoint_dict(out)["provenance"]["history"][0]["closed_loop"]
    assert list(s["per_recording"]) == loop
    a, b = (s["per_recording"][p] for p in loop)
    assert a == b     # the same frames driven by the same model
    assert s["interventions"] == a["interventions"] + b["interventions"]


def test_the_selection_loop_takes_the_heading_limit_it_is_given(tmp_path):
    """--loop-heading-limit-rad reaches the loop: the epoch's score is what models.closedloop gives the
    same file at that limit (a tight one, which resets the car where the default would not), and the
    provenance says which limit selected it."""
    from models.evaluation.closedloop import LoopConfig, evaluate_closed_loop
    from models.evaluation.road import read_json

    road = _road_json(tmp_path)
    out = tmp_path / "lim.pt"
    config = TrainConfig(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=1, batch_size=16, out=str(out),
                         seed=1, val_fraction=0.25, block_rows=5, guard_rows=1, threads=1, progress=False,
                         plot=False, loop_data=[str(p) for p in LOOP], loop_speed_mph=10.0, loop_road_json=road,
                         loop_judge="road_centre", loop_heading_limit_rad=0.02, keep_epochs=True)
    assert run_training(config).finished
    prov = read_checkpoint_dict(out)["provenance"]
    assert "heading limit 0.02 rad" in prov["selected_by"]
    score = prov["history"][0]["closed_loop"]["interventions"]

    def loop_count(**limit) -> int:
        rows = evaluate_closed_loop([tmp_path / "lim_epoch01.pt"], [str(p) for p in LOOP], baselines=(), threads=1,
                                    config=LoopConfig(speed_mph=10.0, **limit), road=[read_json(p) for p in road],
                                    judges=("driver_path", "road_centre", "road_departure"))
        return sum(r["judges"]["road_centre"]["interventions"] for r in rows)

    assert score == loop_count(heading_limit_rad=0.02)
    assert score > loop_count()                     # the default 0.2 rad resets it less often
    with pytest.raises(ValueError, match="--loop-heading-limit-rad 0.9"):
        run_training(TrainConfig(data=[str(FIX / "lake_a_40")], out=str(tmp_path / "x.pt"), loop_data=[str(LOOP[0])],
                                 loop_speed_mph=10.0, loop_heading_limit_rad=0.9, progress=False))


def test_the_selection_loop_can_excuse_the_view_resets_of_a_yawed_driver(tmp_path):
    """--loop-view-resets excused reaches the loop: the epoch's score is what models.closedloop gives
    the same file with view_resets "excused" (at a heading limit tight enough to reset the car), the
    provenance says so, and a wrong value is refused before training."""
    from models.evaluation.closedloop import LoopConfig, evaluate_closed_loop
    from models.evaluation.road import read_json

    road = _road_json(tmp_path)
    out = tmp_path / "exc.pt"
    config = TrainConfig(data=[str(FIX / "lake_a_40")], arch="laksnet", epochs=1, batch_size=16, out=str(out),
                         seed=1, val_fraction=0.25, block_rows=5, guard_rows=1, threads=1, progress=False,
                         plot=False, loop_data=[str(p) for p in LOOP], loop_speed_mph=10.0, loop_road_json=road,
                         loop_judge="road_centre", loop_heading_limit_rad=0.02, loop_view_resets="excused",
                         keep_epochs=True)
    assert run_training(config).finished
    prov = read_checkpoint_dict(out)["provenance"]
    assert "view resets excused" in prov["selected_by"] and prov["loop_view_resets"] == "excused"
    score = prov["history"][0]["closed_loop"]["interventions"]

    def loop_count(mode) -> int:
        rows = evaluate_closed_loop([tmp_path / "exc_epoch01.pt"], [str(p) for p in LOOP], baselines=(), threads=1,
                                    config=LoopConfig(speed_mph=10.0, heading_limit_rad=0.02, view_resets=mode),
                                    road=[read_json(p) for p in road],
                                    judges=("driver_path", "road_centre", "road_departure"))
        return sum(r["judges"]["road_centre"]["interventions"] for r in rows)

    assert score == loop_count("excused") < loop_count("counted")
    with pytest.raises(ValueError, match="--loop-view-resets 'all'"):
        run_training(TrainConfig(data=[str(FIX / "lake_a_40")], out=str(tmp_path / "x.pt"), loop_data=[str(LOOP[0])],
                                 loop_speed_mph=10.0, loop_view_resets="all", progress=False))
