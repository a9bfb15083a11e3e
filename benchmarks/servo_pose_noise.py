"""How well a policy must read its pose: the road-centre servo steering on a noisy pose.

The servo of benchmarks/servo_feedforward_scale.py, fed forward with what one frame can show (the
driver's steering averaged over 31 rows, ~2 s: --smooth-window 31 there), steers back on its road
pose plus an error: offset error sigma_m and heading error sigma_m * HEADING_RAD_PER_M, each a
first-order autoregressive process with correlation time --correlation-s (a reader that misreads a
stretch of road misreads it for a while, as RoadNet does). The judge keeps the true (estimated)
truth. The ladder over sigma_m says how much pose error the judges allow; placing a checkpoint on it
by its wheels over the edge says how well it reads its pose, in metres. The same loop and judges as
benchmarks/heldout_drivers.py --road-judges --side-views (10 mph), on road truth cached by it;
docs/closedloop.md, "What a picture can show of the feed-forward".

    .venv/bin/python benchmarks/servo_pose_noise.py --data REC ... --road-dir data/road_truth_heldout_net3 \
        --out benchmarks/results/servo_pose_noise_whole
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from benchmarks.servo_feedforward_scale import judged_row, smoothed_feedforward  # noqa: E402
from benchmarks.servo_feedforward_scale import table as ladder_table  # noqa: E402
from models.evaluation.closedloop import SERVO_RETURN_DISTANCE_M, ClosedLoop, LoopConfig, road_servo_policy  # noqa: E402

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


def noisy_servo_policy(loop: ClosedLoop, ref, error: PoseError, dt_s: float, window_rows: int = SMOOTH_ROWS,
                       return_distance_m: float = SERVO_RETURN_DISTANCE_M):
    """The servo on the driver's steering averaged over window_rows rows, steering back on the road
    pose plus `error` (advanced dt_s per control step) by pure pursuit over return_distance_m."""
    return road_servo_policy(loop, return_distance_m, feedforward_of=smoothed_feedforward(ref, window_rows),
                             pose_error=lambda: tuple(error.step(dt_s)))


def run(recordings: list[Path], road_dir: Path, max_rows: int | None, sigmas=SIGMAS_M,
        correlation_s: float = CORRELATION_S, seed: int = 0,
        return_distance_m: float = SERVO_RETURN_DISTANCE_M) -> list[dict]:
    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    loop = ClosedLoop(config=cfg)
    rows = []
    for j, rec in enumerate(recordings):
        ref, truth = cached_loop_truth(rec, road_dir, cfg)
        dt_s = ref.typical_dt_s                      # the loop's control period at speed_mph
        for sigma in sigmas:
            errors = iter([PoseError(sigma, correlation_s, seed + 1000 * j) for _ in range(2)])   # one per judge
            row = judged_row(loop, lambda: noisy_servo_policy(loop, ref, next(errors), dt_s,
                                                              return_distance_m=return_distance_m), ref, truth, rec)
            rows.append({**row, "sigma_m": sigma, "correlation_s": correlation_s, "return_distance_m": return_distance_m})
    return rows


def table(rows: list[dict]) -> str:
    return ladder_table(rows, "sigma_m", "pose error sd (offset m / heading rad)",
                        lambda s: f"{s:g} / {s * HEADING_RAD_PER_M:g}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--sigmas-m", default=",".join(f"{s:g}" for s in SIGMAS_M))
    p.add_argument("--correlation-s", type=float, default=CORRELATION_S)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--return-distance-m", type=float, default=SERVO_RETURN_DISTANCE_M,
                   help="the servo's pure-pursuit distance (the labels': 10 m); shorter steers back harder")
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    if args.correlation_s <= 0 or args.return_distance_m <= 0:
        raise SystemExit("--correlation-s and --return-distance-m must be positive")
    rows = run([Path(d) for d in args.data], Path(args.road_dir), args.max_rows,
               tuple(float(x) for x in args.sigmas_m.split(",")), args.correlation_s, args.seed, args.return_distance_m)
    text = table(rows)
    md = (
        f"The road-centre servo on the driver's steering averaged over {SMOOTH_ROWS} rows, steering back on a "
        f"noisy pose (benchmarks/servo_pose_noise.py, AR(1) errors, correlation {args.correlation_s:g} s, seed "
        f"{args.seed}, return distance {args.return_distance_m:g} m), 10 mph, views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n"
        f"{text}\n")
    return report(args.out, rows, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
