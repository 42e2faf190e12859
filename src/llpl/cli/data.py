"""Data commands: `llpl demo-data`, `llpl inspect`, `llpl import csv|rosbag`, `llpl drive`."""

from __future__ import annotations

import time
from pathlib import Path as FsPath

import typer

from llpl.cli import ModelName, VehicleName, _fail, app, console, progress_bar


def _parse_speeds(text: str) -> tuple[float, ...]:
    try:
        speeds = tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError:
        _fail(f"--speeds must be comma-separated numbers [m/s], got {text!r}")
    if not speeds or min(speeds) <= 0:
        _fail(f"--speeds must be positive [m/s], got {text!r}")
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
    from llpl.data import check_log, write_log
    from llpl.sim.drivers import record_demonstration
    from llpl.sim.sensors import SensorConfig
    from llpl.vehicle import load_vehicle

    if not minutes > 0:
        _fail(f"--minutes must be positive, got {minutes}")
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
        bar.update(task, completed=1.0)
    check_log(log, str(out))
    write_log(log, out)
    wall = time.perf_counter() - t0
    n = len(log["imu"]["t"])
    console.print(f"wrote {out}: {log.duration:.0f} s of driving, {n} IMU samples, in {wall:.1f} s wall time")
