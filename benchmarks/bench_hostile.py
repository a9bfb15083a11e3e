"""A simulator's round trip while hostile connections run beside it (issue 10's load test).

    nice -n 10 .venv/bin/python benchmarks/bench_hostile.py --frames 1500 --hostile 50 --json out.json

Starts one drive server (a real process, 127.0.0.1, ephemeral port), then measures a
simulator-like client (drive_server.simclient, one chain, the fixture frames) twice on the same
server: alone, and with --hostile connections running in a separate process beside it. The
hostile connections take turns through these kinds (each paced, bounded in count and time,
loopback only):
  idle       TCP connections that never send a byte (reopened when the server closes them)
  slowloris  a request head dripped one byte per second
  squatter   a WebSocket that never sends a telemetry
  garbage    binary frames, engine packets nesting 10,000 deep, bad base64, binary 45 packets
  fragments  messages in 2,000 one-byte fragments
  broken     telemetries nesting 100,000 deep, speeds of 1.7e308, PNG bombs (16384x16384)
  polling    long-polling and JSONP requests, oversize POSTs
  headerwalk valid JPEGs whose frame header hides behind 600 KB of 0xFF fill bytes or 150,000
             empty comment segments (issue 18: 71 ms each in the old header walk)
  bodydrip   POST /status with Content-Length: 100000, then one body byte per second
  slowreader a WebSocket that streams {} telemetries (~100/s) and never reads a reply (a small
             receive window), reconnecting when the server closes it
Prints p50/p90/p99/max of both phases and what the server refused (its log). --kinds picks some
(e.g. --kinds headerwalk: the simulator's p99 beside that kind alone).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import struct
import sys
import tempfile
import time
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]   # tests/server_process.py starts the server

HOST = "127.0.0.1"            # loopback only, never another address
KINDS = ("idle", "slowloris", "squatter", "garbage", "fragments", "broken", "polling",
         "headerwalk", "bodydrip", "slowreader")
WS_PATH = "/socket.io/?EIO=4&transport=websocket"


def _png_bomb(side: int = 16384) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack("!I", len(data)) + kind + data + struct.pack("!I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    raw = zlib.compress((b"\x00" * (1 + side // 8)) * side, 9)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack("!IIBBBBB", side, side, 1, 0, 0, 0, 0))
            + chunk(b"IDAT", raw) + chunk(b"IEND", b""))


def _ws(port: int):
    import websocket
    ws = websocket.create_connection(f"ws://{HOST}:{port}{WS_PATH}", timeout=10, suppress_origin=True,
                                     skip_utf8_validation=True)
    ws.recv()
    return ws


def _masked_text(text: bytes) -> bytes:
    """One masked WebSocket text frame (a client's)."""
    mask = b"\x01\x02\x03\x04"
    n = len(text)
    head = bytes([0x81, 0x80 | n]) if n < 126 else bytes([0x81, 0xFE]) + struct.pack("!H", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(text))


def _slow_reader(port: int) -> socket.socket:
    """A raw WebSocket with a 4 KiB receive buffer that will never read after the handshake."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(10)
    s.connect((HOST, port))
    s.sendall(b"GET " + WS_PATH.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
              b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
              b"Sec-WebSocket-Version: 13\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = s.recv(1)
        if not chunk:
            raise OSError("closed during the handshake")
        head += chunk
    s.settimeout(0.5)
    return s


def _hostile(kind: str, port: int, stop_at: float, period_s: float, jpeg: bytes) -> dict:
    """One hostile connection of `kind`, until stop_at; returns how often it acted."""
    import base64

    import websocket

    from drive_server import protocol
    done = {"kind": kind, "actions": 0, "reconnects": 0, "errors": 0}
    bomb_b64 = base64.b64encode(_png_bomb()).decode()
    good = protocol.format_telemetry(0.0, 0.0, 5.0, jpeg)
    frames = [websocket.ABNF.create_frame('42["x",{"y":"', websocket.ABNF.OPCODE_TEXT, 0)]
    frames += [websocket.ABNF.create_frame("y", websocket.ABNF.OPCODE_CONT, 0) for _ in range(2000)]
    frames.append(websocket.ABNF.create_frame('"}]', websocket.ABNF.OPCODE_CONT, 1))
    fragmented = b"".join(f.format() for f in frames)      # made once: the client's CPU is the server's too
    broken = ['42["telemetry",' + "[" * 100_000, protocol.encode_event("telemetry", {**good, "speed": "1.7e308"}),
              protocol.encode_event("telemetry", {**good, "image": bomb_b64})]
    garbage_deep = "4" + "[" * 10_000
    walks = []
    if kind == "headerwalk":     # valid JPEGs, slow headers; made once (the client's CPU is the server's too)
        for slow in (jpeg[:2] + b"\xff" * 600_000 + jpeg[2:], jpeg[:2] + b"\xff\xfe\x00\x02" * 150_000 + jpeg[2:]):
            walks.append(protocol.encode_event("telemetry", protocol.format_telemetry(0.0, 0.0, 5.0, slow)))
    unread = _masked_text(protocol.encode_event("telemetry", {}).encode()) * 5     # 5 per period: ~100/s
    left = b""
    conn = None
    while time.monotonic() < stop_at:
        try:
            if kind == "idle":
                if conn is None:
                    conn = socket.create_connection((HOST, port), timeout=30)
                    done["reconnects"] += 1
                conn.settimeout(max(0.01, min(1.0, stop_at - time.monotonic())))
                try:
                    if conn.recv(1) == b"":
                        conn.close()
                        conn = None
                except socket.timeout:
                    pass
            elif kind == "slowloris":
                if conn is None:
                    conn = socket.create_connection((HOST, port), timeout=30)
                    left = b"GET /status HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"X-a: b\r\n" * 1000
                    done["reconnects"] += 1
                conn.sendall(left[:1])
                left = left[1:]
                done["actions"] += 1
                time.sleep(1.0)
            elif kind == "squatter":
                if conn is None:
                    conn = _ws(port)
                    done["reconnects"] += 1
                conn.send("2")                  # pings: stays up, never drives
                done["actions"] += 1
                time.sleep(1.0)
            elif kind == "garbage":
                if conn is None:
                    conn = _ws(port)
                    done["reconnects"] += 1
                step = done["actions"] % 4
                if step == 0:
                    conn.send_binary(b"\xff" * 256)
                elif step == 1:
                    conn.send(garbage_deep)
                elif step == 2:
                    conn.send("b4!!not base64!!")
                else:
                    conn.send('451-["telemetry",{"_placeholder":true,"num":0}]')
                done["actions"] += 1
                time.sleep(period_s)
            elif kind == "fragments":
                if conn is None:
                    conn = _ws(port)
                    done["reconnects"] += 1
                conn.sock.sendall(fragmented)
                done["actions"] += 1
                time.sleep(period_s * 4)
            elif kind == "broken":
                if conn is None:
                    conn = _ws(port)
                    done["reconnects"] += 1
                conn.send(broken[done["actions"] % 3])
                done["actions"] += 1
                time.sleep(period_s)
            elif kind == "headerwalk":
                if conn is None:
                    conn = _ws(port)
                    done["reconnects"] += 1
                conn.send(walks[done["actions"] % 2])
                conn.recv()                      # its (safe) reply
                done["actions"] += 1
                time.sleep(period_s)
            elif kind == "bodydrip":
                if conn is None:
                    conn = socket.create_connection((HOST, port), timeout=30)
                    conn.sendall(b"POST /status HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100000\r\n\r\n")
                    conn.settimeout(1.0)
                    done["reconnects"] += 1
                try:
                    conn.sendall(b"x")
                    done["actions"] += 1
                    if conn.recv(4096) == b"":      # answered and closed (it used to be drained)
                        conn.close()
                        conn = None
                except socket.timeout:
                    pass
                time.sleep(1.0)
            elif kind == "slowreader":
                if conn is None:
                    conn = _slow_reader(port)
                    done["reconnects"] += 1
                try:
                    conn.sendall(unread)
                    done["actions"] += 5
                except socket.timeout:
                    pass                         # the server stopped reading us: it is waiting to write
                time.sleep(period_s)
            elif kind == "polling":
                s = socket.create_connection((HOST, port), timeout=10)
                body = b"x" * 200_000
                req = [b"GET /socket.io/?EIO=3&transport=polling&j=0 HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
                       b"POST /socket.io/?EIO=3&transport=polling&sid=x HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                       b"Content-Length: %d\r\n\r\n" % len(body) + body][done["actions"] % 2]
                s.sendall(req)
                s.recv(4096)
                s.close()
                done["actions"] += 1
                time.sleep(period_s)
        except (OSError, websocket.WebSocketException):
            done["errors"] += 1
            try:
                if conn is not None:
                    conn.close()
            except Exception:  # noqa: BLE001
                pass
            conn = None
            time.sleep(0.2)
    if conn is not None:
        try:
            conn.close()
        except Exception:  # noqa: BLE001
            pass
    return done


def _hostile_process(port: int, n: int, duration_s: float, period_s: float, jpeg: bytes, out,
                     kinds: tuple = KINDS) -> None:
    import os
    import threading
    # The attacker's own CPU is not what is measured: on a small machine it would simply take the
    # cores from the server. Its process runs at the lowest priority; the server's handling of
    # what it sends stays in the server's process and in the numbers.
    os.nice(19)
    stop_at = time.monotonic() + duration_s
    results = [None] * n

    def run(i):
        results[i] = _hostile(kinds[i % len(kinds)], port, stop_at, period_s, jpeg)

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(duration_s + 30)
    out.put([r for r in results if r])


def header_walk_ms(jpeg: bytes, repeats: int = 30) -> dict:
    """Median time of models.core.preprocess.check_jpeg_header (in this process) on the headerwalk
    client's two JPEGs: the server-side cost of one such frame before any decoding."""
    import statistics

    from models.core.preprocess import ImageDecodeError, check_jpeg_header
    out = {}
    for name, data in (("fill_600kb", jpeg[:2] + b"\xff" * 600_000 + jpeg[2:]),
                       ("comments_150000", jpeg[:2] + b"\xff\xfe\x00\x02" * 150_000 + jpeg[2:])):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            try:
                check_jpeg_header(data)
            except ImageDecodeError:
                pass
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = round(statistics.median(times), 4)
    return out


def _measure(port: int, frames: list[bytes], n: int, warmup: int = 30) -> list[float]:
    from drive_server import protocol
    from drive_server.simclient import SimulatorClient
    times = []
    with SimulatorClient(HOST, port, timeout_s=30) as sim:
        for i in range(n + warmup):
            jpeg = frames[i % len(frames)]
            t0 = time.perf_counter()
            sim.send_telemetry(protocol.format_telemetry(0.0, 0.1, 9.5, jpeg))
            event, _ = sim.receive_command()
            dt = (time.perf_counter() - t0) * 1e3
            if event != "steer":
                raise RuntimeError(f"unexpected reply {event}")
            if i >= warmup:
                times.append(dt)
    return times


def _pct(values: list[float]) -> dict:
    import numpy as np
    a = np.asarray(values)
    return {"n": len(values), "p50": round(float(np.percentile(a, 50)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="checkpoint (default: a seeded untrained LaksNet)")
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--hostile", type=int, default=50)
    p.add_argument("--period-s", type=float, default=0.05, help="pause between a hostile connection's packets")
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated hostile kinds (default: all)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.hostile > 200:
        p.error("--hostile: at most 200")

    from server_process import start_drive_server
    from models.recordings.drivelog import read_recording

    tmp = Path(tempfile.mkdtemp(prefix="bench-hostile-"))
    model = args.model
    if model is None:
        from conftest import make_checkpoint
        model = make_checkpoint(tmp / "laksnet-seed0.pt")
    frames = [row.center.read_bytes() for row in read_recording(REPO / "tests" / "fixtures" / "lake_a_40").rows]
    sp = start_drive_server(model, tmp / "runs", log_level="WARNING")
    assert sp.host == HOST
    try:
        alone = _measure(sp.port, frames, args.frames)
        # the hostile process needs about as long as the measured phase takes: estimate from phase 1
        duration_s = max(20.0, 3.0 * sum(alone) / 1e3 + 15.0)
        q = mp.get_context("spawn").Queue()
        proc = mp.get_context("spawn").Process(target=_hostile_process,
                                               args=(sp.port, args.hostile, duration_s, args.period_s, frames[0], q,
                                                     tuple(args.kinds.split(","))))
        proc.start()
        time.sleep(3.0)                         # let them all connect and start
        beside = _measure(sp.port, frames, args.frames)
        hostile = q.get(timeout=duration_s + 60)
        proc.join(30)
        alive = sp.alive()
    finally:
        sp.stop()
    log = sp.stderr_text()
    server_side = []          # the server's own handler latency (run log) of the two measured runs
    for run in sorted((tmp / "runs").iterdir()):
        summary_path = run / "summary.json"
        if summary_path.exists():
            summary = json.loads(summary_path.read_text())
            if summary.get("steer_frames", 0) >= args.frames:     # the simulator's runs (not a slow reader's {})
                server_side.append(summary["latency_ms"])
    res = {"frames": args.frames, "hostile": args.hostile, "alone": _pct(alone), "with_hostile": _pct(beside),
           "server_handler_ms": server_side, "header_walk_ms_median": header_walk_ms(frames[0]), "server_alive": alive, "traceback_in_log": "Traceback" in log,
           "hostile_actions": {k: sum(h["actions"] for h in hostile if h["kind"] == k) for k in KINDS},
           "hostile_reconnects": {k: sum(h["reconnects"] for h in hostile if h["kind"] == k) for k in KINDS}}
    if res["traceback_in_log"]:
        i = log.index("Traceback")
        res["first_traceback"] = log[max(0, i - 300):i + 3000]
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, allow_nan=False) + "\n")
    return 0 if alive and res["with_hostile"]["p99"] < 10.0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
