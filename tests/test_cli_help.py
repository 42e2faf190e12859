"""The command line's help shows what its texts say: units and section names in square brackets ("[m/s]",
"[lifelong]") are not taken for markup and dropped, and an error message keeps them too."""

import re

import typer
from typer.testing import CliRunner

from llpl.cli import _fail, app, err_console


def commands(group, prefix=()):
    """(argv prefix, command) of every leaf command."""
    if hasattr(group, "commands"):  # a group
        for name, cmd in group.commands.items():
            yield from commands(cmd, (*prefix, name))
    else:
        yield prefix, group


def test_every_bracketed_unit_of_an_option_help_is_shown():
    root = typer.main.get_command(app)
    runner = CliRunner()
    checked = 0
    for argv, cmd in commands(root):
        wanted = [t for p in cmd.params for t in re.findall(r"\[[^\]]+\]", getattr(p, "help", None) or "")]
        if not wanted:
            continue
        r = runner.invoke(app, [*argv, "--help"], terminal_width=250, env={"COLUMNS": "250"})
        assert r.exit_code == 0, (argv, r.output)
        shown = " ".join(r.output.split())
        for token in wanted:
            assert token in shown, f"llpl {' '.join(argv)} --help lost {token}"
            checked += 1
    assert checked >= 20  # units of demo-data, train, evolve, import ... (not vacuous)


def test_an_error_message_keeps_its_brackets():
    with err_console.capture() as cap:
        try:
            _fail("key 'evolve.target' of [evolve] in [m/s]")
        except typer.Exit as e:
            assert e.exit_code == 2
    assert "[evolve] in [m/s]" in cap.get()


def test_list_options_take_commas_and_repeats_alike():
    from llpl.cli import _csv_list

    assert _csv_list("a, b", "only") == ("a", "b")
    assert _csv_list(["a,b", "c"], "only") == ("a", "b", "c")
    assert _csv_list(["llpl,llpl", "lll, llpl"], "methods") == ("llpl", "lll")  # a sweep ran a cell twice
    try:
        _csv_list([" , "], "only")
        raise AssertionError("an empty list was accepted")
    except typer.Exit as e:
        assert e.exit_code == 2
    runner = CliRunner()
    # every command with a list option names each unknown item, however the list was given
    for argv in (
        ["check", "--only", "corpus,nosuch"],
        ["check", "--only", "corpus", "--only", "nosuch"],
        ["bench", "--part", "update,nosuch"],
        ["reproduce", "--only", "dlc_revisits", "--only", "nosuch"],
    ):
        r = runner.invoke(app, argv)
        assert r.exit_code == 2, (argv, r.output)
        assert "nosuch" in r.output and "unknown" in r.output, (argv, r.output)
        assert "corpus,nosuch" not in r.output and "update,nosuch" not in r.output


def test_bench_table_prints_every_update_figure_from_the_json_it_wrote():
    import json

    from rich.console import Console

    from llpl.cli.bench import bench_table

    update = {"incremental_seconds": 16.0, "update": "rehearsal", "llpl_update_s": 0.6,
              "memory_samples": 5000, "agem_update_s": 0.4,
              "rehearsal_update_s_by_memory": {5000: 0.6, 20000: 2.1},
              "best_update_s": 1.1, "il_reached_llpl_loss": True, "il_retrain_s": 50.0,
              "ratio_il_over_llpl": 125.0}  # fmt: skip
    for r in ({"update": update}, json.loads(json.dumps({"update": update}))):  # in memory, and read back
        console = Console(width=200, record=True)
        console.print(bench_table(r))
        cells = [ln.split("│") for ln in console.export_text().splitlines() if ln.count("│") == 4]
        lines = {c[1].strip(): c[2].strip() for c in cells}
        assert lines["LLPL update on 16 s of data (rehearsal)"] == "0.60 s"
        assert lines["the same by A-GEM (--update agem, the paper's)"] == "0.40 s"
        assert lines["rehearsal with a memory of 20,000"] == "2.10 s"
        assert (
            lines["both, the gate keeping one (--update best)"] == "1.10 s" and lines["IL / LLPL"] == "125x"
        )
        assert not any("memory of 5,000" in name for name in lines)  # the main row's size is not repeated


def test_every_command_runs_blas_on_one_thread():
    from threadpoolctl import threadpool_info, threadpool_limits

    threadpool_limits(2, user_api="blas")  # as a 2-core machine starts
    CliRunner().invoke(app, ["policy", "list", "no-such-store"])
    blas = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    assert blas and all(n == 1 for n in blas)


def test_bench_times_its_pairs_in_turns_and_the_whole_job_into_a_fresh_folder(tmp_path, monkeypatch):
    import subprocess
    from pathlib import Path

    from llpl import bench

    assert bench.BenchConfig.make(True, True).full_job and not bench.BenchConfig.make(True).full_job
    calls = []
    timed = bench._median_times({"a": (lambda: calls.append("a"), 3), "b": (lambda: calls.append("b"), 2)})
    assert calls == ["a", "b", "a", "b", "a", "b", "a"] and set(timed) == {"a", "b"}  # warm-ups, then turns
    outs = []

    def run(cmd, **kw):
        outs.append(cmd[cmd.index("--out") + 1])
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(bench.subprocess, "run", run)
    first = bench.bench_whole_job(bench.BenchConfig.make(True, True), tmp_path)
    second = bench.bench_whole_job(bench.BenchConfig.make(True), tmp_path)
    assert set(first) == {"reproduce_quick", "reproduce_default"} and set(second) == {"reproduce_quick"}
    assert len(set(outs)) == 3 and all(Path(o).parent == tmp_path for o in outs)  # never a cached folder
    assert first["reproduce_quick"]["out"] == outs[0]


def test_the_progress_bar_prints_lines_where_there_is_no_terminal_and_only_draws_where_there_is():
    import io

    from rich.console import Console
    from rich.progress import TextColumn

    from llpl.cli import LoggedProgress

    def run(terminal: bool) -> list[str]:
        buf = io.StringIO()
        console = Console(file=buf, width=120, force_terminal=terminal)
        with LoggedProgress(TextColumn("{task.description}"), console=console) as bar:
            task = bar.add_task("dlc_revisits", total=1.0)
            for i in range(11):
                bar.update(task, completed=i / 10)
            epochs = bar.add_task("epoch 0", total=200)
            for e in range(1, 121):  # early stopping at 120 of 200, then the bar is filled
                bar.update(epochs, completed=e, description=f"epoch {e}, val 0.1 [deg]")
            bar.update(epochs, completed=200)
        return [ln for ln in buf.getvalue().splitlines() if ": " in ln]

    lines = run(terminal=False)
    assert [ln.rsplit(" after ", 1)[0] for ln in lines] == [
        "dlc_revisits: started", "dlc_revisits: 25 %", "dlc_revisits: 50 %", "dlc_revisits: 75 %",
        "dlc_revisits: 100 %", "epoch 0: started", "epoch 50, val 0.1 [deg]: 25 %",
        "epoch 100, val 0.1 [deg]: 50 %", "epoch 120, val 0.1 [deg]: 100 %",
    ]  # fmt: skip
    assert all(ln.endswith(" after 0:00:00") for ln in lines if "started" not in ln)
    assert not any("started" in ln or " % after " in ln for ln in run(terminal=True))


def test_the_cli_s_vehicle_and_model_names_are_the_registries():
    from llpl.cli import ModelName, VehicleName
    from llpl.vehicle import MODELS, VEHICLES

    assert list(VehicleName) == list(VEHICLES) and sorted(ModelName) == sorted(MODELS)
