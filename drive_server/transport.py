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
- Limits against hostile or broken clients (docs/server.md, "Limits"): a cap on the fragments of
  one message; engine packets engineio cannot decode (binary frames, deep JSON, bad base64) are
  dropped before engineio sees them, so they never end the connection or make eventlet write an
  HTTP 500 into the open WebSocket; Socket.IO packets are decoded here with every exception
  caught (RecursionError included), binary packets (`45`/`46`) are refused instead of waiting
  for attachments that would swallow the next packets, and a broken packet that may be a
  telemetry is answered wherever its event name is. GuardedHttpProtocol bounds the connections
  served at once and the time a client may take to send its request head; the WebSocket
  sessions are capped, and a new one displaces the one whose last telemetry is oldest (a
  streaming simulator is never the one), so idle squatters cannot lock the simulator out.
- A WebSocket open hook (on_websocket_open): the server opens a run log only once a WebSocket
  is really up, never at the engine handshake.
"""
from __future__ import annotations

import json
import logging
import math
import re
import socket
import time
from dataclasses import dataclass
from typing import Callable

import eventlet
import eventlet.wsgi
import numpy as np
import socketio
from engineio import packet as _eio_packet
from engineio.async_drivers import eventlet as _eio_eventlet
from eventlet import greenio
from eventlet import websocket as _ews
from socketio import packet as _sio_packet

from drive_server.protocol import printable

log = logging.getLogger("drive_server")

DEFAULT_MAX_MESSAGE_BYTES = 1 << 20   # 1 MiB: ~35x a real 320x160 frame, 1 % of engineio's default

#: eventlet's own per-byte unmasking, kept as the reference the fast one must equal.
eventlet_apply_mask = _ews.RFC6455WebSocket.__dict__["_apply_mask"].__func__


#: The Unity client's WebSocket library (websocket-sharp) sends a message in fragments of 1016
#: bytes: a 30 KB telemetry is ~30 fragments, a 1 MiB message ~1,030.
DEFAULT_MAX_FRAGMENTS = 2048
#: A message's receive loop lets the other connections run after this many fragments.
FRAGMENTS_PER_YIELD = 32
#: Fragments of any size a message may have; beyond, they must average min_mean_fragment_bytes.
FREE_FRAGMENTS = 64
#: Log the first few refused packets of a connection, then only count them.
LOGGED_REFUSALS = 5


@dataclass(frozen=True)
class TransportSettings:
    """Limits of one server's transport (docs/server.md, "Limits")."""
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES   # a whole WebSocket message, fragments included
    fast_unmask: bool = True                             # False: eventlet's per-byte unmasking (benchmarks)
    max_fragments: int = DEFAULT_MAX_FRAGMENTS           # frames of one WebSocket message
    min_mean_fragment_bytes: int = 256                   # beyond FREE_FRAGMENTS (websocket-sharp: 1016)
    max_connections: int = 128       # TCP connections served at once (HTTP and WebSocket); more: 503
    max_websockets: int = 32         # WebSocket sessions at once; more: the least recently driving one goes
    header_timeout_s: float = 10.0   # a request line and its headers must arrive within this
    socket_timeout_s: float = 10.0   # any read or write of the HTTP phase waiting longer closes it
    request_timeout_s: float = 20.0  # a whole non-WebSocket request, head to the response's end
    send_timeout_s: float = 5.0      # one reply written to a WebSocket; longer: that WebSocket is closed
    websocket_send_buffer_bytes: int = 64 * 1024   # SO_SNDBUF of a WebSocket (replies are ~60 bytes)
    streaming_s: float = 5.0         # a session with a telemetry this recent is never displaced

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_fragments", "max_connections", "max_websockets",
                     "websocket_send_buffer_bytes"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if not all(t > 0 for t in (self.header_timeout_s, self.socket_timeout_s, self.request_timeout_s,
                                   self.send_timeout_s, self.streaming_s)):
            raise ValueError("timeouts must be positive")

    @property
    def pool_size(self) -> int:
        """eventlet's green thread pool: the connections served, plus room to refuse more."""
        return self.max_connections + 16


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


class BadPacketPacer:
    """Slows down a connection that keeps sending unusable packets: beyond `free` of them in a
    second, each one costs the connection `pause_s` before its next packet is read. A simulator's
    occasional bad frame costs nothing; a flood of garbage cannot crowd out the other clients
    (their packets are read while this one waits)."""

    def __init__(self, free: int = 5, pause_s: float = 0.2):
        self.free, self.pause_s = free, pause_s
        self._window_s = -1.0
        self._count = 0

    def bad(self) -> float:
        """Count one unusable packet; the pause the connection owes before its next read."""
        now = time.monotonic()
        if now - self._window_s >= 1.0:
            self._window_s, self._count = now, 0
        self._count += 1
        return self.pause_s if self._count > self.free else 0.0


class NotUtf8Text(str):
    """A text frame whose bytes are not UTF-8 (its text with U+FFFD where they were): wait()
    drops it. eventlet decodes text frames outside every handler, so such a frame used to end
    the connection with 1011, no reply and no log line."""


class _TolerantUtf8:
    """The decoder of a text message: strict UTF-8, or a NotUtf8Text (never an exception)."""

    @staticmethod
    def decode(data: bytes, final: bool = False) -> str:
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError:
            return NotUtf8Text(data.decode("utf-8", "replace"))


class CappedWebSocket(_ews.RFC6455WebSocket):
    """eventlet's RFC 6455 WebSocket with whole-buffer unmasking and a whole-message cap.

    `settings` is a class attribute: capped_websocket_class() makes one subclass per server.
    """
    settings: TransportSettings = TransportSettings()

    def _apply_mask(self, data, mask, length=None, offset=0):
        if self.settings.fast_unmask:
            return fast_apply_mask(data, mask, length, offset)
        return eventlet_apply_mask(data, mask, length, offset)

    refused_packets = 0
    owed_pause_s = 0.0          # BadPacketPacer: waited at the next wait(), outside any handler
    pacer: "BadPacketPacer | None" = None

    def pace_bad_packet(self) -> None:
        if self.pacer is None:
            self.pacer = BadPacketPacer()
        self.owed_pause_s = max(self.owed_pause_s, self.pacer.bad())

    def _recv_frame(self, message=None):
        # eventlet checks each frame against max_frame_length before reading it; here the size
        # of the whole message and its number of fragments are checked after each frame, adding
        # only the new chunks (linear in the message).
        message = super()._recv_frame(message)
        if message.opcode == 1 and message.decoder is not None:
            message.decoder = _TolerantUtf8    # the whole message is decoded once, at its end
        if not message.opcode & 8:
            counted = getattr(message, "_chunks_counted", 0)
            total = getattr(message, "_bytes_counted", 0) + sum(len(c) for c in message.data[counted:])
            message._chunks_counted, message._bytes_counted = len(message.data), total
            message._fragments = fragments = getattr(message, "_fragments", 0) + 1
            limit = self.settings.max_message_bytes
            if total > limit:
                raise _ews.FailedConnectionError(
                    1009, f"Incoming message of {total} bytes is above the limit of {limit} bytes.")
            if fragments > self.settings.max_fragments:
                raise _ews.FailedConnectionError(
                    1009, f"Incoming message in more than {self.settings.max_fragments} fragments.")
            if fragments > FREE_FRAGMENTS and total < fragments * self.settings.min_mean_fragment_bytes:
                # each frame costs the server ~10 us whatever its size: tiny fragments would let a
                # client make it spin at a few bytes per frame
                raise _ews.FailedConnectionError(
                    1009, f"Incoming message in {fragments} fragments of {total // fragments} bytes on average "
                          f"(at least {self.settings.min_mean_fragment_bytes} needed beyond {FREE_FRAGMENTS}).")
            if fragments % FRAGMENTS_PER_YIELD == 0:
                eventlet.sleep(0)       # a message in many small fragments must not hold up the others
        return message

    def wait(self):
        """The next message engineio can decode (None when the connection ended). Others are
        dropped here, with a warning: engineio decodes a packet outside its error handling, so
        one such packet would end the connection and make eventlet write an HTTP 500 into it."""
        while True:
            if self.owed_pause_s:
                pause, self.owed_pause_s = self.owed_pause_s, 0.0
                eventlet.sleep(pause)
            else:
                eventlet.sleep(0)      # every connection's next packet waits its turn: no client goes twice in a row
            message = super().wait()
            if message is None:
                return None
            problem = engine_packet_problem(message)
            if not problem:
                return message
            self.refused_packets += 1
            self.pace_bad_packet()      # a flood of garbage from one client must not hold up the others
            if self.refused_packets <= LOGGED_REFUSALS:
                log.warning("%s: engine packet dropped (%s)%s", self.environ.get("REMOTE_ADDR", "?"), problem,
                            "; further ones are only counted" if self.refused_packets == LOGGED_REFUSALS else "")


def engine_packet_problem(message) -> str:
    """Why engineio could not decode this WebSocket message as an engine packet ('' if it can).

    The simulator sends text packets only: a digit (the packet type) and a text (`42[...]`).
    engineio decodes the text after the type as JSON when it can, so `4[[[[...` raises
    RecursionError there; a binary frame that is not UTF-8 raises UnicodeDecodeError; `b4...`
    is base64. Those are tried here with every exception caught."""
    if isinstance(message, (bytes, bytearray, memoryview)):
        return f"binary frame of {len(message)} bytes (the simulator sends text frames only)"
    if isinstance(message, NotUtf8Text):
        return f"text frame of {len(message)} characters that is not UTF-8"
    if not message:
        return "empty frame"
    if message[0] != "b" and (len(message) == 1 or "0" <= message[1] <= "9"):
        return ""          # type + a digit-led text (e.g. 42[...]): engineio's JSON attempt cannot nest
    try:
        _eio_packet.Packet(encoded_packet=message)
    except Exception as exc:  # noqa: BLE001 - RecursionError, binascii.Error, ...: all mean "cannot decode"
        return f"engineio cannot decode it: {type(exc).__name__}"
    return ""


_EVENT_NAME_AT = re.compile(r"[25](?:\d+-)?(?:/[^,\[\"]*,)?\d*\s*\[\s*\"")


def names_telemetry(packet_text: str) -> bool:
    """Whether a Socket.IO packet that could not be used may be a telemetry, so that it is
    answered: an event packet (`2...` or `5...`) with a body whose event name, wherever it is,
    is `telemetry` or cannot be read. An empty event (`2`) or another packet type is not."""
    if packet_text[:1] not in ("2", "5") or len(packet_text) < 2:
        return False
    m = _EVENT_NAME_AT.match(packet_text)
    if m is None:
        return True                        # a body, but no readable name: it may be one
    try:
        name, _ = json.decoder.scanstring(packet_text, m.end())
    except (ValueError, RecursionError):
        return True
    return name == "telemetry"


def capped_websocket_class(settings: TransportSettings) -> type[CappedWebSocket]:
    return type("CappedWebSocket", (CappedWebSocket,), {"settings": settings})


def websocket_wsgi_class(settings: TransportSettings, server: "SimulatorSocketServer | None" = None) -> type:
    """engineio's eventlet WebSocket WSGI handler for one server: frame cap, CappedWebSocket,
    TCP_NODELAY; with `server`, its WebSocket admission and open/close hooks."""
    ws_class = capped_websocket_class(settings)

    class CappedWebSocketWSGI(_eio_eventlet.WebSocketWSGI):
        def __init__(self, handler, *args, **kwargs):
            kwargs["max_frame_length"] = settings.max_message_bytes
            sid = getattr(getattr(handler, "__self__", None), "sid", None)   # engineio's Socket
            self._upgraded = False

            def run(ws):
                if server is not None and sid is not None and not server.websocket_opened(sid, ws):
                    ws.close(close_data=(1013, "too many sessions; try again later"))
                    return []
                try:
                    return handler(ws)
                finally:
                    if server is not None and sid is not None:
                        server.websocket_closed(sid)

            super().__init__(run, *args, **kwargs)

        def __call__(self, environ, start_response):
            try:
                sock = environ["eventlet.input"].get_socket()
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                # A bounded send buffer (the kernel would grow it to 4 MB): a client that does
                # not read is found within send_timeout_s of ~1,000 replies, not of 4 MB of them,
                # and holds that much kernel memory at most.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, settings.websocket_send_buffer_bytes)
            except (KeyError, AttributeError, OSError) as exc:
                log.debug("TCP_NODELAY / SO_SNDBUF not set: %s", exc)
            try:
                return super().__call__(environ, start_response)
            except Exception:  # noqa: BLE001
                if not self._upgraded:
                    raise               # still HTTP: an error response is right
                # The WebSocket is up: an HTTP 500 written into it would be garbage to the client.
                log.warning("WebSocket of %s ended on an error", environ.get("REMOTE_ADDR", "?"), exc_info=True)
                eventlet.wsgi.WSGI_LOCAL.already_handled = True
                return []

        def _handle_hybi_request(self, environ):
            ws = super()._handle_hybi_request(environ)
            ws.__class__ = ws_class      # same object and state, our receive path
            self._upgraded = True
            return ws

    return CappedWebSocketWSGI


class _HeaderTimeout(BaseException):
    """The request head did not arrive in time (raised by GuardedHttpProtocol's timer)."""


class _RequestTimeout(BaseException):
    """A non-WebSocket request took longer than request_timeout_s (GuardedHttpProtocol's timer)."""


class SendError(OSError):
    """A reply could not be written whole to a WebSocket (an error or send_timeout_s): that
    WebSocket has been closed, since the bytes already written may end mid-frame."""


def _is_websocket_request(environ) -> bool:
    path = environ.get("PATH_INFO", "")
    return ((path == "/socket.io" or path.startswith("/socket.io/"))
            and environ.get("HTTP_UPGRADE", "").lower() == "websocket")


class GuardedHttpProtocol(eventlet.wsgi.HttpProtocol):
    """eventlet.wsgi's HttpProtocol with limits: at most settings.max_connections served at once;
    when full, the connection that has waited longest for its request head makes room, else the
    oldest non-WebSocket request, else the newcomer gets 503. A request line + headers that take
    longer than settings.header_timeout_s (idle, half-open or drip-fed connections) and a
    non-WebSocket request that takes longer than settings.request_timeout_s close the
    connection; a request body is never drained (the connection closes after the response).

    `settings` and the bookkeeping below are class attributes: http_protocol_class() makes one
    subclass per server, so that two servers in one process never share them."""
    settings: TransportSettings = TransportSettings()
    active = 0          # connections being served (class-wide: one class per server)
    refused = 0
    waiting: dict = {}  # connections still waiting for a request head, oldest first
    busy: dict = {}     # connections in a non-WebSocket request (head read), oldest first
    _counted = False    # this connection holds one of the served slots
    _head_timer = None
    _request_timer = None

    def handle(self):
        cls = type(self)
        if cls.active >= self.settings.max_connections:
            cls._make_room()
        if cls.active >= self.settings.max_connections:
            self._refuse()
            return
        cls.active += 1
        self._counted = True
        try:
            super().handle()
        finally:
            if self._counted:
                cls.active -= 1

    @classmethod
    def _make_room(cls) -> None:
        """Full: the connection that has waited longest without sending a request makes room, so
        that idle or half-open sockets cannot lock a simulator out; then the oldest plain HTTP
        request (a dripped body, a slow reader of /status). A WebSocket is never displaced here
        (max_websockets decides among those)."""
        pool = cls.waiting or cls.busy
        if not pool:
            return
        oldest = next(iter(pool.values()))
        pool.pop(id(oldest), None)
        greenio.shutdown_safe(oldest.connection)
        if oldest._counted:
            oldest._counted = False     # its slot is free now, not when its greenthread next runs
            cls.active -= 1

    def _refuse(self) -> None:
        """503 to this connection (every slot holds a WebSocket or a request that just began)."""
        cls = type(self)
        cls.refused += 1
        if cls.refused <= LOGGED_REFUSALS or cls.refused % 1000 == 0:
            log.warning("%d connections already: %s refused (%d so far)", cls.active,
                        self.client_address[0] if self.client_address else "?", cls.refused)
        try:
            self.connection.sendall(b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\n"
                                    b"Content-Length: 0\r\n\r\n")
        except OSError:
            pass
        self.close_connection = True

    def handle_one_request(self):
        cls = type(self)
        settings = self.settings
        self._head_timer = eventlet.Timeout(settings.header_timeout_s, _HeaderTimeout())
        cls.waiting[id(self)] = self
        try:
            super().handle_one_request()
        except _HeaderTimeout:
            log.debug("%s: no complete request head in %.0f s; closed", self.client_address,
                      settings.header_timeout_s)
            self.close_connection = True
        except _RequestTimeout:
            log.warning("%s: request not done in %.0f s; closed", self.client_address[0] if
                        self.client_address else "?", settings.request_timeout_s)
            self.close_connection = True
        finally:
            self._head_timer.cancel()
            if self._request_timer is not None:
                self._request_timer.cancel()
                self._request_timer = None
            cls.waiting.pop(id(self), None)
            cls.busy.pop(id(self), None)

    def get_environ(self):
        cls = type(self)
        if self._head_timer is not None:
            self._head_timer.cancel()      # the head is complete: now the request's own deadline
        cls.waiting.pop(id(self), None)
        environ = super().get_environ()
        if not _is_websocket_request(environ):
            self._request_timer = eventlet.Timeout(self.settings.request_timeout_s, _RequestTimeout())
            cls.busy[id(self)] = self
            if environ.get("CONTENT_LENGTH", "0") not in ("", "0") or "chunked" in \
                    environ.get("HTTP_TRANSFER_ENCODING", "").lower():
                # No route reads a body: answer, then close instead of draining it (a body
                # dripped one byte at a time would hold the connection for as long as it lasts).
                self.close_connection = 1
        return environ


def http_protocol_class(settings: TransportSettings) -> type[GuardedHttpProtocol]:
    """GuardedHttpProtocol for one server: its settings, its own counts and queues."""
    return type("GuardedHttpProtocol", (GuardedHttpProtocol,),
                {"settings": settings, "active": 0, "refused": 0, "waiting": {}, "busy": {}})


class SimulatorSocketServer(socketio.Server):
    """The server side of the simulator's Socket.IO connection (python-socketio 4.6.1).

    Handlers run synchronously (async_handlers=False: no greenlet per frame). A handler that
    raised would make engineio drop the connection, so handlers must not raise.
    on_unparseable_telemetry(sid, why): a packet that may be a telemetry but cannot be used (the
    callback answers and paces it: a faults.BAD_PACKET); other unparseable packets are paced here.
    on_websocket_open(sid, environ): a WebSocket is up for sid (admitted under max_websockets).
    """

    def __init__(self, settings: TransportSettings,
                 on_unparseable_telemetry: Callable[[str, str], None] | None = None,
                 on_websocket_open: Callable[[str, dict], None] | None = None):
        super().__init__(async_mode="eventlet", async_handlers=False, logger=False,
                         engineio_logger=False, cors_allowed_origins="*",  # the HTTP guard decides
                         max_http_buffer_size=settings.max_message_bytes, allow_upgrades=False)
        self.settings = settings
        self.on_unparseable_telemetry = on_unparseable_telemetry
        self.on_websocket_open = on_websocket_open
        self.websockets: dict[str, CappedWebSocket] = {}    # open WebSockets, oldest first
        self.last_telemetry: dict[str, float] = {}          # sid -> time.monotonic() of its last telemetry
        self.refused_websockets = 0
        # engineio keeps its driver table shared between servers: give this one its own copy.
        self.eio._async = dict(self.eio._async, websocket=websocket_wsgi_class(settings, self))

    # ------------------------------------------------------------------ WebSocket sessions
    def websocket_opened(self, sid: str, ws) -> bool:
        """Admit a new WebSocket (False: refuse it, the caller closes it with 1013). When
        max_websockets are open, the session whose last telemetry is the oldest (never one first)
        is closed to make room, unless it is streaming (a telemetry in the last streaming_s):
        a simulator that drives is never displaced, the newcomer is refused instead."""
        if len(self.websockets) >= self.settings.max_websockets:
            recent = time.monotonic() - self.settings.streaming_s
            idle = [s for s in self.websockets if self.last_telemetry.get(s, -math.inf) < recent]
            victim = min(idle, key=lambda s: self.last_telemetry.get(s, -math.inf), default=None)
            if victim is None:
                self.refused_websockets += 1
                if self.refused_websockets <= LOGGED_REFUSALS or self.refused_websockets % 1000 == 0:
                    log.warning("%d WebSocket sessions open, all streaming: a new one refused (1013; %d so far)",
                                len(self.websockets), self.refused_websockets)
                return False
            log.warning("%d WebSocket sessions open: closing %s (least recently driving) for a new one",
                        len(self.websockets), victim)
            old = self.websockets.pop(victim)
            greenio.shutdown_safe(old.socket)        # its reader sees the end and closes the session
        self.websockets[sid] = ws
        if self.on_websocket_open is not None:
            self.on_websocket_open(sid, self.environ.get(sid) or getattr(ws, "environ", {}))
        return True

    def websocket_closed(self, sid: str) -> None:
        self.websockets.pop(sid, None)
        self.last_telemetry.pop(sid, None)

    def websocket_is_open(self, sid: str) -> bool:
        return sid in self.websockets

    def send_event_now(self, sid: str, event: str, payload) -> bool:
        """Write `42["event",payload]` to sid's WebSocket right now, from the calling greenlet
        (False when sid has no open WebSocket). emit() only queues the packet for engineio's
        writer greenlet, and until that one runs, any other connection's work (a hostile
        client's packets included) goes first; a small frame written here leaves at once."""
        ws = self.websockets.get(sid)
        if ws is None:
            return False
        text = _sio_packet.Packet(_sio_packet.EVENT, data=[event, payload], namespace="/").encode()
        timer = eventlet.Timeout(self.settings.send_timeout_s)
        try:
            ws.send("4" + text)
        except eventlet.Timeout as exc:
            if exc is not timer:
                raise
            self._drop_websocket(sid, ws)
            raise SendError(f"not written in {self.settings.send_timeout_s:g} s (a client that does not read); "
                            "WebSocket closed") from None
        except OSError as exc:
            self._drop_websocket(sid, ws)
            raise SendError(f"{exc.strerror or exc}; WebSocket closed") from None
        finally:
            timer.cancel()
        return True

    def _drop_websocket(self, sid: str, ws) -> None:
        """Close sid's WebSocket after a failed send: part of a frame may be on the wire, so
        nothing more may be written to it (its reader ends the session)."""
        self.websockets.pop(sid, None)
        greenio.shutdown_safe(ws.socket)

    # ------------------------------------------------------------------ packets
    def _handle_event(self, sid, namespace, id, data):
        # A client that left '/' (a '41' packet) and still sends events is joined again, as at
        # connect: the simulator never sends CONNECT, and every telemetry gets a reply.
        if (namespace or "/") == "/" and not self.manager.is_connected(sid, "/") and sid in self.environ:
            log.info("%s: event outside the default namespace; joining it again", sid)
            self._handle_connect(sid, "/")
        if data and data[0] == "telemetry":
            self.last_telemetry[sid] = time.monotonic()
        return super()._handle_event(sid, namespace, id, data)

    def _handle_eio_message(self, sid, data):
        """socketio's dispatch, with the packet decoded here: any exception while decoding
        (RecursionError from deep JSON included) refuses that one packet; binary packets are
        refused (socketio would keep them waiting for attachments, and every later packet of
        the connection would be taken for one)."""
        if not isinstance(data, str):
            return self._refuse(sid, data, "not a text Socket.IO packet")
        if data[:1] in ("5", "6"):
            return self._refuse(sid, data, "binary Socket.IO packet (the simulator sends none)")
        try:
            pkt = _sio_packet.Packet(encoded_packet=data)
        except Exception as exc:  # noqa: BLE001 - whatever the decoder raises, the packet is unusable
            return self._refuse(sid, data, f"{type(exc).__name__}: {str(exc)[:80]}")
        kind = pkt.packet_type
        if kind == _sio_packet.CONNECT:
            self._handle_connect(sid, pkt.namespace)
        elif kind == _sio_packet.DISCONNECT:
            self._handle_disconnect(sid, pkt.namespace)
        elif kind == _sio_packet.EVENT:
            if not (isinstance(pkt.data, list) and pkt.data and isinstance(pkt.data[0], str)):
                return self._refuse(sid, data, "event is not [name, ...]")
            self._handle_event(sid, pkt.namespace, pkt.id, pkt.data)
        elif kind == _sio_packet.ACK:
            self._handle_ack(sid, pkt.namespace, pkt.id, pkt.data)
        else:
            self._refuse(sid, data, f"unexpected Socket.IO packet type {kind!r}")

    def pace_bad_packet(self, sid: str) -> None:
        """Count one unusable packet of sid (BadPacketPacer: a flood of them is slowed down)."""
        ws = self.websockets.get(sid)
        if ws is not None:
            ws.pace_bad_packet()

    def _refuse(self, sid, data, why: str) -> None:
        text = data if isinstance(data, str) else ""
        shown = printable(text, 80) if text else f"<{type(data).__name__}>"
        log.warning("%s: unparseable Socket.IO packet (%s): %s", sid, printable(why, 120), shown)
        if self.on_unparseable_telemetry is not None and text and names_telemetry(text):
            self.on_unparseable_telemetry(sid, printable(why, 120))   # a frame fault: paced by its kind
        else:
            self.pace_bad_packet(sid)
