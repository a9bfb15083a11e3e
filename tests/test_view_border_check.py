"""benchmarks/view_border_check.py: the columns a yawed view makes up, and what they do to the
steering of a shipped checkpoint on real frames (the evidence for the loop's heading limit)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.view_border_check import invented_columns, invented_side, main, with_border  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402
from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer, view_homographies  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402

FIX = ROOT / "tests" / "fixtures"


def test_a_view_yawed_right_makes_up_its_right_columns_and_with_border_fills_them():
    synth = ViewSynthesizer(UNITY_CAMERA)
    assert invented_columns(0.2) == 29 and invented_columns(-0.3) == 43      # f tan(psi), f = 138.6 px
    assert invented_side(synth, 0.2) == "right" and invented_side(synth, -0.2) == "left"
    rgb = read_image(read_recording(FIX / "lake_a_40").rows[0].center)
    filled = with_border(rgb, 29, "right")          # the frame's own edge column, repeated
    assert np.array_equal(filled[:, :320 - 29], rgb[:, :320 - 29])
    assert (filled[:, 320 - 29:] == rgb[:, 319:320]).all()
    black = with_border(rgb, 43, "left", black=True)
    assert (black[:, :43] == 0).all() and np.array_equal(black[:, 43:], rgb[:, 43:])


def test_a_yaw_alone_is_one_homography_for_the_road_and_the_far_scene():
    """What the check rests on: a view yawed in place has no parallax, so the road's and the far
    scene's maps are the same rotation (a sideways move would make them differ)."""
    road, far = view_homographies(UNITY_CAMERA, yaw_rad=0.3)
    assert np.allclose(road, far, atol=1e-9)
    road, far = view_homographies(UNITY_CAMERA, lateral_m=0.5)
    assert not np.allclose(road, far, atol=1e-3)


def test_the_made_up_columns_move_the_shipped_laksnet_far_less_than_the_yaw_does(tmp_path):
    out = tmp_path / "border"
    assert main(["--checkpoint", f"laksnet={ROOT / 'checkpoints' / 'laksnet.pt'}", "--data", str(FIX / "lake_a_40"),
                 "--every", "8", "--yaws-rad", "0.1,0.3", "--out", str(out)]) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    by_yaw = {s["yaw_rad"]: s for s in res["summary"]}
    assert res["frames"] == 5 and set(by_yaw) == {0.1, 0.3}
    for s in by_yaw.values():
        assert s["yaw_median"] > 0.05                     # a heading error moves the steering
        assert s["border_median"] < 0.2 * s["yaw_median"]  # the made-up columns much less
        assert s["black_median"] < 0.2 * s["yaw_median"]   # even with their content gone
    assert by_yaw[0.3]["yaw_median"] > by_yaw[0.1]["yaw_median"]
    assert "made-up columns" in out.with_suffix(".md").read_text()
