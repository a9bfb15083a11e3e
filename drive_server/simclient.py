"""A client that talks to a drive server exactly like the Unity simulator does.

Raw WebSocket to /socket.io/?EIO=4&transport=websocket (no HTTP polling, no upgrade, no Origin
header), reads the engine OPEN packet, sends an engine PING, and **never** sends the Socket.IO
CONNECT packet (``40``). Used by the tests, the replay client, the benchmark and the built-in
simulator. Never replace it by socketio.Client: that one sends CONNECT, the real simulator does not.
"""
from __future__ import annotations

import json
import logging
import socket
import time

import websocket  # websocket-client

from drive_server import protocol

log = logging.getLogger(__name__)

SOCKETIO_PATH = "/socket.io/?EIO=4&transport=websocket"
#: The Unity client's ping thread period. engineio 3.x closes a session that has not pinged for
#: pingInterval + 5 s (30 s), so a client that only pinged at connect would be dropped.
DEFAULT_PING_INTERVAL_S = 25.0


class SimulatorClient:
    """Blocking simulator-side client of a drive server.

        with SimulatorClient(port=4567) as sim:
            sim.send_telemetry(protocol.format_telemetry(0.0, 0.0, 0.0, jpeg))
            event, data = sim.receive_command()      # ('steer', {...}) or ('manual', {})
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 4567, timeout_s: float = 5.0):
        self.host = host
        self.port = int(port)
        self.timeout_s = float(timeout_s)
        self.ws: websocket.WebSocket | None = None
        self.sid: str | None = None
        self.open_packet: dict | None = None
        self.pongs_received = 0
        self.pings_answered = 0
        self.pings_sent = 0
        self.ping_interval_s = DEFAULT_PING_INTERVAL_S
        self._last_ping_s = time.monotonic()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}{SOCKETIO_PATH}"

    def connect(self, early_telemetry: dict[str, str] | None = None) -> "SimulatorClient":
        """Open the WebSocket, read the engine OPEN packet, send an engine PING ('2').

        early_telemetry: sent right after the WebSocket opens, before the OPEN packet is read,
        as the Unity client's first `open` handler does. Never sends a CONNECT packet.
        """
        try:
            self.ws = websocket.create_connection(
                self.url, timeout=self.timeout_s, suppress_origin=True,
                enable_multithread=False, skip_utf8_validation=True,
                sockopt=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),))
        except (OSError, websocket.WebSocketException) as exc:
            raise ConnectionError(f"cannot open {self.url}: {exc}") from exc
        if early_telemetry is not None:
            self.send_telemetry(early_telemetry)
        deadline = time.monotonic() + self.timeout_s
        while self.open_packet is None:
            text = self._recv_text(deadline)
            if text.startswith(protocol.EIO_OPEN):
                self.open_packet = json.loads(text[1:])
                self.sid = self.open_packet.get("sid")
                interval_ms = self.open_packet.get("pingInterval")
                if isinstance(interval_ms, (int, float)) and interval_ms > 0:
                    self.ping_interval_s = min(DEFAULT_PING_INTERVAL_S, interval_ms / 1000.0)
        self.send_ping()
        return self

    def send_telemetry(self, fields: dict[str, str]) -> None:
        """Send 42["telemetry",{...}] (fields as the simulator writes them: strings)."""
        self._ping_if_due()
        self.send_raw(protocol.encode_event("telemetry", fields))

    def send_raw(self, text: str | bytes) -> None:
        """Send one WebSocket frame as-is (text for str, binary for bytes): for tests."""
        if self.ws is None:
            raise ConnectionError("not connected")
        if isinstance(text, bytes):
            self.ws.send_binary(text)
        else:
            self.ws.send(text)

    def send_ping(self) -> None:
        """Engine.IO PING, as the simulator's ping thread sends at connect and every 25 s
        (sent automatically by send_telemetry and receive_command when due)."""
        self.send_raw(protocol.EIO_PING)
        self.pings_sent += 1
        self._last_ping_s = time.monotonic()

    def _ping_if_due(self) -> None:
        if self.open_packet is not None and time.monotonic() - self._last_ping_s >= self.ping_interval_s:
            self.send_ping()

    def receive_command(self, timeout_s: float | None = None) -> tuple[str, dict]:
        """Next event from the server: ('steer', {...}) or ('manual', {...}) or any other event.

        Answers server PINGs with PONG, counts PONGs, skips other packets (CONNECT '40', NOOP).
        Raises TimeoutError when nothing arrives within timeout_s (default: the client timeout),
        ConnectionError when the server closes the connection.
        """
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            text = self._recv_text(deadline)
            if text == protocol.EIO_PING or text.startswith(protocol.EIO_PING):
                self.ws.send(protocol.EIO_PONG + text[1:])
                self.pings_answered += 1
                continue
            if text.startswith(protocol.EIO_PONG):
                self.pongs_received += 1
                continue
            if text.startswith(protocol.EIO_CLOSE):
                raise ConnectionError("server sent an engine CLOSE")
            event = protocol.decode_event(text)
            if event is None:
                continue
            name, payload = event
            return name, payload if isinstance(payload, dict) else {"_": payload}

    def _recv_text(self, deadline: float) -> str:
        if self.ws is None:
            raise ConnectionError("not connected")
        while True:
            now = time.monotonic()
            remaining_s = deadline - now
            if remaining_s <= 0:
                raise TimeoutError(f"no message from {self.url} in time")
            wait_s = remaining_s
            if self.open_packet is not None:   # wake up to keep pinging while waiting
                wait_s = max(0.001, min(wait_s, self._last_ping_s + self.ping_interval_s - now))
            self.ws.settimeout(wait_s)
            try:
                opcode, data = self.ws.recv_data()
            except websocket.WebSocketTimeoutException:
                self._ping_if_due()
                continue
            except (websocket.WebSocketConnectionClosedException, ConnectionError) as exc:
                raise ConnectionError(f"connection to {self.url} closed: {exc}") from None
            except OSError as exc:
                raise ConnectionError(f"connection to {self.url} failed: {exc}") from None
            if opcode == websocket.ABNF.OPCODE_CLOSE:
                raise ConnectionError(f"connection to {self.url} closed by the server")
            if opcode == websocket.ABNF.OPCODE_TEXT:
                return data.decode("utf-8", errors="replace")
            if opcode == websocket.ABNF.OPCODE_BINARY:
                continue

    @property
    def connected(self) -> bool:
        return self.ws is not None and self.ws.connected

    def close(self) -> None:
        if self.ws is not None:
            try:
                self.ws.close(timeout=1.0)
            except (OSError, websocket.WebSocketException) as exc:
                log.debug("close: %s", exc)
            self.ws = None

    def __enter__(self) -> "SimulatorClient":
        if self.ws is None:
            self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
