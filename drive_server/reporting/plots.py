"""The report's plots: matplotlib figures rendered to PNG bytes (Agg, no display needed).

Every function takes a list of runs: one run gives the single-run plot (several series, e.g.
predicted / sent / reported steering), two or more give the same plot overlaid, one color per
run (A/B of checkpoints). Each returns a Plot: PNG bytes, or None with the reason, plus notes
(e.g. a column an older run folder lacks).
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

from drive_server.reporting.rundata import STAGES, RunData
from models.core.vehicle import MAX_STEER_ANGLE_DEG

#: lines longer than this are thinned for drawing (every k-th point); the numbers are not
MAX_POINTS = 20000
WIDTH_IN, HEIGHT_IN, DPI = 11.0, 3.2, 100
MAX_ERROR_KINDS = 12
OTHER_KINDS = "(other kinds)"
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


@dataclass
class Plot:
    key: str
    title: str
    png: bytes | None = None
    why_not: str = ""
    notes: list[str] = field(default_factory=list)


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def mpl_text(text: str, limit: int = 60) -> str:
    """Client-sent text made safe for a matplotlib label: no mathtext, bounded length."""
    text = " ".join(str(text).split())
    if len(text) > limit:
        text = text[:limit - 1] + "\u2026"
    return text.replace("$", r"\$")


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def _thin(x: np.ndarray, y: np.ndarray):
    if x.size > MAX_POINTS:
        k = int(np.ceil(x.size / MAX_POINTS))
        return x[::k], y[::k]
    return x, y


def rolling_median(v: np.ndarray, window: int = 21) -> np.ndarray:
    """Centered running median (the edges use what is there)."""
    if v.size < window:
        return np.full(v.size, float(np.median(v))) if v.size else v
    half = window // 2
    padded = np.pad(v, half, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(padded, window), axis=1)


def _color(i: int) -> str:
    return COLORS[i % len(COLORS)]


def _series(ax, run: RunData, column: str, notes: list[str], scale: float = 1.0, **kw) -> bool:
    """Plot run's column against time; note and skip when the column is missing or empty."""
    if not run.has(column):
        notes.append(f"{run.name}: no column {column} in telemetry.csv")
        return False
    y = run.num[column] * scale
    if not np.isfinite(y).any():
        return False
    x, y = _thin(run.t(), y)
    ax.plot(x, y, **kw)
    return True


def _finish(ax, runs: list[RunData], ylabel: str, title: str, any_legend: bool = True) -> None:
    ax.set_xlabel(runs[0].time_label)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=11)
    ax.grid(True, alpha=0.3)
    if any_legend and ax.get_legend_handles_labels()[0]:
        # outside the axes, on the right: never over the data
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False)


def _empty(key: str, title: str, runs: list[RunData], notes: list[str], what: str) -> Plot:
    if all(r.n == 0 for r in runs):
        return Plot(key, title, why_not="the run has no frames", notes=notes)
    return Plot(key, title, why_not=what, notes=notes)


def steering(runs: list[RunData]) -> Plot:
    key = "steering"
    title = ("Steering: predicted, sent and reported by the simulator (\u00b11 = \u00b125\u00b0)" if len(runs) == 1
             else "Steering: sent (solid) and reported by the simulator (dotted), \u00b11 = \u00b125\u00b0")
    plt = _plt()
    notes: list[str] = []
    fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
    drawn = False
    single = len(runs) == 1
    for i, r in enumerate(runs):
        if single:
            drawn |= _series(ax, r, "predicted_steering", notes, lw=1.0, color="#1f77b4", label="predicted")
            drawn |= _series(ax, r, "sent_steering", notes, lw=1.0, color="#d62728", ls="--", label="sent")
            drawn |= _series(ax, r, "telemetry_steering_deg", notes, scale=1.0 / MAX_STEER_ANGLE_DEG, lw=1.0,
                             color="#2ca02c", alpha=0.8, label="reported wheel angle / 25 deg")
        else:
            drawn |= _series(ax, r, "sent_steering", notes, lw=1.0, color=_color(i),
                             label=mpl_text(r.label()) + " sent")
            drawn |= _series(ax, r, "telemetry_steering_deg", notes, scale=1.0 / MAX_STEER_ANGLE_DEG, lw=0.8,
                             ls=":", color=_color(i), label=mpl_text(r.label()) + " reported")
    if not drawn:
        plt.close(fig)
        return _empty(key, title, runs, notes, "no steering values in telemetry.csv")
    _finish(ax, runs, "steering (-1 left .. +1 right)", title)
    return Plot(key, title, _png(fig), notes=notes)


def speed(runs: list[RunData]) -> Plot:
    key, title = "speed", "Speed against the target"
    plt = _plt()
    notes: list[str] = []
    fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
    drawn = False
    targets = set()
    for i, r in enumerate(runs):
        label = "speed" if len(runs) == 1 else mpl_text(r.label())
        drawn |= _series(ax, r, "speed_mph", notes, lw=1.0, color=_color(i), label=label)
        target = r.summary.get("target_speed_mph")
        if isinstance(target, (int, float)):
            targets.add(float(target))
        elif r.n:
            notes.append(f"{r.name}: the target speed is not in summary.json")
    if not drawn:
        plt.close(fig)
        return _empty(key, title, runs, notes, "no speed values in telemetry.csv")
    for target in sorted(targets):
        ax.axhline(target, color="black", lw=1.0, ls="--", label=f"target {target:g} mph")
    _finish(ax, runs, "mph", title)
    return Plot(key, title, _png(fig), notes=notes)


def throttle(runs: list[RunData]) -> Plot:
    key, title = "throttle", "Throttle sent, with the PI controller's P and I terms"
    plt = _plt()
    notes: list[str] = []
    fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
    drawn = False
    for i, r in enumerate(runs):
        if len(runs) == 1:
            drawn |= _series(ax, r, "sent_throttle", notes, lw=1.2, color="black", label="throttle sent")
            drawn |= _series(ax, r, "p_term", notes, lw=0.9, color="#1f77b4", label="P term")
            drawn |= _series(ax, r, "i_term", notes, lw=0.9, color="#ff7f0e", label="I term")
        else:
            drawn |= _series(ax, r, "sent_throttle", notes, lw=1.0, color=_color(i),
                             label=mpl_text(r.label()) + " throttle")
            drawn |= _series(ax, r, "i_term", notes, lw=0.8, ls=":", color=_color(i),
                             label=mpl_text(r.label()) + " I term")
    if not drawn:
        plt.close(fig)
        return _empty(key, title, runs, notes, "no throttle values in telemetry.csv")
    _finish(ax, runs, "throttle (-1 brake .. +1)", title)
    return Plot(key, title, _png(fig), notes=notes)


def latency(runs: list[RunData]) -> Plot:
    key, title = "latency", "Server latency per frame (telemetry in to reply out) and its histogram"
    plt = _plt()
    notes: list[str] = []
    fig, (ax, hx) = plt.subplots(1, 2, figsize=(WIDTH_IN, HEIGHT_IN), gridspec_kw={"width_ratios": [2.2, 1]})
    values = []
    for i, r in enumerate(runs):
        if not r.has("latency_ms"):
            notes.append(f"{r.name}: no column latency_ms in telemetry.csv")
            continue
        lat = r.num["latency_ms"]
        ok = np.isfinite(lat)
        if not ok.any():
            continue
        p50, p99 = np.percentile(lat[ok], [50, 99])
        label = (f"p50 {p50:.2f} ms, p99 {p99:.2f} ms" if len(runs) == 1
                 else f"{mpl_text(r.label())}: p50 {p50:.2f}, p99 {p99:.2f} ms")
        x, y = _thin(r.t()[ok], lat[ok])
        ax.plot(x, y, lw=0.7, color=_color(i), label=label)
        values.append((i, lat[ok], label))
    if not values:
        plt.close(fig)
        return _empty(key, title, runs, notes, "no latency values in telemetry.csv")
    top = max(float(np.percentile(v, 99.5)) for _, v, _ in values)
    lo = min(float(v.min()) for _, v, _ in values)
    bins = np.linspace(max(0.0, lo), max(top, lo + 1e-3) * 1.05, 60)
    several = len(values) > 1
    for i, v, label in values:
        # several runs: share of each run's frames, so that runs of different lengths compare
        hx.hist(np.clip(v, bins[0], bins[-1]), bins=bins, histtype="step" if several else "stepfilled",
                weights=np.full(v.size, 100.0 / v.size) if several else None,
                color=_color(i), alpha=0.8 if several else 0.6, lw=1.2)
    hx.set_xlabel("ms (last bin: that or more)")
    hx.set_ylabel("% of the run's frames" if several else "frames")
    # a few spikes must not flatten the curve: cut the y axis, say the maximum
    peak = max(float(v.max()) for _, v, _ in values)
    cap = max(float(np.percentile(v, 99.5)) for _, v, _ in values) * 2.0
    if peak > cap:
        ax.set_ylim(0, cap)
        ax.text(0.99, 0.97, f"max {peak:.1f} ms (off the scale)", transform=ax.transAxes, va="top", ha="right",
                fontsize=8, bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
    hx.grid(True, alpha=0.3)
    _finish(ax, runs, "ms", title, any_legend=False)
    handles, labels = ax.get_legend_handles_labels()
    hx.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    return Plot(key, title, _png(fig), notes=notes)


def stages(runs: list[RunData]) -> Plot:
    key, title = "stages", "Server stage timings: JPEG decode, preprocessing, inference"
    plt = _plt()
    notes: list[str] = []
    stage_colors = {"decode": "#1f77b4", "preprocess": "#ff7f0e", "inference": "#2ca02c"}
    if len(runs) == 1:
        r = runs[0]
        fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
        drawn = False
        for stage in STAGES:
            col = f"{stage}_ms"
            if not r.has(col):
                notes.append(f"{r.name}: no column {col} in telemetry.csv")
                continue
            v = r.num[col]
            ok = np.isfinite(v)
            if not ok.any():
                continue
            x, y = _thin(r.t()[ok], v[ok])
            ax.plot(x, y, lw=0.5, color=stage_colors[stage], alpha=0.25)
            xs, ys = _thin(r.t()[ok], rolling_median(v[ok]))
            ax.plot(xs, ys, lw=1.4, color=stage_colors[stage],
                    label=f"{stage}: median {np.median(v[ok]):.3f} ms")
            drawn = True
        if not drawn:
            plt.close(fig)
            return _empty(key, title, runs, notes, "no stage timings in telemetry.csv")
        _finish(ax, runs, "ms (faint: each frame, line: median of 21)", title)
        return Plot(key, title, _png(fig), notes=notes)
    # comparison: medians and p90 side by side
    fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
    width = 0.8 / len(runs)
    drawn = False
    for i, r in enumerate(runs):
        med, p90 = [], []
        for stage in STAGES:
            v = r.num[f"{stage}_ms"]
            v = v[np.isfinite(v)]
            med.append(float(np.median(v)) if v.size else 0.0)
            p90.append(float(np.percentile(v, 90)) if v.size else 0.0)
            if not r.has(f"{stage}_ms"):
                notes.append(f"{r.name}: no column {stage}_ms in telemetry.csv")
            drawn |= bool(v.size)
        xs = np.arange(len(STAGES)) + (i - (len(runs) - 1) / 2) * width
        ax.bar(xs, med, width * 0.9, color=_color(i), label=mpl_text(r.label()) + " median")
        ax.errorbar(xs, med, yerr=[np.zeros(len(med)), np.maximum(0, np.array(p90) - med)], fmt="none",
                    ecolor="black", capsize=3, lw=0.8)
    if not drawn:
        plt.close(fig)
        return _empty(key, title, runs, notes, "no stage timings in telemetry.csv")
    ax.set_xticks(np.arange(len(STAGES)), STAGES)
    ax.set_ylabel("ms (bar: median, whisker: p90)")
    ax.set_title(title, fontsize=11)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return Plot(key, title, _png(fig), notes=notes)


def errors(runs: list[RunData]) -> Plot:
    key, title = "errors", "Error timeline: frames that could not be used, by kind"
    notes: list[str] = []
    rows = [(i, r, r.error_rows()) for i, r in enumerate(runs)]
    if not any(rows_ for _, _, rows_ in rows):
        if all(not r.has("error") for r in runs):
            return Plot(key, title, why_not="telemetry.csv has no error column")
        return _empty(key, title, runs, notes, "no errors: every frame was used")
    plt = _plt()
    counts: dict[str, int] = {}
    for _, r, js in rows:
        for j in js:
            k = r.fault_kind(j)
            counts[k] = counts.get(k, 0) + 1
    kinds = sorted(counts)
    if len(kinds) > MAX_ERROR_KINDS:          # the most frequent get a row each, the rest one row
        top = set(sorted(counts, key=lambda k: -counts[k])[:MAX_ERROR_KINDS - 1])
        kinds = sorted(top) + [OTHER_KINDS]
    kind_y = {k: n for n, k in enumerate(kinds)}

    def row_of(run: RunData, j: int) -> int:
        return kind_y.get(run.fault_kind(j), kind_y.get(OTHER_KINDS, 0))
    fig, ax = plt.subplots(figsize=(WIDTH_IN, max(1.8, 0.9 + 0.35 * len(kinds) * (1 if len(runs) == 1 else 1.3))))
    for i, r, js in rows:
        if not js:
            continue
        t = r.t()
        off = 0.0 if len(runs) == 1 else (i - (len(runs) - 1) / 2) * 0.25
        xs = [t[j] for j in js]
        ys = [row_of(r, j) + off for j in js]
        label = f"{len(js)} errors" if len(runs) == 1 else f"{mpl_text(r.label())}: {len(js)} errors"
        ax.scatter(xs, ys, marker="|", s=120, color=_color(i) if len(runs) > 1 else "#d62728", label=label)
    ax.set_yticks(range(len(kinds)), [mpl_text(k, 40) for k in kinds])
    ax.set_ylim(-0.7, len(kinds) - 0.3)
    xmax = max((float(np.nanmax(r.t())) for r in runs if r.n), default=1.0)
    ax.set_xlim(-0.02 * max(xmax, 1e-3), max(xmax, 1e-3) * 1.02)
    _finish(ax, runs, "kind", title)
    return Plot(key, title, _png(fig), notes=notes)


def cte(runs: list[RunData], traces: list) -> Plot:
    """Cross-track error over time; traces[i] is drive_server.reporting.simtrace.CteTrace or None."""
    key, title = "cte", "Cross-track error (built-in simulator; + = right of the center line)"
    notes: list[str] = []
    have = [(i, r, tr) for i, (r, tr) in enumerate(zip(runs, traces))
            if tr is not None and np.isfinite(tr.cte_m).any()]
    if not have:
        return Plot(key, title, why_not="no cross-track error for these runs", notes=notes)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(WIDTH_IN, HEIGHT_IN))
    for i, r, tr in have:
        ok = np.isfinite(tr.cte_m)
        x, y = _thin(tr.t[ok], tr.cte_m[ok])
        a = np.abs(tr.cte_m[ok])
        stat = f"frames: mean |cte| {a.mean():.2f} m, max {a.max():.2f} m"
        label = stat if len(runs) == 1 else f"{mpl_text(r.label())}: {stat}"
        ax.plot(x, y, lw=1.0, color=_color(i), label=label)
        if r.summary.get("off_track"):
            ax.axvline(float(x[-1]), color=_color(i), lw=1.0, ls="--",
                       label="off the road" if len(runs) == 1 else f"{mpl_text(r.name)} off the road")
    ax.axhline(0.0, color="black", lw=0.6)
    _finish(ax, runs, "m", title)
    return Plot(key, title, _png(fig), notes=notes)


def all_plots(runs: list[RunData], traces: list | None = None) -> list[Plot]:
    plots = [steering(runs), speed(runs), throttle(runs), latency(runs), stages(runs), errors(runs)]
    if traces is not None and any(t is not None for t in traces):
        plots.append(cte(runs, traces))
    return plots
