"""Round trip per frame: our drive server vs a Udacity-style drive.py, side by side in one run.

    nice python benchmarks/bench_roundtrip.py [--model checkpoints/laksnet.pt] [--frames 500] [--rounds 3]

Every server runs as its own process on an ephemeral loopback port; a simulator-like client
(drive_server.simclient: raw WebSocket, no CONNECT, N4 strings, real 320x160 JPEGs from
tests/fixtures) sends one frame, waits for the reply, sends the next. The servers take turns,
round after round, so that load from other programs hits them alike; the numbers quoted are the
medians over rounds. Also prints the per-stage split (transport / decode / preprocess /
inference): for our server from its own run log, for the baseline measured in this process on
the same frames with the baseline's code path.
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drive_server.launch import start_process  # noqa: E402
from drive_server.replay import load_frames, replay  # noqa: E402

FIXTURES = REPO / "tests" / "fixtures"
OURS = "ours (fast unmask + ONNX Runtime)"
BEFORE = "ours before (--before checkout)"


def stage_split_offline(model_path: str, jpegs: list[bytes], threads_ours: int | None, repeats: int = 3) -> dict:
    """Median ms per stage, both pipelines, in this process (no transport)."""
    import torch
    from PIL import Image

    from models.pilot import Pilot

    b64 = [base64.b64encode(j).decode() for j in jpegs]
    pilot = Pilot(model_path, device="cpu", runtime="onnx", threads=threads_ours)
    out: dict[str, dict[str, float]] = {"ours_onnx": {}, "baseline": {}}
    t = {k: [] for k in ("base64", "decode", "preprocess", "inference")}
    for _ in range(repeats):
        for s in b64:          # the server's own path: Pilot.predict_jpeg times its stages
            t0 = time.perf_counter(); data = base64.b64decode(s, validate=True)
            t1 = time.perf_counter(); pred = pilot.predict_jpeg(data)
            t["base64"].append((t1 - t0) * 1e3)
            t["decode"].append(pred.decode_ms)
            t["preprocess"].append(pred.preprocess_ms)
            t["inference"].append(pred.inference_ms)
    out["ours_onnx"] = {k: float(np.median(v)) for k, v in t.items()}

    # baseline: PIL decode, hand-written preprocessing, torch eager with torch's default threads
    sys.path.insert(0, str(REPO / "benchmarks"))
    import baseline_drivepy as base
    from models.checkpoint import load_checkpoint
    ckpt = load_checkpoint(model_path)
    base.model, base.spec = ckpt.model, ckpt.preprocess
    torch.set_num_threads(os.cpu_count() or 1)
    t = {k: [] for k in ("base64", "decode", "preprocess", "inference")}
    for _ in range(repeats):
        for s in b64:
            t0 = time.perf_counter(); data = base64.b64decode(s)
            t1 = time.perf_counter(); arr = np.asarray(Image.open(BytesIO(data)))
            t2 = time.perf_counter(); x = base.preprocess(arr)
            t3 = time.perf_counter()
            with torch.no_grad():
                float(base.model(x))
            t4 = time.perf_counter()
            for k, a, b in (("base64", t0, t1), ("decode", t1, t2), ("preprocess", t2, t3), ("inference", t3, t4)):
                t[k].append((b - a) * 1e3)
    out["baseline"] = {k: float(np.median(v)) for k, v in t.items()}
    torch.set_num_threads(1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(REPO / "checkpoints" / "laksnet.pt"),
                    help="LaksNet checkpoint (a seeded untrained one is made when the file is missing)")
    ap.add_argument("--frames", type=int, default=500, help="timed frames per server per round")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None, help="write all numbers here")
    ap.add_argument("--no-torch-variant", action="store_true", help="skip our server with --runtime torch")
    ap.add_argument("--before", default=None, metavar="DIR",
                    help="also run the server of another checkout (e.g. `git worktree add DIR REV`), "
                         "as 'ours before', to compare two versions in the same run")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_roundtrip_"))
    model = Path(args.model)
    if not model.is_file():
        import torch

        from models.checkpoint import save_checkpoint
        from models.registry import create_model, get_preprocess
        torch.manual_seed(0)
        model = save_checkpoint(tmp / "laksnet-seed0.pt", create_model("laksnet"), "laksnet", {},
                                get_preprocess("laksnet"), {"seed": 0, "purpose": "benchmark"})
        print(f"(no {args.model}: using a seeded untrained LaksNet; speed does not depend on the weights)")
    frames = []
    for name in ("lake_a_40", "jungle_a_20", "lake_w_10"):
        frames += load_frames(FIXTURES / name)
    sizes = [len(f.jpeg) for f in frames]
    print(f"{len(frames)} real frames, JPEG {min(sizes)}-{max(sizes)} bytes (median {int(np.median(sizes))})")

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    py = sys.executable
    ours_cmd = [py, "-m", "drive_server", "--model", str(model), "--port", "0", "--log-level", "WARNING"]
    servers = {OURS: (ours_cmd + ["--log-dir", str(tmp / "runs_onnx")], 0.0)}
    cwd = {}
    if args.before:
        servers[BEFORE] = (ours_cmd + ["--log-dir", str(tmp / "runs_before")], 0.0)
        cwd[BEFORE] = Path(args.before).resolve()
    if not args.no_torch_variant:
        servers["ours (fast unmask + torch)"] = ([py, "-m", "drive_server", "--model", str(model), "--port", "0",
                                                  "--runtime", "torch", "--log-dir", str(tmp / "runs_torch"),
                                                  "--log-level", "WARNING"], 0.0)
    servers["baseline drive.py (torch default threads)"] = (
        [py, str(REPO / "benchmarks" / "baseline_drivepy.py"), str(model), "--port", "0"], 0.5)
    servers["baseline drive.py (torch 1 thread)"] = (
        [py, str(REPO / "benchmarks" / "baseline_drivepy.py"), str(model), "--port", "0", "--threads", "1"], 0.5)

    procs = {}
    try:
        for name, (cmd, _) in servers.items():
            procs[name] = start_process(cmd, env=env, timeout_s=120, cwd=cwd.get(name, REPO))
        results: dict[str, list[dict]] = {name: [] for name in servers}
        for rnd in range(args.rounds):
            for name, (cmd, settle_s) in servers.items():
                try:
                    res = replay(frames, "127.0.0.1", procs[name].port, timeout_s=30,
                                 loops=1 + args.frames // len(frames), warmup=args.warmup,
                                 skip_events=int(settle_s > 0))
                except (TimeoutError, ConnectionError) as exc:
                    print(f"round {rnd + 1} {name}: no reply within 30 s ({exc}); round not counted", flush=True)
                    continue
                rtt = np.asarray(res.round_trip_ms[:args.frames])
                results[name].append({"p50": float(np.median(rtt)), "p90": float(np.percentile(rtt, 90)),
                                      "p99": float(np.percentile(rtt, 99)), "fps": res.replies / res.wall_s,
                                      "n": int(rtt.size)})
                r = results[name][-1]
                print(f"round {rnd + 1} {name:44s} p50 {r['p50']:6.2f} ms  p99 {r['p99']:6.2f} ms  {r['fps']:6.0f} fps",
                      flush=True)
    finally:
        for proc in procs.values():
            proc.stop(timeout_s=15)

    # our servers' own per-frame timing, from the run logs (one run per connection)
    handler = {}
    for key, sub in ((OURS, "runs_onnx"), (BEFORE, "runs_before"), ("ours (fast unmask + torch)", "runs_torch")):
        runs = sorted((tmp / sub).glob("*/summary.json")) if (tmp / sub).exists() else []
        if runs:
            sums = [json.loads(p.read_text()) for p in runs]
            handler[key] = {"handler_p50_ms": statistics.median(s["latency_ms"]["p50"] for s in sums),
                            **{f"{k}_p50_ms": statistics.median(s["stage_ms_p50"][k] for s in sums)
                               for k in ("decode", "preprocess", "inference")}}

    med = {name: {k: statistics.median(r[k] for r in rs) for k in ("p50", "p90", "p99", "fps")}
           for name, rs in results.items() if rs}
    ours = med[OURS]
    base = med["baseline drive.py (torch default threads)"]
    print(f"\nmedians over {args.rounds} rounds of {args.frames} frames (machine shared with other jobs):")
    print(f"| server | p50 ms | p90 ms | p99 ms | frames/s |\n| --- | --- | --- | --- | --- |")
    for name, m in med.items():
        print(f"| {name} | {m['p50']:.2f} | {m['p90']:.2f} | {m['p99']:.2f} | {m['fps']:.0f} |")
    ratio = base["p50"] / ours["p50"]
    ratio1 = med["baseline drive.py (torch 1 thread)"]["p50"] / ours["p50"]
    print(f"\np50 ratio baseline/ours: {ratio:.1f}x (vs baseline with 1 torch thread: {ratio1:.1f}x)")
    if BEFORE in med:
        print(f"p50 ratio before/now: {med[BEFORE]['p50'] / ours['p50']:.2f}x")
    print(f"goal (quiet machine): ours p50 <= 1.4 ms: {'met' if ours['p50'] <= 1.4 else 'NOT met'}; p99 <= 2.5 ms: "
          f"{'met' if ours['p99'] <= 2.5 else 'NOT met'}; >= 4x lower p50 than the baseline: "
          f"{'met' if ratio >= 4 else 'NOT met'}")

    print("\nper-stage split, ours (server's run log, p50 ms):")
    for key, h in handler.items():
        transport = med[key]["p50"] - h["handler_p50_ms"]
        other = h["handler_p50_ms"] - h["decode_p50_ms"] - h["preprocess_p50_ms"] - h["inference_p50_ms"]
        print(f"  {key}: round trip {med[key]['p50']:.2f} = client<->server transport {transport:.2f} + handler "
              f"{h['handler_p50_ms']:.2f} (decode {h['decode_p50_ms']:.2f} | preprocess {h['preprocess_p50_ms']:.2f} | "
              f"inference {h['inference_p50_ms']:.2f} | parse+controller+log+send {other:.2f})")
    split = stage_split_offline(str(model), [f.jpeg for f in frames], threads_ours=None)
    print("per-stage split measured in-process on the same frames (p50 ms):")
    for key, s in split.items():
        print(f"  {key}: base64 {s['base64']:.3f} | decode {s['decode']:.3f} | preprocess {s['preprocess']:.3f} | "
              f"inference {s['inference']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rounds": results, "medians": med, "ratio_p50": ratio,
                                               "ratio_p50_vs_1thread": ratio1, "handler": handler,
                                               "stages_offline": split}, indent=2) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
