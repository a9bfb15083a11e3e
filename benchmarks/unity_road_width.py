"""How wide is the real lake track's road? Measured on Unity recordings through the Unity camera.

    .venv/bin/python benchmarks/unity_road_width.py data/udacity/lake_a data/public/07-b-sh-track1_stay_center \
        [--every 5] [--json benchmarks/results/unity_road_width.json]

On frames where the driver held the wheel straight (|steering| < 0.02), the yellow edge lines are
found in the image rows 100-118 (3-4.5 m ahead of the camera: sharp, above the hood); each pixel
is put on the road through the Unity profile's center camera (drive_server.sim.profile: the
prefab's pose, 1.18 m above the road, rotated by the prefab's quaternion), and the distance
between the left line's and the right line's centres is taken per row. Reports the median over
rows and frames (and the quartiles), and the road width it implies for the built-in painting
(yellow lines 0.35-0.55 m inside the asphalt's edge: width = line spacing + 0.9 m).

The same measurement on a built-in recording of unity_lake (known width) checks the method.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drive_server.sim.profile import get_profile  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402

ROWS = range(100, 119, 2)
LINE_INSET_M = 0.45          # the built-in painting: yellow line centre 0.45 m inside the edge


def yellow_mask(bgr: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    h, s, v = hsv[..., 0].astype(int), hsv[..., 1].astype(int), hsv[..., 2].astype(int)
    return (h >= 15) & (h <= 40) & (s >= 90) & (v >= 110)


def line_spacings(bgr: np.ndarray, img_to_ground: np.ndarray) -> list[float]:
    """Left-to-right yellow line centre distance (m) per row, where both lines are seen."""
    mask = yellow_mask(bgr)
    out = []
    cx = (bgr.shape[1] - 1) / 2
    for v in ROWS:
        cols = np.nonzero(mask[v])[0]
        left, right = cols[cols < cx - 10], cols[cols > cx + 10]
        if len(left) < 2 or len(right) < 2:
            continue
        # the line nearest the centre on each side (a curb or a far line may be further out)
        left = left[left >= left.max() - 12]
        right = right[right <= right.min() + 12]
        ys = []
        for u in (left.mean(), right.mean()):
            g = img_to_ground @ np.array([u, v, 1.0])
            ys.append(g[1] / g[2])                      # Y left, metres
        out.append(ys[0] - ys[1])
    return out


def measure(rec_dir: str, every: int) -> dict:
    rec = read_recording(rec_dir)
    cam = get_profile("unity").cameras["center"]
    H = cam.ground_from_image()
    spacings = []
    frames = 0
    for row in rec.rows[::every]:
        if abs(row.steering) >= 0.02:
            continue
        img = cv2.imread(str(row.center))
        if img is None:
            continue
        frames += 1
        spacings += line_spacings(img, H)
    s = np.array(spacings)
    if not len(s):
        return {"recording": rec_dir, "frames": frames, "rows": 0}
    q1, med, q3 = np.percentile(s, [25, 50, 75])
    return {"recording": rec_dir, "frames": frames, "rows": int(len(s)), "line_spacing_m_median": round(float(med), 3),
            "line_spacing_m_q1": round(float(q1), 3), "line_spacing_m_q3": round(float(q3), 3),
            "road_width_m": round(float(med) + 2 * LINE_INSET_M, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("recordings", nargs="+")
    ap.add_argument("--every", type=int, default=5, help="every N-th row")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    results = [measure(r, args.every) for r in args.recordings]
    for r in results:
        print(json.dumps(r))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
