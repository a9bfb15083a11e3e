"""How far each public recording's driver wanders from the road's centre line (models.evaluation.road).

    .venv/bin/python benchmarks/driver_wander.py [--block 30 --blocks 10] [--out benchmarks/results/driver_wander] [REC ...]

Per recording, over BLOCKS runs of BLOCK consecutive rows spread over it (the centre camera,
the time-filtered estimate of models.evaluation.road): coverage (share of rows with a known offset), the
mean and standard deviation of the offset from the road's centre line (m, + right), and the
shares of known rows more than 0.5 m and 1 m off the centre. The estimator's own error
(benchmarks/road_validation.py: a median of about 0.1 m, a 90th percentile of 0.5-0.7 m on
held-out recordings) widens the spread a little.
Writes OUT.json and OUT.md; default: every recording under data/public/ and data/udacity/.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import blocks, run_recordings, track_of  # noqa: E402
from models.evaluation import road  # noqa: E402
from models.recordings.data import PUBLIC_SOURCES  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402


def wander(rec: str, block: int, count: int, estimator: dict) -> dict:
    """The driver's offset from the road centre over `count` blocks of `block` rows, read by
    `estimator` (road.estimate_rows' keywords: which estimator, the RoadNet, the time filter)."""
    runs = blocks(read_recording(rec).rows, block, count)
    offs = []
    rows = 0
    for run in runs:
        rows += len(run)
        offs += [p.offset_m for p in road.estimate_rows(run, "center", **estimator) if p.known]
    o = np.asarray(offs)
    src = {s.name: s for s in PUBLIC_SOURCES}.get(Path(rec).name)
    out = {"recording": Path(rec).name, "track": track_of(rec), "input": src.input if src else "",
           "role": src.role if src else "held out (data/udacity)", "rows": rows,
           "coverage_pct": round(100.0 * len(o) / max(1, rows), 1)}
    if len(o):
        out.update(mean_offset_m=round(float(o.mean()), 2), std_offset_m=round(float(o.std()), 2),
                   over_0_5_m_pct=round(100.0 * float(np.mean(np.abs(o) > 0.5)), 1),
                   over_1_m_pct=round(100.0 * float(np.mean(np.abs(o) > 1.0)), 1))
    return out


def markdown(res: dict) -> str:
    out = ["| recording | track | driver input | role | rows | coverage % | mean offset m | std m | > 0.5 m % | > 1 m % |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["recordings"]:
        if "std_offset_m" not in r:
            out.append(f"| {r['recording']} | {r['track']} | {r['input']} | {r['role']} | {r['rows']} | 0 | n/a | n/a | n/a | n/a |")
            continue
        out.append(f"| {r['recording']} | {r['track']} | {r['input']} | {r['role']} | {r['rows']} | {r['coverage_pct']:.0f} | "
                   f"{r['mean_offset_m']:+.2f} | {r['std_offset_m']:.2f} | {r['over_0_5_m_pct']:.0f} | {r['over_1_m_pct']:.0f} |")
    out.append("")
    out.append(f"{res['blocks']} blocks of {res['block']} consecutive rows per recording; {res['seconds']:.0f} s; "
               f"command: `{res['command']}`")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="*", metavar="REC")
    ap.add_argument("--block", type=int, default=30)
    ap.add_argument("--blocks", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results/driver_wander")
    road.add_estimator_args(ap)
    args = ap.parse_args()
    estimator = road.estimate_keywords_from_args(args)
    recs = args.recordings or sorted(str(p.relative_to(ROOT)) for p in (ROOT / "data" / "public").glob("[0-9]*") if p.is_dir())
    if not args.recordings:
        recs += [f"data/udacity/{n}" for n in ("lake_a", "jungle_a_1200", "lake_w_150") if (ROOT / "data/udacity" / n).is_dir()]
    if not recs:
        print("driver_wander: no recordings (give REC or put them under data/)", file=sys.stderr)
        return 2
    res = {"estimator": args.estimator, "block": args.block, "blocks": args.blocks,
           "command": "benchmarks/driver_wander.py " + " ".join(sys.argv[1:])}
    run_recordings(res, recs, lambda rec: wander(rec, args.block, args.blocks, estimator), ROOT / args.out, markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
