"""A checkpoint's steering changed after the model, and the loop's view limit changed, on the road judges.

Variants of one checkpoint in the closed loop of benchmarks/heldout_drivers.py --road-judges
--side-views (10 mph, road truth cached by it under --road-dir):
- `plain`: the checkpoint as the server drives it;
- `scale:K`: its steering times K (clamped to +-1): does a weaker or stronger output drive better?
- `mirror`: the mean of its steering on the view and minus its steering on the mirrored view;
- `ema:A`: its steering through a first-order low-pass, out = A * previous out + (1 - A) * steering,
  restarted at each recording (does frame-to-frame noise in its output take it off the road?);
- `ensemble:CKPT`: the mean of its steering and another checkpoint's on the same view (are the
  models' errors their own, which averaging two of them halves, or shared?);
- `view-limit:M`: plain, with the loop resetting the car where its camera is more than M metres
  from a recorded camera (default 2): are the wheels over the edge made by far warps?
Interventions on the road-centre judge per minute (the epoch-selection number) and per km,
departures and wheels over the edge per km. docs/closedloop.md, "The servo without the driver's
feed-forward".

    .venv/bin/python benchmarks/steering_variants.py --checkpoint checkpoints/laksnet.pt --data REC ... \
        --road-dir data/road_truth_heldout_net3 --max-rows 600 --variants plain,scale:0.75,scale:1.5,mirror,view-limit:1 \
        --out benchmarks/results/steering_variants_heldout_first600
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from models.evaluation.closedloop import ClosedLoop, LoopConfig, pilot_policy  # noqa: E402


class LowPass:
    """A policy's steering through out_k = a * out_(k-1) + (1 - a) * steering_k; reset() forgets."""

    def __init__(self, base, a: float):
        if not 0.0 <= a < 1.0:
            raise SystemExit(f"ema:A needs 0 <= A < 1, got {a}")
        self.base, self.a, self.out = base, a, None

    def reset(self) -> None:
        self.out = None

    def __call__(self, view, row) -> float:
        steering = float(self.base(view, row))
        self.out = steering if self.out is None else self.a * self.out + (1.0 - self.a) * steering
        return self.out


def variant(name: str, base, cfg: LoopConfig):
    """(policy, loop config) of a variant name (see the module docstring). A policy with a reset()
    keeps state; run() resets it before each drive."""
    kind, _, arg = name.partition(":")
    if kind == "plain":
        return base, cfg
    if kind == "scale":
        k = float(arg)
        return (lambda view, row: float(np.clip(k * base(view, row), -1.0, 1.0))), cfg
    if kind == "mirror":
        return (lambda view, row: 0.5 * (base(view, row) - base(np.ascontiguousarray(view[:, ::-1]), row))), cfg
    if kind == "ema":
        return LowPass(base, float(arg)), cfg
    if kind == "ensemble":
        from models.core.pilot import Pilot
        other = pilot_policy(Pilot(arg, device="cpu", threads=1))
        return (lambda view, row: 0.5 * (base(view, row) + other(view, row))), cfg
    if kind == "view-limit":
        return base, dataclasses.replace(cfg, view_limit_m=float(arg))
    raise SystemExit(f"unknown variant {name!r}: plain, scale:K, mirror, ema:A, ensemble:CKPT or view-limit:M")


def run(checkpoint: str, variants: list[str], recordings: list[Path], road_dir: Path,
        max_rows: int | None) -> list[dict]:
    from models.core.pilot import Pilot

    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    base = pilot_policy(Pilot(checkpoint, device="cpu", threads=1))
    truths = [cached_loop_truth(rec, road_dir, cfg) for rec in recordings]
    out = []
    for name in variants:
        policy, vcfg = variant(name, base, cfg)
        loop = ClosedLoop(config=vcfg)
        reset = getattr(policy, "reset", lambda: None)
        for rec, (ref, truth) in zip(recordings, truths):
            reset()
            centre = loop.drive(policy, ref, name, views=True, judge="road_centre", road=truth)
            reset()
            dep = loop.drive(policy, ref, name, views=True, judge="road_departure", road=truth)
            out.append({"variant": name, "recording": rec.name, "distance_km": dep.distance_km,
                        "minutes": centre.elapsed_s / 60, "road_centre": centre.interventions,
                        "departures": dep.interventions,
                        "over_the_edge": dep.rule_interventions,
                        "road_unknown": dep.fallback_interventions})
    return out


def table(rows: list[dict]) -> str:
    out = ["| variant | road centre per min | road centre per km | departures per km | a wheel over the edge per km | "
           "the driver's 1 m rule where the road is unknown per km |", "| --- | --- | --- | --- | --- | --- |"]
    for name in dict.fromkeys(r["variant"] for r in rows):
        sel = [r for r in rows if r["variant"] == name]
        km, minutes = sum(r["distance_km"] for r in sel), sum(r["minutes"] for r in sel)
        total = {k: sum(r.get(k, 0) for r in sel) for k in ("road_centre", "departures", "over_the_edge", "road_unknown")}
        out.append(f"| {name} | {total['road_centre'] / minutes:.2f} | {total['road_centre'] / km:.1f} | "
                   f"{total['departures'] / km:.1f} | {total['over_the_edge'] / km:.1f} | {total['road_unknown'] / km:.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--variants", default="plain,scale:0.75,scale:1.5,mirror,view-limit:1")
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    rows = run(args.checkpoint, args.variants.split(","), [Path(d) for d in args.data], Path(args.road_dir),
               args.max_rows)
    text = table(rows)
    md = (
        f"{args.checkpoint} with its steering changed after the model (benchmarks/steering_variants.py), 10 mph, "
        f"views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n{text}\n")
    return report(args.out, rows, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
