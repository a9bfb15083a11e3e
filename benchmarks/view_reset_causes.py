"""What the road-centre judge's interventions are, and whose heading a heading reset follows.

Reads a `models.closedloop ... --trace-interventions --json OUT` file and the road truth it was
judged on (one `python -m models.road ... --json` file per recording, named after it, in
--road-dir), and counts per policy and recording the road-centre judge's interventions by kind:
- `rule`: the car's centre more than 1 m from the road centre, the road known;
- `fallback`: the driver's 1 m rule where the road was unknown (not with `--unknown-road unjudged`);
- `view`: the view could not follow the car, split into heading resets (the car yawed more than
  the heading limit from the recorded camera) and offset resets (its camera too far from every
  recorded camera), and those where the road was unknown.
For the heading resets where the road was known it gives the car's heading from the road's
direction and the recorded driver's, and how often the driver was the more yawed of the two:
a reset where the car was aligned with the road and the driver was not is the loop unable to
show a road-following car's view, not the car leaving the road.

    .venv/bin/python benchmarks/view_reset_causes.py RESULT.json --road-dir data/road_truth_heldout_rig10 \
        --out benchmarks/results/road_centred_views_2026-12-24/view_reset_causes_heading030
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.evaluation.road import read_json  # noqa: E402

JUDGE = "road_centre"
KINDS = ("rule", "fallback", "view")


def is_heading_reset(event: dict, heading_limit_rad: float) -> bool:
    """A traced view reset passed the heading limit (not the offset one): the loop's own `view_limit`
    where the trace has it; traces made before that field, by the traced heading (rounded to 3
    decimals, so within 1e-3 of the limit counts)."""
    if "view_limit" in event:
        return event["view_limit"] == "heading"
    return abs(event["car_heading_rad"]) > heading_limit_rad - 1e-3


def causes(results: list[dict], road_dir: Path, heading_limit_rad: float, skip=("zero",)) -> list[dict]:
    """One row per policy and recording of `results` (closedloop's --json list, with traces)."""
    truths: dict[str, list[dict]] = {}
    rows = []
    for r in results:
        if r["checkpoint"] in skip:
            continue
        judge = r["judges"].get(JUDGE)
        traced = isinstance(r.get("run"), dict) and r["run"].get("trace_interventions")
        if judge is None or not (traced or "intervention_events" in judge):
            raise ValueError(f"{r['checkpoint']} on {r['recording']}: no traced {JUDGE} interventions "
                             "(run models.closedloop with --trace-interventions)")
        events = judge.get("intervention_events") or []         # a traced run leaves an empty list out
        kinds = Counter(e["kind"] for e in events)
        views = [e for e in events if e["kind"] == "view"]
        heading = [e for e in views if is_heading_reset(e, heading_limit_rad)]
        if r["recording"] not in truths:
            truths[r["recording"]] = read_json(road_dir / f"{r['recording']}.json")
        truth = truths[r["recording"]]
        pairs = []                                      # (|car from the road|, |driver from the road|) rad
        for e in heading:
            road_heading = truth[e["frame"]].get("heading_rad")
            if e["car_road_offset_m"] is None or road_heading is None:
                continue                                # the road unknown at the reset
            pairs.append((abs(road_heading + e["car_heading_rad"]), abs(road_heading)))
        a = np.array(pairs) if pairs else np.zeros((0, 2))
        rows.append({
            "policy": Path(r["checkpoint"]).name, "recording": r["recording"],
            "km": r["distance_km"], "interventions": len(events), **{k: kinds.get(k, 0) for k in KINDS},
            "view_heading": len(heading), "view_offset": len(views) - len(heading),
            "view_road_unknown": sum(1 for e in views if e["car_road_offset_m"] is None),
            "heading_resets_with_truth": len(a),
            "car_from_road_median_rad": round(float(np.median(a[:, 0])), 3) if len(a) else None,
            "driver_from_road_median_rad": round(float(np.median(a[:, 1])), 3) if len(a) else None,
            "driver_more_yawed": int((a[:, 1] > a[:, 0]).sum()),
        })
    return rows


def table(rows: list[dict]) -> str:
    out = ["| policy | recording | km | road-centre interventions | the rule itself | driver's rule, road unknown | "
           "view: heading / offset (road unknown) | heading resets with truth: car / driver from the road, median rad "
           "| the driver more yawed |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        med = ("n/a" if r["car_from_road_median_rad"] is None else
               f"{r['car_from_road_median_rad']:.2f} / {r['driver_from_road_median_rad']:.2f}")
        out.append(f"| {r['policy']} | {r['recording']} | {r['km']:.2f} | {r['interventions']} | {r['rule']} | "
                   f"{r['fallback']} | {r['view_heading']} / {r['view_offset']} ({r['view_road_unknown']}) | {med} | "
                   f"{r['driver_more_yawed']} of {r['heading_resets_with_truth']} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("result", help="models.closedloop --json file, run with --trace-interventions")
    p.add_argument("--road-dir", required=True, help="the road truth it was judged on, RECORDING.json each")
    p.add_argument("--heading-limit-rad", type=float, default=None,
                   help="the run's heading limit (default: the one its options recorded)")
    p.add_argument("--out", help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    data = json.loads(Path(args.result).read_text())
    limit = args.heading_limit_rad
    if limit is None:
        limit = next((r["run"].get("heading_limit_rad") for r in data if isinstance(r.get("run"), dict)), None)
        if limit is None:
            p.error(f"{args.result} does not record its heading limit: give --heading-limit-rad")
    rows = causes(data, Path(args.road_dir), float(limit))
    text = (f"Road-centre interventions by kind, heading limit {limit:g} rad (`{args.result}`, truth "
            f"`{args.road_dir}`):\n\n{table(rows)}\n")
    print(text)
    if args.out:
        Path(f"{args.out}.md").write_text(text)
        Path(f"{args.out}.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
