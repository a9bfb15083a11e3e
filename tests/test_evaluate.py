"""Offline evaluation: numbers checked by hand on a tiny real recording."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from models.core.checkpoint import save_checkpoint
from models.evaluation.evaluate import evaluate, main, pearson, smooth_steering, steering_metrics
from models.core.laksnet import LAKSNET_PREPROCESS
from models.core.registry import create_model

FIX = Path(__file__).parent / "fixtures"


def test_smoothing_by_hand():
    y = np.array([0.0, 0.0, 1.0, 0.0, 0.0, -0.5])
    s = smooth_steering(y, 3)
    assert s.tolist() == pytest.approx([0.0, 1 / 3, 1 / 3, 1 / 3, -0.5 / 3, -0.25])
    assert smooth_steering(y, 1).tolist() == y.tolist()
    with pytest.raises(ValueError):
        smooth_steering(y, 4)


def test_metrics_by_hand():
    target = np.array([0.0, 0.2, -0.2, 0.0])
    pred = np.array([0.1, 0.1, -0.1, 0.1])
    m = steering_metrics(pred, target, smooth_window=3)
    assert m["mse"] == pytest.approx((0.01 + 0.01 + 0.01 + 0.01) / 4)
    assert m["zero_mse"] == pytest.approx((0.04 + 0.04) / 4)
    assert m["mse_vs_zero"] == pytest.approx(0.01 / 0.02)
    assert m["mae"] == pytest.approx(0.1)
    sm = [0.1, 0.0, 0.0, -0.1]                          # (0+.2)/2, (0+.2-.2)/3, (.2-.2+0)/3, (-.2+0)/2
    assert m["mse_smoothed"] == pytest.approx(np.mean((pred - np.array(sm)) ** 2))
    assert m["zero_mse_smoothed"] == pytest.approx((0.01 + 0.01) / 4)
    # Pearson by hand: pred deviations from 0.05 are .05,.05,-.15,.05; target deviations 0,.2,-.2,0
    num = 0.05 * 0.2 + 0.15 * 0.2
    den = math.sqrt((3 * 0.05**2 + 0.15**2) * (2 * 0.2**2))
    assert m["pearson_r"] == pytest.approx(num / den)
    assert pearson(np.zeros(4), target) is None
    moving = steering_metrics(pred, target, smooth_window=3, mask=np.array([False, True, True, False]))
    assert moving["frames"] == 2 and moving["mse"] == pytest.approx(0.01)
    assert moving["mse_smoothed"] == pytest.approx((0.1**2 + 0.1**2) / 2)   # smoothed over all 4, then masked


def test_evaluate_a_checkpoint_on_a_real_recording_against_hand_numbers(tmp_path, capsys):
    rec = tmp_path / "lake_w_10"
    shutil.copytree(FIX / "lake_w_10", rec)
    model = create_model("laksnet")
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.head[-1].bias.fill_(0.1)                 # a laksnet that always says 0.1
    ck = save_checkpoint(tmp_path / "c.pt", model, "laksnet", {}, LAKSNET_PREPROCESS, {})
    out_json = tmp_path / "e.json"
    assert main([str(ck), "--data", str(rec), "--json", str(out_json), "--smooth-window", "3"]) == 0
    table = capsys.readouterr().out
    assert "c.pt" in table and "lake_w_10" in table and "moving average over 3 rows" in table
    res = json.loads(out_json.read_text())["results"][0]
    steer = np.array([float(l.split(",")[3]) for l in (rec / "driving_log.csv").read_text().splitlines()])
    assert res["frames"] == 10
    assert res["mse"] == pytest.approx(np.mean((0.1 - steer) ** 2), rel=1e-6)
    assert res["zero_mse"] == pytest.approx(np.mean(steer ** 2))
    sm = np.array([np.mean(steer[max(0, i - 1):i + 2]) for i in range(10)])
    assert res["mse_smoothed"] == pytest.approx(np.mean((0.1 - sm) ** 2), rel=1e-6)
    assert res["pearson_r"] is None                     # a constant prediction has no correlation
    assert res["pred_mean"] == pytest.approx(0.1)
    speed = np.array([float(l.split(",")[6]) for l in (rec / "driving_log.csv").read_text().splitlines()])
    assert main([str(ck), "--data", str(rec), "--json", str(out_json), "--min-speed-mph", "5"]) == 0
    moving = json.loads(out_json.read_text())["results"][0]
    assert moving["frames"] == int((speed >= 5).sum()) and 0 < moving["frames"] < 10
    assert moving["zero_mse"] == pytest.approx(np.mean(steer[speed >= 5] ** 2))


def test_evaluate_reports_bad_input_clearly(tmp_path, caplog):
    assert main([str(tmp_path / "none.pt"), "--data", str(FIX / "lake_w_10")]) == 2
    assert "checkpoint not found" in caplog.text
    report = evaluate([], [str(FIX / "lake_w_10")])
    assert report["results"] == []
