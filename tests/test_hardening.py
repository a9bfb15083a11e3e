"""Issue 10 on the wire: no client, packet or image can stall, poison or fool the drive server.

Each test sends what a hostile or broken client would (raw WebSocket frames or raw TCP where
the simulator client cannot), then checks the server's behaviour: the reply, the run log row,
the connection that lives on. Counts and contents only, never timings: the machine is loaded.
"""
from __future__ import annotations

import json
import socket
import struct
import time
import urllib.request
import zlib

import cv2
import numpy as np
import pytest
import websocket

from drive_server import protocol
from drive_server.runlog import read_rows
from drive_server.simclient import SimulatorClient

from conftest import wait_for

WS_PATH = "/socket.io/?EIO=4&transport=websocket"


@pytest.fixture(autouse=True)
def server_survives(server):
    yield
    assert server.alive(), server.stderr_text()[-2000:]
    assert "Traceback" not in server.stderr_text(), server.stderr_text()[-2000:]


def fields_for(jpeg: bytes, speed_mph: float = 5.0) -> dict[str, str]:
    return protocol.format_telemetry(0.0, 0.2, speed_mph, jpeg)


def new_run(server, before: set):
    new = wait_for(lambda: [d for d in server.run_dirs() if d not in before], what="a new run folder")
    assert len(new) == 1, new
    return new[0]


def rows_of(run_dir, n: int):
    return wait_for(lambda: len(read_rows(run_dir)) >= n and read_rows(run_dir), what=f"{n} rows")


def status(server) -> dict:
    return json.loads(urllib.request.urlopen(f"http://{server.host}:{server.port}/status", timeout=10).read())


def assert_drives(server, jpeg: bytes, expected: float | None = None) -> None:
    """A fresh simulator connection is served and steers."""
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        sim.send_telemetry(fields_for(jpeg))
        event, data = sim.receive_command()
    assert event == "steer"
    if expected is not None:
        assert protocol.parse_steer(data)[0] == pytest.approx(expected, abs=1e-5)


def raw_ws(server) -> websocket.WebSocket:
    ws = websocket.create_connection(f"ws://{server.host}:{server.port}{WS_PATH}", timeout=20,
                                     suppress_origin=True, skip_utf8_validation=True)
    assert ws.recv().startswith("0")          # OPEN
    return ws


def safe_reply(sim) -> tuple[float, float]:
    event, data = sim.receive_command()
    assert event == "steer"
    steering, throttle = protocol.parse_steer(data)
    assert steering == 0.0 and throttle <= 0.0
    return steering, throttle


# ---------------------------------------------------------------------------- fragments
def test_a_message_in_too_many_fragments_closes_that_connection_only(server, fixture_frames):
    ws = raw_ws(server)
    ws.send_frame(websocket.ABNF.create_frame('42["telemetry",{"x":"', websocket.ABNF.OPCODE_TEXT, 0))
    closed_with = None
    try:
        for _ in range(3000):                   # 3,000 one-byte fragments: above max_fragments (2048)
            ws.send_frame(websocket.ABNF.create_frame("x", websocket.ABNF.OPCODE_CONT, 0))
        ws.send_frame(websocket.ABNF.create_frame('"}]', websocket.ABNF.OPCODE_CONT, 1))
        while closed_with is None:
            opcode, data = ws.recv_data()
            if opcode == websocket.ABNF.OPCODE_CLOSE:
                closed_with = struct.unpack("!H", data[:2])[0]
            elif isinstance(data, bytes) and data.startswith(b"42"):
                pytest.fail(f"a 3,000-fragment message was answered: {data[:60]!r}")
    except (websocket.WebSocketConnectionClosedException, OSError):
        closed_with = closed_with or "closed"
    ws.close()
    assert closed_with in (1009, "closed")
    assert_drives(server, fixture_frames[0])


# ---------------------------------------------------------------------------- Socket.IO edge cases
def test_deeply_nested_json_gets_one_safe_reply(server, fixture_frames, offline_predictions):
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        sim.send_raw('42["telemetry",' + "[" * 100_000)
        safe_reply(sim)
        sim.send_raw('42["telemetry",' + "[" * 100_000 + "]" * 100_000 + "]")
        safe_reply(sim)
        sim.send_telemetry(fields_for(fixture_frames[1]))
        event, data = sim.receive_command()
        assert protocol.parse_steer(data)[0] == pytest.approx(offline_predictions[1], abs=1e-5)
    rows = rows_of(new_run(server, before), 3)
    assert rows[0]["error"].startswith("bad packet: RecursionError"), rows[0]["error"]
    assert rows[1]["error"].startswith("bad packet: RecursionError"), rows[1]["error"]
    assert rows[2]["error"] == ""


@pytest.mark.parametrize("packet", ['451-["telemetry",{"_placeholder":true,"num":0}]',
                                    '45["telemetry",{}]', '46["telemetry"]'])
def test_a_binary_event_costs_one_reply_never_the_connection(server, fixture_frames, offline_predictions, packet):
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        sim.send_raw(packet)
        if packet.startswith("45"):
            safe_reply(sim)                     # a telemetry we cannot use: one safe reply
        for i in (2, 3, 4):                     # and every later good frame is steered by the model
            sim.send_telemetry(fields_for(fixture_frames[i]))
            event, data = sim.receive_command()
            assert event == "steer"
            assert protocol.parse_steer(data)[0] == pytest.approx(offline_predictions[i], abs=1e-5), i


def test_a_broken_packet_is_answered_wherever_its_event_name_is(server):
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        sim.send_raw("42" + " " * 60 + '[ "telemetry",{"speed":')      # the name after 60 characters
        safe_reply(sim)
        sim.send_raw('42/,7["tele\\u006detry",{"speed":')               # namespace, ack id, escaped name
        safe_reply(sim)
        sim.send_raw('42["status",{"speed":')                          # another event: no reply
        sim.send_telemetry({})
        assert sim.receive_command() == ("manual", {})


def test_engine_garbage_is_dropped_and_the_connection_lives(server):
    ws = raw_ws(server)
    ws.send_binary(b"\xff" * 64)                       # a binary frame that is not UTF-8
    ws.send("4" + "[" * 100_000)                       # an engine packet whose JSON nests 100,000 deep
    ws.send("b4!!!not base64!!!")                      # a base64 engine packet that is not base64
    ws.send("2" + "[" * 50_000)
    ws.send_binary(b"\x04" + b"\x00" * 1000)           # a binary engine MESSAGE
    ws.send(protocol.encode_event("telemetry", {}))
    received = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        opcode, data = ws.recv_data()
        received.append(data)
        assert opcode == websocket.ABNF.OPCODE_TEXT, (opcode, data[:80])   # never an HTTP 500 in the stream
        if data.startswith(b"42"):
            break
    ws.close()
    assert received[-1] == b'42["manual",{}]', received
    assert not any(b"HTTP/1." in d for d in received)


def test_engine_garbage_on_a_raw_socket_never_gets_an_http_500(server):
    sock = socket.create_connection((server.host, server.port), timeout=20)
    sock.sendall(b"GET " + WS_PATH.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                 b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 b"Sec-WebSocket-Version: 13\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 101")
    payload = b"\xff" * 32
    mask = b"\x01\x02\x03\x04"
    sock.sendall(bytes([0x82, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    text = protocol.encode_event("telemetry", {}).encode()
    sock.sendall(bytes([0x81, 0x80 | len(text)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(text)))
    data = head.split(b"\r\n\r\n", 1)[1]
    deadline = time.monotonic() + 20
    while b'42["manual",{}]' not in data and time.monotonic() < deadline:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    sock.close()
    assert b"HTTP/1.1 500" not in data
    assert b'42["manual",{}]' in data


# ---------------------------------------------------------------------------- numbers and text
def test_numbers_outside_physical_ranges_are_refused_and_summaries_are_strict_json(server, fixture_frames):
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        for field, value in (("speed", "1.7e308"), ("speed", "1e300"), ("steering_angle", "-1e308"),
                             ("throttle", "5e200")):
            sim.send_telemetry({**fields_for(fixture_frames[0]), field: value})
            safe_reply(sim)
        sim.send_telemetry(fields_for(fixture_frames[0], speed_mph=8.0))
        assert sim.receive_command()[0] == "steer"
    run_dir = new_run(server, before)
    rows = rows_of(run_dir, 5)
    assert all("outside the physical range" in r["error"] for r in rows[:4]), [r["error"] for r in rows]
    path = run_dir / "summary.json"
    wait_for(path.exists, what="summary.json")

    def no_constants(name):
        raise AssertionError(f"summary.json holds {name}: not strict JSON")

    summary = json.loads(path.read_text(), parse_constant=no_constants)
    assert summary["frames"] == 5 and summary["max_speed_mph"] == 8.0


def test_client_text_cannot_forge_log_lines(server, fixture_frames):
    before = set(server.run_dirs())
    forged = "2031-01-01 00:00:00,000 WARNING drive_server: FORGED"
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        sim.send_raw('42["telemetry",{"speed":"\n' + forged + '\n')            # broken packet, raw newlines
        safe_reply(sim)
        sim.send_telemetry({**fields_for(fixture_frames[0]), "speed": "1\n" + forged})   # newline inside JSON
        safe_reply(sim)
        sim.send_raw('42["telemetry",{"speed":"\u2028' + forged)               # a Unicode line separator
        safe_reply(sim)
    rows = rows_of(new_run(server, before), 3)
    time.sleep(0.5)
    lines = server.stderr_text().splitlines()
    assert not [line for line in lines if line.startswith("2031-01-01")], lines[-10:]
    assert all("\n" not in r["error"] and "\u2028" not in r["error"] for r in rows)


# ---------------------------------------------------------------------------- images
def png_bomb(side: int = 16384) -> bytes:
    """A 1-bit grey PNG of side x side pixels, all zero: ~32 MB of pixels in ~30 KB."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack("!I", len(data)) + kind + data + struct.pack("!I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    row = b"\x00" + b"\x00" * (side // 8)
    raw = zlib.compress(row * side, 9)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack("!IIBBBBB", side, side, 1, 0, 0, 0, 0))
            + chunk(b"IDAT", raw) + chunk(b"IEND", b""))


def jpeg_claiming(jpeg: bytes, width: int, height: int) -> bytes:
    """A real JPEG whose frame header (SOF) claims another size."""
    i = 2
    while True:
        marker, length = jpeg[i + 1], (jpeg[i + 2] << 8) | jpeg[i + 3]
        if 0xC0 <= marker <= 0xC2:
            return jpeg[:i + 5] + struct.pack("!HH", height, width) + jpeg[i + 9:]
        i += 2 + length


def test_image_bombs_are_refused_before_decoding(server, fixture_frames):
    bomb = png_bomb()
    assert len(bomb) < 100_000
    big_jpeg = jpeg_claiming(fixture_frames[0], 16384, 16384)
    ok, gif_like = cv2.imencode(".png", np.zeros((160, 320, 3), np.uint8))
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=30) as sim:
        for image in (bomb, big_jpeg, gif_like.tobytes()):
            sim.send_telemetry(fields_for(image))
            safe_reply(sim)
        sim.send_telemetry(fields_for(fixture_frames[0]))
        assert sim.receive_command()[0] == "steer"
    rows = rows_of(new_run(server, before), 4)
    for row in rows[:3]:
        assert row["error"].startswith("image: "), row["error"]
        assert row["decode_ms"] == "", row            # refused from the header: nothing was decoded
    assert "PNG" in rows[0]["error"] and "16384x16384" in rows[1]["error"]
    assert rows[3]["error"] == "" and float(rows[3]["decode_ms"]) > 0


# ---------------------------------------------------------------------------- connections
HANDSHAKE_WITHOUT_KEY = (b"GET " + WS_PATH.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                         b"Connection: Upgrade\r\n\r\n")


def test_no_run_log_before_a_websocket_is_really_up(server):
    # the earlier tests' clients may still be leaving on a loaded machine: start from none
    clients_before = wait_for(lambda: status(server)["connected_clients"] == 0 and [0],
                              what="earlier clients gone")[0]
    before = set(server.run_dirs())
    for _ in range(5):                         # an engine handshake whose WebSocket never comes up
        s = socket.create_connection((server.host, server.port), timeout=20)
        s.sendall(HANDSHAKE_WITHOUT_KEY)
        s.recv(4096)
        s.close()
    half = socket.create_connection((server.host, server.port), timeout=20)
    half.sendall(b"GET " + WS_PATH.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nUpg")   # half-sent headers
    time.sleep(1.0)
    assert status(server)["connected_clients"] == clients_before
    assert set(server.run_dirs()) == before
    half.close()
    with SimulatorClient(server.host, server.port, timeout_s=20):     # a silent WebSocket: no run folder
        time.sleep(0.5)
    assert set(server.run_dirs()) == before


def test_long_polling_is_not_served(server):
    before = set(server.run_dirs())
    base = f"http://{server.host}:{server.port}/socket.io/"
    for query in ("?EIO=3&transport=polling&j=0", "?EIO=3&transport=polling", "?EIO=4&transport=polling&t=x"):
        with pytest.raises(urllib.error.HTTPError) as err:       # a script tag of any site sends no Origin
            urllib.request.urlopen(base + query, timeout=10)
        assert err.value.code == 400
    req = urllib.request.Request(base + "?EIO=3&transport=polling&sid=x", data=b"x" * 2_000_000, method="POST")
    with pytest.raises((urllib.error.HTTPError, urllib.error.URLError, ConnectionError)):
        urllib.request.urlopen(req, timeout=10)
    time.sleep(0.5)
    assert set(server.run_dirs()) == before


def test_idle_and_half_open_connections_time_out(server):
    idle = socket.create_connection((server.host, server.port), timeout=60)
    half = socket.create_connection((server.host, server.port), timeout=60)
    half.sendall(b"GET /status HTTP/1.1\r\nHost: 127.0.0.1\r\n")           # never finishes its headers
    for s in (idle, half):
        assert s.recv(4096) == b""        # closed by the server (header timeout 10 s), not by us
        s.close()


def test_idle_connections_never_lock_the_simulator_out(server, fixture_frames):
    idle = [socket.create_connection((server.host, server.port), timeout=20) for _ in range(140)]
    try:
        time.sleep(0.5)
        assert status(server)["status"] == "up"           # above max_connections (128): still served
        assert_drives(server, fixture_frames[0])
    finally:
        for s in idle:
            s.close()


def test_a_full_server_serves_the_newcomer_that_displaces_an_idle_connection(server):
    """Exactly max_connections idle sockets: the next request displaces the oldest and is served
    itself (it used to get 503 while the displaced one was still counted)."""
    from drive_server.transport import TransportSettings
    idle = [socket.create_connection((server.host, server.port), timeout=20)
            for _ in range(TransportSettings().max_connections)]
    try:
        time.sleep(0.5)
        for _ in range(3):
            assert status(server)["status"] == "up"
    finally:
        for s in idle:
            s.close()


def test_squatting_websockets_never_lock_the_simulator_out(server, fixture_frames):
    squatters = [raw_ws(server) for _ in range(30)]            # about max_websockets (32), all silent
    try:
        with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
            for i in range(5):
                sim.send_telemetry(fields_for(fixture_frames[i]))
                assert sim.receive_command()[0] == "steer"
            more = [raw_ws(server) for _ in range(30)]          # new ones displace silent ones, not the simulator
            squatters += more
            for i in range(5):
                sim.send_telemetry(fields_for(fixture_frames[i]))
                assert sim.receive_command()[0] == "steer"
    finally:
        for ws in squatters:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - already closed by the server
                pass


def test_fragment_limits_count_frames_linearly():
    from eventlet import websocket as ews

    from test_transport import _receive, _websocket, _frame
    from drive_server import transport

    def message(n: int, size: int) -> bytes:
        return b"".join(_frame(b"x" * size, 0 if i else 1, i == n - 1) for i in range(n))

    settings = transport.TransportSettings()
    assert _receive(_websocket(settings, message(64, 1))) == "x" * 64             # a few tiny ones: fine
    assert len(_receive(_websocket(settings, message(300, 1016)))) == 300 * 1016  # websocket-sharp's 1016 B
    for n, size in ((65, 1), (3000, 1), (2049, 300)):                               # tiny beyond 64; too many
        with pytest.raises(ews.FailedConnectionError) as err:
            _receive(_websocket(settings, message(n, size)))
        assert err.value.status == 1009
