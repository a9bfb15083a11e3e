"""The road estimator's time filter re-run on saved per-frame readings, with other settings: the
side-camera check of each setting, without reading a frame again.

    .venv/bin/python benchmarks/road_validation.py --estimator net --readings R.json REC ...   # once
    .venv/bin/python benchmarks/road_filter_tuning.py R.json --set reference_m=0 heading_sd_rad=0.05 ...

Each --set is one variant (space-separated RoadFilter fields, `unknown_sd_m=` for the threshold
of a known row); the first line is the filter as shipped. Choose settings on the training
recordings' readings, never on the held-out ones the validation reports.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import track_of  # noqa: E402
from models.evaluation import road  # noqa: E402
from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M  # noqa: E402
from models.evaluation.road_filter import RoadFilter  # noqa: E402


def _poses(readings: list) -> list:
    return [road.UNKNOWN if off is None else road.RoadPose(off, hdg, w, conf) for off, hdg, w, conf in readings]


def side_errors(saved: dict, filt: RoadFilter, unknown_sd_m: float) -> dict:
    """{track: (errors of left/right - centre against the known spacing, rows, known centre rows,
    each error's confidence (the less confident estimate of its pair), the known centre rows'
    confidences)}."""
    out: dict = {}
    old = road.UNKNOWN_SD_M
    road.UNKNOWN_SD_M = unknown_sd_m
    try:
        for rec, r in saved.items():
            rows = [SimpleNamespace(speed_mph=s, steering=st, center=Path(name)) for s, st, name in r["rows"]]
            est = {}
            for cam in ("center", "left", "right"):
                raw, est[cam], i = _poses(r[cam]), [], 0
                for n in r["runs"]:
                    est[cam] += road.smooth(raw[i:i + n], rows[i:i + n], filt)
                    i += n
            errs, rows_n, known, confs, centre_confs = out.setdefault(track_of(rec), ([], [0], [0], [], []))
            rows_n[0] += len(rows)
            known[0] += sum(p.known for p in est["center"])
            centre_confs += [p.confidence for p in est["center"] if p.known]
            for i in range(len(rows)):
                for side in ("left", "right"):
                    c, s = est["center"][i], est[side][i]
                    if c.known and s.known:
                        errs.append(s.offset_m - c.offset_m - UNITY_CAMERA.camera_offset_m(side))
                        confs.append(min(c.confidence, s.confidence))
    finally:
        road.UNKNOWN_SD_M = old
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("readings", help="the --readings JSON of benchmarks/road_validation.py")
    ap.add_argument("--set", nargs="+", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--min-confidence", type=float, nargs="*", default=[], metavar="C",
                    help="also the coverage, median and p90 when rows less confident than C count as unknown")
    args = ap.parse_args()
    saved = json.loads(Path(args.readings).read_text())
    fields = {f.name for f in dataclasses.fields(RoadFilter)}
    extra = "".join(f" confidence >= {c:g}: coverage % / median / p90 m |" for c in args.min_confidence)
    print("| setting | track | coverage % | pairs | median m | p90 m |" + extra)
    print("| --- | --- | --- | --- | --- | --- |" + " --- |" * len(args.min_confidence))
    for variant in [[]] + args.set:
        kw, unknown_sd = {}, road.UNKNOWN_SD_M
        for item in variant:
            k, _, v = item.partition("=")
            if k == "unknown_sd_m":
                unknown_sd = float(v)
            elif k in fields:
                kw[k] = int(v) if k in ("ambiguity_rows", "curve_rows") else float(v)
            else:
                ap.error(f"unknown setting {k!r} (RoadFilter fields: {', '.join(sorted(fields))}, unknown_sd_m)")
        filt = RoadFilter(**{"wheelbase_m": UNITY_WHEELBASE_M, **kw})
        for track, (errs, rows_n, known, confs, centre_confs) in side_errors(saved, filt, unknown_sd).items():
            e = np.abs(np.asarray(errs)) if errs else np.array([np.nan])
            cols = ""
            for c in args.min_confidence:
                ec = e[np.asarray(confs) >= c] if errs else e
                ec = ec if len(ec) else np.array([np.nan])
                cover = 100.0 * sum(x >= c for x in centre_confs) / max(1, rows_n[0])
                cols += f" {cover:.1f} / {np.median(ec):.3f} / {np.percentile(ec, 90):.3f} |"
            print(f"| {' '.join(variant) or 'shipped'} | {track} | {100.0 * known[0] / max(1, rows_n[0]):.1f} | "
                  f"{len(errs)} | {np.median(e):.3f} | {np.percentile(e, 90):.3f} |" + cols, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
