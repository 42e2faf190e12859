"""Physical facts of the plant: straight running, the understeer gradient, the steering actuator."""

import numpy as np
import pytest

from llpl.sim.rollout import SimConfig, Simulation
from llpl.vehicle import get_model
from llpl.vehicle.actuator import ActuatorConfig
from llpl.vehicle.integrate import plant_step


def _drive(vehicle, model, speed, steer, seconds, dt=0.01):
    m = get_model(model)
    step = plant_step(vehicle.p)
    x = m.initial_state(vehicle.p, speed=speed)
    out = np.zeros(9)
    n_sub = max(1, int(np.ceil(dt / m.max_dt - 1e-9)))
    for _ in range(int(seconds / dt)):
        x = step(m.id, x, steer, 0.0, dt, n_sub, 0.1, out)
    return x, out


@pytest.mark.parametrize(("model", "yaw_tol"), [("ks", 1e-12), ("st", 1e-12), ("std", 1e-3), ("mb", 1e-3)])
def test_zero_steer_keeps_heading_and_line(bmw, model, yaw_tol):
    """Exactly for the linear-tyre models. The Pacejka tyres of STD and MB carry small offsets (combined-slip
    lateral force under drive slip, r_vy*/r_hy1: tyre pull), so over 100 m the heading drifts by a few
    tenths of a milliradian -- a real tyre effect, bounded here."""
    x, out = _drive(bmw, model, speed=20.0, steer=0.0, seconds=5.0)
    assert abs(out[2]) < yaw_tol  # yaw [rad]
    assert abs(out[1]) < max(100 * yaw_tol, 1e-9)  # y [m]
    assert out[0] > 90.0  # it did drive (about 100 m)


def _understeer_gradient(vehicle):
    """K_us = m / L * (b / C_f - a / C_r) [rad / (m/s^2)] of the linear single-track model."""
    c_f, c_r = vehicle.cornering_stiffness
    p = vehicle.p
    return p.m / vehicle.wheelbase * (p.b / c_f - p.a / c_r)


@pytest.mark.parametrize(("model", "tolerance"), [("st", 0.02), ("mb", 0.15)])
def test_steady_state_cornering_matches_the_understeer_gradient(bmw, model, tolerance):
    """delta = L / R + K_us * a_y in steady cornering. ST uses the same linear tyre stiffness, so it must
    match closely; MB adds load transfer, camber and compliance, so only approximately (at a_y ~ 2 m/s^2)."""
    speed, delta = 15.0, 0.03
    _, out = _drive(bmw, model, speed=speed, steer=delta, seconds=12.0)
    v, r = np.hypot(out[3], out[4]), out[5]
    radius = v / r
    a_y = v * r
    predicted = bmw.wheelbase / radius + _understeer_gradient(bmw) * a_y
    assert 1.0 < a_y < 4.0
    assert predicted == pytest.approx(delta, rel=tolerance)


def test_steering_servo_has_its_time_constant_and_rate_limit(bmw):
    dt = 0.01
    config = SimConfig(model="ks", actuator=ActuatorConfig(tau=0.1))
    sim = Simulation(None, bmw, config, duration=3.0, speed_profile=lambda t: 10.0)
    sim.reset()
    small, deltas = 0.02, []  # a step small enough that the rate limit (0.4 rad/s) is not reached
    for _ in range(50):
        sim.step(small)
        deltas.append(sim.out[8])
    # first-order lag: 1 - exp(-t / tau) of the step after one time constant (10 steps)
    assert deltas[9] == pytest.approx(small * (1 - np.exp(-1.0)), rel=0.03)
    sim.reset()
    big = []
    for _ in range(100):
        sim.step(0.5)
        big.append(sim.out[8])
    rates = np.diff(np.concatenate([[0.0], big])) / dt
    assert rates.max() <= bmw.steer_v_max + 1e-9
    assert big[49] == pytest.approx(0.5 * bmw.steer_v_max, rel=0.01)  # rate-limited ramp: 0.4 rad/s * 0.5 s


def test_dead_time_delays_commands_by_whole_steps(bmw):
    config = SimConfig(model="ks", actuator=ActuatorConfig(tau=0.0, dead_time=0.05))
    sim = Simulation(None, bmw, config, duration=1.0, speed_profile=lambda t: 10.0)
    sim.reset()
    seen = []
    for _ in range(10):
        sim.step(0.01)
        seen.append(sim.out[8])
    assert max(seen[:5]) == 0.0 and seen[5] > 0.0


def test_steering_angle_limit_holds(bmw):
    config = SimConfig(model="ks", actuator=ActuatorConfig(tau=0.0))
    sim = Simulation(None, bmw, config, duration=5.0, speed_profile=lambda t: 3.0)
    sim.reset()
    for _ in range(400):
        sim.step(5.0)
    assert sim.out[8] == pytest.approx(bmw.steer_max, abs=1e-3)


@pytest.mark.parametrize("model", ["ks", "st", "std", "mb"])
def test_outputs_are_the_centre_of_gravitys_position_velocity_and_acceleration(bmw, model):
    """One reference point for every model: the reported body-frame velocity and acceleration are the
    derivatives of the reported position (KS's state is the rear axle; its CoG moves at (v, b r))."""
    from llpl.sim.rollout import rollout

    steer = lambda obs: 0.05 * np.sin(np.pi * obs.t)  # noqa: E731
    log = rollout(
        None, bmw, steer, SimConfig(model=model), duration=6.0, speed_profile=lambda t: 10.0 + t
    ).log
    tr, dt = log["truth"], 0.01
    v_world = np.gradient(tr["x"], dt), np.gradient(tr["y"], dt)
    a_world = np.gradient(v_world[0], dt), np.gradient(v_world[1], dt)
    c, s, k = np.cos(tr["yaw"]), np.sin(tr["yaw"]), slice(100, -2)  # after the speed controller's start

    def body(w):
        return (c * w[0] + s * w[1])[k], (-s * w[0] + c * w[1])[k]

    (vx, vy), (ax, ay) = body(v_world), body(a_world)
    assert np.abs(tr["v_y"][k]).max() > 0.15  # a sideways velocity to get right
    np.testing.assert_allclose(tr["v_x"][k], vx, atol=1e-3)
    np.testing.assert_allclose(tr["v_y"][k], vy, atol=1e-3)
    np.testing.assert_allclose(tr["a_x"][k], ax, atol=0.01)
    np.testing.assert_allclose(tr["a_y"][k], ay, atol=0.05)  # the mean slope lags half a step
