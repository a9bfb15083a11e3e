"""WSGI middleware in front of the drive server: no cross-site browser requests, WebSocket only.

A page on any web site can make the browser open ws://127.0.0.1:4567/ or fetch /status. Such a
request carries an Origin header; the simulator's client sends none. OriginGuard answers 403 to
- an Origin that is neither this machine (a loopback origin) nor one of the allowed origins
  (`--allow-origin`), `null` included, on every interface: listening on 0.0.0.0 lets other
  machines' programs in, never other sites' pages;
- a Host header that is a name other than this machine's (DNS rebinding: a page of evil.example
  whose name was made to resolve to this machine sends `Host: evil.example`): loopback names, IP
  literals, the bound address, this machine's host name and the allowed origins' hosts pass.
and 400 to any Socket.IO request that is not a WebSocket handshake: the Unity client only uses
the WebSocket transport, so HTTP long-polling (and its JSONP variant, which a script tag of
another site could use without an Origin header) is not served at all.

"This machine" is one definition, is_loopback(), used by the guard and by the command line.
"""
from __future__ import annotations

import ipaddress
import logging
import socket
from urllib.parse import parse_qs, urlsplit

from drive_server.protocol import printable

log = logging.getLogger("drive_server")

LOOPBACK_NAMES = frozenset({"localhost", "ip6-localhost", "ip6-loopback"})


def is_loopback(host: str | None) -> bool:
    """True for a name or address of this machine's loopback interface (127.0.0.0/8, ::1)."""
    if not host:
        return False
    host = host.lower().strip("[]").rstrip(".")
    if host in LOOPBACK_NAMES or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


SOCKETIO_PATH = "/socket.io"


class OriginGuard:
    """OriginGuard(app, allowed_origins)(environ, start_response): app, or 403/400 with the reason.

    bound_host is the address the server listens on (set once it is bound).
    """

    def __init__(self, app, allowed_origins: tuple[str, ...] = (), bound_host: str = "127.0.0.1"):
        self.app = app
        self.allowed_origins = tuple(o.rstrip("/") for o in allowed_origins)
        self.bound_host = bound_host
        names = set()
        for origin in self.allowed_origins:
            try:
                names.add((urlsplit(origin).hostname or "").lower())
            except ValueError:
                pass
        try:
            names.add(socket.gethostname().lower())
        except OSError:
            pass
        self._allowed_names = frozenset(n for n in names if n)

    def host_allowed(self, hostname: str | None) -> bool:
        """The Host header's name: this machine's (loopback, an IP literal, the bound address,
        the host name) or an allowed origin's host. Any other name is DNS rebinding."""
        if not hostname:
            return False
        hostname = hostname.lower().strip("[]").rstrip(".")
        if is_loopback(hostname) or hostname == str(self.bound_host).lower() or hostname in self._allowed_names:
            return True
        try:
            ipaddress.ip_address(hostname)
            return True                 # an address: no name could have been rebound
        except ValueError:
            return False

    def origin_allowed(self, origin: str) -> bool:
        """No other site's page, on any interface: a loopback origin or an allowed one."""
        if origin.rstrip("/") in self.allowed_origins:
            return True
        return origin != "null" and is_loopback(urlsplit(origin).hostname)

    def refusal(self, environ) -> tuple[str, str]:
        """(HTTP status, why) for a request refused, ('', '') when it may pass."""
        origin = environ.get("HTTP_ORIGIN")
        host = environ.get("HTTP_HOST")
        try:
            if origin and not self.origin_allowed(origin):
                return "403 Forbidden", f"cross-origin request from {origin[:100]!r} refused"
            if host and not self.host_allowed(urlsplit("//" + host).hostname):
                return "403 Forbidden", f"request for host {host[:100]!r} refused"
        except ValueError:
            return "403 Forbidden", "malformed Origin or Host header refused"
        path = environ.get("PATH_INFO", "")
        if path == SOCKETIO_PATH or path.startswith(SOCKETIO_PATH + "/"):
            query = parse_qs(environ.get("QUERY_STRING", ""))
            if (environ.get("REQUEST_METHOD") != "GET" or query.get("transport") != ["websocket"]
                    or "sid" in query or "j" in query
                    or environ.get("HTTP_UPGRADE", "").lower() != "websocket"):
                return "400 Bad Request", "only the WebSocket transport is served (no HTTP long-polling)"
        return "", ""

    def __call__(self, environ, start_response):
        status, reason = self.refusal(environ)
        if not status:
            return self.app(environ, start_response)
        log.warning("%s (%s)", printable(reason, 160), environ.get("REMOTE_ADDR", "?"))
        body = (reason + "\n").encode("utf-8", "replace")
        start_response(status, [("Content-Type", "text/plain"), ("Content-Length", str(len(body))),
                                ("Connection", "close")])
        return [body]
