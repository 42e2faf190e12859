"""Fixed-step RK4 integration of the compiled models, with the steering servo inside the step.

`integrate` is the only place where vehicle state moves forward in time (`advance` is it plus the
outputs). The steering servo (see `llpl.vehicle.actuator`) is evaluated at every RK4 sub-step, because it
is part of the continuous plant: its output, the steering velocity, is the model's first input.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np

from llpl.vehicle.models import outputs, rhs
from llpl.vehicle.params import ParamsNT


@numba.njit(cache=True)
def rk4_increment(model: int, x, u, p, h: float):
    """The classical Runge-Kutta slope (k1 + 2 k2 + 2 k3 + k4) / 6 over a step of size h [s]: the mean
    derivative over the step. CommonRoad's MB and STD functions clip negative wheel speeds in their
    argument, so the stages go through a copy (one buffer, rewritten for each stage; written out as loops,
    the arithmetic is that of the array expressions, element by element, without their temporaries)."""
    n = x.shape[0]
    stage = x.copy()
    k1 = rhs(model, stage, u, p)
    for i in range(n):
        stage[i] = x[i] + 0.5 * h * k1[i]
    k2 = rhs(model, stage, u, p)
    for i in range(n):
        stage[i] = x[i] + 0.5 * h * k2[i]
    k3 = rhs(model, stage, u, p)
    for i in range(n):
        stage[i] = x[i] + h * k3[i]
    k4 = rhs(model, stage, u, p)
    for i in range(n):
        stage[i] = (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) / 6.0
    return stage


@numba.njit(cache=True)
def rk4(model: int, x, u, p, h: float):
    """One classical Runge-Kutta step of size h [s]."""
    return x + h * rk4_increment(model, x, u, p, h)


@numba.njit(cache=True)
def servo_rate(delta_cmd: float, delta: float, tau: float, h: float, p) -> float:
    """Steering velocity [rad/s] of a first-order servo towards the commanded angle, within the vehicle's
    angle and rate limits (CommonRoad's steering_constraints applies the same limits inside the model).

    The rate is the exact zero-order-hold discretisation of d(delta)/dt = (target - delta) / tau over the
    sub-step h, so the step response is exp(-t / tau) whatever h; tau = 0 means "as fast as the rate limit".
    """
    target = min(max(delta_cmd, p.steering.min), p.steering.max)
    gain = (1.0 - np.exp(-h / tau)) / h if tau > 0.0 else 1.0 / h
    rate = (target - delta) * gain
    return min(max(rate, p.steering.v_min), p.steering.v_max)


@numba.njit(cache=True)
def integrate(model: int, x, delta_cmd: float, accel: float, p, dt: float, n_sub: int, tau: float, mean_xdot):
    """Advance the state by dt [s] in n_sub RK4 steps; returns the new state and writes the mean derivative
    over the step (the mean of the RK4 slopes) into `mean_xdot` (n_x,)."""
    h = dt / n_sub
    u = np.empty(2)
    u[1] = accel
    mean_xdot[:] = 0.0
    x = x.copy()
    for _ in range(n_sub):
        u[0] = servo_rate(delta_cmd, x[2], tau, h, p)
        slope = rk4_increment(model, x, u, p, h)
        for i in range(x.shape[0]):  # x = x + h * slope; mean_xdot += slope / n_sub
            x[i] = x[i] + h * slope[i]
            mean_xdot[i] += slope[i] / n_sub
    return x


@numba.njit(cache=True)
def advance(model: int, x, delta_cmd: float, accel: float, p, dt: float, n_sub: int, tau: float, out):
    """Advance the state by dt [s] in n_sub RK4 steps; write the outputs (see models.outputs) into `out`.

    The accelerations in `out` use the mean derivative over the step (the RK4 slopes, free of extra cost):
    the IMU reports the mean specific force over its sample interval, as a delta-velocity MEMS IMU does.
    """
    mean_xdot = np.zeros_like(x)
    x = integrate(model, x, delta_cmd, accel, p, dt, n_sub, tau, mean_xdot)
    outputs(model, x, mean_xdot, p, out)
    return x


@lru_cache(maxsize=32)
def plant_step(p: ParamsNT):
    """A step function with the vehicle's parameters baked in as compile-time constants.

    Passing the ~100-field parameter tuple from Python on every call costs about 15 us of unboxing; a
    closure freezes it instead. numba caches a closure on disk keyed by the values it closes over, so the
    compilation (a few seconds) happens once per vehicle parameter set, not once per process.
    """

    @numba.njit(cache=True)
    def step(model, x, delta_cmd, accel, dt, n_sub, tau, out):
        return advance(model, x, delta_cmd, accel, p, dt, n_sub, tau, out)

    return step


def substeps(dt: float, max_dt: float) -> int:
    """Number of RK4 sub-steps so that each is at most max_dt."""
    return max(1, int(np.ceil(dt / max_dt - 1e-9)))
