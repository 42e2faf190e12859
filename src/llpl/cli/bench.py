"""`llpl bench`: performance figures as ratios measured side by side in one run (`llpl.bench`)."""

from __future__ import annotations

from pathlib import Path as FsPath

import typer
from rich.table import Table

from llpl import cli
from llpl.cli import _csv_list, _fail, app, console


@app.command()
def bench(
    quick: bool = typer.Option(False, help="fewer repeats, a shorter demonstration, smaller sizes"),
    json_out: FsPath = typer.Option(None, "--json", help="also write the results to this JSON file"),
    out: FsPath = typer.Option(FsPath("results/bench"), help="folder for bench.json and the plots"),
    part: list[str] = typer.Option(None, help="run only these parts, comma-separated or repeated"),
    full_job: bool = typer.Option(False, "--full-job", help="also time the full default `llpl reproduce`"),
):
    """Measure control-step, update, plant and knowledge-evaluation costs; print figures and ratios."""
    cli.output_folder(out)
    if json_out is not None:
        cli.output_file(json_out, "--json")
    from llpl.bench import PARTS, BenchConfig, run_bench
    from llpl.files import save_json
    from llpl.report.figures import bench_scaling_figure, save

    part = list(_csv_list(part, "part")) if part else None
    unknown = [p for p in part or [] if p not in [*PARTS, "whole_job"]]
    if unknown:
        _fail(f"unknown part(s) {', '.join(unknown)}; choose from {', '.join([*PARTS, 'whole_job'])}")
    config = BenchConfig.make(quick, full_job)
    with console.status("benchmarking") as status:
        results = run_bench(config, out, part, lambda n, k, total: status.update(f"[{k + 1}/{total}] {n}"))
    if json_out:
        save_json(results, json_out)
    if "knowledge_scaling" in results:
        save(bench_scaling_figure(results["knowledge_scaling"]), out / "knowledge_scaling.png")
    console.print(bench_table(results))


def bench_table(r: dict) -> Table:
    t = Table(title="llpl bench (medians of interleaved repeats; IL retraining and whole job: one run each)")
    for col in ("figure", "value", "target"):
        t.add_column(col, justify="right" if col != "figure" else "left")

    def row(name, value, target=""):
        t.add_row(name, value, target)

    if "control_step" in r:
        c = r["control_step"]
        us = c["us_per_step"]
        row("policy step (features+MLP+safety)", f"{us['llpl_policy']:.1f} µs", "< 20 µs")
        if "llpl_policy_range_only" in us:
            row("  with the coverage lookup / the range only", f"{c['ratio_coverage_over_range_only']:.2f}x")
        row("MPC step (OSQP)", f"{us['mpc']:.1f} µs")
        row("Stanley step", f"{us['stanley']:.1f} µs")
        row("MPC / policy", f"{c['ratio_mpc_over_policy']:.1f}x", ">= 20x")
    if "update" in r:
        u = r["update"]
        seconds = u["incremental_seconds"]
        row(f"LLPL update on {seconds:.0f} s of data ({u['update']})", f"{u['llpl_update_s']:.2f} s", "< 1 s")
        row("  the same by A-GEM (--update agem, the paper's)", f"{u['agem_update_s']:.2f} s", "< 1 s")
        for size, took in u.get("rehearsal_update_s_by_memory", {}).items():
            if int(size) != u.get("memory_samples"):
                row(f"  rehearsal with a memory of {int(size):,}", f"{took:.2f} s")
        if "best_update_s" in u:
            row("  both, the gate keeping one (--update best)", f"{u['best_update_s']:.2f} s")
        reached = "" if u["il_reached_llpl_loss"] else " (never reached the LLPL loss)"
        row("IL retraining to the same loss (one run)" + reached, f"{u['il_retrain_s']:.1f} s")
        # IL's whole training without reaching the loss: reaching it takes longer, so the ratio is a bound
        bound = "" if u["il_reached_llpl_loss"] else ">= "
        row("IL / LLPL", f"{bound}{u['ratio_il_over_llpl']:.0f}x", ">= 100x")
    if "plant" in r:
        p = r["plant"]
        rtf = p["real_time_factor"]
        row("MB plant, compiled", f"{rtf['plant_compiled']:.0f}x real time")
        row("MB plant, CommonRoad Python", f"{rtf['plant_python']:.1f}x real time")
        row("compiled / Python", f"{p['ratio_python_over_compiled']:.0f}x")
        row("whole loop with Stanley (MB)", f"{rtf['loop_stanley']:.0f}x real time", ">= 300x")
    if "knowledge_scaling" in r:
        k = r["knowledge_scaling"]
        for item in k["rows"]:
            brute = f"{item['brute_s'] * 1e3:.0f} ms" if item["brute_s"] is not None else "-"
            row(f"screen n={item['n']:,} tree / brute", f"{item['tree_s'] * 1e3:.1f} ms / {brute}")
        sl = k["loglog_slope"]
        row("log-log slope tree / brute", f"{sl['tree']:.2f} / {sl['brute']:.2f}")
    if "whole_job" in r:
        for name, w in r["whole_job"].items():
            label = {"reproduce_quick": "reproduce --quick", "reproduce_default": "reproduce"}.get(name, name)
            row(f"llpl {label}", f"{w['wall_s']:.0f} s (exit {w['exit_code']})")
    return t
