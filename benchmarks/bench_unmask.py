"""WebSocket unmasking of one client frame: eventlet's per-byte _apply_mask vs drive_server.transport's
whole-buffer XOR, side by side in one run, on a real telemetry message (base64 JPEG inside the
Socket.IO packet, as the simulator sends it). Prints medians and the ratio.

    .venv/bin/python benchmarks/bench_unmask.py [--repeats 200]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drive_server.protocol import encode_event, format_telemetry  # noqa: E402
from drive_server.transport import eventlet_apply_mask as original_apply_mask, fast_apply_mask  # noqa: E402


def median_ms(fn, payload: bytes, mask: bytes, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(payload, mask, len(payload))
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    jpeg = max((REPO / "tests" / "fixtures" / "lake_a_40" / "IMG").glob("center_*.jpg"),
               key=lambda p: p.stat().st_size).read_bytes()
    payload = encode_event("telemetry", format_telemetry(1.5, 0.3, 9.9, jpeg)).encode()
    mask = os.urandom(4)
    assert fast_apply_mask(payload, mask, len(payload)) == original_apply_mask(payload, mask, len(payload))
    slow = median_ms(original_apply_mask, payload, mask, max(10, args.repeats // 10))
    fast = median_ms(fast_apply_mask, payload, mask, args.repeats)
    print(f"message {len(payload) / 1024:.1f} KiB: eventlet per-byte {slow:.3f} ms, "
          f"whole-buffer {fast * 1e3:.1f} us, ratio {slow / fast:.0f}x (medians)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
