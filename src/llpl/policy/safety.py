"""The safety filter: the last, fixed (never learned) layer between a policy and the steering actuator.

Per control step, in this order:
1. a NaN or Inf command is replaced by the previous output and flagged (`nan`);
2. the angle limit |delta| <= steer_max [rad];
3. the rate limit |delta - delta_prev| <= rate_max * dt [rad per step];
plus an out-of-distribution flag for the *input*: a standardised feature z_i outside the training range
[z_lo_i - margin, z_hi_i + margin]. The controller decides what a flag means (hand over to a fallback).

The math is pure functions (`limit_command`, `out_of_distribution`); `SafetyFilter` only keeps the previous
output. Cost: a few comparisons, no allocation on the hot path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np


@dataclass(frozen=True)
class SafetyConfig:
    steer_max: float  # angle limit [rad]
    rate_max: float  # rate limit [rad/s]
    dt: float = 0.01  # control period [s]
    ood_margin: float = 1.0  # allowed excursion beyond the training range [standardised units]

    def __post_init__(self):
        if not (self.steer_max > 0 and self.rate_max > 0 and self.dt > 0 and self.ood_margin >= 0):
            raise ValueError("safety limits steer_max, rate_max, dt must be > 0 and ood_margin >= 0")

    @staticmethod
    def for_vehicle(vehicle, dt: float = 0.01, ood_margin: float = 1.0) -> SafetyConfig:
        return SafetyConfig(vehicle.steer_max, vehicle.steer_v_max, dt, ood_margin)


class SafetyResult(NamedTuple):
    command: float  # what goes to the actuator [rad]
    nan: bool  # the raw command was NaN or Inf and the previous value was held
    angle_limited: bool
    rate_limited: bool


def limit_command(raw: float, prev: float, steer_max: float, step_max: float) -> SafetyResult:
    """Steps 1-3 above. prev: the previous output [rad] (itself within the angle limit)."""
    if not math.isfinite(raw):
        return SafetyResult(prev, True, False, False)
    cmd, angle = raw, False
    if cmd > steer_max:
        cmd, angle = steer_max, True
    elif cmd < -steer_max:
        cmd, angle = -steer_max, True
    rate = False
    if cmd > prev + step_max:
        cmd, rate = prev + step_max, True
    elif cmd < prev - step_max:
        cmd, rate = prev - step_max, True
    return SafetyResult(cmd, False, angle, rate)


@numba.njit(cache=True)
def out_of_distribution(z: np.ndarray, z_lo: np.ndarray, z_hi: np.ndarray, margin: float) -> bool:
    """True when any standardised feature lies beyond the training range by more than `margin`, or is not
    finite."""
    if not np.isfinite(z).all():
        return True
    return np.any(z < z_lo - margin) or np.any(z > z_hi + margin)


class SafetyFilter:
    """Stateful wrapper: remembers the previous output; counts flags for the run's statistics."""

    def __init__(self, config: SafetyConfig, initial: float = 0.0):
        self.config = config
        self.step_max = config.rate_max * config.dt  # [rad per control step]
        self.reset(initial)

    def reset(self, initial: float = 0.0) -> None:
        m = self.config.steer_max
        self.prev = min(max(float(initial), -m), m) if math.isfinite(initial) else 0.0
        self.counts = {"steps": 0, "nan": 0, "angle_limited": 0, "rate_limited": 0, "ood": 0, "fallback": 0}

    def __call__(self, raw: float) -> SafetyResult:
        r = limit_command(raw, self.prev, self.config.steer_max, self.step_max)
        self.prev = r.command
        c = self.counts
        c["steps"] += 1
        c["nan"] += r.nan
        c["angle_limited"] += r.angle_limited
        c["rate_limited"] += r.rate_limited
        return r
