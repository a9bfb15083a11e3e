"""python -m drive_server.sim {drive,record,tracks,picture} ...

  drive   --host H --port P [--track NAME | --seed N] [--duration S] [--realtime]
          [--autonomy] [--out DIR] [--video]       the simulator as a client of any drive server
          [--latency-ms MS] [--look NAME] [--grip MPS2] [--slide-grip F]   harder conditions
          [--car-profile builtin|unity]   car and cameras (default: the track's)
  record  --out DIR [--track NAME | --seed N] [--duration S] [--expert-seed K] [--no-perturb]
          [--line weave|centre|wander] [--keyboard]
          write Unity-style training data (driving_log.csv + IMG/ + road.json) driven by the expert
  tracks  list the named tracks (train / held-out)
  frame   --out PNG [--track NAME] [--s M] [--cte M]  save the three camera images of one pose
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

from drive_server.sim.conditions import Conditions


def _track_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--track", default=None, help="named track (default: lake); see `tracks`")
    g.add_argument("--seed", type=int, default=None, help="procedural track from this seed")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drive_server.sim", description=__doc__.split("\n")[0])
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = ap.add_subparsers(dest="cmd", required=True)

    d = sub.add_parser("drive", help="drive against a running drive server")
    d.add_argument("--host", default="127.0.0.1")
    d.add_argument("--port", type=int, default=4567)
    _track_args(d)
    d.add_argument("--duration", type=float, default=150.0, help="seconds of simulated time")
    d.add_argument("--realtime", action="store_true", help="world moves while the server thinks")
    d.add_argument("--autonomy", action="store_true",
                   help="NVIDIA autonomy mode: reset to center after each > 1 m excursion")
    d.add_argument("--start-s", type=float, default=0.0, help="start at this arc length (m)")
    d.add_argument("--out", default=None, help="folder for the top-down PNG (and --video MP4)")
    d.add_argument("--video", action="store_true", help="also write an MP4 of the center camera")
    d.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a reply")
    Conditions.add_arguments(d)

    r = sub.add_parser("record", help="write Unity-style training data driven by the expert")
    r.add_argument("--out", required=True)
    _track_args(r)
    r.add_argument("--duration", type=float, default=120.0, help="seconds of simulated time")
    r.add_argument("--expert-seed", type=int, default=0)
    r.add_argument("--no-perturb", action="store_true", help="no recovery scenarios")
    r.add_argument("--line", choices=("weave", "centre", "wander"), default="weave",
                   help="the expert's line: today's gentle weave (up to 0.7 m), the centre line, or a "
                        "keyboard driver's slow drift across the lane (std 1 m, 5 s correlation)")
    r.add_argument("--keyboard", action="store_true",
                   help="steer in key pulses as Unity's Steering.cs does (ramp 0.05 per 0.02 s, 0 on release)")

    sub.add_parser("tracks", help="list the named tracks")

    f = sub.add_parser("frame", help="save the three camera images of one pose as a PNG")
    f.add_argument("--out", required=True)
    _track_args(f)
    f.add_argument("--s", type=float, default=0.0, help="arc length (m)")
    f.add_argument("--cte", type=float, default=0.0, help="cross-track offset (m, + = right)")
    f.add_argument("--look", default="default", help="colours and lighting (see drive_server.sim.looks)")

    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    if args.cmd == "drive":
        from drive_server.sim.render import use_single_thread
        from drive_server.sim.session import drive_session
        use_single_thread()
        result = drive_session(args.host, args.port, duration_s=args.duration, track=args.track,
                               seed=args.seed, realtime=args.realtime, out_dir=args.out,
                               mode="autonomy" if args.autonomy else "time-on-track",
                               start_s_m=args.start_s, reply_timeout_s=args.timeout,
                               video=args.video, conditions=Conditions.from_args(args))
        print(json.dumps(result, indent=2))
        return 0 if result["end_reason"] in ("duration", "off_track") else 1
    if args.cmd == "record":
        from drive_server.sim.recorder import record
        from drive_server.sim.render import use_single_thread
        use_single_thread()
        result = record(args.out, track=args.track, seed=args.seed, duration_s=args.duration,
                        expert_seed=args.expert_seed, perturb=not args.no_perturb, line=args.line,
                        keyboard=args.keyboard)
        print(json.dumps(result, indent=2))
        return 0
    if args.cmd == "tracks":
        from drive_server.sim.track import list_tracks
        for t in list_tracks():
            print(f"{t['name']:10s} {t['role']:11s} seed={t['seed']!s:5s} {t['length_m']:7.1f} m  "
                  f"tightest bend {t['min_radius_m']:5.1f} m  {t['direction']}")
        return 0
    if args.cmd == "frame":
        import cv2
        import numpy as np

        from drive_server.sim.world import World
        w = World(args.track, seed=args.seed, conditions=Conditions(look=args.look))
        w.reset(args.s, cte_m=args.cte)
        img = np.hstack([w.frame_bgr(c) for c in ("left", "center", "right")])
        cv2.imwrite(args.out, img)
        print(args.out)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
