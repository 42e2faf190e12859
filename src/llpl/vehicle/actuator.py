"""Settings of the steering actuator and the longitudinal speed controller.

Controllers command a steering angle [rad]. The actuator turns it into the model's input, a steering
velocity, through (1) an optional dead time (a FIFO of commands, whole control steps), (2) a first-order
servo with time constant `tau` [s], bounded by the vehicle's rate limit `steer_v_max` and angle limit (the
servo runs inside the compiled RK4 step, `llpl.vehicle.integrate.servo_rate`). The dead time and the PI
speed controller (anti-windup: it integrates only while unsaturated) run in the simulation's compiled
step, `llpl.sim.step.before_plant`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ActuatorConfig:
    tau: float = 0.1  # steering servo time constant [s]
    dead_time: float = 0.0  # command transport delay [s], rounded to whole control steps

    def __post_init__(self):
        if not self.tau >= 0 or not self.dead_time >= 0:
            raise ValueError("actuator tau and dead_time must be >= 0 s")


@dataclass(frozen=True)
class SpeedControllerConfig:
    kp: float = 1.0  # proportional gain [1/s]
    ki: float = 0.1  # integral gain [1/s^2]
    a_max: float = 3.0  # acceleration and braking limit [m/s^2]
