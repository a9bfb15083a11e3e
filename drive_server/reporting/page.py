"""Self-contained HTML pages: one per run, one comparing runs. No external JS, CSS or images:
plots are PNG data URIs, so the one file can be mailed. Every text from a run folder (which a
client or an older version may have put there) goes through html.escape."""
from __future__ import annotations

import base64
import html
import math
from datetime import datetime, timezone
from pathlib import Path

from drive_server.reporting.plots import Plot
from drive_server.reporting.rundata import RunData

#: the errors table lists at most this many rows (the timeline plot shows all)
MAX_ERROR_ROWS = 100
MAX_CELL_CHARS = 300
DASH = "\u2014"
MPS2 = "m/s\u00b2"

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:1.2em auto;max-width:1150px;
color:#1b1b1b;padding:0 1em}
h1{font-size:1.45em;margin-bottom:.2em}h2{font-size:1.1em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.9em;margin:.4em 0}td,th{border:1px solid #ddd;padding:.25em .6em;
text-align:left;vertical-align:top}th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}
.notes{background:#fff6dd;border:1px solid #e8c860;padding:.5em 1em;margin:.8em 0}
.bad{color:#b00020;font-weight:600}.good{color:#1b7f2a;font-weight:600}
img{max-width:100%;height:auto;display:block;margin:.3em 0}figure{margin:0 0 1em 0}
figcaption{color:#555;font-size:.85em}.muted{color:#666}code{background:#f4f4f4;padding:0 .25em}
"""


def esc(value) -> str:
    return html.escape(str(value), quote=True)


def data_uri(data: bytes, mime: str = "image/png") -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def _num(value, digits: int = 2, unit: str = "") -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "\u2014" if value is None else esc(value)
    if isinstance(value, float) and not math.isfinite(value):
        return "\u2014"
    text = f"{value:.{digits}f}" if isinstance(value, float) else str(value)
    return esc(text + (f" {unit}" if unit else ""))


def summary_rows(run: RunData, trace=None) -> list[tuple[str, str]]:
    """(label, HTML value) pairs for a run's header; values already escaped."""
    s, st = run.summary, run.stats()
    lat = st["latency_ms"]
    rows: list[tuple[str, str]] = []
    model = s.get("model")
    arch = " ".join(esc(s[k]) for k in ("arch", "runtime", "device") if s.get(k))
    rows.append(("checkpoint", (esc(model) if model else "<span class='muted'>not recorded</span>")
                 + (f" <span class='muted'>({arch})</span>" if arch else "")))
    if s.get("started_at"):
        rows.append(("started", esc(s["started_at"])))
    rows.append(("frames", _num(st["frames"])
                 + (f" <span class='muted'>({_num(s.get('steer_frames'))} steer, {_num(s.get('manual_frames'))} manual)</span>"
                    if "steer_frames" in s else "")
                 + (f"; {st['recorded_frames']} JPEGs recorded" if st["recorded_frames"] else "")))
    if run.has_summary:
        rows.append(("run time", _num(s.get("run_time_s"), 1, "s")))
        rows.append(("end reason", esc(s.get("end_reason", "\u2014"))))
    else:
        rows.append(("run time", "<span class='bad'>no summary.json</span> (run cut short?); frames span "
                     + _num(st["duration_s"], 1, "s")))
    rows.append(("duration", _num(s.get("duration_s", st["duration_s"]), 1, "s")))
    if "distance_m" in s:
        rows.append(("distance", _num(s.get("distance_m"), 1, "m") + ", mean speed "
                     + _num(s.get("mean_speed_mph"), 2, "mph") + ", target " + _num(s.get("target_speed_mph"), 1, "mph")))
    rows.append(("latency (telemetry.csv)", "p50 " + _num(lat["p50"], 2, "ms") + ", p90 " + _num(lat["p90"], 2, "ms")
                 + ", p99 " + _num(lat["p99"], 2, "ms") + ", max " + _num(lat["max"], 2, "ms")))
    stage = st["stage_ms_p50"]
    rows.append(("stage medians", ", ".join(f"{k} {_num(v, 3, 'ms')}" for k, v in stage.items())))
    kinds = st["error_kinds"]
    err = (f"<span class='bad'>{st['errors']}</span>: " + ", ".join(f"{esc(k)} \u00d7{v}" for k, v in kinds.items())
           if st["errors"] else "<span class='good'>0</span>")
    rows.append(("errors", err))
    if run.is_builtin():
        rows.append(("built-in simulator", f"track {esc(s.get('track'))}, {esc(s.get('clock', '?'))} clock, look "
                     f"{esc(s.get('look', 'default'))}, grip {_num(s.get('grip_mps2'), 1, MPS2)}, "
                     f"actuation latency {_num(s.get('actuation_latency_ms'), 0, 'ms')}"))
        off = s.get("off_track")
        rows.append(("on the road", _num(s.get("run_time_s"), 1, "s")
                     + (" <span class='bad'>then off track</span>" if off else " <span class='good'>never off track</span>")
                     + f", laps {_num(s.get('laps'))}, autonomy {_num(s.get('autonomy_pct'), 1, '%')}"))
        rows.append(("|cross-track error|", "mean " + _num(s.get("mean_abs_cte_m"), 3, "m") + ", max "
                     + _num(s.get("max_abs_cte_m"), 3, "m")
                     + (f" <span class='muted'>(rebuilt trace: mean {_num(trace.mean_abs_cte_m, 3, 'm')}, "
                        f"max {_num(trace.max_abs_cte_m, 3, 'm')})</span>" if trace is not None and trace.mean_abs_cte_m is not None else "")))
    return rows


def _table(rows: list[tuple[str, str]]) -> str:
    return "<table>" + "".join(f"<tr><th>{esc(k)}</th><td>{v}</td></tr>" for k, v in rows) + "</table>"


def _notes(notes: list[str]) -> str:
    if not notes:
        return ""
    items = "".join(f"<li>{esc(n)}</li>" for n in dict.fromkeys(notes))
    return f"<div class='notes'><strong>Notes</strong><ul>{items}</ul></div>"


def _plot_html(plot: Plot) -> str:
    if plot.png is None:
        return f"<h2>{esc(plot.title)}</h2><p class='muted'>{esc(plot.why_not)}</p>"
    return (f"<h2>{esc(plot.title)}</h2><figure><img alt='{esc(plot.key)} plot' "
            f"src='{data_uri(plot.png)}'></figure>")


def _errors_table(run: RunData) -> str:
    rows = run.error_rows()
    if not rows:
        return ""
    t = run.t()
    body = []
    for j in rows[:MAX_ERROR_ROWS]:
        text = run.text["error"][j]
        if len(text) > MAX_CELL_CHARS:
            text = text[:MAX_CELL_CHARS] + "\u2026"
        frame = run.num["frame"][j]
        body.append(f"<tr><td class='num'>{_num(int(frame) if math.isfinite(frame) else None)}</td>"
                    f"<td class='num'>{_num(float(t[j]), 2)}</td><td>{esc(text)}</td></tr>")
    more = (f"<p class='muted'>\u2026 and {len(rows) - MAX_ERROR_ROWS} more (all are in telemetry.csv)</p>"
            if len(rows) > MAX_ERROR_ROWS else "")
    return ("<h2>Errors</h2><table><tr><th>frame</th><th>" + esc(run.time_label) + "</th><th>error</th></tr>"
            + "".join(body) + "</table>" + more)


def _page(title: str, body: str) -> str:
    made = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>{body}"
            f"<p class='muted'>Made by <code>python -m drive_server.report</code> at {esc(made)}.</p>"
            "</body></html>\n")


def run_page(run: RunData, plots: list[Plot], trace=None, picture_jpeg: bytes | None = None,
             picture_note: str = "") -> str:
    notes = list(run.notes)
    if trace is not None:
        notes += trace.notes
    for p in plots:
        notes += p.notes
    parts = [f"<h1>Run {esc(run.name)}</h1>", f"<p class='muted'>{esc(run.dir)}</p>",
             _table(summary_rows(run, trace)), _notes(notes)]
    cte_plot = next((p for p in plots if p.key == "cte"), None)
    for p in plots:
        if p.key != "cte":
            parts.append(_plot_html(p))
    if run.is_builtin():
        if cte_plot is not None:
            parts.append(_plot_html(cte_plot))
        parts.append("<h2>The driven path from above (built-in simulator)</h2>")
        if picture_jpeg:
            parts.append(f"<figure><img alt='top-down path' src='{data_uri(picture_jpeg, 'image/jpeg')}'>"
                         "<figcaption>Drawn by the simulator: path colored by |cross-track error| "
                         "(green 0 m, yellow 1 m, red 2 m or more), white dot = start, black dot = end."
                         "</figcaption></figure>")
        else:
            parts.append(f"<p class='muted'>{esc(picture_note or 'no top-down picture in the run folder')}</p>")
    parts.append(_errors_table(run))
    return _page(f"Run {run.name}", "".join(parts))


def compare_page(runs: list[RunData], plots: list[Plot], traces: list | None = None) -> str:
    per_run = [dict(summary_rows(r, tr)) for r, tr in zip(runs, traces or [None] * len(runs))]
    labels = list(dict.fromkeys(k for rows in per_run for k in rows))
    head = "<tr><th></th>" + "".join(f"<th>{esc(r.name)}</th>" for r in runs) + "</tr>"
    body = "".join("<tr><th>" + esc(k) + "</th>" + "".join(f"<td>{rows.get(k, DASH)}</td>" for rows in per_run)
                   + "</tr>" for k in labels)
    notes: list[str] = []
    for r in runs:
        notes += [f"{r.name}: {n}" for n in r.notes]
    for tr, r in zip(traces or [], runs):
        if tr is not None:
            notes += [f"{r.name}: {n}" for n in tr.notes]
    for p in plots:
        notes += p.notes
    parts = [f"<h1>Comparing {len(runs)} runs</h1>",
             "<ol>" + "".join(f"<li>{esc(r.label())} <span class='muted'>{esc(r.dir)}</span></li>" for r in runs) + "</ol>",
             f"<table>{head}{body}</table>", _notes(notes)]
    parts += [_plot_html(p) for p in plots]
    return _page(f"Comparing {len(runs)} runs", "".join(parts))


def sim_picture(run: RunData, max_width_px: int = 1100) -> tuple[bytes | None, str]:
    """The simulator's top-down picture of the run, re-encoded as JPEG (a tenth of the PNG's size)."""
    candidates = [run.dir / "sim_track.png"]
    png = run.summary.get("png")
    if isinstance(png, str) and png.lower().endswith(".png"):     # --sim-out put it elsewhere
        candidates.append(Path(png))
    for path in candidates:
        if path.is_file():
            import cv2
            import numpy as np

            img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                return None, f"{path.name}: not a readable image"
            if img.shape[1] > max_width_px:
                h = int(round(img.shape[0] * max_width_px / img.shape[1]))
                img = cv2.resize(img, (max_width_px, h), interpolation=cv2.INTER_AREA)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 88])
            return (buf.tobytes(), "") if ok else (None, "cannot encode the picture")
    return None, "no top-down picture (sim_track.png) in the run folder"
