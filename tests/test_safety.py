"""The safety filter: angle and rate limits, NaN/Inf hold, out-of-distribution flag (property tests)."""

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from llpl.policy.mlp import CELL
from llpl.policy.safety import (
    NONE,
    Coverage,
    SafetyConfig,
    SafetyFilter,
    covered,
    limit_command,
    out_of_distribution,
)

N = 10_000
finite = st.floats(-10.0, 10.0, allow_nan=False)
limits = st.floats(0.01, 1.2)
steps = st.floats(1e-4, 0.1)


@settings(max_examples=N, deadline=None)
@given(raw=st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf)), frac=st.floats(-1, 1),
       steer_max=limits, step=steps)  # fmt: skip
def test_output_never_exceeds_angle_or_rate_limit(raw, frac, steer_max, step):
    prev = frac * steer_max
    r = limit_command(raw, prev, steer_max, step)
    assert abs(r.command) <= steer_max + 1e-12
    assert abs(r.command - prev) <= step + 1e-12


@settings(max_examples=N, deadline=None)
@given(frac=st.floats(-1, 1), move=st.floats(-1, 1), steer_max=limits, step=steps)
def test_commands_within_limits_pass_unchanged(frac, move, steer_max, step):
    prev = frac * steer_max
    raw = min(max(prev + move * step, -steer_max), steer_max)
    r = limit_command(raw, prev, steer_max, step)
    assert r.command == raw and not (r.nan or r.angle_limited or r.rate_limited)


@settings(max_examples=N, deadline=None)
@given(bad=st.sampled_from([math.nan, math.inf, -math.inf]), frac=st.floats(-1, 1), steer_max=limits)
def test_nan_or_inf_holds_previous_value_and_flags(bad, frac, steer_max):
    f = SafetyFilter(SafetyConfig(steer_max, 0.4, 0.01), initial=frac * steer_max)
    r = f(bad)
    assert r.nan and r.command == frac * steer_max and f.counts["nan"] == 1


def test_hand_computed_breakpoints():
    # steer_max 0.5 rad, 0.4 rad/s at 10 ms: at most 0.004 rad per step
    f = SafetyFilter(SafetyConfig(0.5, 0.4, 0.01))
    assert f.step_max == 0.4 * 0.01
    r = f(0.01)  # from 0: rate-limited to 0.004
    assert math.isclose(r.command, 0.004) and r.rate_limited and not r.angle_limited
    r = f(0.006)  # 0.002 above the previous: passes
    assert r.command == 0.006 and not r.rate_limited
    f.reset(0.498)
    r = f(0.7)  # angle-limited to 0.5, then 0.002 from 0.498: within the rate limit
    assert r.command == 0.5 and r.angle_limited and not r.rate_limited
    r = f(-0.7)  # angle-limited to -0.5, then rate-limited to 0.5 - 0.004
    assert math.isclose(r.command, 0.496) and r.angle_limited and r.rate_limited
    r = f(float("nan"))
    assert math.isclose(r.command, 0.496) and r.nan
    assert f.counts == {"steps": 3, "nan": 1, "angle_limited": 2, "rate_limited": 1, "ood": 0, "fallback": 0,
                        "handovers": 0}  # fmt: skip


def test_reset_clamps_the_initial_value_into_the_angle_range():
    f = SafetyFilter(SafetyConfig(0.5, 0.4, 0.01), initial=2.0)
    assert f.prev == 0.5
    f.reset(float("nan"))
    assert f.prev == 0.0


def ood(z, lo, hi, margin, cover=NONE):
    z = np.asarray(z, float)
    return out_of_distribution(z, lo, hi, margin, cover.mask, cover.first, cover.shape, CELL)


def test_out_of_distribution_hand_computed():
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    assert not ood([1.9, -2.9], lo, hi, margin=1.0)  # inside range + margin
    assert ood([2.1, 0.0], lo, hi, margin=1.0)  # 1.1 beyond hi
    assert ood([0.0, -3.01], lo, hi, margin=1.0)
    assert not ood([1.0, 2.0], lo, hi, margin=0.0)  # boundary is inside
    assert ood([0.0, np.nan], lo, hi, margin=1.0)


def test_coverage_hand_computed():
    """One learned cell, (0, 0, 0, 0) = [0, 0.25)^4; margin 1 std = 4 cells: a cell is covered when its index
    lies within 4 of it (Euclidean, in cells)."""
    lo, hi = np.full(4, -10.0), np.full(4, 10.0)  # a box that never flags here
    cover = Coverage.of(np.zeros((1, 4), np.int16), margin=1.0)
    assert cover.mask.size == 9**4 and cover.mask.sum() > 1
    assert not ood([0.1, 0.1, 0.1, 0.1], lo, hi, 1.0, cover)  # the learned cell itself
    assert not ood([1.1, 0.1, 0.1, 0.1], lo, hi, 1.0, cover)  # cell 4: 4 cells = 1.0 std away
    assert ood([1.3, 0.1, 0.1, 0.1], lo, hi, 1.0, cover)  # cell 5: 1.25 std
    assert ood([-1.1, 0.1, 0.1, 0.1], lo, hi, 1.0, cover)  # cell -5
    assert not ood([0.6, 0.6, 0.6, 0.6], lo, hi, 1.0, cover)  # cell (2, 2, 2, 2): |.| = 4 cells
    assert ood([0.8, 0.6, 0.6, 0.6], lo, hi, 1.0, cover)  # (3, 2, 2, 2): 4.58 cells = 1.15 std
    assert ood([30.0, 0.1, 0.1, 0.1], lo, hi, 1.0, cover)  # outside the table altogether
    # the range still applies with the cells: 0.1 inside the learned cell, but beyond hi + margin
    assert ood([0.1, 0.1, 0.1, 0.1], lo, np.full(4, -1.0), 1.0, cover)
    # margin 0: the learned cell only
    tight = Coverage.of(np.zeros((1, 4), np.int16), margin=0.0)
    assert not ood([0.2, 0.0, 0.1, 0.24], lo, hi, 0.0, tight)
    assert ood([0.26, 0.0, 0.0, 0.0], lo, hi, 0.0, tight)
    # an outlier far beyond the table's reach (8 std) does not grow it: the table stays bounded
    far = Coverage.of(np.array([[0, 0, 0, 0], [4000, 0, 0, 0]], np.int16), margin=1.0)
    assert far.mask.size == (4 + int(8 / CELL)) * 9**3  # cells -4 to 31 of the speed, -4 to 4 of the others
    assert not ood([0.1, 0.1, 0.1, 0.1], lo, hi, 1.0, far)
    assert ood([1000.1, 0.1, 0.1, 0.1], lo, hi * 1e4, 1.0, far)
    only_far = Coverage.of(np.array([[4000, 0, 0, 0]], np.int16), margin=1.0)
    assert ood([0.1, 0.1, 0.1, 0.1], lo, hi, 1.0, only_far)
    assert Coverage.of(None, 1.0) is NONE and covered(np.zeros(4), NONE.mask, NONE.first, NONE.shape, CELL)


@functools.cache
def _cloud(seed: int, margin: float):
    """A random cloud of standardised samples and its coverage table."""
    from llpl.policy.mlp import coverage_cells

    rng = np.random.default_rng(seed)
    samples = rng.normal(size=(int(rng.integers(1, 40)), 4)) * rng.uniform(0.2, 2.0)
    return samples, Coverage.of(coverage_cells(samples), margin)


@settings(max_examples=N, deadline=None)
@given(q=st.tuples(*[st.floats(-4.0, 4.0)] * 4), seed=st.integers(0, 7),
       margin=st.sampled_from((0.0, 0.25, 0.6, 1.0, 1.5)), at_sample=st.booleans())  # fmt: skip
def test_coverage_agrees_with_the_distance_to_the_samples(q, seed, margin, at_sample):
    """Covered means some sample within the margin, up to one cell diagonal (2 CELL for 4 features); a
    sample itself is always covered."""
    samples, cover = _cloud(seed, margin)
    z = samples[int(abs(q[0]) * 1e6) % len(samples)] if at_sample else np.array(q)
    dist = np.sqrt(((samples - z) ** 2).sum(axis=1)).min()
    inside = covered(z, cover.mask, cover.first, cover.shape, CELL)
    assert dist < margin + 2 * CELL + 1e-9 if inside else dist > margin - 2 * CELL - 1e-9
    assert inside or not at_sample


def test_config_rejects_nonpositive_limits():
    import pytest

    with pytest.raises(ValueError):
        SafetyConfig(0.0, 0.4)
    with pytest.raises(ValueError):
        SafetyConfig(0.5, -1.0)


def test_handover_keeps_the_fallback_for_the_hold_after_the_last_out_of_distribution_step():
    from llpl.policy.safety import Handover

    h = Handover(hold_steps=2)
    flags = [False, True, False, True, False, False, False, False, True]
    got = [h(f) for f in flags]
    # the fallback steers from the first flag, through one flag-free gap shorter than the hold, for two
    # steps after the second flag, then the policy again; a new flag is a new handover
    assert [s for s, _ in got] == [False, True, True, True, True, True, False, False, True]
    assert [t for _, t in got] == [False, True, False, False, False, False, False, False, True]
    h.reset()
    assert h(False) == (False, False)
    zero = Handover(hold_steps=0)  # no hold: the policy takes over at the first step in distribution
    assert [zero(f)[0] for f in (True, False, True, True, False)] == [True, False, True, True, False]


def test_a_fallback_hold_must_be_a_finite_time():  # (no parametrize: `llpl check` calls these bare)
    for hold in (-0.1, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="fallback_hold"):
            SafetyConfig(0.5, 0.4, 0.01, fallback_hold=hold)


def test_an_unreasonable_or_non_finite_ood_margin_is_refused():  # (no parametrize: `llpl check`)
    """A margin of inf raised OverflowError building the coverage table, 1e3 a MemoryError, 8 std took
    minutes: the table's cost grows with margin^4."""
    from llpl.policy.safety import MAX_OOD_MARGIN

    one = np.zeros((1, 4), np.int16)
    for margin in (-0.1, MAX_OOD_MARGIN + 0.5, 1e3, math.inf, math.nan):
        with pytest.raises(ValueError, match=r"ood_margin must be in \[0, 4.0\] std"):
            SafetyConfig(0.5, 0.4, 0.01, ood_margin=margin)
        with pytest.raises(ValueError, match=r"coverage margin must be in \[0, 4.0\] std"):
            Coverage.of(one, margin)
    cover = Coverage.of(one, SafetyConfig(0.5, 0.4, 0.01, ood_margin=MAX_OOD_MARGIN).ood_margin)
    assert cover.mask.size == 33**4  # 16 cells on either side of the one learned cell
