"""Sensors sample at their rates; noise, bias and jitter are what the configuration says."""

import numpy as np
import pytest

from llpl.sim.rollout import SimConfig, Simulation
from llpl.sim.sensors import SensorConfig, SensorSpec


def _run(bmw, sensors, seconds=20.0, seed=0):
    sim = Simulation(
        None, bmw, SimConfig(model="st", sensors=sensors), seed=seed, duration=seconds,
        speed_profile=lambda t: 10.0,
    )  # fmt: skip
    sim.reset()
    while not sim.done:
        sim.step(0.05 * np.sin(0.5 * sim.t))
    return sim.log()


def test_default_sensors_are_exact_and_at_their_rates(bmw):
    log = _run(bmw, SensorConfig(), seconds=10.0)
    assert len(log["imu"]["t"]) == pytest.approx(1000, abs=1)
    assert len(log["speed"]["t"]) == pytest.approx(1000, abs=1)
    assert len(log["steering"]["t"]) == pytest.approx(100, abs=1)
    assert np.allclose(np.diff(log["steering"]["t"]), 0.1)
    truth = log["truth"]
    k = np.searchsorted(truth["t"], log["imu"]["t"])
    # IMU sample at time t equals the true yaw rate at t
    k = np.clip(k, 0, len(truth["t"]) - 1)
    both = np.isclose(truth["t"][k], log["imu"]["t"])
    assert both.mean() > 0.95
    assert np.allclose(log["imu"]["yaw_rate"][both], truth["yaw_rate"][k[both]])


def test_noise_bias_and_jitter_have_the_configured_size(bmw):
    noisy = SensorConfig(
        imu=SensorSpec(100.0, noise=(0.02, 0.2, 0.3), bias=(0.01, 0.0, -0.1), jitter=0.002),
        steering=SensorSpec(10.0, noise=(0.001,), bias=(0.0,), jitter=0.0),
    )
    clean, dirty = _run(bmw, SensorConfig()), _run(bmw, noisy)
    err = dirty["imu"]["accel_y"] - clean["imu"]["accel_y"]
    assert np.mean(err) == pytest.approx(-0.1, abs=0.02)
    assert np.std(err) == pytest.approx(0.3, rel=0.1)
    jit = dirty["imu"]["t"] - clean["imu"]["t"]
    assert np.std(jit) == pytest.approx(0.002, rel=0.15)
    assert np.all(np.diff(dirty["imu"]["t"]) > 0)  # stamps stay strictly increasing


def test_same_seed_same_log_other_seed_other_noise(bmw):
    noisy = SensorConfig.field_grade()
    a, b, c = _run(bmw, noisy, 5.0, seed=1), _run(bmw, noisy, 5.0, seed=1), _run(bmw, noisy, 5.0, seed=2)
    assert np.array_equal(a["imu"]["accel_y"], b["imu"]["accel_y"])
    assert not np.array_equal(a["imu"]["accel_y"], c["imu"]["accel_y"])
