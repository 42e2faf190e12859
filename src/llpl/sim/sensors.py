"""Sensors at their own rates: IMU (100 Hz), wheel speed (100 Hz), steering angle (10 Hz).

Each channel has configurable white noise (standard deviation), a constant bias and timestamp jitter
(standard deviation of the recorded stamp around the true sample time). All zero by default, as in the
paper's simulated experiments. IMU conventions follow REP-145: body frame x forward, y left, z up;
accelerations in m/s^2 (measured on a level, yaw-aligned platform, so without gravity components), rates
in rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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

    @classmethod
    def field_grade(cls, scale: float = 1.0) -> SensorConfig:
        """Noise, bias and jitter typical of a MEMS IMU, wheel encoders and a steering encoder."""
        return cls(
            imu=SensorSpec(100.0, (0.01 * scale, 0.15 * scale, 0.15 * scale), (0.002, 0.05, -0.05), 0.002),
            speed=SensorSpec(100.0, (0.05 * scale,), (0.0,), 0.002),
            steering=SensorSpec(10.0, (0.002 * scale,), (0.001,), 0.005),
        )


class SensorBank:
    """Samples the true outputs at each sensor's rate and keeps the latest reading of each."""

    def __init__(self, config: SensorConfig, rng: np.random.Generator, t0: float = 0.0):
        self.specs = {name: getattr(config, name) for name in CHANNELS}
        self.rng = rng
        self.next_t = {name: t0 for name in CHANNELS}
        self.period = {name: 1.0 / spec.rate for name, spec in self.specs.items()}
        self.latest = {name: np.zeros(len(ch)) for name, ch in CHANNELS.items()}
        self.records: dict[str, list] = {name: [] for name in CHANNELS}
        n = {name: len(ch) for name, ch in CHANNELS.items()}
        self._noise = {
            k: np.resize(np.asarray(s.noise or (0.0,), float), n[k]) for k, s in self.specs.items()
        }
        self._bias = {k: np.resize(np.asarray(s.bias or (0.0,), float), n[k]) for k, s in self.specs.items()}
        self._noisy = {k: bool(np.any(self._noise[k]) or s.jitter) for k, s in self.specs.items()}

    def sample(self, t: float, truth: dict[str, np.ndarray], dt: float) -> None:
        """Sample every sensor whose next sample time falls within this control step [t - dt/2, t + dt/2)."""
        for name, values in truth.items():
            if t + 0.5 * dt <= self.next_t[name]:
                continue
            self.next_t[name] += self.period[name]
            reading = values + self._bias[name]
            stamp = t
            if self._noisy[name]:
                reading = reading + self._noise[name] * self.rng.standard_normal(len(values))
                spec = self.specs[name]
                if spec.jitter:  # a logger stamps in order: keep stamps strictly increasing
                    stamp = t + spec.jitter * self.rng.standard_normal()
                    if self.records[name]:
                        stamp = max(stamp, self.records[name][-1][0] + 1e-4)
            self.latest[name] = reading
            self.records[name].append((stamp, *reading))

    def streams(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for name, ch in CHANNELS.items():
            arr = np.asarray(self.records[name], dtype=float).reshape(-1, len(ch) + 1)
            out[name] = {"t": arr[:, 0], **{c: arr[:, i + 1] for i, c in enumerate(ch)}}
        return out
