"""Sweeps: the grid is methods x seeds x vehicles x tracks; cells run in-process or on Ray."""

import importlib.util

import pytest

from llpl.experiments import common, sweep
from llpl.learn.imitation import ILConfig

TINY = common.Setup(demo_minutes=0.5, il=ILConfig(max_epochs=2, patience=2, stride=4))


def test_grid_is_the_product_of_its_axes():
    c = sweep.SweepConfig(methods=("llpl", "lll"), seeds=(0, 1, 2), vehicles=("bmw_320i", "ford_escort"),
                          tracks=("dlc",))  # fmt: skip
    cells = c.cells()
    assert len(cells) == 2 * 3 * 2 and len(set(cells)) == len(cells)


def test_local_sweep_returns_one_row_per_cell(tmp_path):
    c = sweep.SweepConfig(setup=TINY, methods=("lll",), seeds=(0,), vehicles=("bmw_320i", "ford_escort"),
                          tracks=("dlc",), iterations=1, closed_loop=False)  # fmt: skip
    r = sweep.run(c, cache=tmp_path, executor="local")
    assert [(x["vehicle"], x["method"]) for x in r["rows"]] == [("bmw_320i", "lll"), ("ford_escort", "lll")]
    for row in r["rows"]:
        assert len(row["drives"]) == 2 and row["final"] is row["drives"][-1]
    # each vehicle got its own initial policy in the cache
    assert len(list(tmp_path.glob("initial-*"))) == 2


def test_unknown_executor_is_rejected():
    with pytest.raises(ValueError, match="executor"):
        sweep.run(sweep.SweepConfig(setup=TINY, seeds=(0,)), executor="dask")


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray not installed (extra 'sweep')")
def test_ray_sweep_matches_the_local_one(tmp_path):
    c = sweep.SweepConfig(setup=TINY, methods=("lll",), seeds=(0,), tracks=("dlc",), iterations=1,
                          closed_loop=False)  # fmt: skip
    local = sweep.run(c, cache=tmp_path, executor="local")
    on_ray = sweep.run(c, cache=tmp_path, executor="ray")
    assert on_ray["rows"][0]["final"]["lateral_rmse"] == pytest.approx(
        local["rows"][0]["final"]["lateral_rmse"]
    )


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_cli_sweep_without_ray_says_what_to_install_before_it_starts():
    from typer.testing import CliRunner

    from llpl.cli import app

    r = CliRunner().invoke(app, ["sweep", "--seeds", "1"])
    assert r.exit_code == 2
    text = " ".join(r.output.split())
    assert "pip install -e '.[sweep]'" in text and "--local" in text and "cells" not in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--speed", "-3", "--local"], "--speed must be in (0, 70) m/s, got -3.0"),
        (["--speed", "nan", "--local"], "--speed must be in (0, 70) m/s, got nan"),
        (
            ["--local", "--address", "ray://x:10001"],
            "--address names a Ray cluster; --local runs without Ray",
        ),
    ],
)
def test_cli_sweep_refuses_a_bad_speed_and_address_with_local_before_any_cell(tmp_path, argv, message):
    from typer.testing import CliRunner

    from llpl.cli import app

    r = CliRunner().invoke(app, ["sweep", "--seeds", "1", "--out", str(tmp_path / "o"), *argv])
    assert r.exit_code == 2 and message in " ".join(r.output.split()), r.output
