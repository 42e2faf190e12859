"""The controller adapter: the same features as training, the far-off-path design, fallback, swaps."""

import math
import threading

import numpy as np
import pytest
import torch

from llpl.data.features import Samples, target_from_path
from llpl.policy.controller import PolicyController
from llpl.policy.mlp import Normaliser, Policy, PolicyNet
from llpl.track.path import Path
from llpl.types import Observation


def _straight():
    x = np.arange(0.0, 200.0, 0.5)
    return Path.from_points(x, np.zeros_like(x), speed=10.0, name="straight")


def _obs(path, x=50.0, y=0.0, yaw=0.0, speed=10.0, yaw_rate=0.0, steer=0.0):
    pr = path.project(x, y, yaw)
    return Observation(0.0, x, y, yaw, speed, yaw_rate, 0.0, 0.0, steer, pr.s, pr.e_lat, pr.e_psi, pr.kappa,
                       10.0, 0, pr.index, path)  # fmt: skip


def _spy(window=0.3, spread=(5.0, 0.5, 2.0, 0.5)):
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, size=(1000, 4)) * np.array(spread) + np.array([10.0, 0, 0, 0])
    return Policy(PolicyNet(0.5), Normaliser.fit(s), window=window)


def test_controller_feeds_the_training_features_hand_computed_on_a_straight(bmw):
    # vehicle 0.4 m left of a straight path, heading along it: the rear axle sees the reference pose
    # v * window ahead at lateral -0.4 m and heading change 0 (eq. 5-6 in the vehicle frame)
    path, pol = _straight(), _spy()
    ctrl = PolicyController(pol, bmw, lookahead=None)  # the plain target of llpl.data.features
    ctrl(_obs(path, y=0.4, yaw_rate=0.02))
    s = ctrl.last_input * pol.normaliser.std + pol.normaliser.mean
    np.testing.assert_allclose(s, [10.0, 0.02, -0.4, 0.0], atol=1e-9)


def test_controller_features_equal_target_from_path_on_a_curve(bmw):
    th = np.linspace(0, 1.5, 400)
    path = Path.from_points(60 * np.sin(th), 60 * (1 - np.cos(th)), speed=12.0, name="arc")
    pol = _spy(window=0.5)
    obs = _obs(path, x=20.0, y=3.6, yaw=0.3, speed=12.0, yaw_rate=0.2)
    ctrl = PolicyController(pol, bmw, clip_to_training_range=False, lookahead=None)
    ctrl(obs)
    want = target_from_path(path, obs.x, obs.y, obs.yaw, obs.s, obs.speed, obs.yaw_rate, bmw.p.b, 0.5)
    np.testing.assert_allclose(ctrl.last_input * pol.normaliser.std + pol.normaliser.mean, want, atol=1e-12)


def test_policy_trained_on_a_known_function_gets_the_right_inputs(bmw):
    # delta = -0.1 * d_lat: train on it, drive the adapter 0.5 m left of a straight -> about +0.05 rad
    rng = np.random.default_rng(1)
    s = np.column_stack([rng.uniform(5, 20, 6000), rng.normal(0, 0.1, 6000), rng.uniform(-1, 1, 6000),
                         rng.normal(0, 0.05, 6000)])  # fmt: skip
    from llpl.learn.imitation import ILConfig, train_il

    data = Samples(s, -0.1 * s[:, 2], np.arange(6000) * 0.01, {"window": 0.3})
    pol, _ = train_il(data, ILConfig(max_epochs=30), torch.Generator().manual_seed(0), steer_max=0.5)
    ctrl = PolicyController(pol, bmw, lookahead=None)
    ctrl.safety.reset(0.05)  # no rate limit in the way
    ctrl._first = False
    assert ctrl(_obs(_straight(), y=0.5)) == pytest.approx(0.05, abs=0.004)


def test_far_off_path_target_is_clipped_to_the_training_range_and_flagged(bmw):
    path, pol = _straight(), _spy()
    ctrl = PolicyController(pol, bmw, lookahead=None)
    ctrl(_obs(path, y=5.0))  # d_lat = -5 m, far beyond the training range of +-2 m
    n = pol.normaliser
    assert ctrl.last_input[2] == n.z_lo[2]  # clipped to the most extreme demonstrated request
    assert ctrl.last_ood and ctrl.safety.counts["ood"] == 1
    assert ctrl.last_z[2] == pytest.approx((-5.0 - n.mean[2]) / n.std[2])


def test_out_of_distribution_hands_over_to_the_fallback(bmw):
    path = _straight()
    ctrl = PolicyController(_spy(), bmw, fallback=lambda obs: 0.3, lookahead=None)
    ctrl(_obs(path, y=0.0, steer=0.3))
    assert ctrl.safety.counts["fallback"] == 0
    assert ctrl(_obs(path, y=6.0, steer=0.3)) == pytest.approx(0.3)
    assert ctrl.safety.counts["fallback"] == 1


def test_first_command_is_rate_limited_from_the_measured_wheel_angle(bmw):
    net = PolicyNet(0.6)
    last = [m for m in net.body if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():  # a policy that always asks for full left steering (0.6 rad)
        last.weight.zero_()
        last.bias.fill_(10.0)
    s = np.random.default_rng(0).normal(size=(100, 4))
    ctrl = PolicyController(Policy(net, Normaliser.fit(s)), bmw)
    out = ctrl(_obs(_straight(), steer=0.2))
    assert out == pytest.approx(0.2 + bmw.steer_v_max * 0.01)


def test_set_policy_swap_never_exposes_a_half_updated_policy(bmw):
    # two policies whose outputs differ; a thread swaps them as fast as it can while the loop drives:
    # every command must be exactly one policy's output
    rng = np.random.default_rng(0)
    norm = Normaliser.fit(rng.normal(size=(200, 4)) * [5, 0.3, 1, 0.3] + [10, 0, 0, 0])
    torch.manual_seed(0)
    a = Policy(PolicyNet(0.5), norm)
    torch.manual_seed(1)
    b = Policy(PolicyNet(0.5), norm)
    path = _straight()
    obs = _obs(path, y=0.2)
    ctrl = PolicyController(a, bmw)
    ctrl.safety.step_max = math.inf  # compare raw policy outputs
    expected = set()
    for p in (a, b):
        ctrl.set_policy(p)
        ctrl._first = False
        expected.add(ctrl(obs))
    assert len(expected) == 2
    stop = threading.Event()

    def swapper():
        while not stop.is_set():
            ctrl.set_policy(b if ctrl.policy is a else a)

    th = threading.Thread(target=swapper)
    th.start()
    try:
        seen = {ctrl(obs) for _ in range(3000)}
    finally:
        stop.set()
        th.join()
    assert seen <= expected


def test_arc_target_equals_the_paths_own_target_on_a_circle_with_no_error(bmw):
    from llpl.data.features import arc_target, target_from_path
    from llpl.track.path import Path

    th = np.linspace(0, np.pi, 400)
    circle = Path.from_points(60 * np.sin(th), 60 * (1 - np.cos(th)))
    s0 = 40.0
    x_r, y_r, psi = circle.pose_at(s0 - bmw.p.b)  # rear axle on the circle, heading along it
    x, y = x_r + bmw.p.b * np.cos(psi), y_r + bmw.p.b * np.sin(psi)
    args = (x, y, psi, s0, 12.0, 0.2, bmw.p.b, 0.3)
    plain = target_from_path(circle, *args)
    arc = arc_target(circle.x, circle.y, circle.psi, *args, 0.5)
    np.testing.assert_allclose(arc, plain, atol=2e-3)
    assert arc[3] == pytest.approx(12.0 * 0.3 / 60.0, rel=1e-2)  # heading change = v dt kappa


def test_arc_target_is_a_feasible_turn_back_towards_the_path(bmw):
    from llpl.data.features import arc_target
    from llpl.track.path import Path

    line = Path.from_points(np.linspace(0, 200, 201), np.zeros(201))
    # 0.4 m left of a straight, parallel: the arc turns right, heading change and offset of the same sign,
    # d_lat = d_yaw * a / 2 (a circle), unlike the plain target's pure offset with no heading change
    out = arc_target(line.x, line.y, line.psi, 50.0, 0.4, 0.0, 50.0, 12.0, 0.0, bmw.p.b, 0.3, 0.5)
    assert out[3] < 0 and out[2] < 0
    assert out[2] == pytest.approx(out[3] * 12.0 * 0.3 / 2, rel=1e-2)
    assert abs(out[2]) < 0.4 * 0.5  # only part of the error is asked for within the window
