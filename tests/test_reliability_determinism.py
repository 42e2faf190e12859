"""Determinism: the same seed gives byte-identical Parquet logs, metrics and policy bytes; another seed
gives other noise."""

from llpl.reliability.determinism import demonstration_case, rollout_case, update_case


def test_rollout_with_the_same_seed_writes_byte_identical_logs(tmp_path):
    r = rollout_case(tmp_path, s_end=40.0)
    assert r["same_seed_identical"] and r["other_seed_differs"]


def test_demonstration_with_the_same_seed_is_byte_identical(tmp_path):
    r = demonstration_case(tmp_path, minutes=0.05)
    assert r["same_seed_identical"] and r["other_seed_differs"]


def test_lifelong_update_with_the_same_seed_gives_the_same_policy_bytes():
    r = update_case()
    assert r["same_seed_identical"] and r["other_seed_differs"]


def test_policy_bytes_are_a_function_of_the_policy():
    from llpl.reliability.crash import rough_policy

    pol, _ = rough_policy(0)
    assert len({pol.to_bytes() for _ in range(20)}) == 1  # safetensors' metadata order is made fixed
