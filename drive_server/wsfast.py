"""Faster, capped WebSocket receive for eventlet (used by the drive server).

eventlet's ``RFC6455WebSocket._apply_mask`` unmasks client frames one byte at a time
(``b''.join(bytes((data[i] ^ mask[...],)) for i in ...)``): about 3.5 ms for one 20 KB camera
frame on this machine, more than the whole rest of a frame's work. ``fast_apply_mask`` XORs the
whole buffer at once with numpy and gives the same bytes.

eventlet caps single frames (``max_frame_length``, 8 MiB by default), not whole messages: a
client could send an unbounded message in many fragments. ``install()`` also caps the total
size of a fragmented message. An oversize message closes that one connection with status 1009
(message too big); the server and other connections go on.
"""
from __future__ import annotations

import logging

import numpy as np
from eventlet import websocket as _ews

log = logging.getLogger(__name__)

_ORIGINAL_APPLY_MASK = _ews.RFC6455WebSocket.__dict__["_apply_mask"]
_ORIGINAL_RECV_FRAME = _ews.RFC6455WebSocket._recv_frame
original_apply_mask = _ORIGINAL_APPLY_MASK.__func__   # eventlet's per-byte version, for tests

DEFAULT_MAX_MESSAGE_BYTES = 1 << 20   # 1 MiB: ~35x a real 320x160 frame, 1 % of engineio's default


def fast_apply_mask(data, mask, length=None, offset=0) -> bytes:
    """Same contract as eventlet's _apply_mask: XOR data[:length] with the 4-byte mask,
    starting at mask position `offset`."""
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


_state = {"installed": False, "max_message_bytes": DEFAULT_MAX_MESSAGE_BYTES}


def _recv_frame_capped(self, message=None):
    # Each frame is checked against max_frame_length by eventlet before it is read; here the
    # sum over the fragments of one message is checked after each fragment.
    message = _ORIGINAL_RECV_FRAME(self, message)
    if not message.opcode & 8:
        total = sum(len(chunk) for chunk in message.data)
        limit = min(self.max_frame_length, _state["max_message_bytes"])
        if total > limit:
            raise _ews.FailedConnectionError(
                1009, f"Incoming message of {total} bytes is above the limit of {limit} bytes.")
    return message


def install(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> None:
    """Patch eventlet's RFC6455WebSocket in this process (idempotent)."""
    _state["max_message_bytes"] = int(max_message_bytes)
    if _state["installed"]:
        return
    _ews.RFC6455WebSocket._apply_mask = staticmethod(fast_apply_mask)
    _ews.RFC6455WebSocket._recv_frame = _recv_frame_capped
    _state["installed"] = True
    log.debug("eventlet WebSocket: whole-buffer unmasking, messages capped at %d bytes", max_message_bytes)


def uninstall() -> None:
    """Restore eventlet's original code (tests)."""
    _ews.RFC6455WebSocket._apply_mask = _ORIGINAL_APPLY_MASK
    _ews.RFC6455WebSocket._recv_frame = _ORIGINAL_RECV_FRAME
    _state["installed"] = False


def is_installed() -> bool:
    return _state["installed"]
