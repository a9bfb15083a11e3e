"""The live dashboard (drive_server/dashboard.py) of a real drive server process, fed real
Unity frames (tests/fixtures/lake_a_40) by the Unity-like client; the page itself in headless
Chromium (Debian's `chromium`, driven over its DevTools protocol by tests/chromium_cdp.py: no
chromedriver, no Selenium)."""
from __future__ import annotations

import json
import os
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from drive_server import protocol
from drive_server.simclient import SimulatorClient

from chromium_cdp import Chromium, find_chromium
from drive_server.dashboard import PICTURE_MS, POLL_MS
from conftest import start_server, wait_for

HOSTILE = "<img src=x onerror=alert(1)>"
STATE_WAIT_S = 0.06          # longer than dashboard.STATE_CACHE_S: the next answer is a fresh one


class FrameStream(threading.Thread):
    """Plays the fixture frames in a loop like a simulator would, paced at `fps`: speed follows
    the throttle sent back (a simple car), the reported wheel angle follows the steering sent."""

    def __init__(self, host: str, port: int, frames: list[bytes], fps: float = 30.0):
        super().__init__(daemon=True)
        self.host, self.port, self.frames, self.fps = host, port, frames, fps
        self.stop_event = threading.Event()
        self.sent = 0
        self.error: BaseException | None = None
        self.extra: list[dict] = []       # telemetry to send next, as is (e.g. hostile fields)
        self.connected = threading.Event()
        self.paused = threading.Event()   # set: no telemetry sent (the connection stays open)

    def run(self) -> None:
        speed_mph, steering_deg, throttle = 0.0, 0.0, 0.0
        try:
            with SimulatorClient(self.host, self.port, timeout_s=20) as sim:
                self.connected.set()
                next_t = time.monotonic()
                while not self.stop_event.is_set():
                    if self.paused.is_set():
                        time.sleep(0.02)
                        next_t = time.monotonic()
                        continue
                    if self.extra:
                        sim.send_telemetry(self.extra.pop(0))
                    else:
                        jpeg = self.frames[self.sent % len(self.frames)]
                        sim.send_telemetry(protocol.format_telemetry(steering_deg, throttle, speed_mph, jpeg))
                    event, data = sim.receive_command()
                    self.sent += 1
                    if event == "steer":
                        steering, throttle = protocol.parse_steer(data)
                        steering_deg = 25.0 * steering
                        accel = 6.0 * throttle if throttle > 0 else 12.0 * throttle
                        speed_mph = max(0.0, speed_mph + (accel - 0.4) / self.fps)
                    next_t += 1.0 / self.fps
                    time.sleep(max(0.0, next_t - time.monotonic()))
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=10)


@pytest.fixture(scope="module")
def dash_server(checkpoint_path, tmp_path_factory):
    sp = start_server(checkpoint_path, tmp_path_factory.mktemp("dash_runs"))
    yield sp
    sp.stop()


def get(sp, path: str, headers: dict | None = None):
    req = urllib.request.Request(f"http://{sp.host}:{sp.port}{path}", headers=headers or {})
    return urllib.request.urlopen(req, timeout=10)


def state(sp) -> dict:
    return json.loads(get(sp, "/dashboard.json").read())


@pytest.fixture
def stream(dash_server, fixture_frames):
    fs = FrameStream(dash_server.host, dash_server.port, fixture_frames, fps=40)
    fs.start()
    assert fs.connected.wait(20), fs.error
    wait_for(lambda: fs.sent >= 5 or fs.error, timeout_s=20, what="frames flowing")
    yield fs
    fs.stop()
    assert fs.error is None, fs.error


def test_no_frame_is_decoded_or_encoded_while_nobody_asks_for_a_picture(dash_server, stream):
    before = state(dash_server)["dashboard"]
    sent = stream.sent
    wait_for(lambda: stream.sent >= sent + 20, timeout_s=20, what="20 more frames")
    for _ in range(3):           # polling the numbers makes no picture either
        s = state(dash_server)
        time.sleep(0.1)
    assert s["dashboard"]["renders"] == before["renders"]
    assert s["dashboard"]["camera_served"] == before["camera_served"]
    assert s["totals"]["telemetry_total"] >= sent + 20


def test_json_has_every_number_of_the_live_frame(dash_server, stream):
    s1 = state(dash_server)
    time.sleep(0.4)
    s = state(dash_server)
    f = s["frame"]
    assert f["seq"] > s1["frame"]["seq"] and f["event"] == "steer" and f["error"] == ""
    assert -1 <= f["steering"]["predicted"] <= 1 and f["steering"]["sent"] == f["steering"]["predicted"]
    assert f["steering"]["reported"] is not None and f["steering"]["reported_deg"] is not None
    assert f["speed_mph"] is not None and s["server"]["target_speed_mph"] == 10.0
    assert f["throttle"]["sent"] is not None and f["throttle"]["p_term"] is not None
    assert f["throttle"]["i_term"] is not None
    assert f["run_time_s"] > 0 and f["latency_ms"] > 0
    assert s["frames_per_s"] > 5                       # 40 frames/s sent
    lat = s["latency_ms"]
    assert lat["p50"] > 0 and lat["p99"] >= lat["p50"] and 0 < len(lat["recent"]) <= 150
    assert s["model"]["arch"] == "laksnet" and s["model"]["runtime"] in ("onnx", "torch")
    assert s["model"]["crop"] == {"top": 65, "bottom": 135, "left": 0, "right": 320}
    assert s["model"]["input"] == [200, 66]
    assert len(s["connections"]) == 1 and s["connections"][0]["frames"] >= 1
    assert s["server"]["listening"] == f"127.0.0.1:{dash_server.port}"


def test_pictures_are_the_received_frame_and_the_pilots_model_input(dash_server, stream, fixture_frames):
    from models.core.checkpoint import load_checkpoint
    from models.core.preprocess import crop_resize, decode_jpeg

    s = state(dash_server)
    seq = s["image_seq"]
    cam = get(dash_server, f"/dashboard/camera.jpg?seq={seq}")
    jpeg = cam.read()
    assert cam.headers["X-Frame-Seq"] == str(seq) and cam.headers["Content-Type"] == "image/jpeg"
    assert jpeg in fixture_frames                      # exactly the bytes the simulator sent
    before = state(dash_server)["dashboard"]["renders"]
    inp = get(dash_server, f"/dashboard/input.bmp?seq={seq}")
    bmp = inp.read()
    assert inp.headers["Content-Type"] == "image/bmp" and inp.headers["X-Frame-Seq"] == str(seq)
    assert get(dash_server, f"/dashboard/input.bmp?seq={seq}").read() == bmp
    time.sleep(STATE_WAIT_S)
    assert state(dash_server)["dashboard"]["renders"] == before + 1          # made once per frame
    shown = cv2.imdecode(np.frombuffer(bmp, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    spec = load_checkpoint(Path(s["model"]["checkpoint"])).preprocess
    np.testing.assert_array_equal(shown, crop_resize(decode_jpeg(jpeg), spec))


def test_the_page_gets_both_pictures_in_its_poll_only_for_a_new_frame(dash_server, stream, fixture_frames):
    import base64

    from models.core.checkpoint import load_checkpoint
    from models.core.preprocess import crop_resize, decode_jpeg

    s = json.loads(get(dash_server, "/dashboard.json?pictures=none").read())
    p = s["pictures"]
    assert abs(p["seq"] - s["image_seq"]) <= 100     # a recent frame: the latest, or one rendered < PICTURE_MS ago
    assert p["camera"].startswith("data:image/jpeg;base64,") and p["input"].startswith("data:image/bmp;base64,")
    jpeg = base64.b64decode(p["camera"].split(",", 1)[1], validate=True)
    assert jpeg in fixture_frames                      # the simulator's own bytes
    shown = cv2.imdecode(np.frombuffer(base64.b64decode(p["input"].split(",", 1)[1]), np.uint8),
                         cv2.IMREAD_COLOR)[..., ::-1]
    spec = load_checkpoint(Path(s["model"]["checkpoint"])).preprocess
    np.testing.assert_array_equal(shown, crop_resize(decode_jpeg(jpeg), spec))
    stream.stop()                                      # no new frame: no pictures in the answer
    last = state(dash_server)["image_seq"]
    assert "pictures" not in json.loads(get(dash_server, f"/dashboard.json?pictures={last}").read())
    assert "pictures" not in state(dash_server)        # numbers only, unless asked


def test_pictures_change_at_most_every_picture_ms(dash_server, stream):
    """Frames at 40/s and a client asking for pictures at ~25/s: new pictures (and renders of the
    model input) at most once per PICTURE_MS; the numbers still change at every poll."""
    from drive_server.dashboard import PICTURE_MS

    before = state(dash_server)["dashboard"]["renders"]
    shown, changes, seqs = "none", 0, set()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 6 * PICTURE_MS / 1e3:         # room for >= 3 new pictures under load
        s = json.loads(get(dash_server, f"/dashboard.json?pictures={shown}").read())
        if "pictures" in s:
            changes += 1
            shown = s["pictures"]["seq"]
        seqs.add(s["frame"]["seq"])
        time.sleep(0.04)
    elapsed = time.monotonic() - t0
    time.sleep(0.06)
    renders = state(dash_server)["dashboard"]["renders"] - before
    limit = int(elapsed * 1000 / PICTURE_MS) + 1
    assert 3 <= changes <= limit, (changes, limit)
    assert 1 <= renders <= limit, (renders, limit)
    assert len(seqs) > 2 * changes           # numbers of many more frames than pictures


def test_json_answer_is_reused_for_a_short_time(dash_server, stream):
    """A client polling in a loop gets the same answer for STATE_CACHE_S: the server makes at
    most one answer per STATE_CACHE_S however fast it is asked."""
    from drive_server.dashboard import STATE_CACHE_S

    bodies = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        bodies.append(get(dash_server, "/dashboard.json").read())
    elapsed = time.monotonic() - t0
    distinct = len(set(bodies))
    assert len(bodies) > distinct, "no answer was reused"
    assert distinct <= elapsed / STATE_CACHE_S + 2, (distinct, len(bodies))
    json.loads(bodies[-1])                       # still the strict JSON the page reads


def test_caption_frame_number_is_the_connections_count(dash_server, stream):
    """The caption's frame number is the connection's own count: the number its table row shows
    (and its run log's `frame` column), not the server's count over every connection."""
    time.sleep(STATE_WAIT_S)
    s = state(dash_server)
    f, (row,) = s["frame"], s["connections"]
    assert f["sid"] == row["sid"] and f["number"] == row["frames"]
    assert f["seq"] > f["number"]           # the module's earlier connections count in seq only


def test_an_earlier_connections_error_is_marked_as_such(dash_server, fixture_frames):
    first = FrameStream(dash_server.host, dash_server.port, fixture_frames, fps=40)
    first.start()
    assert first.connected.wait(20), first.error
    marker = "earlier-connection-error"
    first.extra.append({"steering_angle": "0", "throttle": "0", "speed": marker, "image": "x"})
    s = wait_for(lambda: (lambda v: v if marker in v["last_error"] else None)(state(dash_server)),
                 timeout_s=20, what="the first connection's error")
    sid = s["last_error_from"]["sid"]
    assert s["last_error_from"]["connected"] is True and sid in [c["sid"] for c in s["connections"]]
    first.stop()
    second = FrameStream(dash_server.host, dash_server.port, fixture_frames, fps=40)
    second.start()
    try:
        assert second.connected.wait(20), second.error
        wait_for(lambda: second.sent >= 5, timeout_s=20, what="the second connection's frames")
        time.sleep(1.1)
        s = state(dash_server)
        assert marker in s["last_error"]
        frm = s["last_error_from"]
        assert frm["sid"] == sid and frm["connected"] is False and frm["age_s"] >= 1.0
        assert sid not in [c["sid"] for c in s["connections"]]
    finally:
        second.stop()


def test_other_origins_and_hosts_are_refused(dash_server):
    for path in ("/", "/dashboard.json", "/dashboard.js", "/dashboard/camera.jpg", "/dashboard/input.bmp"):
        for headers in ({"Origin": "http://evil.example"}, {"Origin": "null"}, {"Host": "evil.example"}):
            with pytest.raises(urllib.error.HTTPError) as err:
                get(dash_server, path, headers)
            assert err.value.code == 403, (path, headers)
    assert get(dash_server, "/dashboard.json", {"Origin": f"http://localhost:{dash_server.port}"}).status == 200


def test_client_text_never_becomes_markup(dash_server, stream):
    from drive_server.dashboard_page import PAGE_HTML, PAGE_JS

    stream.extra.append({"steering_angle": "0", "throttle": "0", "speed": HOSTILE, "image": "x"})
    wait_for(lambda: HOSTILE in state(dash_server)["last_error"], timeout_s=20, what="the hostile error")
    page = get(dash_server, "/")
    html = page.read().decode()
    assert HOSTILE not in html and html == PAGE_HTML          # the page is static
    csp = page.headers["Content-Security-Policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp and "frame-ancestors 'none'" in csp
    assert page.headers["X-Content-Type-Options"] == "nosniff"
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
        assert sink not in PAGE_JS, sink
    counters = get(dash_server, "/counters").read().decode()
    assert HOSTILE not in counters and "&lt;img src=x" in counters


def test_observe_keeps_references_only():
    """The frame path's one call: it must not read the telemetry (no decode, no copy)."""
    from drive_server.dashboard import Dashboard
    from drive_server.runlog import FrameRecord

    class Untouchable(dict):
        def __getitem__(self, key):
            raise AssertionError("observe read the telemetry")

        get = __getitem__

    dash = Dashboard(snapshot=None, spec=None, offload=lambda fn, *a: fn(*a))
    data = Untouchable()
    rec = FrameRecord(time_s=0.0, event="steer", sent_steering=0.1)
    dash.observe("sid", (data,), rec, 7)
    dash.observe("sid", None, FrameRecord(time_s=0.05, event="steer", error="protocol: broken"), 8)
    assert dash._image[:2] == (7, "sid") and dash._image[2] is data      # numbered by the server's count
    assert dash._latest[0] == 8 and dash._latest[2].error == "protocol: broken"
    assert dash.renders == 0 and dash.camera_served == 0
    assert not hasattr(dash, "seq")                 # no frame counter of its own (issue 19: one counter)


# ---------------------------------------------------------------------- the page in a browser
def no_browser(reason: str):
    """Skip (locally), or fail where the browser test must run (.ci/run sets LAKSNET_REQUIRE_BROWSER)."""
    if os.environ.get("LAKSNET_REQUIRE_BROWSER"):
        pytest.fail(reason + ", and LAKSNET_REQUIRE_BROWSER is set")
    pytest.skip(reason)


def open_chromium(width: int = 1400, height: int = 1000) -> Chromium:
    """Headless Chromium over its DevTools protocol (no driver needed), or a skip saying what is missing."""
    if find_chromium() is None:
        no_browser("no Chromium installed (Debian: apt-get install chromium)")
    return Chromium(width=width, height=height)


PAGE_VALUES_JS = """(() => {
    const t = (id) => document.getElementById(id).textContent;
    const cam = document.getElementById('camera'), inp = document.getElementById('input');
    return {updates: Number(document.body.dataset.updates), rate: Number(document.body.dataset.rate || 0),
            writes: Number(document.body.dataset.domWrites || 0),
            imageSeq: document.body.dataset.imageSeq || null, pictureUpdates: Number(document.body.dataset.pictureUpdates || 0),
            cam: [cam.naturalWidth, cam.naturalHeight], inp: [inp.naturalWidth, inp.naturalHeight],
            frameSeq: t('frame-seq'), telemetry: document.querySelector('[data-k=telemetry_total]').textContent,
            speed: t('speed'), p50: t('lat-p50'), fps: t('fps'), steer: t('steer-predicted'),
            status: t('status'), lastError: t('last-error'), rows: document.querySelectorAll('#connections tr').length,
            spark: document.getElementById('spark-line').getAttribute('points').split(' ').length,
            injected: document.querySelectorAll('img[src="x"]').length};
})()"""


def page_values(browser: Chromium) -> dict:
    return browser.evaluate(PAGE_VALUES_JS)


# What the browser does when a tab goes to the background or comes back (Page Visibility API)
SET_VISIBILITY_JS = """(() => {
    Object.defineProperty(document, 'visibilityState', {value: '%s', configurable: true});
    Object.defineProperty(document, 'hidden', {value: %s, configurable: true});
    document.dispatchEvent(new Event('visibilitychange'));
    return document.visibilityState;
})()"""


def _polls_over(sp, seconds: float) -> int:
    """Requests for /dashboard.json that others made during `seconds` (ours excluded)."""
    time.sleep(STATE_WAIT_S)
    p0 = state(sp)["dashboard"]["polls"]
    time.sleep(seconds)
    return state(sp)["dashboard"]["polls"] - p0 - 1


def test_page_in_headless_chromium_updates_while_frames_flow(dash_server, fixture_frames, tmp_path):
    browser = open_chromium()
    fs = FrameStream(dash_server.host, dash_server.port, fixture_frames, fps=30)
    try:
        fs.start()
        assert fs.connected.wait(20), fs.error
        browser.navigate(f"http://{dash_server.host}:{dash_server.port}/")
        first = wait_for(lambda: (lambda v: v if v["cam"] == [320, 160] and v["inp"] == [200, 66] else None)(
            page_values(browser)), timeout_s=30, what="both pictures on the page")
        window_s = 3.0
        time.sleep(window_s)
        later = page_values(browser)
        polls_per_s = 1000 / POLL_MS
        assert later["imageSeq"] != first["imageSeq"], "the pictures did not change while frames flowed"
        assert int(later["frameSeq"]) > int(first["frameSeq"])
        assert int(later["telemetry"]) > int(first["telemetry"])
        assert later["rate"] >= 0.7 * polls_per_s, f"only {later['rate']} updates/s"
        assert later["updates"] - first["updates"] >= int(0.7 * window_s * polls_per_s)
        live_writes = (later["writes"] - first["writes"]) / (later["updates"] - first["updates"])
        assert live_writes >= 10, live_writes          # the numbers change while frames flow ...
        pictures = later["pictureUpdates"] - first["pictureUpdates"]      # pictures at <= 1 per PICTURE_MS
        assert int(0.5 * window_s * 1000 / PICTURE_MS) <= pictures <= int(window_s * 1000 / PICTURE_MS) + 2, pictures
        assert later["status"] == "live" and later["rows"] == 1 and later["spark"] > 10
        for key in ("speed", "p50", "fps", "steer"):
            assert later[key] not in ("", "–"), (key, later)
        # ... and an update that changes nothing writes nothing (no re-render): frames paused
        fs.paused.set()
        time.sleep(2.0)                       # "connected, no new frame"; frames/s falls to 0
        idle0 = page_values(browser)
        idle_window_s = 4.0
        time.sleep(idle_window_s)
        idle = page_values(browser)
        assert idle["status"] == "connected, no new frame", idle["status"]
        assert idle["updates"] - idle0["updates"] >= int(0.7 * idle_window_s * polls_per_s)
        idle_writes_per_s = (idle["writes"] - idle0["writes"]) / idle_window_s
        # only the once-a-second clocks change (server up, the connection's run time, updates/s): at
        # most 3 a second, and a window of N s can hold N + 1 ticks of each; live, >= 10 per update
        assert idle_writes_per_s <= 3 * (idle_window_s + 1) / idle_window_s, idle_writes_per_s
        fs.paused.clear()
        browser.screenshot(str(tmp_path / "dashboard.png"))
        if os.environ.get("DASHBOARD_SCREENSHOT"):
            browser.screenshot(os.environ["DASHBOARD_SCREENSHOT"])

        # client-sent text shows as text, never as markup
        fs.extra.append({"steering_angle": "0", "throttle": "0", "speed": HOSTILE, "image": "x"})
        shown = wait_for(lambda: (lambda v: v if HOSTILE in v["lastError"] else None)(page_values(browser)),
                         timeout_s=20, what="the error text on the page")
        assert shown["injected"] == 0
        assert browser.evaluate("document.getElementById('last-error').children.length") == 0
        errors = [e for e in browser.page_errors() if "favicon" not in e]
        assert not errors, errors

        # hidden (another tab, a minimised window): the page sends nothing; shown: it polls again
        browser.evaluate(SET_VISIBILITY_JS % ("hidden", "true"))
        time.sleep(0.3)                       # a request in flight finishes
        polls = _polls_over(dash_server, 1.5)
        assert polls == 0, f"{polls} polls while hidden"
        assert page_values(browser)["status"] == "paused while hidden"
        browser.evaluate(SET_VISIBILITY_JS % ("visible", "false"))
        polls = _polls_over(dash_server, 2.0)
        assert polls >= int(0.7 * 2.0 * polls_per_s), f"only {polls} polls in 2 s once shown again"
    finally:
        fs.stop()
        browser.close()
    assert fs.error is None, fs.error
