"""Where are a recording's side cameras, measured from its pictures, and what does the road reader make of them?

    .venv/bin/python benchmarks/side_camera_fit.py REC [REC ...] [--every 25] [--max-triplets 60] \
        [--estimator net] [--out benchmarks/results/side_camera_fit]

The side-camera check of benchmarks/road_validation.py trusts that the left and right cameras sit
0.806 m and 0.825 m from the center one (the simulator's car prefab). A recording made by another
simulator build could place them elsewhere, and then a reader that is right would fail the check.
This measures the offsets from the frames alone: the center frame warped sideways by the
calibrated camera (models.evaluation.camera) must match the side frame best at the true offset
(the photometric fit of models.evaluation.calibrate, horizon and height fixed; a grid and a
parabola through its minimum). Beside it, the road reader's own reading of the same triplets:
the median of (right - left) / (0.806 + 0.825 m), 1 for a reader with the right lateral scale.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import run_recordings, track_of  # noqa: E402
from benchmarks.unity_camera_check import offset_alone  # noqa: E402
from models.evaluation import calibrate as cal  # noqa: E402
from models.evaluation import road  # noqa: E402
from models.evaluation.camera import UNITY_CAMERA  # noqa: E402


def fit_recording(rec: str, every: int, max_triplets: int, estimator: dict) -> dict:
    triplets = cal.side_triplets([rec], every, limit=max_triplets)
    out = {"recording": Path(rec).name, "track": track_of(rec), "triplets": len(triplets)}
    if not triplets:
        return out
    for side in ("left", "right"):
        out[f"{side}_offset_m"] = round(offset_alone(UNITY_CAMERA, triplets, side) * UNITY_CAMERA.height_m, 3)
    readings = {c: road.read_frames_by([t[i] for t in triplets], **estimator) for i, c in enumerate(("center", "left", "right"))}
    true_sep = UNITY_CAMERA.camera_offset_m("right") - UNITY_CAMERA.camera_offset_m("left")
    ratios = [(rp.offset_m - lp.offset_m) / true_sep for lp, rp in zip(readings["left"], readings["right"])
              if lp.known and rp.known]
    out["reader_pairs"] = len(ratios)
    if ratios:
        out["reader_separation_ratio_median"] = round(float(np.median(ratios)), 3)
        out["reader_separation_ratio_p10_p90"] = [round(float(np.percentile(ratios, q)), 3) for q in (10, 90)]
    return out


def markdown(res: dict) -> str:
    left, right = UNITY_CAMERA.camera_offset_m("left"), UNITY_CAMERA.camera_offset_m("right")
    out = [f"Side cameras fitted from the frames (the prefab: left {-left:.3f} m, right {right:.3f} m), and the "
           f"road reader's ({res['estimator']}) separation of the same frames over the prefab's:", "",
           "| recording | track | triplets | left m | right m | reader pairs | reader separation / prefab: median (p10-p90) |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["recordings"]:
        ratio = (f"{r['reader_separation_ratio_median']:.3f} ({r['reader_separation_ratio_p10_p90'][0]:.2f}-"
                 f"{r['reader_separation_ratio_p10_p90'][1]:.2f})" if "reader_separation_ratio_median" in r else "n/a")
        out.append(f"| {r['recording']} | {r['track']} | {r['triplets']} | {r.get('left_offset_m', 'n/a')} | "
                   f"{r.get('right_offset_m', 'n/a')} | {r.get('reader_pairs', 0)} | {ratio} |")
    out += ["", f"{res['seconds']:.0f} s; command: `{res['command']}`"]
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", metavar="REC")
    ap.add_argument("--every", type=int, default=25, help="every N-th row (default 25)")
    ap.add_argument("--max-triplets", type=int, default=60, help="at most this many rows per recording")
    ap.add_argument("--out", default="benchmarks/results/side_camera_fit")
    road.add_estimator_args(ap)
    args = ap.parse_args()
    estimator = road.estimator_from_args(args)
    res = {"estimator": args.estimator, "command": "benchmarks/side_camera_fit.py " + " ".join(sys.argv[1:])}
    run_recordings(res, args.recordings, lambda rec: fit_recording(rec, args.every, args.max_triplets, estimator),
                   ROOT / args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
