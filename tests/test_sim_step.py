"""The compiled control step (llpl.sim.step) against a plain-Python statement of the same loop."""

from collections import deque

import numpy as np
import pytest

from llpl.baselines.geometric import Stanley
from llpl.sim.rollout import TRUTH, SimConfig, Simulation, rollout
from llpl.sim.sensors import CHANNELS, SensorConfig
from llpl.track import double_lane_change
from llpl.types import Observation
from llpl.vehicle.actuator import ActuatorConfig
from llpl.vehicle.integrate import plant_step


def _python_loop(path, vehicle, config, controller, seed, lateral_offset=0.0, duration=None, speed=None):
    """What Simulation + rollout do, step by step in Python: dead time, PI speed controller, plant,
    sensors (noise drawn one call at a time), projection, lost/done."""
    sim = Simulation(path, vehicle, config, seed, lateral_offset=lateral_offset, duration=duration,
                     speed_profile=speed)  # fmt: skip
    sim.reset()  # the initial state and outputs
    x, out = sim.x.copy(), sim.out.copy()
    rng = np.random.default_rng(seed)
    step = plant_step(vehicle.p)
    specs = {k: getattr(config.sensors, k) for k in CHANNELS}
    width = {k: len(c) for k, c in CHANNELS.items()}
    noise = {k: np.resize(np.asarray(s.noise or (0.0,), float), width[k]) for k, s in specs.items()}
    bias = {k: np.resize(np.asarray(s.bias or (0.0,), float), width[k]) for k, s in specs.items()}
    next_t = dict.fromkeys(CHANNELS, 0.0)
    latest = {k: np.zeros(width[k]) for k in CHANNELS}
    records = {k: [] for k in CHANNELS}
    dead = int(round(config.actuator.dead_time / config.dt))
    fifo = deque([0.0] * dead)
    integral, t, hint, rows, truth = 0.0, 0.0, -1, [], []
    lost_limit = 8.0
    s_end = (path.length if path is not None else np.inf) - 0.5

    def observe():
        nonlocal hint
        source = {"imu": out[5:8], "speed": out[3:4], "steering": out[8:9]}
        for k in CHANNELS:
            if t + 0.5 * config.dt <= next_t[k]:
                continue
            next_t[k] += 1.0 / specs[k].rate
            reading, stamp = source[k] + bias[k], t
            if np.any(noise[k]) or specs[k].jitter:
                reading = reading + noise[k] * rng.standard_normal(width[k])
                if specs[k].jitter:
                    stamp = t + specs[k].jitter * rng.standard_normal()
                    if records[k]:
                        stamp = max(stamp, records[k][-1][0] + 1e-4)
            latest[k] = reading
            records[k].append((stamp, *reading))
        i, s, e, e_psi, kappa, v_ref, section = 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0
        if path is not None:
            pr = path.project(out[0], out[1], out[2], hint)
            hint = i = pr.index
            s, e, e_psi, kappa = pr.s, pr.e_lat, pr.e_psi, pr.kappa
            v_ref, section = float(path.speed[i]), int(path.section[i])
        if speed is not None:
            v_ref = float(speed(t))
        done = s >= s_end or abs(e) > lost_limit or (duration is not None and t >= duration - 1e-9)
        obs = (t, out[0], out[1], out[2], latest["speed"][0], *latest["imu"], latest["steering"][0])
        return (*obs, s, e, e_psi, kappa, v_ref, section, i, path), done

    obs, done = observe()
    while not done:
        command = controller(Observation._make(obs))
        rows.append((obs[0], command, *obs[9:15]))
        truth.append(out.copy())
        fifo.append(command)
        applied = fifo.popleft() if dead else command
        sc, err = config.speed_controller, obs[13] - obs[4]
        a = sc.kp * err + sc.ki * integral
        if -sc.a_max < a < sc.a_max:
            integral += err * config.dt
        a = min(max(a, -sc.a_max), sc.a_max)
        x = step(sim.model.id, x, applied, a, config.dt, sim._n_sub, config.actuator.tau, out)
        t += config.dt
        obs, done = observe()
    return np.array(rows), np.array(truth), {k: np.array(v) for k, v in records.items()}


@pytest.mark.parametrize(
    ("model", "dead_time", "sensors", "offset"),
    [("mb", 0.0, SensorConfig(), 0.3), ("st", 0.05, SensorConfig.field_grade(), -0.2)],
)
def test_compiled_step_matches_the_python_loop_bit_for_bit(bmw, model, dead_time, sensors, offset):
    path = double_lane_change(12.0, bmw.width).sub_path(0.0, 70.0)
    config = SimConfig(model=model, actuator=ActuatorConfig(dead_time=dead_time), sensors=sensors)
    rows, truth, records = _python_loop(path, bmw, config, Stanley(bmw), seed=4, lateral_offset=offset)
    log = rollout(path, bmw, Stanley(bmw), config, seed=4, lateral_offset=offset).log
    control = np.column_stack([log["control"][c] for c in ("t", "command", "s", "e_lat", "e_psi", "kappa",
                                                           "v_ref", "section")])  # fmt: skip
    np.testing.assert_array_equal(control, rows)
    np.testing.assert_array_equal(np.column_stack([log["truth"][c] for c in TRUTH]), truth)
    for k, channels in CHANNELS.items():
        np.testing.assert_array_equal(np.column_stack([log[k][c] for c in ("t", *channels)]), records[k])


def test_open_area_with_a_speed_profile_matches_the_python_loop(bmw):
    profile = lambda t: 8.0 + 0.5 * t  # noqa: E731
    steer = lambda obs: 0.05 * np.sin(obs.t)  # noqa: E731
    rows, truth, _ = _python_loop(None, bmw, SimConfig(), steer, seed=0, duration=3.0, speed=profile)
    log = rollout(None, bmw, steer, SimConfig(), duration=3.0, speed_profile=profile).log
    np.testing.assert_array_equal(log["control"]["v_ref"], rows[:, 6])
    np.testing.assert_array_equal(log["truth"]["y"], truth[:, 1])


def test_the_log_grows_past_its_first_estimate_and_keeps_every_row(bmw):
    """The first capacity comes from the reference speed; starting at 1 m/s needs more steps."""
    path = double_lane_change(15.0, bmw.width).sub_path(0.0, 80.0)
    r = rollout(path, bmw, Stanley(bmw), initial_speed=1.0)
    t = r.log["control"]["t"]
    assert r.steps == len(t) > 80.0 / (15.0 * 0.01) + 16
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    assert np.all(np.diff(r.log["truth"]["x"]) > 0)  # no zero rows from a lost copy


def test_a_division_by_zero_in_the_tyre_slip_ends_the_run_as_a_plant_failure(bmw):
    """CommonRoad's MB divides by the wheels' ground speed: a yaw rate that makes one negative (clipped to
    zero) at a speed above the kinematic switch raises ZeroDivisionError inside the compiled step."""

    def spin(t, x, rng):
        if t > 0.5:
            x[3], x[5] = 0.5, 10.0
        return x

    path = double_lane_change(12.0, bmw.width)
    sim = Simulation(path, bmw, disturbance=spin)
    sim.reset()
    steps = 0
    while not sim.done:
        sim.step(0.0)
        steps += 1
    assert sim.diverged and sim.lost and steps < 60
    r = rollout(path, bmw, Stanley(bmw), disturbance=spin)
    assert r.log.meta["plant_failure"] and not r.completed
    assert len(r.log["control"]["t"]) == r.steps and np.isfinite(r.log["truth"]["x"]).all()


def test_a_rollover_ends_the_run_before_the_model_reports_impossible_accelerations(bmw):
    """Stanley through the DLC at 30 m/s spins and rolls the MB car over, which the model does not
    represent: it went on to report 18 g lateral before its state turned non-finite. The run now ends as a
    plant failure where the horizontal acceleration passes 2 g, whatever the RK4 sub-step."""
    path = double_lane_change(30.0, bmw.width)
    ends = []
    for sub in (None, 2e-4):
        r = rollout(path, bmw, Stanley(bmw), SimConfig(max_sub_dt=sub))
        truth = r.log["truth"]
        assert r.log.meta["plant_failure"] and not r.completed
        assert np.hypot(truth["a_x"], truth["a_y"]).max() <= 2.0 * 9.81
        assert (
            np.hypot(truth["a_x"], truth["a_y"]).max() > 1.5 * 9.81
        )  # it was on its way out, not stopped early
        ends.append(r.steps)
    assert abs(ends[0] - ends[1]) <= 1  # the model's end, not the integrator's


def test_a_disturbance_shows_in_the_step_it_perturbs(bmw):
    """The outputs, sensors and observation of a step are those of the state it ends in, the perturbed one:
    the kick is seen at once (not a step late), and the next truth row is that state's."""

    def kick(t, x, rng):
        x[5] += 0.1  # yaw rate [rad/s]
        x[1] += 1.0  # y [m]
        return x

    sim = Simulation(None, bmw, SimConfig(model="st"), duration=1.0, speed_profile=lambda t: 10.0,
                     disturbance=kick)  # fmt: skip
    sim.reset()
    obs = sim.step(0.0)
    assert obs.yaw_rate == sim.out[5] == sim.x[5] > 0.09  # noise-free IMU: the kicked yaw rate
    assert obs.y == sim.out[1] == sim.x[1] > 0.99
    out = sim.out.copy()
    sim.step(0.0)
    truth = sim.log()["truth"]
    np.testing.assert_array_equal([truth[c][1] for c in TRUTH], out)


def test_the_domain_check_sees_the_disturbed_state(bmw):
    """A kick to 3 rad/s of yaw rate at 12 m/s means about 36 m/s^2 lateral: beyond 2 g, so the run ends in
    the kick's own step and no observation or truth row reports it."""
    kicked = []

    def kick(t, x, rng):
        if t > 0.3 and not kicked:
            kicked.append(t)
            x[5] += 3.0
        return x

    sim = Simulation(double_lane_change(12.0, bmw.width), bmw, disturbance=kick)
    obs = sim.reset()
    while not sim.done:
        obs = sim.step(0.0)
    assert sim.diverged and sim.t == kicked[0]
    truth = sim.log()["truth"]
    assert np.hypot(truth["a_x"], truth["a_y"]).max() < 2.0 * 9.81 and abs(obs.accel_y) < 2.0 * 9.81


@pytest.mark.parametrize("speed", [-1.0, float("nan"), float("inf")])
def test_a_negative_or_non_finite_initial_speed_is_refused(bmw, speed):
    path = double_lane_change(12.0, bmw.width)
    with pytest.raises(ValueError, match="initial speed must be finite and >= 0 m/s"):
        Simulation(path, bmw, initial_speed=speed).reset()
    with pytest.raises(ValueError, match="initial speed must be finite and >= 0 m/s"):
        Simulation(None, bmw, duration=1.0, speed_profile=lambda t: speed).reset()


def test_a_non_finite_command_raises_naming_the_time_and_does_not_advance(bmw):
    sim = Simulation(double_lane_change(12.0, bmw.width), bmw)
    sim.reset()
    for _ in range(50):
        sim.step(0.0)
    x = sim.x.copy()
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(
            ValueError, match=r"steering command must be finite, got -?(nan|inf) at t = 0\.500 s"
        ):
            sim.step(bad)
    np.testing.assert_array_equal(sim.x, x)
    assert sim.t == pytest.approx(0.5) and len(sim.log()["control"]["t"]) == 50
    sim.step(0.0)  # the run goes on
    assert not sim.done and len(sim.log()["control"]["t"]) == 51
