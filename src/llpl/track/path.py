"""A reference path sampled at uniform arc length, with cheap incremental projection.

Conventions: positions in a fixed world frame [m], heading psi [rad] counter-clockwise from x, curvature
kappa [1/m] positive to the left. Lateral error e_lat is positive when the vehicle is to the LEFT of the
path; heading error e_psi = wrap(yaw - psi_path). Projection keeps an index hint so that one control step
searches a small window around the last match instead of the whole path.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np

from llpl.types import Observation

DS = 0.1  # arc-length resolution of the sampled path [m]
MAX_SPEED = 70.0  # [m/s] (252 km/h): a speed profile beyond it is a unit error, not a road


@numba.njit(cache=True)
def _segment(xs, ys, px, py, i):
    """(t, squared distance) of the point on segment i nearest to (px, py)."""
    dx = xs[i + 1] - xs[i]
    dy = ys[i + 1] - ys[i]
    l2 = dx * dx + dy * dy
    t = ((px - xs[i]) * dx + (py - ys[i]) * dy) / l2
    t = min(max(t, 0.0), 1.0)
    qx = xs[i] + t * dx - px
    qy = ys[i] + t * dy - py
    return t, qx * qx + qy * qy


@numba.njit(cache=True)
def _project(xs, ys, px, py, hint, window, chord):
    """Nearest segment to (px, py) among segments [hint - window, hint + window]; returns (i, t, e).

    i: segment start index (the lowest on a tie), t in [0, 1] along the segment, e: signed lateral distance
    (left positive). `chord` bounds every segment's length [m]. Exact, but it does not visit every segment:
    sweeping away from the hint, a point at distance d from sample i cannot have a segment within
    d - k * chord among the k segments after i (triangle inequality), so those whose bound exceeds the
    best distance found so far are skipped (with a 1e-9 m margin for rounding).
    """
    n = xs.shape[0]
    lo = max(0, hint - window)
    hi = min(n - 1, hint + window)  # segments lo .. hi - 1
    start = min(max(hint, lo), hi - 1)
    best_i, best_t, best_d2 = lo, 0.0, 1e300
    best_d = 1e300
    for direction in (1, -1):
        i = start if direction == 1 else start - 1
        while lo <= i < hi:
            t, d2 = _segment(xs, ys, px, py, i)
            if d2 < best_d2 or (d2 == best_d2 and i < best_i):
                best_i, best_t, best_d2 = i, t, d2
                best_d = np.sqrt(d2)
            # distance to the sample the sweep leaves from: bounds the next segments' distances
            j = i + 1 if direction == 1 else i
            dv = np.sqrt((px - xs[j]) ** 2 + (py - ys[j]) ** 2)
            q = (dv - best_d - 1e-9) / chord if chord > 0.0 else 0.0
            i += direction * (int(min(q, 1e9)) - 2 if q > 3.0 else 1)
    dx = xs[best_i + 1] - xs[best_i]
    dy = ys[best_i + 1] - ys[best_i]
    cross = dx * (py - ys[best_i]) - dy * (px - xs[best_i])
    e = np.sqrt(best_d2)
    return best_i, best_t, e if cross >= 0 else -e


@numba.njit(cache=True)
def _project_pose(xs, ys, ss, psis, px, py, yaw, hint, window, chord):
    """`_project` plus arc length, path heading and the wrapped heading error."""
    i, t, e = _project(xs, ys, px, py, hint, window, chord)
    s = ss[i] + t * (ss[i + 1] - ss[i])
    psi = psis[i] + t * (psis[i + 1] - psis[i])
    e_psi = (yaw - psi + np.pi) % (2.0 * np.pi) - np.pi
    return i, s, e, e_psi, psi


@numba.njit(cache=True)
def pose_at_arrays(xs, ys, psis, s):
    """(x, y, psi) at arc length s of a path sampled every DS metres (clamped), linear interpolation."""
    n = xs.shape[0]
    s = min(max(s, 0.0), (n - 1) * DS)
    i = min(int(s / DS), n - 2)
    t = (s - i * DS) / DS
    return (
        xs[i] + t * (xs[i + 1] - xs[i]),
        ys[i] + t * (ys[i + 1] - ys[i]),
        psis[i] + t * (psis[i + 1] - psis[i]),
    )


class Projection(NamedTuple):
    index: int  # segment index (use as the next hint)
    s: float  # arc length of the foot point [m]
    e_lat: float  # signed lateral error, left positive [m]
    e_psi: float  # heading error wrap(yaw - psi_path) [rad]
    kappa: float  # path curvature at the foot point [1/m]
    psi: float  # path heading at the foot point [rad]


@dataclass(frozen=True, eq=False)
class Path:
    """A reference path sampled every DS metres; build with `Path.from_points`."""

    x: np.ndarray  # (N,) [m]
    y: np.ndarray  # (N,) [m]
    s: np.ndarray  # (N,) arc length [m]
    psi: np.ndarray  # (N,) heading [rad], unwrapped
    kappa: np.ndarray  # (N,) curvature [1/m]
    speed: np.ndarray  # (N,) reference speed [m/s]
    half_width: np.ndarray  # (N,) half of the drivable lane width [m]
    section: np.ndarray  # (N,) int section index into `sections`
    sections: tuple[str, ...] = ("all",)
    name: str = "path"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        # the projection and the pose lookup read segment i + 1: a path needs one segment
        if len(self.s) < 2:
            raise ValueError(
                f"a path needs at least 2 samples ({DS} m apart), got {len(self.s)}: it is shorter than "
                f"{DS} m (coordinates in metres? latitude/longitude must be projected first)"
            )

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_points(
        cls,
        x,
        y,
        speed=None,
        section=None,
        half_width=None,
        name: str = "path",
        smooth: float = 0.0,
    ) -> Path:
        """Resample waypoints to uniform arc length with a cubic spline; heading and curvature come from
        the spline's derivatives. `speed`, `section` and `half_width` may be per-waypoint arrays or scalars.
        `smooth` > 0 applies a smoothing spline (useful for recorded, noisy waypoints)."""
        from scipy.interpolate import CubicSpline, make_splrep

        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
            raise ValueError("a path needs at least two (x, y) waypoints of equal length")
        d = np.hypot(np.diff(x), np.diff(y))
        if np.any(d <= 1e-9):
            raise ValueError(f"duplicate consecutive waypoints at index {int(np.argmax(d <= 1e-9)) + 1}")
        u = np.concatenate([[0.0], np.cumsum(d)])
        if smooth > 0:
            sx = make_splrep(u, x, s=smooth * len(u))
            sy = make_splrep(u, y, s=smooth * len(u))
        else:
            sx, sy = CubicSpline(u, x), CubicSpline(u, y)
        # the chord length is close to arc length at our waypoint spacing; re-measure on a fine grid
        fine = np.linspace(0.0, u[-1], max(int(u[-1] / (DS / 4)), 8))
        fx, fy = sx(fine), sy(fine)
        sf = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(fx), np.diff(fy)))])
        s = np.arange(0.0, sf[-1], DS)
        uu = np.interp(s, sf, fine)
        px, py = sx(uu), sy(uu)
        dx, dy = sx(uu, 1), sy(uu, 1)
        ddx, ddy = sx(uu, 2), sy(uu, 2)
        psi = np.unwrap(np.arctan2(dy, dx))
        kappa = (dx * ddy - dy * ddx) / np.power(dx * dx + dy * dy, 1.5)

        def per_point(values, default, dtype=float, kind="linear"):
            if values is None:
                return np.full(len(s), default, dtype=dtype)
            values = np.asarray(values)
            if values.ndim == 0:
                return np.full(len(s), values, dtype=dtype)
            if kind == "previous":
                idx = np.clip(np.searchsorted(u, uu, side="right") - 1, 0, len(u) - 1)
                return values[idx].astype(dtype)
            return np.interp(uu, u, values.astype(float)).astype(dtype)

        labels: tuple[str, ...] = ("all",)
        sec = np.zeros(len(s), dtype=np.int64)
        if section is not None:
            section = np.asarray(section).astype(str)
            labels = tuple(dict.fromkeys(section.tolist()))
            codes = np.array([labels.index(v) for v in section])
            sec = per_point(codes, 0, np.int64, kind="previous")
        return cls(
            x=px,
            y=py,
            s=s,
            psi=psi,
            kappa=kappa,
            speed=per_point(speed, 10.0),
            half_width=per_point(half_width, 1.75),
            section=sec,
            sections=labels,
            name=name,
        )

    def with_speed(self, speed: float) -> Path:
        """The same path driven at one constant speed [m/s] (> 0: the simulation advances along it)."""
        if not 0 < speed < MAX_SPEED:  # (NaN too)
            raise ValueError(f"speed must be in (0, {MAX_SPEED:g}) m/s, got {speed}")
        return replace(self, speed=np.full_like(self.speed, float(speed)))

    # ---------------------------------------------------------------- queries
    @property
    def length(self) -> float:
        return float(self.s[-1])

    def __len__(self) -> int:
        return len(self.s)

    def project(self, px: float, py: float, yaw: float, hint: int = -1, window: int = 200) -> Projection:
        """Project a pose. With hint < 0 the whole path is searched (use once, at the start)."""
        if hint < 0:
            hint, window = len(self.s) // 2, len(self.s)
        chord = self.chord
        i, s, e, e_psi, psi = _project_pose(
            self.x, self.y, self.s, self.psi, px, py, yaw, hint, window, chord
        )
        return Projection(i, s, e, e_psi, float(self.kappa[i]), psi)

    @cached_property
    def chord(self) -> float:
        """The longest segment [m] (about DS): bounds distances for the projection's search."""
        return float(np.max(np.hypot(np.diff(self.x), np.diff(self.y)))) if len(self.x) > 1 else 0.0

    def index_at(self, s: float) -> int:
        return int(min(max(s / DS, 0), len(self.s) - 1))

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, psi) at arc length s (clamped to the path), linear interpolation."""
        return pose_at_arrays(self.x, self.y, self.psi, float(s))

    def observe(self, t, x, y, yaw, speed, yaw_rate, steer, accel_x=0.0, accel_y=0.0, hint: int = -1):
        """The `Observation` a controller takes, from a vehicle's own pose (centre of gravity, from its
        localisation) and sensors (wheel speed, IMU yaw rate and accelerations, steering angle): the pose
        projected onto this path. Pass the last observation's `index` as `hint` (-1 searches the whole
        path: once, at the start). What a vehicle's control loop calls every step instead of the simulator."""
        p = self.project(x, y, yaw, hint)
        i = p.index
        return Observation(float(t), float(x), float(y), float(yaw), float(speed), float(yaw_rate),
                           float(accel_x), float(accel_y), float(steer), p.s, p.e_lat, p.e_psi, p.kappa,
                           float(self.speed[i]), int(self.section[i]), i, self)  # fmt: skip

    def section_range(self, label: str) -> tuple[float, float]:
        """Arc-length interval [s0, s1] of a section label."""
        k = self.sections.index(label)
        idx = np.flatnonzero(self.section == k)
        return float(self.s[idx[0]]), float(self.s[idx[-1]])

    def sub_path(self, s0: float, s1: float, name: str | None = None) -> Path:
        """The part between arc lengths s0 and s1, arc length restarting at 0."""
        i0, i1 = self.index_at(s0), self.index_at(s1) + 1
        sl = slice(i0, i1)
        return replace(
            self,
            x=self.x[sl],
            y=self.y[sl],
            s=self.s[sl] - self.s[i0],
            psi=self.psi[sl],
            kappa=self.kappa[sl],
            speed=self.speed[sl],
            half_width=self.half_width[sl],
            section=self.section[sl],
            name=name or self.name,
        )
