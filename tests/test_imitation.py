"""Imitation learning, eq. (8): it learns a hand-made inverse dynamics; splits and determinism."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from llpl.data.features import Samples, arc_features
from llpl.learn.imitation import (
    ILConfig,
    arc_probes,
    block_split,
    monotone_penalty,
    time_blocks,
    train_il,
)
from llpl.policy.mlp import Normaliser, PolicyNet

L, T = 2.58, 0.3  # wheelbase [m], window [s]


def _kinematic_arcs(n, rng):
    """Steady arcs of a kinematic bicycle: yaw rate r = v tan(delta) / L, over the window
    d_yaw = r T and d_lat = v T d_yaw / 2 (small angles). Inverse dynamics: delta = atan(L d_yaw / (v T))."""
    v = rng.uniform(5, 20, n)
    delta = rng.uniform(-0.08, 0.08, n)
    r = v * np.tan(delta) / L
    d_yaw = r * T
    s = np.column_stack([v, r, v * T * d_yaw / 2, d_yaw])
    return Samples(s, delta, np.arange(n) * 0.01, {"window": T})


def test_imitation_learns_the_inverse_of_a_kinematic_bicycle():
    rng = np.random.default_rng(0)
    pol, stats = train_il(
        _kinematic_arcs(8000, rng), ILConfig(max_epochs=40), torch.Generator().manual_seed(0)
    )
    test = _kinematic_arcs(2000, np.random.default_rng(1))
    truth = np.arctan(L * test.s[:, 3] / (test.s[:, 0] * T))  # the hand-made inverse
    err = pol.predict(test.s) - truth
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.std(truth)  # well under the labels' spread (0.046 rad)
    assert stats["val_rmse"] < 0.1 * np.std(truth) and pol.window == T


def test_same_seed_same_weights_different_seed_different_weights():
    data = _kinematic_arcs(3000, np.random.default_rng(2))
    cfg = ILConfig(max_epochs=3)
    a, _ = train_il(data, cfg, torch.Generator().manual_seed(5))
    seen = []  # a progress callback sees every epoch and changes nothing
    b, stats = train_il(data, cfg, torch.Generator().manual_seed(5), progress=lambda *e: seen.append(e))
    assert [e[:2] for e in seen] == [(1, 3), (2, 3), (3, 3)] and seen[-1][2] == stats["val_mse"]
    c, _ = train_il(data, cfg, torch.Generator().manual_seed(6))
    s = data.s[:50]
    np.testing.assert_array_equal(a.predict(s), b.predict(s))
    assert not np.array_equal(a.predict(s), c.predict(s))


def test_retraining_continues_from_given_weights_with_their_standardisation():
    # the `il` comparison scheme: eq. (8) on more data, starting from a trained policy's weights; the
    # normaliser stays the one those weights were trained with, and one without the other is refused
    data = _kinematic_arcs(3000, np.random.default_rng(3))
    first, _ = train_il(data, ILConfig(max_epochs=20), torch.Generator().manual_seed(0))
    start = first.copy()
    more = Samples.concat([data, _kinematic_arcs(3000, np.random.default_rng(4))])
    again, stats = train_il(more, ILConfig(max_epochs=1), torch.Generator().manual_seed(1), net=start.net,
                            normaliser=start.normaliser)  # fmt: skip
    assert again.normaliser is start.normaliser
    # one epoch from trained weights is already as good as the first training, not a fresh start
    assert stats["val_rmse"] < 1.5 * first.meta["il"]["val_rmse"]
    with pytest.raises(ValueError, match="normaliser"):
        train_il(more, ILConfig(max_epochs=1), net=start.net)


def test_arc_probes_are_pairs_of_arcs_at_the_same_speed_and_yaw_rate():
    data = _kinematic_arcs(2000, np.random.default_rng(7))
    norm = Normaliser.fit(data.s)
    z_a, z_b = arc_probes(norm, T, 500, 0.5, np.random.default_rng(0))
    a = z_a.double().numpy() * norm.std + norm.mean
    b = z_b.double().numpy() * norm.std + norm.mean
    np.testing.assert_allclose(a[:, :2], b[:, :2], rtol=1e-5, atol=1e-5)  # same v, r
    span = norm.hi - norm.lo
    np.testing.assert_allclose(
        b[:, 3] - a[:, 3], 0.02 * span[3], rtol=1e-3, atol=1e-6
    )  # sharper, to the left
    for row in (a[0], b[7], a[123]):  # each d_lat is its arc's own
        np.testing.assert_allclose(row, arc_features(row[0], row[1], row[3] / (row[0] * T), T), rtol=1e-4,
                                   atol=1e-6)  # fmt: skip
    # widened by half the span on each side: beyond the data, but not further
    for k in (1, 3):
        assert a[:, k].min() < norm.lo[k] and a[:, k].max() > norm.hi[k]
        assert (
            a[:, k].min() >= norm.lo[k] - 0.5 * span[k] - 1e-6
            and a[:, k].max() <= norm.hi[k] + 0.5 * span[k] + 1e-6
        )
    assert a[:, 0].min() >= 1.0 - 1e-6


def test_monotone_penalty_hand_computed():
    net = PolicyNet(0.5, n_in=4, hidden=(1,))
    with torch.no_grad():  # pi(z) = 0.5 tanh(w2 tanh(z . w1)) with w1 on z[3] only, w2 = -1: decreasing
        for m in net.body:
            if isinstance(m, torch.nn.Linear):
                m.weight.zero_()
                m.bias.zero_()
        net.body[0].weight[0, 3] = 1.0
        net.body[2].weight[0, 0] = -1.0
    z_a = torch.tensor([[0.0, 0, 0, 0.0], [0.0, 0, 0, 1.0]])
    z_b = z_a + torch.tensor([0.0, 0, 0, 0.5])
    pi = lambda x: 0.5 * np.tanh(-np.tanh(x))  # noqa: E731
    want = np.mean([(pi(0.0) - pi(0.5)) ** 2, (pi(1.0) - pi(1.5)) ** 2])
    assert float(monotone_penalty(net, z_a, z_b).detach()) == pytest.approx(want, rel=1e-5)
    assert float(monotone_penalty(net, z_b, z_a).detach()) == 0.0  # the other way round it is monotone


def test_the_monotone_prior_makes_a_short_demonstrations_policy_monotone(bmw):
    # one minute of the synthetic human on the MB plant: without the prior its policy steers less to the
    # left for the sharper arc on many probe pairs (the 2-minute policies of the study: 13-35 %)
    from llpl.data.features import samples_from_log
    from llpl.sim.drivers import record_demonstration

    demo = samples_from_log(record_demonstration(1.0, bmw, seed=0), window=T)
    cfg = ILConfig(max_epochs=60, stride=2)
    _, plain = train_il(demo, replace(cfg, monotone=0.0), torch.Generator().manual_seed(0), steer_max=0.6)
    _, prior = train_il(demo, cfg, torch.Generator().manual_seed(0), steer_max=0.6)
    assert plain["monotone_violation"] > 0.05
    assert prior["monotone_violation"] < 0.3 * plain["monotone_violation"]
    assert prior["val_rmse"] < 1.5 * plain["val_rmse"]  # at little cost on the data itself
    with pytest.raises(ValueError, match="monotone"):
        ILConfig(monotone=-1.0)


def test_time_blocks_hand_computed_and_restart_with_a_new_log():
    t = np.array([0.0, 4.9, 5.0, 12.0, 0.0, 6.0])  # second log starts at index 4
    ids = time_blocks(t, 5.0)
    assert ids[0] == ids[1] != ids[2] != ids[3]
    assert ids[4] not in ids[:4] and ids[5] != ids[4]
    assert len(np.unique(ids)) == 5  # [0, 4.9] | 5.0 | 12.0 | log 2: 0.0 | 6.0


def test_validation_holds_out_whole_time_blocks():
    t = np.arange(10_000) * 0.01  # 100 s: ten 10 s blocks
    tr, va = block_split(t, 0.2, 10.0, torch.Generator().manual_seed(0))
    assert len(va) == 2000 and len(tr) == 8000
    assert set(np.unique(t[va] // 10)).isdisjoint(np.unique(t[tr] // 10))


def test_output_limit_is_the_vehicles_steering_range():
    pol, _ = train_il(_kinematic_arcs(2000, np.random.default_rng(3)), ILConfig(max_epochs=2),
                      torch.Generator().manual_seed(0), steer_max=0.2)  # fmt: skip
    assert pol.steer_max == 0.2
    assert np.all(np.abs(pol.predict(np.full((5, 4), 1e6))) <= 0.2)


def test_non_finite_labels_are_refused_naming_the_row():
    data = _kinematic_arcs(500, np.random.default_rng(4))
    data.delta[123] = np.nan
    with pytest.raises(ValueError, match="row 123"):
        train_il(data)


@pytest.mark.parametrize("row", [5, 1501, 2999])
def test_non_finite_features_are_refused_naming_the_rows_own_index(row):
    """A NaN in a validation row (2999 here) made the validation MSE NaN and ended in a TypeError (no best
    weights to restore); one in a training row was reported at its index among every stride-th training row
    (and 1501, not a stride-2 row, passed unseen)."""
    data = _kinematic_arcs(3000, np.random.default_rng(4))
    data.s[row, 2] = np.nan
    for stride in (1, 2):
        with pytest.raises(ValueError, match=f"non-finite feature 'd_lat' in row {row}$"):
            train_il(data, ILConfig(max_epochs=1, stride=stride), torch.Generator().manual_seed(0))


def test_features_too_large_to_standardise_are_refused():
    data = _kinematic_arcs(3000, np.random.default_rng(4))
    data.s[10, 0] = 1e300  # finite, but its square overflows: std inf, every z 0 or NaN, a TypeError after
    with pytest.raises(ValueError, match="feature 'speed' is too large to standardise"):
        train_il(data, ILConfig(max_epochs=1), torch.Generator().manual_seed(0))


def test_validation_never_holds_out_every_block_and_other_splits_are_unchanged():
    t = np.arange(2000) * 0.01  # two 10 s blocks: 0.75 of them rounded was both, and nothing left to train
    tr, va = block_split(t, 0.75, 10.0, torch.Generator().manual_seed(0))
    assert len(tr) == len(va) == 1000
    for blocks in range(2, 60):  # the split in use (0.2): round(0.2 n) blocks, at least one, as before
        t = np.arange(blocks * 100) * 0.1
        _, va = block_split(t, ILConfig().val_fraction, 10.0, torch.Generator().manual_seed(blocks))
        assert len(np.unique(t[va] // 10)) == max(1, round(0.2 * blocks))


@pytest.mark.slow
def test_initial_policy_tracks_the_dlc_at_12_mps_for_at_least_9_of_10_seeds(bmw):
    """Issue 4's robustness claim: one 10-minute synthetic human demonstration (5/10/15/20 m/s, seed 0),
    IL seeds 0-9, the double lane change at 12 m/s (absent from the demonstration) on the MB plant.
    Measured: 10 of 10 in the lane, mean |e_y| 0.0195-0.0224 m (median 0.021), max |e_y| 0.076-0.083 m
    (before the controller's course frame and delay compensation: 0.038-0.054 m, max 0.18-0.29 m), the same
    after its handling of requests outside the demonstration; under a minute of training per seed on this
    machine."""
    from llpl.data.features import samples_from_log
    from llpl.policy.controller import PolicyController
    from llpl.sim.drivers import record_demonstration
    from llpl.sim.rollout import rollout
    from llpl.track import double_lane_change

    demo = samples_from_log(record_demonstration(10, bmw, seed=0))
    inside, mean, peak = [], [], []
    for seed in range(10):
        pol, _ = train_il(demo, ILConfig(), torch.Generator().manual_seed(seed), steer_max=bmw.steer_max)
        r = rollout(double_lane_change(12.0, bmw.width), bmw, PolicyController(pol, bmw))
        inside.append(r.completed and not r.metrics["dlc"]["left_lane"])
        mean.append(r.metrics["dlc"]["lateral_mean_abs"])
        peak.append(r.metrics["dlc"]["lateral_max_abs"])
    print(f"\n{sum(inside)} of 10 in the lane; mean |e_y| {min(mean):.4f}-{max(mean):.4f} m (median "
          f"{np.median(mean):.4f}), max |e_y| {min(peak):.3f}-{max(peak):.3f} m")  # fmt: skip
    assert sum(inside) >= 9
