"""The paper's Table 2 on real Unity imagery: same data, same budget, then the real-frame closed
loop (models.evaluation.closedloop) on recordings none of the models trained on.

    .venv/bin/python benchmarks/table2_real.py --data REC [REC ...] --eval-data REC [REC ...] \
        [--archs laksnet nvidia ...] [--epochs 6] [--time-limit-min 2] [--out benchmarks/results/table2_real]
    # evaluate already trained checkpoints again (no training):
    .venv/bin/python benchmarks/table2_real.py --reuse --data ... --eval-data ...

Every architecture is trained by `python -m models.train` (benchmarks/table2.py's train step,
the same command line for all: epochs, wall-time limit, seed, threads), then driven through each
evaluation recording; the zero-steering and constant-bias baselines are driven too. Reports per
model and recording the interventions, DAVE-2 autonomy and time to the first intervention (the
paper's "seconds on track"), with the median over recordings. Writes OUT.json and OUT.md;
checkpoints go to data/<OUT name>_ckpt/ (git-ignored).
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.table2 import train  # noqa: E402  (one training command for both tables)
from models.evaluation.closedloop import evaluate_closed_loop  # noqa: E402
from models.core.registry import create_model  # noqa: E402

log = logging.getLogger("table2_real")
DEFAULT_ARCHS = ["laksnet", "nvidia", "ablation_7conv_3x3", "ablation_5conv_5x5",
                 "ablation_5conv_3x7x7_2x5x5", "ablation_3conv_7x7", "ablation_3conv_3x3",
                 "alexnet", "squeezenet", "mobilenet_v2"]


def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def markdown(rows: list[dict], cfg: dict) -> str:
    recs = sorted({r["recording"] for r in rows})
    out = [f"Trained on {', '.join(Path(d).name for d in cfg['data'])} (one row in {cfg.get('rows_every', 1)}); "
           f"{cfg['epochs']} epochs at most, "
           f"{cfg['time_limit_min']} min wall-time limit, seed {cfg['train_seed']}. Closed loop on "
           f"{', '.join(recs)} (intervention: |offset| > 1 m or |heading| > 0.2 rad).", "",
           "| model | parameters | epochs | train min | median first intervention s | median autonomy % | "
           "interventions per min (median) | " + " | ".join(f"{r}: first s / interventions" for r in recs) + " |",
           "| --- | --- | --- | --- | --- | --- | --- | " + " | ".join("---" for _ in recs) + " |"]
    by_model: dict[str, list[dict]] = {}
    for r in rows:
        by_model.setdefault(r["model"], []).append(r)
    for model, rs in by_model.items():
        first = [r["first_intervention_s"] if r["first_intervention_s"] is not None else r["elapsed_s"] for r in rs]
        cells = []
        for rec in recs:
            m = [r for r in rs if r["recording"] == rec]
            if m:
                f = m[0]["first_intervention_s"]
                cells.append(f"{'none' if f is None else f'{f:.1f}'} / {m[0]['interventions']}")
            else:
                cells.append("")
        meta = rs[0]
        out.append(f"| {model} | {meta.get('parameters', '')} | {meta.get('epochs_trained', '')} | "
                   f"{meta.get('train_min', '')} | {_median(first):.1f} | {_median([r['autonomy_pct'] for r in rs]):.1f} | "
                   f"{_median([r['interventions_per_min'] for r in rs]):.1f} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="training recordings")
    ap.add_argument("--eval-data", nargs="+", required=True, help="held-out recordings for the closed loop")
    ap.add_argument("--archs", nargs="+", default=DEFAULT_ARCHS)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--time-limit-min", type=float, default=2.0)
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rows-every", type=int, default=1, help="train on every N-th row (passed to models.training.train)")
    ap.add_argument("--reuse", action="store_true", help="reuse checkpoints already in the checkpoint folder")
    ap.add_argument("--ckpt-dir", default=None)
    ap.add_argument("--out", default="benchmarks/results/table2_real")
    args = ap.parse_args()
    args.train_extra = ["--rows-every", str(args.rows_every)]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out)
    ckpt_dir = Path(args.ckpt_dir or ROOT / "data" / f"{out.name}_ckpt")
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    first = True
    for arch in args.archs:
        ckpt = ckpt_dir / f"{arch}.pt"
        train_s = None
        if not (args.reuse and ckpt.exists()):
            train_s = train(arch, args.data, ckpt, args)
            log.info("trained %s in %.0f s", arch, train_s)
        import torch
        meta = torch.load(ckpt, map_location="cpu", weights_only=True)
        epochs_trained = len(meta.get("provenance", {}).get("history", []))
        params = sum(p.numel() for p in create_model(arch).parameters())
        t0 = time.monotonic()
        results = evaluate_closed_loop([ckpt], args.eval_data, baselines=("zero", "bias") if first else (),
                                       threads=1)
        log.info("closed loop for %s in %.0f s", arch, time.monotonic() - t0)
        first = False
        for r in results:
            name = r["checkpoint"] if r["checkpoint"] in ("zero", "bias") else arch
            rows.append({**r, "model": name, "parameters": "" if name in ("zero", "bias") else f"{params:,}",
                         "epochs_trained": "" if name in ("zero", "bias") else epochs_trained,
                         "train_min": "" if train_s is None or name in ("zero", "bias") else round(train_s / 60, 1)})
        cfg = {"data": args.data, "eval_data": args.eval_data, "epochs": args.epochs, "rows_every": args.rows_every,
               "time_limit_min": args.time_limit_min, "train_seed": args.train_seed, "threads": args.threads}
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps({"config": cfg, "rows": rows}, indent=2, allow_nan=False) + "\n")
        out.with_suffix(".md").write_text(markdown(rows, cfg))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
