"""benchmarks/selection_vs_heldout.py: the selection drivers' two scores and the held-out scores per
checkpoint, from stored models.closedloop results, and how well each selection score orders them."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.selection_vs_heldout import compare, spearman  # noqa: E402


def _row(ckpt: str, rec: str, km: float, minutes: float, centre: tuple[int, int, int], edge: int = 0) -> dict:
    """A stored closed-loop result: road-centre (all, view resets, fallback) and wheels over the edge."""
    n, view, fallback = centre
    return {"checkpoint": f"data/x/{ckpt}", "recording": rec, "distance_km": km, "elapsed_s": minutes * 60,
            "judges": {"road_centre": {"interventions": n, "view_limit_resets": view, "fallback_interventions": fallback},
                       "road_departure": {"interventions": edge + 1, "view_limit_resets": 1, "fallback_interventions": 0}}}


def test_scores_count_the_rule_apart_from_the_view_and_the_fallback_and_rank_the_checkpoints():
    assert spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert spearman([1, 2, 3], [30, 20, 10]) == pytest.approx(-1.0)
    assert spearman([1, 1, 2], [5, 6, 7]) == pytest.approx(0.866, abs=1e-3)      # ties share a rank
    sel = [_row(f"c{i}.pt", "04-Alexeyyy-sdr-training-data", 2.0, 10.0, (10 + i, 5, 1)) for i in range(4)]
    # held out: the lake orders them as the selection's all-count does, the jungle's rule the other way round
    held = [_row(f"c{i}.pt", "01-davista123-training_data", 4.0, 20.0, (20 + 4 * i, 4 * i, 0), edge=i)
            for i in range(4)]
    held += [_row(f"c{i}.pt", "15-b-sh-track2_new", 1.0, 5.0, (40 - i, 0, 2)) for i in range(4)]
    result = compare(sel, held)
    c1 = next(t for t in result["checkpoints"] if t["checkpoint"] == "c1.pt")
    assert c1["selection"]["all_per_min"] == pytest.approx(11 / 10)
    assert c1["selection"]["rule_per_km"] == pytest.approx((11 - 5 - 1) / 2.0)
    assert c1["heldout"]["lake"] == pytest.approx({"km": 4.0, "all_per_km": 24 / 4, "rule_per_km": 20 / 4,
                                                   "edge_per_km": 1 / 4})
    assert c1["heldout"]["jungle"]["rule_per_km"] == pytest.approx(37.0)
    assert c1["selection"]["lake"]["all_per_km"] == pytest.approx(11 / 2.0)      # the selection per track too
    rho = result["spearman"]
    assert rho["all_per_min"]["lake all_per_km"] == pytest.approx(1.0)
    assert rho["all_per_min"]["lake edge_per_km"] == pytest.approx(1.0)
    assert rho["all_per_min"]["jungle rule_per_km"] == pytest.approx(-1.0)
    assert rho["lake all_per_km"]["lake all_per_km"] == pytest.approx(1.0)
    assert "jungle all_per_km" not in rho               # no selection driver on the jungle here
    # two checkpoints of one file name in different folders are two checkpoints
    twin = [dict(r, checkpoint=r["checkpoint"].replace("data/x/", "data/y/")) for r in sel + held if "c0.pt" in r["checkpoint"]]
    assert len(compare(sel + twin[:1], held + twin[1:])["checkpoints"]) == 5


def test_the_command_writes_its_table_and_refuses_files_with_no_checkpoint_in_common(tmp_path):
    sel = [_row("a.pt", "04-Alexeyyy-sdr-training-data", 1.0, 5.0, (3, 1, 0)),
           _row("b.pt", "04-Alexeyyy-sdr-training-data", 1.0, 5.0, (4, 1, 0))]
    held = [_row("a.pt", "01-davista123-training_data", 1.0, 5.0, (8, 2, 1)),
            _row("b.pt", "01-davista123-training_data", 1.0, 5.0, (9, 2, 1))]
    (tmp_path / "sel.json").write_text(json.dumps(sel))
    (tmp_path / "held.json").write_text(json.dumps({"rows": held}))
    (tmp_path / "other.json").write_text(json.dumps([_row("z.pt", "01-davista123-training_data", 1.0, 5.0, (1, 0, 0))]))
    cmd = [sys.executable, "benchmarks/selection_vs_heldout.py", "--selection", str(tmp_path / "sel.json")]
    proc = subprocess.run(cmd + ["--heldout", str(tmp_path / "held.json"), "--out", str(tmp_path / "cmp")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "cmp.md").read_text()
    assert "| a.pt | 0.60 | 2.00 | 8.0 / 5.0 / 0.00 | n/a |" in text
    assert json.loads((tmp_path / "cmp.json").read_text())["checkpoints"][1]["checkpoint"] == "b.pt"
    proc = subprocess.run(cmd + ["--heldout", str(tmp_path / "other.json")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "no checkpoint is in both" in proc.stderr
