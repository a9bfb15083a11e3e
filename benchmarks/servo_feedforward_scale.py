"""How much of the road's curvature a policy must read: the road-centre servo with its feed-forward scaled.

The servo (models.evaluation.closedloop.road_servo_policy) steers the driver's steering over the control
step (the curvature of the driver's path: the feed-forward) plus pure pursuit back to the road centre
from the road truth (the feedback). Scaling the feed-forward by 0 (the `road_feedback` baseline),
0.25, 0.5, 0.75 and 1 (the servo) gives a ladder to place a checkpoint on: a model whose
interventions match the servo's at scale s drives as if it knew its pose exactly and read a fraction
s of the curve ahead. The same loop and judges as benchmarks/heldout_drivers.py --road-judges
--side-views (10 mph), on road truth cached by it under --road-dir.

    .venv/bin/python benchmarks/servo_feedforward_scale.py --data REC ... --road-dir data/road_truth_heldout_net3 \
        --max-rows 600 --out benchmarks/results/servo_feedforward_scale_first600
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from models.evaluation.closedloop import ClosedLoop, LoopConfig, road_servo_policy  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402

SCALES = (0.0, 0.25, 0.5, 0.75, 1.0)


def run(recordings: list[Path], road_dir: Path, max_rows: int | None, scales=SCALES) -> list[dict]:
    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    loop = ClosedLoop(config=cfg)
    rows = []
    for rec in recordings:
        ref, truth = cached_loop_truth(rec, road_dir, cfg)
        for scale in scales:
            policy = road_servo_policy(loop, feedforward=scale)
            centre = loop.drive(policy, ref, "servo", views=False, judge="road_centre", road=truth)
            dep = loop.drive(policy, ref, "servo", views=False, judge="road_departure", road=truth)
            rows.append({"recording": rec.name, "track": track_of_recording(rec.name), "feedforward_scale": scale,
                         "distance_km": dep.distance_km, "road_centre": centre.interventions,
                         "road_centre_autonomy_pct": centre.autonomy_pct, "departures": dep.interventions,
                         "over_the_edge": dep.interventions - dep.view_limit_resets,
                         "mean_abs_road_offset_m": centre.mean_abs_road_offset_m})
    return rows


def table(rows: list[dict]) -> str:
    out = ["| feed-forward scale | road centre per km: all / lake / jungle | departures per km | "
           "a wheel over the edge per km: lake / jungle |", "| --- | --- | --- | --- |"]
    for scale in sorted({r["feedforward_scale"] for r in rows}):
        sel = [r for r in rows if r["feedforward_scale"] == scale]

        def per_km(key, track=None):
            part = [r for r in sel if track is None or r["track"] == track]
            km = sum(r["distance_km"] for r in part)
            return sum(r[key] for r in part) / km if km else float("nan")
        out.append(f"| {scale:g} | {per_km('road_centre'):.1f} / {per_km('road_centre', 'lake'):.1f} / "
                   f"{per_km('road_centre', 'jungle'):.1f} | {per_km('departures'):.1f} | "
                   f"{per_km('over_the_edge', 'lake'):.1f} / {per_km('over_the_edge', 'jungle'):.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    rows = run([Path(d) for d in args.data], Path(args.road_dir), args.max_rows)
    text = table(rows)
    print(text)
    if args.out:
        Path(args.out + ".json").write_text(json.dumps(rows, indent=1))
        Path(args.out + ".md").write_text(
            "The road-centre servo with its feed-forward scaled (benchmarks/servo_feedforward_scale.py), 10 mph, "
            f"views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
