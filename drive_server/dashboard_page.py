"""The dashboard page (drive_server.dashboard): static HTML, CSS and JS, no client text in them.

The page polls /dashboard.json every POLL_MS (after each answer), and at most once per PICTURE_MS
it adds ?pictures=SEQ (SEQ: the frame whose pictures it shows); the answer then carries the
latest pictures (data URLs) when they are of a newer frame: one request per update. While the
page is hidden (another tab, a minimised window: the Page Visibility API) it sends nothing, and
it polls again at once when it is shown.
Each update writes only the values that differ from what the page shows (setText, setAttr,
setStyle, setClass), so an update that changes nothing makes the browser render nothing: every
rendered update costs the browser ~35 ms of CPU on the machine the server shares, the request
~10 ms more (benchmarks/bench_dashboard_update.py), hence one update a second
(benchmarks/results/dashboard_roundtrip.md, run 5). It counts its writes in body[data-dom-writes].
Every value goes into the page with textContent or setAttribute on numbers: text from a client
(error messages, addresses, paths) never becomes markup. No innerHTML anywhere (a test checks).
The car's 25 degrees and 30 mph come from models.core.vehicle, the page's rates from POLL_MS and
PICTURE_MS below (filled in at the end, not repeated in the JS).
"""
from models.core.vehicle import MAX_SPEED_MPH, MAX_STEER_ANGLE_DEG

#: How often the page asks for the numbers (ms); it asks again only once an answer came back.
POLL_MS = 1000
#: Pictures change at most this often (ms), for every page together: a new model input is
#: rendered at most once per PICTURE_MS, and a page asks for pictures at most once per PICTURE_MS
#: (the numbers keep their POLL_MS). docs/server.md, "Dashboard": the measured cost.
PICTURE_MS = 1000

PAGE_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>drive server dashboard</title>
<link rel="stylesheet" href="/dashboard.css">
<script src="/dashboard.js" defer></script>
</head><body data-updates="0">
<header>
  <h1>LaksNet drive server</h1>
  <span id="status" class="pill wait">connecting</span>
  <span class="facts"><span id="model-arch">–</span> · <span id="model-runtime">–</span> ·
    <span id="model-checkpoint" class="path">–</span> · listening <span id="listening">–</span></span>
</header>
<main>
  <section class="card wide">
    <h2>Camera, as received <small>(yellow box: the model's crop)</small></h2>
    <div class="frame"><img id="camera" alt="latest camera frame"><div id="crop"></div></div>
    <p class="caption">frame <span id="frame-seq">–</span> of connection <span id="frame-sid" class="path">–</span>
      (its own count, as in its row below and its run log) · t <span id="frame-time">–</span> s ·
      <span id="frame-event">–</span></p>
  </section>
  <section class="card wide">
    <h2>Model input <small>(what the network sees)</small></h2>
    <div id="input-box" class="input"><img id="input" alt="model input of the latest frame"></div>
    <p class="caption"><span id="input-size">–</span> · <span id="input-color">–</span> ·
      rows <span id="input-rows">–</span>, columns <span id="input-cols">–</span> · decode
      <span id="stage-decode">–</span> · preprocess <span id="stage-preprocess">–</span> · inference
      <span id="stage-inference">–</span> ms</p>
  </section>
  <section class="card">
    <h2>Steering</h2>
    <svg id="gauge" viewBox="0 0 200 118" role="img" aria-label="steering gauge">
      <path class="arc" d="M 12 100 A 88 88 0 0 1 188 100"></path>
      <line class="tick" x1="100" y1="100" x2="100" y2="8"></line>
      <line class="tick" x1="100" y1="100" x2="12" y2="100"></line>
      <line class="tick" x1="100" y1="100" x2="188" y2="100"></line>
      <text x="4" y="114">-@STEER@°</text><text x="92" y="114">0</text><text x="172" y="114">+@STEER@°</text>
      <line id="needle-reported" class="needle reported" x1="100" y1="100" x2="100" y2="16"></line>
      <line id="needle-sent" class="needle sent" x1="100" y1="100" x2="100" y2="22"></line>
      <line id="needle-predicted" class="needle predicted" x1="100" y1="100" x2="100" y2="30"></line>
      <circle cx="100" cy="100" r="5" class="hub"></circle>
    </svg>
    <table class="legend">
      <tr><td><i class="sw predicted"></i>predicted</td><td id="steer-predicted">–</td></tr>
      <tr><td><i class="sw sent"></i>sent</td><td id="steer-sent">–</td></tr>
      <tr><td><i class="sw reported"></i>simulator's wheel</td><td id="steer-reported">–</td></tr>
    </table>
  </section>
  <section class="card">
    <h2>Speed</h2>
    <p class="big"><span id="speed">–</span> <small>mph, target <span id="target">–</span></small></p>
    <div class="track"><div id="speed-bar" class="fill speed"></div><div id="target-mark" class="mark"></div></div>
    <div class="scale"><span>0</span><span>@HALF_SPEED@</span><span>@SPEED@ mph</span></div>
    <h2>Throttle</h2>
    <p class="big"><span id="throttle">–</span> <small>sent (simulator had <span id="throttle-reported">–</span>)</small></p>
    <div class="track centered"><div id="throttle-bar" class="fill throttle"></div></div>
    <table class="legend">
      <tr><td>P term</td><td><div class="track centered small"><div id="p-bar" class="fill p"></div></div></td><td id="p-term">–</td></tr>
      <tr><td>I term</td><td><div class="track centered small"><div id="i-bar" class="fill i"></div></div></td><td id="i-term">–</td></tr>
    </table>
  </section>
  <section class="card">
    <h2>Latency <small>(telemetry in → reply sent, recent frames)</small></h2>
    <p class="big">p50 <span id="lat-p50">–</span> <small>ms</small> · p99 <span id="lat-p99">–</span> <small>ms</small></p>
    <svg id="spark" viewBox="0 0 300 70" preserveAspectRatio="none" role="img" aria-label="latency of recent frames">
      <polyline id="spark-line" points=""></polyline>
    </svg>
    <p class="caption">last <span id="spark-n">0</span> frames, top of the plot <span id="spark-max">–</span> ms</p>
    <div class="kv">
      <div><span class="k">frames/s</span><span id="fps" class="v">–</span></div>
      <div><span class="k">run time</span><span id="run-time" class="v">–</span></div>
      <div><span class="k">server up</span><span id="uptime" class="v">–</span></div>
    </div>
  </section>
  <section class="card">
    <h2>Errors</h2>
    <p class="big"><span id="errors">–</span> <small>frames with an error</small></p>
    <p class="k">last error <span id="last-error-from"></span></p>
    <pre id="last-error" class="error">–</pre>
    <p class="k">this frame</p>
    <pre id="frame-error" class="error">–</pre>
    <p class="k">run log faults (disk full or unwritable; frames are still counted)</p>
    <pre id="log-faults" class="error">–</pre>
  </section>
  <section class="card wide">
    <h2>Simulators <small>(<span id="n-connections">0</span> connected, <span id="connections-total">0</span> since start)</small></h2>
    <table class="conns"><thead><tr><th>client</th><th>sid</th><th>frames</th><th>errors</th><th>run time</th><th>run log</th></tr></thead>
      <tbody id="connections"></tbody></table>
    <table class="counters"><tr>
      <th>telemetry</th><td data-k="telemetry_total">–</td>
      <th>steer replies</th><td data-k="steer_replies">–</td>
      <th>manual replies</th><td data-k="manual_replies">–</td>
      <th>errors</th><td data-k="errors_total">–</td></tr></table>
  </section>
</main>
<footer>page updates/s <span id="updates-rate">–</span> · <a href="/dashboard.json">/dashboard.json</a> ·
  <a href="/status">/status</a> · <a href="/counters">/counters</a></footer>
</body></html>
"""

PAGE_CSS = """
:root { --bg:#11151c; --card:#1a2029; --fg:#e6e9ee; --dim:#8d97a5; --line:#2c3542;
  --pred:#4ea1ff; --sent:#3ddc84; --rep:#ffb020; --bad:#ff5d5d; }
* { box-sizing: border-box; }
body { margin:0; background:var(--bg); color:var(--fg); font:14px/1.35 system-ui, sans-serif; }
header { display:flex; flex-wrap:wrap; align-items:baseline; gap:12px; padding:10px 16px;
  border-bottom:1px solid var(--line); }
h1 { font-size:18px; margin:0; }
h2 { font-size:13px; margin:0 0 6px; color:var(--dim); font-weight:600; text-transform:uppercase; letter-spacing:.04em; }
h2 small { text-transform:none; letter-spacing:0; font-weight:400; }
.facts { color:var(--dim); }
.path { font-family:ui-monospace, monospace; font-size:12px; word-break:break-all; }
.pill { padding:2px 10px; border-radius:10px; font-weight:600; font-size:12px; }
.pill.live { background:#174d2e; color:#6ff0a4; } .pill.wait { background:#3b3415; color:#ffd65c; }
.pill.down { background:#4d1717; color:#ff8c8c; }
main { display:grid; grid-template-columns:repeat(auto-fill, minmax(300px, 1fr)); gap:12px; padding:12px 16px; }
.card { background:var(--card); border:1px solid var(--line); border-radius:8px; padding:10px 12px; min-width:0;
  contain:layout paint; }
.card.wide { grid-column:span 2; }
@media (max-width: 700px) { .card.wide { grid-column:span 1; } }
.frame { position:relative; width:100%; aspect-ratio:2/1; background:#000; overflow:hidden; }
.frame img, .input img { position:absolute; inset:0; width:100%; height:100%; }
#crop { position:absolute; border:2px solid #ffe14d; box-shadow:0 0 0 9999px rgba(0,0,0,.28); pointer-events:none; }
.input { position:relative; width:100%; aspect-ratio:200/66; background:#000; }
.input img { image-rendering:pixelated; }
.caption { color:var(--dim); margin:6px 0 0; font-size:12px; }
svg text { fill:var(--dim); font-size:10px; }
#gauge { width:100%; max-height:170px; }
.arc { fill:none; stroke:var(--line); stroke-width:10; }
.tick { stroke:var(--line); stroke-width:1; }
.needle { stroke-width:4; stroke-linecap:round; }
.needle.predicted { stroke:var(--pred); } .needle.sent { stroke:var(--sent); } .needle.reported { stroke:var(--rep); }
.hub { fill:var(--fg); }
.legend { width:100%; border-collapse:collapse; }
.legend td { padding:2px 4px; } .legend td:last-child { text-align:right; font-variant-numeric:tabular-nums; }
.sw { display:inline-block; width:10px; height:10px; border-radius:2px; margin-right:6px; }
.sw.predicted { background:var(--pred); } .sw.sent { background:var(--sent); } .sw.reported { background:var(--rep); }
.big { font-size:24px; margin:2px 0 6px; font-variant-numeric:tabular-nums; }
.big small { font-size:12px; color:var(--dim); }
.track { position:relative; height:14px; background:#0d1117; border:1px solid var(--line); border-radius:3px; margin:4px 0; }
.track.small { height:8px; min-width:120px; }
.track.centered::after { content:""; position:absolute; left:50%; top:-2px; bottom:-2px; width:1px; background:var(--dim); }
.fill { position:absolute; top:0; bottom:0; left:0; width:0; }
.fill.speed { background:var(--pred); } .fill.throttle { background:var(--sent); }
.fill.p { background:#b48cff; } .fill.i { background:#ff8cc6; }
.mark { position:absolute; top:-4px; bottom:-4px; width:3px; background:var(--rep); left:0; }
.scale { display:flex; justify-content:space-between; color:var(--dim); font-size:11px; margin-bottom:10px; }
#spark { width:100%; height:70px; background:#0d1117; border:1px solid var(--line); border-radius:3px; }
#spark-line { fill:none; stroke:var(--pred); stroke-width:1.5; vector-effect:non-scaling-stroke; }
.kv { display:grid; grid-template-columns:repeat(3, 1fr); gap:6px; margin-top:8px; }
.kv div { display:flex; flex-direction:column; } .k { color:var(--dim); font-size:12px; margin:4px 0 2px; }
.v { font-size:18px; font-variant-numeric:tabular-nums; }
pre.error { white-space:pre-wrap; word-break:break-all; margin:0 0 6px; padding:6px; background:#0d1117;
  border-radius:4px; min-height:1.6em; font-size:12px; color:var(--bad); }
pre.error.none { color:var(--dim); }
pre.error.old { color:var(--dim); text-decoration:line-through; }
table.conns { width:100%; border-collapse:collapse; font-size:12px; }
.conns th, .conns td { text-align:left; padding:3px 6px; border-bottom:1px solid var(--line); }
.conns td { font-family:ui-monospace, monospace; word-break:break-all; }
table.counters { margin-top:10px; font-size:12px; color:var(--dim); }
.counters th { font-weight:400; padding-right:4px; } .counters td { padding-right:14px; color:var(--fg); }
footer { color:var(--dim); font-size:12px; padding:0 16px 14px; }
a { color:var(--pred); }
"""

PAGE_JS = r"""
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  let pollMs = @POLL_MS@, pictureMs = @PICTURE_MS@;
  const MAX_STEER_DEG = @STEER@, MAX_SPEED_MPH = @SPEED@;
  let shownSeq = null;        // frame whose pictures are on the page
  let lastPictureAsk = -1e9;  // performance.now() when pictures were last asked for
  let timer = null, polling = false;
  let lastFrameSeq = null, lastFrameChange = 0, lastSpark = "", factsKey = "", lastRateShown = -1e9;
  let writes = 0;             // DOM writes made (text, attributes, styles): none when nothing changed
  const written = new Map();  // "id|what" -> the value last written there
  const updateTimes = [];

  // Every write goes through one of these three, and only when the value differs from the one on
  // the page: an update where nothing changed touches nothing, so the browser re-renders nothing.
  function setText(id, text, el) {
    el = el || $(id);
    const t = String(text);
    if (el.textContent !== t) { el.textContent = t; writes++; }     // textContent only: never markup
  }
  function setAttr(id, name, value) {
    const key = id + "|" + name, v = String(value);
    if (written.get(key) !== v) { written.set(key, v); $(id).setAttribute(name, v); writes++; }
  }
  function setStyle(id, prop, value) {
    const key = id + "|style." + prop, v = String(value);
    if (written.get(key) !== v) { written.set(key, v); $(id).style[prop] = v; writes++; }
  }
  function setClass(id, name, on) {
    const el = $(id);
    if (el.classList.contains(name) !== !!on) { el.classList.toggle(name, !!on); writes++; }
  }

  function num(v, digits) {
    return (v === null || v === undefined || !Number.isFinite(Number(v))) ? "–" : Number(v).toFixed(digits);
  }
  function duration(s, digits) {
    if (s === null || s === undefined) return "–";
    const d = digits === undefined ? 1 : digits, m = Math.floor(s / 60);
    return m > 0 ? m + " min " + (s - 60 * m).toFixed(d) + " s" : Number(s).toFixed(d) + " s";
  }
  function clamp(v, lo, hi) { return Math.max(lo, Math.min(hi, v)); }
  function pct(v) { return v.toFixed(1) + "%"; }
  function needle(id, value) {
    if (value === null || value === undefined) { setAttr(id, "visibility", "hidden"); return; }
    setAttr(id, "visibility", "visible");
    setAttr(id, "transform", "rotate(" + (clamp(Number(value), -1, 1) * 90).toFixed(1) + " 100 100)");
  }
  function centeredBar(id, value) {          // value in [-1, 1] around the middle of the track
    const v = (value === null || value === undefined) ? 0 : clamp(Number(value), -1, 1);
    setStyle(id, "left", pct(50 + Math.min(0, v) * 50));
    setStyle(id, "width", pct(Math.abs(v) * 50));
  }
  function steer(v, deg) {
    if (v === null || v === undefined) return "–";
    return num(v, 3) + "  (" + num(deg !== undefined ? deg : v * MAX_STEER_DEG, 1) + "°)";
  }

  function setStatus(kind, text) {
    const el = $("status"), cls = "pill " + kind;
    if (el.className !== cls) { el.className = cls; writes++; }
    setText("status", text);
  }

  function showPictures(p) {
    // data: URLs the server made (image types it chose, base64 it checked): a property, not markup
    if (!p || typeof p.camera !== "string" || !p.camera.startsWith("data:image/") ||
        typeof p.input !== "string" || !p.input.startsWith("data:image/bmp;base64,")) return;
    $("camera").src = p.camera;
    $("input").src = p.input;
    writes += 2;
    shownSeq = p.seq;
    document.body.dataset.imageSeq = String(p.seq);
    document.body.dataset.pictureUpdates = String(Number(document.body.dataset.pictureUpdates || 0) + 1);
  }

  function renderFacts(s) {               // the checkpoint's facts: written once, not every update
    const m = s.model, key = JSON.stringify([m, s.server.listening]);
    if (key === factsKey) return;
    factsKey = key;
    setText("model-arch", m.arch);
    setText("model-runtime", m.runtime + " on " + m.device + (m.threads ? ", " + m.threads + " thread(s)" : ""));
    setText("model-checkpoint", m.checkpoint);
    setText("listening", s.server.listening);
    const fw = m.frame[0], fh = m.frame[1];
    setStyle("crop", "left", pct(100 * m.crop.left / fw));
    setStyle("crop", "top", pct(100 * m.crop.top / fh));
    setStyle("crop", "width", pct(100 * (m.crop.right - m.crop.left) / fw));
    setStyle("crop", "height", pct(100 * (m.crop.bottom - m.crop.top) / fh));
    setStyle("input-box", "aspectRatio", m.input[0] + " / " + m.input[1]);
    setText("input-size", m.input[0] + "×" + m.input[1]);
    setText("input-color", m.color_space === "rgb" ? "RGB" : m.color_space.toUpperCase() + " planes shown as R, G, B");
    setText("input-rows", m.crop.top + "–" + m.crop.bottom);
    setText("input-cols", m.crop.left + "–" + m.crop.right);
  }

  function renderFrame(f) {
    setText("frame-seq", f.number === null || f.number === undefined ? "–" : f.number);
    setText("frame-time", num(f.time_s, 2));
    setText("frame-event", f.event);
    setText("frame-sid", f.sid);
    needle("needle-predicted", f.steering.predicted);
    needle("needle-sent", f.steering.sent);
    needle("needle-reported", f.steering.reported);
    setText("steer-predicted", steer(f.steering.predicted));
    setText("steer-sent", steer(f.steering.sent));
    setText("steer-reported", steer(f.steering.reported, f.steering.reported_deg));
    setText("speed", num(f.speed_mph, 1));
    setStyle("speed-bar", "width", pct(clamp(100 * (f.speed_mph || 0) / MAX_SPEED_MPH, 0, 100)));
    setText("throttle", num(f.throttle.sent, 3));
    setText("throttle-reported", num(f.throttle.reported, 3));
    centeredBar("throttle-bar", f.throttle.sent);
    centeredBar("p-bar", f.throttle.p_term);
    centeredBar("i-bar", f.throttle.i_term);
    setText("p-term", num(f.throttle.p_term, 3));
    setText("i-term", num(f.throttle.i_term, 3));
    setText("stage-decode", num(f.stages_ms.decode, 2));
    setText("stage-preprocess", num(f.stages_ms.preprocess, 2));
    setText("stage-inference", num(f.stages_ms.inference, 2));
    setText("run-time", duration(f.run_time_s));
    setText("frame-error", f.error || "none");
    setClass("frame-error", "none", !f.error);
    if (f.seq !== lastFrameSeq) { lastFrameSeq = f.seq; lastFrameChange = performance.now(); }
  }

  function renderSpark(pts) {             // redrawn only when the latencies changed
    setText("spark-n", pts.length);
    const key = pts.length + ":" + pts[0] + ":" + pts[pts.length - 1];
    if (pts.length < 2 || key === lastSpark) return;
    lastSpark = key;
    const sorted = pts.slice().sort((a, b) => a - b);
    const top = Math.max(0.5, sorted[Math.floor(0.99 * (sorted.length - 1))] * 1.25);
    const coords = pts.map((v, i) => (300 * i / (pts.length - 1)).toFixed(1) + "," +
                                     (70 - 68 * Math.min(v, top) / top).toFixed(1));
    setAttr("spark-line", "points", coords.join(" "));
    setText("spark-max", num(top, 2));
  }

  function renderConnections(conns) {     // rows kept and their cells rewritten only where changed
    const body = $("connections");
    while (body.rows.length > conns.length) { body.deleteRow(-1); writes++; }
    while (body.rows.length < conns.length) {
      const tr = body.insertRow(-1);
      for (let i = 0; i < 6; i++) tr.insertCell(-1);
      writes++;
    }
    conns.forEach((c, r) => {
      const cells = body.rows[r].cells;
      [c.client, c.sid, c.frames, c.errors, duration(c.run_time_s, 0), c.run_dir || "off"].forEach(
        (v, i) => setText(null, v, cells[i]));
    });
  }

  function render(s) {
    pollMs = (s.server && s.server.poll_ms) || pollMs;
    pictureMs = (s.dashboard && s.dashboard.picture_ms) || pictureMs;
    renderFacts(s);
    if (s.frame) renderFrame(s.frame);
    setText("target", num(s.server.target_speed_mph, 1));
    setStyle("target-mark", "left", pct(clamp(100 * s.server.target_speed_mph / MAX_SPEED_MPH, 0, 100)));
    setText("lat-p50", num(s.latency_ms.p50, 2));
    setText("lat-p99", num(s.latency_ms.p99, 2));
    renderSpark(s.latency_ms.recent);
    setText("fps", num(s.frames_per_s, 0));
    setText("uptime", duration(s.server.uptime_s, 0));
    setText("errors", s.errors);
    setText("last-error", s.last_error || "none");
    setClass("last-error", "none", !s.last_error);
    const from = s.last_error_from;
    setClass("last-error", "old", !!(s.last_error && from && !from.connected));
    setText("last-error-from", !s.last_error || !from ? "" : "(connection " + from.sid + ", " +
            (from.connected ? "connected" : "ended") + ", " + duration(from.age_s, 0) + " ago)");
    setText("log-faults", s.log_faults ? s.log_faults + ": " + s.last_log_fault : "none");
    setClass("log-faults", "none", !s.log_faults);
    setText("n-connections", s.connections.length);
    setText("connections-total", s.connections_total);
    document.querySelectorAll("[data-k]").forEach((el) => {
      const v = s.totals[el.dataset.k];
      setText(null, (v === undefined || v === null) ? "–" : v, el);
    });
    renderConnections(s.connections);
    if (!s.connections.length) setStatus("wait", "waiting for a simulator");
    else if (performance.now() - lastFrameChange < 1500) setStatus("live", "live");
    else setStatus("wait", "connected, no new frame");
    showPictures(s.pictures);
  }

  function counted() {
    const now = performance.now();
    updateTimes.push(now);
    while (updateTimes.length && now - updateTimes[0] > 4000) updateTimes.shift();
    document.body.dataset.updates = String(Number(document.body.dataset.updates) + 1);
    document.body.dataset.domWrites = String(writes);
    if (updateTimes.length > 1 && now - lastRateShown >= 1000) {     // the footer's rate: once a second
      lastRateShown = now;
      const rate = (updateTimes.length - 1) / ((now - updateTimes[0]) / 1000);
      setText("updates-rate", rate.toFixed(1));
      document.body.dataset.rate = rate.toFixed(2);
    }
  }

  async function poll() {
    timer = null;
    if (document.hidden || polling) return;       // hidden: nothing is sent until it is shown
    polling = true;
    const t0 = performance.now();
    let url = "/dashboard.json";
    if (t0 - lastPictureAsk >= pictureMs - pollMs / 2) {   // pictures at a lower rate than the numbers
      lastPictureAsk = t0;
      url += "?pictures=" + (shownSeq === null ? "none" : shownSeq);
    }
    try {
      const r = await fetch(url, { cache: "no-store" });
      if (!r.ok) throw new Error("HTTP " + r.status);
      render(await r.json());
      counted();
    } catch (e) {
      setStatus("down", "server unreachable");
    }
    polling = false;
    if (document.hidden) setStatus("wait", "paused while hidden");   // hidden while this answer was on its way
    else timer = setTimeout(poll, Math.max(0, pollMs - (performance.now() - t0)));
  }
  document.addEventListener("visibilitychange", () => {
    document.body.dataset.visibility = document.visibilityState;
    if (document.hidden) {
      if (timer !== null) { clearTimeout(timer); timer = null; }
      setStatus("wait", "paused while hidden");
    } else if (timer === null && !polling) {
      poll();
    }
  });
  poll();
})();
"""

_FILLED = {"@STEER@": f"{MAX_STEER_ANGLE_DEG:g}", "@SPEED@": f"{MAX_SPEED_MPH:g}", "@HALF_SPEED@": f"{MAX_SPEED_MPH / 2:g}",
           "@POLL_MS@": f"{POLL_MS:d}", "@PICTURE_MS@": f"{PICTURE_MS:d}"}
for _key, _value in _FILLED.items():
    PAGE_HTML, PAGE_JS = PAGE_HTML.replace(_key, _value), PAGE_JS.replace(_key, _value)
