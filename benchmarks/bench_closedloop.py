"""Speed of the real-frame closed loop (models.evaluation.closedloop): evaluated frames per second.

    .venv/bin/python benchmarks/bench_closedloop.py [--data REC] [--model checkpoints/laksnet.pt] [--rounds 3]

Side by side in one run, on the same decoded frames (decoding is done once per recording by
evaluate_closed_loop, so it is outside the loop here too), medians of --rounds:
- closed loop: view synthesis + preprocessing + model + car update per frame (what a
  `python -m models.closedloop` run costs per frame);
- model only: the same pilot on the recorded frames, no warp, no car (the floor);
- warp only: the view synthesis alone.
Writes benchmarks/results/closedloop.json. Target (issue): >= 300 frames/s for LaksNet on the
project's 2-core CPU, so a 10-minute recording (~9,000 frames) takes well under a minute.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer  # noqa: E402
from models.evaluation.closedloop import ClosedLoop, pilot_policy, prepare_reference  # noqa: E402
from models.core.pilot import Pilot  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(ROOT / "tests/fixtures/jungle_curve_120"))
    ap.add_argument("--model", default=str(ROOT / "checkpoints/laksnet.pt"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=5, help="passes over the recording per round")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/closedloop.json"))
    args = ap.parse_args()
    ref = prepare_reference(args.data)
    frames = [read_image(r.center) for r in ref.rows]
    pilot = Pilot(args.model, device="cpu", threads=1)
    loop = ClosedLoop()
    policy = pilot_policy(pilot)
    synth = ViewSynthesizer(UNITY_CAMERA)
    results: dict[str, list[float]] = {"closed_loop": [], "model_only": [], "warp_only": []}
    n = len(frames) * args.repeat
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        for _ in range(args.repeat):
            loop.drive(policy, ref, "bench", frames=frames)
        results["closed_loop"].append(n / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for _ in range(args.repeat):
            for f in frames:
                pilot.predict_frame(f)
        results["model_only"].append(n / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for _ in range(args.repeat):
            for i, f in enumerate(frames):
                synth.warp(f, lateral_m=0.3 + 0.001 * i, yaw_rad=0.02)
        results["warp_only"].append(n / (time.perf_counter() - t0))
    summary = {k: {"median_frames_per_s": round(statistics.median(v), 1), "rounds": [round(x, 1) for x in v]}
               for k, v in results.items()}
    summary["config"] = {"data": Path(args.data).name, "model": Path(args.model).name, "runtime": pilot.runtime,
                         "frames_per_round": n, "rounds": args.rounds}
    summary["ratio_closed_loop_vs_model_only"] = round(
        summary["closed_loop"]["median_frames_per_s"] / summary["model_only"]["median_frames_per_s"], 3)
    Path(args.out).write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
