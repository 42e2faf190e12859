"""What a log covers, the summary `llpl inspect` shows: time per (speed, curvature) bin and per steering
bin. (Training splits whole time blocks off for validation: `llpl.learn.imitation.block_split`.)"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from llpl.data.features import DEFAULT_RATE, resample
from llpl.types import Log

MIN_SPEED = 1.0  # below this [m/s] curvature = r / v is meaningless and is not counted
SPEED_EDGES = np.arange(0.0, 27.5, 2.5)  # [m/s]
CURVATURE_EDGES = np.array(
    [-0.3, -0.1, -0.05, -0.02, -0.01, -0.004, 0.004, 0.01, 0.02, 0.05, 0.1, 0.3]
)  # [1/m]
STEERING_EDGES = np.linspace(-0.6, 0.6, 25)  # [rad]; the two outer bins also hold the angles beyond them


@dataclass
class Coverage:
    """What a log covers: time [s] per (speed, curvature) bin and per steering bin, on the common clock."""

    speed_edges: np.ndarray  # (S+1,) [m/s]
    curvature_edges: np.ndarray  # (K+1,) [1/m]
    speed_curvature: np.ndarray  # (S, K) time [s]; curvature = yaw rate / speed
    steering_edges: np.ndarray  # (D+1,) [rad]
    steering: np.ndarray  # (D,) time [s]; the outer bins count every angle beyond the edges too
    duration: float  # span of the log [s]
    usable: float  # time with every stream present (gaps excluded) [s]
    moving: float  # usable time above MIN_SPEED [s]
    gaps: list = field(default_factory=list)  # (stream, t_start, t_end) of each gap
    outside: float = 0.0  # usable moving time outside the histogram's range [s]

    @property
    def occupied(self) -> float:
        """Fraction of the (speed x curvature) bins with at least one second of driving."""
        return float(np.mean(self.speed_curvature >= 1.0))


def coverage(log: Log, rate: float = DEFAULT_RATE) -> Coverage:
    """The coverage summary of a log's IMU, speed and steering streams (gaps excluded)."""
    r = resample(log, rate)
    dt = 1.0 / rate
    v, yr, delta = r.speed[r.valid], r.yaw_rate[r.valid], r.delta[r.valid]
    moving = v > MIN_SPEED
    kappa = yr[moving] / v[moving]  # (M,) curvature [1/m]
    h, _, _ = np.histogram2d(v[moving], kappa, bins=[SPEED_EDGES, CURVATURE_EDGES])
    # clipped into the outer bins: angles beyond +-0.6 rad (the BMW's limit is 1.07) had been left out, and
    # the shares `llpl inspect` prints were of the rest
    hs, _ = np.histogram(np.clip(delta, STEERING_EDGES[0], STEERING_EDGES[-1]), bins=STEERING_EDGES)
    gaps = []
    validation = log.meta.get("validation", {})
    for g in validation.get("gaps", []):
        gaps.append((g["stream"], g["t_start"], g["t_end"]))
    return Coverage(
        speed_edges=SPEED_EDGES.copy(),
        curvature_edges=CURVATURE_EDGES.copy(),
        speed_curvature=h * dt,
        steering_edges=STEERING_EDGES.copy(),
        steering=hs * dt,
        duration=log.duration,
        usable=float(r.valid.sum() * dt),
        moving=float(moving.sum() * dt),
        gaps=gaps,
        outside=float(moving.sum() * dt - h.sum() * dt),
    )
