"""Shipped checkpoints on drivers never trained on: offline and closed-loop numbers per recording.

    .venv/bin/python benchmarks/heldout_drivers.py --checkpoint "laksnet (new)=checkpoints/laksnet.pt" \
        "laksnet (previous)=OLD.pt" ... --data REC [REC ...] [--out benchmarks/results/heldout_drivers]

For every checkpoint and recording: MSE against the recorded steering and its ratio to the
zero predictor's, correlation with the recorded and with the smoothed human steering
(models.evaluation.evaluate), and the real-frame closed loop (models.evaluation.closedloop): interventions, per minute,
DAVE-2 autonomy, time to the first intervention, and the feedback gains (models.evaluation.feedback); the
zero-steering baseline beside them.
Writes OUT.json and OUT.md.

    .venv/bin/python benchmarks/heldout_drivers.py --road-judges --speed-mph 10 \
        --checkpoint laksnet.pt=checkpoints/laksnet.pt nvidia.pt=checkpoints/nvidia.pt --data REC [REC ...] \
        [--road-dir data/road_truth] [--out benchmarks/results/heldout_road] [--old benchmarks/results/heldout_drivers.json]

With --road-judges: the closed loop at the drive server's speed (10 mph) with the Unity car, judged
three ways side by side (the driver's path, 1 m from the road centre, a wheel over the road's
edge; models.evaluation.closedloop), for the checkpoints and the baselines zero, bias and the road-centre
servo. The road truth of each recording is models.evaluation.road's estimate, read from
ROAD_DIR/<recording>.json, or estimated and written there first (data/ is git-ignored). The
recorded-speed numbers of the same labels in --old stand beside them.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.recipes_real import score_checkpoint  # noqa: E402
from models.evaluation.autonomy import autonomy_pct  # noqa: E402
from models.evaluation.closedloop import JUDGES, LoopConfig, evaluate_closed_loop, rule_count  # noqa: E402
from models.evaluation.road import road_net_named  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402

ROAD_BASELINES = ("zero", "bias", "road_servo")
log = logging.getLogger("heldout_drivers")


def markdown(rows: list[dict]) -> str:
    out = ["| recording | checkpoint | MSE / zero | r | r smoothed | interventions per min | autonomy % | first intervention s | offset gain /m | heading gain /rad |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    for r in sorted(rows, key=lambda r: r["recording"]):
        first = "none" if r["first_intervention_s"] is None else f"{r['first_intervention_s']:.1f}"
        gain = "n/a" if r.get("offset_gain_per_m") is None else f"{r['offset_gain_per_m']:.3f}"
        out.append(f"| {r['recording']} | {r['label']} | {fmt(r['mse_vs_zero'])} | {fmt(r['pearson_r'])} | "
                   f"{fmt(r['pearson_r_smoothed'])} | {r['interventions_per_min']:.1f} | {r['autonomy_pct']:.1f} | {first} | "
                   f"{gain} | {fmt(r.get('heading_gain_per_rad'))} |")
    return "\n".join(out) + "\n"


def road_truth_path(road_dir: Path, rec, max_rows: int | None) -> Path:
    """Where road_truth() caches a recording's estimate: ROAD_DIR/<name>[_firstN].json."""
    return road_dir / (f"{Path(rec).name}_first{max_rows}.json" if max_rows else f"{Path(rec).name}.json")


def cached_loop_truth(rec, road_dir: Path, cfg: LoopConfig):
    """(the loop's reference, its RoadTruth) for a recording whose estimate road_truth() cached for
    cfg.max_rows rows; SystemExit naming the command that writes it when it is missing (for the
    benchmarks that drive on this script's truth)."""
    from models.evaluation.closedloop import RoadTruth, prepare_reference
    from models.evaluation.road import read_json

    path = road_truth_path(road_dir, rec, cfg.max_rows)
    if not path.exists():
        raise SystemExit(f"no road truth {path}: run benchmarks/heldout_drivers.py --road-judges --road-dir "
                         f"{road_dir}" + (f" --max-rows {cfg.max_rows}" if cfg.max_rows else "") + " first")
    ref = prepare_reference(rec, cfg.gap_s, cfg.max_rows)
    return ref, RoadTruth.from_poses(read_json(path), ref, min_confidence=cfg.road_min_confidence,
                                     jump_guard=cfg.road_jump_guard)


def estimator_record(args) -> dict:
    """The options that made (or would make) ROAD_DIR's estimates, as the result JSON and each
    cached estimate's sidecar keep them."""
    return {"estimator": args.estimator, "road_net": road_net_named(args), "road_mirror": args.road_mirror,
            "road_filter": args.road_filter}


def road_truth(rec: str, road_dir: Path, max_rows: int | None, estimator: dict,
               record: dict | None = None) -> tuple[list, float]:
    """models.evaluation.road's estimate by `estimator` (estimate_rows' keywords: --road-estimator,
    --road-net, --road-mirror, --road-filter) for one recording's first max_rows rows (all: None), cached as
    ROAD_DIR/<name>[_firstN].json, and the seconds the estimate took (0 when read from the cache).

    With `record` (estimator_record) a new estimate's options are kept beside it in
    <name>[_firstN].estimator.json, and a cached estimate whose sidecar names other options is
    refused (SystemExit) rather than silently judged as if this estimator had made it. A cache
    without a sidecar (written by hand, or before the sidecars) is read with a warning."""
    from models.recordings.drivelog import read_recording
    from models.evaluation.road import estimate_rows, read_json, write_json

    path = road_truth_path(road_dir, rec, max_rows)
    sidecar = path.with_suffix(".estimator.json")
    if path.exists():
        if record is not None:
            if not sidecar.exists():
                log.warning("%s: no %s, so the options that made it are unknown; read as it is", path, sidecar.name)
            elif json.loads(sidecar.read_text()) != record:
                raise SystemExit(f"{path} was estimated with {sidecar.read_text().strip()}, not {json.dumps(record)}: "
                                 "give another --road-dir (or delete it to estimate again)")
        return read_json(path), 0.0
    rows = read_recording(rec).rows[:max_rows] if max_rows else read_recording(rec).rows
    t0 = time.perf_counter()
    poses = estimate_rows(rows, **estimator)
    seconds = time.perf_counter() - t0
    road_dir.mkdir(parents=True, exist_ok=True)
    write_json(poses, rows, path)
    if record is not None:
        sidecar.write_text(json.dumps(record) + "\n")
    return read_json(path), seconds


def _rule_itself(rows: list[dict]) -> int | None:
    """The road-centre interventions where the road was known and the view followed, summed; None
    for results written before the loop counted the driver's-rule ones."""
    cen = [r["judges"]["road_centre"] for r in rows]
    if not all("fallback_interventions" in c for c in cen):
        return None
    return sum(rule_count(c) for c in cen)


def _rule_itself_cell(row: dict) -> str:
    """'per km / autonomy %' of one result's road-centre rule itself (DAVE-2's autonomy over its
    driven time), or n/a."""
    n = _rule_itself([row])
    if n is None or not row.get("distance_km"):
        return "n/a"
    return f"{n / row['distance_km']:.1f} / {autonomy_pct(n, row['elapsed_s']):.0f}"


def _edge_and_fallback(rows: list[dict], km: float, digits: int = 2) -> tuple[float, str]:
    """(wheels over the edge per km, the driver's-path interventions where the road was unknown per
    km as text) of road-departure results. Results written before the loop counted the latter
    (no `fallback_interventions`) give "n/a", and their wheels over the edge include them."""
    dep = [r["judges"]["road_departure"] for r in rows]
    known = all("fallback_interventions" in d for d in dep)
    fallback = sum(d.get("fallback_interventions", 0) for d in dep)
    edge = sum(rule_count(d) for d in dep)
    if not km:
        return 0.0, "n/a"
    return edge / km, f"{fallback / km:.{digits}f}" if known else "n/a"


def road_markdown(rows: list[dict], old: list[dict], speed_mph: float, jump_guard: bool = False,
                  min_confidence: float | None = None) -> str:
    """Per recording and policy: the recorded-speed number of the earlier loop beside the three
    judges at speed_mph; a summary over all recordings first (interventions per km of the whole
    distance)."""
    old_by = {(r["label"], r["recording"]): r for r in old}
    labels = list(dict.fromkeys(r["label"] for r in rows))
    flags = " --road-jump-guard: the rows around a jump of the road truth no car could make count as unknown" if jump_guard else ""
    if min_confidence is not None and min_confidence != LoopConfig.road_min_confidence:
        flags += f"; --road-min-confidence {min_confidence:g}: truth less confident counts as unknown"
    out = [f"Closed loop at {speed_mph:g} mph, the Unity car, three judges (benchmarks/heldout_drivers.py --road-judges{flags}); "
           "interventions per km over all recordings:", "",
           "| policy | km | driver's path per km | road centre per km | road departures per km | "
           "of the departures: a wheel over the edge / the driver's 1 m rule where the road is unknown / the view ran out, "
           "per km | mean abs offset from the road centre m |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for label in labels:
        mine = [r for r in rows if r["label"] == label]
        km = sum(r["distance_km"] for r in mine)
        per = lambda j, key="interventions": sum(r["judges"][j].get(key, 0) for r in mine) / km if km else 0.0  # noqa: E731
        road = [r["judges"]["road_centre"]["mean_abs_road_offset_m"] for r in mine
                if r["judges"]["road_centre"]["mean_abs_road_offset_m"] is not None]
        mean_road = f"{sum(road) / len(road):.2f}" if road else "n/a"
        edge, fallback = _edge_and_fallback(mine, km)
        out.append(f"| {label} | {km:.2f} | {per('driver_path'):.2f} | {per('road_centre'):.2f} | "
                   f"{per('road_departure'):.2f} | {edge:.2f} / {fallback} / "
                   f"{per('road_departure', 'view_limit_resets'):.2f} | {mean_road} |")
    out += ["", "The same per track (lake or jungle, models.recordings.data.track_of_recording), per km. \"The rule "
            "itself\": the road-centre interventions where the road was known and the view could follow (not the "
            "driver's 1 m rule where the road is unknown, not the view running out):", "",
            "| policy | track | km | road centre | road centre: the rule itself | road departures | a wheel over the edge | "
            "the driver's 1 m rule where the road is unknown |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for label in labels:
        for track in ("lake", "jungle"):
            mine = [r for r in rows if r["label"] == label and track_of_recording(r["recording"]) == track]
            km = sum(r["distance_km"] for r in mine)
            if not km:
                continue
            per = lambda j, key="interventions": sum(r["judges"][j].get(key, 0) for r in mine) / km  # noqa: E731
            edge, fallback = _edge_and_fallback(mine, km, digits=1)
            own = _rule_itself(mine)
            own = "n/a" if own is None else f"{own / km:.1f}"
            out.append(f"| {label} | {track} | {km:.2f} | {per('road_centre'):.1f} | {own} | {per('road_departure'):.1f} | "
                       f"{edge:.1f} | {fallback} |")
    out += ["", "| recording | policy | road truth % of frames | recorded speed, all frames, earlier loop: per min | "
            "recorded speed, these frames: earlier loop / Unity car per min | "
            f"{speed_mph:g} mph: km | driver's path: per km / per min / autonomy % | road centre: per km / per min / autonomy % | "
            "road departures: per km / first s | fallback frames | road centre, the rule itself: per km / autonomy % |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in sorted(rows, key=lambda r: (r["recording"], labels.index(r["label"]))):
        j = r["judges"]
        o = old_by.get((r["label"], r["recording"]))
        before = f"{o['interventions_per_min']:.1f}" if o else "n/a"
        first = j["road_departure"]["first_intervention_s"]
        first = "none" if first is None else f"{first:.1f}"
        three = lambda name: (f"{j[name]['interventions_per_km']:.1f} / {j[name]['interventions_per_min']:.1f} / "  # noqa: E731
                              f"{j[name]['autonomy_pct']:.0f}")
        fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
        same = f"{fmt(r.get('recorded_builtin_per_min'))} / {fmt(r.get('recorded_unity_per_min'))}"
        out.append(f"| {r['recording']} | {r['label']} | {r['road_coverage_pct']:.0f} | {before} | {same} | {r['distance_km']:.2f} | "
                   f"{three('driver_path')} | {three('road_centre')} | "
                   f"{j['road_departure']['interventions_per_km']:.1f} / {first} | {j['road_departure']['fallback_frames']} | "
                   f"{_rule_itself_cell(r)} |")
    trace = departure_trace(rows)
    return "\n".join(out) + "\n" + (f"\n{trace}" if trace else "")


def departure_trace(rows: list[dict]) -> str:
    """With --trace-interventions: every wheel over a known edge (the road-departure judge's own
    rule), with where the car and the driver were; "" without traced events."""
    events = [(r["recording"], r["label"], ev) for r in rows
              for ev in r["judges"].get("road_departure", {}).get("intervention_events", []) if ev["kind"] == "rule"]
    if not events:
        return ""
    out = ["Each wheel over a known edge (--trace-interventions): the axle farthest out, its offset from the road "
           "centre, the driver's own pose there (the same axle of the recorded car), the edge (half the road's width "
           "less half the track), and how many steps before the judge's rule had switched between the driver's path "
           "and the road truth (truth appeared or vanished):", "",
           "| recording | policy | frame | time s | car's axle from the road centre m | driver's m | edge m | "
           "driver over the edge too | steps since the rule switched |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for rec, label, ev in sorted(events, key=lambda e: (e[0], e[1], e[2]["frame"])):
        over = abs(ev["driver_road_offset_m"]) > ev["limit_m"]
        out.append(f"| {rec} | {label} | {ev['frame']} | {ev['time_s']:.1f} | {ev['car_road_offset_m']:+.2f} | "
                   f"{ev['driver_road_offset_m']:+.2f} | {ev['limit_m']:.2f} | {'yes' if over else 'no'} | "
                   f"{ev['steps_since_switch']} |")
    return "\n".join(out) + "\n"


def _median5(a: np.ndarray) -> np.ndarray:
    """Median over 5 frames, ignoring unknown (NaN) entries; unknown stays unknown."""
    pad = np.pad(a, 2, constant_values=np.nan)
    win = np.stack([pad[i:i + len(a)] for i in range(5)])
    with np.errstate(all="ignore"):
        out = np.nanmedian(win, axis=0) if np.isfinite(win).any() else a.copy()
    out[~np.isfinite(a)] = np.nan
    return out


def diagnose_servo(args, estimator: dict) -> int:
    """Why the road-centre servo leaves the road on estimated truth: the estimate's consistency
    with the driver's own motion (a driver yawed h from the road moves ds * sin(h) across it per
    ds of arc: the residual of the estimated offset change), the servo's interventions and how
    many of them sit within 2 frames of a jump in the estimate (an offset change 0.3 m more than
    that motion explains, or the truth appearing or vanishing) beside the share of all frames
    that do, the servo on the estimate smoothed over 5 frames, and on the estimated offset alone
    (the estimated heading set to 0: the truth's heading says the driver is yawed from the road)."""
    from models.evaluation.closedloop import ClosedLoop, RoadTruth, prepare_reference, road_servo_policy
    from models.core.vehicle import MPS_PER_MPH

    cfg = LoopConfig(speed_mph=args.speed_mph, max_rows=args.max_rows, side_views=args.side_views,
                     heading_limit_rad=args.heading_limit_rad)
    loop = ClosedLoop(config=cfg)
    out = ["| recording | road truth % | offset-change residual m: median / p90 | corr(d offset, ds sin h) | "
           "frames near a jump % | known frames with the driver > 2 m from the centre / > 0.2 rad from the road % | "
           "servo road centre: interventions (view limit, of them by heading) / near a jump | "
           "servo departures (view limit, of them by heading) / near a jump | "
           "servo on the estimate smoothed over 5 frames: road centre / departures | "
           "servo on the estimated offset only (heading 0): road centre / departures |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for rec in args.data:
        poses, _ = road_truth(rec, Path(args.road_dir), args.max_rows, estimator, estimator_record(args))
        ref = prepare_reference(rec, cfg.gap_s, cfg.max_rows)
        truth = RoadTruth.from_poses(poses, ref, min_confidence=cfg.road_min_confidence)
        o, h = truth.offset_m, truth.heading_rad
        ds = np.array([r.speed_mph * MPS_PER_MPH for r in ref.rows]) * ref.dt_s
        both = np.isfinite(o[:-1]) & np.isfinite(o[1:]) & (ds[:-1] > 0)
        resid = np.abs(np.diff(o) - ds[:-1] * np.sin(h[:-1]))[both]
        corr = float(np.corrcoef(np.diff(o)[both], (ds[:-1] * np.sin(h[:-1]))[both])[0, 1]) if both.sum() > 2 else float("nan")
        known = np.isfinite(o)
        jump = np.zeros(len(o), dtype=bool)
        with np.errstate(invalid="ignore"):
            jump[1:] = (np.abs(np.diff(o) - ds[:-1] * np.sin(h[:-1])) > 0.3) | (known[1:] != known[:-1])
        near = np.convolve(jump, np.ones(5), mode="same") > 0
        far = (f"{100 * np.mean(np.abs(o[known]) > 2.0):.0f} / {100 * np.mean(np.abs(h[known]) > 0.2):.0f}"
               if known.any() else "n/a")
        cells = []
        for judge in ("road_centre", "road_departure"):
            r = loop.drive(road_servo_policy(loop), ref, "road_servo", views=False, judge=judge, road=truth)
            n_near = sum(bool(near[k]) for k in r.intervention_frames)
            cells.append(f"{r.interventions} ({r.view_limit_resets}, heading {r.view_heading_resets}) / {n_near}")
        smooth = RoadTruth(_median5(o), _median5(h), _median5(truth.width_m))
        sm = [loop.drive(road_servo_policy(loop), ref, "road_servo", views=False, judge=j, road=smooth).interventions
              for j in ("road_centre", "road_departure")]
        # the same servo blind to the estimated heading: the road's offset, the car's heading from the driver's path
        no_heading = RoadTruth(o, np.where(np.isfinite(o), 0.0, np.nan), truth.width_m)
        nh = [loop.drive(road_servo_policy(loop), ref, "road_servo", views=False, judge=j, road=no_heading)
              for j in ("road_centre", "road_departure")]
        med, p90 = (float(np.median(resid)), float(np.percentile(resid, 90))) if resid.size else (float("nan"),) * 2
        out.append(f"| {ref.name} | {100 * truth.coverage():.0f} | {med:.3f} / {p90:.3f} | {corr:.2f} | "
                   f"{100 * near.mean():.0f} | {far} | {cells[0]} | "
                   f"{cells[1]} | {sm[0]} / {sm[1]} | {nh[0].interventions} / {nh[1].interventions} |")
        print(out[-1], file=sys.stderr, flush=True)
    text = "\n".join(out) + "\n"
    Path(args.out).with_suffix(".md").write_text(text)
    print(text)
    return 0


def road_judges(args, estimator: dict) -> int:
    """The --road-judges run: one recording at a time, the results written after each."""
    out = Path(args.out)
    old = json.loads(Path(args.old).read_text()) if args.old and Path(args.old).exists() else []
    rows: list[dict] = json.loads(out.with_suffix(".json").read_text())["rows"] if args.add else []
    cfg = LoopConfig(speed_mph=args.speed_mph, max_rows=args.max_rows, side_views=args.side_views,
                     road_jump_guard=args.road_jump_guard, trace_interventions=args.trace_interventions,
                     road_min_confidence=args.road_min_confidence)
    items = [(label or path, path) for label, _, path in (c.rpartition("=") for c in args.checkpoint)]
    timing: dict[str, float] = {}
    from models.core.pilot import Pilot
    pilots = {p: Pilot(p, device="cpu", threads=args.threads) for _, p in items}   # loaded (and exported) once
    for rec in args.data:
        truth, est_s = road_truth(rec, Path(args.road_dir), args.max_rows, estimator, estimator_record(args))
        timing[Path(rec).name] = round(est_s, 1)
        name = Path(rec).name
        labels = {**{b: b for b in ROAD_BASELINES}, **{p: label for label, p in items}}
        # --add keeps the other policies' rows of this recording (checkpoints scored before) and
        # replaces the ones scored now
        rows = [r for r in rows if r["recording"] != name or r["label"] not in labels.values()]
        t0 = time.perf_counter()
        ckpts = [p for _, p in items]
        results = evaluate_closed_loop(ckpts, [rec], baselines=ROAD_BASELINES, config=cfg,
                                       road=[truth], judges=JUDGES, threads=args.threads, pilots=pilots)
        # the same frames at the recorded speed, with the Unity car and with the earlier loop's car
        recorded = {car: {r["checkpoint"]: r for r in evaluate_closed_loop(
                        ckpts, [rec], baselines=ROAD_BASELINES[:2], threads=args.threads, judges=("driver_path",),
                        config=LoopConfig(car=car, max_rows=args.max_rows, side_views=args.side_views),
                        pilots=pilots)}
                    for car in ("builtin", "unity")}
        for r in results:
            rec_speed = {f"recorded_{car}_per_min": (recorded[car][r["checkpoint"]]["interventions_per_min"]
                                                      if r["checkpoint"] in recorded[car] else None)
                         for car in recorded}
            rows.append({**r, "label": labels[r["checkpoint"]], **rec_speed})
        print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps({"speed_mph": args.speed_mph, "max_rows": args.max_rows,
                                                        "road_jump_guard": args.road_jump_guard,
                                                        "road_min_confidence": args.road_min_confidence,
                                                        "road_dir": args.road_dir,
                                                        "road_estimator": estimator_record(args),
                                                        "road_estimate_s": timing,
                                                        "rows": rows}, indent=1, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(road_markdown(rows, old, args.speed_mph, args.road_jump_guard,
                                                        args.road_min_confidence))
    print(out.with_suffix(".md").read_text())
    return 0


def render(path: Path, out: Path, old_path: str | None) -> int:
    """road_markdown of stored results (see --render); OUT.md, printed."""
    data = json.loads(path.read_text())
    rows = data["rows"] if isinstance(data, dict) else data
    if not rows or "judges" not in rows[0]:
        raise SystemExit(f"{path}: no road-judge results (run with --road-judges, or models.closedloop --judges ...)")
    rows = [{**r, "label": r.get("label") or Path(r["checkpoint"]).name} for r in rows]
    speed = data["speed_mph"] if isinstance(data, dict) else rows[0].get("speed_mph")
    old = json.loads(Path(old_path).read_text()) if old_path and Path(old_path).exists() else []
    # this script's file records its options at the top; a models.closedloop file in each entry's `run`
    options = data if isinstance(data, dict) else rows[0].get("run") or {}
    guard = bool(options.get("road_jump_guard"))
    conf = options.get("road_min_confidence")
    out.with_suffix(".md").write_text(road_markdown(rows, old, speed, guard, conf))
    print(out.with_suffix(".md").read_text())
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", nargs="+", default=[], metavar="LABEL=PATH")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--out", default="benchmarks/results/heldout_drivers")
    ap.add_argument("--add", action="store_true",
                    help="keep the rows already in OUT.json (other checkpoints, scored before) and add these")
    ap.add_argument("--road-judges", action="store_true",
                    help="the closed loop at --speed-mph with the road judges and baselines (see above)")
    ap.add_argument("--speed-mph", type=float, default=10.0)
    ap.add_argument("--road-dir", default="data/road_truth", help="models.evaluation.road estimates per recording (cache)")
    from models.evaluation.road import add_estimator_args, estimate_keywords_from_args
    add_estimator_args(ap, "--road-estimator")    # how ROAD_DIR's missing estimates are made
    ap.add_argument("--old", default="benchmarks/results/heldout_drivers.json",
                    help="recorded-speed results to show beside (--road-judges)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-rows", type=int, default=None,
                    help="--road-judges: only the first rows of each recording (a subset, to save CPU)")
    ap.add_argument("--car", default="builtin", choices=("builtin", "unity"),
                    help="the recorded-speed table's car (builtin: the earlier loop, as in the README's table)")
    ap.add_argument("--heading-limit-rad", type=float, default=LoopConfig.heading_limit_rad,
                    help="--diagnose-servo: the loop's heading limit (the view's), for scale")
    ap.add_argument("--side-views", action="store_true",
                    help="the loop warps the nearest recorded camera (left, center, right), not always the center one")
    ap.add_argument("--road-jump-guard", action="store_true",
                    help="--road-judges: the rows around a jump of the road truth no car could make count as unknown "
                         "(models.evaluation.closedloop.RoadTruth.jumps)")
    ap.add_argument("--road-min-confidence", type=float, default=LoopConfig.road_min_confidence,
                    help="--road-judges: road truth less confident than this counts as unknown")
    ap.add_argument("--trace-interventions", action="store_true",
                    help="--road-judges: each intervention's frame and circumstances in OUT.json, and a table of "
                         "every wheel over a known edge in OUT.md")
    ap.add_argument("--diagnose-servo", action="store_true",
                    help="why the road-centre servo leaves the road on the cached estimates (see diagnose_servo)")
    ap.add_argument("--render", metavar="JSON",
                    help="drive nothing: write OUT.md from a results JSON, this script's --road-judges output or "
                         "python -m models.closedloop --json with the road judges (labelled by checkpoint file name)")
    args = ap.parse_args()
    if args.render:
        return render(Path(args.render), Path(args.out), args.old)
    estimator = estimate_keywords_from_args(args)    # RoadNet loaded once
    if args.diagnose_servo:
        if args.out == ap.get_default("out"):
            args.out = "benchmarks/results/heldout_road_servo"
        return diagnose_servo(args, estimator)
    if not args.checkpoint:
        ap.error("--checkpoint is required (except with --diagnose-servo)")
    if args.road_judges:
        if args.out == ap.get_default("out"):
            args.out = "benchmarks/results/heldout_road"
        return road_judges(args, estimator)
    out = Path(args.out)
    rows: list[dict] = json.loads(out.with_suffix(".json").read_text()) if args.add else []
    have_zero = any(r["label"] == "zero" for r in rows)
    for i, item in enumerate(args.checkpoint):
        label, _, path = item.rpartition("=")
        label = label or path
        rows = [r for r in rows if r["label"] != label]           # a label scored again replaces its rows
        for r in score_checkpoint(path, args.data, baselines=("zero",) if i == 0 and not have_zero else (),
                                  config=LoopConfig(car=args.car)):
            rows.append({**r, "label": "zero" if r["checkpoint"] == "zero" else label})
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2, allow_nan=False) + "\n")
    out.with_suffix(".md").write_text(markdown(rows))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
