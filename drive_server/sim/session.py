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
from models.core.vehicle import FRAME_HEIGHT, FRAME_WIDTH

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

    _check_arguments(mode, duration_s, realtime, conditions)
    world = World(track, seed=seed, start_s_m=start_s_m, mode=mode, conditions=conditions)
    video_writer = _open_video(out_dir, world) if (video and out_dir) else None
    run = _Run(world, duration_s=duration_s, realtime=realtime, video_writer=video_writer)
    wall0 = time.monotonic()
    client = SimulatorClient(host, port, timeout_s=connect_timeout_s)
    try:
        run.open_chains(client)
        end_reason = run.drive(client, reply_timeout_s)
    finally:
        client.close()
        if video_writer is not None:
            video_writer.release()
    wall_s = time.monotonic() - wall0
    result = run.result(end_reason, wall_s=wall_s, seed=seed, conditions=conditions)
    if out_dir is not None:
        _save_pictures(result, world, Path(out_dir), video=video_writer is not None)
    log.info("sim run on %s: %.1f s on track, end %s, %d frames in %.1f s wall", world.track.name,
             result["run_time_s"], end_reason, run.frames, wall_s)
    return result


def _check_arguments(mode: str, duration_s: float, realtime: bool, conditions: Conditions) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    if conditions.latency_ms and realtime:
        raise ValueError("latency_ms is for the lockstep clock; in realtime the server's own "
                         "thinking time is the latency")


class _WallClock:
    """The realtime clock: physics follows the wall clock, and a telemetry goes out at most once
    per rendered frame (REALTIME_FRAME_S), as in Unity."""

    def __init__(self, physics_dt_s: float):
        self.physics_dt_s = physics_dt_s
        self.last_s = time.monotonic()
        self.debt_s = 0.0              # wall time not yet turned into whole physics steps

    def steps_due(self) -> int:
        """Wait for the next rendered frame; the whole physics steps owed since the last call."""
        now = time.monotonic()
        if now - self.last_s < REALTIME_FRAME_S:
            time.sleep(REALTIME_FRAME_S - (now - self.last_s))
            now = time.monotonic()
        self.debt_s += now - self.last_s
        self.last_s = now
        steps = int(self.debt_s / self.physics_dt_s)
        self.debt_s -= steps * self.physics_dt_s
        return steps


class _Run:
    """One drive against a server: the world, the telemetries in flight and the session's counts.

    open_chains() starts Unity's two request chains; drive() answers every reply (apply its
    command, move the world on, send the next telemetry) until the run ends; result() is the
    metrics."""

    def __init__(self, world: World, *, duration_s: float, realtime: bool, video_writer=None):
        self.world, self.car = world, world.car
        self.duration_s = duration_s
        self.delayed = bool(world.latency_steps) and not realtime   # a command acts latency_ms after its frame
        self.video_writer = video_writer
        self.clock: _WallClock | None = None       # realtime only, started with the chains
        self.realtime = realtime
        self.frame_steps: deque[int] = deque()     # physics step of each telemetry in flight, oldest first
        self.frames = 0                            # telemetries sent
        self.replies = 0
        self.stalled_chains = 0

    def telemetry(self) -> dict[str, str]:
        """The next telemetry: the center camera now (into the video too) and the car's state."""
        bgr = self.world.frame_bgr("center")
        if self.video_writer is not None:
            self.video_writer.write(bgr)
        st = self.car.state
        self.frames += 1
        self.frame_steps.append(self.world.step_count)
        return protocol.format_telemetry(st.wheel_angle_deg, st.throttle, st.speed_mph,
                                         encode_jpeg(bgr))

    def open_chains(self, client) -> None:
        """Connect with two request chains in flight, as Unity: the first `open` (WebSocket up)
        sends a telemetry before the engine OPEN is read, the second `open` (engine OPEN) sends
        another."""
        first = self.telemetry()
        client.connect(early_telemetry=first)
        client.send_telemetry(first)
        self.frames += 1
        self.frame_steps.append(self.frame_steps[0])
        if self.realtime:
            self.clock = _WallClock(self.car.dt_s)

    def drive(self, client, reply_timeout_s: float) -> str:
        """Answer the server's replies until the run ends; returns why it ended."""
        while True:
            try:
                event, data = client.receive_command(timeout_s=reply_timeout_s)
            except TimeoutError:
                log.warning("no reply from %s:%s in %.1f s: ending the run", client.host, client.port,
                            reply_timeout_s)
                return "timeout"
            except ConnectionError as exc:
                log.warning("server closed the connection: %s", exc)
                return "disconnected"
            if event not in ("steer", "manual"):
                log.debug("ignoring event %r", event)
                continue
            self.replies += 1
            # the oldest telemetry in flight is the one answered (the server answers in order)
            frame_step = self.frame_steps.popleft() if self.frame_steps else self.world.step_count
            command = None
            if event == "steer":
                command = self._read_steer(data)
                if command is None:                 # this chain sends nothing more
                    if self.stalled_chains >= 2:
                        return "stalled"            # no chain left: Unity would send nothing more
                    continue
            if self.clock is not None:
                self._act_realtime(command)
            else:
                self._act_lockstep(command, frame_step)
            ended = self._ended()
            if ended:
                return ended
            client.send_telemetry(self.telemetry())

    def _read_steer(self, data) -> tuple[float, float] | None:
        """A steer's (steering, throttle); None when its values are not strings: Unity's handler
        throws there, and that request chain stalls for good."""
        try:
            return protocol.parse_steer(data)
        except protocol.ProtocolError as exc:
            self.stalled_chains += 1
            log.warning("bad steer (%s): this request chain stalls, as in Unity", exc)
            return None

    def _act_realtime(self, command) -> None:
        """The old command acted while the server was thinking: the physics the wall clock owes
        first, then the new command."""
        for _ in range(self.clock.steps_due()):
            self.world.step_physics()
            if self._ended():
                break
        if command is not None:
            self.car.command(*command)

    def _act_lockstep(self, command, frame_step: int) -> None:
        """The command (at once, or latency_ms after its frame), then LOCKSTEP_DT_S of world."""
        if command is not None:
            if self.delayed:
                self.world.command_for_frame(frame_step, *command)
            else:
                self.car.command(*command)
        self.world.advance(LOCKSTEP_DT_S)

    def _ended(self) -> str | None:
        """'off_track', 'duration' (duration_s of simulated time), or None while the run goes on."""
        if self.world.off_track:
            return "off_track"
        if self.world.time_s >= self.duration_s - 1e-9:
            return "duration"
        return None

    def result(self, end_reason: str, *, wall_s: float, seed: int | None, conditions: Conditions) -> dict:
        """The world's metrics (time on track, cross-track error, ...) and the session's own."""
        world, car = self.world, self.car
        result = world.metrics.summary()
        result["frames"] = self.frames
        result.update({
            "end_reason": end_reason,
            "replies": self.replies,
            "clock": "realtime" if self.realtime else "lockstep",
            "duration_s": float(self.duration_s),
            "wall_time_s": round(wall_s, 3),
            "track_length_m": round(world.track.length_m, 1),
            **conditions.as_metrics(),     # "actuation_latency_ms": the server's summary has a "latency_ms"
            "car_profile": world.profile.name,     # the one driven (the track's when not asked for)
            "sliding_s": round(car.slide_steps * car.dt_s, 2),
        })
        if result["seed"] is None:
            result["seed"] = seed
        return result


def _save_pictures(result: dict, world: World, out: Path, video: bool) -> None:
    """The top-down picture of the driven path into out (and the video's path): result's png, video."""
    from drive_server.sim.picture import save_run_picture

    out.mkdir(parents=True, exist_ok=True)
    png = save_run_picture(world.track, world.metrics.path, out / "sim_track.png", result)
    result["png"] = str(png)
    if video:
        result["video"] = str(out / "sim_center.mp4")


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
