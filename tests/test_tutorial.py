"""docs/tutorial.md cannot rot: its `bash` and `python` blocks are run in order (smaller sizes
substituted), on a small ROS 2 bag and CSV log that this test writes, with the tutorial's own JSON mapping
and CSV track."""

import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from llpl.cli import app

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
# the test's smaller sizes: (tutorial text, what the test runs instead)
SMALLER = (
    ("--store my_store", "--store my_store --max-epochs 3"),
    ("--quick", "--quick --demo-minutes 0.5"),
)


def blocks(text: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced block, in order."""
    return [(m.group(1), m.group(2)) for m in re.finditer(r"```(\w+)\n(.*?)```", text, re.S)]


def commands(text: str) -> list[str]:
    out = []
    for lang, body in blocks(text):
        if lang == "bash":
            out += [line.strip() for line in body.splitlines() if line.strip() and not line.startswith("#")]
    return out


def _write_inputs(folder: Path) -> None:
    """A one-minute synthetic drive as the user's ROS 2 bag and as the user's CSV (units as the tutorial's
    mapping declares them)."""
    from llpl.experiments.field_logs import write_bag
    from llpl.sim.drivers import record_demonstration

    log = record_demonstration(1.0, seed=3)
    write_bag(log, folder / "my_drive_bag")
    imu, spd, st = log["imu"], log["speed"], log["steering"]
    lines = ["stamp,gyro_z,acc_x,acc_y,speed,wheel_angle"]
    for t, r, ax, ay, v in zip(
        imu["t"], imu["yaw_rate"], imu["accel_x"], imu["accel_y"], spd["speed"], strict=True
    ):
        lines.append(f"{t:.4f},{np.degrees(r):.6f},{ax:.5f},{ay:.5f},{3.6 * v:.5f},")
    for t, a in zip(st["t"], st["angle"], strict=True):
        lines.append(f"{t + 1e-4:.4f},,,,,{np.degrees(a):.6f}")
    (folder / "my_drive.csv").write_text("\n".join(lines) + "\n")


def test_tutorial_has_one_command_per_step_and_its_files():
    text = TUTORIAL.read_text()
    langs = [lang for lang, _ in blocks(text)]
    assert langs.count("json") == 1 and langs.count("csv") == 1
    cmds = commands(text)
    for needed in ("llpl import rosbag", "llpl import csv", "llpl inspect", "llpl train", "llpl evolve",
                   "--controller mpc", "--controller stanley", "llpl reproduce", "llpl report"):  # fmt: skip
        assert any(needed in c for c in cmds), needed


def test_tutorial_commands_run(tmp_path, monkeypatch):
    text = TUTORIAL.read_text()
    monkeypatch.chdir(tmp_path)
    _write_inputs(tmp_path)
    for lang, body in blocks(text):  # the files the tutorial asks the user to save
        if lang == "json":
            (tmp_path / "my_mapping.json").write_text(body)
        elif lang == "csv":
            (tmp_path / "my_track.csv").write_text(body)
    runner = CliRunner()
    for old, _ in SMALLER:  # a substitution the tutorial no longer matches would run the full size unseen
        assert old in text, old
    python: dict = {}  # the python blocks share one namespace, as in one session
    printed: dict = {}  # each command's output, by subcommand
    for lang, body in blocks(text):
        if lang == "python":
            exec(compile(body, str(TUTORIAL), "exec"), python)
            continue
        for cmd in commands(f"```{lang}\n{body}```"):
            for old, new in SMALLER:
                cmd = cmd.replace(old, new)
            args = shlex.split(cmd)
            assert args[0] == "llpl", cmd
            result = runner.invoke(app, args[1:])
            if result.exit_code != 0:
                pytest.fail(f"`{cmd}` exited {result.exit_code}:\n{result.output}\n{result.exception!r}")
            printed[args[1]] = result.output
    assert (tmp_path / "my_store" / "store.db").exists()
    assert printed["evolve"].count("safety layer, of") == 3  # per drive: out of distribution, limits
    for name in ("results.json", "drives.png", "progress.png", "drive_0.parquet"):
        assert (tmp_path / "my_evolve" / name).stat().st_size > 0, name
    from llpl.config import learn_schema, load_config
    from llpl.learn.lifelong import EvolveConfig, LifelongConfig

    used = load_config(tmp_path / "my_evolve" / "settings.toml", learn_schema())  # the run's, re-readable
    assert used["lifelong"] == LifelongConfig() and used["evolve"] == EvolveConfig(iterations=2)
    for c in ("mpc", "stanley", "policy"):
        assert (tmp_path / "compare" / c / "metrics.json").exists()
    lifelong = python["lifelong"]  # section 7: the shadow-mode drive collected and updated in the background
    assert len(python["commands"]) > 1000 and lifelong.results and not lifelong._busy()
    assert all(np.isfinite(python["commands"]))
    html = (tmp_path / "my_report" / "report.html").read_text()
    assert "data:image/png;base64," in html and "Paper versus us" in html
