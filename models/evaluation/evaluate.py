"""Offline evaluation of checkpoints on recordings (the paper's Table 3, with baselines).

    python -m models.evaluate CKPT [CKPT ...] --data REC [REC ...] [--json OUT] [--smooth-window 5]

For every (checkpoint, recording): the center camera of every usable row is run through the
checkpoint's own preprocessing, and the prediction is compared with
- the recorded steering: MSE, MAE, Pearson r;
- a smoothed recorded steering: a centered moving average over `smooth_window` rows (default 5;
  near the ends, the mean of the rows that exist). Keyboard driving records steering as short
  spikes between zeros; the smoothed signal is closer to the intended steering;
- `--min-speed-mph`: frames slower than this (standing at the start, say) are left out of the
  averages (the smoothing still runs over the whole sequence);
- the zero predictor (always 0; MSE = mean of target squared), the baseline to beat on data
  where most rows are 0. `mse_vs_zero` = MSE / zero-predictor MSE (< 1: better than zero).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import torch

from models.core.checkpoint import CheckpointError, load_checkpoint
from models.training.dataset import DEFAULT_SMOOTH_WINDOW, load_model_image, smooth_steering  # noqa: F401
from models.core.preprocess import to_input_tensor
from models.recordings.drivelog import RecordingError, read_recording

log = logging.getLogger("models.evaluation.evaluate")



def pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation; None when either side is constant (undefined)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.size < 2 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def steering_metrics(pred: np.ndarray, target: np.ndarray, smooth_window: int = DEFAULT_SMOOTH_WINDOW,
                     mask: np.ndarray | None = None) -> dict:
    """Metrics of pred vs target. The smoothing runs over the whole sequence; `mask` then picks
    the frames that count (e.g. the car moving)."""
    pred = np.asarray(pred, np.float64)
    target = np.asarray(target, np.float64)
    smoothed = smooth_steering(target, smooth_window)
    if mask is not None:
        mask = np.asarray(mask, bool)
        pred, target, smoothed = pred[mask], target[mask], smoothed[mask]
    if target.size == 0:
        raise ValueError("no frames to evaluate (all filtered out?)")
    mse = float(np.mean((pred - target) ** 2))
    mse_s = float(np.mean((pred - smoothed) ** 2))
    zero = float(np.mean(target ** 2))
    zero_s = float(np.mean(smoothed ** 2))
    return {
        "frames": int(target.size),
        "mse": mse, "mae": float(np.mean(np.abs(pred - target))),
        "mse_smoothed": mse_s,
        "zero_mse": zero, "zero_mse_smoothed": zero_s,
        "mse_vs_zero": mse / zero if zero > 0 else None,
        "mse_smoothed_vs_zero": mse_s / zero_s if zero_s > 0 else None,
        "pearson_r": pearson(pred, target), "pearson_r_smoothed": pearson(pred, smoothed),
        "pred_mean": float(pred.mean()), "pred_std": float(pred.std()),
        "target_mean": float(target.mean()), "target_std": float(target.std()),
    }


@torch.no_grad()
def predict_paths(model: torch.nn.Module, spec, paths, batch_size: int = 64) -> np.ndarray:
    out = []
    for i in range(0, len(paths), batch_size):
        images = np.stack([load_model_image(p, spec) for p in paths[i:i + batch_size]])
        device = next(model.parameters()).device
        out.append(model(to_input_tensor(images, spec).to(device)).view(-1).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def evaluate(checkpoints, recordings, smooth_window: int = DEFAULT_SMOOTH_WINDOW, device: str = "cpu",
             min_speed_mph: float = 0.0) -> dict:
    """Metrics for every (checkpoint, recording); frames slower than min_speed_mph do not count."""
    recs = [read_recording(r) for r in recordings]
    results = []
    for ck_path in checkpoints:
        ck = load_checkpoint(ck_path, device=device)
        for rec in recs:
            if not rec.rows:
                raise RecordingError(f"no usable rows in {rec.root}: {rec.report.summary()}")
            pred = predict_paths(ck.model, ck.preprocess, [r.center for r in rec.rows])
            target = np.array([r.steering for r in rec.rows])
            mask = np.array([r.speed_mph >= min_speed_mph for r in rec.rows])
            m = steering_metrics(pred, target, smooth_window, mask)
            m.update({"checkpoint": str(ck_path), "arch": ck.arch, "recording": str(rec.root),
                      "recording_report": rec.report.to_dict()})
            results.append(m)
    return {"smoothing": f"centered moving average over {smooth_window} rows (edges: rows available)",
            "smooth_window_rows": smooth_window, "min_speed_mph": min_speed_mph, "results": results}


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    return f"{v:.4f}" if isinstance(v, float) and math.isfinite(v) else str(v)


def format_table(report: dict) -> str:
    cols = [("checkpoint", lambda r: Path(r["checkpoint"]).name), ("recording", lambda r: Path(r["recording"]).name),
            ("frames", lambda r: str(r["frames"])), ("MSE", lambda r: _fmt(r["mse"])),
            ("zero MSE", lambda r: _fmt(r["zero_mse"])), ("MSE/zero", lambda r: _fmt(r["mse_vs_zero"])),
            ("MSE smooth", lambda r: _fmt(r["mse_smoothed"])), ("zero smooth", lambda r: _fmt(r["zero_mse_smoothed"])),
            ("r", lambda r: _fmt(r["pearson_r"])), ("r smooth", lambda r: _fmt(r["pearson_r_smoothed"]))]
    rows = [[f(r) for _, f in cols] for r in report["results"]]
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, (h, _) in enumerate(cols)]
    lines = ["  ".join(h.ljust(w) for (h, _), w in zip(cols, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    lines.append(f"smoothed target: {report['smoothing']}")
    if report.get("min_speed_mph"):
        lines.append(f"frames counted: speed >= {report['min_speed_mph']:g} mph")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--data", nargs="+", required=True, help="recording folders")
    p.add_argument("--json", default=None, help="write the results as JSON here")
    p.add_argument("--smooth-window", type=int, default=DEFAULT_SMOOTH_WINDOW, help="rows, odd")
    p.add_argument("--min-speed-mph", type=float, default=0.0,
                   help="count only frames at least this fast (0: all; standing-still frames are not driving)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        report = evaluate(args.checkpoints, args.data, args.smooth_window, args.device, args.min_speed_mph)
    except (CheckpointError, RecordingError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    print(format_table(report))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
