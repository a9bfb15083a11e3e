"""Does models.evaluation.calibrate find the Unity prefab's camera in a built-in recording of unity_lake?

    .venv/bin/python -m drive_server.sim record --out data/sim/unity_lake_lap --track unity_lake \
        --duration 250 --expert-seed 3 --no-perturb --line centre
    .venv/bin/python benchmarks/unity_camera_check.py data/sim/unity_lake_lap [--every 20] \
        [--json benchmarks/results/unity_camera_check.json]

The built-in simulator renders unity_lake with the Unity profile's cameras (drive_server.sim.profile:
the prefab's pose), so its frames have known geometry. This runs models.evaluation.calibrate's fits on them:
1. the side-camera fit (horizon row and the left/right offset in camera heights) with the prefab's
   focal length (60 deg vertical field of view: 138.56 px);
2. the camera height from forward motion with that focal length and the fitted horizon;
   and, with the horizon fixed at the prefab's, the side offset alone (both cameras together and
   each on its own: the prefab's are not symmetric), by a grid and a parabola through its minimum;
3. models.evaluation.calibrate's full procedure, whose focal length comes from a closed lap: the recording is
   cut to exactly one lap first (the rows between two passes of the same arc length, from road.json).
and prints each number beside the prefab's.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drive_server.sim.profile import get_profile  # noqa: E402
from drive_server.sim.track import get_track  # noqa: E402
from models.evaluation import calibrate as cal  # noqa: E402
from models.evaluation.camera import CameraModel, ViewSynthesizer, road_error  # noqa: E402


def offset_alone(cam: CameraModel, triplets, side: str | None = None) -> float:
    """Side offset (camera heights) that best warps the center frame into the side frames (both
    sides, or only 'left' / 'right'), the horizon fixed: grid minimum refined by a parabola."""
    unit = cam.with_(height_m=1.0)
    vs = ViewSynthesizer(unit, rows=cal.ROAD_ROWS)
    grid = np.arange(0.50, 0.85, 0.01)

    def err(o: float) -> float:
        e = 0.0
        for c, left, right in triplets:
            if side in (None, "left"):
                e += road_error(vs.warp(c, lateral_m=-o), left, cal.ROAD_ROWS)
            if side in (None, "right"):
                e += road_error(vs.warp(c, lateral_m=+o), right, cal.ROAD_ROWS)
        return e

    errs = np.array([err(float(o)) for o in grid])
    i = int(np.clip(np.argmin(errs), 2, len(grid) - 3))
    a, b, _ = np.polyfit(grid[i - 2:i + 3], errs[i - 2:i + 3], 2)
    return float(-b / (2 * a))


def one_lap(rec_dir: Path, out_dir: Path) -> tuple[int, int]:
    """Write out_dir/driving_log.csv with the rows of rec_dir that make exactly one lap (same arc
    length, offset and heading at both ends, from road.json); returns (first, last) row."""
    road = json.loads((rec_dir / "road.json").read_text())
    rows = (rec_dir / "driving_log.csv").read_text().splitlines()
    s = np.array([r["s_m"] for r in road])
    off = np.array([r["offset_m"] for r in road])
    hd = np.array([r["heading_rad"] for r in road])
    length = get_track("unity_lake").length_m
    best = None
    for i0 in range(min(100, len(s) // 4)):
        ds = np.abs((s - s[i0] + length / 2) % length - length / 2)
        for i1 in np.nonzero(ds < 1.0)[0]:
            if i1 < len(s) // 2:
                continue
            cost = abs(off[i1] - off[i0]) + 5 * abs(hd[i1] - hd[i0]) + 0.2 * ds[i1]
            if best is None or cost < best[0]:
                best = (cost, i0, int(i1))
    if best is None:
        raise SystemExit(f"{rec_dir}: no lap in the recording (drive longer than one lap)")
    _, i0, i1 = best
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "driving_log.csv").write_text("\n".join(rows[i0:i1 + 1]) + "\n")
    return i0, i1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("recording", help="a built-in recording of unity_lake (more than one lap)")
    ap.add_argument("--every", type=int, default=20, help="every N-th row for the photometric fits")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cams = get_profile("unity").cameras
    c = cams["center"]
    prefab = {"focal_px": round(c.focal_px, 2), "horizon_row": round(c.horizon_row, 2),
              "height_m": round(c.height_m, 3),
              "side_offset_m": round(0.5 * (cams["left"].lateral_m - cams["right"].lateral_m), 4)}
    prefab["offset_camera_heights"] = round(prefab["side_offset_m"] / c.height_m, 4)
    rec = [args.recording]
    triplets = cal.side_triplets(rec, args.every)
    horizon, s_heights, ratio = cal.fit_side_cameras(c.focal_px, triplets)
    cam = CameraModel(focal_px=c.focal_px, horizon_row=horizon, height_m=1.0, side_offset_m=s_heights,
                      hood_row=cal.HOOD_ROW)
    pairs = cal.forward_pairs(rec, every=max(1, args.every // 4))
    height_m, fwd_ratio = cal.fit_height(cam, pairs)
    with_prefab_focal = {"horizon_row": round(horizon, 2), "offset_camera_heights": round(s_heights, 4),
                         "side_error_ratio": round(ratio, 3), "height_m": round(height_m, 3),
                         "forward_error_ratio": round(fwd_ratio, 3), "triplets": len(triplets), "pairs": len(pairs),
                         "side_offset_m": round(s_heights * height_m, 4),
                         "side_offset_m_at_prefab_height": round(s_heights * c.height_m, 4)}
    fixed = CameraModel(focal_px=c.focal_px, horizon_row=c.horizon_row, height_m=1.0, side_offset_m=0.6,
                        hood_row=cal.HOOD_ROW)
    alone = {}
    for side in (None, "left", "right"):
        o = offset_alone(fixed, triplets, side)
        alone[side or "both"] = {"offset_camera_heights": round(o, 4), "offset_m_at_prefab_height": round(o * c.height_m, 4)}
    prefab["left_offset_m"], prefab["right_offset_m"] = cams["left"].lateral_m, -cams["right"].lateral_m
    with tempfile.TemporaryDirectory() as tmp:
        i0, i1 = one_lap(Path(args.recording), Path(tmp) / "lap")
        full = cal.calibrate([str(Path(tmp) / "lap")], every=args.every)
    result = {"recording": args.recording, "prefab": prefab, "fit_with_prefab_focal": with_prefab_focal,
              "offset_alone_prefab_horizon": alone,
              "calibrate_full": {"lap_rows": [i0, i1], "camera": full["camera"],
                                 "offset_camera_heights": full["fit"]["side_cameras"]["offset_camera_heights"],
                                 "lap": full["fit"]["laps"], "car": full["car"]}}
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
