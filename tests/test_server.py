"""The drive server as a real process, driven by a client that behaves like the Unity simulator
(raw WebSocket, no CONNECT packet, string fields, real 320x160 JPEGs)."""
from __future__ import annotations

import json
import socket
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
import websocket

from drive_server import protocol
from drive_server.runlog import CSV_COLUMNS, read_rows
from drive_server.simclient import SimulatorClient

from conftest import wait_for


@pytest.fixture(autouse=True)
def server_survives(server):
    """After every test of this module, on its own: the server is up and never printed a traceback."""
    yield
    assert server.alive(), server.stderr_text()[-2000:]
    assert "Traceback" not in server.stderr_text(), server.stderr_text()[-2000:]

TOL = 1e-5   # reply strings carry 6 decimals; ONNX Runtime vs torch differ by ~1e-7


def fields_for(jpeg: bytes, speed_mph: float = 5.0, steering_deg: float = 0.0, throttle: float = 0.2,
               decimal_comma: bool = False) -> dict[str, str]:
    return protocol.format_telemetry(steering_deg, throttle, speed_mph, jpeg, decimal_comma=decimal_comma)


def run_dir_of(server, before: set) -> "Path":  # noqa: F821
    new = wait_for(lambda: [d for d in server.run_dirs() if d not in before], what="a new run folder")
    assert len(new) == 1, new
    return new[0]


def summary_of(run_dir):
    path = run_dir / "summary.json"
    wait_for(path.exists, what=f"{path}")
    return json.loads(path.read_text())


def test_replays_fixture_frames_like_the_simulator(server, fixture_frames, offline_predictions):
    before = set(server.run_dirs())
    sim = SimulatorClient(server.host, server.port, timeout_s=10)
    # The Unity client's two `open` handlers: one telemetry as soon as the WebSocket is up
    # (before the engine OPEN packet is read), one after it. Two chains in flight.
    sim.connect(early_telemetry=fields_for(fixture_frames[0], speed_mph=0.0))
    assert sim.sid and sim.open_packet["pingInterval"] > 0
    sim.send_telemetry(fields_for(fixture_frames[1], speed_mph=0.0))
    replies = [sim.receive_command(), sim.receive_command()]
    sent_speeds = [0.0, 0.0]
    for i, jpeg in enumerate(fixture_frames[2:], start=2):
        speed = round(0.25 * i, 4)
        sim.send_telemetry(fields_for(jpeg, speed_mph=speed, steering_deg=-3.5))
        replies.append(sim.receive_command())
        sent_speeds.append(speed)
    sim.close()

    assert len(replies) == len(fixture_frames)
    for i, (event, data) in enumerate(replies):
        assert event == "steer"
        assert isinstance(data["steering_angle"], str) and isinstance(data["throttle"], str)
        steering, throttle = protocol.parse_steer(data)
        assert steering == pytest.approx(offline_predictions[i], abs=TOL), f"frame {i}"
        assert -1.0 <= throttle <= 1.0
    # well below the 10 mph target the controller accelerates
    assert protocol.parse_steer(replies[-1][1])[1] > 0

    run_dir = run_dir_of(server, before)
    summary = summary_of(run_dir)
    assert summary["frames"] == len(fixture_frames) and summary["errors"] == 0
    assert summary["end_reason"] == "disconnected"
    for key in ("duration_s", "distance_m", "mean_speed_mph", "run_time_s", "latency_ms"):
        assert key in summary
    assert summary["latency_ms"]["p50"] > 0 and summary["distance_m"] > 0
    text = (run_dir / "telemetry.csv").read_text()
    assert text.splitlines()[0] == ",".join(CSV_COLUMNS)
    rows = read_rows(run_dir)
    assert len(rows) == len(fixture_frames)
    for i, row in enumerate(rows):
        assert float(row["predicted_steering"]) == pytest.approx(offline_predictions[i], abs=1e-6)
        assert float(row["sent_steering"]) == pytest.approx(protocol.parse_steer(replies[i][1])[0], abs=1e-6)
        assert float(row["sent_throttle"]) == pytest.approx(protocol.parse_steer(replies[i][1])[1], abs=1e-6)
        assert float(row["speed_mph"]) == pytest.approx(sent_speeds[i])
        assert row["event"] == "steer" and row["error"] == ""
        assert float(row["latency_ms"]) > 0


def _jpeg(width: int, height: int) -> bytes:
    img = np.full((height, width, 3), 128, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def malformed_cases(jpeg: bytes):
    good = fields_for(jpeg)
    b64 = good["image"]
    return {
        "bad base64": protocol.encode_event("telemetry", {**good, "image": "@@not base64@@"}),
        "broken jpeg": protocol.encode_event("telemetry", {**good, "image": b64[: len(b64) // 3]}),
        "not an image": protocol.encode_event("telemetry", {**good, "image": "aGVsbG8gd29ybGQ="}),
        "wrong size": protocol.encode_event("telemetry", fields_for(_jpeg(640, 480))),
        "missing field": protocol.encode_event("telemetry", {k: v for k, v in good.items() if k != "speed"}),
        "non-numeric": protocol.encode_event("telemetry", {**good, "throttle": "fast"}),
        "NaN": protocol.encode_event("telemetry", {**good, "speed": "NaN"}),
        "infinite": protocol.encode_event("telemetry", {**good, "steering_angle": "Infinity"}),
        "number not string": protocol.encode_event("telemetry", {**good, "speed": None}),
        "string payload": '42["telemetry","hello"]',
        "list payload": '42["telemetry",[1,2,3]]',
        "number payload": '42["telemetry",5]',
        "no payload": '42["telemetry"]',
        "two payloads": '42["telemetry",{},{}]',
        "broken json": '42["telemetry",{"speed":',
        "empty image": protocol.encode_event("telemetry", {**good, "image": ""}),
    }


def test_every_malformed_telemetry_gets_a_safe_reply(server, fixture_frames, offline_predictions):
    cases = malformed_cases(fixture_frames[0])
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        for name, raw in cases.items():
            sim.send_raw(raw)
            event, data = sim.receive_command()
            assert event == "steer", name
            steering, throttle = protocol.parse_steer(data)
            assert steering == 0.0, name           # straight wheel
            assert throttle <= 0.0, name           # coast or brake
        # empty telemetry (keyboard driving) -> manual
        sim.send_telemetry({})
        assert sim.receive_command() == ("manual", {})
        # and the same connection still drives
        sim.send_telemetry(fields_for(fixture_frames[3]))
        event, data = sim.receive_command()
        assert event == "steer"
        assert protocol.parse_steer(data)[0] == pytest.approx(offline_predictions[3], abs=TOL)
    assert server.alive()
    status = json.loads(urllib.request.urlopen(f"http://{server.host}:{server.port}/status", timeout=5).read())
    assert status["errors_total"] >= len(cases)
    assert status["manual_replies"] >= 1
    assert "unusable frame" in server.stderr_text() or "unparseable" in server.stderr_text()


def test_broken_frames_are_logged_with_their_reason(server, fixture_frames):
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        sim.send_raw(malformed_cases(fixture_frames[0])["NaN"])
        sim.receive_command()
        sim.send_telemetry({})
        sim.receive_command()
    run_dir = run_dir_of(server, before)
    rows = wait_for(lambda: len(read_rows(run_dir)) == 2 and read_rows(run_dir), what="2 rows")
    assert "not a finite number" in rows[0]["error"] and rows[0]["sent_steering"] == "0.0"
    assert rows[1]["event"] == "manual"


def test_decimal_comma_telemetry_is_parsed_and_answered_in_kind(server, fixture_frames, offline_predictions):
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        sim.send_telemetry(fields_for(fixture_frames[5], speed_mph=12.3456, steering_deg=-2.5,
                                      decimal_comma=True))
        event, data = sim.receive_command()
    assert event == "steer"
    assert "," in data["steering_angle"] and "." not in data["steering_angle"]  # de-DE float.Parse reads it
    steering, throttle = protocol.parse_steer(data)
    assert steering == pytest.approx(offline_predictions[5], abs=TOL)
    run_dir = run_dir_of(server, before)
    row = wait_for(lambda: read_rows(run_dir), what="a row")[0]
    assert float(row["speed_mph"]) == pytest.approx(12.3456)
    assert float(row["telemetry_steering_deg"]) == pytest.approx(-2.5)


def _listen_until(sim, done, timeout_s: float = 20.0) -> None:
    """Receive (answering and counting engine packets) until done() or the timeout; no event may arrive."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, (sim.pings_sent, sim.pongs_received)
        with pytest.raises(TimeoutError):
            sim.receive_command(timeout_s=0.1)       # PONGs are counted and skipped, no event


def test_engine_pings_are_answered(server):
    with SimulatorClient(server.host, server.port, timeout_s=5) as sim:
        # connect() sent one PING already; send another: every PING gets exactly one PONG
        sim.send_ping()
        _listen_until(sim, lambda: sim.pongs_received >= 2)
        assert (sim.pings_sent, sim.pongs_received) == (2, 2)
        # and it keeps pinging like the Unity client's ping thread (every 25 s; faster here), or
        # engineio 3 would drop the session after 30 s without a ping
        sim.ping_interval_s = 0.05
        _listen_until(sim, lambda: sim.pings_sent >= 6)
        sim.ping_interval_s = 60.0
        _listen_until(sim, lambda: sim.pongs_received >= sim.pings_sent)
        assert sim.pongs_received == sim.pings_sent >= 6


def test_reply_goes_only_to_the_asking_client(server, fixture_frames):
    with SimulatorClient(server.host, server.port, timeout_s=5) as a, \
            SimulatorClient(server.host, server.port, timeout_s=5) as b:
        a.send_telemetry(fields_for(fixture_frames[0]))
        assert a.receive_command()[0] == "steer"
        with pytest.raises(TimeoutError):
            b.receive_command(timeout_s=0.7)
        b.send_telemetry({})
        assert b.receive_command() == ("manual", {})
        with pytest.raises(TimeoutError):
            a.receive_command(timeout_s=0.3)


def test_oversize_message_is_refused_and_server_lives_on(server, fixture_frames):
    sim = SimulatorClient(server.host, server.port, timeout_s=10).connect()
    huge = fields_for(fixture_frames[0])
    huge["image"] = huge["image"] * 60          # ~1.7 MB > 1 MiB cap
    sim.send_telemetry(huge)
    with pytest.raises(ConnectionError):
        sim.receive_command(timeout_s=10)
    sim.close()
    # the same cap holds for a message split into fragments that are each below it
    ws = websocket.create_connection(f"ws://{server.host}:{server.port}/socket.io/?EIO=4&transport=websocket",
                                     timeout=10, suppress_origin=True)
    ws.recv()  # OPEN
    chunk = "x" * (300 * 1024)
    ws.send_frame(websocket.ABNF.create_frame('42["telemetry",{"image":"' + chunk, websocket.ABNF.OPCODE_TEXT, 0))
    closed = False
    try:
        for _ in range(5):
            ws.send_frame(websocket.ABNF.create_frame(chunk, websocket.ABNF.OPCODE_CONT, 0))
        while True:
            opcode, _ = ws.recv_data()
            if opcode == websocket.ABNF.OPCODE_CLOSE:
                closed = True
                break
    except websocket.WebSocketTimeoutException:
        pytest.fail("the server did not refuse a fragmented 1.8 MB message")
    except (websocket.WebSocketConnectionClosedException, OSError):
        closed = True
    assert closed
    ws.close()
    assert server.alive()
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        sim.send_telemetry(fields_for(fixture_frames[0]))
        assert sim.receive_command()[0] == "steer"


def test_cross_origin_browser_connections_are_refused(server):
    url = f"ws://{server.host}:{server.port}/socket.io/?EIO=4&transport=websocket"
    with pytest.raises(websocket.WebSocketBadStatusException) as err:
        websocket.create_connection(url, timeout=5, origin="http://evil.example")
    assert err.value.status_code == 403
    # DNS rebinding: a page of evil.example resolved to 127.0.0.1 sends Host: evil.example
    with pytest.raises(websocket.WebSocketBadStatusException):
        websocket.create_connection(url, timeout=5, host="evil.example:80", origin="http://evil.example")
    req = urllib.request.Request(f"http://{server.host}:{server.port}/status",
                                 headers={"Origin": "http://evil.example"})
    with pytest.raises(urllib.error.HTTPError) as http_err:
        urllib.request.urlopen(req, timeout=5)
    assert http_err.value.code == 403
    # a page served by this machine itself is fine
    ws = websocket.create_connection(url, timeout=5, origin=f"http://localhost:{server.port}")
    assert ws.recv().startswith("0")
    ws.close()


def test_status_pages_show_live_counters(server, fixture_frames):
    with SimulatorClient(server.host, server.port, timeout_s=5) as sim:
        sim.send_telemetry(fields_for(fixture_frames[0]))
        sim.receive_command()
        status = json.loads(urllib.request.urlopen(f"http://{server.host}:{server.port}/status", timeout=5).read())
        assert status["status"] == "up" and status["connected_clients"] >= 1
    assert status["telemetry_total"] >= 1 and status["arch"] == "laksnet"
    assert status["listening"] == f"127.0.0.1:{server.port}"
    page = urllib.request.urlopen(f"http://{server.host}:{server.port}/", timeout=5).read().decode()
    assert "<html" in page and "telemetry_total" in page


def test_default_bind_is_loopback(server):
    from drive_server.cli import build_parser

    assert build_parser().parse_args(["--model", "x.pt"]).host == "127.0.0.1"
    assert server.host == "127.0.0.1"
    # Not reachable through another address of this machine (when it has one).
    try:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.connect(("192.0.2.1", 9))          # no packet is sent; picks the outgoing interface
        lan_ip = s.getsockname()[0]
        s.close()
    except OSError:
        lan_ip = None
    if lan_ip and not lan_ip.startswith("127."):
        with pytest.raises(OSError):
            socket.create_connection((lan_ip, server.port), timeout=2).close()


@pytest.mark.parametrize("raw", ["", "9", "4", "42", "4x", "41", "2probe", "40/nope,"])
def test_odd_engine_packets_do_not_stop_the_chain(server, raw):
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        sim.send_raw(raw)
        sim.send_telemetry({})
        assert sim.receive_command() == ("manual", {})
    assert server.alive()


def test_the_frame_count_has_one_home_status_run_log_and_summary_agree(server, fixture_frames):
    """A connection's frames are counted once (its RunStats): /status shows that count live, the
    run log numbers its rows by it and summary.json reports it; after a replay of real frames
    mixed with empty and broken telemetries the three agree, frame by frame."""
    before = set(server.run_dirs())
    sent = errors = 0
    with SimulatorClient(server.host, server.port, timeout_s=10) as sim:
        for k, jpeg in enumerate(fixture_frames):
            sim.send_telemetry(fields_for(jpeg))
            sent += 1
            if k % 7 == 3:
                sim.receive_command()
                sim.send_telemetry({})                       # keyboard driving: a manual reply
                sent += 1
            if k % 11 == 5:
                sim.receive_command()
                sim.send_raw(malformed_cases(jpeg)["NaN"])   # a safe reply, an error row
                sent += 1
                errors += 1
            sim.receive_command()
        status = json.loads(urllib.request.urlopen(f"http://{server.host}:{server.port}/status", timeout=5).read())
        mine = [c for c in status["connections"] if c["sid"] == sim.sid]
        assert len(mine) == 1, status["connections"]
        assert (mine[0]["frames"], mine[0]["errors"]) == (sent, errors)
        assert mine[0]["run_dir"] in status["active_runs"]
    run_dir = run_dir_of(server, before)
    assert str(run_dir) == mine[0]["run_dir"]
    summary = summary_of(run_dir)
    rows = read_rows(run_dir)
    assert summary["frames"] == len(rows) == sent and summary["errors"] == errors
    assert [int(r["frame"]) for r in rows] == list(range(1, sent + 1))
    assert sum(1 for r in rows if r["error"]) == errors and sum(1 for r in rows if r["event"] == "manual") > 0
