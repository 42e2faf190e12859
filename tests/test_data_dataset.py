"""Datasets: the coverage summary of a log (with the CLI that shows it)."""

import numpy as np
import pytest
from typer.testing import CliRunner

from llpl.cli import app
from llpl.data import read_log, write_log
from llpl.data.dataset import coverage
from llpl.data.features import samples_from_log
from llpl.types import Log

META = {"vehicle": "bmw_320i", "wheelbase": 2.58, "steer_max": 1.066}


def _circle_log(duration=20.0, gap=None):
    t = np.arange(0.0, duration, 0.01)
    keep = np.ones(len(t), bool) if gap is None else (t < gap[0]) | (t >= gap[1])
    ts = np.arange(0.0, duration, 0.1)
    n = int(keep.sum())
    return Log(
        {
            "imu": {
                "t": t[keep],
                "yaw_rate": np.full(n, 0.15),
                "accel_x": np.zeros(n),
                "accel_y": np.full(n, 1.65),
            },
            "speed": {"t": t, "speed": np.full_like(t, 11.0)},
            "steering": {"t": ts, "angle": np.full_like(ts, 0.04)},
        },
        dict(META),
    )


def test_coverage_of_a_steady_circle_falls_in_one_bin():
    # v = 11 m/s, r = 0.15 rad/s: curvature 0.0136 1/m, in the bin [0.01, 0.02) of the 10-12.5 m/s row
    cov = coverage(_circle_log())
    i = np.searchsorted(cov.speed_edges, 11.0) - 1
    j = np.searchsorted(cov.curvature_edges, 0.15 / 11.0) - 1
    assert cov.speed_curvature[i, j] == pytest.approx(cov.moving)
    assert cov.speed_curvature.sum() == pytest.approx(cov.moving)
    assert cov.moving == pytest.approx(19.91, abs=0.02)  # the common clock ends at the last steering stamp
    k = np.searchsorted(cov.steering_edges, 0.04) - 1
    assert cov.steering[k] == pytest.approx(cov.steering.sum())
    assert cov.occupied == pytest.approx(1.0 / cov.speed_curvature.size)


def test_steering_beyond_the_histogram_s_edges_counts_in_its_outer_bins():
    """Angles beyond +-0.6 rad (the BMW's limit is 1.07) had been left out of the steering histogram."""
    log = _circle_log()
    log.streams["steering"]["angle"][:] = -0.9
    cov = coverage(log)
    assert cov.steering[0] == pytest.approx(cov.steering.sum()) and cov.steering.sum() > 19.0


def test_coverage_excludes_and_lists_gaps(tmp_path):
    write_log(_circle_log(gap=(5.0, 7.0)), tmp_path / "g.parquet")
    log = read_log(tmp_path / "g.parquet")
    cov = coverage(log)
    assert cov.usable == pytest.approx(19.91 - 2.0, abs=0.05)
    (gap,) = cov.gaps
    assert gap[0] == "imu" and gap[1] == pytest.approx(4.99) and gap[2] == pytest.approx(7.0)


def test_demo_data_and_inspect_commands_write_a_log_and_a_plot(tmp_path):
    runner = CliRunner()
    out = tmp_path / "demo.parquet"
    r = runner.invoke(
        app, ["demo-data", "--minutes", "0.5", "--model", "ks", "--seed", "2", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    # no terminal here (as in a CI log): the progress bar prints lines instead of drawing nothing
    assert "demonstration (0.5 min, ks): started" in r.output and "ks): 100 % after 0:00:" in r.output
    log = read_log(out)
    assert log.meta["source"] == "demonstrator" and log.meta["model"] == "ks"
    assert len(samples_from_log(log)) > 2500
    r = runner.invoke(app, ["inspect", str(out)])
    assert r.exit_code == 0, r.output
    assert "coverage" in r.output and (tmp_path / "demo.coverage.png").stat().st_size > 10_000


def test_inspect_of_a_bad_log_fails_with_the_validation_message(tmp_path):
    bad = tmp_path / "bad.parquet"
    log = _circle_log()
    log.streams["speed"]["speed"][3] = np.nan
    write_log(log, bad)
    r = CliRunner().invoke(app, ["inspect", str(bad)])
    assert r.exit_code == 2
    assert "speed.speed, row 3" in r.output


def test_data_command_errors_print_units_literally():
    # a message with [m/s] passes rich's markup escaping once: no backslash may reach the user
    r = CliRunner().invoke(app, ["demo-data", "--speeds", "5,x", "--out", "unused.parquet"])
    assert r.exit_code == 2
    text = " ".join(r.output.split())
    assert "[m/s]" in text and "\\[" not in text, r.output


@pytest.mark.parametrize("speeds", ["nan", "5,inf", "-5", "0", "10,-inf"])
def test_demo_data_refuses_speeds_that_are_not_finite_and_positive(tmp_path, speeds):
    r = CliRunner().invoke(app, ["demo-data", "--speeds", speeds, "--out", str(tmp_path / "x.parquet")])
    assert r.exit_code == 2, r.output
    assert "--speeds must be finite numbers > 0" in " ".join(r.output.split())
    assert not (tmp_path / "x.parquet").exists()


@pytest.mark.parametrize("speed", ["-1", "80", "nan"])
def test_drive_refuses_a_speed_outside_the_manual_drivers_range(tmp_path, speed):
    # checked before a window opens: -1 crashed, 80 started above the manual driver's max_speed (30)
    r = CliRunner().invoke(app, ["drive", "--speed", speed, "--out", str(tmp_path / "m.parquet")])
    assert r.exit_code == 2, r.output
    assert "--speed must be in [0, 30] m/s" in " ".join(r.output.split())
