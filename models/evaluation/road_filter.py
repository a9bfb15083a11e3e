"""The road estimator's time filter: per-frame readings of the camera's offset from the road's
centre and its heading, smoothed over a recording with the car's own motion (a Kalman filter
forward in time, then a Rauch-Tung-Striebel pass backward; models.evaluation.road.smooth).

State: offset d (m, + right of the centre) and heading psi (rad, + yawed right of the road).
Motion between rows: d += v dt sin(psi), psi += v dt tan(steering angle) / wheelbase; what the
road's own curvature and the driver do besides is process noise.

What a frame reads, and how wrong it can be: the painted lines are seen 3-12 m ahead, so a
frame knows where the road's centre passes a few metres ahead (`reference_m`) much better than
the direction it runs in; extrapolating to the camera multiplies a heading error by that
distance. On the training recordings' side cameras (left and right minus centre, which must read
the cameras' known spacing) the error of a reading's offset grew by 2.4 m per radian of its
heading error, and its heading errors were about 0.08 rad: a reading is therefore taken as two
independent measurements, the centre's position at `reference_m` ahead (`position_sd_m`) and the
heading (`heading_sd_rad`, set wider than measured so that it comes mostly from how the position
moves as the car drives, v sin psi). The settings were chosen on the train-role recordings' side
cameras (03, 05, 06, 08-11, 13, 14), not on the held-out ones.

Frames of a car that stands still or crawls repeat the same view and the same misreading: a
reading after the first of a run counts for at most as much as `independent_m` of travel (its
variance is multiplied by independent_m / distance since the previous row), so a parked car's
frames do not average their common error away and stay uncertain.

Readings far from the prediction (Mahalanobis distance > `gate_sigma`) are rejected, and where
many are (a share r of the readings within `ambiguity_rows` rows), the frames see two roads (a
lake road's yellow line or the outer line of the pale shoulder beyond it, a jungle lane or the
whole road): the offset's deviation is multiplied by 1 + `ambiguity_gain` r. After
`max_coast_s` without an accepted reading the filter stops (unknown) and restarts on the next
reading. The result per row is the smoothed (offset, heading) and the offset's standard deviation;
models.evaluation.road turns that deviation into the confidence and the unknown rows.

On a bend the driver steers about as fast as the road turns, so the car's pose on the road
changes only by the difference. `curve_rows` > 0 takes the driver's steering averaged over that
many rows each side as the road's own curve, and moves the heading by the rest only. ROAD_FILTERS
(below) names the settings a command can choose with --road-filter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class RoadFilter:
    wheelbase_m: float = 2.87           # Unity's car (wheel positions, Car.prefab)
    reference_m: float = 3.0            # a reading's position is taken this far ahead of the camera
    position_sd_m: float = 0.10         # a reading's centre position there
    heading_sd_rad: float = 0.15        # a reading's heading (mostly left to the motion)
    drift_m_per_s: float = 0.3          # unmodelled lateral motion
    turn_rad_per_s: float = 0.05        # unmodelled heading change (the road's own curvature)
    independent_m: float = 1.0          # travel after which a frame's misreading is a new one
    gate_sigma: float = 3.0
    max_coast_s: float = 0.4
    ambiguity_rows: int = 10            # rows each side over which rejected readings are counted
    ambiguity_gain: float = 4.0         # sd *= 1 + gain * (share of readings there the filter rejected)
    curve_rows: int = 0                 # > 0: the driver's steering averaged over this many rows each side is
                                        # taken as the road's own curve, and only the rest turns the car on the road

    @cached_property
    def _H(self) -> np.ndarray:
        """state (camera offset m, heading rad) -> reading (the centre's position reference_m ahead, heading)."""
        return np.array([[1.0, self.reference_m], [0.0, 1.0]])

    @cached_property
    def _H_inv(self) -> np.ndarray:
        return np.linalg.inv(self._H)

    @cached_property
    def _R0(self) -> np.ndarray:
        return np.diag([self.position_sd_m ** 2, self.heading_sd_rad ** 2])

    def _Q(self, dt: float) -> np.ndarray:
        return np.diag([(self.drift_m_per_s * dt) ** 2, (self.turn_rad_per_s * dt) ** 2])

    def _step(self, x: np.ndarray, v: float, dt: float, steer: float) -> tuple[np.ndarray, np.ndarray]:
        """(the state after one row, the Jacobian of that motion)."""
        F = np.array([[1.0, v * dt * math.cos(x[1])], [0.0, 1.0]])
        return np.array([x[0] + v * dt * math.sin(x[1]), x[1] + v * dt * math.tan(steer) / self.wheelbase_m]), F

    def predict(self, x: np.ndarray, P: np.ndarray, v_mps: float, dt_s: float, steer_rad: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The motion step: (state, covariance, motion Jacobian) after dt_s at v_mps with the front
        wheels at steer_rad (relative to the road's own curve, which the process noise covers)."""
        x, F = self._step(x, v_mps, dt_s, steer_rad)
        return x, F @ P @ F.T + self._Q(dt_s), F

    def _reading(self, offset_m: float, heading_rad: float, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """A reading as the filter sees it, (position ahead, heading), and its noise: weights (0..1)
        divide the variance."""
        return (np.array([offset_m + self.reference_m * heading_rad, heading_rad]),
                self._R0 / max(float(weight), 0.1))

    def start(self, offset_m: float, heading_rad: float, weight: float) -> tuple[np.ndarray, np.ndarray]:
        """(state, covariance) of a run that starts on this reading."""
        y, Rm = self._reading(offset_m, heading_rad, weight)
        return self._H_inv @ y, self._H_inv @ Rm @ self._H_inv.T

    def correct(self, x: np.ndarray, P: np.ndarray, offset_m: float, heading_rad: float, weight: float,
                travel_m: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """The reading step: (state, covariance, accepted). travel_m since the previous reading
        caps how much a repeated view counts (independent_m); beyond gate_sigma it is rejected."""
        y, Rm = self._reading(offset_m, heading_rad, weight)
        H = self._H
        Rm = Rm * max(1.0, self.independent_m / max(travel_m, 1e-3))
        r = y - H @ x
        S = H @ P @ H.T + Rm
        if float(r @ np.linalg.solve(S, r)) > self.gate_sigma ** 2:
            return x, P, False
        K = P @ H.T @ np.linalg.inv(S)
        return x + K @ r, (np.eye(2) - K @ H) @ P, True

    def smooth(self, offsets_m: np.ndarray, headings_rad: np.ndarray, weights: np.ndarray,
               speeds_mps: np.ndarray, steer_rad: np.ndarray, dts_s: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(offset, heading, offset sd) per row, NaN where unknown. Readings: offsets_m NaN where
        the frame was unknown; weights (0..1, the reading's own confidence) divide its variance;
        dts_s[i] is the time from row i-1 to row i."""
        n = len(offsets_m)
        steer_rad = self.steering_on_road(np.asarray(steer_rad, float))
        xf: list = [None] * n
        Pf: list = [None] * n
        xp: list = [None] * n
        Pp: list = [None] * n
        Fs: list = [None] * n
        seg = np.full(n, -1)
        accepted = np.zeros(n, bool)
        x = P = None
        since = math.inf
        segment = -1
        for i in range(n):
            v, dt = float(speeds_mps[i]), float(dts_s[i])
            if x is not None:
                since += dt
                if since > self.max_coast_s:
                    x = P = None
                else:
                    x, P, Fs[i] = self.predict(x, P, v, dt, float(steer_rad[i]))
                    xp[i], Pp[i] = x, P
            if math.isfinite(offsets_m[i]):
                if x is None:
                    x, P = self.start(offsets_m[i], headings_rad[i], weights[i])
                    since, segment, accepted[i] = 0.0, segment + 1, True
                    xp[i] = None
                else:
                    x, P, accepted[i] = self.correct(x, P, offsets_m[i], headings_rad[i], weights[i], v * dt)
                    if accepted[i]:
                        since = 0.0
            if x is not None:
                xf[i], Pf[i], seg[i] = x, P, segment
        xs, Ps = list(xf), list(Pf)
        for i in range(n - 2, -1, -1):           # Rauch-Tung-Striebel, within each run
            if xf[i] is None or xp[i + 1] is None or seg[i] != seg[i + 1]:
                continue
            C = Pf[i] @ Fs[i + 1].T @ np.linalg.inv(Pp[i + 1])
            xs[i] = xf[i] + C @ (xs[i + 1] - xp[i + 1])
            Ps[i] = Pf[i] + C @ (Ps[i + 1] - Pp[i + 1]) @ C.T
        self._coast_back(xs, Ps, accepted, speeds_mps, steer_rad, dts_s)
        read = np.isfinite(offsets_m)
        if self.ambiguity_rows > 0 and self.ambiguity_gain > 0:
            n_read = _window_sum(read, self.ambiguity_rows)
            n_rej = _window_sum(read & ~accepted, self.ambiguity_rows)
            inflate = 1.0 + self.ambiguity_gain * n_rej / np.maximum(n_read, 1.0)
        else:
            inflate = np.ones(n)
        off = np.full(n, np.nan)
        hdg = np.full(n, np.nan)
        sd = np.full(n, np.nan)
        for i in range(n):
            if xs[i] is not None:
                off[i], hdg[i], sd[i] = xs[i][0], xs[i][1], inflate[i] * math.sqrt(max(Ps[i][0, 0], 0.0))
        return off, hdg, sd

    def steering_on_road(self, steer_rad: np.ndarray) -> np.ndarray:
        """The front wheel angle relative to the road's own curve: with curve_rows > 0, the
        steering minus its centred running mean over 2 curve_rows + 1 rows (in tan, the curvature);
        else the steering as it is."""
        n = len(steer_rad)
        if self.curve_rows <= 0 or n == 0:
            return steer_rad
        t = np.tan(steer_rad)
        return np.arctan(t - _window_sum(t, self.curve_rows) / _window_sum(np.ones(n), self.curve_rows))

    def _coast_back(self, xs, Ps, accepted, speeds_mps, steer_rad, dts_s) -> None:
        """Rows just before a run's first reading (up to max_coast_s) get its pose driven back."""
        n = len(xs)
        for i in range(n - 2, -1, -1):
            if xs[i] is not None or xs[i + 1] is None:
                continue
            j, t = i + 1, float(dts_s[i + 1])
            while j < n and not accepted[j]:
                j += 1
                t += float(dts_s[j]) if j < n else 0.0
            if j >= n or t > self.max_coast_s:
                continue
            v, dt = float(speeds_mps[i + 1]), float(dts_s[i + 1])
            x1 = xs[i + 1]
            xs[i] = np.array([x1[0] - v * dt * math.sin(x1[1]),
                              x1[1] - v * dt * math.tan(float(steer_rad[i + 1])) / self.wheelbase_m])
            Ps[i] = Ps[i + 1] + self._Q(dt)


def _window_sum(values: np.ndarray, half_rows: int) -> np.ndarray:
    """For each row, the sum of `values` (booleans count 1) over half_rows rows each side, fewer at
    the ends. One value per row for any length: np.convolve(mode="same") returns
    max(len(values), len(kernel)) values, so a run shorter than the window came back misaligned."""
    total = np.concatenate([[0.0], np.cumsum(np.asarray(values, dtype=float))])
    i = np.arange(len(values))
    return total[np.minimum(i + half_rows + 1, len(values))] - total[np.maximum(i - half_rows, 0)]


# The filters a command can choose (--road-filter NAME, models.evaluation.road.add_estimator_args).
# straight: the settings of record, chosen on the training recordings' line readings; it takes the
#   road's own curve as small noise (0.05 rad/s), so on the jungle's bends its prediction runs off
#   the readings and the gate rejects the right ones.
# curves: the driver's steering averaged over 21 rows is the road's own curve (curve_rows), the
#   road may still turn the car's heading by 0.5 rad/s more than the rest of the steering says, and
#   a reading's heading is trusted to 0.08 rad; chosen on the training recordings' side cameras
#   (RoadNet read with its mirror image; benchmarks/road_filter_tuning.py, docs/closedloop.md
#   "RoadNet read with its mirror image, and a time filter for curving roads").
ROAD_FILTERS = {
    "straight": RoadFilter(),
    "curves": RoadFilter(turn_rad_per_s=0.5, heading_sd_rad=0.08, curve_rows=10),
}
