"""The road-centre servo steering on the pose RoadNet reads from the view the loop shows it.

benchmarks/servo_pose_noise.py places the shipped LaksNet, by its road-centre interventions, where
a servo reading its pose about half a metre wrong would be. RoadNet (models.evaluation.road_net)
reads the same model image to a median of ~0.06 m on the held-out lake's side cameras. Here the
servo's pose is no longer the loop's (exact) one: every control step, RoadNet reads the camera's
offset and heading from the synthesized view alone (one frame, no time filter), and the servo
steers back on that reading by the labels' pure pursuit (10 m). Where RoadNet is unsure (its
predicted offset sd over NET_UNKNOWN_SD_M) the step steers the feed-forward alone. Feed-forwards:
- `smooth31`: the driver's steering averaged over 31 rows (~2 s), what one frame can show of the
  curve (the same as servo_pose_noise.py's ladder, whose rung 0 is the `exact` policy here);
- `pilot`: a checkpoint's steering on the view re-centred by RoadNet's reading (warped to where
  the camera would be on the road's centre line, heading along it): a policy the drive server
  could run, with no recorded steering in it.
Policies: `pilot` (the checkpoint alone, as the server drives it), `exact+smooth31` (the loop's
pose), `roadnet+smooth31`, `roadnet+pilot`, and the same two with RoadNet's readings through a
causal time filter (`roadnet-kf+...`, CausalRoadFilter); and how far
RoadNet's readings of the loop's views are from the loop's own road pose (median and 90th
percentile of |error| where the road is known), which is what a reader of these views costs.
The same loop and judges as benchmarks/heldout_drivers.py --road-judges --side-views (10 mph), on
road truth cached by it; docs/closedloop.md, "A servo on the pose RoadNet reads".

    .venv/bin/python benchmarks/servo_pose_reader.py --data REC ... --road-dir data/road_truth_heldout_net3 \
        --max-rows 600 --checkpoint checkpoints/laksnet.pt --out benchmarks/results/servo_pose_reader_first600
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.road_validation import report  # noqa: E402
from benchmarks.heldout_drivers import cached_loop_truth  # noqa: E402
from benchmarks.servo_feedforward_scale import judged_row, smoothed_feedforward  # noqa: E402
from benchmarks.servo_feedforward_scale import table as ladder_table  # noqa: E402
from benchmarks.servo_pose_noise import SMOOTH_ROWS  # noqa: E402
from models.core.preprocess import crop_resize  # noqa: E402
from models.core.vehicle import MAX_STEER_ANGLE_DEG, MPS_PER_MPH, clamp_steering, corrective_steering  # noqa: E402
from models.evaluation.camera import ViewSynthesizer  # noqa: E402
from models.evaluation.closedloop import (SERVO_RETURN_DISTANCE_M, ClosedLoop, LoopConfig,  # noqa: E402
                                          RecordingFrames, pilot_policy, road_servo_policy)
from models.evaluation.road_filter import RoadFilter  # noqa: E402
from models.evaluation.road_net import (NET_UNKNOWN_SD_M, ROAD_NET_PREPROCESS, load_road_net,  # noqa: E402
                                        predict_model_images, reading_weight)

POLICIES = ("pilot", "exact+smooth31", "roadnet+smooth31", "roadnet+pilot", "roadnet-kf+smooth31", "roadnet-kf+pilot")


class CausalRoadFilter:
    """The road estimator's time filter (models.evaluation.road_filter.RoadFilter: its motion step,
    reading step, gate and settings) run forward only, as a server could run it: state (camera
    offset m, heading rad from the road); between steps the car moves by its own last command less
    the feed-forward (the road's curve as the policy reads it), so the heading drifts only by what
    the policy steers off the curve; after max_coast_s without an accepted reading, or when the car
    was put back, it restarts on the next reading."""

    def __init__(self, filt: RoadFilter):
        self.f = filt
        self.reset()

    def reset(self) -> None:
        self.x = self.P = None
        self.since_s = math.inf

    def predict(self, v_mps: float, dt_s: float, command: float, feedforward: float) -> None:
        if self.x is None:
            return
        self.since_s += dt_s
        if self.since_s > self.f.max_coast_s:
            self.reset()
            return
        off_curve_rad = math.atan(_tan_steer(command) - _tan_steer(feedforward))
        self.x, self.P, _ = self.f.predict(self.x, self.P, v_mps, dt_s, off_curve_rad)

    def update(self, offset_m: float, heading_rad: float, weight: float, travel_m: float) -> None:
        if self.x is None:
            self.x, self.P = self.f.start(offset_m, heading_rad, weight)
            self.since_s = 0.0
            return
        self.x, self.P, accepted = self.f.correct(self.x, self.P, offset_m, heading_rad, weight, travel_m)
        if accepted:
            self.since_s = 0.0


def _tan_steer(steering: float) -> float:
    return math.tan(math.radians(steering * MAX_STEER_ANGLE_DEG))


class ReadingLog:
    """RoadNet's readings of the loop's views against the loop's road pose (camera offset m,
    heading rad), and how many steps it was unsure of."""

    WARP_BINS_M = (0.0, 0.5, 1.0, 2.0, math.inf)    # |lateral warp| of the view from its recorded camera
    FORWARD_BINS_M = (-math.inf, 0.25, 0.5, 1.0, math.inf)  # forward warp (the car is ahead of the frame it sees)
    YAW_BINS_RAD = (0.0, 0.05, 0.1, 0.2, math.inf)    # |yaw warp|

    def __init__(self):
        self.offset_err, self.heading_err, self.warp_m, self.steps, self.unsure = [], [], [], 0, 0
        self.forward_m, self.yaw_rad = [], []

    def add(self, loop: ClosedLoop, offset_m: float, heading_rad: float, unsure: bool) -> None:
        self.steps += 1
        self.unsure += int(unsure)
        if loop.road_pose is not None and not unsure:
            rear, heading = loop.road_pose
            self.offset_err.append(offset_m - (rear + loop.camera_m * math.sin(heading)))
            self.heading_err.append(heading_rad - heading)
            self.warp_m.append(abs(loop.view_warp[0]))
            self.forward_m.append(loop.view_warp[1])
            self.yaw_rad.append(abs(loop.view_warp[2]))

    def extend(self, other: "ReadingLog") -> None:
        self.offset_err += other.offset_err
        self.heading_err += other.heading_err
        self.warp_m += other.warp_m
        self.forward_m += other.forward_m
        self.yaw_rad += other.yaw_rad
        self.steps += other.steps
        self.unsure += other.unsure

    def summary(self) -> dict:
        off, hdg = np.abs(self.offset_err), np.abs(self.heading_err)

        def q(a, p):
            return round(float(np.percentile(a, p)), 3) if len(a) else None
        return {"reader_steps": self.steps, "reader_unsure_pct": round(100.0 * self.unsure / max(self.steps, 1), 1),
                "reader_offset_err_median_m": q(off, 50), "reader_offset_err_p90_m": q(off, 90),
                "reader_offset_bias_m": round(float(np.mean(self.offset_err)), 3) if len(off) else None,
                "reader_heading_err_median_rad": q(hdg, 50), "reader_heading_err_p90_rad": q(hdg, 90),
                "reader_by_warp": self.by_warp(),
                "reader_by_forward_warp": self.by_warp(self.forward_m, self.FORWARD_BINS_M),
                "reader_by_yaw_warp": self.by_warp(self.yaw_rad, self.YAW_BINS_RAD, unit="rad")}

    def by_warp(self, values=None, bins=None, unit: str = "m") -> list[dict]:
        """The offset and heading errors per band of the view's warp from its recorded camera
        (default: |lateral| m; or the forward m or |yaw| rad warps), the band's ends as
        warp_from_<unit> and warp_to_<unit>: what the warp costs."""
        values = self.warp_m if values is None else values
        bins = self.WARP_BINS_M if bins is None else bins
        warp, off, hdg = np.array(values), np.abs(self.offset_err), np.abs(self.heading_err)
        out = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            sel = (warp >= lo) & (warp < hi)
            if sel.any():
                out.append({f"warp_from_{unit}": lo, f"warp_to_{unit}": hi, "steps": int(sel.sum()),
                            "offset_err_median_m": round(float(np.median(off[sel])), 3),
                            "offset_err_p90_m": round(float(np.percentile(off[sel], 90)), 3),
                            "heading_err_median_rad": round(float(np.median(hdg[sel])), 3),
                            "heading_err_p90_rad": round(float(np.percentile(hdg[sel], 90)), 3)})
        return out


def roadnet_reader(road_net):
    """read(view) -> (camera offset m, heading rad, offset sd m) by RoadNet from one 320x160 view."""
    def read(view) -> tuple[float, float, float]:
        off, hdg, sd_off, _sd_hdg, _width = predict_model_images(road_net, crop_resize(view, ROAD_NET_PREPROCESS)[None])[0]
        return float(off), float(hdg), float(sd_off)
    return read


def reader_servo_policy(loop: ClosedLoop, read, feedforward, log: ReadingLog,
                        return_distance_m: float = SERVO_RETURN_DISTANCE_M):
    """Each step: read(view) gives the camera's (offset, heading, offset sd) (roadnet_reader); the
    servo steers feedforward(view, row, offset, heading) plus the pure pursuit back to the road
    centre from the rear axle's offset that reading implies (the feed-forward alone where the
    reader is unsure: sd over NET_UNKNOWN_SD_M)."""
    def policy(view, row) -> float:
        off, hdg, sd_off = read(view)
        unsure = bool(sd_off > NET_UNKNOWN_SD_M)
        log.add(loop, float(off), float(hdg), unsure)
        ff = feedforward(view, row, float(off), float(hdg))
        return _servo_steering(loop, ff, None if unsure else (float(off), float(hdg)), return_distance_m)
    return policy


def _servo_steering(loop: ClosedLoop, feedforward: float, camera_pose: tuple[float, float] | None,
                    return_distance_m: float) -> float:
    """The feed-forward plus the pure pursuit back to the road centre from the rear axle's offset
    that the camera's (offset m, heading rad) implies; the feed-forward alone without a pose."""
    if camera_pose is None:
        return clamp_steering(feedforward)
    off, hdg = camera_pose
    return corrective_steering(feedforward, off - loop.camera_m * math.sin(hdg), hdg, loop.wheelbase_m, return_distance_m)


def filtered_reader_servo_policy(loop: ClosedLoop, read, feedforward, log: ReadingLog, v_mps: float,
                                 dt_s: float, return_distance_m: float = SERVO_RETURN_DISTANCE_M):
    """reader_servo_policy with RoadNet's readings through CausalRoadFilter: the servo steers back
    on the filtered pose (the feed-forward alone until the filter has one). feedforward gets the
    filtered pose (RoadNet's own reading until the filter has one): centred_pilot_feedforward
    re-centres the view by it, the driver's average ignores it."""
    kf = CausalRoadFilter(RoadFilter(wheelbase_m=loop.wheelbase_m))
    state = {"put_backs": loop.put_backs, "command": None, "ff": 0.0}

    def policy(view, row) -> float:
        if loop.put_backs != state["put_backs"]:
            kf.reset()
            state.update(put_backs=loop.put_backs, command=None)
        if state["command"] is not None:
            kf.predict(v_mps, dt_s, state["command"], state["ff"])
        off, hdg, sd_off = read(view)
        if sd_off <= NET_UNKNOWN_SD_M:
            kf.update(float(off), float(hdg), reading_weight(float(sd_off)), v_mps * dt_s)
        known = kf.x is not None
        f_off, f_hdg = (float(kf.x[0]), float(kf.x[1])) if known else (float(off), float(hdg))
        log.add(loop, f_off, f_hdg, not known)
        ff = feedforward(view, row, f_off, f_hdg)
        out = _servo_steering(loop, ff, (f_off, f_hdg) if known else None, return_distance_m)
        state.update(command=out, ff=ff)
        return out
    return policy


def centred_pilot_feedforward(pilot, synth: ViewSynthesizer):
    """A checkpoint's steering on the view warped to the road's centre line, heading along it, by
    the reading (its own synthesizer: the loop's returns a buffer the view lives in)."""
    def of(view, row, offset_m: float, heading_rad: float) -> float:
        return pilot.predict_frame(synth.warp(view, lateral_m=-offset_m, yaw_rad=-heading_rad))
    return of


def run(recordings: list[Path], road_dir: Path, max_rows: int | None, policies=POLICIES,
        checkpoint: str | None = None, road_net: str | None = None, mirror: bool = False) -> list[dict]:
    """road_net: the reader's RoadNet checkpoint (None: the shipped one), read with its mirror
    image when `mirror` (MirroredRoadNet); the road truth the loop judges by is road_dir's either way."""
    cfg = LoopConfig(speed_mph=10.0, max_rows=max_rows, side_views=True)
    loop = ClosedLoop(config=cfg)
    read = roadnet_reader(load_road_net(road_net, mirror=mirror))
    pilot = None
    if any(p.endswith("pilot") for p in policies):
        if checkpoint is None:
            raise SystemExit("the +pilot feed-forward needs --checkpoint")
        from models.core.pilot import Pilot
        pilot = Pilot(checkpoint, device="cpu", threads=1)
    synth = ViewSynthesizer(loop.synth.cam)
    rows, pooled = [], {}
    for rec in recordings:
        ref, truth = cached_loop_truth(rec, road_dir, cfg)
        frames = RecordingFrames(ref)
        smooth = smoothed_feedforward(ref, SMOOTH_ROWS)
        for name in policies:
            reader, _, source = name.partition("+")
            if name == "pilot":
                row = judged_row(loop, lambda: pilot_policy(pilot), ref, truth, rec, views=True, frames=frames)
                rows.append({**row, "policy": name})
                continue
            if reader == "exact":
                row = judged_row(loop, lambda: road_servo_policy(loop, feedforward_of=smooth), ref, truth, rec)
                rows.append({**row, "policy": name})
                continue
            if source == "smooth31":
                def ff(view, r, offset_m, heading_rad):
                    v = smooth(r)
                    return loop.step_steering if v is None else v
            else:
                ff = centred_pilot_feedforward(pilot, synth)
            log = ReadingLog()
            if reader == "roadnet-kf":
                def make():
                    return filtered_reader_servo_policy(loop, read, ff, log, cfg.speed_mph * MPS_PER_MPH,
                                                        cfg.control_period_s or ref.typical_dt_s)
            else:
                def make():
                    return reader_servo_policy(loop, read, ff, log)
            row = judged_row(loop, make, ref, truth, rec, views=True, frames=frames)
            rows.append({**row, "policy": name, **log.summary()})
            pooled.setdefault((name, row["track"]), ReadingLog()).extend(log)
    return rows + [{"recording": f"all {track}", "track": track, "policy": name, "pooled": True, **log.summary()}
                   for (name, track), log in pooled.items()]


def table(rows: list[dict]) -> str:
    order = {p: i for i, p in enumerate(POLICIES)}
    drives = [r for r in rows if not r.get("pooled")]
    for r in drives:
        r["policy_order"] = order.get(r["policy"], len(order))
    text = ladder_table(drives, "policy_order", "policy", lambda i: POLICIES[i] if i < len(POLICIES) else "?")
    reads = ["", "| recording | policy | RoadNet unsure % of steps | \\|offset error\\| median / p90 m | offset bias m | "
             "\\|heading error\\| median / p90 rad |", "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if "reader_steps" in r:
            reads.append(f"| {r['recording']} | {r['policy']} | {r['reader_unsure_pct']} | {r['reader_offset_err_median_m']} / "
                         f"{r['reader_offset_err_p90_m']} | {r['reader_offset_bias_m']} | "
                         f"{r['reader_heading_err_median_rad']} / {r['reader_heading_err_p90_rad']} |")
    warps = ["", "By the view's warp from its recorded camera, lateral, forward and yaw (all recordings of a track; steps of both judges' drives):", "",
             "| track | policy | warp | steps | \\|offset error\\| median / p90 m | \\|heading error\\| median / p90 rad |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        for key, what, unit in (("reader_by_warp", "lateral m", "m"), ("reader_by_forward_warp", "forward m", "m"),
                                ("reader_by_yaw_warp", "yaw rad", "rad")):
            for b in r.get(key, []) if r.get("pooled") else []:
                warps.append(f"| {r['track']} | {r['policy']} | {what} {b[f'warp_from_{unit}']:g}–{b[f'warp_to_{unit}']:g} | "
                             f"{b['steps']} | "
                             f"{b['offset_err_median_m']} / {b['offset_err_p90_m']} | "
                             f"{b['heading_err_median_rad']} / {b['heading_err_p90_rad']} |")
    return text + "\n\n" + "\n".join(reads[1:] + warps)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--road-dir", default="data/road_truth_heldout_net3")
    p.add_argument("--max-rows", type=int, default=None)
    p.add_argument("--policies", default=",".join(POLICIES))
    p.add_argument("--checkpoint", default=None, help="the checkpoint of `pilot` and of the +pilot feed-forward")
    p.add_argument("--road-net", default=None, help="the reader's RoadNet checkpoint (default: the shipped one)")
    p.add_argument("--road-mirror", action="store_true",
                   help="the reader reads each view and its mirror image and averages the two (MirroredRoadNet)")
    p.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = p.parse_args(argv)
    policies = tuple(args.policies.split(","))
    bad = [x for x in policies if x not in POLICIES]
    if bad:
        raise SystemExit(f"unknown policies {bad}: {', '.join(POLICIES)}")
    rows = run([Path(d) for d in args.data], Path(args.road_dir), args.max_rows, policies, args.checkpoint, args.road_net,
               args.road_mirror)
    text = table(rows)
    md = (f"The road-centre servo on the pose RoadNet reads from each view (benchmarks/servo_pose_reader.py"
          + (f", feed-forward checkpoint {args.checkpoint}" if args.checkpoint else "")
          + (f", reader {args.road_net}" if args.road_net else "")
          + (", read with its mirror image" if args.road_mirror else "")
          + f"), 10 mph, views from the nearest camera, {args.max_rows or 'all'} rows per recording:\n\n{text}\n")
    return report(args.out, rows, md, text)


if __name__ == "__main__":
    raise SystemExit(main())
