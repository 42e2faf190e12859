"""Safety-filter properties, run from `llpl check` with their example counts.

The properties themselves are the core engineer's tests (tests/test_safety.py: output never beyond the
angle or rate limit, commands within limits unchanged, NaN/Inf holds the previous value and flags, the
hand-computed breakpoints), 10,000 hypothesis examples each. They are not duplicated here: this module loads
that file, wraps each property's inner test with a counter and runs it, so the figures are counts of
examples that really ran.
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path as FsPath

SAFETY_TESTS = FsPath(__file__).resolve().parents[3] / "tests" / "test_safety.py"


def _load(path: FsPath):
    spec = importlib.util.spec_from_file_location("llpl_check_test_safety", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_safety_properties(max_examples: int | None = None, path: FsPath = SAFETY_TESTS) -> dict:
    """Run every test of tests/test_safety.py; hypothesis properties with a counter (and, if given,
    `max_examples` instead of their own setting, for a quick check). Returns per test: examples, passed."""
    if not path.is_file():
        error = f"{path} not found: the properties run from a source checkout (git clone)"
        return {"source": str(path), "error": error, "tests": {}}
    try:
        import pytest  # noqa: F401 (the tests use it)
        from hypothesis import settings
    except ImportError as e:
        error = f"{e.name} is not installed: the properties need the dev extra (pip install -e '.[dev]')"
        return {"source": str(path), "error": error, "tests": {}}
    module = _load(path)
    rows = {}
    for name in sorted(n for n in dir(module) if n.startswith("test_")):
        fn = getattr(module, name)
        count = [0]
        hyp = getattr(fn, "hypothesis", None)
        if hyp is not None:
            inner = hyp.inner_test

            def counting(*a, _inner=inner, _count=count, **k):
                _count[0] += 1
                return _inner(*a, **k)

            hyp.inner_test = counting
            own = fn._hypothesis_internal_use_settings
            # no example database: a check must not write into the working tree
            # (set the attribute directly: hypothesis refuses a second settings decorator)
            fn._hypothesis_internal_use_settings = settings(
                own, database=None, **({"max_examples": max_examples} if max_examples else {})
            )
        t0 = time.perf_counter()
        try:
            fn()
            ok, err = True, None
        except Exception as e:  # a failing property: report it, keep going
            ok, err = False, f"{type(e).__name__}: {str(e)[:300]}"
        rows[name] = {
            "kind": "property" if hyp is not None else "hand-computed",
            "examples": count[0] if hyp is not None else 1,
            "max_examples": (max_examples or own.max_examples) if hyp is not None else 1,
            "passed": ok,
            "error": err,
            "seconds": time.perf_counter() - t0,
        }
    return {"source": str(path), "tests": rows}
