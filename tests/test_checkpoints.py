"""Checkpoints: policies load only from safetensors + JSON. Crafted pickles (which run code under pickle.load
and torch.load), truncated files, oversized headers and hash mismatches are refused by every loader, and the
crafted code never runs."""

import pytest

from llpl.reliability.checkpoints import (
    _executes_under_pickle,
    crafted_pickle,
    crafted_torch,
    pickle_loaders_in_source,
    run_checkpoints,
)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return run_checkpoints(tmp_path_factory.mktemp("ck"), sanity=False)


def test_the_crafted_files_really_run_code_under_pickle(tmp_path):
    marker = tmp_path / "ran"
    fn = tmp_path / "evil.pkl"
    fn.write_bytes(crafted_pickle(marker))
    assert _executes_under_pickle(fn, marker, torch_load=False)
    crafted_torch(tmp_path / "evil.pt", marker)
    assert _executes_under_pickle(tmp_path / "evil.pt", marker, torch_load=True)


def test_every_hostile_file_is_refused_by_every_loader_and_no_code_runs(report):
    names = {c["case"] for c in report["cases"]}
    assert {"crafted pickle", "crafted torch.save", "truncated 50%", "oversized header (1 TiB claimed)",
            "hash mismatch (tensor byte flipped)"} <= names  # fmt: skip
    for c in report["cases"]:
        assert c["refused"] == c["loaders"] == 5, c["errors"]
        assert c["clear"] == c["loaders"], c["errors"]
        assert not c["code_ran"]


def test_oversized_header_is_refused_before_parsing(report):
    c = next(c for c in report["cases"] if c["case"] == "oversized header (1 TiB claimed)")
    assert all("exceeds the limit" in e for e in c["errors"])


def test_no_pickle_capable_loader_in_the_source():
    assert pickle_loaders_in_source() == []


def test_the_static_check_finds_a_planted_torch_load(tmp_path):
    pkg = tmp_path / "llpl"
    pkg.mkdir()
    (pkg / "bad.py").write_text("import torch\nstate = torch.load('x.pt')\n")
    assert pickle_loaders_in_source(pkg) == ["llpl/bad.py:2: state = torch.load('x.pt')"]
