"""Sensors at their own rates: IMU (100 Hz), wheel speed (100 Hz), steering angle (10 Hz).

Each channel has configurable white noise (standard deviation), a constant bias and timestamp jitter
(standard deviation of the recorded stamp around the true sample time). All zero by default, as in the
paper's simulated experiments. IMU conventions follow REP-145: body frame x forward, y left, z up;
accelerations in m/s^2 (measured on a level, yaw-aligned platform, so without gravity components), rates
in rad/s. Sampling is compiled (`sample`) and runs inside the simulation's compiled step (llpl.sim.step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np


@dataclass(frozen=True)
class SensorSpec:
    rate: float  # sampling rate [Hz]
    noise: tuple[float, ...] = ()  # white-noise std per channel (SI units of the channel)
    bias: tuple[float, ...] = ()  # constant bias per channel
    jitter: float = 0.0  # std of the timestamp error [s]

    def __post_init__(self):
        if not self.rate > 0:
            raise ValueError(f"sensor rate must be positive, got {self.rate}")
        if self.jitter < 0:
            raise ValueError("timestamp jitter must be >= 0")


# channel order of each stream
CHANNELS: dict[str, tuple[str, ...]] = {
    "imu": ("yaw_rate", "accel_x", "accel_y"),
    "speed": ("speed",),
    "steering": ("angle",),
}


@dataclass(frozen=True)
class SensorConfig:
    imu: SensorSpec = field(default_factory=lambda: SensorSpec(100.0))
    speed: SensorSpec = field(default_factory=lambda: SensorSpec(100.0))
    steering: SensorSpec = field(default_factory=lambda: SensorSpec(10.0))

    def __post_init__(self):
        # a tuple of another length had been repeated or cut to the stream's channels: (0.01, 0.15) for the
        # IMU gave accel_y the yaw rate's noise
        for name, channels in CHANNELS.items():
            spec = getattr(self, name)
            for what in ("noise", "bias"):
                values = tuple(getattr(spec, what))
                if len(values) not in (0, 1, len(channels)):
                    raise ValueError(
                        f"sensors.{name}.{what} has {len(values)} values; give one for all channels or one "
                        f"per channel ({len(channels)}: {', '.join(channels)})"
                    )
                if not all(math.isfinite(v) for v in values) or (
                    what == "noise" and min(values, default=0) < 0
                ):
                    raise ValueError(f"sensors.{name}.{what} must be finite{' and >= 0' * (what == 'noise')}")

    @classmethod
    def field_grade(cls, scale: float = 1.0) -> SensorConfig:
        """Noise, bias and jitter typical of a MEMS IMU, wheel encoders and a steering encoder."""
        return cls(
            imu=SensorSpec(100.0, (0.01 * scale, 0.15 * scale, 0.15 * scale), (0.002, 0.05, -0.05), 0.002),
            speed=SensorSpec(100.0, (0.05 * scale,), (0.0,), 0.002),
            steering=SensorSpec(10.0, (0.002 * scale,), (0.001,), 0.005),
        )


# One flat layout for the compiled step (llpl.sim.step): the five channel values in CHANNELS order
# (imu: 3, speed: 1, steering: 1), where each stream's values come from in `models.outputs`, and where its
# records start in the step's log rows (stamp, values).
START = (0, 3, 4)  # first channel value of each stream
WIDTH = (3, 1, 1)  # channels per stream
SOURCE = (5, 6, 7, 3, 8)  # outputs index of each channel value: yaw rate, a_x, a_y, v_x, delta
STAMP_GAP = 1e-4  # a logger stamps in order: jittered stamps stay this much [s] after the previous one


def flat_config(config: SensorConfig) -> tuple[np.ndarray, ...]:
    """Per stream: period [s], jitter [s], noisy (0/1); per channel value: bias, noise std."""
    specs = [getattr(config, name) for name in CHANNELS]

    def per_channel(field: str) -> np.ndarray:  # a spec's tuple, repeated or cut to its stream's width
        values = [
            np.resize(np.asarray(getattr(s, field) or (0.0,), float), w)
            for s, w in zip(specs, WIDTH, strict=True)
        ]
        return np.concatenate(values)

    bias, noise = per_channel("bias"), per_channel("noise")
    period = np.array([1.0 / s.rate for s in specs])
    jitter = np.array([s.jitter for s in specs], dtype=float)
    noisy = [bool(np.any(noise[a : a + w]) or s.jitter) for s, a, w in zip(specs, START, WIDTH, strict=True)]
    return period, jitter, np.array(noisy, dtype=float), bias, noise


@numba.njit(cache=True)
def sample(t, dt, out, next_t, period, jitter, noisy, bias, noise, latest, z, zpos, log, counts, at):
    """Sample every stream whose next sample time falls within this control step [t - dt/2, t + dt/2).

    `out` holds the true outputs (models.outputs), `latest` the readings (held between samples), `z`
    standard normals consumed from `zpos` on (returns the new position). Stream k appends (stamp, readings)
    to `log` at row counts[k], columns from at[k]. A noisy stream draws one normal per channel, then one for
    the stamp if it has jitter.
    """
    for k in range(3):
        if t + 0.5 * dt <= next_t[k]:
            continue
        next_t[k] += period[k]
        stamp = t
        row, col = counts[k], at[k]
        for j in range(START[k], START[k] + WIDTH[k]):
            reading = out[SOURCE[j]] + bias[j]
            if noisy[k]:
                reading = reading + noise[j] * z[zpos]
                zpos += 1
            latest[j] = reading
            log[row, col + 1 + j - START[k]] = reading
        if noisy[k] and jitter[k]:
            stamp = t + jitter[k] * z[zpos]
            zpos += 1
            if row > 0 and log[row - 1, col] + STAMP_GAP > stamp:
                stamp = log[row - 1, col] + STAMP_GAP
        log[row, col] = stamp
        counts[k] = row + 1
    return zpos
