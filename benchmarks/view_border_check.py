"""How much of a yawed view's steering is made up: the closed loop's heading limit, measured.

    .venv/bin/python benchmarks/view_border_check.py --checkpoint NAME=CKPT ... --data REC ... \
        [--every 10] [--yaws-rad 0.1,0.2,0.3] [--out benchmarks/results/view_border_check]

The road judges reset the car where its heading is more than `--heading-limit-rad` (0.2) from the
recorded camera's: docs/closedloop.md calls the view beyond it "too invented". A view yawed by psi
is a pure rotation of the recorded camera, exact for the whole scene (no parallax), except for the
columns on one side that come from outside the recorded picture (f tan psi of them: 29 px of 320
at 0.2 rad, 43 at 0.3), which the warp fills by repeating the frame's edge column. So the question
is how much a policy's steering depends on those columns. For every `--every`-th centre frame of
each recording and each checkpoint:
- `yaw`: the steering on the view yawed by psi (the loop's warp, models.evaluation.camera) minus
  the steering on the frame: what the policy must answer to a heading error;
- `border`: the steering on the frame itself, with the same columns on the same side replaced by
  its edge column repeated (no yaw; the warp repeats the edge too, taken from nearby rows) minus
  the steering on the frame: what the made-up columns alone do;
- `black`: the same with those columns black, all their content gone: a bound on what any fill
  could do.
Median and 90th percentile of |border| and |black|, beside the median |yaw| and the share of
frames whose |border| is under a tenth of their |yaw|. Where the border's effect stays small next
to the yaw's, the view still shows the policy what it needs at that heading.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from models.core.preprocess import read_image  # noqa: E402
from models.core.vehicle import FRAME_WIDTH  # noqa: E402
from models.evaluation.camera import UNITY_CAMERA, ViewSynthesizer  # noqa: E402
from models.recordings.drivelog import read_recording  # noqa: E402

YAWS_RAD = (0.1, 0.2, 0.3)


def invented_columns(yaw_rad: float, focal_px: float = UNITY_CAMERA.focal_px) -> int:
    """How many columns of a view yawed by yaw_rad come from outside the recorded picture."""
    return int(math.ceil(focal_px * math.tan(abs(yaw_rad))))


def invented_side(synth: ViewSynthesizer, yaw_rad: float) -> str:
    """'right' or 'left': the side of the view yawed by yaw_rad that the warp fills from outside
    the frame (found on a horizontal ramp: there the warped view repeats the frame's edge value)."""
    ramp = np.broadcast_to(np.linspace(0, 255, FRAME_WIDTH).astype(np.uint8)[None, :, None],
                           (160, FRAME_WIDTH, 3)).copy()
    out = synth.warp(ramp, yaw_rad=yaw_rad)
    row = out[synth.road_rows[0] + 5, :, 0].astype(int)
    right = int(np.argmax(row[::-1] < 254)) if (row < 254).any() else len(row)   # trailing columns at the edge value
    left = int(np.argmax(row > 1)) if (row > 1).any() else len(row)
    return "right" if right > left else "left"


def with_border(rgb: np.ndarray, columns: int, side: str, black: bool = False) -> np.ndarray:
    """The frame with `columns` columns on `side` replaced by its edge column on that side repeated
    (black: by black)."""
    out = rgb.copy()
    if columns <= 0:
        return out
    cols = slice(FRAME_WIDTH - columns, FRAME_WIDTH) if side == "right" else slice(0, columns)
    edge = slice(FRAME_WIDTH - 1, FRAME_WIDTH) if side == "right" else slice(0, 1)
    out[:, cols] = 0 if black else rgb[:, edge]
    return out


def measure(pilots: dict, recordings: list[str], every: int, yaws: tuple[float, ...]) -> list[dict]:
    synth = ViewSynthesizer(UNITY_CAMERA)
    sides = {y: invented_side(synth, y) for y in yaws}
    rows = []
    for rec in recordings:
        for row in read_recording(rec).rows[::every]:
            rgb = read_image(row.center)
            for name, pilot in pilots.items():
                base = pilot.predict_frame(rgb)
                for y in yaws:
                    yawed = pilot.predict_frame(synth.warp(rgb, yaw_rad=y).copy())
                    border = pilot.predict_frame(with_border(rgb, invented_columns(y), sides[y]))
                    black = pilot.predict_frame(with_border(rgb, invented_columns(y), sides[y], black=True))
                    rows.append({"checkpoint": name, "recording": Path(rec).name, "image": Path(row.center).name,
                                 "yaw_rad": y, "columns": invented_columns(y), "side": sides[y],
                                 "steering": base, "yaw_response": yawed - base, "border_effect": border - base,
                                 "black_effect": black - base})
    return rows


def summary(rows: list[dict]) -> list[dict]:
    out = []
    for name in dict.fromkeys(r["checkpoint"] for r in rows):
        for y in dict.fromkeys(r["yaw_rad"] for r in rows):
            sel = [r for r in rows if r["checkpoint"] == name and r["yaw_rad"] == y]
            yaw = np.abs([r["yaw_response"] for r in sel])
            border = np.abs([r["border_effect"] for r in sel])
            black = np.abs([r["black_effect"] for r in sel])
            out.append({"checkpoint": name, "yaw_rad": y, "columns": sel[0]["columns"], "frames": len(sel),
                        "yaw_median": float(np.median(yaw)), "border_median": float(np.median(border)),
                        "border_p90": float(np.percentile(border, 90)),
                        "border_mean_signed": float(np.mean([r["border_effect"] for r in sel])),
                        "black_median": float(np.median(black)), "black_p90": float(np.percentile(black, 90)),
                        "share_border_under_tenth_of_yaw": float(np.mean(border < 0.1 * yaw))})
    return out


def table(summ: list[dict]) -> str:
    out = ["| checkpoint | yaw rad | made-up columns | frames | median \\|yaw response\\| | median / p90 \\|border alone\\| "
           "| border alone, mean signed | frames whose border effect is under a tenth of the yaw's "
           "| median / p90 \\|those columns black\\| |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in summ:
        out.append(f"| {s['checkpoint']} | {s['yaw_rad']:g} | {s['columns']} | {s['frames']} | {s['yaw_median']:.3f} | "
                   f"{s['border_median']:.4f} / {s['border_p90']:.4f} | {s['border_mean_signed']:+.4f} | "
                   f"{100 * s['share_border_under_tenth_of_yaw']:.0f} % | {s['black_median']:.4f} / {s['black_p90']:.4f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", required=True, metavar="NAME=CKPT")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--every", type=int, default=10, help="every N-th row of each recording (default 10)")
    p.add_argument("--yaws-rad", default=",".join(f"{y:g}" for y in YAWS_RAD))
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    from models.core.pilot import Pilot

    pilots = {}
    for item in args.checkpoint:
        name, sep, path = item.partition("=")
        if not sep:
            name, path = Path(item).name, item
        pilots[name] = Pilot(path, device="cpu", threads=1)
    yaws = tuple(float(y) for y in args.yaws_rad.split(","))
    t0 = time.perf_counter()
    rows = measure(pilots, args.data, args.every, yaws)
    summ = summary(rows)
    text = table(summ)
    md = (f"The steering a yawed view's made-up columns cause (benchmarks/view_border_check.py), every "
          f"{args.every}th centre frame of {', '.join(Path(d).name for d in args.data)}; steering units "
          f"(1 = 25 degrees):\n\n{text}\n\n{time.perf_counter() - t0:.0f} s; command: "
          f"`benchmarks/view_border_check.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n")
    # the summary only: the per-frame rows of a whole recording run to megabytes
    return report(args.out, {"summary": summ, "frames": len(rows) // max(1, len(pilots) * len(yaws)),
                             "yaws_rad": yaws, "every": args.every, "data": args.data}, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
