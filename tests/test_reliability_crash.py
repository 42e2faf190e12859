"""Crash consistency: a writer killed with SIGKILL at random moments (memory inserts, policy-version writes,
whole lifelong updates) loses nothing it reported as committed; full disk and read-only stores fail clearly
with the incumbent intact."""

import pytest

from llpl.reliability.crash import MODES, CrashConfig, crash_trial, fault_cases, run_crash


@pytest.mark.parametrize("mode", MODES)
def test_sigkill_during_writes_keeps_every_reported_commit(tmp_path, mode):
    for seed in range(2):
        r = crash_trial(tmp_path / f"t{seed}", mode, seed)
        assert r["killed"] and not r["stalled"] and r["reported"] >= 1
        assert r["opens"] and r["incumbent_loads"], r["error"]
        assert r["versions_failed"] == r["lost_samples"] == r["missing_versions"] == r["missing_history"] == 0
        assert r["policy_file_ok"] in (None, True)


def test_full_disk_and_read_only_fail_clearly_and_leave_the_incumbent_byte_identical(tmp_path):
    rows = fault_cases(tmp_path)
    assert len(rows) == 5
    for r in rows:
        assert r["clear_error"] and r["incumbent_identical"], r


@pytest.mark.slow
def test_120_sigkills_lose_no_committed_sample_and_every_version_loads(tmp_path):
    r = run_crash(tmp_path, CrashConfig(trials=120))
    assert r["trials"] == r["killed_by_sigkill"] == r["stores_open"] == r["incumbent_loads"] == 120
    assert r["committed_samples_lost"] == r["versions_fail_to_load"] == r["committed_versions_missing"] == 0
    assert r["rejections_missing"] == r["policy_files_fail_to_load"] == r["stalled_children"] == 0
    assert all(v["commits_reported"] >= v["trials"] for v in r["per_mode"].values())
