"""benchmarks/road_gap_bridge.py: on a bend of constant curvature that a driver weaves about, a gap in the
road truth is bridged back to the truth the car had there; a gap longer than --max-gap-s, or without a
confident row after it, is left unknown; the validation's errors are small there, and far below plain
interpolation; a wrong command line is refused in one line."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import benchmarks.road_gap_bridge as bridge_mod  # noqa: E402
from models.core.vehicle import MAX_STEER_ANGLE_DEG  # noqa: E402
from models.evaluation.camera import UNITY_WHEELBASE_M  # noqa: E402
from models.recordings.drivelog import RecordingRow  # noqa: E402


ROAD_STEERING = 0.2      # the curve's own steering (right: a clockwise bend)


def _rows(n: int = 120, hz: float = 15.0) -> list[RecordingRow]:
    """A drive around a bend of constant curvature at 20 mph, the driver weaving about it."""
    rows = []
    for i in range(n):
        t_ms = round(1000 * i / hz)
        name = f"center_2020_01_01_10_00_{t_ms // 1000:02d}_{t_ms % 1000:03d}.jpg"
        steering = ROAD_STEERING + 0.15 * math.sin(2 * math.pi * i / (3 * hz))
        rows.append(RecordingRow(Path("IMG") / name, None, None, steering, 0.5, 0.0, 20.0, i, i + 1, "bend"))
    return rows


def _truth(rows, unknown: range) -> list[dict]:
    """The car's pose from the bend's centre line (the car starts on it, along it): its odometry
    against a circle of the road's own curvature."""
    x, y, yaw = bridge_mod.odometry(rows)
    kappa = -math.tan(math.radians(ROAD_STEERING * MAX_STEER_ANGLE_DEG)) / UNITY_WHEELBASE_M   # anticlockwise +
    centre = np.array([0.0, 1.0 / kappa])
    out = []
    for i, r in enumerate(rows):
        radial = np.array([x[i], y[i]]) - centre
        road_dir = math.atan2(radial[1], radial[0]) + math.copysign(math.pi / 2, kappa)
        offset = math.copysign(1.0, kappa) * (float(np.linalg.norm(radial)) - 1.0 / abs(kappa))
        heading = (road_dir - yaw[i] + math.pi) % (2 * math.pi) - math.pi
        out.append({"image": r.center.name, "offset_m": None if i in unknown else round(offset, 4),
                    "heading_rad": None if i in unknown else round(heading, 5), "road_width_m": 8.0,
                    "confidence": 0.0 if i in unknown else 0.95, "_offset": offset, "_heading": heading})
    return out


def test_a_short_gap_on_a_curve_is_bridged_back_to_the_road():
    rows = _rows()
    gap = range(40, 52)
    truth = _truth(rows, gap)
    assert max(abs(t["_offset"]) for t in truth) > 0.3          # the driver weaves off the road's centre
    out, report = bridge_mod.bridge(truth, rows, max_gap_s=3.0)
    assert report["rows_bridged"] == len(gap) and report["gaps_bridged"] == 1
    for i in gap:
        assert out[i]["bridged"] and out[i]["offset_m"] == pytest.approx(truth[i]["_offset"], abs=0.02)
        assert out[i]["heading_rad"] == pytest.approx(truth[i]["_heading"], abs=0.01)
        assert 0.5 <= out[i]["confidence"] <= 0.95
    assert all("bridged" not in out[i] for i in range(len(rows)) if i not in gap)
    # too long for the limit, or running to the end of the recording: left unknown
    assert bridge_mod.bridge(_truth(rows, gap), rows, max_gap_s=0.3)[1]["rows_bridged"] == 0
    tail = range(len(rows) - 10, len(rows))
    assert bridge_mod.bridge(_truth(rows, tail), rows)[1]["rows_bridged"] == 0


def test_validate_reports_small_errors_on_a_smooth_road():
    rows = _rows()
    records = [{k: v for k, v in t.items() if not k.startswith("_")} for t in _truth(rows, range(0))]
    errs = bridge_mod.validate(records, rows, 14, np.random.default_rng(0), trials=30)
    assert len(errs) == 30 * 14
    offset = np.percentile(np.abs([e["offset_err_m"] for e in errs]), 95)
    heading = np.percentile(np.abs([e["heading_err_rad"] for e in errs]), 95)
    linear = np.percentile(np.abs([e["linear_offset_err_m"] for e in errs]), 95)
    assert offset < 0.02 and heading < 0.01
    assert offset < 0.2 * linear              # interpolating the weaving driver's offset is far worse


def test_the_command_refuses_a_mismatched_number_of_truth_files_in_one_line(tmp_path, capsys):
    rec = ROOT / "tests" / "fixtures" / "lake_a_40"
    assert bridge_mod.main([str(rec), str(rec), "--road-json", str(tmp_path / "a.json"), "--validate"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("road_gap_bridge:") and len(err.splitlines()) == 1
