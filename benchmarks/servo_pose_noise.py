"""How well a policy must read its pose: the road-centre servo steering on a noisy pose.

The servo of benchmarks/servo_feedforward_scale.py, fed forward with what one frame can show (the
driver's steering averaged over 31 rows, ~2 s: --smooth-window 31 there), steers back on its road
pose plus an error: offset error sigma_m and heading error sigma_m * HEADING_RAD_PER_M, each a
first-order autoregressive process with correlation time --correlation-s (a reader that misreads a
stretch of road misreads it for a while, as RoadNet does). The judge keeps the true (estimated)
truth. The ladder over sigma_m says how much pose error the judges allow; placing a checkpoint on it
by its wheels over the edge says how well it reads its pose, in metres. The same loop and judges as
benchmarks/heldout_drivers.py --road-judges --side-views (10 mph), on road truth cached by it.

    .venv/bin/python benchmarks/servo_pose_noise.py --data REC ... --road-dir data/road_truth_heldout_net3 \
        --out benchmarks/results/servo_pose_noise_whole
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from models.core.vehicle import corrective_steering  # noqa: E402
from models.evaluation.closedloop import SERVO_RETURN_DISTANCE_M, ClosedLoop, LoopConfig  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402
from models.training.dataset import smooth_steering  # noqa: E402

SIGMAS_M = (0.0, 0.1, 0.2, 0.3, 0.5, 0.8)
HEADING_RAD_PER_M = 0.1          # heading error sd per metre of offset error sd (RoadNet: ~0.04 rad at ~0.1-0.4 m)
CORRELATION_S = 1.0
SMOOTH_ROWS = 31


class PoseError:
    """An AR(1) pose error, (offset m, heading rad), advanced once per call by the step's time."""

    def __init__(self, sigma_m: float, correlation_s: float, seed: int):
        self.sigma = np.array([sigma_m, sigma_m * HEADING_RAD_PER_M])
        self.correlation_s = correlation_s
        self.rng = np.random.default_rng(seed)
        self.value = self.rng.normal(size=2) * self.sigma

    def step(self, dt_s: float) -> np.ndarray:
        a = math.exp(-dt_s / self.correlation_s)
        self.value = a * self.value + math.sqrt(1.0 - a * a) * self.rng.normal(size=2) * self.sigma
        return self.value


def noisy_servo_policy(loop: ClosedLoop, ref, error: PoseError, dt_s: float, window_rows: int = SMOOTH_ROWS):
    """The servo on the driver's steering averaged over window_rows rows, steering back on the road
    pose plus `error` (advanced dt_s per control step)."""
    smooth = dict(zip((r.row_index for r in ref.rows), smooth_steering([r.steering for r in ref.rows], window_rows)))

    def policy(view, row) -> float:
        offset, heading = loop.road_pose if loop.road_pose is not None else loop.rear_pose
        de, dh = error.step(dt_s)
        return corrective_steering(float(smooth[row.row_index]), offset + de, heading + dh, loop.wheelbase_m,
                                   SERVO_RETURN_DISTANCE_M)
    return policy


def run(recordings: list[Path], road_dir: Path, max_rows: int | None, sigmas=SIGMAS_M,
        correlation_s: float = CORRELATION_S, seed: int = 0) -> list[dict]:
    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    loop = ClosedLoop(config=cfg)
    rows = []
    for j, rec in enumerate(recordings):
        ref, truth = cached_loop_truth(rec, road_dir, cfg)
        dt_s = ref.typical_dt_s                      # the loop's control period at speed_mph
        for sigma in sigmas:
            out = {}
            for judge in ("road_centre", "road_departure"):
                error = PoseError(sigma, correlation_s, seed + 1000 * j)
                out[judge] = loop.drive(noisy_servo_policy(loop, ref, error, dt_s), ref, "servo", views=False,
                                        judge=judge, road=truth)
            dep = out["road_departure"]
            rows.append({"recording": rec.name, "track": track_of_recording(rec.name), "sigma_m": sigma,
                         "correlation_s": correlation_s, "distance_km": dep.distance_km,
                         "road_centre": out["road_centre"].interventions,
                         "road_centre_rule_itself": (out["road_centre"].interventions - out["road_centre"].view_limit_resets
                                                     - out["road_centre"].fallback_interventions),
                         "departures": dep.interventions,
                         "over_the_edge": dep.over_the_edge, "road_unknown": dep.fallback_interventions,
                         "mean_abs_road_offset_m": out["road_centre"].mean_abs_road_offset_m})
    return rows


def table(rows: list[dict]) -> str:
    out = ["| pose error sd (offset m / heading rad) | road centre per km: all / lake / jungle | departures per km | "
           "a wheel over the edge per km: lake / jungle | the driver's 1 m rule where the road is unknown per km | "
           "road centre, the rule itself (known road, the view follows) per km: lake / jungle |",
           "| --- | --- | --- | --- | --- | --- |"]
    for sigma in sorted({r["sigma_m"] for r in rows}):
        sel = [r for r in rows if r["sigma_m"] == sigma]

        def per_km(key, track=None):
            part = [r for r in sel if track is None or r["track"] == track]
            km = sum(r["distance_km"] for r in part)
            return sum(r.get(key, 0) for r in part) / km if km else float("nan")
        out.append(f"| {sigma:g} / {sigma * HEADING_RAD_PER_M:g} | {per_km('road_centre'):.1f} / "
                   f"{per_km('road_centre', 'lake'):.1f} / {per_km('road_centre', 'jungle'):.1f} | "
                   f"{per_km('departures'):.1f} | {per_km('over_the_edge', 'lake'):.1f} / "
                   f"{per_km('over_the_edge', 'jungle'):.1f} | {per_km('road_unknown'):.1f} | "
                   f"{per_km('road_centre_rule_itself', 'lake'):.1f} / {per_km('road_centre_rule_itself', 'jungle'):.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--sigmas-m", default=",".join(f"{s:g}" for s in SIGMAS_M))
    p.add_argument("--correlation-s", type=float, default=CORRELATION_S)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    if args.correlation_s <= 0:
        raise SystemExit("--correlation-s must be positive")
    rows = run([Path(d) for d in args.data], Path(args.road_dir), args.max_rows,
               tuple(float(x) for x in args.sigmas_m.split(",")), args.correlation_s, args.seed)
    text = table(rows)
    print(text)
    if args.out:
        Path(args.out + ".json").write_text(json.dumps(rows, indent=1))
        Path(args.out + ".md").write_text(
            f"The road-centre servo on the driver's steering averaged over {SMOOTH_ROWS} rows, steering back on a "
            f"noisy pose (benchmarks/servo_pose_noise.py, AR(1) errors, correlation {args.correlation_s:g} s, seed "
            f"{args.seed}), 10 mph, views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n"
            f"{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
