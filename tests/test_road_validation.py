"""benchmarks/road_validation.py --val-blocks: the side-camera check on the time blocks training
holds back, a selection set on training recordings that no net has seen the side cameras of."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

from models.recordings.drivelog import read_recording
from models.training.dataset import split_by_time

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "tests" / "fixtures"


def _benchmark():
    spec = importlib.util.spec_from_file_location("road_validation", ROOT / "benchmarks" / "road_validation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_val_blocks_are_the_rows_training_holds_back_in_runs_of_consecutive_rows():
    rec = FIX / "lake_a_40"
    runs = _benchmark().val_block_runs(str(rec), 0.25)
    train, val = split_by_time(read_recording(rec).rows, 0.25)
    assert [r.row_index for run in runs for r in run] == [r.row_index for r in val]
    assert len(runs) >= 1 and all(b.row_index == a.row_index + 1 for run in runs for a, b in zip(run, run[1:]))
    assert not {r.row_index for r in train} & {r.row_index for run in runs for r in run}


def test_the_check_runs_on_the_val_blocks_and_refuses_no_synthesized_frames(tmp_path):
    out = tmp_path / "val"
    proc = subprocess.run([sys.executable, "benchmarks/road_validation.py", str(FIX / "lake_a_40"),
                           "--val-blocks", "0.25", "--synth-frames", "2", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.with_suffix(".json").read_text())
    _, val = split_by_time(read_recording(FIX / "lake_a_40").rows, 0.25)
    assert res["recordings"][0]["filtered"]["rows"] == len(val)
    assert res["val_blocks"] == 0.25
    assert "The time blocks training holds back at a validation fraction of 0.25" in out.with_suffix(".md").read_text()
    bad = subprocess.run([sys.executable, "benchmarks/road_validation.py", str(FIX / "lake_a_40"),
                          "--synth-frames", "0", "--out", str(tmp_path / "x")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--synth-frames must be at least 1" in bad.stderr
