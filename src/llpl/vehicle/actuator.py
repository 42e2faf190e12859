"""Steering actuator and longitudinal speed controller.

Controllers command a steering angle [rad]. The actuator turns it into the model's input, a steering
velocity, through (1) an optional dead time (a FIFO of commands, whole control steps), (2) a first-order
servo with time constant `tau` [s], bounded by the vehicle's rate limit `steer_v_max` and angle limit (the
servo itself runs inside the compiled RK4 step, `llpl.vehicle.integrate.servo_rate`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ActuatorConfig:
    tau: float = 0.1  # steering servo time constant [s]
    dead_time: float = 0.0  # command transport delay [s], rounded to whole control steps

    def __post_init__(self):
        if not self.tau >= 0 or not self.dead_time >= 0:
            raise ValueError("actuator tau and dead_time must be >= 0 s")


class DeadTime:
    """Delays commands by a whole number of control steps (0 = pass-through)."""

    def __init__(self, steps: int, initial: float = 0.0):
        self.steps = steps
        self._fifo = deque([initial] * steps, maxlen=steps + 1) if steps else None

    def __call__(self, command: float) -> float:
        if self._fifo is None:
            return command
        self._fifo.append(command)
        return self._fifo.popleft()


@dataclass(frozen=True)
class SpeedControllerConfig:
    kp: float = 1.0  # proportional gain [1/s]
    ki: float = 0.1  # integral gain [1/s^2]
    a_max: float = 3.0  # acceleration and braking limit [m/s^2]


class SpeedController:
    """PI speed controller following the scenario's speed profile; returns a longitudinal acceleration."""

    def __init__(self, config: SpeedControllerConfig = SpeedControllerConfig()):
        self.c = config
        self._integral = 0.0

    def __call__(self, v_ref: float, v: float, dt: float) -> float:
        err = v_ref - v
        a = self.c.kp * err + self.c.ki * self._integral
        if -self.c.a_max < a < self.c.a_max:  # anti-windup: integrate only while unsaturated
            self._integral += err * dt
        return min(max(a, -self.c.a_max), self.c.a_max)
