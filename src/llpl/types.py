"""Shared types: the controller protocol, the observation a controller sees, and the multi-rate log."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from llpl.track.path import Path


class Observation(NamedTuple):
    """What a controller sees at one control step (all SI units, REP-103/145 conventions).

    Pose comes from localisation (ground truth in simulation); the rest from the latest sensor samples
    (IMU at 100 Hz, wheel speed, steering angle at 10 Hz). Path-relative errors are the projection of the
    pose onto the reference path (see llpl.track.path).
    """

    t: float  # time [s]
    x: float  # position of the centre of gravity [m]
    y: float
    yaw: float  # [rad]
    speed: float  # wheel-speed sensor [m/s]
    yaw_rate: float  # IMU [rad/s]
    accel_x: float  # IMU, body frame [m/s^2]
    accel_y: float  # IMU, body frame, left positive [m/s^2]
    steer: float  # steering-angle sensor [rad] (10 Hz, held between samples)
    s: float  # arc length of the projection [m]
    e_lat: float  # lateral error, left positive [m]
    e_psi: float  # heading error [rad]
    kappa: float  # path curvature at s [1/m]
    v_ref: float  # reference speed at s [m/s]
    section: int  # index into path.sections
    index: int  # projection index (hint for further projections)
    path: Path | None  # the reference path (None when driving in an open area)


@runtime_checkable
class Controller(Protocol):
    """Anything that maps an observation to a steering angle [rad] (front wheels, left positive)."""

    def __call__(self, obs: Observation) -> float: ...


@dataclass
class Log:
    """A driving log: named multi-rate streams, each a dict of equally long column arrays with its own
    time column `t` [s], plus metadata (vehicle, model, source, ...). See docs/log-format.md."""

    streams: dict[str, dict[str, np.ndarray]]
    meta: dict = field(default_factory=dict)

    def __getitem__(self, stream: str) -> dict[str, np.ndarray]:
        return self.streams[stream]

    def __contains__(self, stream: str) -> bool:
        return stream in self.streams

    @property
    def duration(self) -> float:
        ts = [s["t"] for s in self.streams.values() if len(s.get("t", ())) > 0]
        if not ts:
            return 0.0
        return float(max(t[-1] for t in ts) - min(t[0] for t in ts))
