"""benchmarks/road_filter_tuning.py re-runs the time filter on saved readings: as shipped, it must
reproduce what benchmarks/road_validation.py measured on the same frames."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures"


def test_the_saved_readings_rerun_as_shipped_reproduce_the_validation(tmp_path):
    out, readings = tmp_path / "val", tmp_path / "readings.json"
    proc = subprocess.run([sys.executable, "benchmarks/road_validation.py", str(FIX / "lake_a_40"),
                           "--block", "40", "--blocks", "1", "--synth-frames", "2", "--out", str(out),
                           "--readings", str(readings)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    lake = json.loads(out.with_suffix(".json").read_text())["by_track"]["lake"]
    proc = subprocess.run([sys.executable, "benchmarks/road_filter_tuning.py", str(readings),
                           "--set", "gate_sigma=1", "--set", "unknown_sd_m=0.01", "--min-confidence", "0.7"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("|")[1:-1] for line in proc.stdout.splitlines() if line.startswith("| ") and "---" not in line][1:]
    shipped = [c.strip() for c in rows[0]]
    assert shipped[:2] == ["shipped", "lake"]
    assert float(shipped[2]) == lake["coverage_pct"] and int(shipped[3]) == lake["pairs"]
    assert float(shipped[4]) == lake["median_abs_m"]
    at07 = next(a for a in lake["at_min_confidence"] if a["min_confidence"] == 0.7)
    assert [float(x) for x in shipped[6].split("/")] == [at07["coverage_pct"], at07["median_abs_m"], at07["p90_abs_m"]]
    # another setting changes the result: a 1-sigma gate rejects readings, a tiny sd bound leaves none known
    assert [c.strip() for c in rows[1]] != shipped
    assert float(rows[2][2]) == 0.0 and int(rows[2][3]) == 0
    bad = subprocess.run([sys.executable, "benchmarks/road_filter_tuning.py", str(readings), "--set", "nope=1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown setting 'nope'" in bad.stderr
