"""How much of the road's curvature a policy must read: the road-centre servo with its feed-forward scaled.

The servo (models.evaluation.closedloop.road_servo_policy) steers the driver's steering over the control
step (the curvature of the driver's path: the feed-forward) plus pure pursuit back to the road centre
from the road truth (the feedback). Scaling the feed-forward by 0 (the `road_feedback` baseline),
0.25, 0.5, 0.75 and 1 (the servo) gives a ladder to place a checkpoint on: a model whose
interventions match the servo's at scale s drives as if it knew its pose exactly and read a fraction
s of the driver's steering. That steering has the keyboard drivers' pulses in it, which no frame
shows, so two feed-forwards a frame can show replace it:
- --smooth-window W: the driver's recorded steering smoothed over W rows (centred);
- --road-curvature-m W: the road's own curvature over W metres (models.evaluation.road_curvature:
  the path's heading change minus the change of the heading relative to the road; the step's
  steering where that is unknown).
Each row splits the interventions as benchmarks/heldout_drivers.py does (a wheel over a known edge,
the driver's 1 m rule where the road is unknown, the road-centre rule itself). The same loop and
judges as benchmarks/heldout_drivers.py --road-judges --side-views (10 mph), on road truth cached by
it under --road-dir. docs/closedloop.md, "The servo without the driver's feed-forward" and "What a
picture can show of the feed-forward".

    .venv/bin/python benchmarks/servo_feedforward_scale.py --data REC ... --road-dir data/road_truth_heldout_net3 \
        --max-rows 600 --out benchmarks/results/servo_feedforward_scale_first600
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from models.evaluation.closedloop import ClosedLoop, LoopConfig, road_servo_policy  # noqa: E402
from models.evaluation.road_curvature import road_curvature_steering  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402
from models.training.dataset import smooth_steering  # noqa: E402

SCALES = (0.0, 0.25, 0.5, 0.75, 1.0)


def row_feedforward(ref, values):
    """feedforward_of for road_servo_policy: values[i] for ref's row i, None where it is not finite
    (the servo then takes the step's steering)."""
    by_row = dict(zip((r.row_index for r in ref.rows), np.asarray(values, np.float64)))

    def of(row) -> float | None:
        v = by_row[row.row_index]
        return float(v) if np.isfinite(v) else None
    return of


def smoothed_feedforward(ref, window_rows: int):
    """The driver's recorded steering smoothed over window_rows rows of ref, as feedforward_of."""
    return row_feedforward(ref, smooth_steering([r.steering for r in ref.rows], window_rows))


def run(recordings: list[Path], road_dir: Path, max_rows: int | None, scales=SCALES,
        smooth_window: int | None = None, road_curvature_m: float | None = None) -> list[dict]:
    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    loop = ClosedLoop(config=cfg)
    rows = []
    for rec in recordings:
        ref, truth = cached_loop_truth(rec, road_dir, cfg)
        extra, source = {}, None
        if road_curvature_m is not None:
            path = loop.path_geometry(ref)
            ff = road_curvature_steering(path.arc_m, path.heading_rad, path.segment, truth.heading_rad,
                                         loop.wheelbase_m, road_curvature_m)
            source = row_feedforward(ref, ff)
            known = np.isfinite(ff)                # how the road's curvature compares with the driver's 2 s average
            avg = smooth_steering([r.steering for r in ref.rows], 31)[known]
            extra = {"road_curvature_known_pct": round(100.0 * float(known.mean()), 1),
                     "road_curvature_corr_with_driver_31_rows": round(float(np.corrcoef(ff[known], avg)[0, 1]), 3)
                     if known.sum() > 2 else None}
        elif smooth_window is not None:
            source = smoothed_feedforward(ref, smooth_window)
        for scale in scales:
            policy = road_servo_policy(loop, feedforward=scale, feedforward_of=source)
            rows.append({**judged_row(loop, lambda: policy, ref, truth, rec), "feedforward_scale": scale, **extra})
    return rows


def judged_row(loop: ClosedLoop, make_policy, ref, truth, rec: Path, views: bool = False, frames=None) -> dict:
    """One policy (make_policy() gives a fresh one per judge; view-less unless views) on the
    road-centre and road-departure judges: the interventions, split as the held-out tables split them."""
    centre = loop.drive(make_policy(), ref, "servo", views=views, frames=frames, judge="road_centre", road=truth)
    dep = loop.drive(make_policy(), ref, "servo", views=views, frames=frames, judge="road_departure", road=truth)
    return {"recording": rec.name, "track": track_of_recording(rec.name), "distance_km": dep.distance_km,
            "road_centre": centre.interventions,
            "road_centre_rule_itself": centre.rule_interventions,
            "road_centre_autonomy_pct": centre.autonomy_pct, "departures": dep.interventions,
            "over_the_edge": dep.rule_interventions, "road_unknown": dep.fallback_interventions,
            "mean_abs_road_offset_m": centre.mean_abs_road_offset_m}


def table(rows: list[dict], key: str = "feedforward_scale", header: str = "feed-forward scale",
          label=lambda v: f"{v:g}") -> str:
    """Per value of rows' `key` (the ladder's rung, shown as label(value)), per km over the recordings."""
    out = [f"| {header} | road centre per km: all / lake / jungle | departures per km | "
           "a wheel over the edge per km: lake / jungle | the driver's 1 m rule where the road is unknown per km | "
           "road centre, the rule itself (known road, the view follows) per km: lake / jungle |",
           "| --- | --- | --- | --- | --- | --- |"]
    for value in sorted({r[key] for r in rows}):
        sel = [r for r in rows if r[key] == value]

        def per_km(key, track=None):
            part = [r for r in sel if track is None or r["track"] == track]
            km = sum(r["distance_km"] for r in part)
            return sum(r.get(key, 0) for r in part) / km if km else float("nan")
        out.append(f"| {label(value)} | {per_km('road_centre'):.1f} / {per_km('road_centre', 'lake'):.1f} / "
                   f"{per_km('road_centre', 'jungle'):.1f} | {per_km('departures'):.1f} | "
                   f"{per_km('over_the_edge', 'lake'):.1f} / {per_km('over_the_edge', 'jungle'):.1f} | "
                   f"{per_km('road_unknown'):.1f} | {per_km('road_centre_rule_itself', 'lake'):.1f} / "
                   f"{per_km('road_centre_rule_itself', 'jungle'):.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--scales", default=",".join(f"{s:g}" for s in SCALES))
    p.add_argument("--smooth-window", type=int, default=None, metavar="ROWS",
                   help="feed-forward: the driver's steering smoothed over ROWS rows (odd) instead of the step's")
    p.add_argument("--road-curvature-m", type=float, default=None, metavar="W",
                   help="feed-forward: the road's curvature over W metres (models.evaluation.road_curvature)")
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    rows = run([Path(d) for d in args.data], Path(args.road_dir), args.max_rows,
               tuple(float(x) for x in args.scales.split(",")), args.smooth_window, args.road_curvature_m)
    text = table(rows)
    md = (
        "The road-centre servo with its feed-forward scaled (benchmarks/servo_feedforward_scale.py"
        + (f" --smooth-window {args.smooth_window}: the driver's steering smoothed over {args.smooth_window} rows"
           if args.smooth_window else "")
        + (f" --road-curvature-m {args.road_curvature_m:g}: the road's curvature over {args.road_curvature_m:g} m"
           if args.road_curvature_m else "") + "), 10 mph, "
        f"views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n{text}\n")
    return report(args.out, rows, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
