"""Recording mode: the expert drives, and the run is written exactly like the Unity simulator.

Output folder layout and CSV format as the Unity recorder writes them (see
docs/simulator-protocol.md, "Recordings"):

    OUT/driving_log.csv     no header; one row per sample at 15 Hz of simulated time:
                            center,left,right,steering,throttle,brake,speed
                            (absolute paths; steering normalized -1..1; speed in mph;
                            numbers as C# float.ToString() writes them, e.g. 7.843922E-05)
    OUT/IMG/center_2026_01_01_12_00_00_000.jpg   (and left_, right_), 320x160 RGB JPEG

File names carry a synthetic clock (start time + simulated time), so a recording is
byte-for-byte reproducible from its seed.
"""
from __future__ import annotations

import datetime as dt
import logging
import math
from pathlib import Path

from drive_server.sim import PHYSICS_DT_S, RECORD_HZ
from drive_server.sim.expert import ExpertDriver
from drive_server.sim.render import JPEG_QUALITY, encode_jpeg
from drive_server.sim.world import World

log = logging.getLogger(__name__)

CSV_NAME = "driving_log.csv"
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


def record(out_dir: str | Path, *, track: str | None = None, seed: int | None = None,
           duration_s: float = 60.0, expert_seed: int = 0, start_s_m: float | None = None,
           perturb: bool = True, clock_start: dt.datetime = CLOCK_START, quality: int = JPEG_QUALITY) -> dict:
    """Drive the expert on a track for duration_s of simulated time and write a Unity-style
    recording into out_dir (appending to an existing driving_log.csv, as Unity does).

    Returns a summary: rows, images, path of the CSV, track, steering statistics.
    OpenCV's thread count is the caller's choice (render.use_single_thread() is faster here).
    """
    out = Path(out_dir).resolve()
    img_dir = out / IMG_DIR
    img_dir.mkdir(parents=True, exist_ok=True)
    world = World(track, seed=seed)
    if start_s_m is None:
        start_s_m = (expert_seed * 137.0) % world.track.length_m
    world.reset(start_s_m, start_speed_mph=8.0)
    expert = ExpertDriver(seed=expert_seed, perturb=perturb)
    record_every = round(1.0 / (RECORD_HZ * PHYSICS_DT_S), 6)   # physics steps per row (6.67)
    control_every = int(round(CONTROL_DT_S / PHYSICS_DT_S))
    rows = 0
    resets = 0
    steering_cmd, throttle_cmd = 0.0, 0.0
    next_row_step = 0.0
    n_steps = int(round(duration_s / PHYSICS_DT_S))
    csv_path = out / CSV_NAME
    if csv_path.exists():
        # appending: continue the synthetic clock after the rows already there (no name clashes)
        with csv_path.open("rb") as fh:
            existing = sum(1 for _ in fh)
        clock_start = clock_start + dt.timedelta(seconds=existing / RECORD_HZ + 10.0)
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
    log.info("recorded %d rows (%.0f s) on %s into %s (%d resets)", rows, duration_s,
             world.track.name, out, resets)
    return {"rows": rows, "images": rows * 3, "csv": str(csv_path), "track": world.track.name,
            "duration_s": duration_s, "resets": resets, "distance_m": round(world.metrics.distance_m, 1)}
