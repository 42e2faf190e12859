"""The controller adapter: the same features as training, the far-off-path design, fallback, swaps."""

import math
import threading

import numpy as np
import pytest
import torch

from llpl.data.features import Samples, path_target
from llpl.policy.controller import PolicyController, TargetConfig
from llpl.policy.mlp import Normaliser, Policy, PolicyNet
from llpl.track.path import Path
from llpl.types import Observation

PLAIN = TargetConfig(lookahead=0.0, predict=0.0)  # the plain target of llpl.data.features, no prediction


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
    ctrl = PolicyController(pol, bmw, target=PLAIN)
    ctrl(_obs(path, y=0.4, yaw_rate=0.02))
    s = ctrl.last_input * pol.normaliser.std + pol.normaliser.mean
    np.testing.assert_allclose(s, [10.0, 0.02, -0.4, 0.0], atol=1e-9)


def test_controller_features_equal_path_target_on_a_curve(bmw):
    th = np.linspace(0, 1.5, 400)
    path = Path.from_points(60 * np.sin(th), 60 * (1 - np.cos(th)), speed=12.0, name="arc")
    pol = _spy(window=0.5)
    obs = _obs(path, x=20.0, y=3.6, yaw=0.3, speed=12.0, yaw_rate=0.2)
    ctrl = PolicyController(pol, bmw, clip_to_training_range=False, target=PLAIN)
    ctrl(obs)
    want = path_target(
        path.x, path.y, path.psi, obs.x, obs.y, obs.yaw, obs.s, obs.speed, obs.yaw_rate, bmw.p.b, 0.5
    )
    np.testing.assert_allclose(ctrl.last_input * pol.normaliser.std + pol.normaliser.mean, want, atol=1e-12)


def test_policy_trained_on_a_known_function_gets_the_right_inputs(bmw):
    # delta = -0.1 * d_lat: train on it, drive the adapter 0.5 m left of a straight -> about +0.05 rad
    rng = np.random.default_rng(1)
    s = np.column_stack([rng.uniform(5, 20, 6000), rng.normal(0, 0.1, 6000), rng.uniform(-1, 1, 6000),
                         rng.normal(0, 0.05, 6000)])  # fmt: skip
    from llpl.learn.imitation import ILConfig, train_il

    data = Samples(s, -0.1 * s[:, 2], np.arange(6000) * 0.01, {"window": 0.3})
    pol, _ = train_il(data, ILConfig(max_epochs=30), torch.Generator().manual_seed(0), steer_max=0.5)
    ctrl = PolicyController(pol, bmw, target=PLAIN)
    ctrl.safety.reset(0.05)  # no rate limit in the way
    ctrl._first = False
    assert ctrl(_obs(_straight(), y=0.5)) == pytest.approx(0.05, abs=0.004)


def test_far_off_path_target_is_clipped_to_the_training_range_and_flagged(bmw):
    path, pol = _straight(), _spy()
    ctrl = PolicyController(pol, bmw, target=PLAIN)
    ctrl(_obs(path, y=5.0))  # d_lat = -5 m, far beyond the training range of +-2 m
    n = pol.normaliser
    assert ctrl.last_input[2] == n.z_lo[2]  # clipped to the most extreme demonstrated request
    assert ctrl.last_ood and ctrl.safety.counts["ood"] == 1
    assert ctrl.last_z[2] == pytest.approx((-5.0 - n.mean[2]) / n.std[2])


def _norm():
    """A training range: speed 10-20 m/s, yaw rate +-0.5 rad/s, d_lat +-0.2 m, d_yaw +-0.1 rad."""
    lo, hi = np.array([10.0, -0.5, -0.2, -0.1]), np.array([20.0, 0.5, 0.2, 0.1])
    return Normaliser((lo + hi) / 2, (hi - lo) / 4, lo, hi)  # the range is +-2 std


def _arc(n, f, margin=1.0):
    """Steps 2a and 2c as the control step (`policy_step`) does them."""
    from llpl.policy.controller import _arc_at, _beyond, at_demonstrated_speed, edge_fraction

    args = (0.3, n.mean, 1 / n.std, n.z_lo, n.z_hi)
    g = at_demonstrated_speed(np.asarray(f, float), *args)
    return (
        _arc_at(g, edge_fraction(g, *args), 0.3)
        if _beyond(g, n.mean, 1 / n.std, n.z_lo, n.z_hi, margin)
        else g
    )


def test_a_demonstrated_request_passes_unchanged():
    from llpl.data.features import arc_features

    f = arc_features(15.0, 0.1, 0.01, 0.3)  # d_lat 0.10 m, d_yaw 0.045 rad: inside the range
    np.testing.assert_allclose(_arc(_norm(), f), f)


def test_at_a_speed_outside_the_demonstration_the_same_arc_is_asked_at_the_nearest_speed():
    from llpl.data.features import arc_features

    n, kappa = _norm(), 0.02
    g = _arc(n, arc_features(6.0, 0.1, kappa, 0.3))  # below the demonstrated 10-20 m/s
    np.testing.assert_allclose(g, arc_features(10.0, 0.1, kappa, 0.3))  # the same curvature at 10 m/s
    assert g[3] / (g[0] * 0.3) == pytest.approx(kappa)


def test_a_request_far_beyond_the_range_is_flattened_to_the_sharpest_demonstrated_arc():
    from llpl.data.features import arc_features

    n = _norm()
    f = arc_features(15.0, 0.0, -0.2, 0.3)  # a hard right turn: d_lat -1.9 m, far beyond -0.2 m
    g = _arc(n, f)
    z = (g - n.mean) / n.std
    assert g[2] < 0 and g[3] < 0  # the same direction
    assert (
        np.all(z[2:] >= n.z_lo[2:] - 1e-6) and np.isclose(z[2:], n.z_lo[2:], atol=1e-6).any()
    )  # at the edge
    np.testing.assert_allclose(g, arc_features(15.0, 0.0, g[3] / (15.0 * 0.3), 0.3))  # still one arc
    # beyond the range by less than the margin: left to the clip, so d_lat may stand at its edge alone
    near = arc_features(15.0, 0.0, 0.022, 0.3)  # d_lat 0.22 m: 0.2 std beyond
    np.testing.assert_allclose(_arc(n, near), near)


def test_the_flag_margin_says_when_to_hand_over_and_never_changes_how_the_policy_drives(bmw):
    """`SafetyConfig.ood_margin` (the flag) and `TargetConfig.flatten_margin` (step 2c) are two settings:
    without a fallback, a flag margin of 0 flags more requests and leaves what the network is asked as it
    was; a flatten margin of 0 flattens more of them and flags the same."""
    from llpl.policy.safety import SafetyConfig

    path, pol = _straight(), _spy(spread=(5.0, 0.5, 0.05, 0.02))  # arcs of d_lat, d_yaw up to 5 cm, 0.02 rad
    offsets = np.linspace(-1.0, 1.0, 41)  # beside the straight: from requests within the range to far beyond

    def drive(flag=1.0, flatten=1.0):
        asked, flags = [], []
        for y in offsets:
            ctrl = PolicyController(pol, bmw, SafetyConfig.for_vehicle(bmw, ood_margin=flag),
                                    target=TargetConfig(predict=0.0, flatten_margin=flatten))  # fmt: skip
            ctrl(_obs(path, y=y))
            asked.append(ctrl.last_input.copy())
            flags.append(ctrl.last_ood)
        return np.array(asked), np.array(flags)

    (base, base_ood), (flag0, flag0_ood), (flat0, flat0_ood) = drive(), drive(flag=0.0), drive(flatten=0.0)
    np.testing.assert_array_equal(flag0, base)
    assert flag0_ood.sum() > base_ood.sum()
    np.testing.assert_array_equal(flat0_ood, base_ood)
    assert np.any(np.abs(flat0 - base).max(axis=1) > 1e-3)
    with pytest.raises(ValueError, match="flatten_margin"):
        TargetConfig(flatten_margin=-1.0)


def _linear_policy():
    """A policy whose command is, to 1e-3 relative, linear in its standardised input (tanh layers used
    near zero): delta = c . z, so extrapolating along an arc from two points of it is exact."""
    net = PolicyNet(0.5)
    lin = [m for m in net.body if isinstance(m, torch.nn.Linear)]
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        lin[0].weight.copy_(1e-3 * torch.randn(lin[0].weight.shape, generator=g))
        lin[1].weight.copy_(torch.eye(lin[1].weight.shape[0]))
        lin[2].weight.copy_(0.5 * torch.randn(lin[2].weight.shape, generator=g))
        for m in lin:
            m.bias.zero_()
    return Policy(net, _norm(), window=0.3)


def _along_arc(pol, f, extrapolate):
    """Step 2b as the control step (`policy_step`) does it: (command, whether the step applies)."""
    from llpl.policy.controller import _extrapolated, edge_fraction

    g, norm = np.asarray(f, float), (pol.window, pol._mean, pol._inv_std, pol._z_lo, pol._z_hi)
    frac = edge_fraction(g, *norm)
    if not 0.0 < frac < 1.0:
        return 0.0, False
    return _extrapolated(g, frac, *norm, pol._wt, pol._bt, pol.steer_max, extrapolate), True


def test_near_the_path_a_request_beyond_the_range_is_extrapolated_along_its_arc():
    from llpl.data.features import arc_features
    from llpl.policy.controller import _arc_at, edge_fraction

    pol = _linear_policy()
    n = pol.normaliser
    kappa = 0.03  # at 15 m/s: d_lat 0.30 m, beyond the range's 0.2 m; the sharpest arc in range ~0.0198 1/m
    f = arc_features(15.0, 0.0, kappa, 0.3)
    edge = _arc_at(f, edge_fraction(f, 0.3, pol._mean, pol._inv_std, pol._z_lo, pol._z_hi), 0.3)
    frac = edge[3] / f[3]
    assert 0.6 < frac < 0.7

    def network_at(k):  # the (linear) network's own command for the arc of curvature k, unclipped
        return pol.act(arc_features(15.0, 0.0, k, 0.3))

    d, ok = _along_arc(pol, f, 0.0)  # no extrapolation: the sharpest arc in range
    assert ok and d == pytest.approx(network_at(frac * kappa), rel=3e-3)
    d, ok = _along_arc(pol, f, 0.2)  # up to 1.2 x that arc's curvature
    assert ok and d == pytest.approx(network_at(1.2 * frac * kappa), rel=3e-3)
    d, ok = _along_arc(pol, f, 1.0)  # 2 x reaches the request itself
    assert ok and d == pytest.approx(network_at(kappa), rel=3e-3)
    assert abs(d) > abs(network_at(frac * kappa)) * 1.4
    assert not _along_arc(pol, arc_features(15.0, 0.0, 0.01, 0.3), 1.0)[1]  # within the range: not used
    assert n.z_hi[2] < ((f - n.mean) / n.std)[2]


def test_the_extrapolation_fades_out_with_the_offset_from_the_path(bmw):
    from llpl.policy.controller import FULL_OFFSET
    from llpl.policy.safety import SafetyConfig

    pol = _linear_policy()
    th = np.linspace(0.0, 2.0, 800)
    circle = Path.from_points(20 * np.sin(th), 20 * (1 - np.cos(th)), speed=15.0, name="circle")  # beyond

    def command(extrapolate, off):
        safety = SafetyConfig(bmw.steer_max, 1e6, 0.01, 1.0)  # no rate limit: the raw command
        target = TargetConfig(predict=0.0, extrapolate=extrapolate)
        ctrl = PolicyController(pol, bmw, safety=safety, target=target)
        t = 0.6
        x, y = (20 - off) * math.sin(t), 20 - (20 - off) * math.cos(t)
        return ctrl(_obs(circle, x=x, y=y, yaw=t, speed=15.0, yaw_rate=0.45))

    assert abs(command(1.0, 0.0)) > 1.2 * abs(command(0.0, 0.0))  # on the path: beyond the edge's command
    far = 1.2 * FULL_OFFSET
    assert command(1.0, far) == pytest.approx(command(0.0, far), abs=1e-12)  # off the path: as without


def test_from_far_beside_the_path_the_policy_is_asked_for_one_arc_within_its_range(bmw):
    """5 m beside a straight: the box clip alone would put d_lat and d_yaw both at their edges, a pair no
    arc makes; the controller asks for the sharpest demonstrated arc instead."""
    pol = Policy(PolicyNet(0.5), _norm(), window=0.3)
    ctrl = PolicyController(pol, bmw, target=TargetConfig(predict=0.0))
    ctrl(_obs(_straight(), y=5.0, speed=15.0))
    n, zc = pol.normaliser, ctrl.last_input
    s = zc * n.std + n.mean
    assert ctrl.last_ood and s[2] < 0 and s[3] < 0
    assert np.all(zc >= n.z_lo - 1e-9) and np.all(zc <= n.z_hi + 1e-9)
    kappa = s[3] / (15.0 * 0.3)
    assert s[2] == pytest.approx((1 - math.cos(s[3])) / kappa, rel=1e-6)


def test_the_look_ahead_is_never_shorter_than_its_minimum(bmw):
    from llpl.data.features import arc_target

    line = Path.from_points(np.linspace(0, 200, 201), np.zeros(201))
    # at 5 m/s, 0.3 s is 1.5 m; with a 3.5 m minimum the arc aims 3.5 m ahead: a gentler turn back
    args = (line.x, line.y, line.psi, 50.0, 0.4, 0.0, 50.0, 5.0, 0.0, 0.0, 0.3, 0.3)
    short, floor = arc_target(*args, 0.0), arc_target(*args, 3.5)
    chord2 = (3.5**2 + 0.4**2) / (1.5**2 + 0.4**2)  # kappa = 2 y_L / L^2, L the chord to the point aimed at
    assert short[3] / floor[3] == pytest.approx(chord2, rel=1e-3)


def test_the_minimum_look_ahead_grows_with_the_offset_and_leaves_tracking_on_the_path_alone(bmw):
    from llpl.data.features import arc_target
    from llpl.policy.controller import FULL_OFFSET

    path, pol, target = _straight(), _spy(), TargetConfig(predict=0.0)
    n = pol.normaliser

    def seen(y):  # the controller's unclipped target, 5 m/s, y m beside the straight
        ctrl = PolicyController(pol, bmw, target=target)
        ctrl(_obs(path, y=y, speed=5.0))
        return ctrl.last_z * n.std + n.mean

    def arc(y, ahead):
        x_r = 50.0 - bmw.p.b
        return arc_target(path.x, path.y, path.psi, x_r, y, 0.0, x_r, 5.0, 0.0, 0.0, 0.3, 0.3, ahead)

    ahead = target.min_lookahead  # 7 m
    np.testing.assert_allclose(seen(0.01), arc(0.01, ahead * 0.01 / FULL_OFFSET), atol=1e-9)  # < 1.5 m: none
    np.testing.assert_allclose(seen(1.0), arc(1.0, ahead), atol=1e-9)  # in full


def test_out_of_distribution_hands_over_to_the_fallback(bmw):
    path = _straight()
    ctrl = PolicyController(_spy(), bmw, fallback=lambda obs: 0.3, target=PLAIN)
    ctrl(_obs(path, y=0.0, steer=0.3))
    assert ctrl.safety.counts["fallback"] == 0
    assert ctrl(_obs(path, y=6.0, steer=0.3)) == pytest.approx(0.3)
    assert ctrl.safety.counts["fallback"] == 1


def test_the_fallback_keeps_the_command_for_the_hold_then_hands_back(bmw):
    """One step out of distribution: the fallback steers it and the next fallback_hold / dt steps in
    distribution too (one handover, not a flip per step), then the policy again; `reset` ends a hold."""
    from llpl.policy.safety import SafetyConfig

    path = _straight()
    safety = SafetyConfig.for_vehicle(bmw, fallback_hold=0.05)  # 5 steps of 10 ms
    ctrl = PolicyController(_spy(), bmw, safety, fallback=lambda obs: 0.0, target=PLAIN)
    ctrl(_obs(path, speed=30.0))  # beyond the demonstrated 5-15 m/s
    assert ctrl.last_ood and ctrl.safety.counts["fallback"] == 1
    for _ in range(5):
        ctrl(_obs(path, y=0.0))
        assert not ctrl.last_ood
    assert ctrl.safety.counts["fallback"] == 6 and ctrl.safety.counts["handovers"] == 1
    ctrl(_obs(path, y=0.0))  # the hold is over
    assert ctrl.safety.counts["fallback"] == 6
    ctrl(_obs(path, speed=30.0))
    ctrl.reset()  # a new drive: no hold carried over
    ctrl(_obs(path, y=0.0))
    assert ctrl.safety.counts["fallback"] == 0


def test_a_request_inside_the_range_but_far_from_every_sample_is_flagged(bmw):
    """Demonstrated: slow while turning left, fast while turning right. Straight on at the mid speed lies
    inside every feature's range, but 1.4 std from both: with the coverage cells it is out of distribution
    and the fallback drives; from a file without cells (the range only) it is not."""
    from llpl.policy.safety import SafetyConfig

    rng = np.random.default_rng(0)
    noise = rng.normal(size=(1000, 4)) * [0.2, 0.01, 0.01, 0.005]
    s = np.where(np.arange(1000)[:, None] % 2 == 0, [5.0, 0.5, 0.0, 0.0], [20.0, -0.5, 0.0, 0.0]) + noise
    pol = Policy(PolicyNet(0.5), Normaliser.fit(s))
    n = pol.normaliser
    safety = SafetyConfig.for_vehicle(bmw, ood_margin=0.5, fallback_hold=0.0)  # the flag alone, no hold
    path = _straight()
    obs = _obs(path, speed=12.5, steer=0.01)
    ctrl = PolicyController(pol, bmw, safety, fallback=lambda obs: 0.01, target=PLAIN)
    assert ctrl(obs) == pytest.approx(0.01) and ctrl.last_ood and ctrl.safety.counts["fallback"] == 1
    assert np.all(ctrl.last_z >= n.z_lo - 0.5) and np.all(ctrl.last_z <= n.z_hi + 0.5)  # inside the box
    ctrl.set_policy(Policy(pol.net, Normaliser(n.mean, n.std, n.lo, n.hi)))  # the range only
    ctrl(obs)
    assert not ctrl.last_ood and ctrl.safety.counts["fallback"] == 1
    ctrl.set_policy(pol)
    ctrl(_obs(path, speed=5.0, yaw_rate=0.5))  # a demonstrated state: the policy drives
    assert not ctrl.last_ood and ctrl.safety.counts["fallback"] == 1


def test_the_fallback_is_a_hot_standby_told_what_was_sent(bmw):
    """It runs every step (its state stays current), and a stateful one hears the command the actuator got,
    whoever decided it: the MPC's servo model then starts a handover from the real wheel angle."""
    from llpl.baselines.mpc import MPC

    class Standby:
        def __init__(self):
            self.calls, self.sent = 0, []

        def __call__(self, obs):
            self.calls += 1
            return -0.2

        def commanded(self, u):
            self.sent.append(u)

    path, standby = _straight(), Standby()
    ctrl = PolicyController(_spy(), bmw, fallback=standby, target=PLAIN)
    first = ctrl(_obs(path, y=0.0, steer=0.0))  # in distribution: the policy's command is sent
    second = ctrl(_obs(path, y=6.0, steer=0.0))  # out of it: the fallback's (rate-limited)
    assert standby.calls == 2 and standby.sent == [first, second] and second < first  # toward -0.2
    mpc = MPC(bmw)
    mpc.commanded(0.05)
    assert mpc._cmd == 0.05  # what its servo model and rate bound go on from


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
    from llpl.data.features import arc_target
    from llpl.track.path import Path

    th = np.linspace(0, np.pi, 400)
    circle = Path.from_points(60 * np.sin(th), 60 * (1 - np.cos(th)))
    s0 = 40.0
    x_r, y_r, psi = circle.pose_at(s0 - bmw.p.b)  # rear axle on the circle, heading along it
    x, y = x_r + bmw.p.b * np.cos(psi), y_r + bmw.p.b * np.sin(psi)
    args = (x, y, psi, s0, 12.0, 0.2, bmw.p.b, 0.3)
    plain = path_target(circle.x, circle.y, circle.psi, *args)
    arc = arc_target(circle.x, circle.y, circle.psi, *args, 0.5, 0.0)
    np.testing.assert_allclose(arc, plain, atol=2e-3)
    assert arc[3] == pytest.approx(12.0 * 0.3 / 60.0, rel=1e-2)  # heading change = v dt kappa


def test_arc_target_is_a_feasible_turn_back_towards_the_path(bmw):
    from llpl.data.features import arc_target
    from llpl.track.path import Path

    line = Path.from_points(np.linspace(0, 200, 201), np.zeros(201))
    # 0.4 m left of a straight, parallel: the arc turns right, heading change and offset of the same sign,
    # d_lat = d_yaw * a / 2 (a circle), unlike the plain target's pure offset with no heading change
    out = arc_target(line.x, line.y, line.psi, 50.0, 0.4, 0.0, 50.0, 12.0, 0.0, bmw.p.b, 0.3, 0.5, 0.0)
    assert out[3] < 0 and out[2] < 0
    assert out[2] == pytest.approx(out[3] * 12.0 * 0.3 / 2, rel=1e-2)
    assert abs(out[2]) < 0.4 * 0.5  # only part of the error is asked for within the window


def test_predicted_pose_stays_on_the_circle_the_vehicle_drives():
    from llpl.data.features import predicted_pose

    # at 12 m/s and 0.2 rad/s a point drives a circle of radius 60 m around (0, 60); after 0.5 s it has
    # turned by 0.1 rad and is still on that circle, 6 m further along
    x, y, course, s = predicted_pose(0.0, 0.0, 0.0, 10.0, 12.0, 0.2, 0.5)
    assert course == pytest.approx(0.1)
    assert (x, y) == pytest.approx((60 * math.sin(0.1), 60 * (1 - math.cos(0.1))), abs=1e-12)
    assert s == pytest.approx(16.0)
    # straight ahead with no yaw rate; standing still goes nowhere
    want = (1.0, 4.0, math.pi / 2, 2.0)
    assert predicted_pose(1.0, 2.0, math.pi / 2, 0.0, 10.0, 0.0, 0.2) == pytest.approx(want)
    assert predicted_pose(1.0, 2.0, 0.3, 5.0, 0.0, 0.1, 0.2)[:2] == pytest.approx((1.0, 2.0))


def test_course_slip_is_heading_minus_the_direction_of_motion():
    from llpl.data.features import course_slip

    # moving along +x while pointing 0.02 rad to the left of it: slip 0.02 rad; heading taken between steps
    assert course_slip(0.0, 0.0, 0.01, 0.12, 0.0, 0.03, 0.0) == pytest.approx(0.02)
    # across the +-pi seam
    assert course_slip(0.0, 0.0, math.pi - 0.01, -0.12, 0.0, -math.pi + 0.03, 0.0) == pytest.approx(0.01)
    assert course_slip(1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.005) == 0.005  # did not move: keeps the last value


def test_controller_sees_the_path_from_the_rear_axles_course(bmw):
    # the rear axle moves along +x, the heading points 0.03 rad to the left of that: on the second step
    # the controller measures the slip and its target equals the one seen from a vehicle heading along +x
    path, pol = _straight(), _spy()
    b, beta = bmw.p.b, 0.03

    def obs_at(rx):
        return _obs(path, x=rx + b * math.cos(beta), y=b * math.sin(beta), yaw=beta)

    ctrl = PolicyController(pol, bmw, clip_to_training_range=False, target=TargetConfig(predict=0.0))
    ctrl(obs_at(50.0))
    ctrl(obs_at(50.12))
    assert ctrl.slip == pytest.approx(beta)
    ref = PolicyController(pol, bmw, clip_to_training_range=False, target=TargetConfig(predict=0.0))
    ref(_obs(path, x=50.12 + b, y=0.0, yaw=0.0))
    np.testing.assert_allclose(ctrl.last_z[2:], ref.last_z[2:], atol=1e-9)
    heading = PolicyController(
        pol, bmw, clip_to_training_range=False, target=TargetConfig(predict=0.0, course_frame=False)
    )
    heading(obs_at(50.0))
    heading(obs_at(50.12))
    assert heading.slip == 0.0 and abs(heading.last_z[3] - ref.last_z[3]) > 1e-3


def test_slip_filter_low_passes_the_measured_slip(bmw):
    # the same motion as above, a slip of 0.03 rad from the second step on: raw (the default) the controller
    # takes it at once; with a time constant tau it moves towards it by dt / (tau + dt) of the gap each step
    path, pol = _straight(), _spy()
    b, beta, dt, tau = bmw.p.b, 0.03, 0.01, 0.09

    def drive(target, steps):
        ctrl = PolicyController(pol, bmw, clip_to_training_range=False, target=target)
        slips = []
        for k in range(steps):
            rx = 50.0 + 0.12 * k
            ctrl(_obs(path, x=rx + b * math.cos(beta), y=b * math.sin(beta), yaw=beta))
            slips.append(ctrl.slip)
        return slips

    assert drive(TargetConfig(predict=0.0), 3) == pytest.approx([0.0, beta, beta])
    filtered = drive(TargetConfig(predict=0.0, slip_filter=tau), 6)
    alpha = dt / (tau + dt)
    expected = [0.0] + [beta * (1.0 - (1.0 - alpha) ** n) for n in range(1, 6)]
    assert filtered == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert 0.0 < filtered[1] < filtered[-1] < beta
    with pytest.raises(ValueError, match="slip_filter"):
        TargetConfig(slip_filter=-0.1)
    with pytest.raises(ValueError, match="slip_filter"):
        TargetConfig(slip_filter=math.inf)


def test_delay_compensation_changes_nothing_on_a_circle_with_no_error(bmw):
    # on a constant-curvature path, driven exactly, the predicted pose is on the path again: the target
    # with prediction equals the target without it
    th = np.linspace(0, np.pi, 600)
    circle = Path.from_points(60 * np.sin(th), 60 * (1 - np.cos(th)), speed=12.0)
    s0 = 40.0
    x_r, y_r, psi = circle.pose_at(s0 - bmw.p.b)
    x, y = x_r + bmw.p.b * np.cos(psi), y_r + bmw.p.b * np.sin(psi)
    pol = _spy()
    obs = Observation(0.0, x, y, psi, 12.0, 12.0 / 60.0, 0.0, 0.0, 0.0, s0, 0.0, 0.0, 1 / 60, 12.0, 0, 0,
                      circle)  # fmt: skip
    seen = []
    for predict in (0.0, 0.2):
        ctrl = PolicyController(pol, bmw, clip_to_training_range=False, target=TargetConfig(predict=predict))
        ctrl(obs)
        seen.append(ctrl.last_input * pol.normaliser.std + pol.normaliser.mean)
    np.testing.assert_allclose(seen[1], seen[0], atol=2e-3)


def test_delay_compensation_turns_earlier_towards_a_curve(bmw):
    # on a straight that turns left 4 m ahead, heading along it at 12 m/s: from the rear axle the look-ahead
    # point (0.3 s, 3.6 m) is still on the straight, from the rear axle 0.2 s later it is in the curve
    xs = np.linspace(0, 55, 111)
    th = np.linspace(0, 1.0, 200)[1:]
    path = Path.from_points(np.r_[xs, 55 + 30 * np.sin(th)], np.r_[np.zeros_like(xs), 30 * (1 - np.cos(th))],
                            speed=12.0)  # fmt: skip
    obs = _obs(path, x=51.0, speed=12.0)
    d_yaw = []
    for predict in (0.0, 0.2):
        ctrl = PolicyController(
            _spy(), bmw, clip_to_training_range=False, target=TargetConfig(predict=predict)
        )
        ctrl(obs)
        d_yaw.append((ctrl.last_input * ctrl.policy.normaliser.std + ctrl.policy.normaliser.mean)[3])
    assert abs(d_yaw[0]) < 1e-6 < d_yaw[1]


def test_negative_prediction_horizon_or_extrapolation_is_refused():
    with pytest.raises(ValueError, match="predict"):
        TargetConfig(predict=-0.1)
    with pytest.raises(ValueError, match="extrapolate"):
        TargetConfig(extrapolate=-1.0)


def test_warm_up_leaves_the_controller_as_if_it_had_never_stepped(bmw):
    path, pol = _straight(), _spy()
    obs = _obs(path, y=0.4, yaw_rate=0.02, steer=0.01)
    fresh, warmed = PolicyController(pol, bmw), PolicyController(pol, bmw)
    warmed.warm_up(_obs(path, y=-0.3, steer=-0.02))  # another state: nothing of it may remain
    assert warmed.safety.counts["steps"] == 0 and np.isnan(warmed._state[:3]).all()
    for k in range(3):  # the same commands, step by step (rate limiter and last pose included)
        o = obs._replace(t=0.01 * k, x=50.0 + 0.1 * k)
        assert warmed(o) == fresh(o)


def test_controllers_by_name_take_a_fallback_for_a_policy_only(bmw, tmp_path):
    from llpl.baselines.geometric import Stanley
    from llpl.controllers import make_controller

    _spy().save(tmp_path / "p.safetensors")
    ctrl = make_controller(str(tmp_path / "p.safetensors"), bmw, fallback="stanley")
    assert isinstance(ctrl, PolicyController) and isinstance(ctrl.fallback, Stanley)
    assert ctrl.handover.hold_steps == 20  # SafetyConfig's default hold, 0.2 s of 10 ms steps
    held = make_controller(str(tmp_path / "p.safetensors"), bmw, fallback="stanley", fallback_hold=0.5)
    assert held.handover.hold_steps == 50
    assert make_controller(str(tmp_path / "p.safetensors"), bmw).fallback is None
    with pytest.raises(ValueError, match="a fallback hold needs a fallback controller"):
        make_controller(str(tmp_path / "p.safetensors"), bmw, fallback_hold=0.5)
    with pytest.raises(ValueError, match="unknown fallback controller 'nosuch'"):
        make_controller(str(tmp_path / "p.safetensors"), bmw, fallback="nosuch")
    with pytest.raises(ValueError, match="hands over from a learned policy"):
        make_controller("mpc", bmw, fallback="stanley")
    # a misspelt name gets the choices, a path that is not there is named as missing
    with pytest.raises(ValueError, match="unknown controller 'stanly'; choose one of stanley"):
        make_controller("stanly", bmw)
    with pytest.raises(ValueError, match="gone.safetensors: no such policy file or knowledge store"):
        make_controller(str(tmp_path / "gone.safetensors"), bmw)


def test_simulate_with_a_fallback_logs_and_counts_where_it_drove(tmp_path):
    """`llpl simulate --fallback`: the log's control stream marks the steps the fallback drove, and
    metrics.json counts them and the takeovers (a policy demonstrated at 5-15 m/s, driven at 25 m/s: out
    of distribution throughout, one takeover)."""
    import json

    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from llpl.cli import app

    x = np.arange(0.0, 100.0, 1.0)
    np.savetxt(tmp_path / "straight.csv", np.column_stack([x, np.zeros_like(x)]), delimiter=",",
               header="x,y", comments="")  # fmt: skip
    _spy().save(tmp_path / "p.safetensors")
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["simulate", "--track", str(tmp_path / "straight.csv"), "--controller",
                                 str(tmp_path / "p.safetensors"), "--fallback", "stanley", "--speed", "25",
                                 "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    safety = json.loads((out / "metrics.json").read_text())["safety"]
    assert safety["handovers"] == 1 and safety["fallback"] == safety["steps"] > 0
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["speed"] == 25.0 and summary["seed"] == 0 and summary["units"]["heading_rmse"] == "rad"
    assert set(summary["metrics"]["all"]) <= set(summary["units"])  # every metric has its unit
    t = pq.read_table(out / "log.parquet")
    control = t.filter(pc.equal(t["stream"], "control"))
    marked = control["control.fallback"].to_numpy(zero_copy_only=False)
    assert len(marked) == safety["steps"] and (marked == 1).all()
    assert "the fallback took over 1 times" in " ".join(r.output.split())
    r = CliRunner().invoke(app, ["simulate", "--track", str(tmp_path / "straight.csv"), "--fallback-hold",
                                 "0.5", "--out", str(tmp_path / "x")])  # fmt: skip
    assert r.exit_code == 2 and "needs a fallback controller" in r.output
    # 0 drove nowhere forever, a negative speed ended in a ZeroDivisionError, 1e6 "completed" with a lost path
    for speed in ("0", "-5", "1e6"):
        args = ["simulate", "--track", "dlc", "--speed", speed, "--out", str(tmp_path / "x")]
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and "speed must be in (0, 70) m/s" in r.output, r.output
    r = CliRunner().invoke(app, ["simulate", "--controller", str(tmp_path), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no knowledge store" in r.output, r.output  # a folder without store.db


@pytest.mark.parametrize("field", ["speed", "yaw_rate", "x", "s"])  # s: an index into the path
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_sensor_value_holds_the_last_command_with_a_fallback_too(bmw, field, bad):
    """Stanley turned a NaN into full lock (its clamps were comparisons) and the handover let it steer; the
    filter holds the last command whatever the fallback, counts it, and the fallback is not asked."""
    from llpl.baselines.geometric import Stanley

    path = _straight()
    asked = []

    def stanley(obs, s=Stanley(bmw)):
        asked.append(obs.t)
        return s(obs)

    for fallback in (None, stanley):
        ctrl = PolicyController(_spy(), bmw, fallback=fallback, target=PLAIN)
        held = ctrl(_obs(path, y=0.1))
        n = len(asked)
        for _ in range(50):
            o = _obs(path, y=0.1)._replace(**{field: bad})
            assert ctrl(o) == held
        assert ctrl.safety.counts["nan"] == 50 and len(asked) == n
        assert ctrl(_obs(path, y=0.1)) == pytest.approx(held, abs=bmw.steer_v_max * 0.01 + 1e-12)
    assert math.isnan(Stanley(bmw)(_obs(path)._replace(speed=math.nan)))


def test_a_non_finite_first_step_is_counted_and_holds_the_measured_wheel_angle(bmw):
    """The rate limiter had started from the measured angle at the first finite step, wiping the count of a
    non-finite first one."""
    path = _straight()
    ctrl = PolicyController(_spy(), bmw, target=PLAIN)
    assert ctrl(_obs(path, y=0.1)._replace(yaw_rate=math.nan, steer=0.01)) == 0.01
    ctrl(_obs(path, y=0.1))
    assert ctrl.safety.counts["nan"] == 1 and ctrl.safety.counts["steps"] == 2


def test_far_beside_the_path_is_out_of_distribution_whatever_the_request(bmw):
    """From hundreds of metres off, the arc back is nearly straight and passes as a demonstrated request:
    the request alone raised no flag there; the offset beyond SafetyConfig.max_offset does."""
    from llpl.policy.safety import SafetyConfig

    path = _straight()
    for max_offset, expected in ((8.0, (False, True, True)), (1e7, (False, False, False))):
        safety = SafetyConfig.for_vehicle(bmw)
        ctrl = PolicyController(_spy(), bmw, SafetyConfig(**{**safety.__dict__, "max_offset": max_offset}),
                                fallback=lambda obs: 0.0, target=TargetConfig(predict=0.0))  # fmt: skip
        for y, flagged in zip((0.1, 300.0, 1e6), expected, strict=True):
            ctrl.reset()
            ctrl(_obs(path, y=y))
            assert ctrl.last_ood is flagged, (max_offset, y)
    with pytest.raises(ValueError, match="max_offset"):
        SafetyConfig(0.5, 0.4, max_offset=0.0)
