"""The safety filter: angle and rate limits, NaN/Inf hold, out-of-distribution flag (property tests)."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from llpl.policy.safety import SafetyConfig, SafetyFilter, limit_command, out_of_distribution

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
    assert f.counts == {"steps": 3, "nan": 1, "angle_limited": 2, "rate_limited": 1, "ood": 0, "fallback": 0}


def test_reset_clamps_the_initial_value_into_the_angle_range():
    f = SafetyFilter(SafetyConfig(0.5, 0.4, 0.01), initial=2.0)
    assert f.prev == 0.5
    f.reset(float("nan"))
    assert f.prev == 0.0


def test_out_of_distribution_hand_computed():
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    assert not out_of_distribution(np.array([1.9, -2.9]), lo, hi, margin=1.0)  # inside range + margin
    assert out_of_distribution(np.array([2.1, 0.0]), lo, hi, margin=1.0)  # 1.1 beyond hi
    assert out_of_distribution(np.array([0.0, -3.01]), lo, hi, margin=1.0)
    assert not out_of_distribution(np.array([1.0, 2.0]), lo, hi, margin=0.0)  # boundary is inside
    assert out_of_distribution(np.array([0.0, np.nan]), lo, hi, margin=1.0)


def test_config_rejects_nonpositive_limits():
    import pytest

    with pytest.raises(ValueError):
        SafetyConfig(0.0, 0.4)
    with pytest.raises(ValueError):
        SafetyConfig(0.5, -1.0)
