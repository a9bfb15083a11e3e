"""benchmarks/side_camera_fit.py, end to end on real fixture frames: the side cameras' offsets
measured from the pictures alone are the simulator prefab's, so the side-camera check of the road
reader stands on a known baseline."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures"


def test_the_fit_finds_the_prefab_side_cameras_on_real_frames(tmp_path):
    out = tmp_path / "fit"
    proc = subprocess.run([sys.executable, "benchmarks/side_camera_fit.py", str(FIX / "lake_a_40"), "--every", "4",
                           "--estimator", "net", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rec = json.loads(out.with_suffix(".json").read_text())["recordings"][0]
    assert rec["triplets"] == 10
    assert rec["left_offset_m"] == pytest.approx(0.806, abs=0.04)      # the prefab's left camera
    assert rec["right_offset_m"] == pytest.approx(0.825, abs=0.04)
    assert rec["reader_pairs"] > 0 and 0.7 < rec["reader_separation_ratio_median"] < 1.3
    assert "| lake_a_40 | lake | 10 |" in out.with_suffix(".md").read_text()
