"""How far short gaps in a recording's road truth could be bridged from the road on both sides of them
(a measurement: the project's road truth does not use it; docs/closedloop.md, "Bridging the road truth's gaps").

    python benchmarks/road_gap_bridge.py REC [REC ...] --road-json IN [IN ...] --validate --json OUT
    python benchmarks/road_gap_bridge.py REC --road-json IN --json OUT     # one recording, bridged

Across a short run of unknown rows the road can be drawn again: the recorded car is driven by its own
odometry (speed, front wheel angle, frame times: the reader's time filter's motion model) from the last
confident row before the gap (a) to the first after it (b); at a and b the truth places the road's
centre line and its direction; between them the centre line is the cubic Hermite curve through both;
each row of the gap gets the car's offset and heading from that curve at its nearest point.

`--validate` hides runs of rows inside confident stretches, bridges them and compares with the truth
that was hidden (median and 95th percentile of the error by gap length and by time to the nearer anchor,
beside plain linear interpolation of offset and heading), and reports per recording how many unknown
rows a bridge of at most --max-gap-s would fill. Measured on 2026-12-25: accurate where it can be
checked, but it fills almost nothing, because the unknown runs lie inside long low-confidence stretches
whose confident rows are 10-30 s apart.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.evaluation.camera import UNITY_WHEELBASE_M  # noqa: E402
from models.evaluation.road import UNKNOWN_SD_M, motion_per_row, read_json  # noqa: E402
from models.recordings.drivelog import frame_timestamp_s, read_recording  # noqa: E402

log = logging.getLogger(__name__)

MAX_GAP_S = 3.0                 # longest run bridged, anchor to anchor
ANCHOR_MIN_CONFIDENCE = 0.8     # the rows a bridge may start and end on (sd <= 0.12 m on the reader's scale)
BRIDGE_SD_M_PER_S = 0.12        # a bridged offset's error spread grows by this per s to the nearer anchor...
ANCHOR_SD_M = 0.03              # ...from the anchors' own (added in quadrature); measured, see validate()
_CURVE_SAMPLES = 400            # points on the Hermite curve searched for the nearest one


@dataclass(frozen=True)
class Gap:
    """Rows first..last (inclusive) unknown, between known rows first-1 and last+1."""
    first: int
    last: int
    duration_s: float           # from the anchor before to the anchor after


def _frame_times_s(rows) -> np.ndarray:
    """Seconds since the first row from the image names (NaN where a name has none)."""
    ts = np.array([np.nan if (t := frame_timestamp_s(r.center)) is None else t for r in rows], float)
    if np.isfinite(ts).any():
        ts = ts - ts[np.isfinite(ts)][0]
        ts[ts < -43200] += 86400             # passed midnight
    return ts


def odometry(rows, wheelbase_m: float = UNITY_WHEELBASE_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, yaw) of the recorded camera per row, from the first row (x ahead, y left, yaw
    anticlockwise; the motion model of models.evaluation.road_filter: yaw rate = v tan(wheel) / wheelbase)."""
    speeds, steer, dts = motion_per_row(rows)
    n = len(rows)
    x, y, yaw = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(1, n):
        travel = speeds[i - 1] * dts[i]
        turn = -travel * math.tan(steer[i - 1]) / wheelbase_m      # + steering turns right (clockwise)
        mid = yaw[i - 1] + 0.5 * turn
        x[i] = x[i - 1] + travel * math.cos(mid)
        y[i] = y[i - 1] + travel * math.sin(mid)
        yaw[i] = yaw[i - 1] + turn
    return x, y, yaw


def _known(rec: dict, min_confidence: float) -> bool:
    off = rec.get("offset_m")
    return off is not None and math.isfinite(float(off)) and float(rec.get("confidence") or 0.0) >= min_confidence


def find_gaps(records: list[dict], rows, max_gap_s: float = MAX_GAP_S,
              anchor_min_confidence: float = ANCHOR_MIN_CONFIDENCE) -> list[Gap]:
    """The runs of rows between two anchors (rows known at anchor_min_confidence or more) that hold
    at least one unknown row, with no recording gap inside (every frame time in order, under 2 s
    apart) and at most max_gap_s from anchor to anchor. Rows of the run that are known at a lower
    confidence keep their truth (`bridge` fills the unknown ones only)."""
    ts = _frame_times_s(rows)
    anchor = [_known(r, anchor_min_confidence) for r in records]
    unknown = [not _known(r, 0.0) for r in records]
    out, i, n = [], 1, len(records)
    while i < n:
        if anchor[i] or not anchor[i - 1]:
            i += 1
            continue
        j = i
        while j < n and not anchor[j]:
            j += 1
        if j < n and any(unknown[i:j]):
            span = ts[i - 1:j + 1]
            steps = np.diff(span)
            if np.isfinite(span).all() and (steps > 0).all() and (steps < 2.0).all() and span[-1] - span[0] <= max_gap_s:
                out.append(Gap(i, j - 1, float(span[-1] - span[0])))
        i = j
    return out


def _centre(x: float, y: float, yaw: float, offset_m: float, heading_rad: float) -> tuple[np.ndarray, float]:
    """The road centre's point beside the camera and the road's direction (anticlockwise)."""
    road_yaw = yaw + heading_rad          # + heading: the car is yawed right (clockwise) of the road
    right = np.array([math.sin(road_yaw), -math.cos(road_yaw)])
    return np.array([x, y]) - offset_m * right, road_yaw


def _hermite(p0: np.ndarray, a0: float, p1: np.ndarray, a1: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents of the cubic Hermite curve from p0 (direction a0) to p1 (a1)."""
    s = np.linspace(0.0, 1.0, _CURVE_SAMPLES)[:, None]
    chord = max(float(np.linalg.norm(p1 - p0)), 1e-6)
    m0 = chord * np.array([math.cos(a0), math.sin(a0)])
    m1 = chord * np.array([math.cos(a1), math.sin(a1)])
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    pts = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    d = (6 * s**2 - 6 * s) * p0 + (3 * s**2 - 4 * s + 1) * m0 + (-6 * s**2 + 6 * s) * p1 + (3 * s**2 - 2 * s) * m1
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return pts, d


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def bridge_gap(records: list[dict], gap: Gap, pose: tuple[np.ndarray, np.ndarray, np.ndarray]
               ) -> list[tuple[float, float]]:
    """(offset_m, heading_rad) of each row of the gap, on the Hermite centre line between its anchors."""
    x, y, yaw = pose
    a, b = gap.first - 1, gap.last + 1
    pa, ya = _centre(x[a], y[a], yaw[a], float(records[a]["offset_m"]), float(records[a].get("heading_rad") or 0.0))
    pb, yb = _centre(x[b], y[b], yaw[b], float(records[b]["offset_m"]), float(records[b].get("heading_rad") or 0.0))
    pts, tangents = _hermite(pa, ya, pb, yb)
    out = []
    for i in range(gap.first, gap.last + 1):
        car = np.array([x[i], y[i]])
        k = int(np.argmin(((pts - car) ** 2).sum(axis=1)))
        t = tangents[k]
        rel = car - pts[k]
        offset = float(rel[0] * t[1] - rel[1] * t[0])          # onto the road's right (t rotated clockwise)
        heading = _wrap(math.atan2(t[1], t[0]) - yaw[i])
        out.append((offset, heading))
    return out


def bridged_confidence(to_anchor_s: float, anchor_confidence: float) -> float:
    """A bridged row's confidence on the reader's scale, from the measured error growth."""
    sd = math.hypot(ANCHOR_SD_M, BRIDGE_SD_M_PER_S * to_anchor_s)
    return min(anchor_confidence, 1.0 - 0.5 * sd / UNKNOWN_SD_M)


def bridge(records: list[dict], rows, max_gap_s: float = MAX_GAP_S,
           anchor_min_confidence: float = ANCHOR_MIN_CONFIDENCE) -> tuple[list[dict], dict]:
    """(the records with their short gaps bridged, a report). Records keep their order and images;
    a bridged row gets "bridged": true. Rows whose bridged confidence would fall below the reader's
    lowest known confidence (0.5, sd = UNKNOWN_SD_M) stay unknown."""
    if len(records) != len(rows):
        raise ValueError(f"{len(records)} road-truth entries for {len(rows)} rows")
    for i, (rec, row) in enumerate(zip(records, rows)):
        image = rec.get("image")
        if image is not None and Path(str(image)).name != Path(row.center).name:
            raise ValueError(f"road-truth entry {i} is {Path(str(image)).name}, row {i} is {Path(row.center).name}")
    gaps = find_gaps(records, rows, max_gap_s, anchor_min_confidence)
    pose = odometry(rows)
    ts = _frame_times_s(rows)
    out = [dict(r) for r in records]
    filled = 0
    for g in gaps:
        a, b = g.first - 1, g.last + 1
        anchor_conf = min(float(records[a]["confidence"]), float(records[b]["confidence"]))
        wa, wb = records[a].get("road_width_m"), records[b].get("road_width_m")
        for k, (off, hdg) in zip(range(g.first, g.last + 1), bridge_gap(records, g, pose)):
            if _known(records[k], 0.0):
                continue
            near_s = min(ts[k] - ts[a], ts[b] - ts[k])
            conf = bridged_confidence(near_s, anchor_conf)
            if conf < 0.5:
                continue
            u = (ts[k] - ts[a]) / max(ts[b] - ts[a], 1e-9)
            width = None if wa is None or wb is None else round((1 - u) * float(wa) + u * float(wb), 2)
            out[k].update(offset_m=round(off, 3), heading_rad=round(hdg, 4), road_width_m=width,
                          confidence=round(conf, 3), bridged=True)
            filled += 1
    before = sum(_known(r, 0.0) for r in records)
    report = {"rows": len(records), "known_before": before, "gaps_bridged": len(gaps), "rows_bridged": filled,
              "known_after": before + filled, "max_gap_s": max_gap_s}
    return out, report


def validate(records: list[dict], rows, gap_rows: int, rng: np.random.Generator, trials: int = 200,
             anchor_min_confidence: float = ANCHOR_MIN_CONFIDENCE) -> list[dict]:
    """Hide `gap_rows` known rows inside a known stretch (up to `trials` places), bridge them and
    compare with what was hidden: per hidden row, the bridge's and a linear interpolation's offset
    and heading errors, the time to the nearer anchor and the gap's duration."""
    ts = _frame_times_s(rows)
    known = np.array([_known(r, anchor_min_confidence) for r in records])
    starts = [i for i in range(1, len(records) - gap_rows - 1) if known[i - 1:i + gap_rows + 1].all()]
    if not starts:
        return []
    pose = odometry(rows)
    out = []
    for i in rng.choice(starts, size=min(trials, len(starts)), replace=False):
        g = Gap(int(i), int(i) + gap_rows - 1, float(ts[i + gap_rows] - ts[i - 1]))
        span = ts[g.first - 1:g.last + 2]
        if not np.isfinite(span).all() or (np.diff(span) <= 0).any() or (np.diff(span) >= 2.0).any():
            continue
        a, b = g.first - 1, g.last + 1
        oa, ob = float(records[a]["offset_m"]), float(records[b]["offset_m"])
        ha, hb = float(records[a].get("heading_rad") or 0.0), float(records[b].get("heading_rad") or 0.0)
        for k, (off, hdg) in zip(range(g.first, g.last + 1), bridge_gap(records, g, pose)):
            u = (ts[k] - ts[a]) / (ts[b] - ts[a])
            true_off, true_hdg = float(records[k]["offset_m"]), float(records[k].get("heading_rad") or 0.0)
            out.append({"gap_s": g.duration_s, "to_anchor_s": float(min(ts[k] - ts[a], ts[b] - ts[k])),
                        "offset_err_m": off - true_off, "heading_err_rad": hdg - true_hdg,
                        "linear_offset_err_m": (1 - u) * oa + u * ob - true_off,
                        "linear_heading_err_rad": (1 - u) * ha + u * hb - true_hdg})
    return out


def _summary(errs: list[dict]) -> dict:
    def q(key, p):
        return round(float(np.percentile(np.abs([e[key] for e in errs]), p)), 3)
    return {"rows": len(errs), "gap_s": round(float(np.median([e["gap_s"] for e in errs])), 2),
            "offset_err_m": {"median": q("offset_err_m", 50), "p95": q("offset_err_m", 95)},
            "heading_err_rad": {"median": q("heading_err_rad", 50), "p95": q("heading_err_rad", 95)},
            "linear_offset_err_m": {"median": q("linear_offset_err_m", 50), "p95": q("linear_offset_err_m", 95)},
            "linear_heading_err_rad": {"median": q("linear_heading_err_rad", 50), "p95": q("linear_heading_err_rad", 95)}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/road_gap_bridge.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", metavar="REC", help="recording folder(s) or driving_log.csv")
    ap.add_argument("--road-json", nargs="+", required=True, metavar="IN",
                    help="each REC's road truth (models.road --json), in the same order")
    ap.add_argument("--json", metavar="OUT", help="one REC: the bridged truth, written like models.road --json")
    ap.add_argument("--max-gap-s", type=float, default=MAX_GAP_S,
                    help=f"longest run of unknown rows bridged, anchor to anchor (default {MAX_GAP_S})")
    ap.add_argument("--validate", action="store_true",
                    help="hide known rows, bridge them and report the errors (writes --json OUT as a report if given)")
    ap.add_argument("--gaps-s", nargs="+", type=float, default=[0.5, 1.0, 1.5, 2.0, 3.0],
                    help="--validate: the hidden runs' lengths (s, at each recording's typical frame interval)")
    ap.add_argument("--trials", type=int, default=200, help="--validate: hidden runs per recording and length")
    ap.add_argument("--anchor-min-confidence", type=float, default=ANCHOR_MIN_CONFIDENCE,
                    help=f"rows a bridge may start and end on (default {ANCHOR_MIN_CONFIDENCE}; --validate hides rows "
                         "known at least this confidently)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if len(args.road_json) != len(args.recordings):
        print(f"road_gap_bridge: {len(args.recordings)} recordings but {len(args.road_json)} --road-json files",
              file=sys.stderr)
        return 2
    if not args.validate and (len(args.recordings) != 1 or not args.json):
        print("road_gap_bridge: bridging takes one REC, one --road-json and --json OUT", file=sys.stderr)
        return 2
    if args.max_gap_s <= 0:
        print(f"road_gap_bridge: --max-gap-s must be > 0, got {args.max_gap_s}", file=sys.stderr)
        return 2
    try:
        loaded = [(rec, read_recording(rec).rows, read_json(rj)) for rec, rj in zip(args.recordings, args.road_json)]
    except (OSError, ValueError) as e:
        print(f"road_gap_bridge: {e}", file=sys.stderr)
        return 2
    if not args.validate:
        rec, rows, records = loaded[0]
        try:
            out, report = bridge(records, rows, args.max_gap_s, args.anchor_min_confidence)
        except ValueError as e:
            print(f"road_gap_bridge: {rec}: {e}", file=sys.stderr)
            return 2
        Path(args.json).write_text(json.dumps(out, indent=0) + "\n")
        log.info("%s: offset known on %d of %d rows, %d more bridged in %d gaps (now %.0f%%)", rec,
                 report["known_before"], report["rows"], report["rows_bridged"], report["gaps_bridged"],
                 100.0 * report["known_after"] / max(1, report["rows"]))
        return 0
    rng = np.random.default_rng(args.seed)
    result: dict = {"recordings": {}, "all": {}}
    pooled: dict = {g: [] for g in args.gaps_s}
    for rec, rows, records in loaded:
        if len(records) != len(rows):
            print(f"road_gap_bridge: {rec}: {len(records)} road-truth entries for {len(rows)} rows", file=sys.stderr)
            return 2
        ts = _frame_times_s(rows)
        steps = np.diff(ts[np.isfinite(ts)])
        typical = float(np.median(steps[steps > 0])) if (steps > 0).any() else 0.1
        per = {}
        for g in args.gaps_s:
            errs = validate(records, rows, max(1, round(g / typical) - 1), rng, args.trials, args.anchor_min_confidence)
            pooled[g] += errs
            if errs:
                per[str(g)] = _summary(errs)
        _, bridged = bridge(records, rows, args.max_gap_s, args.anchor_min_confidence)
        per["bridged"] = bridged
        result["recordings"][Path(rec).name] = per
    for g, errs in pooled.items():
        if errs:
            s = result["all"][str(g)] = _summary(errs)
            near = np.array([e["to_anchor_s"] for e in errs])
            err = np.abs([e["offset_err_m"] for e in errs])
            s["offset_err_m_by_to_anchor_s"] = {
                f"{lo:.2f}-{hi:.2f}": round(float(np.percentile(err[(near >= lo) & (near < hi)], 95)), 3)
                for lo, hi in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.0), (1.0, 1.5))
                if ((near >= lo) & (near < hi)).sum() >= 20}
            log.info("gap %.1f s: %d rows; offset error median %.3f m, p95 %.3f m (linear %.3f / %.3f); heading "
                     "p95 %.3f rad (linear %.3f)", g, s["rows"], s["offset_err_m"]["median"], s["offset_err_m"]["p95"],
                     s["linear_offset_err_m"]["median"], s["linear_offset_err_m"]["p95"], s["heading_err_rad"]["p95"],
                     s["linear_heading_err_rad"]["p95"])
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
