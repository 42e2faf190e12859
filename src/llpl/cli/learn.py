"""`llpl train` (imitation, eq. 8), `llpl evolve` (the lifelong loop, Algorithm 1), `llpl config` (their
settings) and `llpl policy ...` (inspect, roll back and export the versions of a knowledge store)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path as FsPath

import typer
from rich.table import Table

from llpl import cli
from llpl.cli import ModelName, VehicleName, _fail, app, console, metrics_table, progress_bar, safety_line

policy_app = typer.Typer(no_args_is_help=True, help="Inspect, roll back and export a knowledge store.")
app.add_typer(policy_app, name="policy")


REPAIR_HELP = "drop the logs' exactly duplicated rows (each repair is printed)"
MOVING = 1.0  # [m/s]: a demonstration must hold some driving faster than this
ID_MAX = 2**63 - 1  # the largest id SQLite stores (a larger one was an OverflowError)


def _demo_samples(logs: list[FsPath], window: float, repair: bool = False):
    """(the logs' samples, {log: (vehicle, steer_max [rad])} from each log's metadata); with `repair`,
    exactly duplicated rows are dropped and each repair printed."""
    import numpy as np

    from llpl.data.features import Samples, samples_from_log
    from llpl.data.logs import read_log

    parts, vehicles = [], {}
    for fn in logs:
        log = read_log(fn, repair=repair)  # validated: errors name file, field and row
        for r in log.meta["validation"]["repairs"]:
            console.print(f"[yellow]note:[/yellow] {fn}: {r}")
        s = samples_from_log(log, window=window)
        if len(s) == 0:
            spans = ", ".join(
                f"{k} {np.ptp(log.streams[k]['t']):.2f} s" for k in ("imu", "speed", "steering")
            )
            raise ValueError(f"{fn}: no usable samples: the IMU, speed and steering streams do not overlap "
                             f"for a whole feature window of {window:g} s ({spans})")  # fmt: skip
        parts.append(s)
        vehicles[fn] = (str(log.meta["vehicle"]), float(log.meta["steer_max"]))
    samples = Samples.concat(parts)
    if not (samples.s[:, 0] > MOVING).any():  # standing still: the steering moves nothing
        raise ValueError(f"{', '.join(map(str, logs))}: no driving to learn from (the speed never exceeds "
                         f"{MOVING:g} m/s)")  # fmt: skip
    return samples, vehicles


def _steering_limit(preset: str | None, vehicles: dict) -> tuple[str, float]:
    """(vehicle name, the policy's output limit [rad]): --vehicle's preset when typed (a log made on
    another vehicle, by its name or its steering limit, is named), else the one vehicle the logs were
    recorded on."""
    from llpl.vehicle import load_vehicle

    if preset is not None:
        veh = load_vehicle(preset)
        for fn, (name, steer_max) in vehicles.items():
            if name != veh.name or abs(steer_max - veh.steer_max) > 1e-6:
                console.print(f"[yellow]note:[/] {fn} was recorded on {name} (steer_max "
                              f"{steer_max:.3f} rad); the policy gets --vehicle {preset}'s "
                              f"{veh.steer_max:.3f} rad")  # fmt: skip
        return veh.name, veh.steer_max
    found = set(vehicles.values())
    if len(found) > 1:
        listed = "; ".join(f"{fn}: {n}, steer_max {m:.3f} rad" for fn, (n, m) in vehicles.items())
        raise ValueError(f"the logs come from different vehicles ({listed}): give --vehicle")
    return found.pop()


def _fresh_store(folder: FsPath, then: str) -> None:
    """A ValueError for a folder whose store already holds a lineage (`then`: what to do instead); a store
    whose start was cut short holds none and is started afresh (`learn.store.holds_lineage`; its
    StoreError: not a knowledge store, or a folder that cannot be written)."""
    from llpl.learn.store import holds_lineage

    if holds_lineage(folder):
        raise ValueError(f"{folder / 'store.db'} already holds a lineage: {then}")


def _settings(file: FsPath | None) -> dict:
    """A config file through llpl.config (schema-checked; ConfigError names the key path); None: the
    defaults."""
    from llpl.config import learn_schema, load_config

    if file is None:
        return {name: cls() for name, cls in learn_schema().items()}
    return load_config(file, learn_schema())


def _given(ctx: typer.Context, settings, flags: dict[str, tuple[str, object]]):
    """`settings` with the flags typed on the command line put in (flag name -> (field, value)): a flag
    given beats the config file, a flag left at its default does not."""
    from dataclasses import replace

    typed = {field: value for name, (field, value) in flags.items()
             if getattr(ctx.get_parameter_source(name), "name", "") == "COMMANDLINE"}  # fmt: skip
    return replace(settings, **typed) if typed else settings


@app.command("config")
def config_cmd(
    file: FsPath = typer.Argument(None, help="a settings file (.toml or .json) to check and show in full"),
):
    """Print the settings `llpl train --config` and `llpl evolve --config` read, as TOML with each key's
    default, meaning and range (with FILE: its values, checked, and the defaults it leaves out):
    `llpl config > my.toml` gives a file to edit."""
    from llpl.config import render_toml

    try:
        settings = _settings(file)
    except ValueError as exc:
        _fail(str(exc))
    source = "every default" if file is None else f"{file}, checked, with the defaults it leaves out"
    header = (
        f"llpl settings ({source}).\n"
        "`llpl train --config FILE` reads [il]; `llpl evolve --config FILE` reads [lifelong] and [evolve].\n"
        "Every key is optional: one left out keeps its default; a flag typed on the command line wins."
    )
    sys.stdout.write(render_toml(settings, header))


def update_line(u: dict) -> str:
    """One update record (`Updater.update`) as `llpl evolve` prints it: what was screened and kept, the
    epoch the candidate was taken from, the time and the gate's decision."""
    gate = "[green]accepted" if u["accepted"] else f"[red]rejected: {'; '.join(u['gate_reasons'])}"
    if u["accepted"] and "candidates" in u:  # --update best: which one the gate kept
        gate += f" (the {u['update']} candidate)"
    fit = u.get("fit") or {}
    epoch = ""
    if u.get("update") in ("agem", "rehearsal") and "best_epoch" in fit and fit.get("epochs"):
        epoch = f"{u['update']} epoch {fit['best_epoch']} of {fit['epochs']}, "
    road = road_text(u.get("road"))
    if u.get("store_incumbent"):  # an operator's rollback, followed before this update trained
        road = _followed(u["store_incumbent"]) + ("; " + road if road else "")
    return (f"  update: {road + '; ' if road else ''}screened {u['screened']}, kept {u['kept']}, "
            f"memory {u['memory_size']}, {epoch}{u['seconds']:.2f} s; {gate}")  # fmt: skip


def _followed(switch: dict) -> str:
    return (f"[yellow]the store's incumbent is version {switch['to']} (rolled back from {switch['from']} "
            "meanwhile): it steers on[/]")  # fmt: skip


def road_text(road: dict | None) -> str:
    """The road's verdict on the version that drove (`Updater.judge`, LifelongConfig.road_check) in words;
    "" when there was nothing to judge."""
    if not road:
        return ""
    if road.get("store_incumbent") and "change" not in road:  # followed the store, nothing to judge
        return _followed(road["store_incumbent"])
    if road.get("error"):  # the verdict failed (`LifelongController.judge`): the version in force stays
        return f"[red]{road['error']}[/]"
    if road.get("rolled_back"):
        return f"[yellow]rolled back to version {road.get('to')}: {road['reason']}[/]"
    return f"the road kept version {road.get('version')} ({road['change']:+.2f} % mean |e_lat|)"


@app.command()
def train(
    ctx: typer.Context,
    logs: list[FsPath] = typer.Option(..., "--logs", help="demonstration log(s) (Parquet); repeat for more"),
    out: FsPath = typer.Option(..., help="policy file to write (safetensors)"),
    window: float = typer.Option(None, help="feature window dt [s] (default: llpl.data.features)"),
    seed: int = typer.Option(0),
    vehicle: VehicleName = typer.Option(
        None, help="sets the output limit (steer_max); default: the vehicle the logs were recorded on"
    ),
    store: FsPath = typer.Option(None, help="also start a knowledge store (lineage) in this folder"),
    memory_fraction: float = typer.Option(0.1, help="share of the demonstration in the initial memory"),
    max_epochs: int = typer.Option(200, help="at most this many epochs (early stopping ends most sooner)"),
    repair: bool = typer.Option(False, help=REPAIR_HELP),
    config_file: FsPath = typer.Option(
        None, "--config", help="TOML/JSON settings (`llpl config`): its [il]; a flag given wins over it"
    ),
):
    """Imitation learning from demonstration logs, eq. (8): a policy file (and optionally a store)."""
    cli.output_file(out)
    import numpy as np
    import torch

    from llpl.data.features import DEFAULT_WINDOW
    from llpl.learn.imitation import train_il

    window = DEFAULT_WINDOW if window is None else window
    # the options checked before minutes of training, not after
    if not 0 < memory_fraction <= 1:
        _fail(f"--memory-fraction must be in (0, 1] (a share of the demonstration), got {memory_fraction:g}")
    try:
        if store is not None:
            _fresh_store(store, "choose another --store, or evolve it")
    except cli.user_errors() as exc:
        _fail(str(exc))
    try:
        samples, vehicles = _demo_samples(logs, window, repair)
        vehicle_name, steer_max = _steering_limit(None if vehicle is None else vehicle.value, vehicles)
        config = _given(ctx, _settings(config_file)["il"], {"max_epochs": ("max_epochs", max_epochs)})
        console.print(f"imitation on {len(samples)} samples ({np.ptp(samples.t) / 60:.1f} min of driving)")
        with progress_bar() as bar:
            task = bar.add_task("epoch 0", total=config.max_epochs)

            def progress(epoch, epochs, val_mse):  # early stopping may end before the bar is full
                rmse = np.degrees(np.sqrt(val_mse))
                bar.update(task, completed=epoch, description=f"epoch {epoch}, val {rmse:.3f} deg")

            policy, stats = train_il(samples, config, torch.Generator().manual_seed(seed),
                                     steer_max=steer_max, progress=progress)  # fmt: skip
            bar.update(task, completed=config.max_epochs)
    except (ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    policy.meta.update({"seed": seed, "logs": [str(f) for f in logs], "vehicle": vehicle_name})
    policy.save(out)
    console.print(
        f"trained on {stats['train_samples']} samples, validated on {stats['val_samples']}: "
        f"val RMSE {np.degrees(stats['val_rmse']):.3f} deg after {stats['epochs']} epochs "
        f"({stats['seconds']:.1f} s); wrote {out}"
    )
    if store is not None:
        from llpl.learn.lifelong import new_lineage

        try:
            st = new_lineage(policy, samples, store, memory_fraction, np.random.default_rng(seed))
        except cli.user_errors() as exc:
            _fail(str(exc))
        console.print(f"started knowledge store {store} (memory {len(st.memory())} samples)")
        st.close()


@app.command()
def evolve(
    ctx: typer.Context,
    policy: FsPath = typer.Option(..., help="a policy file (then --logs is needed) or a knowledge store"),
    track: str = typer.Option("dlc", help=cli.TRACK_HELP),
    method: str = typer.Option(
        "llpl", help="llpl (knowledge evaluation), lll (a random 10 % memory, no evaluation), il (retraining)"
    ),
    update: str = typer.Option(
        "rehearsal",
        help="how llpl and lll train a candidate: rehearsal (eq. 8 on memory + new), agem (the paper's) "
        "or best (both; the gate keeps the one that re-drives the stretch best)",
    ),
    iterations: int = typer.Option(2, help="revisits after the initial drive"),
    update_every: str = typer.Option("revisit", help="revisit | section"),
    logs: list[FsPath] = typer.Option(None, "--logs", help="demonstration log(s) for the initial memory"),
    repair: bool = typer.Option(False, help=REPAIR_HELP),
    vehicle: VehicleName = typer.Option(None, help=cli.VEHICLE_HELP),
    vehicle_scale: str = typer.Option(None, help=cli.VEHICLE_SCALE_HELP),
    model: ModelName = typer.Option(ModelName.mb),
    speed: float = typer.Option(None, help="constant speed [m/s] instead of the track's profile"),
    sensor_noise: float = typer.Option(0.0, help=cli.SENSOR_NOISE_HELP),
    gate: bool = typer.Option(
        True,
        help="gate every update (off: every update taken, as in the paper's Algorithm 1: A-GEM without epoch "
        "selection, no gate, no road's verdict; with --update: that update, ungated)",
    ),
    closed_loop: bool = typer.Option(
        True,
        help="the gate re-drives the stretch just driven (a section, or the whole track) with the candidate",
    ),
    road_check: bool = typer.Option(
        True,
        help="the road's verdict: a version that drives the track worse than the version it replaced is "
        "rolled back, and the gate's re-drive is read with the model's optimism seen there",
    ),
    seed: int = typer.Option(0),
    out: FsPath = typer.Option(
        FsPath("out/evolve"),
        help="output folder (results.json, settings.toml, drive logs, drives.png, progress.png; the store "
        "of a policy file)",
    ),
    config_file: FsPath = typer.Option(
        None,
        "--config",
        help="TOML/JSON settings (`llpl config`): its [lifelong] and [evolve]; a flag given wins over them",
    ),
):
    """Drive a track again and again, learning from each drive; per-drive metrics and update statistics."""
    cli.output_folder(out)
    if (out / "results.json").exists():  # its drive logs would stay beside the new run's, which has others
        _fail(f"--out {out} holds an earlier run's results (results.json, drive logs): choose another --out, "
              "or remove them first")  # fmt: skip
    import numpy as np
    import torch

    from llpl.learn.lifelong import as_in_the_paper, evolve, new_lineage, open_lineage
    from llpl.learn.store import StoreError
    from llpl.policy.mlp import Policy
    from llpl.track import load_track

    sim = cli.sim_config(model.value, sensor_noise)
    scale = cli.factor_pairs(vehicle_scale, "vehicle-scale")
    try:
        settings = _settings(config_file)
        lifelong = _given(
            ctx,
            settings["lifelong"],
            {
                "method": ("method", method),
                "update": ("update", update),
                "gate": ("use_gate", gate),
                "road_check": ("road_check", road_check),
            },
        )
        # --no-gate: the paper's Algorithm 1 as written (as `llpl reproduce --no-gate`); a typed --update wins
        if not gate:
            lifelong = _given(ctx, as_in_the_paper(lifelong), {"update": ("update", update)})
        config = _given(
            ctx,
            settings["evolve"],
            {
                "iterations": ("iterations", iterations),
                "update_every": ("update_every", update_every),
                "closed_loop": ("closed_loop", closed_loop),
            },
        )
        method = lifelong.method
        if sensor_noise > 0 and lifelong.road_check:  # the verdict runs whenever road_check is on
            console.print(
                "[yellow]note:[/] with --sensor-noise the road's verdict judges each version by "
                'one noisy drive (docs/results.md, "The road\'s verdict on noisy sensors": 5 '
                "of 8 rollbacks took back a better version); --no-road-check turns it off"
            )
        if not policy.exists():
            raise ValueError(f"{policy}: no such policy file or lineage folder")
        if not policy.is_dir() and not logs:
            raise ValueError("a policy file needs --logs (the demonstration) to initialise the memory")
        if not policy.is_dir():
            _fresh_store(out / "store", "choose another --out, or pass that store as --policy")
        store, pol = open_lineage(policy) if policy.is_dir() else (None, Policy.load(policy))
        veh, note = cli.driven_vehicle(vehicle and vehicle.value, pol.meta.get("vehicle"), scale)
        path = load_track(track, speed, veh.width)  # before a new store is written: a bad track stops here
        out.mkdir(parents=True, exist_ok=True)
        if store is None:
            demo, _ = _demo_samples(logs, pol.window, repair)
            store = new_lineage(pol, demo, out / "store", 0.1, np.random.default_rng(seed))
        else:
            demo = store.data(("demo",)) if method == "il" else None
        # the loaded version's memory (not whatever is incumbent by now); its blobs checked: a damaged store
        # fails here, before any drive
        memory = store.memory(pol.meta["version"])
    except cli.user_errors() as exc:
        _fail(str(exc))
    if note:
        console.print(f"[yellow]note:[/] {note}")
    done: tuple[dict, list] = ({"iterations": []}, [])  # what the drives so far gave (on_drive)

    def on_drive(summary, logs):  # after each drive (no "updates" yet), and after its update
        nonlocal done
        done = summary, logs
        it = summary["iterations"][-1]
        if "updates" not in it:
            console.print(
                metrics_table(it["metrics"], f"{it['label']} (policy version {it['policy_version']})")
            )
            console.print(safety_line(it["safety"]))
            if it["iteration"] < config.iterations:
                console.print("  updating on this drive ...")
            return
        for u in it["updates"]:
            console.print(update_line(u))
        if not it["updates"] and it["iteration"] < config.iterations:
            console.print(f"  no update: {_no_update(it, lifelong)}")
        if it.get("road"):  # the last drive: no update, the road's verdict on the version that drove it
            console.print(f"  {road_text(it['road'])}")

    with progress_bar() as bar:
        tasks = {}

        def progress(it, f):
            if it not in tasks:
                tasks[it] = bar.add_task("initial drive" if it == 0 else f"revisit {it}", total=1.0)
            bar.update(tasks[it], completed=f)

        gen = torch.Generator().manual_seed(seed)
        try:
            evolve(pol, path, veh, lifelong, config, sim, store=store, memory=memory, demo=demo, seed=seed,
                   generator=gen, progress=progress, on_drive=on_drive)  # fmt: skip
        except StoreError as exc:  # what the loop reads back from the store before the first drive
            bar.stop()
            store.close()
            _fail(str(exc))
        except KeyboardInterrupt:
            bar.stop()
            its = done[0]["iterations"]
            if its and "updates" not in its[-1]:  # the drive was recorded, its update was running
                done[0]["interrupted"] = f"the update after the {its[-1]['label']} drive"
            else:
                done[0]["interrupted"] = "initial drive" if not its else f"revisit {len(its)}"
    summary, run_logs = done
    summary["sensor_noise"] = sensor_noise
    summary["vehicle_scale"] = dict(scale)
    summary["store"] = str(store.folder)
    summary["written"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    try:  # read once more: an operator's rollback may have landed after the last drive
        summary["incumbent_version"] = store.incumbent_version()
    except cli.user_errors():
        pass  # what the loop last read stays
    store.close()
    written: list[str] = []
    try:
        _evolve_outputs(out, summary, run_logs, path, {"lifelong": lifelong, "evolve": config}, written)
    except KeyboardInterrupt:  # while writing: say what is there; results.json is written first
        what = ", ".join(written) or "nothing"
        console.print(f"[red]interrupted[/] while writing the outputs: wrote {out}/: {what}; the store "
                      "holds every committed update")  # fmt: skip
        raise typer.Exit(130) from None
    if "interrupted" in summary:
        console.print(f"[red]interrupted[/] during {summary['interrupted']}: wrote {out}/: "
                      f"{', '.join(written)} of the drives before it; the store holds every committed "
                      "update")  # fmt: skip
        raise typer.Exit(130)
    first, last = summary["iterations"][0]["metrics"]["all"], summary["iterations"][-1]["metrics"]["all"]
    a, b = first["lateral_mean_abs"], last["lateral_mean_abs"]
    change = f" ({100 * (b / a - 1):+.1f} %)" if a > 0 else ""
    console.print(f"mean |e_lat| {a:.4g} m -> {b:.4g} m{change}; the store's incumbent is version "
                  f"{summary.get('incumbent_version')}; wrote {out}/: {', '.join(written)}")  # fmt: skip


def _no_update(it: dict, lifelong) -> str:
    """Why a drive that should have been learned from gave no update: what an update needs (`min_samples`)."""
    steps = it["safety"].get("steps", 0)
    return (f"an update needs at least min_samples = {lifelong.min_samples} samples past the feature "
            f"window; this drive gave {steps} control steps (a longer track or a lower --speed gives "
            "more)")  # fmt: skip


def _evolve_outputs(
    out: FsPath, summary: dict, run_logs: list, path, settings: dict, written: list[str] | None = None
) -> list[str]:
    """results.json, settings.toml, the drives' logs and the figures of `llpl evolve` in `out`; what was
    written, also appended to `written` as it goes (what an interrupt leaves). The small files first: a
    full disk then costs the drives' logs and figures, not the results."""
    from llpl.config import render_toml
    from llpl.data.logs import write_log
    from llpl.files import atomic_write
    from llpl.report.figures import evolve_figure, rollout_figure, save

    header = (f"The settings of `llpl {' '.join(sys.argv[1:])}`: the learning's, not the track, vehicle or\n"
              "seed; to run it again, give that command line with --config this file.")  # fmt: skip
    written = written if written is not None else []
    try:
        atomic_write(out / "results.json", json.dumps(summary, indent=2, default=str))
        atomic_write(out / "settings.toml", render_toml(settings, header))
        written.append("results.json, settings.toml")
        if not run_logs:
            return written
        for it, log in zip(summary["iterations"], run_logs, strict=True):
            write_log(log, out / f"drive_{it['iteration']}.parquet")
        written.append("drives")
        drives = {f"{it['label']} (version {it['policy_version']})": log
                  for it, log in zip(summary["iterations"], run_logs, strict=True)}  # fmt: skip
        save(rollout_figure(path, drives, f"{summary['method']} on {path.name}"), out / "drives.png")
        save(evolve_figure(summary), out / "progress.png")
        written.append("figures")
    except OSError as exc:
        done = f"; wrote {', '.join(written)}" if written else "; wrote nothing"
        _fail(f"cannot write the outputs in {out}: {exc}{done} (the store holds every committed update)")
    return written


def _open(store: FsPath, readonly: bool = False):
    from llpl.learn.store import KnowledgeStore

    try:
        return KnowledgeStore(store, readonly=readonly)
    except cli.user_errors() as exc:
        _fail(str(exc))


def _short(reasons: list[str], width: int = 60) -> str:
    """The first reason, cut to `width`, and how many more (`llpl policy show --update ID` has them all)."""
    if not reasons:
        return ""
    first = reasons[0] if len(reasons[0]) <= width else reasons[0][: width - 1] + "…"
    return first + (f" (+{len(reasons) - 1} more)" if len(reasons) > 1 else "")


def _when(created: float) -> str:
    """A store's timestamp (seconds since the epoch) as local date and time."""
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(created))


def _cell(value) -> str:
    return "–" if value is None else str(value)


@policy_app.command("list")
def policy_list(store: FsPath = typer.Argument(..., help="knowledge store folder")):
    """Every version of the lineage and every update with its gate decision."""
    st = _open(store, readonly=True)
    try:
        versions, updates = st.versions(), st.updates()
    except cli.user_errors() as exc:
        _fail(str(exc))
    table = Table(title=f"versions in {store}")
    for col in ("id", "parent", "status", "created", "trained by", "sha256"):
        table.add_column(col)
    for v in versions:
        created = _when(v["created"])
        how = v["meta"].get("update")  # agem | rehearsal (versions before it was recorded: none)
        trained = str(v["meta"].get("trained_by", "")) + (f" ({how})" if how else "")
        table.add_row(str(v["id"]), _cell(v["parent"]), v["status"], created, trained, v["sha256"][:12])
    console.print(table)
    table = Table(title="updates (llpl policy show STORE --update ID: one in full)")
    for col in ("id", "decision", "version", "screened", "kept", "memory", "training [s]", "reasons"):
        table.add_column(col)
    for u in updates:
        t = u["update_time"]
        rollback = [u["record"]["reason"]] if u["record"].get("reason") else []
        cells = (u["version"], u["screened"], u["kept"], u["memory_size"])
        time_s = "–" if t is None else f"{t:.2f}"
        table.add_row(
            str(u["id"]), u["decision"], *map(_cell, cells), time_s, _short(u["reasons"] or rollback)
        )
    console.print(table)
    st.close()


@policy_app.command("show")
def policy_show(
    store: FsPath = typer.Argument(..., help="knowledge store folder"),
    version: int = typer.Option(None, min=1, max=ID_MAX, help="version id (default: the incumbent)"),
    update: int = typer.Option(
        None, min=1, max=ID_MAX, help="an update id of `llpl policy list`: its whole record instead"
    ),
):
    """Settings, normaliser, metadata, metrics (what its gate or training measured, and the road's verdict)
    and memory size of one version, or one update's whole record."""
    from llpl.policy.mlp import Policy

    if update is not None and version is not None:
        _fail("give --version (a policy version) or --update (an update's record), not both")
    st = _open(store, readonly=True)
    if update is not None:
        try:
            rows = [u for u in st.updates() if u["id"] == update]
        except cli.user_errors() as exc:  # StoreError: a damaged record, named
            _fail(str(exc))
        finally:
            st.close()
        if not rows:
            _fail(f"{store}: no update {update} (llpl policy list shows the ids)")
        row = rows[0]
        row["created"] = _when(row["created"])
        console.print_json(json.dumps(row, default=str))
        return
    try:
        if version is None:
            version, data, meta = st.incumbent()
        else:
            data, meta = st.load_version(version)
        pol = Policy.from_bytes(data, f"{store} version {version}")
        mem = st.memory(version)
        row = next(v for v in st.versions() if v["id"] == version)
    except cli.user_errors() as exc:
        _fail(str(exc))
    n = pol.normaliser
    info = {
        "version": version,
        "status": row["status"],
        "parent": row["parent"],
        "created": _when(row["created"]),
        "settings": pol.settings(),
        "normaliser": {k: getattr(n, k).round(6).tolist() for k in ("mean", "std", "lo", "hi")},
        "coverage_cells": None if n.cells is None else len(n.cells),  # learned cells (llpl.policy.safety)
        "memory_samples": len(mem),
        "meta": {**pol.meta, **meta},  # the file's own and what the store recorded with it
        "metrics": row["metrics"],
    }
    console.print_json(json.dumps(info, default=str))
    st.close()


@policy_app.command("rollback")
def policy_rollback(
    store: FsPath = typer.Argument(..., help="knowledge store folder"),
    version: int = typer.Option(..., min=1, max=ID_MAX, help="the version to make incumbent again"),
    reason: str = typer.Option("", help="recorded in the history"),
):
    """Make an earlier version (and the memory it had) the incumbent again."""
    st = _open(store)
    try:
        st.rollback(version, reason)
    except cli.user_errors() as exc:
        _fail(str(exc))
    console.print(f"version {version} is the incumbent of {store}")
    st.close()


@policy_app.command("export")
def policy_export(
    store: FsPath = typer.Argument(..., help="knowledge store folder"),
    out: FsPath = typer.Option(..., help="policy file to write"),
    version: int = typer.Option(None, min=1, max=ID_MAX, help="version id (default: the incumbent)"),
):
    """Write one version as a standalone policy file (safetensors)."""
    cli.output_file(out)
    from llpl.files import atomic_write
    from llpl.policy.mlp import Policy

    st = _open(store, readonly=True)
    try:
        if version is None:
            version, _, _ = st.incumbent()
        if FsPath(out).is_dir():
            raise ValueError(f"export destination {out} is a folder; give a file name")
        data, _ = st.load_version(version)  # its sha256 checked
        pol = Policy.from_bytes(data, f"{st.path} (version {version})")
        pol.meta["version"] = version  # the file says which version of the lineage it is
        atomic_write(out, pol.to_bytes())
    except cli.user_errors() as exc:
        _fail(str(exc))
    console.print(f"wrote version {version} to {out}")
    st.close()
