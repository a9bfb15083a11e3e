"""Recording mode: the expert drives, and the run is written exactly like the Unity simulator.

Output folder layout and CSV format as the Unity recorder writes them (see
docs/simulator-protocol.md, "Recordings"):

    OUT/driving_log.csv     no header; one row per sample at 15 Hz of simulated time:
                            center,left,right,steering,throttle,brake,speed
                            (absolute paths; steering normalized -1..1; speed in mph;
                            numbers as C# float.ToString() writes them, e.g. 7.843922E-05)
    OUT/IMG/center_2026_01_01_12_00_00_000.jpg   (and left_, right_), 320x160 RGB JPEG

    OUT/road.json           the road truth of every row, in the format of the road estimator
                            (models.evaluation.road): a JSON list, one object per CSV row in order, with
                            image (center file name), offset_m (the center camera's lateral
                            offset from the road centre, + = right), heading_rad (+ = yawed
                            right of the road direction), road_width_m, confidence (1.0: exact)
                            and s_m (arc length of the camera's foot point on the centre line)

File names carry a synthetic clock (start time + simulated time), so a recording is
byte-for-byte reproducible from its seed.
"""
from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from drive_server.sim import PHYSICS_DT_S, RECORD_HZ
from drive_server.sim.expert import ExpertDriver
from drive_server.sim.render import JPEG_QUALITY, encode_jpeg
from drive_server.sim.track import wrap_angle
from drive_server.sim.world import World

log = logging.getLogger(__name__)

CSV_NAME = "driving_log.csv"
ROAD_JSON_NAME = "road.json"
IMG_DIR = "IMG"
CONTROL_DT_S = 0.05               # the expert decides 20 times a second
CLOCK_START = dt.datetime(2026, 1, 1, 12, 0, 0)


def csharp_float(value: float) -> str:
    """A float as C# float.ToString() writes it (invariant culture): up to 7 significant digits,
    no trailing zeros, exponent form like 7.843922E-05 for small numbers."""
    if value == 0 or not math.isfinite(value):
        return "0"
    text = f"{value:.7G}"
    if "E" in text:
        mant, exp = text.split("E")
        if "." in mant:
            mant = mant.rstrip("0").rstrip(".")
        sign = exp[0]
        digits = exp[1:].lstrip("0").rjust(2, "0")
        return f"{mant}E{sign}{digits}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return text


def timestamp_name(camera: str, t: dt.datetime) -> str:
    return f"{camera}_{t.strftime('%Y_%m_%d_%H_%M_%S')}_{t.microsecond // 1000:03d}.jpg"


def road_direction_rad(track, s_m: float) -> float:
    """The road's direction at arc length s_m (world frame, counter-clockwise), interpolated
    between the centre line's samples (their headings step by up to 0.04 rad on tight bends)."""
    s_m = s_m % track.length_m
    j = int(np.searchsorted(track.s, s_m, side="right") - 1) % track.n
    t = min(max((s_m - track.s[j]) / max(track.seg_len[j], 1e-9), 0.0), 1.0)
    h0 = float(track.heading[j])
    return h0 + t * float(wrap_angle(track.heading[(j + 1) % track.n] - h0))


def road_pose(world: World, camera: str = "center") -> dict:
    """Where `camera` is on the road now, exactly: its lateral offset from the centre line (m,
    + = right), its heading relative to the road direction (rad, + = yawed right, i.e. clockwise;
    the simulator's own heading error has the other sign), the road width and the arc length of
    the camera's foot point on the centre line."""
    st = world.car.state
    cam = world.cameras[camera]          # the world's car/camera profile (unity on unity_lake)
    c, s = math.cos(st.heading_rad), math.sin(st.heading_rad)
    x = st.x_m + c * cam.forward_m - s * cam.lateral_m
    y = st.y_m + s * cam.forward_m + c * cam.lateral_m
    s_m, cte, _ = world.track.locate_many(np.array([[x, y]]), world.index)
    heading = -float(wrap_angle(st.heading_rad - road_direction_rad(world.track, float(s_m[0]))))
    return {"offset_m": round(float(cte[0]), 4), "heading_rad": round(heading, 5),
            "road_width_m": round(2.0 * world.track.half_width_m, 3), "confidence": 1.0,
            "s_m": round(float(s_m[0]), 3)}


def _existing_road_rows(out: Path, csv_rows: int) -> list[dict]:
    """road.json's rows of an existing recording that is appended to; rows it lacks (a recording
    made before road.json existed) are written as unknown (offset_m null, confidence 0)."""
    path = out / ROAD_JSON_NAME
    rows: list[dict] = []
    if path.exists():
        try:
            rows = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            log.warning("%s unreadable (%s): its rows are written as unknown", path, exc)
            rows = []
    if not isinstance(rows, list) or len(rows) > csv_rows:
        rows = []
    if len(rows) < csv_rows:
        log.warning("%s: %d of %d existing rows have no road truth: written as unknown", out,
                    csv_rows - len(rows), csv_rows)
        with (out / CSV_NAME).open(encoding="utf-8") as fh:
            names = [line.split(",", 1)[0].rsplit("/", 1)[-1] for line in fh if line.strip()]
        rows += [{"image": n, "offset_m": None, "heading_rad": None, "road_width_m": None, "confidence": 0.0}
                 for n in names[len(rows):csv_rows]]
    return rows


def _write_json_atomic(path: Path, value) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, separators=(",", ":")) + "\n")
    os.replace(tmp, path)


def record(out_dir: str | Path, *, track: str | None = None, seed: int | None = None,
           duration_s: float = 60.0, expert_seed: int = 0, start_s_m: float | None = None,
           perturb: bool = True, clock_start: dt.datetime = CLOCK_START, quality: int = JPEG_QUALITY,
           line: str = "weave", keyboard: bool = False) -> dict:
    """Drive the expert on a track for duration_s of simulated time and write a Unity-style
    recording into out_dir (appending to an existing driving_log.csv, as Unity does), with the
    exact road pose of every row in road.json. `line` and `keyboard` choose how the expert
    drives (drive_server.sim.expert: "weave" = today's, "centre", "wander").

    Returns a summary: rows, images, path of the CSV, track, the offset's spread.
    OpenCV's thread count is the caller's choice (render.use_single_thread() is faster here).
    """
    out = Path(out_dir).resolve()
    img_dir = out / IMG_DIR
    img_dir.mkdir(parents=True, exist_ok=True)
    world = World(track, seed=seed)
    if start_s_m is None:
        start_s_m = (expert_seed * 137.0) % world.track.length_m
    world.reset(start_s_m, start_speed_mph=8.0)
    expert = ExpertDriver(seed=expert_seed, perturb=perturb, line=line, keyboard=keyboard)
    record_every = round(1.0 / (RECORD_HZ * PHYSICS_DT_S), 6)   # physics steps per row (6.67)
    control_every = int(round(CONTROL_DT_S / PHYSICS_DT_S))
    rows = 0
    resets = 0
    steering_cmd, throttle_cmd = 0.0, 0.0
    next_row_step = 0.0
    n_steps = int(round(duration_s / PHYSICS_DT_S))
    csv_path = out / CSV_NAME
    road_rows: list[dict] = []
    if csv_path.exists():
        # appending: continue the synthetic clock after the rows already there (no name clashes)
        with csv_path.open("rb") as fh:
            existing = sum(1 for _ in fh)
        clock_start = clock_start + dt.timedelta(seconds=existing / RECORD_HZ + 10.0)
        road_rows = _existing_road_rows(out, existing)
    offsets = []
    with csv_path.open("a", encoding="utf-8", newline="") as fh:
        for step in range(n_steps):
            if step % control_every == 0:
                expert.maybe_perturb(world)
                steering_cmd, throttle_cmd = expert.act(world, CONTROL_DT_S)
                world.car.command(steering_cmd, throttle_cmd)
            if step >= next_row_step:
                next_row_step += record_every
                t = clock_start + dt.timedelta(milliseconds=round(world.time_s * 1000.0))
                st = world.car.state
                paths = []
                for cam in ("center", "left", "right"):
                    p = img_dir / timestamp_name(cam, t)
                    p.write_bytes(encode_jpeg(world.frame_bgr(cam), quality))
                    paths.append(str(p))
                fields = paths + [csharp_float(steering_cmd), csharp_float(st.throttle),
                                  csharp_float(st.brake), csharp_float(st.speed_mph)]
                fh.write(",".join(fields) + "\n")
                pose = road_pose(world)
                road_rows.append({"image": Path(paths[0]).name, **pose})
                offsets.append(pose["offset_m"])
                rows += 1
            world.step_physics()
            if world.off_track:
                # the expert lost it after a perturbation: put it back, as a human would
                resets += 1
                world.off_track = False
                world.metrics.off_track = False
                x, y, h = world.track.pose_at(world.s_m)
                st = world.car.state
                st.x_m, st.y_m, st.heading_rad = x, y, h
    _write_json_atomic(out / ROAD_JSON_NAME, road_rows)
    off = np.asarray(offsets, np.float64)
    log.info("recorded %d rows (%.0f s) on %s into %s (%d resets, offset std %.2f m)", rows, duration_s,
             world.track.name, out, resets, float(off.std()) if off.size else 0.0)
    return {"rows": rows, "images": rows * 3, "csv": str(csv_path), "track": world.track.name,
            "duration_s": duration_s, "resets": resets, "distance_m": round(world.metrics.distance_m, 1),
            "road_json": str(out / ROAD_JSON_NAME), "line": line, "keyboard": keyboard,
            "offset_std_m": round(float(off.std()), 3) if off.size else None,
            "offset_abs_max_m": round(float(np.abs(off).max()), 3) if off.size else None}
