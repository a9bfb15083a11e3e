"""WSGI middleware in front of the drive server: no cross-site browser requests.

A page on any web site can make the browser open ws://127.0.0.1:4567/ or fetch /status. Such a
request carries an Origin header; the simulator's client sends none. OriginGuard answers 403 to
- an Origin that is neither this machine nor one of the allowed origins (`null` included), and
- while listening on loopback, a Host header that is not a loopback name (DNS rebinding: a page
  of evil.example whose name was made to resolve to 127.0.0.1 sends `Host: evil.example`).

"This machine" is one definition, is_loopback(), used by the guard and by the command line.
"""
from __future__ import annotations

import ipaddress
import logging
from urllib.parse import urlsplit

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


class OriginGuard:
    """OriginGuard(app, allowed_origins)(environ, start_response): app, or 403 with the reason.

    bound_host is the address the server listens on (set once it is bound).
    """

    def __init__(self, app, allowed_origins: tuple[str, ...] = (), bound_host: str = "127.0.0.1"):
        self.app = app
        self.allowed_origins = tuple(allowed_origins)
        self.bound_host = bound_host

    def host_allowed(self, hostname: str | None) -> bool:
        if not hostname:
            return False
        hostname = hostname.lower().strip("[]")
        if is_loopback(hostname) or hostname == self.bound_host:
            return True
        return not is_loopback(self.bound_host)   # listening on a LAN address on purpose

    def origin_allowed(self, origin: str) -> bool:
        if origin in self.allowed_origins:
            return True
        return origin != "null" and self.host_allowed(urlsplit(origin).hostname)

    def refusal(self, environ) -> str:
        """Why this request is refused, or '' when it may pass."""
        origin = environ.get("HTTP_ORIGIN")
        host = environ.get("HTTP_HOST")
        try:
            if origin and not self.origin_allowed(origin):
                return f"cross-origin request from {origin[:100]!r} refused"
            if host and not self.host_allowed(urlsplit("//" + host).hostname):
                return f"request for host {host[:100]!r} refused"
        except ValueError:
            return "malformed Origin or Host header refused"
        return ""

    def __call__(self, environ, start_response):
        reason = self.refusal(environ)
        if not reason:
            return self.app(environ, start_response)
        log.warning("%s (%s)", reason, environ.get("REMOTE_ADDR", "?"))
        body = (reason + "\n").encode()
        start_response("403 Forbidden", [("Content-Type", "text/plain"), ("Content-Length", str(len(body)))])
        return [body]
