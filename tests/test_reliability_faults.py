"""Gate fault injection through Updater.update and the store: faulty candidates rejected with the incumbent
byte-identical; genuinely better ones accepted."""

import pytest

from llpl.reliability.faults import CASES, EXPECT, FaultConfig, fault_trial, run_faults


@pytest.mark.parametrize("case", [c for c in CASES if c != "agem"])
def test_faulty_candidates_are_rejected_and_better_ones_accepted(tmp_path, case):
    for seed in range(3):
        r = fault_trial(tmp_path / f"{case}-{seed}", case, seed)
        assert r["accepted"] == (EXPECT[case] == "accept"), r["reasons"]
        if not r["accepted"]:
            assert r["incumbent_identical"] and r["policy_in_force_is_incumbent"]


def test_worse_by_p_has_exactly_1_plus_p_times_the_mse_and_slice_trade_is_better_on_average(tmp_path):
    import math

    r = fault_trial(tmp_path / "w5", "worse-5%", 0)
    assert math.isclose(r["heldout_mse_ratio"], 1.05, rel_tol=1e-5)
    r = fault_trial(tmp_path / "st", "slice-trade", 0)
    assert r["heldout_mse_ratio"] < 0.9 and not r["accepted"]
    assert any("slice speed [7.5, 12.5) m/s x curvature [-0.005, 0.005)" in s for s in r["reasons"])


@pytest.mark.slow
def test_twenty_seeds_every_fault_rejected_and_95_percent_of_better_candidates_accepted():
    r = run_faults(FaultConfig(seeds=20))
    for case, v in r["cases"].items():
        if v["expect"] == "reject":
            assert v["rejected"] == v["incumbent_identical"] == 20, case
    assert r["cases"]["better"]["accepted"] >= 19
