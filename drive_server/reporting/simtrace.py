"""Cross-track error over time for a built-in simulator run, rebuilt from its run folder.

The built-in simulator leaves its top-down picture and its aggregate metrics (mean and max
|cte|) in the run folder, not a per-frame cross-track error. In the lockstep clock the
simulator is deterministic: every reply (one CSV row, in order) is one command followed by
LOCKSTEP_DT_S of physics. So the trace is rebuilt by driving the same World (same track,
grip, latency, mode) with the commands the server logged, as the simulator parsed them.

It checks itself on every frame: the rebuilt car must report the same speed and wheel angle
that the simulator sent in that frame's telemetry (to their 4 printed decimals), and the rebuilt
mean/max |cte| must match the simulator's own summary. Where it does not, the trace stops there
and the report says so. Realtime runs (physics followed the wall clock) cannot be rebuilt.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drive_server import protocol

#: the telemetry's N4 strings: 4 decimals (half a unit of the last one, plus float slack)
_N4_TOL = 6e-5


@dataclass
class CteTrace:
    t: np.ndarray                      # seconds since the first frame, one per frame
    cte_m: np.ndarray                  # cross-track error the frame was rendered at (NaN: unknown)
    verified_frames: int = 0
    mean_abs_cte_m: float | None = None
    max_abs_cte_m: float | None = None
    notes: list[str] = field(default_factory=list)


def rebuild_cte(run) -> CteTrace | None:
    """A CteTrace for a lockstep built-in simulator run (RunData), None when there is nothing to
    rebuild from; notes say why a trace is partial or missing."""
    s = run.summary
    if not run.is_builtin():
        return None
    n = run.n
    t = run.t()
    if s.get("clock") != "lockstep":
        return CteTrace(t, np.full(n, np.nan), notes=[
            f"cross-track error over time: not available for a {s.get('clock', 'unknown')}-clock run "
            "(its physics followed the wall clock and cannot be replayed)"])
    need = [c for c in ("sent_steering", "sent_throttle", "speed_mph", "telemetry_steering_deg")
            if not run.has(c)]
    if need or n == 0:
        why = f"telemetry.csv lacks {', '.join(need)}" if need else "no frames"
        return CteTrace(t, np.full(n, np.nan), notes=[f"cross-track error over time: {why}"])
    try:
        from drive_server.sim import LOCKSTEP_DT_S
        from drive_server.sim.conditions import Conditions
        from drive_server.sim.world import World
    except ImportError as exc:                       # the simulator is optional
        return CteTrace(t, np.full(n, np.nan), notes=[f"cross-track error over time: simulator not available ({exc})"])
    mode = s.get("metrics_mode", "time-on-track")
    try:
        world = World(s.get("track"), seed=None, mode=mode, conditions=Conditions.from_metrics(s))
    except Exception as exc:  # noqa: BLE001 - whatever summary.json holds, the report goes on
        return CteTrace(t, np.full(n, np.nan), notes=[f"cross-track error over time: cannot rebuild the "
                                                      f"world of this run ({type(exc).__name__}: {exc})"])
    delayed = bool(world.latency_steps)
    steps_per_reply = int(round(LOCKSTEP_DT_S / world.car.dt_s))
    sent_s, sent_t = run.num["sent_steering"], run.num["sent_throttle"]
    speed, wheel = run.num["speed_mph"], run.num["telemetry_steering_deg"]
    events = run.text["event"]
    frames = run.num["frame"]
    cte = np.full(n, np.nan)
    # Two request chains: frames 1 and 2 are the same first picture (step 0); reply k answers
    # frame k; frame n >= 3 is rendered after n - 2 replies.
    state_after: list[tuple[float, float, float]] = []      # (speed, wheel deg, cte) after k replies
    st = world.car.state
    state_after.append((st.speed_mph, st.wheel_angle_deg, world.cte_m))
    notes: list[str] = []
    diverged_at = None
    if not np.array_equal(frames, np.arange(1, n + 1)):
        notes.append("cross-track error over time: frames are not numbered 1..N; the rebuild may not line up")
    # the simulator acts on `replies` replies, then ends the run (its duration reached); the server
    # answered the telemetry in flight too, and logged it
    used = s.get("replies") if isinstance(s.get("replies"), int) else n
    for k in range(n):
        # check frame k+1 against the rebuilt state it was rendered at
        rendered_after = max(0, k - 1)
        if rendered_after < len(state_after):
            v, a, c = state_after[rendered_after]
            if (math.isfinite(speed[k]) and abs(v - speed[k]) > _N4_TOL) or \
                    (math.isfinite(wheel[k]) and abs(a - wheel[k]) > _N4_TOL):
                diverged_at = k
                break
            cte[k] = c
        if world.off_track or k >= used:
            continue          # the simulator had stopped: this reply was never acted on
        if events[k] == "steer" and math.isfinite(sent_s[k]) and math.isfinite(sent_t[k]):
            # what the simulator read: the reply as the server formats it (clamped, 6 decimals)
            reply = protocol.format_steer(sent_s[k], sent_t[k])
            steer, throttle = float(reply["steering_angle"]), float(reply["throttle"])
            if delayed:
                frame_step = 0 if k < 2 else (k - 1) * steps_per_reply
                world.command_for_frame(frame_step, steer, throttle)
            else:
                world.car.command(steer, throttle)
        world.advance(LOCKSTEP_DT_S)
        st = world.car.state
        state_after.append((st.speed_mph, st.wheel_angle_deg, world.cte_m))
    verified = int(np.isfinite(cte).sum())
    trace = CteTrace(t, cte, verified_frames=verified, notes=notes)
    if diverged_at is not None:
        trace.notes.append(f"cross-track error over time: the rebuilt car stops matching the simulator's "
                           f"telemetry at frame {diverged_at + 1}; shown up to there")
        return trace
    m = world.metrics.summary()
    trace.mean_abs_cte_m, trace.max_abs_cte_m = m["mean_abs_cte_m"], m["max_abs_cte_m"]
    for key in ("mean_abs_cte_m", "max_abs_cte_m"):
        if isinstance(s.get(key), (int, float)) and abs(s[key] - m[key]) > 1e-3:
            trace.notes.append(f"cross-track error over time: rebuilt {key} {m[key]:.4f} differs from the "
                               f"simulator's {s[key]:.4f}; treat the curve as approximate")
    return trace
