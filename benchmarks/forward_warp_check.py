"""How far forward can the closed loop warp a recorded frame and still show what the car would see?

    .venv/bin/python benchmarks/forward_warp_check.py REC [REC ...] [--max-rows 600] [--every 3] \
        [--distances-m 1.4,3,4.5,6] [--out benchmarks/results/forward_warp_check]

At 10 mph the loop shows the car the frame at or behind it warped forward by the arc it drove
past that frame (up to one frame interval of the recording: about 1.4 m for a 30 mph driver at
10 frames per second), along the path the recorded steering and speed give
(ClosedLoop.path_geometry), and sideways and in heading to the car's pose. Warping from farther
behind would let the view follow a car yawed from a wandering driver (the view-limit resets of
docs/closedloop.md), if the warp stays faithful over that distance. This measures it on the
recording itself, where the answer is known: frame j warped to where the driver's own camera was
at frame k, D metres of arc later, must look like frame k. Per D:
- `closer`: the share of pairs where the warped frame j is nearer frame k than frame j itself is
  (the blurred gray road rows of models.evaluation.camera.road_error, as the loop's tests use),
  for the full warp and for the forward part alone;
- the road reader's (RoadNet, models.evaluation.road_net) |offset| and |heading| differences
  between the warped frame j and frame k, median and 90th percentile, beside frame j not warped;
  the reader's own noise sets a floor of about 0.1 m.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.core.preprocess import read_image  # noqa: E402
from models.evaluation.calibrate import ROAD_ROWS  # noqa: E402
from models.evaluation.camera import road_error  # noqa: E402
from models.evaluation.closedloop import ClosedLoop, LoopConfig, prepare_reference  # noqa: E402
from models.evaluation.road import read_frames_by  # noqa: E402


def pairs_at(path, distance_m: float, every: int) -> list[tuple[int, int]]:
    """(j, k) with k every `every`-th frame and j the frame of k's segment whose arc behind k is
    nearest to distance_m (within a quarter of it, and j < k)."""
    out = []
    for k in range(0, len(path.arc_m), every):
        same = np.nonzero((path.segment == path.segment[k]) & (np.arange(len(path.arc_m)) < k))[0]
        if not len(same):
            continue
        back = path.arc_m[k] - path.arc_m[same]
        i = int(np.argmin(np.abs(back - distance_m)))
        if abs(back[i] - distance_m) <= 0.25 * distance_m:
            out.append((int(same[i]), k))
    return out


def check_recording(rec: str, distances_m: list[float], max_rows: int, every: int, estimator: dict) -> list[dict]:
    loop = ClosedLoop(config=LoopConfig())
    ref = prepare_reference(rec, max_rows=max_rows)
    path = loop.path_geometry(ref)
    frames: dict[int, np.ndarray] = {}

    def frame(i: int) -> np.ndarray:
        if i not in frames:
            frames[i] = read_image(ref.rows[i].center)
        return frames[i]

    rows = []
    for d in distances_m:
        pairs = pairs_at(path, d, every)
        if not pairs:
            rows.append({"recording": ref.name, "distance_m": d, "pairs": 0})
            continue
        warped, plain, truth = [], [], []
        closer = closer_forward = 0
        back = []
        for j, k in pairs:
            lat, fwd, yaw = loop.camera_from_frame(path, j, loop.camera_in_segment(path, k))
            back.append(path.arc_m[k] - path.arc_m[j])
            view = loop.synth.warp(frame(j), lateral_m=lat, forward_m=fwd, yaw_rad=yaw).copy()
            ahead = loop.synth.warp(frame(j), forward_m=fwd).copy()
            none = road_error(frame(j), frame(k), ROAD_ROWS)
            closer += road_error(view, frame(k), ROAD_ROWS) < none
            closer_forward += road_error(ahead, frame(k), ROAD_ROWS) < none
            warped.append(view)
            plain.append(frame(j))
            truth.append(frame(k))
        read = {name: read_frames_by(imgs, **estimator) for name, imgs in
                (("warped", warped), ("plain", plain), ("truth", truth))}
        row = {"recording": ref.name, "distance_m": d, "mean_distance_m": round(float(np.mean(back)), 2),
               "pairs": len(pairs), "closer_pct": round(100.0 * closer / len(pairs), 1),
               "closer_forward_only_pct": round(100.0 * closer_forward / len(pairs), 1)}
        for name in ("warped", "plain"):
            both = [(a, b) for a, b in zip(read[name], read["truth"]) if a.known and b.known]
            if not both:
                continue
            doff = np.abs([a.offset_m - b.offset_m for a, b in both])
            dhead = np.abs([a.heading_rad - b.heading_rad for a, b in both])
            row[f"{name}_read"] = len(both)
            row[f"{name}_offset_median_m"] = round(float(np.median(doff)), 3)
            row[f"{name}_offset_p90_m"] = round(float(np.percentile(doff, 90)), 3)
            row[f"{name}_heading_median_rad"] = round(float(np.median(dhead)), 4)
            row[f"{name}_heading_p90_rad"] = round(float(np.percentile(dhead, 90)), 4)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["| recording | D behind m (mean) | pairs | closer after the warp %: full / forward only | read by RoadNet | "
           "offset difference m, warped: median / p90 | not warped | heading difference rad, warped: median / p90 | "
           "not warped |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def cell(r, name, q):
        unit = "m" if q == "offset" else "rad"
        return f"{r[f'{name}_{q}_median_{unit}']} / {r[f'{name}_{q}_p90_{unit}']}" if f"{name}_read" in r else ""

    for r in rows:
        if not r.get("pairs"):
            out.append(f"| {r['recording']} | {r['distance_m']:g} | 0 | | | | | | |")
            continue
        out.append(f"| {r['recording']} | {r['distance_m']:g} ({r['mean_distance_m']}) | {r['pairs']} | "
                   f"{r['closer_pct']} / {r['closer_forward_only_pct']} | {r.get('warped_read', 0)} | "
                   f"{cell(r, 'warped', 'offset')} | {cell(r, 'plain', 'offset')} | {cell(r, 'warped', 'heading')} | "
                   f"{cell(r, 'plain', 'heading')} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", metavar="REC")
    ap.add_argument("--max-rows", type=int, default=600)
    ap.add_argument("--every", type=int, default=3, help="check every n-th frame")
    ap.add_argument("--distances-m", default="1.4,3,4.5,6")
    ap.add_argument("--out", default="benchmarks/results/forward_warp_check")
    from models.evaluation.road import add_estimator_args, estimator_from_args
    add_estimator_args(ap, "--estimator")
    ap.set_defaults(estimator="net")
    args = ap.parse_args(argv)
    estimator = estimator_from_args(args)
    distances = [float(x) for x in args.distances_m.split(",") if x]
    rows = [r for rec in args.data for r in check_recording(rec, distances, args.max_rows, args.every, estimator)]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(rows))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
