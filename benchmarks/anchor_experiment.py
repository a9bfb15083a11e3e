"""Does anchoring the labels on the road lift the learned feedback? (issues 15 and 16)

    .venv/bin/python benchmarks/anchor_experiment.py [--duration-s 90] [--epochs 2] [--threads 2]
        [--runs wander_driver wander_road centred_driver] [--out benchmarks/results/anchor_experiment]

End to end, in the built-in simulator, where the road is known exactly:
1. record the expert on the training tracks twice, from the same seeds and starts: centred
   (`--line centre`) and wandering like a keyboard driver (`--line wander`, about +-1 m), both
   without recovery scenarios (`--no-perturb`: the views and side cameras are the only
   recovery data), each with its road.json; and the centred expert on the held-out tracks
   (the offline test set);
2. train LaksNet on the wandering recording twice, with the corrective labels toward the
   driver's path (`--label-anchor driver`) and toward the road centre (`--label-anchor road`),
   and once on the centred recording (the reference): same seed, rows, recipe and epochs, the
   last epoch kept (no validation split, so no selection by driver-anchored labels);
3. score each checkpoint on the held-out tracks: the feedback gains by models.evaluation.feedback's
   definition both on warped recorded frames (models.evaluation.feedback) and on exactly rendered views
   (+-0.5 m, +-0.05 rad from centre-line poses); the built-in closed loop at 10 mph through the
   real drive server (150 s per track: time on road, road departures, mean |offset|, and NVIDIA's
   autonomy mode with its 1 m interventions); offline MSE against the centred expert; and the
   slope the training labels themselves have against the images' true offset from the road
   (what regression toward the mean predicts the model can learn at best).

Recordings and checkpoints go under data/sim/anchor/ (git-ignored); existing ones are reused
(delete them to redo). Results: OUT.json and OUT.md.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]   # tests/server_process.py starts the server

import numpy as np  # noqa: E402

from server_process import start_drive_server  # noqa: E402
from drive_server.sim import LOCKSTEP_DT_S  # noqa: E402
from drive_server.sim.recorder import record  # noqa: E402
from drive_server.sim.render import encode_jpeg, use_single_thread  # noqa: E402
from drive_server.sim.session import drive_session  # noqa: E402
from drive_server.sim.track import HELDOUT_TRACKS, TRAIN_TRACKS  # noqa: E402
from drive_server.sim.world import World  # noqa: E402

log = logging.getLogger("anchor_experiment")

RUNS = {   # name: (recording line, label anchor)
    "wander_driver": ("wander", "driver"),
    "wander_road": ("wander", "road"),
    "centred_driver": ("centre", "driver"),
}
EXPERT_SEED = 7
# The recipe of the shipped real-data LaksNet (views, geometric side labels, smoothing 5, no
# photometric augmentation), every 2nd row.
RECIPE = ["--arch", "laksnet", "--side-labels", "geometric", "--label-smooth-window", "5",
          "--brightness", "0", "--shadow-prob", "0", "--contrast", "0", "--saturation", "0",
          "--blur-prob", "0", "--jpeg-prob", "0", "--val-fraction", "0", "--seed", "0"]


def record_sets(data_dir: Path, duration_s: float) -> dict[str, list[Path]]:
    use_single_thread()
    sets: dict[str, list[Path]] = {"wander": [], "centre": [], "heldout": []}
    jobs = [("wander", t, "wander", duration_s) for t in TRAIN_TRACKS]
    jobs += [("centre", t, "centre", duration_s) for t in TRAIN_TRACKS]
    jobs += [("heldout", t, "centre", min(duration_s, 40.0)) for t in HELDOUT_TRACKS]
    for kind, track, line, dur in jobs:
        out = data_dir / f"{kind}_{track}"
        if not (out / "road.json").exists():
            t0 = time.monotonic()
            r = record(out, track=track, duration_s=dur, expert_seed=EXPERT_SEED, perturb=False, line=line)
            log.info("recorded %s: %d rows, offset std %.2f m, %d resets (%.0f s)", out.name, r["rows"],
                     r["offset_std_m"], r["resets"], time.monotonic() - t0)
        sets[kind].append(out)
    return sets


def offset_spread(recs: list[Path]) -> dict:
    off = np.concatenate([[e["offset_m"] for e in json.loads((r / "road.json").read_text())] for r in recs])
    return {"offset_std_m": round(float(off.std()), 3), "share_over_0_5_m": round(float(np.mean(np.abs(off) > 0.5)), 3),
            "share_over_1_m": round(float(np.mean(np.abs(off) > 1.0)), 3),
            "abs_max_m": round(float(np.abs(off).max()), 3), "rows": int(off.size)}


def train_run(name: str, recs: list[Path], anchor: str, ckpt_dir: Path, args) -> dict:
    out = ckpt_dir / f"{name}.pt"
    wall = None
    if not out.exists():
        cmd = ["nice", "-n", "10", sys.executable, "-m", "models.train", "--data", *map(str, recs), *RECIPE,
               "--label-anchor", anchor, "--epochs", str(args.epochs), "--rows-every", str(args.rows_every),
               "--threads", str(args.threads), "--out", str(out), "--no-progress", "--cache-dir", "memory",
               "--log-level", "INFO"]
        log.info("training %s: %s", name, " ".join(cmd[3:]))
        t0 = time.monotonic()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.train_timeout_s)
        wall = round(time.monotonic() - t0, 1)
        (ckpt_dir / f"{name}.log").write_text(proc.stdout + proc.stderr)
        if proc.returncode != 0:
            raise RuntimeError(f"training {name} failed: {proc.stderr[-2000:]}")
    from models.core.checkpoint import load_checkpoint
    p = load_checkpoint(out).provenance
    return {"checkpoint": str(out.relative_to(ROOT)) if out.is_relative_to(ROOT) else str(out),
            "label_anchor": p.get("label_anchor"), "train_samples": p["train_samples"],
            "road_truth_samples": p.get("road_truth_samples"), "epochs": p["epochs_run"],
            "final_train_mse": round(p["final_train_loss"], 5),
            "train_wall_s": wall if wall is not None else round(sum(h["seconds"] for h in p["history"]), 1)}


def label_slopes(recs: list[Path], anchor: str, n: int = 20000, seed: int = 0, unknown_share: float = 0.0,
                 road_unknown: str = "driver", block_rows: int = 100) -> dict:
    """The slope of the training labels against the images' TRUE offset / heading from the road
    (no images needed): the samples as models.training.train makes them with this recipe, each with a
    random view as the augmentation draws them. A model that sees only the road can at best
    learn this slope; regression toward the mean is what lowers it for driver-anchored labels.
    unknown_share > 0: that share of the rows (whole blocks of block_rows, as an estimator loses
    bends or bridges) is given no road truth, and road_unknown says what training does with them."""
    from models.training.augment import AugmentConfig, anchored_steering
    from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M
    from models.training.dataset import make_samples, road_truth, smooth_rows
    from models.recordings.drivelog import read_recordings
    from models.core.vehicle import corrective_steering

    cfg = AugmentConfig()
    recordings = read_recordings([str(r) for r in recs])
    truth = road_truth(recordings)
    known = truth
    if unknown_share > 0:
        mask_rng = np.random.default_rng(seed + 1)
        blocks: dict = {}
        known = {}
        for (rec, i), v in truth.items():      # one draw per block of rows
            lost = blocks.setdefault((rec, i // block_rows), mask_rng.random() < unknown_share)
            known[(rec, i)] = None if lost else v
    rows = []
    for r in recordings:
        rows += smooth_rows(r.rows, 5)
    rows = rows[::2]
    samples = make_samples(rows, side_offset_m=UNITY_CAMERA.side_offset_m, return_distance_m=cfg.return_distance_m,
                           road=known if anchor == "road" else None, road_unknown=road_unknown)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(samples), size=min(n, len(samples)), replace=False)
    side = {"center": 0.0, "left": -UNITY_CAMERA.side_offset_m, "right": UNITY_CAMERA.side_offset_m}
    lat, yaw, lab = [], [], []
    for i in pick:
        s = samples[i]
        pose = truth[(s.recording, s.row_index)]
        dl = dy = 0.0
        if rng.random() < cfg.view_prob:
            dl = rng.uniform(-cfg.view_lateral_m, cfg.view_lateral_m)
            dy = rng.uniform(-cfg.view_yaw_rad, cfg.view_yaw_rad)
        if s.anchor is not None:          # as models.training.augment.viewpoint labels a view
            label = anchored_steering(s.anchor, dl, dy, cfg.return_distance_m)
        elif dl or dy:
            label = corrective_steering(s.steering, dl, dy, UNITY_WHEELBASE_M, cfg.return_distance_m)
        else:
            label = s.steering
        lat.append(pose.offset_m + side[s.camera] + dl)
        yaw.append(pose.heading_rad + dy)
        lab.append(label)
    lat, yaw, lab = np.asarray(lat), np.asarray(yaw), np.asarray(lab)
    # least squares label ~ a + b_lat * lateral + c_yaw * yaw (the gains as models.evaluation.feedback signs them: -slope)
    x = np.stack([np.ones_like(lat), lat, yaw], axis=1)
    coef, *_ = np.linalg.lstsq(x, lab, rcond=None)
    return {"offset_gain_per_m": round(float(-coef[1]), 4), "heading_gain_per_rad": round(float(-coef[2]), 3),
            "samples": int(lat.size), "lateral_std_m": round(float(lat.std()), 3)}


def rendered_gains(predict, track: str, poses: int = 40, lateral_m: float = 0.5, yaw_rad: float = 0.05,
                   quality: int = 75) -> dict:
    """models.evaluation.feedback's gains on exactly rendered views: the car on the centre line at `poses`
    arc lengths, moved +-lateral_m sideways and yawed +-yaw_rad (+ = right), each frame JPEG-coded
    as the recorder writes them."""
    from models.core.preprocess import decode_jpeg

    world = World(track)
    length = world.track.length_m
    off, head = [], []
    for k in range(poses):
        s = (k + 0.5) * length / poses
        pred = {}
        for key, cte, herr in (("+l", lateral_m, 0.0), ("-l", -lateral_m, 0.0), ("+y", 0.0, -yaw_rad),
                               ("-y", 0.0, yaw_rad)):   # yaw right = the simulator's heading error < 0
            world.reset(s, cte_m=cte, heading_error_rad=herr)
            pred[key] = float(predict(decode_jpeg(encode_jpeg(world.frame_bgr("center"), quality))))
        off.append(-(pred["+l"] - pred["-l"]) / (2 * lateral_m))
        head.append(-(pred["+y"] - pred["-y"]) / (2 * yaw_rad))
    return {"offset_gain_per_m": float(np.median(off)), "heading_gain_per_rad": float(np.median(head)),
            "poses": poses}


def offline(pilot, recs: list[Path], every: int = 2) -> dict:
    from models.core.preprocess import read_image
    from models.recordings.drivelog import read_recording

    err, zero = [], []
    preds, truth = [], []
    for r in recs:
        for row in read_recording(r).rows[::every]:
            p = pilot.predict_frame(read_image(row.center))
            preds.append(p)
            truth.append(row.steering)
    preds, truth = np.asarray(preds), np.asarray(truth)
    err = float(np.mean((preds - truth) ** 2))
    zero = float(np.mean(truth ** 2))
    return {"mse": round(err, 5), "zero_mse": round(zero, 5), "mse_vs_zero": round(err / zero, 3),
            "r": round(float(np.corrcoef(preds, truth)[0, 1]), 3), "frames": int(truth.size)}


def closed_loop(ckpt: Path, tracks, duration_s: float, log_dir: Path) -> dict:
    srv = start_drive_server(ckpt, log_dir, "--speed", "10", "--control-dt-s", str(LOCKSTEP_DT_S), timeout_s=180)
    out = {}
    try:
        for t in tracks:
            road = drive_session("127.0.0.1", srv.port, duration_s=duration_s, track=t)
            auto = drive_session("127.0.0.1", srv.port, duration_s=duration_s, track=t, mode="autonomy")
            out[t] = {"run_time_s": road["run_time_s"], "end_reason": road["end_reason"],
                      "departed": road["end_reason"] == "off_track",
                      "mean_abs_offset_m": round(road["mean_abs_cte_m"], 3),
                      "max_abs_offset_m": round(road["max_abs_cte_m"], 3),
                      "autonomy_interventions": auto["interventions"], "autonomy_pct": auto["autonomy_pct"]}
            log.info("%s on %s: %s", ckpt.stem, t, out[t])
    finally:
        srv.stop()
    return out


def score(runs: dict, sets: dict, args, ckpt_dir: Path) -> None:
    from models.evaluation.feedback import feedback_gains, label_gains
    from models.core.pilot import Pilot

    heldout = sets["heldout"]
    taught = label_gains(10.0)
    if "wander_road" in runs and "label_slopes_partial_truth" not in runs["wander_road"]:
        # frames without road truth (40 % of the rows, in blocks): keep driver labels, or leave out
        runs["wander_road"]["label_slopes_partial_truth"] = {
            policy: label_slopes(sets["wander"], "road", unknown_share=0.4, road_unknown=policy)
            for policy in ("driver", "drop")}
    for name, info in runs.items():
        if "closed_loop" in info:          # scored in an earlier invocation (same checkpoint)
            continue
        ckpt = ROOT / info["checkpoint"]
        line, anchor = RUNS[name]
        t0 = time.monotonic()
        info["label_slopes"] = label_slopes(sets[line], anchor)
        pilot = Pilot(ckpt, threads=args.threads)
        warped = feedback_gains([ckpt], heldout, every=args.gain_every, threads=args.threads)
        info["gains_warped"] = {g["recording"]: {"offset_gain_per_m": round(g["offset_gain_per_m"], 4),
                                                 "heading_gain_per_rad": round(g["heading_gain_per_rad"], 3)}
                                for g in warped}
        info["gains_rendered"] = {t: {k: round(v, 4) if isinstance(v, float) else v for k, v in
                                      rendered_gains(pilot.predict_frame, t, poses=args.gain_poses).items()}
                                  for t in HELDOUT_TRACKS}
        info["offline"] = offline(pilot, heldout)
        info["closed_loop"] = closed_loop(ckpt, HELDOUT_TRACKS, args.loop_s, ckpt_dir / f"{name}_server")
        info["score_wall_s"] = round(time.monotonic() - t0, 1)
        info["taught_gains"] = {"offset_gain_per_m": round(taught[0], 4), "heading_gain_per_rad": round(taught[1], 3)}


def _median(d: dict, key: str) -> float:
    return float(np.median([v[key] for v in d.values()]))


def markdown(result: dict) -> str:
    runs = result["runs"]
    taught = next(iter(runs.values()))["taught_gains"]
    lines = [f"Built-in simulator, LaksNet, {result['config']['epochs']} epochs on one row in "
             f"{result['config']['rows_every']} of {result['config']['duration_s']:g} s per training track "
             f"({', '.join(TRAIN_TRACKS)}); held out: {', '.join(HELDOUT_TRACKS)}. Labels teach "
             f"{taught['offset_gain_per_m']:.3f} /m and {taught['heading_gain_per_rad']:.2f} /rad.",
             "",
             "| run | driver's offset std (m) | label slope vs true offset /m, /rad | offset gain /m warped, rendered "
             "| heading gain /rad warped, rendered | closed loop 150 s x 3: departures, mean abs offset (m) "
             "| autonomy interventions (1 m) | offline MSE / zero, r |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in runs.items():
        ls, cl, off = r["label_slopes"], r["closed_loop"], r["offline"]
        dep = sum(v["departed"] for v in cl.values())
        lines.append(
            f"| {name} | {result['spread'][RUNS[name][0]]['offset_std_m']:.2f} | "
            f"{ls['offset_gain_per_m']:.3f}, {ls['heading_gain_per_rad']:.2f} | "
            f"{_median(r['gains_warped'], 'offset_gain_per_m'):.3f}, {_median(r['gains_rendered'], 'offset_gain_per_m'):.3f} | "
            f"{_median(r['gains_warped'], 'heading_gain_per_rad'):.2f}, {_median(r['gains_rendered'], 'heading_gain_per_rad'):.2f} | "
            f"{dep} of {len(cl)}, {np.mean([v['mean_abs_offset_m'] for v in cl.values()]):.2f} | "
            f"{sum(v['autonomy_interventions'] for v in cl.values())} | "
            f"{off['mse_vs_zero']:.2f}, {off['r']:.2f} |")
    lines += ["", "Per held-out track (offset gain /m rendered; heading gain /rad rendered; run s; mean abs offset m):", "",
              "| run | " + " | ".join(HELDOUT_TRACKS) + " |", "| --- |" + " --- |" * len(HELDOUT_TRACKS)]
    for name, r in runs.items():
        cells = []
        for t in HELDOUT_TRACKS:
            g, c = r["gains_rendered"][t], r["closed_loop"][t]
            cells.append(f"{g['offset_gain_per_m']:.3f}; {g['heading_gain_per_rad']:.2f}; {c['run_time_s']:.0f}; "
                         f"{c['mean_abs_offset_m']:.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration-s", type=float, default=90.0, help="recording per training track")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--rows-every", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    ap.add_argument("--loop-s", type=float, default=150.0, help="closed-loop seconds per held-out track")
    ap.add_argument("--gain-every", type=int, default=10, help="warped gains on every N-th held-out frame")
    ap.add_argument("--gain-poses", type=int, default=40, help="rendered gains: poses per held-out track")
    ap.add_argument("--data-dir", default=str(ROOT / "data" / "sim" / "anchor"))
    ap.add_argument("--train-timeout-s", type=float, default=3600.0)
    ap.add_argument("--rescore", action="store_true", help="score every run again (default: reuse OUT.json's)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "anchor_experiment"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    data_dir = Path(args.data_dir)
    ckpt_dir = data_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    sets = record_sets(data_dir, args.duration_s)
    spread = {k: offset_spread(v) for k, v in sets.items()}
    log.info("driver offset spread: %s", spread)
    out = Path(args.out)
    earlier = {}
    if out.with_suffix(".json").exists() and not args.rescore:
        earlier = json.loads(out.with_suffix(".json").read_text()).get("runs", {})
    runs = {}
    for name in args.runs:
        line, anchor = RUNS[name]
        runs[name] = train_run(name, sets[line], anchor, ckpt_dir, args)
        if name in earlier and earlier[name].get("checkpoint") == runs[name]["checkpoint"] \
                and earlier[name].get("train_wall_s") is not None:
            runs[name] = earlier[name]
            log.info("reusing the scores of %s from %s", name, out.with_suffix(".json"))
        log.info("trained %s: %s", name, runs[name])
    score(runs, sets, args, ckpt_dir)
    result = {"config": {k: v for k, v in vars(args).items()}, "recipe": RECIPE, "expert_seed": EXPERT_SEED,
              "spread": spread, "runs": runs, "wall_s": round(time.monotonic() - t0, 1),
              "load_average": os.getloadavg(), "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    out.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2) + "\n"
    data = Path(args.data_dir).resolve()
    if len(data.parents) > 2 and data.parents[1].name == "data":   # CHECKOUT/data/sim/anchor
        text = text.replace(str(data.parents[2]) + "/", "")
    out.with_suffix(".json").write_text(text.replace(str(ROOT) + "/", ""))
    md = markdown(result)
    out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
