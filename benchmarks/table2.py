"""The paper's Table 2 on the built-in simulator: time on track at 10 mph, tracks not trained on.

    .venv/bin/python benchmarks/table2.py --data data/sim/table_* --out benchmarks/results/table2 \
        [--archs laksnet nvidia ablation_...] [--epochs 3] [--time-limit-min 2.5] \
        [--tracks canyon valley coast] [--starts 2] [--max-time-s 300]
    # harder conditions, the already trained checkpoints (no training), plus the real-data one:
    .venv/bin/python benchmarks/table2.py --reuse --ckpt-dir data/table2_ckpt --data data/sim/table_* \
        --speed 20 --latency-ms 100 --look overcast --also-eval checkpoints/laksnet.pt \
        --out benchmarks/results/table2_hard

For every architecture: train with `python -m models.train` on the same recordings with the same
budget (epochs, wall-time limit, seed), then start `python -m drive_server --model CKPT --port 0`
and drive the built-in simulator against it (drive_session, lockstep, target 10 mph) on each
held-out track from `--starts` start positions (evenly spaced along the track), each run capped at
--max-time-s of simulated time. Reports per-run time on track and the median per model.
The paper's numbers (Unity lake track, by hand): LaksNet 150 s, NVIDIA 120 s.
Writes OUT.json and OUT.md; checkpoints go to data/<OUT name>_ckpt/ (reused with --reuse), the
drive server's run logs to runs/<OUT name>/ (both git-ignored).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]   # tests/server_process.py starts the server

from server_process import start_drive_server  # noqa: E402
from drive_server.sim.conditions import Conditions  # noqa: E402
from drive_server.sim.render import use_single_thread  # noqa: E402
from drive_server.sim import LOCKSTEP_DT_S  # noqa: E402
from drive_server.sim.session import drive_session  # noqa: E402
from drive_server.sim.track import HELDOUT_TRACKS, get_track  # noqa: E402

log = logging.getLogger("table2")
DEFAULT_ARCHS = ["laksnet", "nvidia", "ablation_7conv_3x3", "ablation_5conv_5x5",
                 "ablation_5conv_3x7x7_2x5x5", "ablation_3conv_7x7", "ablation_3conv_3x3"]


def train(arch: str, data: list[str], out: Path, args) -> float:
    # training at niceness 10 whatever this script runs at (nice is relative)
    cmd = ["nice", "-n", str(max(0, 10 - os.nice(0))), sys.executable, "-m", "models.train",
           "--data", *data, "--arch", arch,
           "--epochs", str(args.epochs), "--out", str(out), "--seed", str(args.train_seed),
           "--val-fraction", "0.1", "--threads", str(args.threads), "--no-progress",
           "--log-level", "WARNING"]
    if args.time_limit_min:
        cmd += ["--time-limit-min", str(args.time_limit_min)]
    cmd += list(getattr(args, "train_extra", []))     # e.g. table2_real.py's --rows-every
    t0 = time.monotonic()
    # the wall-time limit is checked after each epoch: allow a slow epoch on a loaded machine
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          timeout=max(3600, 120 + 60 * 3 * (args.time_limit_min or 10)))
    if proc.returncode != 0:
        raise RuntimeError(f"training {arch} failed: {proc.stderr[-2000:]}")
    return time.monotonic() - t0


def evaluate(model: Path, tracks: list[str], starts: int, max_time_s: float, log_dir: Path,
             speed_mph: float, conditions: Conditions = Conditions()) -> list[dict]:
    # The simulator runs lockstep: give the server's speed controller the same fixed step, so a
    # table does not depend on how busy the machine was (measured dt would).
    srv = start_drive_server(model, log_dir, "--speed", str(speed_mph), "--control-dt-s", str(LOCKSTEP_DT_S),
                             timeout_s=120)
    runs = []
    try:
        for name in tracks:
            length = get_track(name).length_m
            for k in range(starts):
                start = k * length / starts
                r = drive_session("127.0.0.1", srv.port, duration_s=max_time_s, track=name,
                                  start_s_m=start, conditions=conditions)
                runs.append({"track": name, "start_s_m": round(start, 1), "run_time_s": r["run_time_s"],
                             "end_reason": r["end_reason"], "mean_abs_cte_m": r["mean_abs_cte_m"],
                             "mean_speed_mph": r["mean_speed_mph"], "distance_m": r["distance_m"],
                             "max_abs_cte_m": r["max_abs_cte_m"], "sliding_s": r.get("sliding_s"),
                             "wall_time_s": r["wall_time_s"]})
                log.info("%s %s start %.0f: %.1f s (%s)", model.stem, name, start, r["run_time_s"],
                         r["end_reason"])
    finally:
        srv.stop()
    return runs


def markdown(rows: list[dict], cfg: dict) -> str:
    out = ["| model | params | median time on track (s) | runs (s) | completed | mean abs cte (m) "
           "| max abs cte (m) | sliding (s) | val MSE | train wall (s) |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        times = ", ".join(f"{x['run_time_s']:.0f}" for x in r["runs"])
        done = sum(x["end_reason"] == "duration" for x in r["runs"])
        cte = statistics.median(x["mean_abs_cte_m"] for x in r["runs"])
        cte_max = max(x.get("max_abs_cte_m", float("nan")) for x in r["runs"])
        slide = sum(x.get("sliding_s") or 0.0 for x in r["runs"])
        val = r.get("val_mse")
        out.append(f"| {r['arch']} | {r.get('params', '?')} | {r['median_time_s']:.1f} | {times} | "
                   f"{done}/{len(r['runs'])} | {cte:.2f} | {cte_max:.2f} | {slide:.1f} | "
                   f"{val if val is None else f'{val:.4f}'} | {r.get('train_wall_s', 0):.0f} |")
    out.append("")
    out.append(f"Config: {json.dumps(cfg)}")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", default=[], help="training recordings (not with --eval)")
    ap.add_argument("--eval", nargs="+", default=None, metavar="CKPT",
                    help="only evaluate these checkpoints (no training), e.g. the shipped ones")
    ap.add_argument("--archs", nargs="+", default=DEFAULT_ARCHS)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--time-limit-min", type=float, default=2.5)
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--tracks", nargs="+", default=list(HELDOUT_TRACKS))
    ap.add_argument("--starts", type=int, default=2, help="start positions per track")
    ap.add_argument("--max-time-s", type=float, default=300.0)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--out", default="benchmarks/results/table2")
    ap.add_argument("--reuse", action="store_true", help="reuse checkpoints already in the checkpoint folder")
    ap.add_argument("--ckpt-dir", default=None, help="checkpoint folder (default data/<OUT name>_ckpt)")
    ap.add_argument("--also-eval", nargs="+", default=[], metavar="CKPT",
                    help="after the table's models, also evaluate these checkpoints (e.g. checkpoints/laksnet.pt, "
                         "trained on real Unity recordings); rows named by path")
    Conditions.add_arguments(ap)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("drive_server").setLevel(logging.WARNING)
    out = ROOT / args.out
    # data/ and runs/ are git-ignored
    ckpt_dir = Path(args.ckpt_dir) if args.ckpt_dir else ROOT / "data" / (out.name + "_ckpt")
    run_dir = ROOT / "runs" / out.name
    cfg = {k: v for k, v in vars(args).items() if k != "reuse"}
    rows = []
    t_start = time.monotonic()
    if args.eval is None and not args.data:
        ap.error("--data is required unless --eval is given")
    jobs = [(Path(c).stem, Path(c)) for c in args.eval] if args.eval else \
        [(arch, ckpt_dir / f"{arch}.pt") for arch in args.archs]
    also = {c for c in args.also_eval}
    jobs += [(c, Path(c)) for c in args.also_eval]
    conditions = Conditions.from_args(args)
    use_single_thread()
    for arch, ckpt in jobs:
        train_wall = 0.0
        if args.eval is None and arch not in also and not (args.reuse and ckpt.exists()):
            ckpt_dir.mkdir(parents=True, exist_ok=True)
            log.info("training %s", arch)
            train_wall = train(arch, args.data, ckpt, args)
        import torch
        d = torch.load(ckpt, map_location="cpu", weights_only=True)
        prov = d.get("provenance", {})
        params = sum(v.numel() for v in d["state_dict"].values())
        val = prov.get("best_val_loss")
        runs = evaluate(ckpt, args.tracks, args.starts, args.max_time_s, run_dir, args.speed, conditions)
        rows.append({"arch": arch, "params": params, "train_wall_s": round(train_wall, 1), "val_mse": val,
                     "epochs_run": prov.get("epochs_run"),
                     "median_time_s": statistics.median(r["run_time_s"] for r in runs), "runs": runs})
        # OUT + suffix (not with_suffix: an OUT like table2_grip5.5 keeps its name)
        out.with_name(out.name + ".json").write_text(json.dumps({"config": cfg, "rows": rows}, indent=2, allow_nan=False))
        out.with_name(out.name + ".md").write_text(markdown(rows, cfg) + "\n")
    log.info("table 2 done in %.0f s", time.monotonic() - t_start)
    print(markdown(rows, cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
