"""The live dashboard of a running drive server: GET / (the page) and what it polls.

    GET /                      the page (drive_server/dashboard_page.py: HTML, its CSS and JS)
    GET /dashboard.json        the numbers: steering, speed, throttle and the controller's terms,
                               latency (recent p50/p99 and the last LATENCY_POINTS values), frames/s,
                               errors and the last error text, run time, connections, checkpoint
        ?pictures=SEQ|none     ... and, when the latest pictures are of a newer frame than SEQ,
                               those two pictures as data URLs (what the page asks at most once
                               per PICTURE_MS; new pictures are made at most once per PICTURE_MS)
    GET /dashboard/camera.jpg?seq=N   frame N's image exactly as the simulator sent it
    GET /dashboard/input.bmp?seq=N    frame N as the network sees it: models.core.preprocess
                                      decode_jpeg + crop_resize (the pilot's own preprocessing)

Cost to the control loop (docs/server.md, "Dashboard"): on every frame the server calls
observe() **after** the reply has been sent; it keeps references (the telemetry dict and the
FrameRecord) and the frame's number in the server's own count (RunStats: the dashboard counts
no frame itself), nothing else: no decoding, no copy, no encoding. Work happens only
when a page asks: a JSON poll reads one read-only server snapshot (drive_server.snapshot: the
dashboard holds no server); the camera picture is the frame's own base64 text from the
telemetry (or its bytes, base64-decoded), never re-encoded; the model input is decoded,
preprocessed and written as a BMP (lossless, no compression: 0.1 ms against 1.2 ms for PNG here)
in a native thread (eventlet.tpool: OpenCV releases the GIL) at nice 19, so the hub that answers
the simulator never waits for it; a picture is made at most once per frame and at
most once per PICTURE_MS however many pages watch, and the numbers' JSON at most once per
STATE_CACHE_S. The page polls, and not at all while hidden (why polling and not SSE or a
Socket.IO namespace: docs/server.md, "Dashboard").

Safety: everything sits behind the same drive_server.httpguard.OriginGuard as the Socket.IO
path (loopback Host, same-machine Origin); the page is static, fills in every value with
textContent (client-sent text never becomes markup) and is served with a Content-Security-Policy
that allows only its own script and style.
"""
from __future__ import annotations

import base64
import collections
import json
import logging
import os
import socket
import threading
import time
from typing import Callable

import cv2

from drive_server import protocol
# POLL_MS and PICTURE_MS are defined beside the page that polls at those rates
from drive_server.dashboard_page import PAGE_CSS, PAGE_HTML, PAGE_JS, PICTURE_MS, POLL_MS
from drive_server.snapshot import ServerSnapshot
from drive_server.stats import STAGES
from models.core.preprocess import FRAME_HEIGHT, FRAME_WIDTH, crop_resize, decode_jpeg
from models.core.vehicle import MAX_STEER_ANGLE_DEG

log = logging.getLogger("drive_server")

#: /dashboard.json answers (the numbers) are reused for this long (s): many pages, or a client
#: polling in a loop, cost one answer per STATE_CACHE_S.
STATE_CACHE_S = 0.05
#: Latency values in the sparkline.
LATENCY_POINTS = 150
#: Frames a page may still ask for by number (the ones it was told about most recently).
PINNED_FRAMES = 8

CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
COMMON_HEADERS = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                  "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY"}


def _r(value, digits: int = 4):
    return None if value is None else round(float(value), digits)


def _finite(obj):
    """obj with every NaN or infinity replaced by None (strict JSON)."""
    if isinstance(obj, float):
        return obj if obj == obj and abs(obj) != float("inf") else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def model_input_bmp(jpeg: bytes, spec) -> bytes:
    """The model's input image of one frame, as an uncompressed BMP (lossless and nearly free to
    write): decode_jpeg + crop_resize, the functions the pilot's preprocessing is made of. A YUV
    model's planes are shown as R, G, B (what it sees)."""
    img = crop_resize(decode_jpeg(jpeg), spec)
    ok, bmp = cv2.imencode(".bmp", img[..., ::-1])
    if not ok:
        raise ValueError("BMP encoding failed")
    return bmp.tobytes()


def _no_delay(environ) -> None:
    """TCP_NODELAY on this HTTP connection (as transport.py does for WebSockets): a 40 KB picture
    written in two pieces otherwise waits ~40 ms for the browser's delayed ACK (Nagle)."""
    try:
        environ["eventlet.input"].get_socket().setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except (KeyError, AttributeError, OSError):
        pass


def _image_type(data: bytes) -> str:
    if data[:2] == b"BM":
        return "image/bmp"
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


class Dashboard:
    """The page's view of one drive server: what snapshot() (DriveServer.snapshot, a read-only
    drive_server.snapshot.ServerSnapshot) says, the frames observe() is handed, and the model
    inputs made with `spec` (the checkpoint's PreprocessSpec). It holds no server."""

    def __init__(self, snapshot: "Callable[[int], ServerSnapshot] | None", spec, *, offload=None):
        self._snapshot = snapshot
        self.spec = spec
        self._latest = None             # (seq, sid, FrameRecord) of the last answered frame
        self._image = None              # (seq, sid, telemetry dict) of the last frame that was steered on
        self._pinned: collections.OrderedDict = collections.OrderedDict()   # seq -> (sid, dict)
        self._input_img: tuple[int, bytes, str] | None = None   # (seq, BMP, its base64)
        self._camera: tuple[int, bytes] | None = None
        self._pictures: dict | None = None      # the latest pictures handed to pages (seq, data URLs)
        self._render_lock = threading.Lock()
        self._render_at = -1e9                  # time.monotonic() of the last model-input render
        self._state_cache: tuple[float, dict, bytes] | None = None
        self._last_error_from = None            # (sid, time.monotonic()) of the newest error frame (its text: RunStats)
        self._niced_threads: set[int] = set()
        self._fps_samples: collections.deque = collections.deque(maxlen=64)
        self.renders = 0                # model inputs decoded + preprocessed + encoded for pages
        self.camera_served = 0          # camera images handed out (base64-decoded, never re-encoded)
        self.polls = 0
        if offload is None:
            from eventlet import tpool
            offload = tpool.execute
        self._offload = offload

    # ------------------------------------------------------------------ the frame path
    def observe(self, sid: str, args, rec, seq: int) -> None:
        """Called once per answered telemetry, after its reply went out: references only.
        seq: the frame's number in the server's count of answered frames (its server-wide
        RunStats, which counted it just before: the dashboard counts nothing itself)."""
        self._latest = (seq, sid, rec)
        if rec.error:
            self._last_error_from = (sid, time.monotonic())
        elif args and rec.event == "steer":
            self._image = (seq, sid, args[0])

    # ------------------------------------------------------------------ what a poll returns
    def state(self, pictures_shown: str | None = None) -> dict:
        """The numbers; with pictures_shown (the seq of the pictures the page has, or 'none'),
        also the latest pictures as data URLs when they are of a newer frame (new pictures are
        made at most once per PICTURE_MS)."""
        out = dict(self._numbers()[0])
        pictures = self.pictures_for(pictures_shown)
        if pictures is not None:
            out["pictures"] = pictures
        return out

    def state_json(self, pictures_shown: str | None = None) -> bytes:
        """state() as the JSON bytes a poll gets; the numbers' JSON is reused for STATE_CACHE_S."""
        _, body = self._numbers()
        pictures = self.pictures_for(pictures_shown)
        if pictures is None:
            return body
        return body[:-1] + b', "pictures": ' + json.dumps(pictures).encode("ascii") + b"}"

    def _numbers(self) -> tuple[dict, bytes]:
        self.polls += 1
        now = time.monotonic()
        cached = self._state_cache
        if cached is not None and now - cached[0] < STATE_CACHE_S:
            return cached[1], cached[2]
        numbers = self._compute_numbers(now)
        try:
            body = json.dumps(numbers, allow_nan=False).encode("utf-8")
        except ValueError:        # a non-finite number somewhere: JSON has none, the page shows "–"
            body = json.dumps(_finite(numbers), allow_nan=False).encode("utf-8")
        self._state_cache = (now, numbers, body)
        return numbers, body

    def _compute_numbers(self, now: float) -> dict:
        snap = self._snapshot(LATENCY_POINTS)
        totals = snap.totals
        fps = self._frames_per_s(now, totals["telemetry_total"])
        latest, image = self._latest, self._image
        if image is not None:
            self._pin(image)          # a script told image_seq can fetch that frame's pictures
        rec = latest[2] if latest else None
        conn = snap.connection(latest[1]) if latest else None
        model = snap.model
        spec = model.spec
        h, w = spec.input_hw
        reported = rec.telemetry_steering_deg if rec is not None else None
        out = {
            "server": {"listening": snap.listening, "uptime_s": totals["uptime_s"],
                       "target_speed_mph": snap.target_speed_mph, "poll_ms": POLL_MS},
            "model": {"checkpoint": model.checkpoint, "arch": model.arch, "runtime": model.runtime,
                      "device": model.device, "threads": model.threads,
                      "input": [w, h], "color_space": spec.color_space,
                      "crop": {"top": spec.crop_top, "bottom": spec.crop_bottom, "left": spec.crop_left,
                               "right": spec.crop_right}, "frame": [FRAME_WIDTH, FRAME_HEIGHT]},
            "totals": {k: totals[k] for k in ("telemetry_total", "steer_replies", "manual_replies", "errors_total")},
            "connections_total": snap.connections_total,
            "frames_per_s": _r(fps, 1),
            "errors": totals["errors_total"],
            "last_error": totals["last_error"],
            "last_error_from": self._error_origin(now, snap),
            "log_faults": snap.log_faults_total,          # writes the disk refused (run logs)
            "last_log_fault": snap.last_log_fault,
            "latency_ms": {"p50": totals["latency_ms_p50_recent"], "p99": totals["latency_ms_p99_recent"],
                           "recent": [round(v, 3) for v in snap.recent_latencies_ms]},
            "frame": None,
            "image_seq": image[0] if image else None,
            "connections": [c.as_dict() for c in snap.connections],
            "dashboard": {"renders": self.renders, "camera_served": self.camera_served, "polls": self.polls,
                          "picture_ms": PICTURE_MS},
        }
        if rec is not None:
            out["frame"] = {
                # seq: the server's count (every connection); number: this connection's frame, as in
                # its row of the table, its run log's `frame` column and its frames/ file names
                "seq": latest[0], "number": conn.frames if conn is not None else None,
                "sid": latest[1], "event": rec.event, "time_s": _r(rec.time_s, 3),
                "error": rec.error,
                "steering": {"predicted": _r(rec.predicted_steering), "sent": _r(rec.sent_steering),
                             "reported": _r(reported / MAX_STEER_ANGLE_DEG) if reported is not None else None,
                             "reported_deg": _r(reported, 3)},
                "speed_mph": _r(rec.speed_mph, 3),
                "throttle": {"sent": _r(rec.sent_throttle), "p_term": _r(rec.p_term), "i_term": _r(rec.i_term),
                             "reported": _r(rec.telemetry_throttle)},
                "latency_ms": _r(rec.latency_ms, 3),
                "stages_ms": {s: _r(getattr(rec, f"{s}_ms"), 3) for s in STAGES},
                "run_time_s": conn.run_time_s if conn is not None else None,
            }
        return out

    def _error_origin(self, now: float, snap: ServerSnapshot) -> dict | None:
        """Which connection the last error came from, how long ago, and whether it is still connected."""
        last = self._last_error_from
        if last is None:
            return None
        sid, at = last
        return {"sid": sid, "age_s": round(now - at, 1), "connected": snap.connection(sid) is not None}

    def pictures_for(self, pictures_shown: str | None) -> dict | None:
        """The pictures for a page that shows those of frame `pictures_shown` ('none': none yet):
        the latest ones handed out if they are newer, new ones if PICTURE_MS has passed, else
        None (the page keeps what it has)."""
        if pictures_shown is None:
            return None
        try:
            shown = int(pictures_shown)
        except ValueError:
            shown = 0               # 'none' (or junk): the page has no pictures
        image = self._image
        if image is None or image[0] <= shown:
            return None
        current = self._pictures
        if current is None or time.monotonic() - self._render_at >= PICTURE_MS / 1e3:
            made = self._make_pictures(image)
            current = made or current
        if current is None or current["seq"] <= shown:
            return None
        return current

    def _make_pictures(self, image) -> dict | None:
        """Frame `image`'s camera picture (the telemetry's own base64: no decode, no encode) and
        its model input (rendered once, in a native thread), as data URLs. When a render of
        another frame came less than PICTURE_MS ago (another page, /dashboard/input.bmp), the
        pictures are of that frame: the two always show the same frame."""
        seq, _, data = image
        self._pin(image)
        rendered = self.model_input(seq)
        if rendered is None:
            return None
        if rendered[0] != seq:
            entry = self._pinned.get(rendered[0])
            if entry is None:
                return None
            seq, data = rendered[0], entry[1]
        camera_b64 = data["image"]
        self.camera_served += 1
        head = base64.b64decode(camera_b64[:12])
        self._pictures = {"seq": seq, "camera": f"data:{_image_type(head)};base64,{camera_b64}",
                          "input": f"data:image/bmp;base64,{rendered[2]}"}
        return self._pictures

    def _frames_per_s(self, now: float, frames: int) -> float | None:
        samples = self._fps_samples
        samples.append((now, frames))
        while len(samples) > 2 and now - samples[1][0] >= 1.0:   # keep >= 1 s of history, no more
            samples.popleft()
        t0, f0 = samples[0]
        if now - t0 < 0.2:
            return None
        return (frames - f0) / (now - t0)

    def _pin(self, image) -> None:
        seq, sid, data = image
        if seq not in self._pinned:
            self._pinned[seq] = (sid, data)
            while len(self._pinned) > PINNED_FRAMES:
                self._pinned.popitem(last=False)

    def _frame_bytes(self, seq: int | None) -> tuple[int, bytes] | None:
        """(seq, the JPEG as received) of pinned frame seq, else of the latest usable frame."""
        entry = self._pinned.get(seq) if seq is not None else None
        if entry is None:
            if self._image is None:
                return None
            seq, _, data = self._image
        else:
            data = entry[1]
        try:
            return seq, protocol.parse_telemetry(data).jpeg
        except protocol.ProtocolError:       # it was steered on, so it parsed once; be safe anyway
            return None

    # ------------------------------------------------------------------ images, on request only
    def camera(self, seq: int | None) -> tuple[int, bytes] | None:
        cached = self._camera
        if cached is not None and cached[0] == seq:
            return cached
        found = self._frame_bytes(seq)
        if found is not None:
            self._camera = found
            self.camera_served += 1
        return found

    def model_input(self, seq: int | None) -> tuple[int, bytes, str] | None:
        """(seq, BMP, base64 of the BMP) of frame seq's model input (the latest frame when seq is
        not pinned). At most one render per PICTURE_MS for all clients together: a request
        sooner gets the last rendered frame (its seq says which)."""
        cached = self._input_img
        if cached is not None and (cached[0] == seq or
                                   time.monotonic() - self._render_at < PICTURE_MS / 1e3):
            return cached
        found = self._frame_bytes(seq)
        if found is None:
            return cached
        seq, jpeg = found
        self._render_at = time.monotonic()
        rendered = self._offload(self._render, seq, jpeg)
        if rendered is None:
            return cached
        self._input_img = (seq, *rendered)
        return self._input_img

    def _render(self, seq: int, jpeg: bytes) -> tuple[bytes, str] | None:
        """In a native thread at the lowest CPU priority (the frame path comes first): one render
        per frame, however many pages ask at once; the base64 text is made here too."""
        self._lower_priority()
        with self._render_lock:
            cached = self._input_img
            if cached is not None and cached[0] == seq:
                return cached[1], cached[2]
            try:
                img = model_input_bmp(jpeg, self.spec)
            except Exception:  # noqa: BLE001 - a page must never take the server down
                log.warning("dashboard: could not render frame %d", seq, exc_info=True)
                return None
            self.renders += 1
            return img, base64.b64encode(img).decode("ascii")

    def _lower_priority(self) -> None:
        """Nice 19 for the calling native thread (Linux: a thread's own priority), once per thread.
        The server's only eventlet.tpool user is this dashboard, so only picture work runs niced;
        frame-path work offloaded to tpool later would need a pool of its own."""
        tid = threading.get_native_id()
        if tid in self._niced_threads:
            return
        self._niced_threads.add(tid)
        try:
            os.setpriority(os.PRIO_PROCESS, tid, 19)
        except (AttributeError, OSError):        # not Linux, or not allowed: the render still works
            pass

    # ------------------------------------------------------------------ Flask routes
    def register(self, app) -> None:
        from flask import Response, request

        def respond(body, mimetype: str, **extra) -> Response:
            resp = Response(body, mimetype=mimetype)
            resp.headers.update(COMMON_HEADERS)
            resp.headers.update(extra)
            return resp

        def seq_arg() -> int | None:
            try:
                return int(request.args["seq"])
            except (KeyError, ValueError):
                return None

        def image(found) -> Response:
            _no_delay(request.environ)
            if found is None:
                return respond(b"no frame yet\n", "text/plain", **{"X-Frame-Seq": ""}), 404
            seq, data = found
            return respond(data, _image_type(data), **{"X-Frame-Seq": str(seq)})

        def state():
            _no_delay(request.environ)
            return respond(self.state_json(request.args.get("pictures")), "application/json")

        app.add_url_rule("/dashboard.json", "dashboard_json", state)
        app.add_url_rule("/dashboard.js", "dashboard_js",
                         lambda: respond(PAGE_JS, "text/javascript"))
        app.add_url_rule("/dashboard.css", "dashboard_css",
                         lambda: respond(PAGE_CSS, "text/css"))
        app.add_url_rule("/dashboard/camera.jpg", "dashboard_camera", lambda: image(self.camera(seq_arg())))
        app.add_url_rule("/dashboard/input.bmp", "dashboard_input",
                         lambda: image((lambda r: r[:2] if r else None)(self.model_input(seq_arg()))))

    def page(self):
        from flask import Response

        resp = Response(PAGE_HTML, mimetype="text/html")
        resp.headers.update(COMMON_HEADERS)
        resp.headers["Content-Security-Policy"] = CSP
        return resp
