"""Fixed-step RK4 against scipy's LSODA at tight tolerances over a 5 s manoeuvre."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from llpl.vehicle import MODELS
from llpl.vehicle.integrate import rk4

SEGMENT = 0.05  # the input is held for 50 ms, like a controller's command


def _inputs(t):
    """Slalom-like steering velocity and a gentle acceleration/braking cycle."""
    return np.array([0.35 * np.cos(2 * np.pi * 0.4 * t), 0.5 * np.sin(2 * np.pi * 0.2 * t)])


def _both(vehicle, model, h, seconds=5.0, speed=15.0):
    m = MODELS[model]
    p = vehicle.p
    x_rk = m.initial_state(p, speed=speed)
    x_ref = x_rk.copy()
    for k in range(int(round(seconds / SEGMENT))):
        u = _inputs(k * SEGMENT)
        sol = solve_ivp(
            lambda t, x, u=u: m.reference(list(x), list(u), p), (0.0, SEGMENT), x_ref,
            method="LSODA", rtol=1e-9, atol=1e-9,
        )  # fmt: skip
        x_ref = sol.y[:, -1]
        for _ in range(int(round(SEGMENT / h))):
            x_rk = rk4(m.id, x_rk, u, p, h)
    return x_rk, x_ref


@pytest.mark.parametrize(("model", "h"), [("mb", 0.005), ("std", 0.002)])
def test_rk4_at_the_models_step_matches_lsoda_within_1_cm(bmw, model, h):
    """Stated bound: position within 1 cm, yaw within 0.1 mrad, speed within 1 cm/s after a 5 s slalom at
    15 m/s (~75 m). Measured: MB at 5 ms 3.5 mm; STD at 2 ms 2e-8 m."""
    x_rk, x_ref = _both(bmw, model, h)
    assert np.hypot(x_rk[0] - x_ref[0], x_rk[1] - x_ref[1]) < 0.01
    assert abs(x_rk[4] - x_ref[4]) < 1e-4
    assert abs(x_rk[3] - x_ref[3]) < 0.01  # speed [m/s]


@pytest.mark.parametrize("model", ["mb", "std"])
def test_a_10_ms_step_is_not_accurate_enough_which_is_why_models_carry_max_dt(bmw, model):
    """Measured: MB drifts about 9 m and STD about 3 m in the same manoeuvre at 10 ms."""
    x_rk, x_ref = _both(bmw, model, 0.01)
    assert np.hypot(x_rk[0] - x_ref[0], x_rk[1] - x_ref[1]) > 0.5
    assert MODELS[model].max_dt < 0.01
