"""Issue 18 on the wire: connections that must not lock the simulator out or corrupt a stream,
JPEG headers that must not cost 100 ms, text frames that are not UTF-8. Raw sockets and raw
WebSocket frames against a real server process; counts and contents, no timing thresholds
beyond "it did not wait for a timeout"."""
from __future__ import annotations

import base64
import socket
import struct
import time

import pytest
import websocket

from drive_server import protocol
from drive_server.runlog import read_rows
from drive_server.simclient import SimulatorClient
from drive_server.transport import TransportSettings

from conftest import wait_for
from test_hardening import WS_PATH, assert_drives, fields_for, new_run, raw_ws, rows_of, safe_reply, status


@pytest.fixture(autouse=True)
def server_survives(server):
    yield
    assert server.alive(), server.stderr_text()[-2000:]
    assert "Traceback" not in server.stderr_text(), server.stderr_text()[-2000:]


def recv_event(ws) -> str:
    """The next Socket.IO event the server sends (skipping '40', pings and the like)."""
    while True:
        text = ws.recv()
        if text.startswith("42"):
            return text


def _close_code(ws) -> int | str:
    """The status of the close frame the server sends ('closed' if the socket just ends)."""
    try:
        while True:
            opcode, data = ws.recv_data(control_frame=True)
            if opcode == websocket.ABNF.OPCODE_CLOSE:
                return struct.unpack("!H", data[:2])[0] if len(data) >= 2 else "closed"
    except (websocket.WebSocketConnectionClosedException, OSError):
        return "closed"


# ---------------------------------------------------------------------------- lockouts
def test_a_streaming_simulator_is_never_displaced_the_newcomer_is_refused(server, fixture_frames):
    """All max_websockets sessions stream; the simulator's last telemetry is always the oldest
    (it sends first in each round). A new WebSocket gets 1013; the simulator is never closed."""
    n = TransportSettings().max_websockets - 1
    others = []
    try:
        with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
            for _ in range(n):
                ws = raw_ws(server)
                ws.send(protocol.encode_event("telemetry", {}))
                assert recv_event(ws) == '42["manual",{}]'
                others.append(ws)
            codes = []
            for i in range(6):
                sim.send_telemetry(fields_for(fixture_frames[i]))
                assert sim.receive_command()[0] == "steer"
                for ws in others:                       # then every other session streams too
                    ws.send(protocol.encode_event("telemetry", {}))
                    assert recv_event(ws) == '42["manual",{}]'
                if i % 2 == 1:
                    newcomer = websocket.create_connection(f"ws://{server.host}:{server.port}{WS_PATH}",
                                                           timeout=20, suppress_origin=True)
                    codes.append(_close_code(newcomer))
                    newcomer.close()
            sim.send_telemetry(fields_for(fixture_frames[7]))
            assert sim.receive_command()[0] == "steer"        # still served: never displaced
        assert codes == [1013, 1013, 1013], codes
    finally:
        for ws in others:
            ws.close()


def test_dripped_request_bodies_never_lock_the_simulator_out(server, fixture_frames):
    """max_connections + 4 clients POST a 100 kB body one byte at a time: each gets its 405 and
    is closed at once instead of being drained, and the simulator is served meanwhile."""
    n = TransportSettings().max_connections + 4
    head = (b"POST /status HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100000\r\n"
            b"Content-Type: application/octet-stream\r\n\r\nx")
    drips = []
    try:
        for _ in range(n):
            s = socket.create_connection((server.host, server.port), timeout=20)
            s.sendall(head)
            drips.append(s)
        assert_drives(server, fixture_frames[0])
        started = time.monotonic()
        answers = []
        for s in drips:                 # each answered and closed, without waiting for its body
            data = b""
            while True:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
            answers.append(data.split(b"\r\n", 1)[0])
        assert time.monotonic() - started < TransportSettings().socket_timeout_s   # not by a timeout
        assert set(answers) <= {b"HTTP/1.1 405 METHOD NOT ALLOWED", b"HTTP/1.1 503 Service Unavailable"}, set(answers)
        assert answers.count(b"HTTP/1.1 405 METHOD NOT ALLOWED") >= TransportSettings().max_connections - 8
        assert_drives(server, fixture_frames[1])
    finally:
        for s in drips:
            s.close()


# ---------------------------------------------------------------------------- a client that does not read
def _ws_frames(data: bytes) -> tuple[list[bytes], bytes]:
    """Unmasked server frames in data: (whole payloads, the bytes of a frame cut short)."""
    out, i = [], 0
    while i + 2 <= len(data):
        length, hdr = data[i + 1] & 0x7F, 2
        if length == 126:
            if i + 4 > len(data):
                break
            length, hdr = struct.unpack("!H", data[i + 2:i + 4])[0], 4
        elif length == 127:
            if i + 10 > len(data):
                break
            length, hdr = struct.unpack("!Q", data[i + 2:i + 10])[0], 10
        if i + hdr + length > len(data):
            break
        out.append(data[i + hdr:i + hdr + length])
        i += hdr + length
    return out, data[i:]


def _masked(text: bytes) -> bytes:
    mask = b"\x01\x02\x03\x04"
    n = len(text)
    head = bytes([0x81, 0x80 | n]) if n < 126 else bytes([0x81, 0xFE]) + struct.pack("!H", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(text))


def test_a_client_that_never_reads_is_closed_and_its_row_marked(server, fixture_frames):
    before = set(server.run_dirs())
    slow = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)        # a small window: the server's buffer fills
    slow.settimeout(20)
    slow.connect((server.host, server.port))
    slow.sendall(b"GET " + WS_PATH.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                 b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 b"Sec-WebSocket-Version: 13\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += slow.recv(1)                 # only the response head: from here on it reads nothing
    assert head.startswith(b"HTTP/1.1 101")
    # telemetries whose replies are never read (`{}`: not a bad packet, so not slowed down)
    burst = _masked(protocol.encode_event("telemetry", {}).encode()) * 200
    sent = 0
    pending = b""          # the rest of a burst cut short by the timeout, sent first next time: sendall
    slow.settimeout(0.5)   # would lose count of it and leave half a frame followed by a new one
    deadline = time.monotonic() + 60
    with SimulatorClient(server.host, server.port, timeout_s=20) as sim:
        worst_s = 0.0
        while time.monotonic() < deadline:
            try:
                pending = pending or burst
                pending = pending[slow.send(pending):]
                sent += 0 if pending else 200
            except (socket.timeout, OSError):
                pass                         # our own send buffer is full too: the server stopped reading
            t0 = time.monotonic()            # meanwhile a simulator is served as usual
            sim.send_telemetry(fields_for(fixture_frames[sent % len(fixture_frames)]))
            assert sim.receive_command()[0] == "steer"
            worst_s = max(worst_s, time.monotonic() - t0)
            runs = [d for d in server.run_dirs() if d not in before]
            if any(r["error"].startswith("send:") for d in runs for r in read_rows(d)):
                break
        assert worst_s < TransportSettings().send_timeout_s / 2, worst_s    # never waited for the slow one
    runs = [d for d in server.run_dirs() if d not in before]
    marked = [r for d in runs for r in read_rows(d) if r["error"].startswith("send:")]
    assert len(marked) == 1 and "WebSocket closed" in marked[0]["error"], marked[:3]
    slow.settimeout(20)
    data = head.split(b"\r\n\r\n", 1)[1]
    while True:                              # now it reads: whole replies, then the end of the stream
        try:
            chunk = slow.recv(65536)
        except OSError:
            break
        if not chunk:
            break
        data += chunk
    slow.close()
    frames, _cut = _ws_frames(data)
    replies = [f for f in frames if f.startswith(b"42")]
    assert replies and set(replies) == {b'42["manual",{}]'}, [f for f in replies if f != b'42["manual",{}]'][:3]


# ---------------------------------------------------------------------------- the frame path
def test_fill_bytes_and_empty_segments_are_refused_from_the_first_64_kib(server, fixture_frames, offline_predictions):
    jpeg = fixture_frames[0]
    fill = jpeg[:2] + b"\xff" * 300_000 + jpeg[2:]                     # valid JPEG, fill bytes before its header
    comments = jpeg[:2] + b"\xff\xfe\x00\x02" * 60_000 + jpeg[2:]      # valid JPEG, 60,000 empty comments
    before = set(server.run_dirs())
    with SimulatorClient(server.host, server.port, timeout_s=30) as sim:
        for image in (fill, comments):
            sim.send_telemetry(fields_for(image))
            safe_reply(sim)
        sim.send_telemetry(fields_for(jpeg))
        event, data = sim.receive_command()
        assert protocol.parse_steer(data)[0] == pytest.approx(offline_predictions[0], abs=1e-5)
    rows = rows_of(new_run(server, before), 3)
    assert "without a frame header in its first 64 KiB" in rows[0]["error"], rows[0]
    assert "more than 48 segments" in rows[1]["error"], rows[1]
    assert rows[2]["error"] == ""


def test_a_text_frame_that_is_not_utf8_is_dropped_and_the_connection_lives(server):
    ws = raw_ws(server)
    ws.send_frame(websocket.ABNF.create_frame(b'42["telemetry",{"speed":"\xff\xfe"}]', websocket.ABNF.OPCODE_TEXT))
    ws.send(protocol.encode_event("telemetry", {}))
    reply = recv_event(ws)
    ws.close()
    assert reply == '42["manual",{}]'
    wait_for(lambda: "not UTF-8" in server.stderr_text(), what="the warning line")


# ---------------------------------------------------------------------------- the HTTP phase, in-process
def _guarded_server(settings: TransportSettings, app):
    """eventlet.wsgi with GuardedHttpProtocol on a loopback port, in this process (green)."""
    import eventlet
    import eventlet.wsgi

    from drive_server.transport import http_protocol_class

    sock = eventlet.listen(("127.0.0.1", 0))
    pool = eventlet.GreenPool(settings.pool_size)
    gt = eventlet.spawn(eventlet.wsgi.server, sock, app, log_output=False, custom_pool=pool,
                        socket_timeout=settings.socket_timeout_s, protocol=http_protocol_class(settings))
    return sock.getsockname()[1], gt, sock


def _green_get(port: int, path: str, timeout_s: float = 10.0) -> bytes:
    import eventlet
    from eventlet.green import socket as gsocket

    s = gsocket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    try:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        data = b""
        with eventlet.Timeout(timeout_s, False):
            while True:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        return data
    finally:
        s.close()


def test_a_request_has_a_total_deadline_and_a_stuck_one_makes_room():
    """A request stuck in the application is closed after request_timeout_s; when the server is
    full of stuck requests, the oldest one makes room for a newcomer (who is served, not 503)."""
    import eventlet
    from eventlet.green import socket as gsocket

    def app(environ, start_response):
        if environ["PATH_INFO"] == "/stuck":
            eventlet.sleep(3600)            # a response that never comes (a reader that never reads, ...)
        start_response("200 OK", [("Content-Length", "2")])
        return [b"ok"]

    settings = TransportSettings(max_connections=3, request_timeout_s=1.0)
    port, gt, sock = _guarded_server(settings, app)
    try:
        started = time.monotonic()
        assert _green_get(port, "/stuck", timeout_s=20) == b""          # closed by the deadline, no answer
        assert 0.9 < time.monotonic() - started < 10
        roomy = TransportSettings(max_connections=3, request_timeout_s=600.0)
        gt.kill()
        sock.close()
        port, gt, sock = _guarded_server(roomy, app)
        stuck = []
        for _ in range(3):
            s = gsocket.create_connection(("127.0.0.1", port), timeout=20)
            s.sendall(b"GET /stuck HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            stuck.append(s)
        eventlet.sleep(0.3)
        assert _green_get(port, "/ok").startswith(b"HTTP/1.1 200")     # full of stuck requests: still served
        assert stuck[0].recv(4096) == b""                                # the oldest one made room
        for s in stuck:
            s.close()
    finally:
        gt.kill()
        sock.close()


# ---------------------------------------------------------------------------- slow frames count as bad ones
def test_a_frame_that_costs_over_10_ms_of_cpu_counts_as_a_bad_one(tmp_path):
    """CPU time spent on the input (not the model's inference, not a busy machine's preemption)
    beyond server.SLOW_FRAME_MS: the frame is answered, and the connection's rate limit counts it."""
    from test_server_inprocess import StandInPilot, make_server, telemetry

    from drive_server.server import SLOW_FRAME_MS
    from models.core.pilot import Prediction

    def burn_ms(ms: float) -> None:
        end = time.thread_time() + ms / 1e3
        while time.thread_time() < end:
            pass

    class SlowInput(StandInPilot):          # 15 ms of CPU before inference: a header that is costly to walk
        def predict_jpeg(self, jpeg):
            burn_ms(1.5 * SLOW_FRAME_MS)
            return super().predict_jpeg(jpeg)

    class SlowModel(StandInPilot):          # 15 ms of CPU in the model itself: not the client's doing
        def predict_jpeg(self, jpeg):
            burn_ms(1.5 * SLOW_FRAME_MS)
            return Prediction(steering=-0.5, raw_steering=-0.5, decode_ms=0.1, preprocess_ms=0.1,
                              inference_ms=2 * SLOW_FRAME_MS)

    for pilot, expected in ((SlowInput(), 3), (SlowModel(), 0), (StandInPilot(), 0)):
        server, sent = make_server(tmp_path / type(pilot).__name__)
        server.frame_handler.pilot = pilot
        paced = []
        server.sio.pace_bad_packet = paced.append
        server.on_websocket_open("a", {})
        for _ in range(3):
            server.on_telemetry("a", telemetry())
        assert len(sent) == 3 and all(event == "steer" for _, event, _ in sent)
        assert len(paced) == expected, (type(pilot).__name__, paced)
        server.close_all("test")
