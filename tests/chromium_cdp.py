"""Headless Chromium driven over its DevTools protocol (one WebSocket, websocket-client): no
chromedriver, no Selenium, so Debian's `chromium` package alone is enough.

Used by the dashboard's browser test (tests/test_dashboard.py) and by
`benchmarks/bench_roundtrip.py --dashboard --watcher browser`. The browser runs in real time
(no virtual time budget): its timers and polls run as a user's page would.
"""
from __future__ import annotations

import base64
import itertools
import json
import queue
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request

DEVTOOLS_RE = re.compile(r"DevTools listening on (ws://\S+)")
BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class BrowserError(RuntimeError):
    """The browser did not start, a DevTools call failed, or a script on the page threw."""


def find_chromium() -> str | None:
    """Path of an installed Chromium (or Chrome), or None."""
    return next((p for p in (shutil.which(n) for n in BROWSER_NAMES) if p), None)


class Chromium:
    """One headless Chromium with one page, driven over the DevTools protocol."""

    def __init__(self, binary: str | None = None, *, width: int = 1400, height: int = 1000,
                 timeout_s: float = 30.0):
        import websocket       # websocket-client, a dependency of the project

        self.binary = binary or find_chromium()
        if self.binary is None:
            raise BrowserError("no Chromium installed (Debian: apt-get install chromium)")
        self.timeout_s = timeout_s
        self._ids = itertools.count(1)
        self.events: list[dict] = []
        self._profile = tempfile.mkdtemp(prefix="laksnet-chromium-")
        self.proc = subprocess.Popen(
            [self.binary, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio",
             "--disable-background-networking", "--remote-debugging-port=0", f"--user-data-dir={self._profile}",
             f"--window-size={width},{height}", "--force-device-scale-factor=1", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        try:
            browser_ws = self._devtools_url(lines)
            port = int(re.search(r":(\d+)/", browser_ws).group(1))
            targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list",
                                                        timeout=timeout_s).read())
            page = next(t for t in targets if t.get("type") == "page")
            self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=timeout_s,
                                                  suppress_origin=True)
            for domain in ("Page", "Runtime", "Log"):
                self.call(f"{domain}.enable")
        except BaseException:
            self.close()
            raise

    def _pump(self, lines: queue.Queue) -> None:
        for line in iter(self.proc.stderr.readline, ""):
            lines.put(line)
        self.proc.stderr.close()

    def _devtools_url(self, lines: queue.Queue) -> str:
        deadline = time.monotonic() + self.timeout_s
        seen = []
        while time.monotonic() < deadline:
            if self.proc.poll() is not None and lines.empty():
                break
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                continue
            seen.append(line)
            m = DEVTOOLS_RE.search(line)
            if m:
                return m.group(1)
        raise BrowserError(f"{self.binary} did not start its DevTools endpoint within {self.timeout_s:.0f} s: "
                           + "".join(seen[-5:]).strip())

    # ------------------------------------------------------------------ the protocol
    def call(self, method: str, **params) -> dict:
        """Send one DevTools command and return its result (events that arrive meanwhile are kept)."""
        msg_id = next(self._ids)
        self.ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise BrowserError(f"{method}: {msg['error'].get('message')}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)
        raise BrowserError(f"{method}: no answer within {self.timeout_s:.0f} s")

    def evaluate(self, expression: str):
        """The value of a JavaScript expression on the page (promises awaited)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in res:
            detail = res["exceptionDetails"]
            raise BrowserError(f"script threw: {detail.get('exception', {}).get('description') or detail.get('text')}")
        return res.get("result", {}).get("value")

    def navigate(self, url: str, timeout_s: float | None = None) -> None:
        """Open url and wait until its document has loaded."""
        self.call("Page.navigate", url=url)
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while time.monotonic() < deadline:
            if self.evaluate("document.readyState === 'complete' && location.href") == url:
                return
            time.sleep(0.05)
        raise BrowserError(f"{url} did not load within {timeout_s or self.timeout_s:.0f} s")

    def screenshot(self, path: str, full_page: bool = True) -> None:
        """A PNG of the page (the whole page, not only the window, with full_page)."""
        params = {"format": "png"}
        if full_page:
            size = self.call("Page.getLayoutMetrics")["cssContentSize"]
            params.update(captureBeyondViewport=True, clip={"x": 0, "y": 0, "width": size["width"],
                                                              "height": size["height"], "scale": 1})
        data = self.call("Page.captureScreenshot", **params)["data"]
        with open(path, "wb") as f:
            f.write(base64.b64decode(data))

    def page_errors(self) -> list[str]:
        """Uncaught exceptions and error-level console or browser log entries so far."""
        try:
            self.call("Runtime.evaluate", expression="0")       # collect the events already sent
        except BrowserError:
            pass
        out = []
        for ev in self.events:
            p = ev.get("params", {})
            if ev["method"] == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
            elif ev["method"] == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
            elif ev["method"] == "Runtime.consoleAPICalled" and p.get("type") == "error":
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        return out

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                ws.close()
            except OSError:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
