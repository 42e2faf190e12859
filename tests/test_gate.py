"""The update gate: worse candidates (overall, on one slice, broken outputs) are rejected; better accepted.

Candidates are built as delta_true + c * e(s), with e the incumbent's error field, so the candidate's MSE is
exactly c^2 times the incumbent's on every subset: "worse by 1 %" means c^2 = 1.01.
"""

import math

import numpy as np
import pytest

from llpl.data.features import Samples
from llpl.learn.gate import GateConfig, evaluate_gate, slice_ids, slice_name
from llpl.learn.knowledge import Memory

STEER_MAX = 0.5  # [rad]


def _states(rng, n):
    v = rng.uniform(5.0, 20.0, n)
    kappa = rng.uniform(-0.04, 0.04, n)
    return np.column_stack([v, kappa * v, rng.normal(0, 0.3, n), rng.normal(0, 0.05, n)])


def _truth(s):
    return 2.8 * s[:, 1] / s[:, 0] + 0.05 * np.tanh(s[:, 2])  # wheelbase * curvature + a correction [rad]


def _error(s):
    return 0.01 * np.sin(3.0 * s[:, 0] + 40.0 * s[:, 1] + 5.0 * s[:, 2]) + 0.004


def _incumbent(s):
    return _truth(s) + _error(s)


def _candidate(c, where=None, c_where=None):
    def predict(s):
        k = np.full(len(s), c)
        if where is not None:
            k[where(s)] = c_where
        return _truth(s) + k * _error(s)

    return predict


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    s_h, s_m = _states(rng, 3000), _states(rng, 5000)
    heldout = Samples(s_h, _truth(s_h), np.arange(3000) / 100.0)
    return heldout, Memory.from_samples(s_m, _truth(s_m))


@pytest.mark.parametrize("worse", [0.01, 0.05, 0.5])
def test_gate_rejects_candidates_worse_overall(data, worse):
    heldout, memory = data
    d = evaluate_gate(_candidate(math.sqrt(1 + worse)), _incumbent, heldout, memory, STEER_MAX)
    assert not d.accepted and d.rejected_by == "offline"
    assert any(r.startswith("held-out: MSE") for r in d.reasons)
    assert any(r.startswith("memory: MSE") for r in d.reasons)
    st = d.stats["held-out"]
    assert st["mse_candidate"] / st["mse_incumbent"] == pytest.approx(1 + worse)


def test_gate_memory_tolerance_is_its_own_setting(data):
    """A candidate better on the held-out data but 1 % worse on the memory: rejected by default, accepted
    when the lineage allows the memory 2 %."""
    heldout, memory = data
    in_memory = {r.tobytes() for r in memory.s}

    def predict(s):
        mem = np.array([r.tobytes() in in_memory for r in s])
        return _truth(s) + np.where(mem, math.sqrt(1.01), 0.8) * _error(s)

    d = evaluate_gate(predict, _incumbent, heldout, memory, STEER_MAX)
    assert not d.accepted and len(d.reasons) == 1 and d.reasons[0].startswith("memory: MSE")
    loose = GateConfig(memory_rel_tol=0.02)
    assert evaluate_gate(predict, _incumbent, heldout, memory, STEER_MAX, config=loose).accepted


def test_gate_memory_absolute_tolerance_forgives_a_rise_below_it_only(data):
    """The memory's MSE doubles: rejected with the relative tolerance alone; accepted when the rise is
    below the memory's absolute tolerance; rejected again when the tolerance is smaller than the rise."""
    heldout, memory = data
    in_memory = {r.tobytes() for r in memory.s}

    def predict(s):
        mem = np.array([r.tobytes() in in_memory for r in s])
        return _truth(s) + np.where(mem, math.sqrt(2.0), 0.8) * _error(s)

    rise = float(np.mean(_error(memory.s) ** 2))  # candidate MSE - incumbent MSE on the memory [rad^2]
    rel = {"memory_rel_tol": 0.25, "slice_rel_tol": 1.5}  # slices: doubling is within, judge the whole
    assert not evaluate_gate(
        predict, _incumbent, heldout, memory, STEER_MAX, config=GateConfig(**rel)
    ).accepted
    above = GateConfig(**rel, memory_abs_tol=1.01 * rise)
    assert evaluate_gate(predict, _incumbent, heldout, memory, STEER_MAX, config=above).accepted
    below = GateConfig(**rel, memory_abs_tol=0.5 * rise)
    d = evaluate_gate(predict, _incumbent, heldout, memory, STEER_MAX, config=below)
    assert not d.accepted and d.reasons[0].startswith("memory: MSE")
    with pytest.raises(ValueError, match="memory_abs_tol"):
        GateConfig(memory_abs_tol=-1.0)


def test_gate_accepts_a_genuinely_better_candidate(data):
    heldout, memory = data
    calls = []

    def closed_loop():
        calls.append(1)
        return True, {"lateral_rmse": 0.1}

    d = evaluate_gate(_candidate(0.8), _incumbent, heldout, memory, STEER_MAX, closed_loop=closed_loop)
    assert d.accepted and d.reasons == () and d.rejected_by == ""
    assert calls == [1] and d.stats["closed_loop"] == {"lateral_rmse": 0.1}
    assert d.stats["memory"]["mse_candidate"] / d.stats["memory"]["mse_incumbent"] == pytest.approx(0.64)


def test_gate_accepts_an_unchanged_candidate(data):
    # an update that changed nothing is "no worse": within the tolerance
    heldout, memory = data
    assert evaluate_gate(_incumbent, _incumbent, heldout, memory, STEER_MAX).accepted


def test_gate_rejects_non_finite_outputs(data):
    heldout, memory = data

    def nan_at_row_7(s):
        out = _candidate(0.5)(s)
        out[7] = np.nan
        return out

    d = evaluate_gate(nan_at_row_7, _incumbent, heldout, memory, STEER_MAX)
    assert not d.accepted
    assert "held-out: 1 non-finite candidate outputs (first at row 7)" in d.reasons
    assert d.rejected_by == "outputs"


def test_gate_rejects_outputs_beyond_the_steering_limit(data):
    heldout, memory = data

    def too_far(s):
        out = _candidate(0.5)(s)
        out[:3] = 0.6
        return out

    d = evaluate_gate(too_far, _incumbent, heldout, memory, STEER_MAX)
    assert not d.accepted and any("beyond +-0.5 rad" in r for r in d.reasons) and d.rejected_by == "outputs"


def test_gate_rejects_outputs_beyond_the_steering_limit_to_the_right_too(data):
    heldout, memory = data

    def too_far_right(s):
        out = _candidate(0.5)(s)
        out[:3] = -0.6
        return out

    d = evaluate_gate(too_far_right, _incumbent, heldout, memory, STEER_MAX)
    assert not d.accepted and d.rejected_by == "outputs"
    assert "held-out: 3 candidate outputs beyond +-0.5 rad (largest 0.6 rad)" in d.reasons


def test_an_incumbent_with_non_finite_outputs_is_replaced_by_a_finite_candidate(data):
    """An incumbent whose MSE is NaN (one broken output) has no error to be no worse than: any candidate
    with finite outputs within the limits beats it, overall and in the slice holding that row."""
    heldout, memory = data

    def broken(s):
        out = _incumbent(s)
        out[5] = np.nan
        return out

    d = evaluate_gate(_candidate(0.8), broken, heldout, memory, STEER_MAX)
    assert d.accepted and d.reasons == () and d.rejected_by == ""
    assert math.isnan(d.stats["held-out"]["mse_incumbent"]) and math.isnan(d.stats["memory"]["mse_incumbent"])
    assert math.isfinite(d.stats["held-out"]["mse_candidate"])


def test_gate_rejects_better_on_average_but_much_worse_on_one_slice(data):
    heldout, memory = data

    def fast_left(s):  # speed in [12.5, 17.5) m/s and curvature above 0.02 1/m: 1/12 of the samples
        kappa = s[:, 1] / s[:, 0]
        return (s[:, 0] >= 12.5) & (s[:, 0] < 17.5) & (kappa >= 0.02)

    d = evaluate_gate(_candidate(0.7, fast_left, 2.0), _incumbent, heldout, memory, STEER_MAX)
    st = d.stats["held-out"]
    assert st["mse_candidate"] < 0.85 * st["mse_incumbent"]  # better overall ...
    assert not d.accepted  # ... yet rejected, naming the slice
    name = "speed [12.5, 17.5) m/s x curvature [0.02, inf) 1/m"
    assert any(name in r for r in d.reasons)
    assert all("MSE" not in r or name in r for r in d.reasons)


def test_a_sparse_slice_is_skipped_and_the_later_slices_are_still_checked(data):
    """The first slice (the lowest speed bin, sharpest right curve) holds 10 held-out samples, fewer than
    min_slice_samples: skipped; a later slice, markedly worse, still rejects the candidate."""
    heldout, memory = data
    cfg = GateConfig()
    ids = slice_ids(heldout.s, cfg)
    first = ids == ids.min()
    assert ids.min() == 0 and first.sum() > cfg.min_slice_samples
    keep = ~first
    keep[np.flatnonzero(first)[:10]] = True  # only 10 samples of the first slice left
    sparse = heldout.subset(np.flatnonzero(keep))

    def fast_left(s):
        kappa = s[:, 1] / s[:, 0]
        return (s[:, 0] >= 12.5) & (s[:, 0] < 17.5) & (kappa >= 0.02)

    d = evaluate_gate(_candidate(0.7, fast_left, 2.0), _incumbent, sparse, Memory.empty(), STEER_MAX)
    st = d.stats["held-out"]
    assert not d.accepted and d.rejected_by == "offline"
    assert slice_name(0, cfg) not in st["slices"] and len(st["slices"]) == 19  # every other slice judged
    name = "speed [12.5, 17.5) m/s x curvature [0.02, inf) 1/m"
    assert [r.split(" (")[0] for r in d.reasons] == [f"held-out, slice {name}"]


def test_gate_skips_slices_with_too_few_samples(data):
    heldout, memory = data
    cfg = GateConfig(min_slice_samples=10_000)
    d = evaluate_gate(_candidate(0.8), _incumbent, heldout, memory, STEER_MAX, config=cfg)
    assert d.accepted and d.stats["held-out"]["slices"] == {}


def test_gate_rejects_when_the_closed_loop_check_fails_and_skips_it_when_offline_fails(data):
    heldout, memory = data
    d = evaluate_gate(
        _candidate(0.8),
        _incumbent,
        heldout,
        memory,
        STEER_MAX,
        closed_loop=lambda: (False, {"left_lane": True}),
    )
    assert not d.accepted and d.reasons == ("closed-loop check failed: {'left_lane': True}",)
    assert d.rejected_by == "closed_loop"
    d = evaluate_gate(_candidate(0.8), _incumbent, heldout, memory, STEER_MAX,
                      closed_loop=lambda: (False, {"reason": "it drove worse"}))  # fmt: skip
    assert d.reasons == ("closed-loop check failed: it drove worse",)
    calls = []
    evaluate_gate(
        _candidate(2.0),
        _incumbent,
        heldout,
        memory,
        STEER_MAX,
        closed_loop=lambda: calls.append(1) or (True, {}),
    )
    assert calls == []


def test_gate_without_evaluation_data_rejects():
    empty = Samples(np.zeros((0, 4)), np.zeros(0), np.zeros(0))
    d = evaluate_gate(_incumbent, _incumbent, empty, Memory.empty(), STEER_MAX)
    assert not d.accepted and "no held-out data" in d.reasons[0] and d.rejected_by == "no_data"


def test_slices_are_speed_by_curvature_bins():
    cfg = GateConfig()
    s = np.array([[10.0, 0.3, 0, 0], [10.0, -0.3, 0, 0], [20.0, 0.0, 0, 0], [0.5, 0.01, 0, 0]])
    names = [slice_name(i, cfg) for i in slice_ids(s, cfg)]
    assert names == [
        "speed [7.5, 12.5) m/s x curvature [0.02, inf) 1/m",  # 0.3 / 10 = 0.03
        "speed [7.5, 12.5) m/s x curvature [-inf, -0.02) 1/m",
        "speed [17.5, inf) m/s x curvature [-0.005, 0.005) 1/m",
        "speed [0, 7.5) m/s x curvature [0.005, 0.02) 1/m",  # 0.01 / max(0.5, 1 m/s floor) = 0.01
    ]


def test_an_incumbent_with_no_error_is_no_division_by_zero(data):
    """The reason's percentage divided by the incumbent's MSE: exactly 0 raised ZeroDivisionError, overall
    and per slice."""
    heldout, memory = data
    d = evaluate_gate(_candidate(1.0), _truth, heldout, memory, STEER_MAX)
    assert not d.accepted and d.rejected_by == "offline"
    assert any(r.startswith("held-out: MSE") and "the incumbent's is 0" in r for r in d.reasons), d.reasons
    assert any(", slice speed" in r and "the incumbent's is 0" in r for r in d.reasons), d.reasons
