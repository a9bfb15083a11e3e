"""How strongly a checkpoint steers back: its feedback gains on offset and heading error.

    python -m models.feedback CKPT [CKPT ...] --data REC [REC ...] [--json OUT] [--every 10]
        [--probe-lateral-m 0.5 --probe-yaw-rad 0.05]

A model keeps the car on the road only if it steers back when it is off the path: further
left the more it sits to the right (offset gain, steering units per metre) and the more it is
yawed to the right (heading gain, steering units per radian). The closed loop
(models.evaluation.closedloop) tells whether a model drives; this tells why not. On every `every`-th frame
of a recording the center frame is warped (models.evaluation.camera, the same view synthesis as the closed
loop and the training augmentation) to +-lateral_m of offset and +-yaw_rad of heading error,
and the gain is the central difference of the model's steering:

    offset gain  = -(s(+lateral) - s(-lateral)) / (2 lateral_m)      (> 0: steers back)
    heading gain = -(s(+yaw) - s(-yaw)) / (2 yaw_rad)

reported as the median and quartiles over the frames. Beside them, the gains the viewpoint
labels teach (models.core.vehicle.corrective_steering at the training return distance, 10 m by
default: 0.134 per m and 1.34 per rad with the calibrated wheelbase). A model that learned
its labels has the labels' gains; a model with a small fraction of them drifts off like the
zero-steering baseline does, only later.
"""
from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from models.training.augment import AugmentConfig
from models.evaluation.camera import UNITY_CAMERA, UNITY_WHEELBASE_M, ViewSynthesizer
from models.evaluation.cli import report_command
from models.core.preprocess import read_image
from models.recordings.drivelog import read_recording
from models.core.vehicle import corrective_steering

log = logging.getLogger(__name__)

PROBE_LATERAL_M = 0.5      # half the closed loop's 1 m intervention limit
PROBE_YAW_RAD = 0.05       # a quarter of its 0.2 rad limit


@dataclass
class FeedbackGains:
    checkpoint: str
    recording: str
    frames: int
    offset_gain_per_m: float              # median over frames
    offset_gain_q25: float
    offset_gain_q75: float
    heading_gain_per_rad: float
    heading_gain_q25: float
    heading_gain_q75: float
    label_offset_gain_per_m: float        # what the viewpoint labels teach
    label_heading_gain_per_rad: float
    probe_lateral_m: float = PROBE_LATERAL_M
    probe_yaw_rad: float = PROBE_YAW_RAD

    def to_dict(self) -> dict:
        return asdict(self)


def label_gains(return_distance_m: float = AugmentConfig().return_distance_m,
                wheelbase_m: float = UNITY_WHEELBASE_M, lateral_m: float = PROBE_LATERAL_M,
                yaw_rad: float = PROBE_YAW_RAD) -> tuple[float, float]:
    """(offset gain per m, heading gain per rad) of the corrective labels around straight driving,
    by the same central difference as the model's."""
    def slope(lat, yaw, step):
        return -(corrective_steering(0.0, lat, yaw, wheelbase_m, return_distance_m)
                 - corrective_steering(0.0, -lat, -yaw, wheelbase_m, return_distance_m)) / (2 * step)
    return slope(lateral_m, 0.0, lateral_m), slope(0.0, yaw_rad, yaw_rad)


def trained_return_distance_m(pilot) -> float:
    """The return distance a pilot's checkpoint was trained with (provenance), else the default."""
    augment = pilot.checkpoint.provenance.get("augment") or {}
    return float(augment.get("return_distance_m", AugmentConfig().return_distance_m))


def measure_gains(predict, frames, lateral_m: float = PROBE_LATERAL_M, yaw_rad: float = PROBE_YAW_RAD,
                  camera=UNITY_CAMERA) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame offset and heading gains of `predict(rgb) -> steering` on decoded 160x320 frames."""
    synth = ViewSynthesizer(camera)
    offset, heading = [], []
    for rgb in frames:
        s = {}
        for key, lat, yaw in (("+l", lateral_m, 0.0), ("-l", -lateral_m, 0.0), ("+y", 0.0, yaw_rad),
                              ("-y", 0.0, -yaw_rad)):
            s[key] = float(predict(synth.warp(rgb, lateral_m=lat, yaw_rad=yaw)))
        offset.append(-(s["+l"] - s["-l"]) / (2 * lateral_m))
        heading.append(-(s["+y"] - s["-y"]) / (2 * yaw_rad))
    return np.asarray(offset), np.asarray(heading)


def feedback_gains(checkpoints, recordings, every: int = 10, return_distance_m: float | None = None,
                   device: str = "cpu", threads: int | None = None, lateral_m: float = PROBE_LATERAL_M,
                   yaw_rad: float = PROBE_YAW_RAD) -> list[dict]:
    """Gains of every checkpoint on every recording (every `every`-th center frame), probed at
    +-lateral_m and +-yaw_rad (larger probes: does it still steer back far from the path?)."""
    if lateral_m <= 0 or yaw_rad <= 0:
        raise ValueError(f"probe offsets must be positive, got {lateral_m} m and {yaw_rad} rad")
    from models.core.pilot import Pilot

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    pilots = [(str(c), Pilot(c, device=device, threads=threads)) for c in checkpoints]
    results = []
    for rec_dir in recordings:
        rec = read_recording(rec_dir)
        frames = [read_image(r.center) for r in rec.rows[::every]]
        if not frames:
            raise ValueError(f"{rec_dir}: no usable frames")
        for name, pilot in pilots:
            distance = return_distance_m if return_distance_m is not None else trained_return_distance_m(pilot)
            lab_off, lab_head = label_gains(distance, lateral_m=lateral_m, yaw_rad=yaw_rad)
            off, head = measure_gains(pilot.predict_frame, frames, lateral_m, yaw_rad)
            q = lambda a, p: float(np.percentile(a, p))  # noqa: E731
            g = FeedbackGains(name, rec.name, len(frames), q(off, 50), q(off, 25), q(off, 75), q(head, 50),
                              q(head, 25), q(head, 75), lab_off, lab_head, lateral_m, yaw_rad)
            log.info("%s on %s: offset gain %.3f /m (labels %.3f), heading gain %.2f /rad (labels %.2f)",
                     name, rec.name, g.offset_gain_per_m, lab_off, g.heading_gain_per_rad, lab_head)
            results.append(g.to_dict())
    return results


def format_table(results: list[dict]) -> str:
    lines = ["| checkpoint | recording | frames | offset gain /m (q25-q75) | labels /m | heading gain /rad (q25-q75) | labels /rad |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        lines.append(f"| {Path(r['checkpoint']).name} | {r['recording']} | {r['frames']} | "
                     f"{r['offset_gain_per_m']:.3f} ({r['offset_gain_q25']:.3f} to {r['offset_gain_q75']:.3f}) | "
                     f"{r['label_offset_gain_per_m']:.3f} | {r['heading_gain_per_rad']:.2f} "
                     f"({r['heading_gain_q25']:.2f} to {r['heading_gain_q75']:.2f}) | {r['label_heading_gain_per_rad']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.feedback", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--data", nargs="+", required=True, help="recording folders (driving_log.csv + IMG/)")
    p.add_argument("--every", type=int, default=10, help="probe every N-th frame")
    p.add_argument("--return-distance-m", type=float, default=None,
                   help="labels' return distance (default: the checkpoint's training value)")
    p.add_argument("--probe-lateral-m", type=float, default=PROBE_LATERAL_M,
                   help=f"warp the frame +-this far sideways (default {PROBE_LATERAL_M})")
    p.add_argument("--probe-yaw-rad", type=float, default=PROBE_YAW_RAD,
                   help=f"and +-this far in heading (default {PROBE_YAW_RAD})")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(message)s")
    return report_command("feedback", [*args.checkpoints, *args.data],
                          lambda: feedback_gains(args.checkpoints, args.data, every=args.every,
                                                 return_distance_m=args.return_distance_m,
                                                 lateral_m=args.probe_lateral_m, yaw_rad=args.probe_yaw_rad),
                          format_table, args.json, options=args)

if __name__ == "__main__":
    sys.exit(main())
