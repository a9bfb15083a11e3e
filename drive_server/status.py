"""Live counters of a running drive server, shown by GET / (HTML) and GET /status (JSON)."""
from __future__ import annotations

import collections
import html
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from drive_server.runlog import percentiles


@dataclass
class Counters:
    started_monotonic_s: float = field(default_factory=time.monotonic)
    connections_total: int = 0
    connected_clients: int = 0
    telemetry_total: int = 0
    steer_replies: int = 0
    manual_replies: int = 0
    errors_total: int = 0
    last_error: str = ""
    last_speed_mph: float | None = None
    last_steering: float | None = None
    last_throttle: float | None = None
    recent_latency_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=1000))

    def snapshot(self, **static) -> dict:
        recent = percentiles(list(self.recent_latency_ms))
        out = {
            "status": "up",
            "uptime_s": round(time.monotonic() - self.started_monotonic_s, 3),
            "connections_total": self.connections_total,
            "connected_clients": self.connected_clients,
            "telemetry_total": self.telemetry_total,
            "steer_replies": self.steer_replies,
            "manual_replies": self.manual_replies,
            "errors_total": self.errors_total,
            "last_error": self.last_error,
            "last_speed_mph": self.last_speed_mph,
            "last_steering": self.last_steering,
            "last_throttle": self.last_throttle,
            "latency_ms_p50_recent": recent["p50"],
            "latency_ms_p99_recent": recent["p99"],
        }
        out.update(static)
        return out


def render_html(snapshot: dict) -> str:
    rows = "\n".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                     for k, v in snapshot.items())
    return ("<!doctype html><html><head><meta charset='utf-8'><meta http-equiv='refresh' content='2'>"
            "<title>drive server</title><style>body{font-family:sans-serif}th{text-align:left;"
            "padding-right:1em}</style></head><body><h1>drive server: up</h1>"
            f"<table>{rows}</table><p>JSON: <a href='/status'>/status</a></p></body></html>")


def status_app(snapshot: Callable[[], dict]):
    """The Flask app of GET / (HTML, or JSON when asked for) and GET /status (JSON)."""
    from flask import Flask, jsonify, request

    # Explicit paths: Flask's own lookup fails when the package comes from an editable
    # install's import hook (namespace-like path), e.g. when run from a script elsewhere.
    here = Path(__file__).resolve().parent
    app = Flask("drive_server", root_path=str(here), instance_path=str(here / "instance"))

    def index():
        snap = snapshot()
        if request.accept_mimetypes.best == "application/json":
            return jsonify(snap)
        return render_html(snap)

    app.add_url_rule("/", "index", index)
    app.add_url_rule("/status", "status", lambda: jsonify(snapshot()))
    return app
