"""The status pages of a running drive server: GET / (the live dashboard, drive_server.dashboard;
or JSON when asked for), GET /status (JSON) and GET /counters (the plain HTML table of counters).

What it shows comes from the server's snapshot function (DriveServer.status_snapshot, which is
drive_server.snapshot.ServerSnapshot.status()): the server-wide drive_server.stats.RunStats, the
connections, and the static facts (model, runtime).
"""
from __future__ import annotations

import html
from pathlib import Path
from typing import Callable


def render_html(snapshot: dict) -> str:
    rows = "\n".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                     for k, v in snapshot.items())
    return ("<!doctype html><html><head><meta charset='utf-8'><meta http-equiv='refresh' content='2'>"
            "<title>drive server</title><style>body{font-family:sans-serif}th{text-align:left;"
            "padding-right:1em}</style></head><body><h1>drive server: up</h1>"
            f"<table>{rows}</table><p>JSON: <a href='/status'>/status</a></p></body></html>")


def status_app(snapshot: Callable[[], dict], dashboard=None):
    """The Flask app of GET / (HTML, or JSON when asked for), GET /status (JSON), GET /counters
    (HTML table); with a drive_server.dashboard.Dashboard, GET / is its page and its routes."""
    from flask import Flask, jsonify, request

    # Explicit paths: Flask's own lookup fails when the package comes from an editable
    # install's import hook (namespace-like path), e.g. when run from a script elsewhere.
    here = Path(__file__).resolve().parent
    app = Flask("drive_server", root_path=str(here), instance_path=str(here / "instance"))

    def index():
        snap = snapshot()
        if request.accept_mimetypes.best == "application/json":
            return jsonify(snap)
        if dashboard is not None:
            return dashboard.page()
        return render_html(snap)

    app.add_url_rule("/", "index", index)
    app.add_url_rule("/status", "status", lambda: jsonify(snapshot()))
    app.add_url_rule("/counters", "counters", lambda: render_html(snapshot()))
    if dashboard is not None:
        dashboard.register(app)
    return app
