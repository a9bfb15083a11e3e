"""What stronger feedback would buy: the closed loop linearized on a checkpoint's own numbers.

    .venv/bin/python benchmarks/feedback_whatif.py CKPT --data REC [REC ...] \
        [--scales 1 2 4] [--out benchmarks/results/feedback_whatif]

A model's steering at a pose (offset, heading error) is split into its feedforward (what it
steers on the recorded, unwarped view) and its feedback, measured by models.evaluation.feedback as a
per-metre and a per-radian gain. The linearized policy

    steering = feedforward(frame) - k * (offset_gain * offset + heading_gain * heading)

is driven through the same closed loop (models.evaluation.closedloop, no view synthesized: the policy
reads the loop's pose). With k = 1 it should need about as many interventions as the model
itself (the check that the split explains the model); larger k tell what a model with the same
feedforward and k times the feedback would do, and the labels' gains what one that learned its
viewpoint labels exactly would do. The human's steering, smoothed over 11 rows, with the same
gains is the feedforward a perfect imitator would have. Writes OUT.json and OUT.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.evaluation.closedloop import ClosedLoop, pilot_policy, prepare_reference  # noqa: E402
from models.training.dataset import smooth_steering  # noqa: E402
from models.evaluation.feedback import label_gains, measure_gains, trained_return_distance_m  # noqa: E402
from models.core.pilot import Pilot  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402
from models.core.vehicle import clamp_steering  # noqa: E402


def linear_policy(loop: ClosedLoop, feed: np.ndarray, index: dict, offset_gain: float, heading_gain: float):
    def policy(view, row) -> float:
        offset, heading = loop.pose
        return clamp_steering(float(feed[index[id(row)]]) - offset_gain * offset - heading_gain * heading)
    return policy


def whatif(ckpt: str, recordings: list[str], scales: list[float], every: int = 10) -> list[dict]:
    pilot = Pilot(ckpt, device="cpu", threads=1)
    loop = ClosedLoop()
    lab_off, lab_head = label_gains(trained_return_distance_m(pilot))
    rows = []
    for rec in recordings:
        ref = prepare_reference(rec)
        frames = [read_image(r.center) for r in ref.rows]
        off, head = measure_gains(pilot.predict_frame, frames[::every])
        g_off, g_head = float(np.median(off)), float(np.median(head))
        feed = np.array([pilot.predict_frame(f) for f in frames])
        human = smooth_steering([r.steering for r in ref.rows], 11)
        index = {id(r): k for k, r in enumerate(ref.rows)}
        model = loop.drive(pilot_policy(pilot), ref, "model", frames=frames)
        base = {"recording": ref.name, "elapsed_s": round(model.elapsed_s, 1)}
        rows.append({**base, "policy": "model itself", "offset_gain_per_m": g_off, "heading_gain_per_rad": g_head,
                     "interventions_per_min": model.interventions_per_min,
                     "first_intervention_s": model.first_intervention_s})
        cases = [(f"model feedforward, {k:g} x its gains", feed, k * g_off, k * g_head) for k in scales]
        cases += [("model feedforward, the labels' gains", feed, lab_off, lab_head),
                  ("human (smoothed 11), the model's gains", human, g_off, g_head),
                  ("human (smoothed 11), the labels' gains", human, lab_off, lab_head)]
        for label, f, go, gh in cases:
            r = loop.drive(linear_policy(loop, f, index, go, gh), ref, label, views=False)
            rows.append({**base, "policy": label, "offset_gain_per_m": go, "heading_gain_per_rad": gh,
                         "interventions_per_min": r.interventions_per_min, "first_intervention_s": r.first_intervention_s})
        print(f"{ref.name}: done", file=sys.stderr)
    return rows


def markdown(ckpt: str, rows: list[dict]) -> str:
    out = [f"Closed loop linearized on `{Path(ckpt).name}`'s feedforward and feedback gains "
           "(benchmarks/feedback_whatif.py).", "",
           "| recording | policy | offset gain /m | heading gain /rad | interventions per min | first intervention s |",
           "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        first = "none" if r["first_intervention_s"] is None else f"{r['first_intervention_s']:.1f}"
        out.append(f"| {r['recording']} | {r['policy']} | {r['offset_gain_per_m']:.3f} | {r['heading_gain_per_rad']:.2f} | "
                   f"{r['interventions_per_min']:.1f} | {first} |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--scales", nargs="+", type=float, default=[1.0, 2.0, 4.0])
    ap.add_argument("--out", default="benchmarks/results/feedback_whatif")
    args = ap.parse_args()
    rows = whatif(args.checkpoint, args.data, args.scales)
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps({"checkpoint": args.checkpoint, "rows": rows}, indent=2,
                                                   allow_nan=False) + "\n")
    out.with_suffix(".md").write_text(markdown(args.checkpoint, rows))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
