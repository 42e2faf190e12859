"""`llpl reproduce` (the main job: every experiment of the paper's sec. IV and the report), `llpl report DIR`
(rebuild the report from DIR/results.json) and `llpl sweep` (a grid on Ray)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path as FsPath

import typer
from rich.markup import escape

from llpl import cli
from llpl.cli import ModelName, VehicleName, _csv_list, _fail, app, console, progress_bar


def _speeds(text: str, what: str) -> tuple[float, ...]:
    """Comma-separated speeds [m/s] of the option --`what`, each finite and > 0."""
    try:
        speeds = tuple(float(v) for v in _csv_list(text, what))
    except ValueError:
        _fail(f"--{what} must be comma-separated speeds in m/s, got {text!r}")
    if not all(math.isfinite(v) and v > 0 for v in speeds):
        _fail(f"--{what} must be finite and > 0 [m/s], got {text!r}")
    return speeds


def _minutes(demo_minutes: float | None) -> float | None:
    """--demo-minutes as given (None: not given), refused unless finite and > 0."""
    if demo_minutes is not None and not (math.isfinite(demo_minutes) and demo_minutes > 0):
        _fail(f"--demo-minutes must be finite and > 0 [min], got {demo_minutes}")
    return demo_minutes


def _setup(vehicle: str, model: str, demo_minutes: float | None, demo_speeds: str | None = None):
    """The experiments' `Setup` from the options; `demo_minutes` None keeps its default."""
    from dataclasses import replace

    from llpl.experiments.common import Setup

    setup = Setup(vehicle=vehicle, model=model)
    if _minutes(demo_minutes) is not None:
        setup = replace(setup, demo_minutes=demo_minutes)
    if demo_speeds:
        setup = replace(setup, demo_speeds=_speeds(demo_speeds, "demo-speeds"))
    return setup


@app.command()
def reproduce(
    out: FsPath = typer.Option(
        FsPath("results"), help="output folder (results.json, report.html, report.md)"
    ),
    quick: bool = typer.Option(
        False, help="one seed, a 3-minute demonstration, shortened sections (a few minutes)"
    ),
    full: bool = typer.Option(
        False,
        help="the paper's scale where the default is cut (36 min field logs and 10 updates, the whole of S4 "
        "driven 20 times, 100 actor-critic iterations); about 40 min on 2 cores",
    ),
    seeds: int = typer.Option(None, help="number of seeds (default 3, quick 1)"),
    only: list[str] = typer.Option(
        None,
        help="experiments, comma-separated or repeated (dlc_revisits, dlc_gap, robustness, six_epochs, "
        "six_gap, curved_road, fixed_scenario, field_logs)",
    ),
    vehicle: VehicleName = typer.Option(VehicleName.bmw_320i, help="CommonRoad parameter set"),
    model: ModelName = typer.Option(ModelName.mb, help="the plant"),
    track: str = typer.Option(
        None, help="CSV track for experiments 1-2 and robustness instead of the double lane change"
    ),
    road: str = typer.Option(
        None, help="CSV track with sections for experiments 3-4 instead of the curved road"
    ),
    demo_minutes: float = typer.Option(
        None, help="length of the synthetic demonstration [min] (default 10, quick 3), at every scale"
    ),
    demo_speeds: str = typer.Option(
        None,
        help="cruise speeds of the synthetic demonstration, comma-separated [m/s] (default 5,10,15,20; "
        "dlc_gap and six_gap always use 15,20)",
    ),
    other_speeds: str = typer.Option(
        None,
        help="speeds [m/s] at which dlc_revisits and dlc_gap also drive the initial and the final policy "
        "after the revisits, comma-separated (default 8,10,15; none: no such drives)",
    ),
    update: str = typer.Option(
        None,
        help="how the lifelong updates train a candidate: rehearsal (default: eq. 8 on the memory plus the "
        "new data), agem (the paper's) or best (both; the gate keeps the better); the paper's baselines "
        "always run A-GEM",
    ),
    gate: bool = typer.Option(
        True,
        help="the update gate; --no-gate runs every lineage as the paper's Algorithm 1 (A-GEM, no gate; "
        "with --update: that update, ungated)",
    ),
    road_check: bool = typer.Option(
        None,
        "--road-check/--no-road-check",
        help="the road's verdict in the gated lineages: a version that drives its stretch worse than the "
        "version it replaced is rolled back (default: LifelongConfig's)",
    ),
    resume: bool = typer.Option(
        False,
        help="take each experiment an earlier run into OUT finished with the same settings, seeds and code "
        "from there instead of running it again (after an interruption); the report names them",
    ),
    drive_vehicle: VehicleName = typer.Option(
        None,
        help="dlc_revisits and dlc_gap drive this vehicle instead of the demonstration's (--vehicle): the "
        "policies learned on one vehicle, their updates on another",
    ),
    drive_scale: str = typer.Option(
        None,
        help="for --drive-vehicle (or the demonstration's vehicle): " + cli.VEHICLE_SCALE_HELP,
    ),
):
    """The main job: every experiment of the paper's section IV, measured; writes OUT/report.html and .md."""
    cli.output_folder(out)
    from llpl.experiments import EXPERIMENTS
    from llpl.experiments import reproduce as run

    if quick and full:
        _fail("--quick and --full exclude each other")
    scale = "quick" if quick else "full" if full else "default"
    n = seeds if seeds is not None else (1 if quick else 3)
    if n < 1:
        _fail("--seeds must be >= 1")
    from llpl.learn.lifelong import UPDATES

    if update is not None and update not in UPDATES:
        _fail(f"--update must be one of {', '.join(UPDATES)}, got {update!r}")
    if update == "best" and not gate:
        _fail("--update best needs the gate: the gate chooses the candidate")
    away = None
    if other_speeds is not None:
        away = () if other_speeds.strip().lower() == "none" else _speeds(other_speeds, "other-speeds")
    names = _csv_list(only, "only") if only else None
    bad = [x for x in names or () if x not in EXPERIMENTS]
    if bad:
        _fail(f"unknown experiment(s) {', '.join(bad)}; choose from {', '.join(EXPERIMENTS)}")
    for f in (track, road):
        if f and not FsPath(f).exists():
            _fail(f"no such track file: {f}")
    setup, minutes = _setup(vehicle.value, model.value, None, demo_speeds), _minutes(demo_minutes)
    t0 = time.perf_counter()
    with progress_bar() as bar:
        tasks = {}

        def progress(name):
            tasks[name] = bar.add_task(name, total=1.0)
            return lambda f: bar.update(tasks[name], completed=f)

        try:
            doc = run(
                out,
                scale,
                tuple(range(n)),
                names,
                setup,
                track,
                road,
                progress,
                command=" ".join(["llpl", *sys.argv[1:]]),
                update=update,
                gate=gate,
                other_speeds=away,
                road_check=road_check,
                resume=resume,
                drive_vehicle=drive_vehicle and drive_vehicle.value,
                drive_scale=cli.factor_pairs(drive_scale, "drive-scale"),
                demo_minutes=minutes,
            )
        except (ValueError, FileNotFoundError) as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            bar.stop()
            saved = sorted(p.parent.name for p in out.glob("*/run.json"))
            kept = f"the finished ones are in {out}/ ({', '.join(saved)})" if saved else "none finished"
            console.print(f"[red]interrupted[/]: {kept}; the same command with --resume goes on from there")
            raise typer.Exit(130) from None
    if doc["meta"]["resumed"]:
        console.print(f"taken from the earlier run into {out}/: {', '.join(doc['meta']['resumed'])}")
    _print_headline(doc)
    console.print(
        f"experiments {doc['meta']['wall_seconds']:.0f} s (the report's wall time), "
        f"{time.perf_counter() - t0:.0f} s with set-up and report; wrote {out}/report.html, {out}/report.md, "
        f"{out}/results.json"
    )


def _print_headline(doc: dict) -> None:
    from rich.table import Table

    from llpl.report.tables import headline

    t = headline(doc.get("comparison", []))
    table = Table(title=t["title"])
    for c in t["columns"][:5]:
        table.add_column(c)
    for row in t["rows"]:
        table.add_row(*row[:5])
    console.print(table)


@app.command()
def report(folder: FsPath = typer.Argument(..., help="a results folder written by reproduce or sweep")):
    """Rebuild report.html and report.md from FOLDER/results.json (the paper-versus-us verdicts are
    recomputed from the results by the current code)."""
    from llpl.experiments import paper
    from llpl.files import load_json
    from llpl.report.html import build_report

    try:
        if not (folder / "results.json").exists():
            _fail(
                f"{folder / 'results.json'}: no results to build a report from (run `llpl reproduce` first)"
            )
        doc = load_json(folder / "results.json")
        # a reproduce run's verdicts (a sweep's document has none to recompute: its comparison is empty);
        # fields of another type are build_report's to refuse (`check_doc`)
        d = doc if isinstance(doc, dict) else {}
        claims, meta = d.get("comparison"), d.get("meta") if isinstance(d.get("meta"), dict) else {}
        if isinstance(claims, list) and claims and isinstance(d.get("results"), dict):
            machine = meta.get("versions") if isinstance(meta.get("versions"), dict) else None
            try:
                doc["comparison"] = paper.compare(doc["results"], machine)
            except (KeyError, IndexError, TypeError, AttributeError) as exc:
                raise ValueError(
                    f"{folder / 'results.json'}: cannot judge the paper's claims from it "
                    f"({type(exc).__name__}: {exc}); was it edited, or written by another version? "
                    "`llpl reproduce` writes it whole"
                ) from exc
        problems: list[str] = []
        html_fn, md_fn = build_report(folder, doc, problems)
    except (ValueError, FileNotFoundError) as exc:
        _fail(str(exc))
    for p in problems:
        console.print(f"[yellow]note:[/] {escape(p)}")
    console.print(f"wrote {html_fn} and {md_fn}")


@app.command()
def sweep(
    methods: str = typer.Option("llpl,lll", help="comma-separated: llpl, lll, il"),
    seeds: int = typer.Option(3, help="number of seeds"),
    vehicles: str = typer.Option("bmw_320i", help="comma-separated CommonRoad parameter sets"),
    tracks: str = typer.Option("dlc", help="comma-separated: dlc, curved-road or CSV files"),
    iterations: int = typer.Option(2, help="updates (revisits) after the first drive (0: the first alone)"),
    speed: float = typer.Option(None, help="constant speed [m/s]"),
    model: ModelName = typer.Option(ModelName.mb),
    demo_minutes: float = typer.Option(None, help="length of the synthetic demonstration [min]"),
    address: str = typer.Option(None, help="Ray cluster address (default: a local cluster on this machine)"),
    local: bool = typer.Option(False, help="run in this process without Ray"),
    out: FsPath = typer.Option(FsPath("results-sweep"), help="output folder"),
):
    """A grid of methods x seeds x vehicles x tracks on Ray; results in the report format."""
    cli.output_folder(out)
    from llpl.experiments import sweep as sw
    from llpl.experiments.common import save_result, versions
    from llpl.files import save_json, to_jsonable
    from llpl.report.html import build_report
    from llpl.vehicle.params import VEHICLES

    ms = _csv_list(methods, "methods")
    bad = [m for m in ms if m not in ("llpl", "lll", "il")]
    vs = _csv_list(vehicles, "vehicles")
    bad += [v for v in vs if v not in VEHICLES]
    ts = _csv_list(tracks, "tracks")
    bad += [t for t in ts if t not in ("dlc", "curved-road") and not FsPath(t).exists()]
    if bad:
        _fail(f"unknown method, vehicle or track file: {', '.join(bad)}")
    if seeds < 1 or iterations < 0:
        _fail(f"--seeds must be >= 1 and --iterations >= 0, got {seeds} and {iterations}")
    from llpl.track.path import MAX_SPEED

    if speed is not None and not 0.0 < speed < MAX_SPEED:  # (NaN too) checked here, not in every cell on Ray
        _fail(f"--speed must be in (0, {MAX_SPEED:g}) m/s, got {speed}")
    if local and address is not None:
        _fail("--address names a Ray cluster; --local runs without Ray: give one of them")
    try:
        config = sw.SweepConfig(
            setup=_setup(vs[0], model.value, demo_minutes),
            methods=ms,
            seeds=tuple(range(seeds)),
            vehicles=vs,
            tracks=ts,
            iterations=iterations,
            speed=speed,
        )
    except ValueError as exc:
        _fail(str(exc))
    if not local:
        try:
            sw.ray_module()
        except RuntimeError as exc:
            _fail(f"{exc}; or run it in this process with --local")
    if (out / "results.json").exists():
        console.print(f"[yellow]note:[/] {out}/ holds an earlier run's results; this sweep replaces them")
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    with progress_bar() as bar:
        task = bar.add_task(f"sweep: {len(config.cells())} cells", total=1.0)
        try:
            result = sw.run(
                config,
                out / "cache",
                address,
                "local" if local else "ray",
                lambda f: bar.update(task, completed=f),
            )
        except (RuntimeError, ValueError, FileNotFoundError) as exc:
            _fail(str(exc))
    save_result("sweep", config, result, out)
    doc = {
        "meta": {
            "title": "llpl sweep",
            "command": " ".join(["llpl", *sys.argv[1:]]),
            "seeds": list(config.seeds),
            "started": started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "wall_seconds": time.perf_counter() - t0,
            "versions": versions(),
        },
        "configs": {"sweep": to_jsonable(config)},
        "results": {"sweep": result},
        "comparison": [],
    }
    save_json(doc, out / "results.json")
    html_fn, _ = build_report(out, doc)
    console.print(f"{len(result['rows'])} cells in {time.perf_counter() - t0:.0f} s; wrote {html_fn}")
