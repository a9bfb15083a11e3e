"""Benchmark: what `--road-mirror` costs RoadNet's reading of recorded frames.

    .venv/bin/python benchmarks/bench_road_mirror.py [REC ...] [--repeats 5] [--threads 2]
        [--out benchmarks/results/bench_road_mirror]

Compares, in one run, on the same decoded centre frames (default: every frame of the fixture
recordings under tests/fixtures, real Unity JPEGs), interleaved repeat by repeat:
- plain: `models.evaluation.road_net.read_frames_net` with the shipped RoadNet
  (`load_road_net()`), one forward pass per frame;
- mirror: the same with `load_road_net(mirror=True)` (`MirroredRoadNet`): the frame and its mirror
  image in one batch, the two readings averaged.

Only the reader is timed (preprocessing, forward passes, the mapping back), not the JPEG decode and
not the time filter, which both options share. Reports the median ms per frame over the repeats and
the ratio mirror / plain. The mirror's answer is also compared with the plain one (median |offset
difference|), so a broken mirror shows up here as well as in tests/test_road_net.py.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.core.preprocess import read_image  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402
from models.evaluation.road_net import load_road_net, read_frames_net  # noqa: E402

FIXTURES = sorted(p for p in (ROOT / "tests" / "fixtures").iterdir() if (p / "driving_log.csv").is_file())


def load_frames(recordings: list[Path]) -> list[np.ndarray]:
    frames = []
    for rec in recordings:
        for row in read_recording(rec).rows:
            frames.append(read_image(row.center))
    return frames


def run(recordings: list[Path], repeats: int) -> dict:
    frames = load_frames(recordings)
    readers = {"plain": load_road_net(), "mirror": load_road_net(mirror=True)}
    for net in readers.values():                      # warm-up: first-call allocations
        read_frames_net(frames[:8], net)
    ms: dict[str, list[float]] = {k: [] for k in readers}
    readings: dict = {}
    for _ in range(repeats):
        for name, net in readers.items():
            t0 = time.perf_counter()
            readings[name] = read_frames_net(frames, net)
            ms[name].append(1000.0 * (time.perf_counter() - t0) / len(frames))
    both = [(p[0], m[0]) for p, m in zip(readings["plain"], readings["mirror"]) if p is not None and m is not None]
    med = {k: statistics.median(v) for k, v in ms.items()}
    return {"recordings": [str(r.relative_to(ROOT)) if r.is_relative_to(ROOT) else str(r) for r in recordings],
            "frames": len(frames), "repeats": repeats, "torch_threads": torch.get_num_threads(),
            "ms_per_frame": ms, "median_ms_per_frame": med, "ratio_mirror_over_plain": med["mirror"] / med["plain"],
            "known_plain": sum(p is not None for p in readings["plain"]),
            "known_mirror": sum(m is not None for m in readings["mirror"]),
            "median_abs_offset_difference_m": float(np.median([abs(a - b) for a, b in both])) if both else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="*", help="recording folders (default: the fixture recordings)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument("--out", default="benchmarks/results/bench_road_mirror")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    recs = [Path(r) for r in args.recordings] or FIXTURES
    load_before = os.getloadavg()[0]
    res = run([r.resolve() for r in recs], args.repeats)
    res["load_average_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    res["command"] = "benchmarks/bench_road_mirror.py " + " ".join(sys.argv[1:])
    out = ROOT / args.out if not Path(args.out).is_absolute() else Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    med = res["median_ms_per_frame"]
    line = (f"RoadNet, {res['frames']} frames, {res['torch_threads']} torch threads, median of {res['repeats']}: "
            f"plain {med['plain']:.2f} ms/frame, mirror {med['mirror']:.2f} ms/frame, "
            f"ratio {res['ratio_mirror_over_plain']:.2f}; known {res['known_plain']} / {res['known_mirror']}; "
            f"median |offset difference| {res['median_abs_offset_difference_m']:.3f} m; "
            f"load average {res['load_average_1min'][0]}-{res['load_average_1min'][1]}")
    out.with_suffix(".md").write_text(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
