"""The built-in simulator as a client of a drive server, behaving like the Unity client.

On the wire (see docs/simulator-protocol.md), through drive_server.simclient:
- a bare WebSocket to /socket.io/?EIO=4&transport=websocket, never a CONNECT packet;
- an engine PING right away and every 25 s of wall time;
- TWO telemetries at connect (Unity's `open` handler fires twice): two request chains;
- telemetry values as C# "N4" strings, the wheel angle in DEGREES, speed in mph, a base64
  320x160 JPEG of the center camera;
- the next telemetry of a chain only after that chain's reply (`steer` or `manual`); a `steer`
  whose values are not strings stalls its chain for good, as in Unity.

Clocks: lockstep (default) advances the world LOCKSTEP_DT_S per reply, so a run is
deterministic and as fast as the server answers; realtime lets the world move while the server
thinks (physics follows the wall clock, telemetry at most once per 60 Hz frame), as in Unity.
The run ends at duration_s of simulated time, when the car leaves the track, or when the server
stops answering; then the socket is closed and the metrics returned.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path

from drive_server import protocol
from drive_server.sim import LOCKSTEP_DT_S
from drive_server.sim.conditions import Conditions
from drive_server.sim.metrics import MODES
from drive_server.sim.render import encode_jpeg
from drive_server.sim.world import World
from models.vehicle import FRAME_HEIGHT, FRAME_WIDTH

log = logging.getLogger(__name__)

REALTIME_FRAME_S = 1.0 / 60.0
REPLY_TIMEOUT_S = 10.0


def drive_session(host: str, port: int, *, duration_s: float = 150.0, track: str | None = None,
                  seed: int | None = None, realtime: bool = False, out_dir: str | Path | None = None,
                  mode: str = "time-on-track", start_s_m: float = 0.0,
                  reply_timeout_s: float = REPLY_TIMEOUT_S, video: bool = False,
                  connect_timeout_s: float = 10.0, conditions: Conditions = Conditions()) -> dict:
    """Drive the built-in simulator against the drive server at host:port; returns the metrics.

    track: a track name (default 'lake'); seed: a procedural track from that seed (used when no
    track name is given). mode: 'time-on-track' (stop when off the track) or 'autonomy'
    (NVIDIA's score: the car is put back on the center after every > 1 m excursion).
    out_dir: write a top-down PNG of the driven path (and with video=True an MP4 of the center
    camera) there. conditions: the harder conditions (drive_server.sim.conditions; default: off,
    the world the training data was recorded in; latency_ms needs the lockstep clock).
    OpenCV's thread count is the caller's choice (drive_server.sim.render.use_single_thread()
    is faster for these small frames, and process-wide).

    Returns: run_time_s, off_track, laps, mean_abs_cte_m, max_abs_cte_m, distance_m,
    mean_speed_mph, autonomy_pct, interventions, end_reason ('duration' | 'off_track' |
    'timeout' (no reply in time) | 'stalled' (both chains broken by bad steers) |
    'disconnected'), track, seed, frames (telemetries sent), replies, clock, wall_time_s.
    """
    # imported here so that drive_server.sim does not import the socket client at import time
    from drive_server.simclient import SimulatorClient

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    if conditions.latency_ms and realtime:
        raise ValueError("latency_ms is for the lockstep clock; in realtime the server's own "
                         "thinking time is the latency")
    world = World(track, seed=seed, start_s_m=start_s_m, mode=mode, conditions=conditions)
    delayed = bool(world.latency_steps) and not realtime
    frame_steps: deque[int] = deque()      # physics step of each telemetry in flight, oldest first
    video_writer = _open_video(out_dir, world) if (video and out_dir) else None
    car = world.car
    replies = 0
    frames = 0
    stalled_chains = 0
    end_reason = "duration"
    wall0 = time.monotonic()

    def telemetry() -> dict[str, str]:
        nonlocal frames
        bgr = world.frame_bgr("center")
        if video_writer is not None:
            video_writer.write(bgr)
        st = car.state
        frames += 1
        frame_steps.append(world.step_count)
        return protocol.format_telemetry(st.wheel_angle_deg, st.throttle, st.speed_mph,
                                         encode_jpeg(bgr))

    client = SimulatorClient(host, port, timeout_s=connect_timeout_s)
    try:
        first = telemetry()
        # Unity: the first `open` (WebSocket up) sends a telemetry before the engine OPEN is
        # read, the second `open` (engine OPEN) sends another: two chains in flight.
        client.connect(early_telemetry=first)
        client.send_telemetry(first)
        frames += 1
        frame_steps.append(frame_steps[0])
        phys_clock = time.monotonic()
        last_frame = phys_clock
        phys_debt_s = 0.0
        while True:
            try:
                event, data = client.receive_command(timeout_s=reply_timeout_s)
            except TimeoutError:
                end_reason = "timeout"
                log.warning("no reply from %s:%s in %.1f s: ending the run", host, port, reply_timeout_s)
                break
            except ConnectionError as exc:
                end_reason = "disconnected"
                log.warning("server closed the connection: %s", exc)
                break
            if event not in ("steer", "manual"):
                log.debug("ignoring event %r", event)
                continue
            replies += 1
            # the oldest telemetry in flight is the one answered (the server answers in order)
            frame_step = frame_steps.popleft() if frame_steps else world.step_count
            command = None
            if event == "steer":
                try:
                    command = protocol.parse_steer(data)
                except protocol.ProtocolError as exc:
                    # Unity's handler throws here: this chain sends no further telemetry
                    stalled_chains += 1
                    log.warning("bad steer (%s): this request chain stalls, as in Unity", exc)
                    if stalled_chains >= 2:
                        end_reason = "stalled"     # no chain left: Unity would send nothing more
                        break
                    continue
            if realtime:
                # the old command acted while the server was thinking; telemetry goes out at
                # most once per rendered frame
                now = time.monotonic()
                if now - last_frame < REALTIME_FRAME_S:
                    time.sleep(REALTIME_FRAME_S - (now - last_frame))
                    now = time.monotonic()
                last_frame = now
                phys_debt_s += now - phys_clock
                phys_clock = now
                steps = int(phys_debt_s / car.dt_s)
                phys_debt_s -= steps * car.dt_s
                for _ in range(steps):
                    world.step_physics()
                    if world.off_track or world.time_s >= duration_s - 1e-9:
                        break
                if command is not None:
                    car.command(*command)
            else:
                if command is not None:
                    if delayed:
                        world.command_for_frame(frame_step, *command)
                    else:
                        car.command(*command)
                world.advance(LOCKSTEP_DT_S)
            if world.off_track:
                end_reason = "off_track"
                break
            if world.time_s >= duration_s - 1e-9:
                end_reason = "duration"
                break
            client.send_telemetry(telemetry())
    finally:
        client.close()
        if video_writer is not None:
            video_writer.release()
    wall_s = time.monotonic() - wall0
    result = world.metrics.summary()
    result["frames"] = frames
    result.update({
        "end_reason": end_reason,
        "replies": replies,
        "clock": "realtime" if realtime else "lockstep",
        "duration_s": float(duration_s),
        "wall_time_s": round(wall_s, 3),
        "track_length_m": round(world.track.length_m, 1),
        **conditions.as_metrics(),     # "actuation_latency_ms": the server's summary has a "latency_ms"
        "car_profile": world.profile.name,     # the one driven (the track's when not asked for)
        "sliding_s": round(car.slide_steps * car.dt_s, 2),
    })
    if result["seed"] is None:
        result["seed"] = seed
    if out_dir is not None:
        from drive_server.sim.picture import save_run_picture
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        png = save_run_picture(world.track, world.metrics.path, out / "sim_track.png", result)
        result["png"] = str(png)
        if video_writer is not None:
            result["video"] = str(out / "sim_center.mp4")
    log.info("sim run on %s: %.1f s on track, end %s, %d frames in %.1f s wall", world.track.name,
             result["run_time_s"], end_reason, frames, wall_s)
    return result


def _open_video(out_dir: str | Path, world: World):
    import cv2

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fps = 1.0 / LOCKSTEP_DT_S
    writer = cv2.VideoWriter(str(out / "sim_center.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                             (FRAME_WIDTH, FRAME_HEIGHT))
    if not writer.isOpened():
        log.warning("cannot open an MP4 writer; no video")
        return None
    return writer


__all__ = ["drive_session", "LOCKSTEP_DT_S"]
