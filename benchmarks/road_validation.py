"""Validation of models.evaluation.road that cannot be fooled: the side cameras' known offsets, and views
synthesized at known offsets.

    .venv/bin/python benchmarks/road_validation.py [--block 50 --blocks 6] [--out benchmarks/results/road_validation] [REC ...]

The left and right cameras are the centre camera moved -0.806 m and +0.825 m sideways
(Unity's CarWaypointBased.prefab): on every row that has all three images, estimate(left) -
estimate(centre) must read -0.806 m and estimate(right) - estimate(centre) +0.825 m. Each
camera is estimated on its own, with the same time filter (models.evaluation.road.estimate_rows over
BLOCKS runs of BLOCK consecutive rows per recording); the error is the difference minus the known offset, over the rows where
both estimates are known. Coverage is the share of rows with a known centre estimate. Per track
it also reports the error per band of confidence and the coverage and error when rows below a
confidence threshold count as unknown.
The synthesized check warps centre frames by a known lateral shift (models.evaluation.camera) and reads
the shift back, from per-frame estimates and from a smoothed run of warped frames.
Writes OUT.json and OUT.md (--readings JSON: also every raw per-frame reading, to study the time
filter without reading the frames again); default: the held-out recordings present under data/.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.evaluation import road  # noqa: E402
from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer  # noqa: E402
from models.recordings.data import PUBLIC_SOURCES, track_of_recording  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402
from models.training.dataset import split_by_time  # noqa: E402

HELDOUT = ["data/udacity/lake_a", "data/udacity/jungle_a_1200", "data/udacity/lake_w_150"] + [
    f"data/public/{s.name}" for s in PUBLIC_SOURCES if s.role == "heldout"]
SHIFTS_M = (-1.0, -0.5, 0.5, 1.0)


def track_of(rec: str) -> str:
    """'lake' or 'jungle': the track of a recording folder (models.recordings.data.track_of_recording)."""
    return track_of_recording(Path(rec).name)


def _stats(err: list[float]) -> dict:
    if not err:
        return {"pairs": 0, "median_abs_m": None, "p90_abs_m": None, "mean_signed_m": None}
    e = np.asarray(err)
    return {"pairs": int(len(e)), "median_abs_m": round(float(np.median(np.abs(e))), 3),
            "p90_abs_m": round(float(np.percentile(np.abs(e), 90)), 3),
            "mean_signed_m": round(float(np.mean(e)), 3)}


def blocks(rows: list, block: int, count: int) -> list[list]:
    """`count` runs of `block` consecutive rows, evenly spaced over the recording (all rows
    when it is shorter than that): the time filter needs consecutive frames, the CPU budget
    does not allow every frame of every recording."""
    if len(rows) <= block * count:
        return [rows]
    starts = np.linspace(0, len(rows) - block, count).astype(int)
    return [rows[s:s + block] for s in starts]


def side_rows(rec: str, every: int):
    return [r for r in read_recording(rec).rows[::every] if r.left is not None and r.right is not None]


def val_block_runs(rec: str, val_fraction: float) -> list[list]:
    """The runs of consecutive rows that split_by_time holds back for validation (rows with both
    side frames), one run per block."""
    rows = read_recording(rec).rows
    _, val = split_by_time(rows, val_fraction)
    runs: list[list] = []
    for r in val:
        if runs and r.row_index == runs[-1][-1].row_index + 1:
            runs[-1].append(r)
        else:
            runs.append([r])
    return [[r for r in run if r.left is not None and r.right is not None] for run in runs]


def estimate_blocks(runs: list[list], camera: str, filtered: bool, estimator: dict) -> list:
    """`estimator`: road.estimator_from_args' keywords (which estimator, the RoadNet loaded once)."""
    return [p for run in runs for p in road.estimate_rows(run, camera, filtered=filtered, **estimator)]


def side_check(rows, est: dict) -> dict:
    pairs = []      # (side, error, the less confident of the two estimates)
    for i in range(len(rows)):
        c = est["center"][i]
        for side in ("left", "right"):
            s = est[side][i]
            if c.known and s.known:
                pairs.append((side, s.offset_m - c.offset_m - UNITY_CAMERA.camera_offset_m(side),
                              min(c.confidence, s.confidence)))
    known = sum(p.known for p in est["center"])
    side_errs = {side: [e for sd, e, _ in pairs if sd == side] for side in ("left", "right")}
    return {"rows": len(rows), "coverage_pct": round(100.0 * known / max(1, len(rows)), 1),
            "both": _stats([e for _, e, _ in pairs]), "left": _stats(side_errs["left"]),
            "right": _stats(side_errs["right"]), "_pairs": pairs,
            "_centre_confidence": [p.confidence if p.known else None for p in est["center"]],
            "centre_offsets_m": [None if p.offset_m is None else round(p.offset_m, 3) for p in est["center"]]}


CONFIDENCE_BANDS = ((0.9, 1.01), (0.75, 0.9), (0.5, 0.75), (0.0, 0.5))
MIN_CONFIDENCES = (0.5, 0.6, 0.7, 0.8)


def at_min_confidence(entries: list[dict]) -> list[dict]:
    """Coverage and side-camera error when rows less confident than c count as unknown (what
    models.evaluation.closedloop --road-min-confidence c and the training labels' threshold do)."""
    out = []
    for c in MIN_CONFIDENCES:
        rows = sum(e["filtered"]["rows"] for e in entries)
        known = sum(sum(x is not None and x >= c for x in e["filtered"]["_centre_confidence"]) for e in entries)
        errs = [err for e in entries for _, err, conf in e["filtered"]["_pairs"] if conf >= c]
        out.append({"min_confidence": c, "coverage_pct": round(100.0 * known / max(1, rows), 1), **_stats(errs)})
    return out


def by_confidence(pairs) -> list[dict]:
    """The side-camera error per band of confidence (the less confident estimate of each pair)."""
    return [{"confidence": [lo, min(hi, 1.0)], **_stats([e for _, e, c in pairs if lo <= c < hi])}
            for lo, hi in CONFIDENCE_BANDS]


def write_results(out: Path, res: dict, md: str) -> None:
    """OUT.json (the numbers) and OUT.md (the table), and the table on stdout."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    out.with_suffix(".md").write_text(md)
    print(md)


def report(out: str | None, res, md: str, text: str) -> int:
    """The end of a benchmark's main(): write_results to OUT.{json,md} when --out is given, else
    print the table alone; exit status 0."""
    if out:
        write_results(Path(out), res, md)
    else:
        print(text)
    return 0


def run_recordings(res: dict, recs: list[str], measure, out: Path, markdown) -> None:
    """The per-recording benchmarks' loop: res["recordings"] gains measure(rec) for each recording
    (printed as it comes), res["seconds"] the time taken; then OUT.json and OUT.md (markdown(res))."""
    t0 = time.perf_counter()
    res.setdefault("recordings", [])
    for rec in recs:
        res["recordings"].append(measure(rec))
        print(res["recordings"][-1], flush=True)
    res["seconds"] = time.perf_counter() - t0
    write_results(out, res, markdown(res))


def synth_check(recs: list[str], frames_per_rec: int, estimator: dict, filt=None) -> dict:
    """Per-frame: `frames_per_rec` centre frames spread over each recording, each warped by every
    shift and read alone. Filtered: `frames_per_rec` consecutive rows from the middle of each
    recording, every frame warped by the same shift (the car driven that far to the side all
    along), read and smoothed as a recording; the smoothed offsets' change must read the shift."""
    vs = ViewSynthesizer(UNITY_CAMERA)
    errs, errs_f = [], []
    for rec in recs:
        rows = read_recording(rec).rows
        for r in rows[:: max(1, len(rows) // frames_per_rec)][:frames_per_rec]:
            rgb = read_image(r.center)
            if estimator["estimator"] == "lines":
                shifted = road.read_shifted_views(rgb, SHIFTS_M, vs)
            else:
                base, *moved = road.read_frames_by([rgb] + [vs.warp(rgb, lateral_m=d).copy() for d in SHIFTS_M],
                                                   **estimator)
                shifted = {d: m.offset_m - base.offset_m if base.known and m.known else None
                           for d, m in zip(SHIFTS_M, moved)}
            for d, moved in shifted.items():
                if moved is not None:
                    errs.append(moved - d)
        run = rows[len(rows) // 2:len(rows) // 2 + frames_per_rec]     # mid-recording: the car is moving
        frames = [read_image(r.center) for r in run]
        base = road.smooth(road.read_frames_by(frames, **estimator), run, filt)
        for d in SHIFTS_M:
            moved = road.smooth(road.read_frames_by([vs.warp(f, lateral_m=d).copy() for f in frames], **estimator), run, filt)
            errs_f += [m.offset_m - b.offset_m - d for m, b in zip(moved, base) if m.known and b.known]
    return {**_stats(errs), "filtered": _stats(errs_f)}


def markdown(res: dict) -> str:
    out = ["| recording | track | rows | coverage % | pairs | median error m | p90 error m | mean signed m (left / right) | raw: median / p90 m |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    f = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    for r in res["recordings"]:
        fl, raw = r["filtered"], r["raw"]
        out.append(f"| {r['recording']} | {r['track']} | {fl['rows']} | {fl['coverage_pct']:.1f} | {fl['both']['pairs']} | "
                   f"{f(fl['both']['median_abs_m'])} | {f(fl['both']['p90_abs_m'])} | "
                   f"{f(fl['left']['mean_signed_m'])} / {f(fl['right']['mean_signed_m'])} | "
                   f"{f(raw['both']['median_abs_m'])} / {f(raw['both']['p90_abs_m'])} |")
    for track, t in res["by_track"].items():
        out.append(f"| **all {track}** | {track} | {t['rows']} | {t['coverage_pct']:.1f} | {t['pairs']} | "
                   f"{f(t['median_abs_m'])} | {f(t['p90_abs_m'])} | | |")
    out.append("")
    out.append("Error by confidence (the less confident estimate of each pair; pairs, median / p90 m):")
    out.append("")
    out.append("| track | " + " | ".join(f"{lo:.2f}-{min(hi, 1.0):.2f}" for lo, hi in CONFIDENCE_BANDS) + " |")
    out.append("| --- |" + " --- |" * len(CONFIDENCE_BANDS))
    for track, t in res["by_track"].items():
        out.append(f"| {track} | " + " | ".join(f"{b['pairs']}: {f(b['median_abs_m'])} / {f(b['p90_abs_m'])}"
                                              for b in t["by_confidence"]) + " |")
    out.append("")
    out.append("Rows less confident than a threshold counted as unknown (coverage %, median / p90 m):")
    out.append("")
    out.append("| track | " + " | ".join(f"confidence >= {c:.1f}" for c in MIN_CONFIDENCES) + " |")
    out.append("| --- |" + " --- |" * len(MIN_CONFIDENCES))
    for track, t in res["by_track"].items():
        out.append(f"| {track} | " + " | ".join(f"{a['coverage_pct']:.1f} %: {f(a['median_abs_m'])} / {f(a['p90_abs_m'])}"
                                              for a in t["at_min_confidence"]) + " |")
    s = res["synthesized"]
    out.append("")
    out.append(f"Synthesized views (centre frames warped by {', '.join(f'{d:+.1f}' for d in SHIFTS_M)} m), per-frame "
               f"estimates: {s['pairs']} read back, median error {f(s['median_abs_m'])} m, p90 {f(s['p90_abs_m'])} m, "
               f"mean signed {f(s['mean_signed_m'])} m; a run of consecutive frames all warped by the shift, "
               f"smoothed: {s['filtered']['pairs']} read back, median {f(s['filtered']['median_abs_m'])} m, "
               f"p90 {f(s['filtered']['p90_abs_m'])} m, mean signed {f(s['filtered']['mean_signed_m'])} m.")
    out.append("")
    rows = (f"the time blocks training holds back at a validation fraction of {res['val_blocks']:g} (split_by_time)"
            if res.get("val_blocks") else
            f"{res['blocks']} blocks of {res['block']} consecutive rows per recording (every {res['every']}. row)")
    out.append(f"{rows[0].upper()}{rows[1:]}; {res['seconds']:.0f} s; command: `{res['command']}`")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="*", metavar="REC")
    ap.add_argument("--every", type=int, default=1, help="use every N-th row (default 1)")
    ap.add_argument("--block", type=int, default=50, help="consecutive rows per block (default 50)")
    ap.add_argument("--blocks", type=int, default=6, help="blocks per recording (default 6; 0 = all rows)")
    ap.add_argument("--val-blocks", type=float, metavar="FRACTION",
                    help="instead of --block/--blocks/--every, "
                         "read only the validation time blocks that training holds back from each recording "
                         "(models.training.dataset.split_by_time at this fraction; 0.05 for models.road_net "
                         "train): a selection set on training recordings, whose side cameras no net trained on")
    ap.add_argument("--synth-frames", type=int, default=20, help="frames per recording for the synthesized check")
    ap.add_argument("--out", default="benchmarks/results/road_validation")
    ap.add_argument("--readings", metavar="JSON", help="also write every raw per-frame reading here (to study the filter)")
    road.add_estimator_args(ap)
    args = ap.parse_args()
    if args.synth_frames < 1:
        ap.error("--synth-frames must be at least 1")
    estimator = road.estimator_from_args(args)
    filt_settings = road.road_filter_from_args(args)
    recs = args.recordings or [r for r in HELDOUT if (ROOT / r).is_dir()]
    if not recs:
        print("road_validation: no recordings (give REC or put the held-out ones under data/)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.blocks <= 0:
        args.blocks, args.block = 1, 10 ** 9
    res = {"estimator": args.estimator, "road_net": road.road_net_named(args) if args.estimator == "net" else None,
           "road_mirror": bool(args.road_mirror and args.estimator == "net"), "road_filter": args.road_filter,
           "every": args.every, "block": args.block, "blocks": args.blocks, "val_blocks": args.val_blocks, "command": "benchmarks/road_validation.py " + " ".join(sys.argv[1:]),
           "camera": UNITY_CAMERA.to_dict(), "recordings": []}
    readings: dict = {}
    for rec in recs:
        runs = (val_block_runs(rec, args.val_blocks) if args.val_blocks
                else blocks(side_rows(rec, args.every), args.block, args.blocks))
        rows = [r for run in runs for r in run]
        raw = {c: estimate_blocks(runs, c, False, estimator) for c in ("center", "left", "right")}
        filt = {}
        for c in raw:
            filt[c], i = [], 0
            for run in runs:
                filt[c] += road.smooth(raw[c][i:i + len(run)], run, filt_settings)
                i += len(run)
        if args.readings:
            readings[rec] = {"runs": [len(run) for run in runs], "rows": [[r.speed_mph, r.steering, r.center.name] for r in rows],
                             **{c: [[p.offset_m, p.heading_rad, p.road_width_m, p.confidence] for p in raw[c]] for c in raw}}
        entry = {"recording": Path(rec).name, "track": track_of(rec),
                 "filtered": side_check(rows, filt), "raw": side_check(rows, raw)}
        res["recordings"].append(entry)
        b = entry["filtered"]["both"]
        print(f"{rec}: coverage {entry['filtered']['coverage_pct']}% pairs {b['pairs']} median {b['median_abs_m']} p90 {b['p90_abs_m']}", flush=True)
    res["by_track"] = {}
    for track in ("lake", "jungle"):
        ents = [e for e in res["recordings"] if e["track"] == track]
        if not ents:
            continue
        pairs = [x for e in ents for x in e["filtered"]["_pairs"]]
        errs = [x[1] for x in pairs]
        rows = sum(e["filtered"]["rows"] for e in ents)
        known = sum(e["filtered"]["coverage_pct"] * e["filtered"]["rows"] / 100.0 for e in ents)
        res["by_track"][track] = {"rows": rows, "coverage_pct": round(100.0 * known / max(1, rows), 1), **_stats(errs),
                                  "by_confidence": by_confidence(pairs), "at_min_confidence": at_min_confidence(ents)}
    for e in res["recordings"]:
        for k in ("filtered", "raw"):
            e[k].pop("_pairs")
            e[k].pop("_centre_confidence")
    if args.readings:
        Path(args.readings).write_text(json.dumps(readings))
    res["synthesized"] = synth_check(recs, args.synth_frames, estimator, filt_settings)
    res["seconds"] = time.perf_counter() - t0
    write_results(ROOT / args.out, res, markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
