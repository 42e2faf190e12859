"""The command line: `llpl ...`. Each command parses, loads settings, calls one library function and saves.

One module per command group; this one holds the app and the shared pieces (progress bar, tables, errors).
"""

from __future__ import annotations

import datetime
from enum import StrEnum
from pathlib import Path as FsPath

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

# markdown, not rich markup: rich would take the help texts' units and sections ("[m/s]", "[lifelong]") for
# style tags and drop them
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode="markdown",
    help="Life-long policy learning for path tracking.",
)
console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors: not into `llpl config > my.toml`; not cut


@app.callback()
def _one_blas_thread() -> None:
    """Every command runs numpy's and scipy's BLAS on one thread: llpl's dense algebra is tiny (the MPC's 6x6
    matrix exponential each step) and BLAS threads only wait for each other. Measured, the MPC on the DLC at
    12 m/s with the second core busy: 8.9 s with two threads, 5.7 s with one (the tests run with one).
    torch keeps its own threads (the lifelong update sets one itself)."""
    import os

    from threadpoolctl import threadpool_limits

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # read when numpy/scipy load it, also in workers
    threadpool_limits(1, user_api="blas")  # a BLAS loaded already (llpl called from a Python session)


TRACK_HELP = "dlc, curved-road, or a CSV file (columns x, y[, speed, section, half_width])"


# the vehicle presets and models by name, as `llpl.vehicle` registers them (which the CLI does not import
# before a command runs: it compiles the models); tests/test_cli_help.py checks that they agree
class VehicleName(StrEnum):
    ford_escort = "ford_escort"
    bmw_320i = "bmw_320i"
    vw_vanagon = "vw_vanagon"


class ModelName(StrEnum):
    ks = "ks"
    st = "st"
    std = "std"
    mb = "mb"


class LoggedProgress(Progress):
    """rich's progress bar, which where the console is no terminal (a CI log, `nohup ... > log`) shows nothing
    until the job ends; there it prints a line instead as each task starts and passes each quarter, with
    the time elapsed, so an hour-long `llpl reproduce` in a log says where it is."""

    STEP = 0.25  # of a task's total between two lines

    def __init__(self, *columns, **kwargs):
        super().__init__(*columns, **kwargs)
        self._logged: dict = {}  # task id -> quarters logged

    def _line(self, text: str) -> None:
        self.console.print(text, markup=False, highlight=False)

    def add_task(self, description: str, *args, **kwargs):
        task_id = super().add_task(description, *args, **kwargs)
        if not self.console.is_terminal:
            self._logged[task_id] = 0
            self._line(f"{description}: started")
        return task_id

    def update(self, task_id, **kwargs) -> None:
        super().update(task_id, **kwargs)
        if task_id not in self._logged:
            return
        task = next(t for t in self.tasks if t.id == task_id)
        quarters = int(task.percentage / 100 / self.STEP + 1e-9)
        if quarters > self._logged[task_id]:
            self._logged[task_id] = quarters
            elapsed = datetime.timedelta(seconds=round(task.elapsed or 0.0))
            self._line(f"{task.description}: {min(quarters * self.STEP, 1.0) * 100:.0f} % after {elapsed}")


def progress_bar() -> Progress:
    return LoggedProgress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def metrics_table(metrics: dict[str, dict], title: str = "") -> Table:
    table = Table(title=title)
    cols = [
        ("section", None),
        ("lat RMSE [m]", "lateral_rmse"),
        ("lat max [m]", "lateral_max_abs"),
        ("head RMSE [rad]", "heading_rmse"),
        ("steer rate RMS [rad/s]", "steer_rate_rms"),
        ("a_y max [m/s²]", "lateral_accel_max"),
        ("left lane", "left_lane"),
    ]
    for name, _ in cols:
        table.add_column(name, justify="right")
    for section, m in metrics.items():
        row = [section]
        for _, key in cols[1:]:
            v = m[key]
            row.append(("[red]yes" if v else "no") if isinstance(v, bool) else f"{v:.4f}")
        table.add_row(*row)
    return table


def safety_line(counts: dict) -> str:
    """A policy's safety-layer counts (`SafetyFilter.counts`) as one line: each flag and its share of the
    steps, and how often a fallback took over."""
    n = max(counts["steps"], 1)
    flags = ", ".join(
        f"{k} {v} ({100 * v / n:.1f} %)" for k, v in counts.items() if k not in ("steps", "handovers")
    )
    handovers = f"; the fallback took over {counts['handovers']} times" if counts.get("handovers") else ""
    return f"safety layer, of {counts['steps']} steps: {flags}{handovers}"


def user_errors() -> tuple[type[BaseException], ...]:
    """What a command reports as a one-line error: bad input (ValueError, which the project's log, track,
    config and policy-file errors derive from), the file system, and the knowledge store. Anything else is a
    bug and keeps its traceback."""
    import sqlite3

    from llpl.learn.store import StoreError

    return (ValueError, OSError, StoreError, sqlite3.Error)


def _fail(message: str) -> None:
    err_console.print(f"[red]error:[/red] {escape(message)}")  # a message may hold [units] or [sections]
    raise typer.Exit(2)


def output_file(path, option: str = "--out") -> None:
    """Fail before any work when `path` cannot be the file a command writes at its end (a folder, or in a
    'folder' that is a file): the work had been done, then lost to a traceback."""
    path = FsPath(path)
    if path.is_dir():
        _fail(f"{option} {path} is a folder; give a file name (e.g. {path / 'out'}{path.suffix or ''})")
    blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        _fail(f"{option} {path}: {blocking} is a file, not a folder")
    # a knowledge store's own files: writing one over would lose every version and the memory
    if path.name in ("store.db", "store.db-wal", "store.db-shm") and (path.parent / "store.db").is_file():
        _fail(f"{option} {path} is a file of the knowledge store {path.parent}; write it elsewhere")


def output_folder(path, option: str = "--out") -> None:
    """Fail before any work when `path` cannot be the folder a command writes its outputs into."""
    path = FsPath(path)
    blocking = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        what = " is a file" if blocking == path else f": {blocking} is a file"
        _fail(f"{option} {path}{what}, not a folder; give a folder for the outputs")


SENSOR_NOISE_HELP = (
    "sensor noise as a share of a field vehicle's (SensorConfig.field_grade: a MEMS IMU, wheel encoders "
    "and a steering encoder, with their bias and time-stamp jitter): 0 ideal sensors, 1 the field's, 2 twice "
    "its noise"
)


VEHICLE_HELP = "CommonRoad parameter set (default: the one the policy learned on, else bmw_320i)"
DEFAULT_VEHICLE = "bmw_320i"
VEHICLE_SCALE_HELP = (
    "factors on the vehicle's parameters, comma-separated name=factor (CommonRoad's names, dotted for nested "
    "ones: tire.p_ky1=0.7 for 30 % less cornering stiffness, m=1.3,I_z=1.3 for a loaded car)"
)


def factor_pairs(text: str | None, option: str) -> tuple[tuple[str, float], ...]:
    """The `name=factor` pairs of a comma-separated option (`VEHICLE_SCALE_HELP`); () for none."""
    pairs = []
    for item in _csv_list(text, option) if text else ():
        name, sep, value = item.partition("=")
        try:
            factor = float(value) if sep and name.strip() else float("nan")
        except ValueError:
            factor = float("nan")
        if not 0 < factor < float("inf"):
            _fail(f"--{option} takes comma-separated name=factor pairs with factors > 0 (e.g. "
                  f"tire.p_ky1=0.7,m=1.3), got {item!r}")  # fmt: skip
        pairs.append((name.strip(), factor))
    return tuple(pairs)


def driven_vehicle(given: str | None, learned_on: str | None, scale: tuple[tuple[str, float], ...] = ()):
    """The `Vehicle` a command drives: --vehicle if given, else the preset the policy learned on (its
    metadata's "vehicle", set by `llpl train` from the logs), else `DEFAULT_VEHICLE`, with the factors of
    `scale` on its parameters; and a note to print, or None, where the vehicle driven is not the one the
    policy learned on (its inverse dynamics are then another vehicle's: docs/results.md, "Nor does a vehicle
    that differs from the demonstration's")."""
    from llpl.vehicle import VEHICLES, load_vehicle

    learned_on = learned_on if isinstance(learned_on, str) else None  # a policy file's free-form meta
    name = given or (learned_on if learned_on in VEHICLES else DEFAULT_VEHICLE)
    factors = f" ({', '.join(f'{k} x {v:g}' for k, v in scale)})" if scale else ""
    note = None
    if learned_on and (learned_on != name or scale):
        pick = ""
        if not given and learned_on != name:  # its name is not a preset's
            pick = f" (not a preset: --vehicle picks one of {', '.join(VEHICLES)})"
        note = f"the policy learned on {learned_on}; this drives {name}{factors}{pick}"
    return load_vehicle(name, scale=dict(scale)), note


def sim_config(model: str, sensor_noise: float = 0.0):
    """The `SimConfig` of a command's --model and --sensor-noise (`SENSOR_NOISE_HELP`)."""
    from llpl.sim.rollout import SimConfig
    from llpl.sim.sensors import SensorConfig

    if not 0.0 <= sensor_noise <= 10.0:
        _fail(f"--sensor-noise must be in [0, 10] (a share of the field sensors' noise), got {sensor_noise}")
    sensors = SensorConfig.field_grade(sensor_noise) if sensor_noise > 0 else SensorConfig()
    return SimConfig(model=model, sensors=sensors)


def _csv_list(values: str | list[str], what: str) -> tuple[str, ...]:
    """The items of a list option, given comma-separated, repeated (`--only a --only b`) or both; an item
    given twice counts once."""
    texts = [values] if isinstance(values, str) else list(values)
    items = tuple(dict.fromkeys(s.strip() for text in texts for s in text.split(",") if s.strip()))
    if not items:
        _fail(f"--{what} needs at least one value (comma-separated or repeated)")
    return items


# Command groups register themselves on import. One line each; keep them sorted.
from llpl.cli import bench  # noqa: E402,F401
from llpl.cli import check  # noqa: E402,F401
from llpl.cli import data  # noqa: E402,F401
from llpl.cli import experiments  # noqa: E402,F401
from llpl.cli import learn  # noqa: E402,F401
from llpl.cli import sim  # noqa: E402,F401
