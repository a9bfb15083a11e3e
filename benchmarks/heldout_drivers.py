"""Shipped checkpoints on drivers never trained on: offline and closed-loop numbers per recording.

    .venv/bin/python benchmarks/heldout_drivers.py --checkpoint "laksnet (new)=checkpoints/laksnet.pt" \
        "laksnet (previous)=OLD.pt" ... --data REC [REC ...] [--out benchmarks/results/heldout_drivers]

For every checkpoint and recording: MSE against the recorded steering and its ratio to the
zero predictor's, correlation with the recorded and with the smoothed human steering
(models.evaluate), and the real-frame closed loop (models.closedloop): interventions, per minute,
DAVE-2 autonomy, time to the first intervention, and the feedback gains (models.feedback); the
zero-steering baseline beside them.
Writes OUT.json and OUT.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.recipes_real import score_checkpoint  # noqa: E402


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", nargs="+", required=True, metavar="LABEL=PATH")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--out", default="benchmarks/results/heldout_drivers")
    ap.add_argument("--add", action="store_true",
                    help="keep the rows already in OUT.json (other checkpoints, scored before) and add these")
    args = ap.parse_args()
    out = Path(args.out)
    rows: list[dict] = json.loads(out.with_suffix(".json").read_text()) if args.add else []
    have_zero = any(r["label"] == "zero" for r in rows)
    for i, item in enumerate(args.checkpoint):
        label, _, path = item.rpartition("=")
        label = label or path
        rows = [r for r in rows if r["label"] != label]           # a label scored again replaces its rows
        for r in score_checkpoint(path, args.data, baselines=("zero",) if i == 0 and not have_zero else ()):
            rows.append({**r, "label": "zero" if r["checkpoint"] == "zero" else label})
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2, allow_nan=False) + "\n")
    out.with_suffix(".md").write_text(markdown(rows))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
