"""What one dashboard update costs the browser, part by part: the request against the rendering.

    .venv/bin/python benchmarks/bench_dashboard_update.py [--seconds 20] [--variants NAME ...] [--json OUT]

One drive server of this checkout (tests/server_process.py), fed real frames (tests/fixtures/lake_a_40)
by the Unity-like client in a loop, and the dashboard in headless Chromium (tests/chromium_cdp.py).
For each variant, over --seconds: the browser's CPU time (all its processes, from /proc) per
/dashboard.json request, and the renderer main thread's time per request from the DevTools
Performance domain (Task: all of it; Script, Layout, RecalcStyle: parts of Task).

Variants: "page" (the dashboard as shipped), "page, pictures hidden" and "page, nothing shown"
(CSS added to the page: display:none on the pictures / the whole body), "request only" (a blank
page of the same origin fetching /dashboard.json at the page's rate and parsing it, nothing shown)
and "request only, with pictures" (the same, every answer with pictures). "page" minus "request
only" is what rendering an update costs.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "benchmarks")]

from bench_roundtrip import tree_cpu_s  # noqa: E402
from chromium_cdp import Chromium  # noqa: E402
from drive_server.dashboard import POLL_MS  # noqa: E402
from drive_server.replay import load_frames, replay  # noqa: E402
from server_process import server_env, start_process  # noqa: E402

CSS = {"page": "", "page, pictures hidden": "#camera,#input,#crop{display:none!important}",
       "page, nothing shown": "body{display:none!important}"}
REQUEST_ONLY = {"request only": "", "request only, with pictures": "?pictures=none"}
REQUESTS_JS = "performance.getEntriesByType('resource').filter(e => e.name.includes('/dashboard.json')).length"
METRICS = ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration")


def metrics(browser: Chromium) -> dict:
    return {m["name"]: m["value"] for m in browser.call("Performance.getMetrics")["metrics"]}


def measure(browser: Chromium, url: str, variant: str, seconds: float) -> dict:
    if variant in REQUEST_ONLY:
        browser.navigate(url + "/status")
        browser.evaluate(f"(() => {{ setInterval(() => fetch('/dashboard.json{REQUEST_ONLY[variant]}', "
                         f"{{cache: 'no-store'}}).then(r => r.json()), {POLL_MS}); return 1; }})()")
    else:
        browser.navigate(url + "/")
        if CSS[variant]:
            browser.evaluate(f"(() => {{ const s = document.createElement('style'); "
                             f"s.textContent = {json.dumps(CSS[variant])}; document.head.appendChild(s); return 1; }})()")
    time.sleep(3.0)                                   # past the page's start-up
    m0, n0, c0, t0 = metrics(browser), browser.evaluate(REQUESTS_JS), tree_cpu_s(browser.proc.pid), time.monotonic()
    time.sleep(seconds)
    m1, n1, c1, t1 = metrics(browser), browser.evaluate(REQUESTS_JS), tree_cpu_s(browser.proc.pid), time.monotonic()
    n = max(1, n1 - n0)
    out = {"variant": variant, "requests": n, "requests_per_s": n / (t1 - t0),
           "browser_cpu_ms_per_request": 1e3 * (c1 - c0) / n}
    out.update({f"main_thread_{k.removesuffix('Duration').lower()}_ms_per_request": 1e3 * (m1[k] - m0[k]) / n
                for k in METRICS if k in m1})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--variants", nargs="+", default=[*CSS, *REQUEST_ONLY], choices=[*CSS, *REQUEST_ONLY])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    frames = load_frames(REPO / "tests" / "fixtures" / "lake_a_40")
    logs = tempfile.mkdtemp(prefix="dash-update-")
    server = start_process([sys.executable, "-m", "drive_server", "--model", str(REPO / "checkpoints" / "laksnet.pt"),
                            "--port", "0", "--log-level", "WARNING", "--log-dir", logs], env=server_env(), timeout_s=120)
    url = f"http://127.0.0.1:{server.port}"
    stop = threading.Event()

    def feed():
        while not stop.is_set():
            try:
                replay(frames, "127.0.0.1", server.port, timeout_s=30, loops=5)
            except (OSError, TimeoutError, ConnectionError):
                if not stop.is_set():
                    raise
    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    browser = Chromium(width=1400, height=1000)
    rows = []
    try:
        browser.call("Performance.enable")
        for variant in args.variants:
            rows.append(measure(browser, url, variant, args.seconds))
            r = rows[-1]
            print(f"{variant:28s} {r['requests']:3d} requests ({r['requests_per_s']:.1f}/s): browser CPU "
                  f"{r['browser_cpu_ms_per_request']:5.1f} ms each; renderer main thread: task "
                  f"{r.get('main_thread_task_ms_per_request', float('nan')):5.2f}, script "
                  f"{r.get('main_thread_script_ms_per_request', float('nan')):4.2f}, layout "
                  f"{r.get('main_thread_layout_ms_per_request', float('nan')):4.2f}, style "
                  f"{r.get('main_thread_recalcstyle_ms_per_request', float('nan')):4.2f} ms", flush=True)
    finally:
        stop.set()
        browser.close()
        server.stop(timeout_s=15)
        feeder.join(timeout=10)
        shutil.rmtree(logs, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"poll_ms": POLL_MS, "seconds": args.seconds,
                                               "load_average_end": os.getloadavg(), "variants": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
