"""Classical geometric path trackers: pure pursuit and Stanley.

Both are `Controller`s (obs -> steering angle [rad]) and use the vehicle's geometry only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from llpl.track.path import DS
from llpl.types import Observation
from llpl.vehicle.params import Vehicle


@dataclass(frozen=True)
class StanleyConfig:
    k: float = 1.5  # cross-track gain [1/s]
    k_soft: float = 1.0  # softening speed [m/s], keeps the gain finite at standstill
    k_yaw_rate: float = 0.05  # yaw-rate damping [s] (Hoffmann et al. 2007, sec. IV)
    feedforward: bool = True  # add the curvature feed-forward atan(L kappa)


class Stanley:
    """Stanley controller (Hoffmann et al., 2007): heading error plus atan(k e_fa / v) at the front axle."""

    def __init__(self, vehicle: Vehicle, config: StanleyConfig = StanleyConfig()):
        self.c = config
        self.lf = vehicle.p.a  # CoG to front axle [m]
        self.wheelbase = vehicle.wheelbase
        self.limit = vehicle.steer_max
        # the reference controller of the loop benchmark: settings as plain floats, the path's curvature as
        # a list (read once per path), the observation unpacked at once, min/max as comparisons (in the
        # order Python's builtins compare, NaN included): 2.5 -> 1.3 us a step, the same commands
        self._gains = (config.k, config.k_soft, config.k_yaw_rate, config.feedforward)
        self._preview = int(self.lf / DS)  # the front axle's index offset from the CoG's projection
        self._path, self._kappa, self._last = None, [], 0

    def __call__(self, obs: Observation) -> float:
        k, k_soft, k_yaw_rate, feedforward = self._gains
        _, _, _, _, speed, yaw_rate, _, _, _, _, e_lat, e_psi, _, _, _, index, path = obs
        if path is not self._path:
            self._path, self._kappa = path, path.kappa.tolist()
            self._last = len(self._kappa) - 1
        # cross-track error of the front axle from the CoG's projection: e_fa = e + l_f sin(e_psi), exact
        # on a straight and within l_f^2 kappa / 2 (a few mm here) on the curves of our tracks
        e_fa = e_lat + self.lf * math.sin(e_psi)
        i = index + self._preview
        kappa = self._kappa[self._last if self._last < i else i]  # min(i, last)
        v = 0.0 if 0.0 > speed else speed  # max(speed, 0)
        delta = -e_psi - math.atan2(k * e_fa, k_soft + v)
        if feedforward:
            delta += math.atan(self.wheelbase * kappa)
        # damp the yaw rate towards the path's (v * kappa)
        delta -= k_yaw_rate * (yaw_rate - v * kappa)
        limit = self.limit
        # from a NaN or Inf input: no command (a policy's safety filter holds the last; Simulation raises)
        if not -math.inf < delta < math.inf:
            return math.nan
        delta = delta if delta < limit else limit  # min(limit, delta)
        return delta if delta > -limit else -limit  # max(-limit, .)


@dataclass(frozen=True)
class PurePursuitConfig:
    k_lookahead: float = 0.8  # look-ahead time gain: L_d = k v + L_min [s]
    min_lookahead: float = 4.0  # [m]


class PurePursuit:
    """Pure pursuit from the rear axle with a speed-dependent look-ahead distance."""

    def __init__(self, vehicle: Vehicle, config: PurePursuitConfig = PurePursuitConfig()):
        self.c = config
        self.lr = vehicle.p.b  # CoG to rear axle [m]
        self.wheelbase = vehicle.wheelbase
        self.limit = vehicle.steer_max

    def __call__(self, obs: Observation) -> float:
        rx = obs.x - self.lr * math.cos(obs.yaw)
        ry = obs.y - self.lr * math.sin(obs.yaw)
        ld = self.c.k_lookahead * max(obs.speed, 0.0) + self.c.min_lookahead
        # the point at distance ~ld ahead along the path (from the projection of the rear axle)
        gx, gy, _ = obs.path.pose_at(obs.s - self.lr + ld)
        dx, dy = gx - rx, gy - ry
        alpha = math.atan2(dy, dx) - obs.yaw
        dist = math.hypot(dx, dy)
        delta = math.atan2(2.0 * self.wheelbase * math.sin(alpha), max(dist, 1e-3))
        # from a NaN or Inf input: no command (a policy's safety filter holds the last; Simulation raises)
        if not math.isfinite(delta):
            return math.nan
        return max(-self.limit, min(self.limit, delta))
