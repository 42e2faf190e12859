"""`llpl simulate`."""

from __future__ import annotations

import json
from pathlib import Path as FsPath

import numpy as np
import typer

from llpl import cli
from llpl.cli import ModelName, VehicleName, _fail, app, console, metrics_table, progress_bar, safety_line


@app.command()
def simulate(
    track: str = typer.Option("curved-road", help=cli.TRACK_HELP),
    vehicle: VehicleName = typer.Option(None, help=cli.VEHICLE_HELP),
    vehicle_scale: str = typer.Option(None, help=cli.VEHICLE_SCALE_HELP),
    model: ModelName = typer.Option(ModelName.mb, help="vehicle model: ks, st, std, mb (multi-body)"),
    controller: str = typer.Option("stanley", help="stanley, pure-pursuit, mpc, or a policy folder/store"),
    fallback: str = typer.Option(
        None,
        help="for a policy: stanley, pure-pursuit or mpc takes over where its input is out of distribution",
    ),
    fallback_hold: float = typer.Option(
        None,
        help="[s] the fallback keeps the command until the input has been in distribution this long "
        "(default 0.2; 0: hand back at once)",
    ),
    speed: float = typer.Option(None, help="constant speed [m/s] instead of the track's profile"),
    sensor_noise: float = typer.Option(0.0, help=cli.SENSOR_NOISE_HELP),
    seed: int = typer.Option(0),
    out: FsPath = typer.Option(FsPath("out/simulate"), help="output folder"),
):
    """Drive one controller along a track in closed loop; write log.parquet, metrics.json and a plot."""
    cli.output_folder(out)
    from llpl.controllers import REGISTRY, make_controller
    from llpl.data.logs import write_log
    from llpl.files import atomic_write
    from llpl.report.figures import rollout_figure, save
    from llpl.sim.metrics import UNITS as METRIC_UNITS
    from llpl.sim.rollout import rollout
    from llpl.track import load_track

    try:
        learned_on = None
        if controller not in REGISTRY and FsPath(controller).exists():
            from llpl.policy.controller import load_policy

            learned_on = load_policy(controller).meta.get("vehicle")
        scale = cli.factor_pairs(vehicle_scale, "vehicle-scale")
        veh, note = cli.driven_vehicle(vehicle and vehicle.value, learned_on, scale)
        path = load_track(track, speed, veh.width)
        ctrl = make_controller(controller, veh, fallback, fallback_hold)
    except cli.user_errors() as exc:  # a bad policy file: PolicyFileError, a ValueError
        _fail(str(exc))
    if note:
        console.print(f"[yellow]note:[/] {note}")
    config = cli.sim_config(model.value, sensor_noise)
    handed = [] if getattr(ctrl, "fallback", None) is not None else None  # per step: the fallback steered
    on_step = (lambda obs, command: handed.append(ctrl.last_fallback)) if handed is not None else None
    with progress_bar() as bar:
        task = bar.add_task(f"{controller} on {path.name}", total=1.0)
        result = rollout(path, veh, ctrl, config, seed=seed, progress=lambda f: bar.update(task, completed=f),
                         on_step=on_step)  # fmt: skip
    if handed is not None:  # the log's control stream says where the fallback drove (and the plot shades it)
        result.log["control"]["fallback"] = np.array(handed, dtype=np.int8)[: len(result.log["control"]["t"])]
    out.mkdir(parents=True, exist_ok=True)
    write_log(result.log, out / "log.parquet")
    summary = {
        "track": path.name,
        "vehicle": veh.name,
        "vehicle_scale": dict(scale),
        "model": model.value,
        "controller": controller,
        "speed": speed,  # [m/s]; None: the track's own profile
        "sensor_noise": sensor_noise,
        "seed": seed,
        "completed": result.completed,
        "real_time_factor": result.real_time_factor,
        "metrics": result.metrics,
        "units": METRIC_UNITS,
    }
    safety = getattr(getattr(ctrl, "safety", None), "counts", None)  # a policy's safety layer
    if safety is not None:
        summary["safety"] = dict(safety)
    qp = getattr(ctrl, "outcomes", None)  # the MPC's QP outcomes
    if qp is not None:
        summary["qp_outcomes"] = dict(qp)
    atomic_write(out / "metrics.json", json.dumps(summary, indent=2))
    save(rollout_figure(path, {controller: result.log}, f"{controller} on {path.name}"), out / "rollout.png")
    console.print(metrics_table(result.metrics, f"{controller} on {path.name} ({veh.name}, {model.value})"))
    if safety is not None:
        console.print(safety_line(safety))
    if qp:
        console.print("QP outcomes: " + ", ".join(f"{k} {v}" for k, v in qp.items()))
    status = "completed" if result.completed else "[red]LOST the path"
    console.print(f"{status}; real-time factor {result.real_time_factor:.0f}x; wrote {out}/")
