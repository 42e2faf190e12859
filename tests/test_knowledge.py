"""Knowledge evaluation and memory, eq. (12)-(20), against cases small enough to list by hand."""

import numpy as np
import pytest

from llpl.data.features import Samples
from llpl.learn.knowledge import (
    Memory,
    control_effort,
    default_thresholds,
    initial_memory,
    lateral_acceleration,
    nn_sq_distances,
    screen,
    update_memory,
)

ZERO, ONE = np.zeros(2), np.ones(2)  # identity standardisation for the 2-D hand cases


def _mem(points, deltas, ids=None):
    return (
        Memory.from_samples(np.array(points, float), np.array(deltas, float))
        if ids is None
        else Memory(np.array(points, float), np.array(deltas, float), np.array(deltas, float) ** 2, ids=ids)
    )


MEM = [(0.0, 0.0), (1.0, 0.0), (5.0, 5.0)]
MEM_DELTA = [0.1, 0.3, 0.2]  # EVAL = 0.01, 0.09, 0.04


def test_evaluations_are_control_effort_and_lateral_acceleration():
    s = np.array([[10.0, 0.2, 0.0, 0.0], [5.0, -0.1, 0.0, 0.0]])
    np.testing.assert_allclose(control_effort(s, np.array([0.1, -0.2])), [0.01, 0.04])  # eq. (19)
    np.testing.assert_allclose(lateral_acceleration(s, np.zeros(2)), [4.0, 0.25])  # (v r)^2


def test_screen_keeps_novel_and_similar_only_when_no_worse_than_all_similar():
    """eta_D = 0.5. a: near (0,0) only, lower effort -> kept; b: same place, higher effort -> dropped;
    c: within eta_D of both (0,0) and (1,0), better than (1,0) but worse than (0,0) -> dropped (ALL similar);
    d: same place, effort equal to (0,0)'s -> kept (eq. 13's <=); e: far from everything -> novel, kept
    whatever its effort."""
    new = np.array([(0.2, 0.0), (0.2, 0.0), (0.5, 0.0), (0.5, 0.0), (3.0, 3.0)])
    delta = np.array([0.05, 0.2, 0.2, 0.1, 0.9])
    mask = screen(new, delta, _mem(MEM, MEM_DELTA), ZERO, ONE, eta_D=0.5)
    assert mask.tolist() == [True, False, False, True, True]


def test_screen_boundary_counts_as_novel():
    # (0.5, 0) is at sim = 0.25 exactly from (0,0) and (1,0): with eta_D = 0.25 it is novel (sim >= eta_D)
    mask = screen(np.array([(0.5, 0.0)]), np.array([0.9]), _mem(MEM, MEM_DELTA), ZERO, ONE, eta_D=0.25)
    assert mask.tolist() == [True]
    mask = screen(np.array([(0.5, 0.0)]), np.array([0.9]), _mem(MEM, MEM_DELTA), ZERO, ONE, eta_D=0.2501)
    assert mask.tolist() == [False]


def test_screen_measures_similarity_on_standardised_features():
    # raw (3, 0) is 9 from (0, 0); with std (10, 1) it is 0.09 < 0.5: similar, higher effort -> dropped
    new, delta = np.array([(3.0, 0.0)]), np.array([0.5])
    assert screen(new, delta, _mem(MEM, MEM_DELTA), ZERO, ONE, 0.5).tolist() == [True]
    assert screen(new, delta, _mem(MEM, MEM_DELTA), ZERO, np.array([10.0, 1.0]), 0.5).tolist() == [False]


def test_screen_with_empty_memory_keeps_everything():
    assert screen(np.ones((3, 2)), np.ones(3), Memory.empty(2), ZERO, ONE, 1.0).all()


def test_screen_with_pluggable_evaluation():
    # lateral acceleration: (v r)^2. Memory at v=10, r=0.1 -> 1.0. New sample nearby with r=0.09 -> 0.81: kept
    mem = Memory.from_samples(np.array([[10.0, 0.1, 0.0, 0.0]]), np.array([0.0]), lateral_acceleration)
    new = np.array([[10.0, 0.09, 0.0, 0.0], [10.0, 0.11, 0.0, 0.0]])
    mask = screen(new, np.array([0.5, 0.0]), mem, np.zeros(4), np.ones(4), 0.5, evaluate=lateral_acceleration)
    assert mask.tolist() == [True, False]


def test_update_memory_hand_computed():
    """eta_M = 0.5, memory (0,0):0.01, (1,0):0.09, (5,5):0.04 (EVAL = delta^2).
    p1 (0.9,0) 0.01: S = {(1,0)}, better -> replaces (1,0)      (eq. 17)
    p2 (0.1,0) 0.04: S = {(0,0)}, worse  -> rejected
    p3 (3,3)   0.01: S empty -> novel, but p4 is within 0.04 of it and better -> thinned
    p4 (3.2,3) 0.0025: novel -> added
    p5 (0,0)   0.01: exact copy, a tie -> the memory sample stays, p5 rejected"""
    kept = np.array([(0.9, 0.0), (0.1, 0.0), (3.0, 3.0), (3.2, 3.0), (0.0, 0.0)])
    delta = np.array([0.1, 0.2, 0.1, 0.05, 0.1])
    mem = _mem(MEM, MEM_DELTA, ids=[10, 11, 12])
    new, stats = update_memory(mem, kept, delta, ZERO, ONE, eta_M=0.5)
    assert stats == {
        "candidates": 5,
        "added": 1,
        "replaced": 1,
        "removed": 1,
        "rejected": 2,
        "thinned": 1,
        "size": 4,
    }
    np.testing.assert_allclose(new.s, [(0.0, 0.0), (5.0, 5.0), (0.9, 0.0), (3.2, 3.0)])
    np.testing.assert_allclose(new.score, [0.01, 0.04, 0.01, 0.0025])
    assert new.ids.tolist() == [10, 12, -1, -1]  # survivors keep their store ids; new samples are unstored
    # the input memory is not modified
    assert len(mem) == 3 and mem.ids.tolist() == [10, 11, 12]


def test_update_memory_one_better_sample_replaces_all_it_contradicts():
    # (0.3, 0) is at sim 0.09 from both memory samples (eta_M = 0.1) and has the lowest effort: S_k = both
    mem = _mem([(0.0, 0.0), (0.6, 0.0)], [0.2, 0.3])
    new, stats = update_memory(mem, np.array([(0.3, 0.0)]), np.array([0.1]), ZERO, ONE, eta_M=0.1)
    assert (stats["replaced"], stats["removed"], stats["size"]) == (1, 2, 1)
    np.testing.assert_allclose(new.s, [(0.3, 0.0)])


def test_update_memory_added_samples_keep_eta_M_apart():
    rng = np.random.default_rng(1)
    kept = rng.normal(size=(400, 4))
    mem, _ = update_memory(Memory.empty(4), kept, rng.normal(size=400), np.zeros(4), np.ones(4), eta_M=0.3)
    assert 0 < len(mem) < 400
    assert nn_sq_distances(mem.s).min() >= 0.3


def test_update_memory_does_not_depend_on_data_order():
    rng = np.random.default_rng(2)
    mem = Memory.from_samples(rng.normal(size=(300, 4)), 0.1 * rng.normal(size=300))
    kept, delta = rng.normal(size=(200, 4)), 0.1 * rng.normal(size=200)
    a, sa = update_memory(mem, kept, delta, np.zeros(4), np.ones(4), 0.4)
    p = rng.permutation(200)
    b, sb = update_memory(mem, kept[p], delta[p], np.zeros(4), np.ones(4), 0.4)
    assert sa == sb
    key = lambda m: np.sort(m.s.view([("", float)] * 4).ravel())  # noqa: E731
    assert np.array_equal(key(a), key(b))


def _scenario(rng, n=1600, jitter=0.0):
    """16 s of a double-lane-change-like drive at 12 m/s: (v, r, d_lat, d_yaw) along time, delta ~ r."""
    t = np.arange(n) / 100.0
    r = 0.25 * np.sin(2 * np.pi * t / 4.0)
    s = np.column_stack([12.0 + 0.2 * np.sin(t), r, 0.3 * r, 0.3 * r + 0.05 * np.cos(t)])
    delta = 0.05 * r / 0.25 + 0.002 * np.cos(3 * t)
    if jitter:
        s = s + jitter * rng.normal(size=s.shape) * np.array([0.2, 0.01, 0.005, 0.005])
        delta = delta + jitter * 0.002 * rng.normal(size=n)
    return s, delta


def _demo(rng, n=20000):
    s = np.column_stack(
        [
            rng.choice([5.0, 10.0, 15.0, 20.0], n) + rng.normal(0, 1, n),
            rng.normal(0, 0.2, n),
            rng.normal(0, 0.1, n),
            rng.normal(0, 0.1, n),
        ]
    )
    return Samples(s, 0.2 * s[:, 1] + 0.01 * rng.normal(size=n), np.arange(n) / 100.0)


def _feed(memory, runs, mean, std, eta_D, eta_M):
    kept, grown = [], []
    for s, delta in runs:
        mask = screen(s, delta, memory, mean, std, eta_D)
        before = len(memory)
        memory, _ = update_memory(memory, s[mask], delta[mask], mean, std, eta_M)
        kept.append(int(mask.sum()))
        grown.append(len(memory) - before)
    return kept, grown


def test_repeated_identical_scenario_keeps_less_and_less():
    """Fig. 7: feeding the same scenario again and again, the memory grows once and then no more, and
    screening keeps no more than the time before."""
    rng = np.random.default_rng(0)
    demo = _demo(rng)
    mean, std = demo.s.mean(0), demo.s.std(0)
    eta_D, eta_M = default_thresholds((demo.s - mean) / std, rng=rng)
    memory = initial_memory(demo, fraction=0.1, rng=rng)
    s, delta = _scenario(rng)
    kept, grown = _feed(memory, [(s, delta)] * 4, mean, std, eta_D, eta_M)
    # measured (seed 0): kept 1215, 26, 26, 26; memory +14, 0, 0, 0
    assert grown[0] > 0 and grown[1:] == [0, 0, 0]
    assert kept[0] >= kept[1] >= kept[2] >= kept[3]
    assert kept[1] < kept[0]


def test_revisiting_a_scenario_adds_less_each_time():
    """Fig. 7 with revisits that are never exactly the same (sensor noise): the memory increment shrinks."""
    rng = np.random.default_rng(0)
    demo = _demo(rng)
    mean, std = demo.s.mean(0), demo.s.std(0)
    eta_D, eta_M = default_thresholds((demo.s - mean) / std, rng=rng)
    memory = initial_memory(demo, fraction=0.1, rng=rng)
    runs = [_scenario(rng, jitter=1.0) for _ in range(5)]
    kept, grown = _feed(memory, runs, mean, std, eta_D, eta_M)
    # measured (seed 0): kept 1193, 28, 95, 59, 84; memory +19, -3, -2, -6, 0 (replacements can merge samples)
    assert grown[0] > 0 and max(grown[1:]) <= 0.5 * grown[0]
    assert max(kept[1:]) < 0.2 * kept[0]


def test_initial_memory_draws_the_fraction_without_replacement():
    s = np.arange(40.0).reshape(10, 4)
    mem = initial_memory(
        Samples(s, np.arange(10.0), np.arange(10.0)), fraction=0.3, rng=np.random.default_rng(0)
    )
    assert len(mem) == 3 and len(np.unique(mem.s[:, 0])) == 3
    np.testing.assert_allclose(mem.score, mem.delta**2)
    with pytest.raises(ValueError, match="fraction"):
        initial_memory(
            Samples(s, np.arange(10.0), np.arange(10.0)), fraction=1.5, rng=np.random.default_rng(0)
        )


def test_initial_memory_size_and_fraction():
    rng = np.random.default_rng(3)
    demo = Samples(rng.normal(size=(1000, 4)), rng.normal(size=1000), np.arange(1000.0))
    assert len(initial_memory(demo, 100, rng)) == 100
    assert len(initial_memory(demo, 0.2, rng)) == 200
    assert len(initial_memory(demo, fraction=0.05, rng=rng)) == 50
    with pytest.raises(ValueError, match="outside"):
        initial_memory(demo, 2000, rng)


def test_default_thresholds_is_the_median_memory_spacing():
    # a regular grid of spacing 0.1: every nearest-neighbour squared distance is 0.01
    g = np.arange(0, 2, 0.1)
    z = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    eta_D, eta_M = default_thresholds(z, fraction=1.0)
    assert eta_D == pytest.approx(0.01) and eta_M == pytest.approx(0.01)
    # a sparser subset has larger spacing: thresholds scale with the memory's density, not the log rate
    eta_sub, _ = default_thresholds(z, fraction=0.1)
    assert eta_sub > 0.01


def test_default_thresholds_leave_exact_duplicates_out_of_the_quantile():
    """Exact copies of 60 % of a grid's rows: their zero nearest-neighbour distances would make the median
    0 (every new sample novel); without them the thresholds are the grid's own spacing, 0.1^2."""
    g = np.arange(0, 2, 0.1)
    z = np.array(np.meshgrid(g, g)).reshape(2, -1).T  # 400 points, spacing 0.1
    copies = z[np.random.default_rng(0).choice(len(z), size=240, replace=False)]
    eta_D, eta_M = default_thresholds(np.concatenate([z, copies]), fraction=1.0)
    assert eta_D == pytest.approx(0.01) and eta_M == pytest.approx(0.01)
    assert (eta_D, eta_M) == pytest.approx(default_thresholds(z, fraction=1.0))


@pytest.mark.parametrize("order", [[0, 1], [1, 0]])
def test_update_memory_breaks_a_tie_in_evaluation_by_position(order):
    """Two new samples 0.1 apart (sim 0.01 < eta_M 0.5), delta +0.1 and -0.1: the same control effort. The
    earlier in the data enters, the other is thinned; reversed, the other one enters."""
    pts, deltas = np.array([(0.0, 0.0), (0.1, 0.0)])[order], np.array([0.1, -0.1])[order]
    new, stats = update_memory(Memory.empty(2), pts, deltas, ZERO, ONE, eta_M=0.5)
    assert (stats["added"], stats["thinned"], stats["size"]) == (1, 1, 1)
    np.testing.assert_array_equal(new.s, pts[:1])
    np.testing.assert_array_equal(new.delta, deltas[:1])


def test_screen_names_the_bad_row():
    with pytest.raises(ValueError, match="row 1"):
        screen(np.array([[0.0, 0.0], [np.nan, 0.0]]), np.zeros(2), _mem(MEM, MEM_DELTA), ZERO, ONE, 0.5)


@pytest.mark.slow
def test_fig7_on_the_simulated_double_lane_change(bmw):
    """The paper's Fig. 7 on the real pipeline: a demonstration from the synthetic driver, a 10 % random
    memory, then revisits of the 12 m/s double lane change (MB plant, field-grade sensors, a new noise seed
    each time): screening keeps fewer samples and the memory grows less with every revisit."""
    from llpl.baselines.geometric import Stanley
    from llpl.data.features import samples_from_log
    from llpl.sim.drivers import record_demonstration
    from llpl.sim.rollout import SimConfig, rollout
    from llpl.sim.sensors import SensorConfig
    from llpl.track.builders import double_lane_change

    demo = samples_from_log(record_demonstration(4.0, bmw, seed=0))
    mean, std = demo.s.mean(0), demo.s.std(0)
    memory = initial_memory(demo, fraction=0.1, rng=np.random.default_rng(0))
    eta_D, eta_M = default_thresholds((memory.s - mean) / std, fraction=1.0)
    path = double_lane_change(speed=12.0, vehicle_width=bmw.width)
    cfg = SimConfig(sensors=SensorConfig.field_grade())
    runs = [samples_from_log(rollout(path, bmw, Stanley(bmw), cfg, seed=k).log) for k in range(5)]
    kept, grown = _feed(memory, [(r.s, r.delta) for r in runs], mean, std, eta_D, eta_M)
    assert kept[4] < kept[2] < kept[1] < kept[0]
    assert grown[4] < grown[1] < grown[0]
