"""The synthetic human demonstrator: deterministic, human-bounded, and covering speed x curvature."""

import math

import numpy as np
import pytest

from llpl.data import check_log
from llpl.sim.drivers import (
    PAPER_SPEEDS,
    DemonstratorConfig,
    HumanDemonstrator,
    SpeedPlanConfig,
    comfort_bound,
    record_demonstration,
    speed_schedule,
    steering_for,
)
from llpl.types import Observation


@pytest.fixture(scope="module")
def demo():
    """Two minutes on the multi-body plant (about 3 s of CPU), each cruise speed visited once (30 s)."""
    from llpl.vehicle import load_vehicle

    plan = SpeedPlanConfig(segments_per_speed=1)
    return record_demonstration(minutes=2.0, vehicle=load_vehicle("bmw_320i"), seed=3, speed_plan=plan)


def _obs(t, speed=10.0, accel_y=0.0):
    return Observation(t, 0, 0, 0, speed, 0, 0, accel_y, 0, 0, 0, 0, 0, speed, 0, 0, None)


def test_same_seed_gives_the_same_demonstration_and_another_seed_does_not(bmw):
    a = record_demonstration(minutes=0.2, vehicle=bmw, seed=7, model="ks")
    b = record_demonstration(minutes=0.2, vehicle=bmw, seed=7, model="ks")
    c = record_demonstration(minutes=0.2, vehicle=bmw, seed=8, model="ks")
    np.testing.assert_array_equal(a["steering"]["angle"], b["steering"]["angle"])
    np.testing.assert_array_equal(a["speed"]["speed"], b["speed"]["speed"])
    assert not np.array_equal(a["steering"]["angle"], c["steering"]["angle"])


def test_demonstration_passes_log_validation(demo):
    log = check_log(demo)
    assert log.meta["source"] == "demonstrator"
    assert log.meta["validation"]["gaps"] == []
    assert log.duration == pytest.approx(120.0, abs=0.02)


def test_comfort_bound_grows_from_timid_to_confident():
    c = DemonstratorConfig(a_lat_start=2.0, a_lat_final=5.5, confidence_time=150.0)
    assert comfort_bound(0.0, c) == 2.0
    # one time constant: 5.5 - 3.5 / e
    assert comfort_bound(150.0, c) == pytest.approx(5.5 - 3.5 / math.e)
    assert comfort_bound(1e6, c) == pytest.approx(5.5)


def test_lateral_acceleration_stays_near_the_comfort_bound_and_grows(demo):
    tr = demo["truth"]
    t, ay = tr["t"], np.abs(tr["a_y"])
    early, late = ay[t < 20.0], ay[t > 90.0]
    c = DemonstratorConfig()
    # the driver aims below a_comfort and eases off above backoff * a_comfort; the servo and the kinematic
    # mental model overshoot by a little: allow 30 % above the bound at the end of each interval
    assert early.max() < 1.3 * c.backoff * comfort_bound(20.0, c)
    assert late.max() < 1.3 * c.backoff * comfort_bound(120.0, c)
    assert np.percentile(late, 99) > np.percentile(early, 99) + 0.5  # confidence shows in the data


def test_hands_respect_the_steering_rate_limit(demo):
    c = DemonstratorConfig()
    cmd = demo["control"]["command"]
    rate = np.abs(np.diff(cmd)) / demo.meta["dt"]
    assert rate.max() <= c.hand_rate + 1e-9


def test_reaction_delay_holds_the_wheel_until_the_first_decision_arrives(bmw):
    c = DemonstratorConfig(reaction_delay=0.25, mode_weights=(0, 1, 0, 0, 0))  # only ramps
    driver = HumanDemonstrator(bmw, np.random.default_rng(0), c)
    out = [driver(_obs(0.01 * k)) for k in range(60)]
    assert out[:25] == [0.0] * 25  # 25 steps of 10 ms: nothing reaches the hands
    assert abs(out[40]) > 0.0


def test_driver_eases_off_when_the_felt_lateral_acceleration_is_too_high(bmw):
    c = DemonstratorConfig(reaction_delay=0.01)
    calm = HumanDemonstrator(bmw, np.random.default_rng(1), c)
    scared = HumanDemonstrator(bmw, np.random.default_rng(1), c)
    for k in range(300):
        calm(_obs(0.01 * k, accel_y=0.0))
        scared(_obs(0.01 * k, accel_y=9.0))
    assert calm._scale == 1.0 and scared._scale == pytest.approx(0.3)


def test_steering_for_is_the_kinematic_inverse():
    # a_y = v^2 tan(delta) / L  =>  delta = atan(L a_y / v^2)
    assert steering_for(2.0, 10.0, 2.5, 1.0) == pytest.approx(math.atan(2.5 * 2.0 / 100.0))
    assert steering_for(50.0, 2.0, 2.5, 0.6) == 0.6  # clipped to steer_max


def test_speed_schedule_gives_each_cruise_speed_its_share_and_human_ramps():
    t, v = speed_schedule(600.0, PAPER_SPEEDS, np.random.default_rng(0))
    dt = t[1] - t[0]
    for s in PAPER_SPEEDS:
        share = np.mean(np.abs(v / s - 1.0) < 0.1)  # within 10 % of this cruise speed
        assert 0.15 < share < 0.35  # a quarter each, +- the duration spread and the ramps
    accel = np.diff(v) / dt
    # ramps at most 2 m/s^2; the smooth 3 % wander adds at most pi/2 * 2 * 3 sigma * 20 m/s / 6 s on top
    assert np.abs(accel).max() < 2.0 + 0.95


def test_speed_keeping_is_imperfect_by_a_few_percent():
    t, v = speed_schedule(600.0, (10.0,), np.random.default_rng(0))
    rel = v / 10.0 - 1.0
    assert 0.01 < rel.std() < 0.06 and np.abs(rel).max() < 0.2


def test_demonstration_covers_every_cruise_speed_with_both_curvature_signs(demo):
    tr = demo["truth"]
    v, r = tr["v_x"], tr["yaw_rate"]
    ay = v * r  # centripetal acceleration [m/s^2]
    for s in PAPER_SPEEDS:
        near = np.abs(v - s) < 0.1 * s
        assert near.sum() > 1000, f"{s} m/s: only {near.sum()} samples"
        assert ay[near].max() > 1.0 and ay[near].min() < -1.0, f"{s} m/s: one-sided curvature"
    # steering angles spread, not concentrated: 5 % of the time beyond 0.1 rad, 10 % near straight
    delta = np.abs(tr["delta"])
    assert np.mean(delta > 0.1) > 0.05 and np.mean(delta < 0.02) > 0.1


@pytest.mark.parametrize("dt", [0.01, 0.02, 0.05])
def test_the_reaction_delay_is_sized_from_the_control_period(bmw, dt):
    """The FIFO counts calls: built for the period it is called at, the first decision (a ramp starts at
    zero, so the second call's) reaches the hands reaction_delay later at any period."""
    c = DemonstratorConfig(reaction_delay=0.3, mode_weights=(0, 1, 0, 0, 0))  # only ramps
    driver = HumanDemonstrator(bmw, np.random.default_rng(0), c, dt=dt)
    n = round(0.3 / dt)
    out = [driver(_obs(dt * k)) for k in range(n + 5)]
    assert out[: n + 1] == [0.0] * (n + 1) and out[n + 1] != 0.0


def test_a_demonstrator_called_at_another_period_than_its_own_raises(bmw):
    driver = HumanDemonstrator(bmw, np.random.default_rng(0), dt=0.01)
    driver(_obs(0.0))
    with pytest.raises(ValueError, match=r"built for a control period of 0.01 s .* called 0.02 s apart"):
        driver(_obs(0.02))
    with pytest.raises(ValueError, match="control period dt must be in"):
        HumanDemonstrator(bmw, np.random.default_rng(0), dt=0.0)
