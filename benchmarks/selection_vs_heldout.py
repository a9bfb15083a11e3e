"""Does the selection drivers' score pick what drives best on the held-out drivers?

    .venv/bin/python benchmarks/selection_vs_heldout.py --selection SEL.json [SEL.json ...] \
        --heldout HELD.json [HELD.json ...] [--out benchmarks/results/selection_vs_heldout]

SEL.json and HELD.json are models.closedloop --json files (road judges, 10 mph) of the same
checkpoints: SEL on the selection drivers (the loop models.train --loop-data drives), HELD on the
held-out drivers. Per checkpoint, side by side: the selection score of record (road-centre
interventions per minute, every intervention counted), the same judge's rule itself (the
interventions where the road was known and the view followed: models.evaluation.closedloop.rule_count)
per km, and the held-out numbers per track: road-centre interventions per km, the rule itself per
km, and a wheel over a known edge per km. Then Spearman's rank correlation of each selection score
with each held-out score over the checkpoints: how well the selection drivers order them.
Writes OUT.md and OUT.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import write_results  # noqa: E402
from models.evaluation.closedloop import rule_count  # noqa: E402
from models.recordings.data import track_of_recording  # noqa: E402

TRACKS = ("lake", "jungle")
HELD_SCORES = [(t, k) for t in TRACKS for k in ("all_per_km", "rule_per_km", "edge_per_km")]


def _rows(paths: list[str]) -> list[dict]:
    rows = []
    for p in paths:
        data = json.loads(Path(p).read_text())
        rows += [r for r in (data if isinstance(data, list) else data["rows"]) if r.get("checkpoint")]
    return rows


def _by_checkpoint(rows: list[dict]) -> dict[str, list[dict]]:
    """Results per checkpoint path (two files of one name in different folders stay apart)."""
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["checkpoint"], []).append(r)
    return out


def selection_scores(rows: list[dict]) -> dict:
    """The selection loop's two scores over all its recordings (as models.train sums them), and the
    same per track."""
    n = sum(r["judges"]["road_centre"]["interventions"] for r in rows)
    rule = sum(rule_count(r["judges"]["road_centre"]) for r in rows)
    minutes = sum(r["elapsed_s"] for r in rows) / 60.0
    km = sum(r["distance_km"] for r in rows)
    return {"all_per_min": n / minutes, "rule_per_km": rule / km, "km": km, **track_scores(rows)}


def track_scores(rows: list[dict]) -> dict:
    """Per track: road-centre per km (all), its rule itself per km, a wheel over a known edge per km."""
    out = {}
    for track in TRACKS:
        rs = [r for r in rows if track_of_recording(r["recording"]) == track]
        km = sum(r["distance_km"] for r in rs)
        if not km:
            continue
        out[track] = {"km": km,
                      "all_per_km": sum(r["judges"]["road_centre"]["interventions"] for r in rs) / km,
                      "rule_per_km": sum(rule_count(r["judges"]["road_centre"]) for r in rs) / km,
                      "edge_per_km": sum(rule_count(r["judges"]["road_departure"]) for r in rs) / km}
    return out


def spearman(a: list[float], b: list[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    def ranks(x):
        x = np.asarray(x, dtype=float)
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):                      # ties share their mean rank
            r[x == v] = r[x == v].mean()
        return r
    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _selection_keys(table: list[dict]) -> list[tuple]:
    """The selection scores to correlate: the two of all recordings, then each track's all and rule."""
    keys = [(None, "all_per_min"), (None, "rule_per_km")]
    return keys + [(t, k) for t in TRACKS for k in ("all_per_km", "rule_per_km")
                   if all(t in row["selection"] for row in table)]


def _value(scores: dict, key: tuple) -> float | None:
    track, name = key
    part = scores if track is None else scores.get(track)
    return None if part is None else part[name]


def _name(key: tuple) -> str:
    return key[1] if key[0] is None else f"{key[0]} {key[1]}"


def compare(sel_rows: list[dict], held_rows: list[dict]) -> dict:
    sel, held = _by_checkpoint(sel_rows), _by_checkpoint(held_rows)
    names = [n for n in sel if n in held]
    missing = sorted(set(sel) ^ set(held))
    table = [{"checkpoint": Path(n).name, "path": n, "selection": selection_scores(sel[n]),
              "heldout": track_scores(held[n])} for n in names]
    corr = {}
    for s_key in _selection_keys(table):
        for h_key in HELD_SCORES:
            pairs = [(_value(t["selection"], s_key), _value(t["heldout"], h_key)) for t in table]
            pairs = [p for p in pairs if p[1] is not None]
            if len(pairs) >= 3:
                corr.setdefault(_name(s_key), {})[_name(h_key)] = spearman(*zip(*pairs))
    return {"checkpoints": table, "spearman": corr, "unmatched": missing}


def markdown(result: dict) -> str:
    out = ["Selection drivers against held-out drivers (benchmarks/selection_vs_heldout.py); road-centre judge, "
           "10 mph. \"Rule\": the judge's own interventions where the road was known and the view followed.", "",
           "| checkpoint | selection: all per min | selection: rule per km | lake: all / rule / edge per km | "
           "jungle: all / rule / edge per km |", "| --- | --- | --- | --- | --- |"]
    for t in sorted(result["checkpoints"], key=lambda t: t["selection"]["all_per_min"]):
        cells = []
        for track in ("lake", "jungle"):
            h = t["heldout"].get(track)
            cells.append("n/a" if h is None else f"{h['all_per_km']:.1f} / {h['rule_per_km']:.1f} / {h['edge_per_km']:.2f}")
        out.append(f"| {t['checkpoint']} | {t['selection']['all_per_min']:.2f} | {t['selection']['rule_per_km']:.2f} | "
                   f"{cells[0]} | {cells[1]} |")
    heads = [_name(k) for k in HELD_SCORES]
    out += ["", f"Spearman's rank correlation over the {len(result['checkpoints'])} checkpoints of each selection score "
            "(rows) with each held-out score (columns); +1: it orders them as the held-out score does:", "",
            "| selection score | " + " | ".join(f"held out: {h}" for h in heads) + " |",
            "| --- |" + " --- |" * len(heads)]
    for s_name, row in result["spearman"].items():
        out.append(f"| {s_name} | " + " | ".join("n/a" if h not in row or row[h] != row[h] else f"{row[h]:+.2f}"
                                                 for h in heads) + " |")
    if result["unmatched"]:
        out += ["", "In one file only (left out): " + ", ".join(result["unmatched"])]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--selection", nargs="+", required=True, help="models.closedloop --json files, selection drivers")
    ap.add_argument("--heldout", nargs="+", required=True, help="models.closedloop --json files, held-out drivers")
    ap.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = ap.parse_args(argv)
    try:
        result = compare(_rows(args.selection), _rows(args.heldout))
    except (OSError, json.JSONDecodeError, KeyError) as exc:
        print(f"selection_vs_heldout: cannot read the results: {exc}", file=sys.stderr)
        return 2
    if not result["checkpoints"]:
        print("selection_vs_heldout: no checkpoint is in both the selection and the held-out files", file=sys.stderr)
        return 2
    text = markdown(result)
    if args.out:
        write_results(Path(args.out), result, text)      # prints the table too
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
