"""`llpl check [--quick]`: the reliability and security figures, each printed as a table and
written as JSON under --out (default results/check).

Sections: malformed-log corpus, kill -9 crash consistency (+ full disk and read-only), gate fault injection,
safety-filter properties, checkpoints and configs, soak, determinism. Exit status 1 when any figure that must
hold (0 crashes, 0 hangs, 0 committed samples lost, every fault rejected, ...) does not.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path as FsPath

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from llpl import cli
from llpl.cli import _csv_list, _fail, app, console
from llpl.files import atomic_write

SECTIONS = ("corpus", "crash", "faults", "safety", "checkpoints", "soak", "determinism")


def _save(obj, fn: FsPath) -> None:
    atomic_write(fn, json.dumps(obj, indent=1, default=str))


def _table(title: str, columns: list[str], rows: list[list], ok: bool) -> Table:
    t = Table(title=f"{title}  [{'green]PASS' if ok else 'red]FAIL'}[/]", title_justify="left")
    for i, c in enumerate(columns):
        t.add_column(escape(c), justify="left" if i == 0 else "right")
    for r in rows:
        t.add_row(*[escape(str(x)) for x in r])  # units like [s] are text, not rich markup
    return t


def _ms(x):
    return "-" if x is None else f"{x:.3f}"


# ------------------------------------------------------------------------------------------- sections
def check_corpus(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.corpus import run_corpus

    r = run_corpus(work / "corpus", every=4 if quick else 1)
    ok = (
        r["crashes"] == 0 and r["hangs"] == 0 and r["accepted_silently"] == 0 and r["rejected_unclearly"] == 0
    )
    rows = [
        ["inputs generated", r["generated"]],
        ["inputs tried", r["tried"]],
        ["rejected clearly (file, field, row)", r["rejected_clearly"]],
        ["repaired or reported explicitly", r["repaired_or_reported"]],
        ["rejected without file/field/row", r["rejected_unclearly"]],
        ["accepted silently", r["accepted_silently"]],
        ["crashes (must be 0)", r["crashes"]],
        ["hangs (must be 0)", r["hangs"]],
        ["per-file time limit [s] / slowest [s]", f"{r['timeout_s']:g} / {r['slowest_s']:.2f}"],
    ]
    for k, v in r["by_kind"].items():
        rows.append([f"  {k}", ", ".join(f"{a} {b}" for a, b in sorted(v.items()))])
    tables = [
        _table("1. Malformed-log corpus (Parquet logs, ROS 2 and ROS 1 bags)", ["figure", "value"], rows, ok)
    ]
    if r["failures"]:
        tables.append(
            _table(
                "   corpus failures",
                ["case", "result", "message"],
                [[f["case"], f["result"], f["message"][:90]] for f in r["failures"][:20]],
                False,
            )
        )
    return r, tables, ok


def check_crash(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.crash import CrashConfig, fault_cases, run_crash

    r = run_crash(work / "crash", CrashConfig(trials=12 if quick else 120))
    faults = fault_cases(work / "crash-faults")
    r["disk_and_permissions"] = faults
    ok = (
        r["stores_open"] == r["trials"]
        and r["killed_by_sigkill"] == r["trials"]  # a child that ended on its own tested no kill
        and r["committed_samples_lost"] == 0
        and r["versions_fail_to_load"] == 0
        and r["committed_versions_missing"] == 0
        and r["rejections_missing"] == 0
        and r["policy_files_fail_to_load"] == 0
        and r["stalled_children"] == 0
    )
    rows = [
        [
            "all",
            r["trials"],
            r["killed_by_sigkill"],
            r["stores_open"],
            r["incumbent_loads"],
            r["committed_samples_lost"],
            r["committed_versions_missing"],
            r["versions_fail_to_load"],
        ]
    ]
    for m, v in r["per_mode"].items():
        rows.append(
            [
                f"  {m}",
                v["trials"],
                "",
                v["stores_open"],
                v["incumbent_loads"],
                v["committed_samples_lost"],
                v["committed_versions_missing"],
                v["versions_fail_to_load"],
            ]
        )
    cols = [
        "writer killed",
        "trials",
        "SIGKILLed",
        "stores open",
        "incumbent loads",
        "committed samples lost",
        "committed versions missing",
        "versions failing to load",
    ]
    t1 = _table("2. Crash consistency under kill -9", cols, rows, ok)
    fok = all(f["clear_error"] and f["incumbent_identical"] for f in faults)
    t2 = _table(
        "   full disk and read-only",
        ["case", "simulated by", "clear error", "incumbent byte-identical"],
        [[f["case"], f["how"], f["clear_error"], f["incumbent_identical"]] for f in faults],
        fok,
    )
    return r, [t1, t2], ok and fok


def check_faults(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.faults import FaultConfig, run_faults

    r = run_faults(FaultConfig(seeds=5 if quick else 20), base=work)
    rows, ok = [], True
    for case, v in r["cases"].items():
        if v["expect"] == "reject":
            good = v["rejected"] == v["trials"] and v["incumbent_identical"] == v["trials"]
        elif case == "better":
            good = v["accepted"] >= 0.95 * v["trials"]
        else:
            good = True  # the real A-GEM update: informational
        ok = ok and good
        rows.append(
            [
                case,
                v["expect"],
                v["trials"],
                v["rejected"],
                v["accepted"],
                v["incumbent_identical"] if v["expect"] == "reject" else "-",
                f"{v['median_heldout_mse_ratio']:.3f}",
                "ok" if good else "FAIL",
            ]
        )
    cols = [
        "candidate",
        "expected",
        "trials",
        "rejected",
        "accepted",
        "incumbent byte-identical",
        "held-out MSE ratio (median)",
        "",
    ]
    return r, [_table("3. Gate fault injection (through Updater.update and the store)", cols, rows, ok)], ok


def check_safety(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.properties import run_safety_properties

    r = run_safety_properties(max_examples=1000 if quick else None)
    rows = [
        [name, v["kind"], v["examples"], v["passed"], f"{v['seconds']:.1f}"] for name, v in r["tests"].items()
    ]
    if r.get("error"):  # not run at all: say why
        rows = [[r["error"], "-", 0, False, "-"]]
    ok = bool(r["tests"]) and all(v["passed"] and v["examples"] > 0 for v in r["tests"].values())
    ran = sorted({v["examples"] for v in r["tests"].values() if v["kind"] == "property"}) or [0]
    each = f"{ran[0]:,}" if len(ran) == 1 else f"{ran[0]:,}-{ran[-1]:,}"
    title = f"4. Safety-filter properties (tests/test_safety.py, hypothesis: {each} examples run each)"
    return r, [_table(title, ["test", "kind", "examples run", "passed", "seconds"], rows, ok)], ok


def check_checkpoints(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.checkpoints import run_checkpoints, run_config_checks

    r = run_checkpoints(work / "checkpoints")
    # refused by every loader, with an error that names the file ("clear"), and no code ran
    ok = all(c["refused"] == c["loaders"] == c["clear"] and not c["code_ran"] for c in r["cases"])
    ok = (
        ok
        and all(
            c["payload_executes_under_pickle"]
            for c in r["cases"]
            if c["payload_executes_under_pickle"] is not None
        )
        and not r["pickle_loaders_in_source"]
    )
    rows = [
        [
            c["case"],
            f"{c['refused']}/{c['loaders']}",
            f"{c['clear']}/{c['loaders']}",
            "-" if c["payload_executes_under_pickle"] is None else c["payload_executes_under_pickle"],
            c["code_ran"],
        ]
        for c in r["cases"]
    ]
    rows.append(["pickle-capable loaders in src/llpl", len(r["pickle_loaders_in_source"]), "", "", ""])
    cols = ["hostile policy file", "refused", "names the file", "runs code under pickle", "code ran in llpl"]
    t1 = _table("5. Checkpoints: safetensors + JSON only", cols, rows, ok)
    cfg = run_config_checks(work / "configs")
    r["configs"] = cfg
    cok = all(c["ok"] for c in cfg)
    t2 = _table(
        "   configs (llpl.config) and paths",
        ["case", "handled", "message"],
        [[c["case"], c["ok"], c["message"][:80]] for c in cfg],
        cok,
    )
    return r, [t1, t2], ok and cok


def check_soak(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.soak import SoakConfig, run_soak

    config = SoakConfig(sim_seconds=300.0) if quick else SoakConfig()
    r = run_soak(config, cache=work.parent / "cache")
    # must hold: the session completes, updates ran in the background and finished, the memory stays within
    # a few times its initial size; the timing figures are reported against the 10 ms period
    mem_ok = r["memory_size_max"] <= 10 * max(r["memory_size_initial"], 1)
    # and every sensor dropout was held by the safety filter, none failed an update
    dropouts_ok = r["updates_failed"] == 0 and r["sensor_dropouts_held"] == r["sensor_dropouts"]
    ok = (r["control_steps"] == int(round(config.sim_seconds / 0.01)) and r["updates_finished"] >= 1
          and mem_ok and dropouts_ok)  # fmt: skip
    rows = [
        ["simulated driving [s] / control steps", f"{r['simulated_seconds']:.0f} / {r['control_steps']}"],
        ["laps started / lost (|e_lat| > 8 m)", f"{r['laps']} / {r['laps_lost']}"],
        [
            "updates due every [s] / started / accepted / rejected",
            f"{config.t_update:g} / {r['updates_started']} / {r['updates_accepted']} / "
            f"{r['updates_rejected']}",
        ],
        ["longest update [s wall]", f"{r['update_seconds_max']:.1f}"],
        [
            "sensor dropouts (NaN yaw rate) / held by the safety filter / left out by updates / failed",
            f"{r['sensor_dropouts']} / {r['sensor_dropouts_held']} / {r['dropout_steps_left_out']} / "
            f"{r['updates_failed']}",
        ],
    ]
    for label, key in (
        ("step while an update runs", "step_while_updating"),
        ("step, no update", "step_idle"),
        ("step that starts an update", "step_starting_update"),
    ):
        v = r[key]
        rows.append(
            [
                f"{label}: worst / p99.9 / median [ms] (n, > 10 ms)",
                f"{_ms(v['max_ms'])} / {_ms(v['p999_ms'])} / {_ms(v['median_ms'])} "
                f"({v['n']}, {v['over_period']})",
            ]
        )
    rows += [
        [
            "memory size: initial / max / final [samples]",
            f"{r['memory_size_initial']} / {r['memory_size_max']} / {r['memory_size_final']}",
        ],
        [
            "VmRSS: start / after 1st update / end / max [MiB]",
            " / ".join(
                f"{r[k] / 1024:.0f}"
                for k in ("rss_kib_start", "rss_kib_after_first_update", "rss_kib_end", "rss_kib_max")
            ),
        ],
        ["pace [simulated s per wall s] / wall [s]", f"{config.pace:g} / {r['drive_wall_seconds']:.0f}"],
    ]
    minutes = config.sim_seconds / 60
    title = f"6. Soak: background-updating lifelong controller, {minutes:.0f} min on {config.track}"
    return r, [_table(title, ["figure", "value"], rows, ok)], ok


def check_determinism(quick: bool, work: FsPath) -> tuple[dict, list[Table], bool]:
    from llpl.reliability.determinism import run_determinism

    r = run_determinism(quick=quick)
    ok = all(c["same_seed_identical"] and c["other_seed_differs"] for c in r["cases"])
    rows = [
        [c["what"], c["same_seed_identical"], c["other_seed_differs"], c["bytes"], c["sha256"]]
        for c in r["cases"]
    ]
    cols = ["run", "same seed: byte-identical", "other seed: differs", "bytes", "sha256 (first 16)"]
    return r, [_table("7. Determinism", cols, rows, ok)], ok


CHECKS = {
    "corpus": check_corpus,
    "crash": check_crash,
    "faults": check_faults,
    "safety": check_safety,
    "checkpoints": check_checkpoints,
    "soak": check_soak,
    "determinism": check_determinism,
}


@app.command()
def check(
    quick: bool = typer.Option(
        False,
        "--quick",
        help="shorter runs: corpus subset, 12 kills, 5 seeds, a soak of 5 simulated minutes (1.5-3.5 min)",
    ),
    out: FsPath = typer.Option(FsPath("results/check"), help="folder for the JSON figures"),
    only: list[str] = typer.Option(
        None, "--only", help=f"run only these sections, comma-separated or repeated ({', '.join(SECTIONS)})"
    ),
):
    """Reliability and security figures: malformed logs, kill -9, gate faults, safety filter, checkpoints,
    soak, determinism; exit status 1 when one misses its bound."""
    cli.output_folder(out)
    import torch

    torch.set_num_threads(1)
    chosen = list(_csv_list(only, "only") if only else SECTIONS)
    bad = [s for s in chosen if s not in CHECKS]
    if bad:
        _fail(f"unknown section(s) {', '.join(bad)}; choose from {', '.join(SECTIONS)}")
    # the tables have up to 8 columns: when printing to a file or pipe (80 columns by default) use 132
    wide = console if console.is_terminal else Console(width=132)
    summary = {"quick": quick, "sections": {}}
    all_ok = True
    with tempfile.TemporaryDirectory(prefix="llpl-check-") as tmp:
        for name in chosen:
            t0 = time.perf_counter()
            with console.status(f"llpl check: {name}"):
                result, tables, ok = CHECKS[name](
                    quick, FsPath(tmp) / name if name != "soak" else out / "work"
                )
            seconds = time.perf_counter() - t0
            for t in tables:
                wide.print(t)
            console.print(f"[dim]{name}: {seconds:.0f} s, figures in {out / (name + '.json')}[/dim]\n")
            _save({"ok": ok, "quick": quick, "seconds": seconds, **result}, out / f"{name}.json")
            summary["sections"][name] = {"ok": ok, "seconds": seconds}
            all_ok = all_ok and ok
    summary["ok"] = all_ok
    _save(summary, out / "summary.json")
    console.print(
        ("[green]all checks pass" if all_ok else "[red]some checks FAIL") + f"[/] ({out}/summary.json)"
    )
    if not all_ok:
        raise typer.Exit(1)
