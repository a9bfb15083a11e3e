"""benchmarks/heldout_drivers.py --diagnose-servo, end to end on a fixture with side cameras: the
road-centre servo on RoadNet's truth, with the centre camera only and with views from the nearest
camera (--side-views), its view-limit resets counted by cause."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures"


def _servo_cells(tmp: Path, extra: list[str]) -> list[tuple[int, int, int]]:
    out = tmp / ("side" if extra else "centre")
    proc = subprocess.run([sys.executable, "benchmarks/heldout_drivers.py", "--diagnose-servo", *extra,
                           "--road-estimator", "net", "--road-dir", str(tmp / "road"), "--out", str(out),
                           "--data", str(FIX / "lake_a_40"), str(FIX / "lake_w_10")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("|")[1:-1] for line in out.with_suffix(".md").read_text().splitlines()[2:]]
    assert [r[0].strip() for r in rows] == ["lake_a_40", "lake_w_10"]
    cells = []
    for r in rows:
        for cell in (r[6], r[7]):          # road centre, departures: "N (view V, heading H) / near"
            m = re.match(r"\s*(\d+) \((\d+), heading (\d+)\) / \d+", cell)
            assert m, cell
            n, view, heading = map(int, m.groups())
            assert heading <= view <= n
            cells.append((n, view, heading))
    return cells


def test_the_servo_diagnosis_counts_view_limit_resets_by_cause_and_side_views_reach_farther(tmp_path):
    centre = _servo_cells(tmp_path, [])
    side = _servo_cells(tmp_path, ["--side-views"])
    # the nearest camera can only bring the view closer: never more offset resets than the centre one
    assert sum(v - h for _, v, h in side) <= sum(v - h for _, v, h in centre)
    assert (tmp_path / "road" / "lake_a_40.json").exists()      # the estimate is cached for the second run
