"""Round trip per frame: our drive server vs a Udacity-style drive.py, side by side in one run.

    nice python benchmarks/bench_roundtrip.py [--model checkpoints/laksnet.pt] [--frames 500] [--rounds 3]
    nice python benchmarks/bench_roundtrip.py --dashboard [--watcher page|browser] [--rounds 6] [--before [LABEL=]DIR ...]

Every server runs as its own process on an ephemeral loopback port; a simulator-like client
(drive_server.simclient: raw WebSocket, no CONNECT, N4 strings, real 320x160 JPEGs from
tests/fixtures) sends one frame, waits for the reply, sends the next. The servers take turns,
round after round, so that load from other programs hits them alike; the numbers quoted are the
medians over rounds. Also prints the per-stage split (transport / decode / preprocess /
inference): for our server from its own run log, for the baseline measured in this process on
the same frames with the baseline's code path.

--dashboard measures what the live dashboard costs the control loop instead: one server of ours,
rounds with the page closed and open in turn (ABBA order, so drift hits both alike); with
--before DIR also another checkout's server (repeat it, LABEL=DIR naming each, for several), its rounds
interleaved with ours in the same run. "Open" is
a watcher doing what the page does (--watcher page, the default: a separate process that polls
/dashboard.json every 100 ms after each answer, adding ?pictures=SEQ at most once per
PICTURE_MS and getting the pictures of a newer frame in that answer, like dashboard.js) or the page itself in headless Chromium (--watcher browser, which also
puts the browser's own CPU use on the machine).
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
sys.path[:0] = [str(REPO), str(REPO / "tests")]   # tests/server_process.py starts the server

from server_process import start_process  # noqa: E402
from drive_server.replay import load_frames, replay  # noqa: E402
from drive_server.stats import STAGES  # noqa: E402

FIXTURES = REPO / "tests" / "fixtures"
OURS = "ours (fast unmask + ONNX Runtime)"
BEFORE = "ours before (--before checkout)"


def stage_split_offline(model_path: str, jpegs: list[bytes], threads_ours: int | None, repeats: int = 3) -> dict:
    """Median ms per stage, both pipelines, in this process (no transport)."""
    import torch
    from PIL import Image

    from models.core.pilot import Pilot

    b64 = [base64.b64encode(j).decode() for j in jpegs]
    pilot = Pilot(model_path, device="cpu", runtime="onnx", threads=threads_ours)
    out: dict[str, dict[str, float]] = {"ours_onnx": {}, "baseline": {}}
    t = {k: [] for k in ("base64", *STAGES)}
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
    from models.core.checkpoint import load_checkpoint
    ckpt = load_checkpoint(model_path)
    base.model, base.spec = ckpt.model, ckpt.preprocess
    torch.set_num_threads(os.cpu_count() or 1)
    t = {k: [] for k in ("base64", *STAGES)}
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


def watch_like_the_page(base_url: str, watching, stop, counts) -> None:
    """What dashboard.js does, in a separate process, while `watching` is set: poll the numbers
    every POLL_MS after each answer and, at most once per PICTURE_MS, say which frame's pictures
    it has (that answer then carries the pictures of a newer frame). counts: [polls, picture pairs]."""
    import http.client
    from urllib.parse import urlsplit

    from drive_server.dashboard import PICTURE_MS, POLL_MS

    u = urlsplit(base_url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)   # keep-alive, as a browser

    def fetch(path: str) -> bytes:
        conn.request("GET", path)
        resp = conn.getresponse()
        return resp.read()

    shown, asked_at = None, -1e9
    while not stop.is_set():
        if not watching.wait(0.05):
            continue
        t0 = time.perf_counter()
        query = ""
        if t0 - asked_at >= PICTURE_MS / 1e3:       # pictures at most once per PICTURE_MS, like the page
            asked_at, query = t0, f"?pictures={shown or 'none'}"
        pictures = json.loads(fetch(f"/dashboard.json{query}")).get("pictures")
        counts[0] += 1
        if pictures:
            counts[1] += 1
            shown = pictures["seq"]
        time.sleep(max(0.0, POLL_MS / 1e3 - (time.perf_counter() - t0)))
    conn.close()


def _browser():
    """Headless Chromium over its DevTools protocol (tests/chromium_cdp.py): only `chromium` needed."""
    from chromium_cdp import BrowserError, Chromium
    try:
        return Chromium(width=1400, height=1000)
    except BrowserError as exc:
        raise SystemExit(f"--watcher browser: {exc}") from None


def cpu_s(pid: int) -> float | None:
    """CPU time (user + system, all threads) of a process so far, from /proc (Linux)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tree_cpu_s(pid: int) -> float:
    """CPU time of a process and all its descendants still alive (a browser's renderer, GPU and
    utility processes), from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += cpu_s(p) or 0.0
        todo += children.get(p, [])
    return total


def _checkouts(values) -> dict[str, Path]:
    """--before values (DIR or LABEL=DIR) as {label: directory}; unlabelled: before, before2, ..."""
    out = {}
    for i, value in enumerate(values or []):
        label, sep, folder = value.partition("=")
        if not sep:
            label, folder = ("before" if i == 0 else f"before{i + 1}"), value
        out[label] = Path(folder).resolve()
    return out


def dashboard_cost(args, model: Path, frames, tmp: Path, env: dict) -> int:
    """Round trip of our default server with the dashboard closed and open, same process; with
    --before, the same for another checkout's server, round after round in the same run."""
    import multiprocessing as mp
    import urllib.request

    versions = {"now": REPO, **_checkouts(args.before)}
    procs, urls = {}, {}
    ctx = mp.get_context("spawn")
    watchers = {}
    driver = None
    results: dict[tuple[str, str], list[dict]] = {}
    try:
        for name, cwd in versions.items():
            cmd = [sys.executable, "-m", "drive_server", "--model", str(model), "--port", "0", "--log-level",
                   "WARNING", "--log-dir", str(tmp / f"runs_dash_{name}")]
            procs[name] = start_process(cmd, env=env, timeout_s=120, cwd=cwd)
            urls[name] = f"http://127.0.0.1:{procs[name].port}"
            if args.watcher == "page":    # started once, before the rounds: its start-up is not timed
                watching, stop, counts = ctx.Event(), ctx.Event(), ctx.Array("l", 2)
                w = ctx.Process(target=watch_like_the_page, args=(urls[name], watching, stop, counts), daemon=True)
                w.start()
                watchers[name] = (w, watching, stop)
        if args.watcher == "browser":
            driver = _browser()

        def server_counts(name) -> dict:
            time.sleep(0.06)          # past the dashboard's answer cache: fresh counters
            return json.loads(urllib.request.urlopen(urls[name] + "/dashboard.json", timeout=10).read())["dashboard"]

        for rnd in range(args.rounds):
            order = ("page closed", "page open") if rnd % 2 == 0 else ("page open", "page closed")
            for name in versions:
                for mode in order:
                    results.setdefault((name, mode), []).append(
                        _dashboard_round(args, name, mode, procs[name], urls[name], frames, tmp, driver,
                                         watchers.get(name), server_counts))
                    r = results[(name, mode)][-1]
                    print(f"round {rnd + 1} {name:6s} {mode:12s} p50 {r['p50']:6.3f} ms  p90 {r['p90']:6.3f} ms  "
                          f"p99 {r['p99']:6.3f} ms  {r['fps']:4.0f} fps | server: handler p50 {r['handler_p50']:.3f} "
                          f"p99 {r['handler_p99']:.3f} ms, CPU {r['server_cpu_ms_per_frame']:.3f} ms/frame | page: "
                          f"{r['page_polls_per_s']:4.1f} polls/s, {r['model_inputs_per_s']:4.1f} pictures/s, "
                          f"browser CPU {r['browser_cpu_pct']:5.1f} % | load {os.getloadavg()[0]:.1f}", flush=True)
    finally:
        if driver is not None:
            driver.close()
        for w, _, stop in watchers.values():
            stop.set()
            w.join(timeout=10)
        for proc in procs.values():
            proc.stop(timeout_s=15)
    keys = ("p50", "p90", "p99", "fps", "handler_p50", "handler_p99", "server_cpu_ms_per_frame",
            "page_polls_per_s", "model_inputs_per_s", "browser_cpu_pct")
    med = {f"{name} {mode}": {k: statistics.median(r[k] for r in rs) for k in keys}
           for (name, mode), rs in results.items() if rs}
    print(f"\nmedians over {args.rounds} rounds of {args.frames} frames, watcher: {args.watcher}, "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print("| server, dashboard | round trip p50 ms | p90 ms | p99 ms | frames/s | server handler p50 / p99 ms | "
          "server CPU ms/frame | page polls/s | pictures/s | browser CPU % of a core |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for key, m in med.items():
        print(f"| {key} | {m['p50']:.3f} | {m['p90']:.3f} | {m['p99']:.3f} | {m['fps']:.0f} | "
              f"{m['handler_p50']:.3f} / {m['handler_p99']:.3f} | {m['server_cpu_ms_per_frame']:.3f} | "
              f"{m['page_polls_per_s']:.1f} | {m['model_inputs_per_s']:.1f} | {m['browser_cpu_pct']:.1f} |")
    ratios = {}
    for name in versions:
        closed, opened = med[f"{name} page closed"], med[f"{name} page open"]
        ratios[name] = {"p50": opened["p50"] / closed["p50"], "p99": opened["p99"] / closed["p99"]}
        print(f"{name}: round trip open/closed p50 {ratios[name]['p50']:.3f} (goal <= 1.1: "
              f"{'met' if ratios[name]['p50'] <= 1.1 else 'NOT met'}), p99 {ratios[name]['p99']:.3f} (goal <= 1.5: "
              f"{'met' if ratios[name]['p99'] <= 1.5 else 'NOT met'}); server CPU per frame open/closed "
              f"{opened['server_cpu_ms_per_frame'] / closed['server_cpu_ms_per_frame']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "watcher": args.watcher, "frames": args.frames, "load_average_end": os.getloadavg(),
            "rounds": {f"{n} {m}": rs for (n, m), rs in results.items()}, "medians": med,
            "ratios_open_closed": ratios, "p50_ratio_open_closed": ratios["now"]["p50"]}, indent=2) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _dashboard_round(args, name, mode, proc, base_url, frames, tmp, driver, watcher, server_counts) -> dict:
    """One timed round of `frames` against one server with its page closed or open."""
    if mode == "page open":
        before = server_counts(name)
        if driver is not None:
            driver.navigate(base_url + "/")
        else:
            watcher[1].set()
        deadline = time.monotonic() + 60      # the page is up and polling before the round
        while server_counts(name)["polls"] < before["polls"] + 5 and time.monotonic() < deadline:
            time.sleep(0.1)
    before = server_counts(name)
    runs_dir = tmp / f"runs_dash_{name}"
    runs_before = set(runs_dir.glob("*/"))
    cpu0 = cpu_s(proc.proc.pid)
    browser0 = tree_cpu_s(driver.proc.pid) if driver is not None else 0.0
    t0 = time.perf_counter()
    try:
        res = replay(frames, "127.0.0.1", proc.port, timeout_s=30,
                     loops=1 + args.frames // len(frames), warmup=args.warmup)
    finally:
        wall = time.perf_counter() - t0
        cpu1 = cpu_s(proc.proc.pid)
        browser1 = tree_cpu_s(driver.proc.pid) if driver is not None else 0.0
        after = server_counts(name)
        if mode == "page open":
            if driver is not None:
                driver.navigate("about:blank")
            else:
                watcher[1].clear()
            time.sleep(0.5)         # the last requests are answered before the next round
    rtt = np.asarray(res.round_trip_ms[:args.frames])
    # the server's own time per frame (telemetry in -> reply sent), from its run log
    run = None
    deadline = time.monotonic() + 10
    while run is None and time.monotonic() < deadline:
        new = [d for d in runs_dir.glob("*/") if d not in runs_before and (d / "summary.json").exists()]
        run = json.loads((new[0] / "summary.json").read_text()) if new else None
        time.sleep(0.05)
    handler = run["latency_ms"] if run else {"p50": float("nan"), "p99": float("nan")}
    cpu_ms = (cpu1 - cpu0) * 1e3 / res.replies if cpu0 is not None and cpu1 is not None else float("nan")
    polls = (after["polls"] - before["polls"] - 1) / wall
    renders = (after["renders"] - before["renders"]) / wall
    return {"p50": float(np.median(rtt)), "p90": float(np.percentile(rtt, 90)),
            "p99": float(np.percentile(rtt, 99)), "fps": res.replies / res.wall_s,
            "n": int(rtt.size), "handler_p50": handler["p50"],
            "handler_p99": handler["p99"], "server_cpu_ms_per_frame": cpu_ms,
            "page_polls_per_s": round(polls, 2), "model_inputs_per_s": round(renders, 2),
            "browser_cpu_pct": round(100 * (browser1 - browser0) / wall, 1), "load": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(REPO / "checkpoints" / "laksnet.pt"),
                    help="LaksNet checkpoint (a seeded untrained one is made when the file is missing)")
    ap.add_argument("--frames", type=int, default=500, help="timed frames per server per round")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None, help="write all numbers here")
    ap.add_argument("--no-torch-variant", action="store_true", help="skip our server with --runtime torch")
    ap.add_argument("--dashboard", action="store_true",
                    help="measure the live dashboard's cost: our server with the page closed vs open")
    ap.add_argument("--watcher", choices=("page", "browser"), default="page",
                    help="with --dashboard: who watches (page: a process doing the page's requests; "
                         "browser: the page in headless Chromium)")
    ap.add_argument("--before", action="append", default=None, metavar="[LABEL=]DIR",
                    help="also run the server of another checkout (e.g. `git worktree add DIR REV`), "
                         "as 'ours before', to compare two versions in the same run; with --dashboard it "
                         "may be repeated, LABEL naming each (default before, before2, ...)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_roundtrip_"))
    model = Path(args.model)
    if not model.is_file():
        import torch

        from models.core.checkpoint import save_checkpoint
        from models.core.registry import create_model, get_preprocess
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
    if args.dashboard:
        return dashboard_cost(args, model, frames, tmp, env)
    ours_cmd = [py, "-m", "drive_server", "--model", str(model), "--port", "0", "--log-level", "WARNING"]
    servers = {OURS: (ours_cmd + ["--log-dir", str(tmp / "runs_onnx")], 0.0)}
    cwd = {}
    if args.before:
        servers[BEFORE] = (ours_cmd + ["--log-dir", str(tmp / "runs_before")], 0.0)
        cwd[BEFORE] = next(iter(_checkouts(args.before[:1]).values()))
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
                               for k in STAGES}}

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
