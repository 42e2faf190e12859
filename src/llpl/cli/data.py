"""Data commands: `llpl demo-data`, `llpl inspect`, `llpl import csv|rosbag`, `llpl drive`."""

from __future__ import annotations

import math
import time
from pathlib import Path as FsPath

import numpy as np
import typer
from rich.markup import escape

from llpl import cli
from llpl.cli import ModelName, VehicleName, _fail, app, console, progress_bar


def _parse_speeds(text: str) -> tuple[float, ...]:
    try:
        speeds = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        _fail(f"--speeds must be comma-separated numbers [m/s], got {text!r}")
    if not speeds or not all(math.isfinite(v) and v > 0 for v in speeds):  # NaN > 0 is False: refused
        _fail(f"--speeds must be finite numbers > 0 [m/s], got {text!r}")
    return speeds


@app.command("demo-data")
def demo_data(
    minutes: float = typer.Option(10.0, help="length of the demonstration [min]"),
    vehicle: VehicleName = typer.Option(VehicleName.bmw_320i, help="CommonRoad parameter set"),
    model: ModelName = typer.Option(ModelName.mb, help="vehicle model: ks, st, std, mb (multi-body)"),
    seed: int = typer.Option(0, help="same seed, same demonstration"),
    speeds: str = typer.Option("5,10,15,20", help="cruise speeds [m/s], comma-separated"),
    noise: bool = typer.Option(False, help="field-grade sensor noise, bias and jitter"),
    out: FsPath = typer.Option(FsPath("demo.parquet"), help="output log (Parquet)"),
):
    """Record a synthetic human demonstration in an open area (paper: 10 min at 5, 10, 15, 20 m/s)."""
    cli.output_file(out)
    from llpl.data import check_log, write_log
    from llpl.sim.drivers import record_demonstration
    from llpl.sim.sensors import SensorConfig
    from llpl.vehicle import load_vehicle

    _check_minutes(minutes)
    cruise = _parse_speeds(speeds)
    veh = load_vehicle(vehicle.value)
    sensors = SensorConfig.field_grade() if noise else SensorConfig()
    t0 = time.perf_counter()
    with progress_bar() as bar:
        task = bar.add_task(f"demonstration ({minutes:g} min, {model.value})", total=1.0)
        log = record_demonstration(
            minutes,
            veh,
            seed=seed,
            speeds=cruise,
            model=model.value,
            sensors=sensors,
            progress=lambda f: bar.update(task, completed=f),
        )
    check_log(log, str(out))
    write_log(log, out)
    wall = time.perf_counter() - t0
    n = len(log["imu"]["t"])
    console.print(f"wrote {out}: {log.duration:.0f} s of driving, {n} IMU samples, in {wall:.1f} s wall time")


def _check_minutes(minutes: float) -> None:
    """A drive's length [min], before anything runs: NaN had been a traceback, inf would never end."""
    if not 0.0 < minutes <= 24 * 60:  # (NaN too)
        _fail(f"--minutes must be in (0, 1440], got {minutes}")


import_app = typer.Typer(no_args_is_help=True, help="Import CSV files or ROS bags into the llpl log format.")
app.add_typer(import_app, name="import")


def _vehicle_meta(vehicle: str | None, name: str | None, wheelbase: float | None, steer_max: float | None):
    if vehicle:
        if wheelbase is not None or steer_max is not None or name is not None:
            _fail("give --vehicle PRESET or your own --wheelbase, --steer-max (and --vehicle-name), not both")
        return {"preset": vehicle}
    if wheelbase is None or steer_max is None:
        presets = ", ".join(cli.VehicleName)
        _fail(f"give --vehicle PRESET ({presets}) or --wheelbase [m] and --steer-max [rad]")
    return {"vehicle": name or "unknown", "wheelbase": wheelbase, "steer_max": steer_max}


def _save_import(log, out: FsPath) -> None:
    from llpl.data import write_log

    write_log(log, out)
    for w in log.meta.get("import", {}).get("warnings", []) + log.meta["validation"]["warnings"]:
        console.print(f"[yellow]warning:[/yellow] {escape(w)}")
    rates = ", ".join(f"{k} {v:.0f} Hz" for k, v in log.meta["validation"]["rates"].items())
    console.print(f"wrote {out}: {log.duration:.1f} s ({rates})")


_VEHICLE = typer.Option(None, "--vehicle", help="CommonRoad preset for wheelbase and steer_max")
_NAME = typer.Option(None, "--vehicle-name", help="vehicle name when giving --wheelbase/--steer-max")
_WB = typer.Option(None, "--wheelbase", help="wheelbase [m]")
_SMAX = typer.Option(None, "--steer-max", help="front-wheel steering limit [rad]")


@import_app.command("csv")
def import_csv_cmd(
    file: FsPath = typer.Argument(..., help="CSV file"),
    mapping: FsPath = typer.Option(..., help="JSON column mapping (docs/log-format.md)"),
    out: FsPath = typer.Option(FsPath("log.parquet"), help="output log (Parquet)"),
    repair: bool = typer.Option(False, help="drop exactly duplicated rows (reported)"),
    vehicle: str = _VEHICLE,
    vehicle_name: str = _NAME,
    wheelbase: float = _WB,
    steer_max: float = _SMAX,
):
    """Import a CSV log with a declared column mapping (units are converted as declared)."""
    cli.output_file(out)
    from llpl.data.importers import import_csv

    meta = _vehicle_meta(vehicle, vehicle_name, wheelbase, steer_max)
    try:
        log = import_csv(file, mapping, meta, repair=repair)
    except ValueError as exc:
        _fail(str(exc))
    _save_import(log, out)


@import_app.command("rosbag")
def import_rosbag_cmd(
    bag: FsPath = typer.Argument(..., help="ROS 1 .bag file or ROS 2 bag folder"),
    imu_topic: str = typer.Option(..., help="sensor_msgs/Imu topic"),
    steering_topic: str = typer.Option(..., help="topic with the front-wheel steering angle [rad]"),
    speed_topic: str = typer.Option(..., help="topic with the vehicle speed [m/s]"),
    steering_field: str = typer.Option(None, help="dotted field of the steering message (default by type)"),
    speed_field: str = typer.Option(None, help="dotted field of the speed message (default by type)"),
    steering_scale: float = typer.Option(1.0, help="multiplies the steering (1 / steering ratio)"),
    max_stamp_offset: float = typer.Option(0.1, help="warn when header and record time differ more [s]"),
    out: FsPath = typer.Option(FsPath("log.parquet"), help="output log (Parquet)"),
    repair: bool = typer.Option(False, help="drop exactly duplicated rows (reported)"),
    vehicle: str = _VEHICLE,
    vehicle_name: str = _NAME,
    wheelbase: float = _WB,
    steer_max: float = _SMAX,
):
    """Import a ROS 1 or ROS 2 bag (header stamps; offsets to record time reported)."""
    cli.output_file(out)
    from llpl.data.importers import import_rosbag

    meta = _vehicle_meta(vehicle, vehicle_name, wheelbase, steer_max)
    try:
        log = import_rosbag(
            bag,
            imu_topic,
            steering_topic,
            speed_topic,
            steering_field,
            speed_field,
            meta,
            steering_scale,
            max_stamp_offset,
            repair,
        )
    except ValueError as exc:
        _fail(str(exc))
    _save_import(log, out)


@app.command()
def inspect(
    log_file: FsPath = typer.Argument(..., help="log (Parquet)"),
    out: FsPath = typer.Option(None, help="coverage plot (PNG); default: next to the log"),
    repair: bool = typer.Option(False, help="drop exactly duplicated rows (reported)"),
):
    """Validate a log and show what it covers: streams, rates, gaps, speed x curvature, steering."""
    from rich.table import Table

    from llpl.data import read_log
    from llpl.data.dataset import coverage
    from llpl.report.figures import coverage_figure, save

    try:
        log = read_log(log_file, repair=repair)
    except ValueError as exc:
        _fail(str(exc))
    v = log.meta["validation"]
    streams = Table(title=f"{log_file} ({log.meta.get('source', '?')}, vehicle {log.meta.get('vehicle')})")
    for col in ("stream", "rows", "rate [Hz]", "from [s]", "to [s]", "channels"):
        streams.add_column(col, justify="right" if col not in ("stream", "channels") else "left")
    for name, s in log.streams.items():
        t0, t1 = v["spans"].get(name, (float("nan"), float("nan")))
        chans = ", ".join(c for c in s if c != "t")
        streams.add_row(
            name, str(len(s["t"])), f"{v['rates'].get(name, 0):.1f}", f"{t0:.2f}", f"{t1:.2f}", chans
        )
    console.print(streams)
    for w in v["warnings"] + v["repairs"]:
        console.print(f"[yellow]note:[/yellow] {escape(w)}")
    cov = coverage(log)
    table = Table(
        title=escape(
            "coverage: time [s] per speed [m/s] (rows) x curvature r/v (columns: bin from, 1/km), ·: < 1 s"
        ),
        padding=(0, 1),
    )
    table.add_column("v from")
    k = cov.curvature_edges
    for j in range(len(k) - 1):
        table.add_column(f"{1000 * k[j]:g}", justify="right")
    for i in range(len(cov.speed_edges) - 1):
        row = cov.speed_curvature[i]
        if row.sum() == 0:
            continue
        cells = [f"{x:.0f}" if x >= 1 else ("·" if x > 0 else "") for x in row]
        table.add_row(f"{cov.speed_edges[i]:g}", *cells)
    console.print(table)
    d = np.abs(np.repeat(0.5 * (cov.steering_edges[1:] + cov.steering_edges[:-1]), 1))
    steer = ", ".join(
        f"|δ|<{hi:g}: {100 * cov.steering[d < hi].sum() / max(cov.steering.sum(), 1e-9):.0f}%"
        for hi in (0.05, 0.1, 0.2)
    )
    console.print(
        f"{cov.duration:.1f} s in all, {cov.usable:.1f} s usable (gaps excluded), {cov.moving:.1f} s moving; "
        f"{100 * cov.occupied:.0f}% of speed x curvature bins have >= 1 s; steering {steer}"
    )
    png = out or log_file.with_suffix(".coverage.png")
    save(coverage_figure(cov, log_file.name), png)
    console.print(f"wrote {png}")


@app.command()
def drive(
    out: FsPath = typer.Option(FsPath("manual.parquet"), help="output log (Parquet)"),
    minutes: float = typer.Option(10.0, help="longest drive [min]; Esc ends earlier and saves"),
    vehicle: VehicleName = typer.Option(VehicleName.bmw_320i, help="CommonRoad parameter set"),
    model: ModelName = typer.Option(ModelName.mb, help="vehicle model: ks, st, std, mb (multi-body)"),
    speed: float = typer.Option(5.0, help="initial cruise speed [m/s]; up/down arrows change it"),
    noise: bool = typer.Option(False, help="field-grade sensor noise, bias and jitter"),
    seed: int = typer.Option(0),
):
    """Drive the simulated vehicle yourself (steering wheel/gamepad axis 0, or arrow keys) and record it."""
    cli.output_file(out)
    from llpl.data import check_log, write_log
    from llpl.sim.manual import ManualConfig
    from llpl.sim.manual import drive as drive_manually
    from llpl.sim.sensors import SensorConfig
    from llpl.vehicle import load_vehicle

    top = ManualConfig().max_speed  # the up arrow stops there too
    if not 0.0 <= speed <= top:  # NaN fails this too
        _fail(f"--speed must be in [0, {top:g}] m/s (the manual driver's max_speed), got {speed}")
    _check_minutes(minutes)
    veh = load_vehicle(vehicle.value)
    sensors = SensorConfig.field_grade() if noise else SensorConfig()
    console.print("driving: arrows steer and change the cruise speed, a wheel/gamepad uses axis 0; Esc or "
                  "Ctrl-C stops and saves")  # fmt: skip
    log = drive_manually(
        veh, None, 60.0 * minutes, model.value, sensors, ManualConfig(initial_speed=speed), seed=seed
    )
    if log.meta["interrupted"]:
        console.print("[yellow]interrupted[/]: the drive so far is saved")
    if log.meta["plant_failure"]:
        console.print("[yellow]note:[/] the drive ended where the vehicle left its model's range (a spin or "
                      "a roll-over, over 2 g); the log so far is kept")  # fmt: skip
    if log.duration < 1.0:
        _fail("drove less than a second; nothing saved")
    try:
        log = check_log(log, str(out))
    except ValueError as exc:
        _fail(str(exc))
    write_log(log, out)
    console.print(f"wrote {out}: {log.duration:.1f} s driven with {log.meta['input']}")
