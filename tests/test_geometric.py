import math

import numpy as np
import pytest

from llpl.baselines.geometric import PurePursuit, PurePursuitConfig, Stanley, StanleyConfig
from llpl.track.path import Path
from llpl.types import Observation


def _straight() -> Path:
    return Path.from_points(np.linspace(0, 300, 61), np.zeros(61), speed=12.0)


def _circle(radius: float) -> Path:
    """A circle through the origin heading +x, turning left for radius > 0."""
    th = np.arange(0.0, 1.5 * math.pi, 0.5 / abs(radius))
    return Path.from_points(abs(radius) * np.sin(th), np.sign(radius) * abs(radius) * (1 - np.cos(th)))


def _obs_at(path: Path, x, y, yaw, speed=12.0, yaw_rate=0.0) -> Observation:
    pr = path.project(x, y, yaw)
    return Observation(
        0.0,
        x,
        y,
        yaw,
        speed,
        yaw_rate,
        0.0,
        0.0,
        0.0,
        pr.s,
        pr.e_lat,
        pr.e_psi,
        pr.kappa,
        speed,
        0,
        pr.index,
        path,
    )


def test_stanley_cross_track_term_is_atan_of_gain_times_error_over_softened_speed(bmw):
    c = StanleyConfig(k=1.5, k_soft=1.0)
    e, v = 0.4, 12.0  # 0.4 m left of a straight path, aligned with it
    delta = Stanley(bmw, c)(_obs_at(_straight(), 100.0, e, 0.0, speed=v))
    assert delta == pytest.approx(-math.atan(1.5 * e / (1.0 + v)), abs=1e-9)


def test_stanley_heading_term_includes_the_front_axle_offset_it_causes(bmw):
    psi, v = 0.05, 10.0  # on the path at the CG, yawed left
    delta = Stanley(bmw, StanleyConfig(k_yaw_rate=0.0))(_obs_at(_straight(), 100.0, 0.0, psi, speed=v))
    e_fa = bmw.p.a * math.sin(psi)  # the front axle is this far left
    assert delta == pytest.approx(-psi - math.atan(1.5 * e_fa / (1.0 + v)), abs=1e-9)


def test_stanley_yaw_rate_damping_opposes_excess_yaw_rate(bmw):
    obs = _obs_at(_straight(), 100.0, 0.0, 0.0, yaw_rate=0.2)
    assert Stanley(bmw, StanleyConfig(k_yaw_rate=0.05))(obs) == pytest.approx(-0.05 * 0.2, abs=1e-9)


def test_stanley_steers_within_the_vehicle_limit(bmw):
    obs = _obs_at(_straight(), 100.0, -6.0, 0.0, speed=0.5)
    assert Stanley(bmw)(obs) == pytest.approx(bmw.steer_max)


def test_pure_pursuit_on_a_circle_steers_the_ackermann_angle(bmw):
    # rear axle on the circle, tangent to it: every goal point on the circle lies on the arc of radius R
    R = 40.0
    path = _circle(R)
    th = 0.3  # angle along the circle
    rx, ry, yaw = R * math.sin(th), R * (1 - math.cos(th)), th
    x, y = rx + bmw.p.b * math.cos(yaw), ry + bmw.p.b * math.sin(yaw)
    delta = PurePursuit(bmw)(_obs_at(path, x, y, yaw, yaw_rate=12.0 / R))
    assert delta == pytest.approx(math.atan(bmw.wheelbase / R), rel=2e-3)
    assert PurePursuit(bmw)(_obs_at(_circle(-R), x, -y, -yaw)) == pytest.approx(-delta, rel=1e-6)


@pytest.mark.parametrize("v", [5.0, 20.0])
def test_pure_pursuit_look_ahead_grows_with_speed_and_sets_the_offset_correction(bmw, v):
    c = PurePursuitConfig(k_lookahead=0.8, min_lookahead=4.0)
    e = 0.5  # left of a straight path, aligned
    delta = PurePursuit(bmw, c)(_obs_at(_straight(), 100.0, e, 0.0, speed=v))
    ld = 0.8 * v + 4.0  # the goal is ld ahead of the rear axle along the path, on the path
    alpha = math.atan2(-e, ld)
    assert delta == pytest.approx(
        math.atan2(2 * bmw.wheelbase * math.sin(alpha), math.hypot(ld, e)), abs=1e-6
    )
