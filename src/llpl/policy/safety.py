"""The safety filter: the last, fixed (never learned) layer between a policy and the steering actuator.

Per control step, in this order:
1. a NaN or Inf command is replaced by the previous output and flagged (`nan`);
2. the angle limit |delta| <= steer_max [rad];
3. the rate limit |delta - delta_prev| <= rate_max * dt [rad per step];
plus an out-of-distribution flag for the *input*, the standardised features z, raised when z is
- beyond the training range of any feature by more than `margin`: z_i outside [z_lo_i - margin, z_hi_i +
  margin]; or
- farther than `margin` from everything the policy learned from, jointly: no cell of the policy's coverage
  grid (`Normaliser.cells`, edges of `CELL` std) that holds a training sample lies within `margin` of z's
  cell (`Coverage`). Inside the range's box a request can still lie far from every sample: a speed, yaw
  rate and arc that the demonstration never held together. Cell to cell, the distance is that between the
  samples to within one cell diagonal (2 CELL = 0.5 std, 4 features);
- not finite.
The controller decides what a flag means (hand over to a fallback).

The math is pure functions (`limit_command`, `out_of_distribution`); `SafetyFilter` only keeps the previous
output. Cost: a few comparisons and one table lookup, about a microsecond a step (one small result object
and the standardised input's few temporaries); the coverage's table is built once per policy
(`Coverage.of`, milliseconds), not per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from llpl.policy.mlp import CELL

# the largest out-of-distribution margin [std]. The coverage table's cost grows with margin^4 (its dilation
# visits every learned cell times every cell within the margin): for a 10-minute demonstration's 1241 cells
# 0.01 s at the default 1 std, 0.55 s at 3, 1.8-3.8 s at 4, 16 s at 6 (hand-run); inf overflowed, 1e3 ran
# out of memory. At 4 std the covered cells already fill over half of the table (9.4 of 16.8 M).
MAX_OOD_MARGIN = 4.0


@dataclass(frozen=True)
class SafetyConfig:
    steer_max: float  # angle limit [rad]
    rate_max: float  # rate limit [rad/s]
    dt: float = 0.01  # control period [s]
    ood_margin: float = 1.0  # distance allowed beyond each feature's range and from all learned samples [std]
    # after a step out of distribution a fallback keeps the command until the input has been back in it for
    # this long [s] (0: the policy takes over again at the first step in distribution); see `Handover`
    fallback_hold: float = 0.2
    # a vehicle this far beside the path [m] is out of distribution whatever its request looks like: from
    # hundreds of metres off (a localisation jump, a wrong map) the arc back to the path is nearly straight
    # and would pass as a demonstrated request (the simulator abandons a run as lost at the same 8 m)
    max_offset: float = 8.0

    def __post_init__(self):
        if not (self.steer_max > 0 and self.rate_max > 0 and self.dt > 0):
            raise ValueError("safety limits steer_max, rate_max, dt must be > 0")
        if not 0 <= self.ood_margin <= MAX_OOD_MARGIN:
            raise ValueError(f"ood_margin must be in [0, {MAX_OOD_MARGIN}] std, not {self.ood_margin}")
        if not self.max_offset > 0:
            raise ValueError(f"max_offset must be > 0 [m], not {self.max_offset}")
        if not (self.fallback_hold >= 0 and math.isfinite(self.fallback_hold)):
            raise ValueError(f"fallback_hold must be a finite time >= 0 [s], not {self.fallback_hold}")

    @staticmethod
    def for_vehicle(
        vehicle, dt: float = 0.01, ood_margin: float = 1.0, fallback_hold: float = 0.2
    ) -> SafetyConfig:
        return SafetyConfig(vehicle.steer_max, vehicle.steer_v_max, dt, ood_margin, fallback_hold)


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


TABLE_REACH = 8.0  # the coverage table's extent on either side of the mean [std]


@dataclass(frozen=True)
class Coverage:
    """The coverage grid dilated by a margin, as a dense table over the cells' bounding box: `mask[c]` is 1
    where cell c (C order within `shape`, starting at cell `first`) lies within the margin of a learned
    cell. Empty (`NONE`): no cells known, the flag has the range only."""

    mask: np.ndarray  # (prod(shape),) uint8
    first: np.ndarray  # (4,) int64: the box's first cell index of each feature
    shape: np.ndarray  # (4,) int64

    @staticmethod
    def of(cells: np.ndarray | None, margin: float) -> Coverage:
        """From a normaliser's `cells` (None: `NONE`; on the grid of `CELL`) and the margin [std]. The table
        spans at most `TABLE_REACH` std on either side of the mean (a request beyond is out of distribution):
        at most (2 TABLE_REACH / CELL)^4 bytes, 16.8 MB; a 10-minute demonstration's takes 0.9 MB. The margin
        is at most `MAX_OOD_MARGIN` (its cost grows with margin^4)."""
        if not 0 <= margin <= MAX_OOD_MARGIN:
            raise ValueError(f"coverage margin must be in [0, {MAX_OOD_MARGIN}] std, not {margin}")
        if cells is None or len(cells) == 0:
            return NONE
        reach = int(math.floor(margin / CELL + 1e-9))  # whole cells within the margin
        r = np.arange(-reach, reach + 1)
        offsets = np.stack(np.meshgrid(*[r] * cells.shape[1], indexing="ij"), -1).reshape(-1, cells.shape[1])
        offsets = offsets[(offsets**2).sum(axis=1) * CELL**2 <= margin**2 + 1e-9]
        c = cells.astype(np.int64)
        limit = int(round(TABLE_REACH / CELL))
        first = np.maximum(c.min(axis=0) - reach, -limit)
        shape = np.minimum(c.max(axis=0) + reach, limit - 1) - first + 1
        if np.any(shape <= 0):  # every learned cell beyond the table's reach: nothing covered
            return Coverage(np.zeros(1, np.uint8), first, np.ones_like(shape))
        mask = np.zeros(int(np.prod(shape)), dtype=np.uint8)
        _mark(c - first, offsets.astype(np.int64), shape, mask)
        return Coverage(mask, first, shape)


NONE = Coverage(np.zeros(0, np.uint8), np.zeros(4, np.int64), np.zeros(4, np.int64))


@numba.njit(cache=True, nogil=True)
def _mark(cells, offsets, shape, mask):
    """mask[cell + offset] = 1 for every cell and offset that falls inside the box (indices relative to
    it). Without the GIL: a background updater building a new policy's table does not hold up the control
    thread for the milliseconds it takes."""
    n = shape.size
    for i in range(cells.shape[0]):
        for j in range(offsets.shape[0]):
            idx = 0
            for d in range(n):
                k = cells[i, d] + offsets[j, d]
                if k < 0 or k >= shape[d]:
                    idx = -1
                    break
                idx = idx * shape[d] + k
            if idx >= 0:
                mask[idx] = 1


@numba.njit(cache=True)
def covered(z, mask, first, shape, cell):
    """Whether the cell of z lies within the margin of a learned cell (`Coverage`); True without cells."""
    if mask.size == 0:
        return True
    idx = 0
    for d in range(shape.size):
        k = int(math.floor(z[d] / cell)) - first[d]
        if k < 0 or k >= shape[d]:
            return False
        idx = idx * shape[d] + k
    return mask[idx] != 0


@numba.njit(cache=True)
def out_of_distribution(z, z_lo, z_hi, margin, mask, first, shape, cell):
    """True when a standardised feature lies beyond the training range by more than `margin`, when z lies
    farther than `margin` from every learned cell (`Coverage`: mask, first, shape), or is not finite."""
    if not np.isfinite(z).all():
        return True
    if np.any(z < z_lo - margin) or np.any(z > z_hi + margin):
        return True
    return not covered(z, mask, first, shape, cell)


class SafetyFilter:
    """Stateful wrapper: remembers the previous output; counts flags for the run's statistics."""

    def __init__(self, config: SafetyConfig, initial: float = 0.0):
        self.config = config
        self.step_max = config.rate_max * config.dt  # [rad per control step]
        self.reset(initial)

    def reset(self, initial: float = 0.0) -> None:
        m = self.config.steer_max
        self.prev = min(max(float(initial), -m), m) if math.isfinite(initial) else 0.0
        self.counts = {"steps": 0, "nan": 0, "angle_limited": 0, "rate_limited": 0, "ood": 0, "fallback": 0,
                       "handovers": 0}  # fmt: skip

    def __call__(self, raw: float) -> SafetyResult:
        r = limit_command(raw, self.prev, self.config.steer_max, self.step_max)
        self.prev = r.command
        c = self.counts
        c["steps"] += 1
        c["nan"] += r.nan
        c["angle_limited"] += r.angle_limited
        c["rate_limited"] += r.rate_limited
        return r


class Handover:
    """Who steers, policy or fallback, debounced: an out-of-distribution step hands over to the fallback at
    once, and the policy takes over again only after `hold_steps` consecutive steps in distribution. Without
    it a request on the edge of what the policy learned flips the command source step by step (the 15/20 m/s
    demonstration's policy on the DLC at 12 m/s: 13 switches in 19 s, some a single step apart), and each flip
    jumps between two controllers' commands, which the rate limit then smooths into a wobble."""

    def __init__(self, hold_steps: int):
        self.hold_steps = int(hold_steps)
        self.reset()

    def reset(self) -> None:
        self.left = 0  # steps the fallback keeps the command for (0: the policy steers)

    def __call__(self, ood: bool) -> tuple[bool, bool]:
        """(the fallback steers this step, it took over at this step) for this step's flag."""
        was = self.left > 0
        if ood:
            self.left = self.hold_steps + 1
        elif self.left > 0:
            self.left -= 1
        return self.left > 0, self.left > 0 and not was
