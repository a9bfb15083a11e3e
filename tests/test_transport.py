"""drive_server.transport in-process: whole-buffer unmasking, the message cap per server, no
process-wide patching; drive_server.httpguard: who may talk to the server."""
import os
import random
import struct

import pytest

from drive_server import transport
from drive_server.httpguard import OriginGuard, is_loopback
from eventlet import websocket as ews  # after drive_server, which silences eventlet's banner


@pytest.mark.parametrize("length", [0, 1, 2, 3, 4, 5, 7, 8, 125, 126, 4096, 20_001, 65_539])
def test_fast_unmask_equals_eventlet(length):
    rng = random.Random(length)
    data = os.urandom(length)
    for _ in range(3):
        mask = tuple(rng.randrange(256) for _ in range(4))
        offset = rng.randrange(8)
        expected = transport.eventlet_apply_mask(data, mask, offset=offset)
        assert transport.fast_apply_mask(data, mask, offset=offset) == expected
        assert transport.fast_apply_mask(bytearray(data), mask, length=length // 2, offset=offset) == \
            transport.eventlet_apply_mask(data, mask, length=length // 2, offset=offset)


class _Socket:
    """A socket that hands out prepared bytes (what a client sent)."""

    def __init__(self, data: bytes):
        self.data = data

    def recv(self, n: int) -> bytes:
        out, self.data = self.data[:n], self.data[n:]
        return out


def _frame(payload: bytes, opcode: int, fin: bool, mask=(1, 2, 3, 4)) -> bytes:
    head = bytes([(0x80 if fin else 0) | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    else:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    return head + bytes(mask) + transport.eventlet_apply_mask(payload, mask)


def _websocket(settings: transport.TransportSettings, wire: bytes):
    ws = transport.capped_websocket_class(settings).__new__(transport.capped_websocket_class(settings))
    ews.RFC6455WebSocket.__init__(ws, _Socket(wire), {}, max_frame_length=settings.max_message_bytes)
    return ws


def _receive(ws):
    message = None
    while message is None or not message.finished:
        message = ws._recv_frame(message)
    return message.getvalue()


def test_fragmented_message_is_reassembled_and_unmasked():
    wire = _frame(b"42[\"telemetry\",", 1, False) + _frame(b"{}]", 0, True)
    assert _receive(_websocket(transport.TransportSettings(), wire)) == '42["telemetry",{}]'


def test_each_server_has_its_own_message_cap():
    wire = b"".join(_frame(b"x" * 400, 0 if i else 1, i == 4) for i in range(5))   # 2,000 bytes
    small, large = transport.TransportSettings(max_message_bytes=1000), transport.TransportSettings(4096)
    with pytest.raises(ews.FailedConnectionError) as err:
        _receive(_websocket(small, wire))
    assert err.value.status == 1009
    assert _receive(_websocket(large, wire)) == "x" * 2000       # building `small` changed nothing here


def test_nothing_in_eventlet_is_patched():
    from drive_server.server import DriveServer  # noqa: F401 - importing the server must not patch either

    assert ews.RFC6455WebSocket.__dict__["_apply_mask"].__func__ is transport.eventlet_apply_mask
    assert ews.RFC6455WebSocket._recv_frame.__qualname__ == "RFC6455WebSocket._recv_frame"


@pytest.mark.parametrize("host, expected", [
    ("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("[::1]", True), ("localhost", True),
    ("LOCALHOST", True), ("app.localhost", True), ("0.0.0.0", False), ("192.168.1.5", False),
    ("evil.example", False), ("", False), (None, False),
])
def test_one_definition_of_loopback(host, expected):
    assert is_loopback(host) is expected


def _status_of(guard: OriginGuard, **headers) -> str:
    seen = []
    environ = {f"HTTP_{k.upper()}": v for k, v in headers.items()}
    body = guard(environ, lambda status, _headers: seen.append(status))
    return seen[0] if seen else b"".join(body).decode()


def test_origin_guard_passes_the_simulator_and_this_machine_only():
    guard = OriginGuard(lambda environ, start: [b"app"], allowed_origins=("http://dash.example",))
    assert _status_of(guard) == "app"                                   # the simulator: no Origin
    assert _status_of(guard, host="127.0.0.1:4567") == "app"
    assert _status_of(guard, host="localhost:4567", origin="http://localhost:4567") == "app"
    assert _status_of(guard, origin="http://dash.example") == "app"
    assert _status_of(guard, origin="http://evil.example").startswith("403")
    assert _status_of(guard, origin="null").startswith("403")
    assert _status_of(guard, host="evil.example").startswith("403")     # DNS rebinding
    assert _status_of(guard, host="[bad").startswith("403")
