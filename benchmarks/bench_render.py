"""Benchmark: render + JPEG-encode one 320x160 camera frame of the built-in simulator.

    .venv/bin/python benchmarks/bench_render.py [--frames 2000] [--repeats 5] [--track lake]

Compares, in the same run and on the same poses (a car driving along the track):
- fast: drive_server.sim.render.Renderer (precomputed homographies, one cv2.warpPerspective
  per mip band, panorama sky) + cv2.imencode JPEG;
- baseline: a plain NumPy ray cast of every pixel per frame + one cv2.remap + the same encode
  (RayCastRenderer).
Reports the median frames/s over the repeats (each repeat renders all poses once).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import cv2

from drive_server.sim.render import RayCastRenderer, Renderer, encode_jpeg
from drive_server.sim.track import get_track


def run(frames: int, repeats: int, track_name: str, threads: int | None) -> dict:
    if threads:
        cv2.setNumThreads(threads)
    track = get_track(track_name)
    fast = Renderer(track)
    base = RayCastRenderer(track, fast.texture)
    poses = [track.pose_at(i * track.length_m / frames, 1.5 * ((i % 7) / 3.0 - 1.0), 0.05 * ((i % 5) - 2))
             for i in range(frames)]
    results = {}
    for name, fn in (("fast", fast.render), ("baseline_raycast", base.render)):
        fps = []
        size = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for x, y, h in poses:
                size.append(len(encode_jpeg(fn(x, y, h))))
            fps.append(frames / (time.perf_counter() - t0))
        results[name] = {"median_fps": round(statistics.median(fps), 1),
                         "all_fps": [round(f, 1) for f in fps],
                         "mean_jpeg_bytes": int(statistics.mean(size))}
    # render alone (no encode), fast path
    t0 = time.perf_counter()
    for x, y, h in poses:
        fast.render(x, y, h)
    results["fast_render_only_fps"] = round(frames / (time.perf_counter() - t0), 1)
    results["speedup"] = round(results["fast"]["median_fps"] / results["baseline_raycast"]["median_fps"], 2)
    results["config"] = {"frames": frames, "repeats": repeats, "track": track_name,
                         "cv2_threads": cv2.getNumThreads()}
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--track", default="lake")
    ap.add_argument("--threads", type=int, default=1,
                    help="cv2.setNumThreads (default 1, as drive_session uses; 0 = OpenCV's default)")
    args = ap.parse_args()
    print(json.dumps(run(args.frames, args.repeats, args.track, args.threads), indent=2))


if __name__ == "__main__":
    main()
