"""benchmarks/view_reset_causes.py: the road-centre judge's interventions by kind, and whether a
heading reset found the car or the recorded driver off the road's direction."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.view_reset_causes import causes, main as causes_main, table  # noqa: E402
from models.closedloop import main as closedloop_main  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402

FIX = ROOT / "tests" / "fixtures"


def _event(frame, kind, heading_rad, road_offset_m):
    return {"frame": frame, "kind": kind, "car_heading_rad": heading_rad, "car_road_offset_m": road_offset_m}


def test_heading_resets_are_told_apart_by_whose_heading_left_the_road(tmp_path):
    truth = [{"offset_m": 0.0, "heading_rad": 0.0} for _ in range(10)]
    truth[3]["heading_rad"] = 0.35                  # the driver yawed 0.35 rad right of the road at frame 3
    truth[5] = {"offset_m": None, "heading_rad": None}
    (tmp_path / "rec.json").write_text(json.dumps(truth))
    events = [_event(1, "rule", 0.05, 1.2), _event(2, "fallback", 0.1, None),
              _event(3, "view", -0.31, 0.4),        # aligned with the road: the driver's yaw
              _event(4, "view", 0.32, 0.6),         # the car's own yaw
              _event(6, "view", 0.05, 0.9),         # too far from every recorded camera
              _event(5, "view", 0.31, None)]        # the road unknown
    results = [{"checkpoint": "zero", "recording": "rec", "distance_km": 1.0, "judges": {}},
               {"checkpoint": "ck/a.pt", "recording": "rec", "distance_km": 0.5, "run": {"trace_interventions": True},
                "judges": {"road_centre": {"intervention_events": events}}},
               {"checkpoint": "ck/b.pt", "recording": "rec", "distance_km": 0.5, "run": {"trace_interventions": True},
                "judges": {"road_centre": {}}}]          # traced, nothing to trace
    a, b = causes(results, tmp_path, 0.3)
    assert (a["policy"], a["interventions"], a["rule"], a["fallback"], a["view"]) == ("a.pt", 6, 1, 1, 4)
    assert (a["view_heading"], a["view_offset"], a["view_road_unknown"]) == (3, 1, 1)
    assert a["heading_resets_with_truth"] == 2 and a["driver_more_yawed"] == 1
    assert a["car_from_road_median_rad"] == pytest.approx((0.04 + 0.32) / 2)
    assert b["interventions"] == 0 and b["car_from_road_median_rad"] is None
    assert "| a.pt | rec | 0.50 | 6 | 1 | 1 | 3 / 1 (1) |" in table([a, b])
    with pytest.raises(ValueError, match="trace-interventions"):
        causes([{**results[2], "run": {}}], tmp_path, 0.3)


def test_on_a_real_loop_run_its_counts_are_the_loop_s_own(tmp_path):
    rec = FIX / "lake_a_40"
    truth = [{"image": r.center.name, "offset_m": 2.6, "heading_rad": 0.0, "road_width_m": 8.0, "confidence": 1.0}
             for r in read_recording(rec).rows]
    (tmp_path / f"{rec.name}.json").write_text(json.dumps(truth))
    out = tmp_path / "loop.json"
    assert closedloop_main(["--data", str(rec), "--baselines", "zero,road_servo", "--judges", "road_centre",
                            "--speed-mph", "10", "--heading-limit-rad", "0.3", "--trace-interventions",
                            "--road-json", str(tmp_path / f"{rec.name}.json"), "--json", str(out),
                            "--log-level", "WARNING"]) == 0
    loop = {r["checkpoint"]: r["judges"]["road_centre"] for r in json.loads(out.read_text())}
    assert causes_main([str(out), "--road-dir", str(tmp_path), "--out", str(tmp_path / "c")]) == 0  # limit from the run
    (row,) = json.loads((tmp_path / "c.json").read_text())
    servo = loop["road_servo"]
    assert row["policy"] == "road_servo" and row["interventions"] == servo["interventions"]
    assert row["view"] == servo["view_limit_resets"] and row["fallback"] == servo["fallback_interventions"] == 0
    assert row["view_heading"] == servo["view_heading_resets"]
    assert row["view_offset"] > 0      # the road centre 2.6 m from the driver: past the 2 m view limit
    # the loop's own field says which limit each view reset passed; here, the offset's every time
    events = servo["intervention_events"]
    assert [e["view_limit"] for e in events if e["kind"] == "view"] == ["offset"] * row["view_offset"]
    assert all(e["view_limit"] is None for e in events if e["kind"] != "view")


def test_the_loop_s_own_view_limit_field_decides_over_the_traced_heading(tmp_path):
    (tmp_path / "rec.json").write_text(json.dumps([{"offset_m": 0.0, "heading_rad": 0.0}] * 3))
    events = [{**_event(0, "view", 0.2999, 0.5), "view_limit": "heading"},   # rounded just under the limit
              {**_event(1, "view", 0.31, 0.5), "view_limit": "offset"},      # yawed, but the offset passed first
              _event(2, "view", 0.2995, 0.5)]                                 # an older trace: by the heading
    results = [{"checkpoint": "a", "recording": "rec", "distance_km": 1.0, "run": {"trace_interventions": True},
                "judges": {"road_centre": {"intervention_events": events}}}]
    (row,) = causes(results, tmp_path, 0.3)
    assert (row["view_heading"], row["view_offset"]) == (2, 1)
