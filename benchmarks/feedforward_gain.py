"""How much of the feed-forward a checkpoint reproduces on the recorded frames themselves.

A road-anchored label is corrective_steering(feed-forward, offset, heading): the driver's steering
smoothed over 5 rows (the road's curvature, as the driver drove it) plus the pull back to the road
centre. On every N-th recorded center frame whose road pose is known (RoadNet's cached truth,
confidence >= 0.7), this fits the checkpoint's steering on the unwarped frame by least squares as
a + b_ff * feed-forward + b_offset * offset + b_heading * heading, and the label the same way. The
ratio of the two b_ff is the share of the feed-forward the model reproduces; the b_offset and
b_heading ratios are a check against models.feedback's warped-view gains (RoadNet's pose errors
shrink them; they do not shrink b_ff, whose regressor is the recorded steering). No view is
synthesized, so the loop's warp plays no part. docs/closedloop.md, "How much of the feed-forward".

    .venv/bin/python benchmarks/feedforward_gain.py --checkpoint laksnet.pt=checkpoints/laksnet.pt ... \
        --data REC ... --road-dir data/road_truth_heldout_net3 --every 5 --out benchmarks/results/feedforward_gain
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from benchmarks.heldout_drivers import road_truth_path  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402
from models.core.vehicle import corrective_steering  # noqa: E402
from models.evaluation.camera import UNITY_WHEELBASE_M  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402
from models.training.augment import AugmentConfig  # noqa: E402
from models.training.dataset import DEFAULT_SMOOTH_WINDOW, read_road_json, smooth_steering  # noqa: E402

MIN_CONFIDENCE = 0.7         # the shipped pair's --road-min-confidence
COEFFICIENTS = ("feedforward", "offset_per_m", "heading_per_rad")


def known_frames(rec: Path, road_json: Path, every: int, regressor_window: int | None = None) -> list[tuple]:
    """(center image path, feed-forward, offset m, heading rad, regressor) for every `every`-th row
    with a known, confident road pose. The feed-forward is the label's (the driver's steering
    smoothed over DEFAULT_SMOOTH_WINDOW rows); the regressor the fit uses in its place is the same
    steering smoothed over `regressor_window` rows (None: the label's feed-forward)."""
    rows = read_recording(rec).rows
    road = read_road_json(road_json, rows, MIN_CONFIDENCE)
    steering = [r.steering for r in rows]
    ff = smooth_steering(steering, DEFAULT_SMOOTH_WINDOW)
    reg = ff if regressor_window is None else smooth_steering(steering, regressor_window)
    out = []
    for i in range(0, len(rows), every):
        pose = road.get(rows[i].row_index)
        if pose is not None:
            out.append((rows[i].center, float(ff[i]), pose.offset_m, pose.heading_rad, float(reg[i])))
    return out


def fit(y: np.ndarray, ff: np.ndarray, offset: np.ndarray, heading: np.ndarray) -> dict:
    """Least squares y ~ a + b_ff ff + b_off offset + b_head heading: the three slopes and R^2."""
    x = np.column_stack([np.ones_like(ff), ff, offset, heading])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    r2 = 1.0 - float(resid.var()) / float(y.var()) if y.var() > 0 else float("nan")
    return {**dict(zip(COEFFICIENTS, (float(c) for c in coef[1:]))), "r2": r2}


def label_of(ff, offset, heading, return_distance_m: float) -> np.ndarray:
    return np.array([corrective_steering(f, o, h, UNITY_WHEELBASE_M, return_distance_m)
                     for f, o, h in zip(ff, offset, heading)])


def measure(checkpoints: dict[str, str], recordings: list[Path], road_dir: Path, every: int,
            regressor_window: int | None = None) -> list[dict]:
    from models.core.pilot import Pilot

    frames = {}
    for rec in recordings:
        path = road_truth_path(road_dir, rec, None)
        if not path.exists():
            raise SystemExit(f"no road truth {path}: run benchmarks/heldout_drivers.py --road-judges "
                             f"--road-dir {road_dir} (without --max-rows) first")
        frames.setdefault(track_of_recording(rec.name), []).extend(known_frames(rec, path, every, regressor_window))
    return_distance_m = AugmentConfig().return_distance_m
    pilots = {name: Pilot(path, device="cpu", threads=1) for name, path in checkpoints.items()}
    results = []
    for track, fr in sorted(frames.items()):
        ff, off, head, reg = (np.array([f[k] for f in fr]) for k in (1, 2, 3, 4))
        label = fit(label_of(ff, off, head, return_distance_m), reg, off, head)
        results.append({"policy": "labels", "track": track, "frames": len(fr), **label})
        images = [read_image(f[0]) for f in fr]
        for name, pilot in pilots.items():
            pred = np.array([pilot.predict_frame(img) for img in images])
            got = fit(pred, reg, off, head)
            share = {f"{k}_share": got[k] / label[k] for k in COEFFICIENTS}
            # the model against the label built on the regressor: its error, and that error in metres of
            # offset at the labels' offset slope (what a pose read that far wrong would steer)
            resid = float(np.std(pred - label_of(reg, off, head, return_distance_m)))
            results.append({"policy": name, "track": track, "frames": len(fr), **got, **share,
                            "residual_sd": resid, "residual_sd_m": resid / abs(label["offset_per_m"])})
    return results


def table(results: list[dict]) -> str:
    out = ["| policy | track | frames | feed-forward slope (share of the labels') | offset slope /m (share) | "
           "heading slope /rad (share) | R^2 | error against the label: sd / as metres of offset |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        def cell(k, fmt):
            share = r.get(f"{k}_share")
            return f"{r[k]:{fmt}}" + ("" if share is None else f" ({100 * share:.0f} %)")
        out.append(f"| {r['policy']} | {r['track']} | {r['frames']} | {cell('feedforward', '.2f')} | "
                   f"{cell('offset_per_m', '.3f')} | {cell('heading_per_rad', '.2f')} | {r['r2']:.2f} | "
                   + (f"{r['residual_sd']:.3f} / {r['residual_sd_m']:.2f} m |" if "residual_sd" in r else "|"))
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="+", required=True, metavar="LABEL=PATH")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--regressor-window", type=int, default=None, metavar="ROWS",
                   help="fit on the driver's steering smoothed over ROWS rows instead of the label's feed-forward "
                        "(does the model follow the curvature the driver's jitter hides?)")
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    ckpts = dict(c.split("=", 1) if "=" in c else (Path(c).name, c) for c in args.checkpoint)
    results = measure(ckpts, [Path(d) for d in args.data], Path(args.road_dir), args.every, args.regressor_window)
    text = table(results)
    md = (
        f"Feed-forward, offset and heading slopes of each checkpoint's steering on the recorded frames "
        f"(benchmarks/feedforward_gain.py, every {args.every}th row with confident road truth):\n\n{text}\n")
    return report(args.out, results, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
