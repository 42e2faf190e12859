"""The policy's features (paper eq. 4-6): s_k = (x_k, dx*_k) and the label delta_k.

x_k  = (speed v [m/s], yaw rate r [rad/s]) from the wheel-speed sensor and the IMU.
dx*_k = (d_lat [m], d_yaw [rad]): where the vehicle went within the window dt, expressed in the vehicle
        frame at k: lateral displacement of the rear axle and heading change.

Why the rear axle: with only IMU and speed there is no measurement of side slip, and dead reckoning must
assume the measured point moves along the heading. That holds well at the rear axle (its slip angle is the
rear tyres' slip angle, small at normal lateral accelerations) and badly at the centre of gravity. The same
point is used when driving: the target is the reference path's pose `window` seconds ahead at the current
speed, seen from the rear axle (`path_target`). Training (from logs) and driving (from the path) share
`window_displacement`, so they cannot drift apart. Small is not nothing, though: the controller sees the
path from the rear axle's course (heading minus the slip angle it measures from successive poses,
`course_slip`), which is how dead reckoning saw the demonstration. Seen from the heading instead, every
curve asks for too little steering (measured: the policy kept 0.06 m to the outside of the curved road's
curves, 0.024 m per m/s^2 of lateral acceleration).

The longitudinal displacement (about v * dt) is left out: it repeats the speed. The lateral acceleration is
left out of x_k: it responds to the steering within a few tens of milliseconds and so leaks the label
(the copycat problem of behaviour cloning).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from llpl.track.path import pose_at_arrays
from llpl.types import Log

FEATURES = ("speed", "yaw_rate", "d_lat", "d_yaw")
# dt [s]. From feasibility runs made before this code (their scripts and logs are not in the tree; MB plant,
# BMW 320i, DLC at 12 m/s), where the window mattered most: with 0.5 s the initial policy oscillated (mean
# |e_y| 0.82 m) and revisits plateaued near 0.4 m; with 0.3 s it drove with a steady offset (1.38 m, heading
# RMSE 0.04 rad) that three revisits took to 0.105 m
DEFAULT_WINDOW = 0.3
# [s] the longest window: eq. (4)-(7) hold the steering constant over it, which over seconds of driving no
# demonstration does (a 100 s window had trained on 2000 samples and validated on 1, without a word)
MAX_WINDOW = 2.0
DEFAULT_RATE = 100.0  # resampling clock [Hz]
# a stream gap longer than this many nominal periods is not bridged by interpolation
GAP_PERIODS = 3.5


@dataclass
class Samples:
    """Training samples: s (N, 4) in FEATURES order, delta (N,) [rad], t (N,) [s]."""

    s: np.ndarray
    delta: np.ndarray
    t: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.delta)

    def subset(self, idx) -> Samples:
        return Samples(self.s[idx], self.delta[idx], self.t[idx], dict(self.meta))

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Samples(np.zeros((0, len(FEATURES))), np.zeros(0), np.zeros(0))
        return Samples(
            np.concatenate([p.s for p in parts]),
            np.concatenate([p.delta for p in parts]),
            np.concatenate([p.t for p in parts]),
            dict(parts[0].meta),
        )


def _valid_support(t_stream: np.ndarray, t_query: np.ndarray, max_gap: float) -> np.ndarray:
    """True where t_query lies within the stream's span and not inside a gap longer than max_gap."""
    if len(t_stream) < 2:
        return np.zeros(len(t_query), dtype=bool)
    i = np.searchsorted(t_stream, t_query, side="right")
    inside = (i > 0) & (i < len(t_stream))
    i = np.clip(i, 1, len(t_stream) - 1)
    ok = (t_stream[i] - t_stream[i - 1]) <= max_gap
    return inside & ok | (t_query == t_stream[-1])


def _nominal_period(t: np.ndarray) -> float:
    d = np.diff(t)
    return float(np.median(d)) if len(d) else 1.0


@dataclass
class Resampled:
    t: np.ndarray  # (M,) common clock [s]
    speed: np.ndarray
    yaw_rate: np.ndarray
    delta: np.ndarray
    valid: np.ndarray  # (M,) bool: every stream has real support here


def resample(log: Log, rate: float = DEFAULT_RATE) -> Resampled:
    """Put speed, yaw rate and steering on one clock at `rate`, linear interpolation, gaps not bridged."""
    imu, spd, steer = log["imu"], log["speed"], log["steering"]
    t0 = max(imu["t"][0], spd["t"][0], steer["t"][0])
    t1 = min(imu["t"][-1], spd["t"][-1], steer["t"][-1])
    if not t1 > t0:
        raise ValueError("the IMU, speed and steering streams do not overlap in time")
    t = np.arange(t0, t1 + 1e-9, 1.0 / rate)
    valid = np.ones(len(t), dtype=bool)
    for stream in (imu, spd, steer):
        valid &= _valid_support(stream["t"], t, GAP_PERIODS * _nominal_period(stream["t"]))
    return Resampled(
        t,
        np.interp(t, spd["t"], spd["speed"]),
        np.interp(t, imu["t"], imu["yaw_rate"]),
        np.interp(t, steer["t"], steer["angle"]),
        valid,
    )


def dead_reckon(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray):
    """Rear-axle trajectory (x, y, psi) from speed and yaw rate, trapezoidal integration from (0, 0, 0)."""
    dt = np.diff(t)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt)])
    vx, vy = speed * np.cos(psi), speed * np.sin(psi)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return x, y, psi


@numba.njit(cache=True)
def window_displacement(x0, y0, psi0, x1, y1, psi1):
    """(d_lat, d_yaw): pose 1 seen from pose 0's frame (lateral left positive); works on arrays too."""
    dx, dy = x1 - x0, y1 - y0
    d_lat = -np.sin(psi0) * dx + np.cos(psi0) * dy
    d_yaw = (psi1 - psi0 + np.pi) % (2.0 * np.pi) - np.pi
    return d_lat, d_yaw


def samples_from_log(log: Log, window: float = DEFAULT_WINDOW, rate: float = DEFAULT_RATE) -> Samples:
    """Eq. (4)-(6): samples (x_k, dx*_k, delta_k) from a log's IMU, speed and steering streams.

    A sample k is kept only if every stream has real support over [t_k, t_k + window] (no gap is bridged).
    """
    if not 0.0 < window <= MAX_WINDOW:  # (NaN too)
        raise ValueError(
            f"window {window} s is not in (0, {MAX_WINDOW:g}] s: the features hold the steering constant "
            "over the window (eq. 4-7), which no drive does for seconds"
        )
    n = int(round(window * rate))
    if n < 1:
        raise ValueError(f"window {window} s is shorter than one sample at {rate} Hz")
    r = resample(log, rate)
    if len(r.t) <= n:
        return Samples(np.zeros((0, len(FEATURES))), np.zeros(0), np.zeros(0), {"window": window})
    x, y, psi = dead_reckon(r.t, r.speed, r.yaw_rate)
    k = np.arange(len(r.t) - n)
    d_lat, d_yaw = window_displacement(x[k], y[k], psi[k], x[k + n], y[k + n], psi[k + n])
    # valid if no invalid resampled point falls in [k, k + n]
    bad = np.concatenate([[0], np.cumsum(~r.valid)])
    ok = (bad[k + n + 1] - bad[k]) == 0
    s = np.column_stack([r.speed[k], r.yaw_rate[k], d_lat, d_yaw])[ok]
    meta = {"window": window, "rate": rate, "source": log.meta.get("source", "")}
    return Samples(s, r.delta[k][ok], r.t[k][ok], meta)


@numba.njit(cache=True)
def path_target(xs, ys, psis, x, y, yaw, s, speed, yaw_rate, rear_offset, window):
    """The policy input when driving (compiled: the policy's control step calls it): (v, r) now, and the
    reference pose `window` ahead at the current speed seen from the rear axle, on the path's arrays xs, ys,
    psis. x, y: centre of gravity [m]; s: its arc length [m]; rear_offset: CoG to rear axle [m]."""
    rx = x - rear_offset * math.cos(yaw)
    ry = y - rear_offset * math.sin(yaw)
    gx, gy, gpsi = pose_at_arrays(xs, ys, psis, s - rear_offset + max(speed, 0.0) * window)
    d_lat, d_yaw = window_displacement(rx, ry, yaw, gx, gy, gpsi)
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = speed, yaw_rate, d_lat, d_yaw
    return out


@numba.njit(cache=True)
def arc_target(xs, ys, psis, x, y, yaw, s, speed, yaw_rate, rear_offset, window, lookahead, min_distance):
    """The amended tracking target (paper Fig. 2), compiled: the pose `window` ahead along the arc that
    rejoins the path.

    From the rear axle, the circle through the path point `lookahead` seconds ahead, but at least
    `min_distance` metres (pure pursuit's arc, curvature kappa = 2 y_L / L^2 with y_L that point's lateral
    offset in the vehicle frame) is a path the vehicle can actually follow; the target is where that arc
    puts the rear axle after `window` seconds at the current speed (`arc_features`). On a path of constant
    curvature with no error the arc is the path itself, so the target equals `path_target`.
    """
    rx = x - rear_offset * math.cos(yaw)
    ry = y - rear_offset * math.sin(yaw)
    v = max(speed, 0.0)
    ahead = max(v * lookahead, min_distance, 1e-3)
    gx, gy, gpsi = pose_at_arrays(xs, ys, psis, s - rear_offset + ahead)
    y_l, _ = window_displacement(rx, ry, yaw, gx, gy, gpsi)
    kappa = 2.0 * y_l / max((gx - rx) ** 2 + (gy - ry) ** 2, 1e-6)
    return arc_features(speed, yaw_rate, kappa, window)


@numba.njit(cache=True)
def arc_features(speed, yaw_rate, kappa, window):
    """The target (v, r, d_lat, d_yaw) of driving an arc of curvature kappa [1/m] for `window` seconds at
    `speed`: d_lat = (1 - cos(kappa a)) / kappa, d_yaw = kappa a, a = v window."""
    a = max(speed, 0.0) * window
    ka = kappa * a
    d_lat = a * ka / 2.0 if abs(ka) < 1e-6 else (1.0 - math.cos(ka)) / kappa
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = speed, yaw_rate, d_lat, ka
    return out


@numba.njit(cache=True)
def arc_features_batch(speed, yaw_rate, kappa, window):
    """`arc_features` for arrays of speed, yaw rate and curvature: (N, 4)."""
    out = np.empty((len(speed), 4))
    for k in range(len(speed)):
        out[k] = arc_features(speed[k], yaw_rate[k], kappa[k], window)
    return out


@numba.njit(cache=True)
def predicted_pose(x, y, course, s, speed, yaw_rate, horizon):
    """(x, y, course, s) of a point moving along `course` at `speed`, turning at `yaw_rate`, `horizon`
    seconds from now: a circular arc, whose chord is v h sinc(r h / 2) long at the mean course; s is
    advanced by v h. The controller applies it to the rear axle (delay compensation, see
    `llpl.policy.controller`)."""
    v = max(speed, 0.0)
    half = 0.5 * yaw_rate * horizon
    chord = v * horizon * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
    heading = course + half
    return x + chord * math.cos(heading), y + chord * math.sin(heading), course + 2.0 * half, s + v * horizon


@numba.njit(cache=True)
def course_slip(px, py, pyaw, x, y, yaw, previous):
    """The rear axle's slip angle [rad]: heading minus course, the course being the direction in which the
    rear axle moved from (px, py) to (x, y) and the heading the mean of pyaw and yaw. `previous` is kept
    when it moved less than a millimetre (standing still, or the first step)."""
    dx, dy = x - px, y - py
    if dx * dx + dy * dy < 1e-6:
        return previous
    mean_yaw = pyaw + 0.5 * ((yaw - pyaw + np.pi) % (2.0 * np.pi) - np.pi)
    return (mean_yaw - math.atan2(dy, dx) + np.pi) % (2.0 * np.pi) - np.pi
