"""The built-in simulator's client against a scripted Socket.IO server (python-socketio 4 +
eventlet in a subprocess, the stack the Unity client works with): what it does on `manual`
replies and on a `steer` whose values are JSON numbers (Unity's handler throws: that chain stalls)."""
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from drive_server.sim.session import drive_session

SERVER = textwrap.dedent('''
    import json, sys
    import eventlet, eventlet.wsgi, socketio
    mode = sys.argv[1]
    sio = socketio.Server(async_mode="eventlet")
    app = socketio.WSGIApp(sio)
    seen = []
    @sio.on("telemetry")
    def telemetry(sid, data):
        seen.append(data)
        n = len(seen)
        if n == 1:
            # what the client sent first: field types and values, for the test
            print("FIRST " + json.dumps({k: (type(v).__name__, v if k != "image" else len(v))
                                         for k, v in data.items()}), flush=True)
        if mode == "manual":
            sio.emit("manual", {}, room=sid)
        elif mode == "numbers" and n > 4:
            sio.emit("steer", {"steering_angle": 0.1, "throttle": 0.2}, room=sid)   # numbers: bad
        else:
            sio.emit("steer", {"steering_angle": "0.400000", "throttle": "1.000000"}, room=sid)
    sock = eventlet.listen(("127.0.0.1", 0))
    print("PORT %d" % sock.getsockname()[1], flush=True)
    eventlet.wsgi.server(sock, app, log_output=False)
''')


@pytest.fixture
def scripted_server(tmp_path):
    procs = []

    def start(mode: str):
        script = tmp_path / "server.py"
        script.write_text(SERVER)
        out = open(tmp_path / f"{mode}.log", "w+")
        proc = subprocess.Popen([sys.executable, str(script), mode], stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        procs.append((proc, out))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            text = Path(out.name).read_text()
            if "PORT " in text:
                return int(text.split("PORT ")[1].split()[0]), Path(out.name)
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError("scripted server did not start: " + Path(out.name).read_text()[-2000:])

    yield start
    for proc, out in procs:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        out.close()


def _first_telemetry(log: Path) -> dict:
    for line in log.read_text().splitlines():
        if line.startswith("FIRST "):
            return json.loads(line[6:])
    raise AssertionError("the server saw no telemetry")


def test_steer_drives_and_telemetry_is_unity_strings(scripted_server):
    port, log = scripted_server("steer")
    r = drive_session("127.0.0.1", port, duration_s=2.0, reply_timeout_s=5.0)
    assert r["end_reason"] in ("duration", "off_track") and r["replies"] >= 30
    # steering 0.4 (= 10 degrees right) and full throttle were applied
    assert r["mean_speed_mph"] > 2.0 and r["distance_m"] > 2.0
    first = _first_telemetry(log)
    assert set(first) == {"steering_angle", "throttle", "speed", "image"}
    assert all(t == "str" for t, _ in first.values())
    assert first["speed"][1] == "0.0000" and first["image"][1] > 2000


def test_manual_keeps_the_chains_going_without_driving(scripted_server):
    port, _ = scripted_server("manual")
    r = drive_session("127.0.0.1", port, duration_s=1.0, reply_timeout_s=5.0)
    assert r["end_reason"] == "duration" and r["replies"] == 20
    assert r["distance_m"] == 0.0 and r["mean_speed_mph"] == 0.0


def test_numbers_instead_of_strings_stall_the_chains(scripted_server):
    port, _ = scripted_server("numbers")
    t0 = time.monotonic()
    r = drive_session("127.0.0.1", port, duration_s=30.0, reply_timeout_s=2.0)
    # four good replies, then both chains die on a numeric steer, as in Unity
    assert r["end_reason"] == "stalled" and r["replies"] == 6
    assert r["run_time_s"] == pytest.approx(4 * 0.05, abs=0.011)
    assert time.monotonic() - t0 < 20
