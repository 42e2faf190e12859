"""llpl check runs the safety-filter properties of tests/test_safety.py (not duplicated) and counts the
examples that really ran."""

from llpl.reliability.properties import SAFETY_TESTS, run_safety_properties


def test_the_safety_properties_run_with_counted_examples():
    assert SAFETY_TESTS.is_file()
    r = run_safety_properties(max_examples=50)
    props = {k: v for k, v in r["tests"].items() if v["kind"] == "property"}
    assert len(props) >= 3 and all(v["passed"] for v in r["tests"].values())
    assert all(v["examples"] == 50 for v in props.values())


def test_the_core_properties_are_declared_with_10000_examples():
    from llpl.reliability.properties import _load

    m = _load(SAFETY_TESTS)
    declared = [getattr(m, n)._hypothesis_internal_use_settings.max_examples for n in dir(m)
                if hasattr(getattr(m, n), "hypothesis")]  # fmt: skip
    assert declared and all(n >= 10_000 for n in declared)


def test_a_missing_tests_file_is_named_not_reported_as_an_empty_pass(tmp_path):
    r = run_safety_properties(path=tmp_path / "test_safety.py")
    assert r["tests"] == {} and "not found" in r["error"] and "source checkout" in r["error"]


def test_without_hypothesis_the_check_says_which_extra_it_needs(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "hypothesis", None)  # import hypothesis -> ImportError
    r = run_safety_properties()
    assert r["tests"] == {} and r["error"].startswith("hypothesis is not installed") and "[dev]" in r["error"]
