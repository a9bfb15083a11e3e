"""Views from where the closed loop drives a model (DAgger: Ross, Gordon and Bagnell, 2011).

    python -m models.dagger CKPT --data REC [REC ...] --road-json JSON [JSON ...] --out STATES.json
        [--speed-mph 10] [--side-views] [--heading-limit-rad 0.3] [--view-resets counted|excused]
    python -m models.train ... --label-anchor road --dagger-states STATES.json [...]

A model trained on a driver's frames (and views drawn around them) is shown, in closed loop, the
views of the poses its own steering leads to, which training drew only by chance. DAgger adds
those poses to the training set, labelled by the teacher: here the road-anchored label (the
driver's smoothed steering as feed-forward, corrected back to the road's centre line within the
return distance, models.training.augment.anchored_steering), which the road truth gives at any pose.

1. `collect_states` drives CKPT through training recordings in the real-frame closed loop
   (models.evaluation.closedloop, with the judge and loop settings given: by default the road-centre
   judge at the server's 10 mph; add --side-views --heading-limit-rad 0.3 for the selection loop's
   views and limit) and keeps, for every frame shown, the last view the model saw there: the
   recorded camera it was warped from and the warp's lateral shift and yaw.
2. `dagger_samples` turns those into training samples, for the training rows with road truth
   only: that camera's frame, warped by that (lateral, yaw) every epoch (the warp's forward part,
   at most one frame's travel, is left out: the view is the frame's own position, its label that
   pose's), labelled toward the road centre. The rest of the augmentation (photometric draws, flip)
   is drawn as for any sample.

The states file names the checkpoint and the loop settings; each state names its frame's image so
that a file collected on another copy of a recording is refused, not misapplied.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict
from pathlib import Path

from models.evaluation.camera import CALIBRATION_FILE, UNITY_CAMERA
from models.evaluation.closedloop import (HEADING_LIMIT_RAD, JUDGES, VIEW_RESETS, ClosedLoop, LoopConfig,
                                          RecordingFrames, RoadTruth, prepare_reference)
from models.evaluation.road import read_json
from models.training.augment import Anchor, anchored_steering
from models.training.dataset import RoadPose, Sample

log = logging.getLogger(__name__)

STATES_FORMAT = "laksnet-dagger-states"


def collect_states(checkpoint: str | Path, recordings: list[str], road_json: list[str],
                   config: LoopConfig = LoopConfig(), judge: str = "road_centre", device: str = "cpu",
                   threads: int | None = 1) -> dict:
    """Drive `checkpoint` through `recordings` (road truth per recording in road_json) and return
    the states file's content: per recording, the interventions and one state per frame shown."""
    from models.core.pilot import Pilot

    if judge not in JUDGES:
        raise ValueError(f"unknown judge {judge!r} ({', '.join(JUDGES)})")
    if len(road_json) != len(recordings):
        raise ValueError(f"{len(recordings)} recordings but {len(road_json)} road-truth files")
    loop = ClosedLoop(CALIBRATION_FILE, config)
    pilot = Pilot(checkpoint, device=device, threads=threads)
    out = {"format": STATES_FORMAT, "checkpoint": str(checkpoint), "judge": judge,
           "loop": {k: v for k, v in asdict(config).items() if isinstance(v, (int, float, str, bool, type(None)))},
           "recordings": {}}
    for rec, rj in zip(recordings, road_json):
        ref = prepare_reference(rec, config.gap_s, config.max_rows)
        truth = RoadTruth.from_poses(read_json(rj), ref, f"road truth of {ref.name}", config.road_min_confidence,
                                     config.road_jump_guard)
        seen: dict[int, tuple] = {}

        def policy(view, row, seen=seen):
            lateral_m, _forward_m, yaw_rad = loop.view_warp
            seen[row.row_index] = (row.center.name, loop.view_camera, lateral_m, yaw_rad)
            return pilot.predict_frame(view)

        result = loop.drive(policy, ref, ref.name, frames=RecordingFrames(ref), judge=judge, road=truth)
        states = [{"row": k, "image": image, "camera": camera, "lateral_m": round(float(lat), 4),
                   "yaw_rad": round(float(yaw), 5)} for k, (image, camera, lat, yaw) in sorted(seen.items())]
        out["recordings"][ref.name] = {"interventions": result.interventions, "elapsed_s": round(result.elapsed_s, 2),
                                       "states": states}
        log.info("%s: %d states, %d interventions (%s judge) in %.0f s of driving", ref.name, len(states),
                 result.interventions, judge, result.elapsed_s)
    return out


def read_states(path: str | Path) -> dict:
    """A states file written by `python -m models.dagger`, checked."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read a DAgger states file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != STATES_FORMAT:
        raise ValueError(f"{path}: not a DAgger states file (python -m models.dagger writes them)")
    return data


def dagger_samples(paths: list[str], train_rows, road: dict[tuple[str, int], RoadPose | None],
                   return_distance_m: float, side_cameras: bool = True) -> list[Sample]:
    """Samples for the states in `paths` at the training rows (already label-smoothed) whose road
    pose is known: the state's camera frame with its fixed view, labelled toward the road centre.
    The camera's own place is the calibrated one (UNITY_CAMERA.camera_offset_m), the place the
    loop warped the view from."""
    rows = {(r.recording, r.row_index): r for r in train_rows}
    recordings = {r.recording for r in train_rows}
    out: list[Sample] = []
    for path in paths:
        data = read_states(path)
        for name, rec in data["recordings"].items():
            if name not in recordings:
                log.warning("%s: recording %s is not trained on; its states are left out", path, name)
                continue
            for s in rec["states"]:
                row = rows.get((name, int(s["row"])))
                if row is None:
                    continue                       # a validation row, or one --rows-every skips
                if row.center.name != s["image"]:
                    raise ValueError(f"{path}: {name} row {s['row']} is {s['image']} there but {row.center.name} "
                                     "here: the states were collected on another copy of the recording")
                pose = road.get((name, row.row_index))
                camera = s["camera"]
                if pose is None or (camera != "center" and not side_cameras):
                    continue
                image = row.camera(camera)
                if image is None:
                    continue
                anchor = Anchor(float(row.steering), pose.offset_m + UNITY_CAMERA.camera_offset_m(camera), pose.heading_rad)
                view = (float(s["lateral_m"]), float(s["yaw_rad"]))
                out.append(Sample(image, anchored_steering(anchor, view[0], view[1], return_distance_m), camera,
                                  name, row.row_index, anchor, view))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.dagger", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", metavar="CKPT")
    ap.add_argument("--data", nargs="+", required=True, metavar="REC", help="training recordings to drive")
    ap.add_argument("--road-json", nargs="+", required=True, metavar="JSON",
                    help="each REC's road truth (models.road --json), in the same order")
    ap.add_argument("--out", required=True, metavar="STATES.json")
    ap.add_argument("--judge", default="road_centre", help=f"the loop's judge ({', '.join(JUDGES)})")
    ap.add_argument("--speed-mph", type=float, default=10.0, help="the loop's speed (default the server's 10 mph)")
    ap.add_argument("--side-views", action="store_true", help="views from the nearest recorded camera")
    ap.add_argument("--heading-limit-rad", type=float, default=HEADING_LIMIT_RAD)
    ap.add_argument("--view-resets", default="counted", help=f"the loop's view resets ({', '.join(VIEW_RESETS)})")
    ap.add_argument("--road-jump-guard", action="store_true", help="rows around a jump in the truth count as unknown")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    from models.core.pilot import PilotError
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        config = LoopConfig(speed_mph=args.speed_mph, side_views=args.side_views,
                            heading_limit_rad=args.heading_limit_rad, view_resets=args.view_resets,
                            road_jump_guard=args.road_jump_guard)
        states = collect_states(args.checkpoint, args.data, args.road_json, config, args.judge, args.device)
    except (OSError, ValueError, PilotError) as exc:
        print(f"models.dagger: {exc}", file=sys.stderr)
        return 2
    tmp = Path(args.out).with_name(Path(args.out).name + ".tmp")
    tmp.write_text(json.dumps(states) + "\n")
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
