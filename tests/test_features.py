"""The policy's features (eq. 4-6): what samples_from_log computes against the ground truth, and that
training (from logs) and driving (from the path, path_target) produce the same numbers.

Stated tolerances (measured on this code, with margin; see each test):
- a kinematic log along a path: features equal the path's targets to 1e-3 m and 1e-4 rad;
- noiseless KS plant: features equal the true rear-axle displacement to 2e-4 m and 1e-6 rad;
- noiseless MB plant: d_yaw to 5e-4 rad; d_lat to 0.1 m max / 0.04 m RMS, the whole difference being the
  rear tyres' slip that dead reckoning cannot see (after adding it back: 1e-3 m);
- field-grade noise at the paper's rates (IMU 100 Hz, steering 10 Hz): d_yaw RMSE < 2e-3 rad, d_lat RMSE
  < 5e-3 m beyond the slip, labels (steering) RMSE < 4e-3 rad.
"""

import math

import numpy as np
import pytest

from llpl.baselines.geometric import Stanley
from llpl.data.features import (
    DEFAULT_WINDOW,
    FEATURES,
    Samples,
    dead_reckon,
    path_target,
    resample,
    samples_from_log,
    window_displacement,
)
from llpl.sim.rollout import SimConfig, rollout
from llpl.sim.sensors import SensorConfig
from llpl.track import double_lane_change
from llpl.track.path import Path
from llpl.types import Log

W = DEFAULT_WINDOW


def _circle(radius=40.0, speed=10.0):
    th = np.linspace(0.0, 1.5 * np.pi, 400)
    return Path.from_points(radius * np.sin(th), radius * (1 - np.cos(th)), speed=speed, name="circle")


def _truth_displacement(log, t, window, rear):
    """True rear-axle (d_lat, d_yaw) over [t, t + window] from the truth stream (CoG pose, `rear` [m])."""
    tr = log["truth"]
    rx = tr["x"] - rear * np.cos(tr["yaw"])
    ry = tr["y"] - rear * np.sin(tr["yaw"])
    yaw = np.unwrap(tr["yaw"])

    def at(q, tt):
        return np.interp(tt, tr["t"], q)

    return window_displacement(
        at(rx, t), at(ry, t), at(yaw, t), at(rx, t + window), at(ry, t + window), at(yaw, t + window)
    )


def _rear_slip(log, t, window, rear):
    """Integral of the rear axle's lateral velocity v_y - b r [m/s] over the window: what dead reckoning
    along the heading leaves out (small-angle form)."""
    tr = log["truth"]
    vl = tr["v_y"] - rear * tr["yaw_rate"]
    c = np.concatenate([[0.0], np.cumsum(0.5 * (vl[1:] + vl[:-1]) * np.diff(tr["t"]))])
    return np.interp(t + window, tr["t"], c) - np.interp(t, tr["t"], c)


def _drive(bmw, path, model, sensors=SensorConfig()):
    log = rollout(path, bmw, Stanley(bmw), SimConfig(model=model, sensors=sensors), seed=1).log
    s = samples_from_log(log)
    inside = s.t + W <= log["truth"]["t"][-1] + 1e-9  # the truth stream ends one step before the IMU
    return log, s.subset(inside)


def _kinematic_log_along(path, speed, s0, duration, rear):
    """A log of a rear axle moving exactly along `path` at `speed`: IMU 100 Hz, steering 10 Hz."""
    t = np.arange(0.0, duration, 0.01)
    sr = s0 + speed * t  # rear-axle arc length [m]
    kappa = np.interp(sr, path.s, path.kappa)
    ts = np.arange(0.0, duration, 0.1)
    log = Log(
        {
            "imu": {"t": t, "yaw_rate": speed * kappa, "accel_x": 0 * t, "accel_y": speed**2 * kappa},
            "speed": {"t": t, "speed": np.full_like(t, speed)},
            "steering": {"t": ts, "angle": np.arctan(2.58 * np.interp(s0 + speed * ts, path.s, path.kappa))},
        },
        {"vehicle": "test", "wheelbase": 2.58, "steer_max": 1.0},
    )
    return log, sr


def test_log_driven_exactly_along_a_path_yields_the_paths_own_targets():
    path = double_lane_change(speed=12.0)
    rear, v = 1.42, 12.0
    log, sr = _kinematic_log_along(path, v, 20.0, 12.0, rear)
    s = samples_from_log(log)
    assert len(s) > 1000
    k = np.rint(s.t / 0.01).astype(int)
    targets = []
    for i in k:
        rx, ry, psi = path.pose_at(sr[i])
        cx, cy = rx + rear * math.cos(psi), ry + rear * math.sin(psi)  # centre of gravity
        targets.append(
            path_target(path.x, path.y, path.psi, cx, cy, psi, sr[i] + rear, v, v * path.kappa[0], rear, W)
        )
    targets = np.asarray(targets)
    np.testing.assert_allclose(s.s[:, 2], targets[:, 2], atol=1e-3)  # d_lat [m]
    np.testing.assert_allclose(s.s[:, 3], targets[:, 3], atol=1e-4)  # d_yaw [rad]
    assert np.abs(targets[:, 2]).max() > 0.1  # the lane change makes the check non-trivial


def test_noiseless_ks_features_equal_the_rear_axle_truth(bmw):
    # KS's rear axle has no slip: dead reckoning is exact up to integration (truth reports the centre of
    # gravity, the rear axle is p.b behind it)
    for path in (double_lane_change(12.0, bmw.width), _circle()):
        log, s = _drive(bmw, path, "ks")
        d_lat, d_yaw = _truth_displacement(log, s.t, W, rear=bmw.p.b)
        assert np.abs(s.s[:, 2] - d_lat).max() < 2e-4
        assert np.abs(s.s[:, 3] - d_yaw).max() < 1e-6
        assert np.abs(d_lat).max() > 0.1


def test_noiseless_mb_features_match_the_truth_up_to_rear_slip(bmw):
    b = bmw.p.b  # CoG to rear axle [m]
    for path in (double_lane_change(12.0, bmw.width), _circle()):
        log, s = _drive(bmw, path, "mb")
        d_lat, d_yaw = _truth_displacement(log, s.t, W, rear=b)
        err = d_lat - s.s[:, 2]
        assert np.abs(s.s[:, 3] - d_yaw).max() < 5e-4  # the yaw rate is measured: heading change exact
        assert np.abs(err).max() < 0.1 and np.sqrt(np.mean(err**2)) < 0.04
        # and the difference is the rear slip: adding it back leaves integration error only
        assert np.abs(err - _rear_slip(log, s.t, W, b)).max() < 1e-3


def test_field_grade_noise_at_the_papers_rates_stays_within_the_looser_bound(bmw):
    b = bmw.p.b
    sensors = SensorConfig.field_grade()
    assert (sensors.imu.rate, sensors.steering.rate) == (100.0, 10.0)
    log, s = _drive(bmw, double_lane_change(12.0, bmw.width), "mb", sensors)
    d_lat, d_yaw = _truth_displacement(log, s.t, W, rear=b)
    slip = _rear_slip(log, s.t, W, b)
    assert np.sqrt(np.mean((s.s[:, 3] - d_yaw) ** 2)) < 2e-3
    assert np.sqrt(np.mean((d_lat - slip - s.s[:, 2]) ** 2)) < 5e-3
    delta_true = np.interp(s.t, log["truth"]["t"], log["truth"]["delta"])
    assert np.sqrt(np.mean((s.delta - delta_true) ** 2)) < 4e-3  # 10 Hz steering, interpolated


def _log_with_gap(t0, t1):
    t = np.arange(0.0, 10.0, 0.01)
    keep = (t < t0) | (t >= t1)
    ts = np.arange(0.0, 10.0, 0.1)
    return Log(
        {
            "imu": {
                "t": t[keep],
                "yaw_rate": np.full(keep.sum(), 0.1),
                "accel_x": 0 * t[keep],
                "accel_y": 0 * t[keep],
            },
            "speed": {"t": t, "speed": np.full_like(t, 10.0)},
            "steering": {"t": ts, "angle": np.full_like(ts, 0.03)},
        }
    )


def test_gaps_are_not_bridged_no_window_crosses_a_dropped_half_second():
    log = _log_with_gap(4.0, 4.5)
    s = samples_from_log(log)
    last_before, first_after = 4.0 - 0.01, 4.5  # IMU stamps around the gap [s]
    crosses = (s.t < first_after) & (s.t + W > last_before)
    assert not crosses.any()
    assert (s.t + W <= last_before + 1e-9).any() and (s.t >= first_after - 1e-9).any()  # both sides kept
    # the windows inside real support survive: starts in [0, 3.99 - W] and [4.5, 9.9 - W] at 100 Hz (the
    # common clock ends with the 10 Hz steering at 9.9 s); the stamp right before the gap may count as
    # inside it, costing at most one sample
    expected = (round((3.99 - W) / 0.01) + 1) + (round((9.9 - W - 4.5) / 0.01) + 1)
    assert expected - 1 <= len(s) <= expected
    assert s.t[s.t > 4.0][0] == pytest.approx(4.5)


def test_no_kept_window_holds_a_point_of_a_gap_its_last_point_included():
    log = _log_with_gap(4.0, 4.5)
    r = resample(log)
    n = round(W / 0.01)
    s = samples_from_log(log)
    k = np.rint((s.t - r.t[0]) / 0.01).astype(int)  # each sample's index on the common clock
    assert all(r.valid[i : i + n + 1].all() for i in k)  # the points k ... k + n, both ends included
    # and every such window is kept: the count is exact
    whole = [i for i in range(len(r.t) - n) if r.valid[i : i + n + 1].all()]
    assert k.tolist() == whole
    # the resampled points 3.99 ... 4.49 s are in the gap: starts 0 ... 3.68 s and 4.50 ... 9.60 s are kept
    assert np.flatnonzero(~r.valid)[[0, -1]].tolist() == [399, 449] and len(s) == 369 + 511


def test_the_label_is_the_steering_at_the_sample_s_own_time():
    """A steering ramp (0.01 rad/s): each sample's delta is the ramp at its own time t_k, not 10 ms later."""
    log = _log_with_gap(4.0, 4.5)
    ts = log["steering"]["t"]
    log.streams["steering"]["angle"] = 0.01 * ts
    s = samples_from_log(log)
    assert len(s) > 500
    np.testing.assert_allclose(s.delta, 0.01 * s.t, rtol=0, atol=1e-9)


def test_constant_turn_gives_the_closed_form_displacement():
    # v = 10 m/s, r = 0.1 rad/s: radius 100 m, heading change r W, lateral offset R (1 - cos(r W))
    t = np.arange(0.0, 5.0, 0.01)
    ts = np.arange(0.0, 5.0, 0.1)
    log = Log(
        {
            "imu": {
                "t": t,
                "yaw_rate": np.full_like(t, 0.1),
                "accel_x": 0 * t,
                "accel_y": np.full_like(t, 1.0),
            },
            "speed": {"t": t, "speed": np.full_like(t, 10.0)},
            "steering": {"t": ts, "angle": np.full_like(ts, 0.0258)},
        }
    )
    s = samples_from_log(log)
    assert s.s.shape[1] == len(FEATURES) == 4
    np.testing.assert_allclose(s.s[:, 0], 10.0)
    np.testing.assert_allclose(s.s[:, 1], 0.1)
    np.testing.assert_allclose(s.s[:, 3], 0.1 * W, rtol=1e-9)
    np.testing.assert_allclose(s.s[:, 2], 100.0 * (1 - math.cos(0.1 * W)), rtol=1e-4)
    np.testing.assert_allclose(s.delta, 0.0258)


def test_dead_reckon_of_a_straight_line_is_the_distance_travelled():
    t = np.linspace(0.0, 2.0, 201)
    x, y, psi = dead_reckon(t, np.full_like(t, 5.0), np.zeros_like(t))
    assert x[-1] == pytest.approx(10.0) and np.all(y == 0) and np.all(psi == 0)


def test_window_displacement_is_expressed_in_the_frame_at_k():
    # a pose 1 m to the left of a vehicle heading north (+y) is at x = -1
    d_lat, d_yaw = window_displacement(0.0, 0.0, math.pi / 2, -1.0, 0.0, math.pi / 2 + 0.2)
    assert d_lat == pytest.approx(1.0) and d_yaw == pytest.approx(0.2)
    # heading change wraps across +-pi
    _, d_yaw = window_displacement(0.0, 0.0, 3.1, 0.0, 0.0, -3.1)
    assert d_yaw == pytest.approx(2 * math.pi - 6.2)


def test_resample_marks_points_inside_a_gap_invalid():
    r = resample(_log_with_gap(4.0, 4.5))
    inside = (r.t > 4.0) & (r.t < 4.5)
    assert not r.valid[inside].any() and r.valid[r.t < 3.9].all()


def test_samples_concat_and_subset_keep_rows_together():
    a = Samples(np.ones((3, 4)), np.arange(3.0), np.arange(3.0), {"window": W})
    b = Samples(np.zeros((2, 4)), np.arange(2.0) + 10, np.arange(2.0) + 10)
    c = Samples.concat([a, b])
    assert len(c) == 5 and c.meta == {"window": W}
    sub = c.subset(np.array([0, 4]))
    np.testing.assert_array_equal(sub.delta, [0.0, 11.0])
    np.testing.assert_array_equal(sub.s[:, 0], [1.0, 0.0])
    assert len(Samples.concat([])) == 0


@pytest.mark.parametrize("window", [0.0, -0.3, math.nan, 2.5, 100.0])
def test_a_window_outside_0_to_2_s_is_refused(window):
    """A 100 s window had trained on 2000 samples and validated on 1, without a word."""
    with pytest.raises(ValueError, match=r"window .* s is not in \(0, 2\] s"):
        samples_from_log(_log_with_gap(4.0, 4.5), window=window)
