"""The Socket.IO transport the Unity simulator can talk to, with the fixes it needs.

The stack is pinned (requirements.txt, docs/simulator-protocol.md): python-socketio 4.6.1 +
python-engineio 3.13.2 + eventlet. engineio 3.14 refuses the client's handshake (it asks for
EIO=4) and socketio 5 never delivers its events (it sends no CONNECT packet).

What this module adds to that stack, all of it per server (TransportSettings), none of it by
patching a library for the whole process:
- SimulatorSocketServer: python-socketio 4.6.1 joins every new Engine.IO session to '/' by itself
  (Server._handle_eio_connect calls _handle_connect(sid, '/')), which is what lets a client that
  never sends CONNECT talk at all; a client that left '/' (a '41' packet) and still sends events
  is joined again; a telemetry packet that Socket.IO cannot even parse is handed to a callback,
  so that it is answered too.
- CappedWebSocket: eventlet's RFC6455WebSocket with whole-buffer unmasking (eventlet XORs one
  byte at a time: 3.1 ms for a 21 KiB frame, vs 4.7 us) and a cap on the size of a whole
  message, fragments included (eventlet only caps single frames). An oversize message closes
  that one connection with status 1009.
- TCP_NODELAY on every WebSocket: a reply is one small packet that must not wait for Nagle.
"""
from __future__ import annotations

import logging
import socket
from dataclasses import dataclass
from typing import Callable

import numpy as np
import socketio
from engineio.async_drivers import eventlet as _eio_eventlet
from eventlet import websocket as _ews

log = logging.getLogger("drive_server")

DEFAULT_MAX_MESSAGE_BYTES = 1 << 20   # 1 MiB: ~35x a real 320x160 frame, 1 % of engineio's default

#: eventlet's own per-byte unmasking, kept as the reference the fast one must equal.
eventlet_apply_mask = _ews.RFC6455WebSocket.__dict__["_apply_mask"].__func__


@dataclass(frozen=True)
class TransportSettings:
    """Limits of one server's transport."""
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES   # a whole WebSocket message, and a polling POST
    fast_unmask: bool = True                             # False: eventlet's per-byte unmasking (benchmarks)

    def __post_init__(self) -> None:
        if self.max_message_bytes <= 0:
            raise ValueError("max_message_bytes must be positive")


def fast_apply_mask(data, mask, length=None, offset=0) -> bytes:
    """Same contract as eventlet's _apply_mask: XOR data[:length] with the 4-byte mask,
    starting at mask position `offset`; the whole buffer at once."""
    if length is None:
        length = len(data)
    if length <= 0:
        return b""
    m = np.frombuffer(bytes(mask[(offset + i) % 4] for i in range(4)), dtype=np.uint8)
    buf = np.frombuffer(memoryview(data)[:length], dtype=np.uint8)
    words = length // 4
    out = np.empty(length, dtype=np.uint8)
    if words:
        np.bitwise_xor(buf[:words * 4].view(np.uint32), m.view(np.uint32)[0], out=out[:words * 4].view(np.uint32))
    tail = length - words * 4
    if tail:
        out[words * 4:] = buf[words * 4:] ^ m[:tail]
    return out.tobytes()


class CappedWebSocket(_ews.RFC6455WebSocket):
    """eventlet's RFC 6455 WebSocket with whole-buffer unmasking and a whole-message cap.

    `settings` is a class attribute: capped_websocket_class() makes one subclass per server.
    """
    settings: TransportSettings = TransportSettings()

    def _apply_mask(self, data, mask, length=None, offset=0):
        if self.settings.fast_unmask:
            return fast_apply_mask(data, mask, length, offset)
        return eventlet_apply_mask(data, mask, length, offset)

    def _recv_frame(self, message=None):
        # eventlet checks each frame against max_frame_length before reading it; here the size
        # of the whole message is checked after each fragment, adding only the new chunks.
        message = super()._recv_frame(message)
        if not message.opcode & 8:
            counted = getattr(message, "_chunks_counted", 0)
            total = getattr(message, "_bytes_counted", 0) + sum(len(c) for c in message.data[counted:])
            message._chunks_counted, message._bytes_counted = len(message.data), total
            limit = self.settings.max_message_bytes
            if total > limit:
                raise _ews.FailedConnectionError(
                    1009, f"Incoming message of {total} bytes is above the limit of {limit} bytes.")
        return message


def capped_websocket_class(settings: TransportSettings) -> type[CappedWebSocket]:
    return type("CappedWebSocket", (CappedWebSocket,), {"settings": settings})


def websocket_wsgi_class(settings: TransportSettings) -> type:
    """engineio's eventlet WebSocket WSGI handler for one server: frame cap, CappedWebSocket,
    TCP_NODELAY."""
    ws_class = capped_websocket_class(settings)

    class CappedWebSocketWSGI(_eio_eventlet.WebSocketWSGI):
        def __init__(self, handler, *args, **kwargs):
            kwargs["max_frame_length"] = settings.max_message_bytes
            super().__init__(handler, *args, **kwargs)

        def __call__(self, environ, start_response):
            try:
                environ["eventlet.input"].get_socket().setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except (KeyError, AttributeError, OSError) as exc:
                log.debug("TCP_NODELAY not set: %s", exc)
            return super().__call__(environ, start_response)

        def _handle_hybi_request(self, environ):
            ws = super()._handle_hybi_request(environ)
            ws.__class__ = ws_class      # same object and state, our receive path
            return ws

    return CappedWebSocketWSGI


class SimulatorSocketServer(socketio.Server):
    """The server side of the simulator's Socket.IO connection (python-socketio 4.6.1).

    Handlers run synchronously (async_handlers=False: no greenlet per frame). A handler that
    raised would make engineio drop the connection, so handlers must not raise.
    """

    def __init__(self, settings: TransportSettings,
                 on_unparseable_telemetry: Callable[[str, str], None] | None = None):
        super().__init__(async_mode="eventlet", async_handlers=False, logger=False,
                         engineio_logger=False, cors_allowed_origins="*",  # the HTTP guard decides
                         max_http_buffer_size=settings.max_message_bytes, allow_upgrades=True)
        self.settings = settings
        self.on_unparseable_telemetry = on_unparseable_telemetry
        # engineio keeps its driver table shared between servers: give this one its own copy.
        self.eio._async = dict(self.eio._async, websocket=websocket_wsgi_class(settings))

    def _handle_event(self, sid, namespace, id, data):
        # A client that left '/' (a '41' packet) and still sends events is joined again, as at
        # connect: the simulator never sends CONNECT, and every telemetry gets a reply.
        if (namespace or "/") == "/" and not self.manager.is_connected(sid, "/") and sid in self.environ:
            log.info("%s: event outside the default namespace; joining it again", sid)
            self._handle_connect(sid, "/")
        return super()._handle_event(sid, namespace, id, data)

    def _handle_eio_message(self, sid, data):
        try:
            return super()._handle_eio_message(sid, data)
        except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
            # e.g. 42["telemetry",{broken json, 42{}, 42"x": socketio raises before any handler.
            text = data if isinstance(data, str) else repr(data)[:80]
            log.warning("%s: unparseable Socket.IO packet (%s: %s): %.80s", sid, type(exc).__name__, exc, text)
            if self.on_unparseable_telemetry is not None and isinstance(data, str) and "telemetry" in data[:40]:
                self.on_unparseable_telemetry(sid, f"bad packet: {type(exc).__name__}: {exc}")
