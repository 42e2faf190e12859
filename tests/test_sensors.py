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


def test_the_sensor_noise_option_drives_with_the_field_sensors_scaled(tmp_path):
    import json

    from typer.testing import CliRunner

    from llpl.cli import app, sim_config
    from llpl.data.logs import read_log

    assert sim_config("mb", 0.0).sensors == SensorConfig()
    noisy = sim_config("st", 2.0)
    assert noisy.sensors == SensorConfig.field_grade(2.0) and noisy.model == "st"
    track = tmp_path / "straight.csv"
    track.write_text("x,y\n" + "".join(f"{x},0\n" for x in range(0, 120, 10)))
    yaw = {}
    for noise in (0.0, 1.0):
        out = tmp_path / f"noise-{noise}"
        args = ["--model", "st", "--sensor-noise", str(noise), "--out", str(out)]
        r = CliRunner().invoke(app, ["simulate", "--track", str(track), *args])
        assert r.exit_code == 0, r.output
        assert json.loads((out / "metrics.json").read_text())["sensor_noise"] == noise
        yaw[noise] = read_log(out / "log.parquet")["imu"]["yaw_rate"]
    assert np.std(yaw[1.0] - yaw[0.0][: len(yaw[1.0])]) > 0.005  # the field IMU's 0.01 rad/s noise
    r = CliRunner().invoke(app, ["simulate", "--track", str(track), "--sensor-noise", "-1"])
    assert r.exit_code == 2 and "--sensor-noise must be in [0, 10]" in " ".join(r.output.split())


def test_evolve_on_noisy_sensors_says_what_the_road_s_verdict_then_judges(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app

    args = ["evolve", "--policy", str(tmp_path / "none"), "--sensor-noise", "1", "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(app, args)  # stops at the missing policy, after the note
    assert r.exit_code == 2 and "judges each version by one noisy drive" in " ".join(r.output.split())
    r = CliRunner().invoke(app, [*args, "--no-road-check"])
    assert r.exit_code == 2 and "noisy drive" not in r.output


def test_a_sensor_faster_than_the_control_rate_is_refused():
    """A stream samples at most once a control step: faster, it was recorded at the control rate and its
    clock fell behind."""
    with pytest.raises(ValueError, match=r"sensor 'imu' at 400 Hz is faster than the control rate 100 Hz"):
        SimConfig(sensors=SensorConfig(imu=SensorSpec(400.0)))
    with pytest.raises(ValueError, match=r"sensor 'imu' at 100 Hz is faster than the control rate 50 Hz"):
        SimConfig(dt=0.02)
    SimConfig(dt=0.02, sensors=SensorConfig(imu=SensorSpec(50.0), speed=SensorSpec(50.0)))  # at it: fine


def test_a_noise_or_bias_tuple_of_another_length_than_the_stream_s_is_refused():
    """(0.01, 0.15) for the IMU's three channels had been repeated to (0.01, 0.15, 0.01): accel_y got the
    yaw rate's noise, silently."""
    with pytest.raises(
        ValueError, match=r"sensors.imu.noise has 2 values.*\(3: yaw_rate, accel_x, accel_y\)"
    ):
        SensorConfig(imu=SensorSpec(100.0, noise=(0.01, 0.15)))
    with pytest.raises(ValueError, match="sensors.steering.bias has 3 values"):
        SensorConfig(steering=SensorSpec(10.0, bias=(0.001, 0.5, 0.7)))
    with pytest.raises(ValueError, match="sensors.speed.noise must be finite and >= 0"):
        SensorConfig(speed=SensorSpec(100.0, noise=(-0.1,)))
    SensorConfig(
        imu=SensorSpec(100.0, noise=(0.01,)), steering=SensorSpec(10.0, bias=(0.001,))
    )  # one for all
    SensorConfig.field_grade()
