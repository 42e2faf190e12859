"""Datasets from logs: train/validation split by time blocks, standardisation statistics, and the coverage
summary that `llpl inspect` shows.

Why time blocks: samples 10 ms apart are nearly identical and their windows overlap, so a shuffled split
puts near-copies of every validation sample into the training set and the validation loss says nothing
about generalisation. Whole blocks of driving go to one side, and a guard of one window is dropped at
each block boundary so that no training window overlaps a validation window.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from llpl.data.features import DEFAULT_RATE, Samples, resample
from llpl.types import Log

MIN_SPEED = 1.0  # below this [m/s] curvature = r / v is meaningless and is not counted
SPEED_EDGES = np.arange(0.0, 27.5, 2.5)  # [m/s]
CURVATURE_EDGES = np.array(
    [-0.3, -0.1, -0.05, -0.02, -0.01, -0.004, 0.004, 0.01, 0.02, 0.05, 0.1, 0.3]
)  # [1/m]
STEERING_EDGES = np.linspace(-0.6, 0.6, 25)  # [rad]


def split_by_time(
    samples: Samples, val_fraction: float = 0.2, block: float = 30.0, rng: np.random.Generator | None = None
) -> tuple[Samples, Samples]:
    """Split into (train, validation) by blocks of `block` seconds; a random `val_fraction` of the blocks
    (at least one) is validation. Samples within one window (meta['window']) of a block boundary between
    the two sides are dropped from both."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if len(samples) == 0:
        return samples, samples
    rng = rng or np.random.default_rng(0)
    t = samples.t
    b = np.floor((t - t[0]) / block).astype(int)  # (N,) block index
    blocks = np.unique(b)
    if len(blocks) < 2:
        raise ValueError(f"{t[-1] - t[0]:.1f} s of samples is less than two blocks of {block} s")
    n_val = max(1, int(round(val_fraction * len(blocks))))
    val_blocks = rng.choice(blocks, n_val, replace=False)
    is_val = np.isin(b, val_blocks)
    window = float(samples.meta.get("window", 0.0))
    # guard: drop a sample if the other side has a sample within one window after or before it
    order = np.argsort(t)
    ts, vs = t[order], is_val[order]
    change = np.flatnonzero(vs[1:] != vs[:-1])  # last index before each side change
    guard = np.zeros(len(t), dtype=bool)
    for c in change:
        boundary = 0.5 * (ts[c] + ts[c + 1])
        guard |= np.abs(t - boundary) < window
    keep = ~guard
    return samples.subset(keep & ~is_val), samples.subset(keep & is_val)


def fit_standardisation(samples: Samples, floor: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) per feature over the (training) samples, std floored so constant features stay finite."""
    if len(samples) == 0:
        raise ValueError("cannot fit a standardisation on zero samples")
    return samples.s.mean(axis=0), np.maximum(samples.s.std(axis=0), floor)


@dataclass
class Coverage:
    """What a log covers: time [s] per (speed, curvature) bin and per steering bin, on the common clock."""

    speed_edges: np.ndarray  # (S+1,) [m/s]
    curvature_edges: np.ndarray  # (K+1,) [1/m]
    speed_curvature: np.ndarray  # (S, K) time [s]; curvature = yaw rate / speed
    steering_edges: np.ndarray  # (D+1,) [rad]
    steering: np.ndarray  # (D,) time [s]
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
    hs, _ = np.histogram(delta, bins=STEERING_EDGES)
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
