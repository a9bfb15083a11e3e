"""A short closed-loop run: the shipped built-in checkpoint drives the built-in simulator through
`python -m drive_server --simulator builtin` and stays on the track."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "laksnet-builtin.pt"


def test_shipped_laksnet_stays_on_the_default_track(tmp_path):
    assert CHECKPOINT.exists(), f"{CHECKPOINT} is shipped with the project (see docs/simulator.md)"
    proc = subprocess.run(
        [sys.executable, "-m", "drive_server", "--model", str(CHECKPOINT), "--simulator", "builtin",
         "--duration", "30", "--log-dir", str(tmp_path / "runs"), "--sim-out", str(tmp_path / "sim"),
         "--log-level", "WARNING"],
        cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads(proc.stdout[proc.stdout.index("\n{") + 1:])
    assert summary["end_reason"] == "duration", summary
    assert summary["off_track"] is False
    assert summary["run_time_s"] == pytest.approx(30.0, abs=0.06)
    assert summary["mean_abs_cte_m"] < 1.0
    assert 7.0 < summary["mean_speed_mph"] < 12.0     # the server's PI controller at 10 mph
    assert (tmp_path / "sim" / "sim_track.png").exists()
