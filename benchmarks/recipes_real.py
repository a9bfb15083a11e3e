"""Compare training recipes on drivers never trained on: offline MSE/correlation and the
real-frame closed loop side by side (issue: checkpoints that drive for everybody).

    .venv/bin/python benchmarks/recipes_real.py --data REC [REC ...] --eval-data REC [REC ...] \
        [--recipes old views views_smooth1 views_smooth11] [--arch laksnet] [--epochs 2] [--rows-every 4] \
        [--out benchmarks/results/recipes_real]

Each recipe is a set of `python -m models.train` options, trained on the same data with the
same budget and seed; every checkpoint is then scored on each evaluation recording by
models.evaluation.evaluate (MSE vs the zero predictor, correlation with the recorded and the smoothed
human steering) and models.evaluation.closedloop (interventions, autonomy, time to the first one).
Writes OUT.json and OUT.md; checkpoints go to data/<OUT name>_ckpt/ (git-ignored).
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
sys.path.insert(0, str(ROOT))

from models.evaluation.closedloop import LoopConfig, evaluate_closed_loop  # noqa: E402
from models.evaluation.evaluate import evaluate  # noqa: E402
from models.evaluation.feedback import feedback_gains  # noqa: E402

log = logging.getLogger("recipes_real")

_PIXEL_AUG = ["--view-prob", "0", "--contrast", "0", "--saturation", "0", "--blur-prob", "0", "--jpeg-prob", "0"]
RECIPES: dict[str, list[str]] = {
    # what the previously shipped checkpoints were trained with: +-0.2 side cameras, pixel shifts and
    # rotations, brightness and shadows, labels smoothed over 5 rows
    "old": ["--side-labels", "constant", "--steering-correction", "0.2", "--shift-px", "30", "--rotation-deg", "5",
            "--label-smooth-window", "5", *_PIXEL_AUG],
    # viewpoint synthesis + geometric side labels + photometric augmentation, labels smoothed over 5 rows
    "views": ["--side-labels", "geometric", "--label-smooth-window", "5"],
    "views_smooth1": ["--side-labels", "geometric", "--label-smooth-window", "1"],
    "views_smooth11": ["--side-labels", "geometric", "--label-smooth-window", "11"],
    "views_smooth21": ["--side-labels", "geometric", "--label-smooth-window", "21"],
    # shorter return distances: corrective labels that steer back harder (models.evaluation.feedback measured
    # the 10 m model's gains at about half its labels')
    "views_d7": ["--side-labels", "geometric", "--label-smooth-window", "5", "--return-distance-m", "7"],
    "views_d5": ["--side-labels", "geometric", "--label-smooth-window", "5", "--return-distance-m", "5"],
    # more of the samples seen off the path, and farther off (the closed loop resets at 1 m / 0.2 rad)
    "views_p08": ["--side-labels", "geometric", "--label-smooth-window", "5", "--view-prob", "0.8"],
    "views_wide": ["--side-labels", "geometric", "--label-smooth-window", "5", "--view-lateral-m", "1.5",
                   "--view-yaw-rad", "0.15"],
    # the same views without the photometric part (what the photometric augmentation buys)
    "views_nophoto": ["--side-labels", "geometric", "--label-smooth-window", "5", "--contrast", "0",
                      "--saturation", "0", "--blur-prob", "0", "--jpeg-prob", "0", "--shadow-prob", "0",
                      "--brightness", "0"],
}


def score_checkpoint(ckpt, recordings, baselines=(), config: LoopConfig = LoopConfig()) -> list[dict]:
    """Offline metrics (models.evaluation.evaluate), the real-frame closed loop and the feedback gains
    (models.evaluation.feedback) for one checkpoint on each recording: one dict per recording (baselines,
    if asked, as extra entries, without offline numbers or gains)."""
    offline = {Path(r["recording"]).name: r for r in evaluate([ckpt], recordings)["results"]}
    gains = {r["recording"]: r for r in feedback_gains([ckpt], recordings, threads=1)}
    rows = []
    for r in evaluate_closed_loop([ckpt], recordings, baselines=baselines, threads=1, config=config):
        mine = r["checkpoint"] == str(ckpt)
        o = offline.get(r["recording"]) if mine else None
        g = gains.get(r["recording"]) if mine else None
        rows.append({**r, **{k: (o[k] if o else None) for k in ("mse", "zero_mse", "mse_vs_zero", "pearson_r",
                                                                "pearson_r_smoothed")},
                     **{k: (g[k] if g else None) for k in ("offset_gain_per_m", "heading_gain_per_rad")}})
    return rows


def train(recipe: str, args, out: Path) -> float:
    cmd = ["nice", "-n", str(max(0, 10 - os.nice(0))), sys.executable, "-m", "models.train",
           "--data", *args.data, "--arch", args.arch, "--epochs", str(args.epochs), "--out", str(out),
           "--seed", str(args.seed), "--rows-every", str(args.rows_every), "--threads", str(args.threads),
           "--no-progress", "--log-level", "WARNING", "--val-fraction", "0.05", *RECIPES[recipe]]
    if args.time_limit_min:
        cmd += ["--time-limit-min", str(args.time_limit_min)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=6 * 3600)
    if proc.returncode != 0:
        raise RuntimeError(f"training {recipe} failed: {proc.stderr[-2000:]}")
    return time.monotonic() - t0


def summary(rows: list[dict]) -> list[str]:
    """One line per recipe over all its evaluation recordings: interventions per minute of the
    whole driven time, the mean MSE / zero and r smoothed, and the median feedback gains."""
    out = ["| recipe | recordings | interventions per min (all) | mean MSE / zero | mean r smoothed | median offset gain /m | median heading gain /rad |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for recipe in dict.fromkeys(r["recipe"] for r in rows):
        mine = [r for r in rows if r["recipe"] == recipe]
        minutes = sum(r["elapsed_s"] for r in mine) / 60.0
        mean = lambda k: statistics.fmean(r[k] for r in mine if r.get(k) is not None)  # noqa: E731
        median = lambda k: statistics.median(r[k] for r in mine if r.get(k) is not None)  # noqa: E731
        has_gains = any(r.get("offset_gain_per_m") is not None for r in mine)
        gains = (f"{median('offset_gain_per_m'):.3f} | {median('heading_gain_per_rad'):.2f}" if has_gains
                 else "n/a | n/a")
        out.append(f"| {recipe} | {len(mine)} | {sum(r['interventions'] for r in mine) / minutes:.2f} | "
                   f"{mean('mse_vs_zero'):.3f} | {mean('pearson_r_smoothed'):.3f} | {gains} |")
    return out


def markdown(rows: list[dict], cfg: dict) -> str:
    out = [f"{cfg['arch']}, trained on {len(cfg['data'])} recordings (every {cfg['rows_every']}th row), "
           f"{cfg['epochs']} epochs, seed {cfg['seed']}; scored on drivers not in training.", "",
           *summary(rows), "",
           "| recipe | recording | MSE / zero | r | r smoothed | interventions | per min | autonomy % | first intervention s | offset gain /m | heading gain /rad |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        first = "none" if r["first_intervention_s"] is None else f"{r['first_intervention_s']:.1f}"
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        out.append(f"| {r['recipe']} | {r['recording']} | {fmt(r['mse_vs_zero'])} | {fmt(r['pearson_r'])} | "
                   f"{fmt(r['pearson_r_smoothed'])} | {r['interventions']} | {r['interventions_per_min']:.2f} | "
                   f"{r['autonomy_pct']:.1f} | {first} | {fmt(r.get('offset_gain_per_m'))} | "
                   f"{fmt(r.get('heading_gain_per_rad'))} |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", default=[])
    ap.add_argument("--eval-data", nargs="+", default=[])
    ap.add_argument("--recipes", nargs="+", default=["old", "views", "views_smooth1", "views_smooth11"],
                    choices=sorted(RECIPES))
    ap.add_argument("--arch", default="laksnet")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--rows-every", type=int, default=4)
    ap.add_argument("--time-limit-min", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/recipes_real")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite OUT.md from OUT.json, nothing else")
    args = ap.parse_args()
    if args.markdown_only:
        saved = json.loads(Path(args.out).with_suffix(".json").read_text())
        Path(args.out).with_suffix(".md").write_text(markdown(saved["rows"], saved["config"]))
        print(Path(args.out).with_suffix(".md").read_text())
        return 0
    if not args.data or not args.eval_data:
        ap.error("--data and --eval-data are required (unless --markdown-only)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out)
    ckpt_dir = ROOT / "data" / f"{out.name}_ckpt"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    cfg = {k: getattr(args, k) for k in ("data", "eval_data", "arch", "epochs", "rows_every", "seed")}
    rows: list[dict] = []
    for recipe in args.recipes:
        ckpt = ckpt_dir / f"{args.arch}_{recipe}.pt"
        if not (args.reuse and ckpt.exists()):
            log.info("training %s: %.0f s", recipe, train(recipe, args, ckpt))
        rows += [{"recipe": recipe, **r, "checkpoint": os.path.relpath(r["checkpoint"], ROOT)}
                 for r in score_checkpoint(ckpt, args.eval_data)]
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps({"config": cfg, "recipes": {k: RECIPES[k] for k in args.recipes},
                                                        "rows": rows}, indent=2, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(markdown(rows, cfg))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
