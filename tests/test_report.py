"""The report: tables from measured numbers, figures embedded (HTML) and linked (Markdown), atomic files,
clear errors for a missing or broken results.json."""

import json

import pytest

from llpl.experiments import paper
from llpl.experiments.common import spread
from llpl.report import tables
from llpl.report.html import build_report


def _sweep_doc():
    rows = []
    for seed, (first, last) in enumerate([(0.4, 0.2), (0.5, 0.3)]):
        d0 = {"lateral_mean_abs": first, "lateral_rmse": first * 1.2}
        d1 = {"lateral_mean_abs": last, "lateral_rmse": last * 1.2}
        rows.append({"method": "llpl", "vehicle": "bmw_320i", "track": "dlc", "seed": seed, "first": d0,
                     "final": d1, "seconds": 1.5})  # fmt: skip
    return {"meta": {"title": "t", "seeds": [0, 1], "wall_seconds": 3.0, "versions": {"numpy": "2"}},
            "configs": {"sweep": {"iterations": 1}}, "results": {"sweep": {"name": "sweep", "rows": rows}},
            "comparison": paper.compare({})}  # fmt: skip


def test_median_and_range_are_printed_from_the_spread():
    assert tables.med(spread([1.0, 2.0, 4.0])) == "2 [1, 4]"
    assert tables.med(spread([0.25])) == "0.25"
    assert tables.med(spread([])) == "–"


def test_the_settling_distance_says_how_many_seeds_settled():
    """A median over the seeds that settled alone would hide the ones that lost the road."""
    labels = ["initial", "revisit 1"]
    one = {lab: spread([0.02, 0.03, 0.025]) for lab in labels}
    summary = {
        "lateral_mean_abs": one,
        "lateral_rmse": one,
        "heading_mean_abs": one,
        "settling_distance": {
            "initial": spread([33.7, float("nan"), float("nan")]),
            "revisit 1": spread([30.0, 31.0, 32.0]),
        },
        "reduction_last_vs_initial": spread([0.0]),
        "heading_reduction_last_vs_initial": spread([0.0]),
        "reduction_last_vs_previous": spread([0.0]),
        "updates": 3,
        "updates_accepted": 1,
        "completed": 3,
    }
    result = {"summary": summary, "labels": labels, "seeds": [0, 1, 2], "track": "dlc", "per_seed": []}
    rows = {row[0]: row for row in tables.dlc_revisits(result)["rows"]}
    assert rows["initial"][4] == "33.7 (1 of 3 seeds settled)"
    assert rows["revisit 1"][4] == "31 [30, 32]"
    assert tables.dlc_revisits(result)["title"].startswith("Double lane change revisits (dlc, LLPL")
    other = {
        **result,
        "vehicle": "vw_vanagon",
        "demonstration_vehicle": "bmw_320i",
        "drive_scale": {"m": 1.3},
    }
    title = tables.dlc_revisits(other)["title"]  # the revisits drove another vehicle: the title says which
    assert title.startswith("Double lane change revisits (dlc, driven on vw_vanagon (m x 1.3), not the "
                            "demonstration's bmw_320i, LLPL")  # fmt: skip


def test_other_speeds_table_counts_seeds_worse_and_completed():
    spread = lambda *v: {"n": len(v), "median": sorted(v)[len(v) // 2], "min": min(v), "max": max(v)}  # noqa: E731
    o = {"initial": spread(0.009, 0.0095), "final": spread(0.011, 0.0094), "change": spread(22.0, -1.1),
         "worse": 1, "completed": 2}  # fmt: skip
    result = {"summary": {"other_speeds": {"8": o}}, "seeds": [0, 1]}
    t = tables.dlc_other_speeds(result)
    assert t["rows"][0][0] == "8 m/s" and t["rows"][0][4:] == ["1 of 2", "2 of 2"]
    assert "2 seeds" in t["title"]
    assert tables.dlc_other_speeds({"summary": {}, "seeds": [0]}) is None  # results from before the field


def test_markdown_table_escapes_cell_separators():
    md = tables.markdown(tables.table("T", ["a", "b"], [["x|y", "1"]]))
    assert "| x\\|y | 1 |" in md and md.count("\n") == 5


def test_headline_gives_ours_in_the_claims_unit_and_changes_signed():
    spread = lambda m, lo, hi: {"n": 3, "median": m, "min": lo, "max": hi}  # noqa: E731
    rows = [
        {"what": "a", "paper": -66.76, "unit": "%", "ours": spread(0.396, 0.191, 1.16)},
        {"what": "b", "paper": -41.22, "unit": "%", "ours": spread(-0.0149, -0.0336, 0.0)},
        {"what": "c", "paper": 4, "unit": "s", "ours": spread(0.192, 0.138, 0.218)},
    ]
    t = tables.headline([{**r, "status": "short", "sentence": ""} for r in rows])
    assert [row[2] for row in t["rows"]] == [
        "+0.4 [+0.2, +1.2] %",
        "-0.015 [-0.034, 0] %",
        "0.192 [0.138, 0.218] s",
    ]


def test_every_paper_claim_has_a_row_even_when_not_measured():
    rows = paper.compare({})
    assert len(rows) == len(paper.CLAIMS)
    assert {r["status"] for r in rows} == {"n/a"}
    assert {r["paper"] for r in rows} >= {-66.76, -23.78, -46.82, -41.22, -85.6, -75.7, -23.30, -21.64}


def test_a_claims_scenario_is_the_track_the_run_drove():
    # `--track my/wave.csv`: the DLC rows name the track driven, the paper's scenario names stay otherwise
    result = {"track": "my/wave.csv", "per_seed": []}
    road = {"track": "curved-road", "per_seed": []}
    rows = {r["key"]: r for r in paper.compare({"dlc_revisits": result, "curved_road": road})}
    assert rows["dlc_2nd_vs_initial"]["what"] == (
        "wave (not the paper's DLC): mean lateral deviation, 2nd revisit vs initial (Fig. 4)"
    )
    assert rows["curved_overall_lateral"]["what"].startswith("Curved road: overall lateral deviation")
    assert rows["dlc_gap_2nd_vs_initial"]["what"].startswith("DLC, demonstration at 15/20 m/s only")


def test_report_embeds_figures_in_html_and_links_them_in_markdown(tmp_path):
    html_fn, md_fn = build_report(tmp_path, _sweep_doc())
    html, md = html_fn.read_text(), md_fn.read_text()
    assert html.count("data:image/png;base64,") == 1
    assert "![sweep](figures/sweep.png)" in md and (tmp_path / "figures" / "sweep.png").stat().st_size > 1000
    assert "0.2" in md and "-66.76 %" in md  # the sweep's last drive, the paper's number in the headline
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, nothing half-written left behind


def test_report_is_rebuilt_from_results_json_and_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="results.json"):
        build_report(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="results.json: not valid JSON"):
        build_report(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps({"results": {}}))
    with pytest.raises(ValueError, match="'meta' missing"):
        build_report(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps(_sweep_doc()))
    html_fn, _ = build_report(tmp_path)
    assert "Sweep" in html_fn.read_text()


def test_llpl_report_recomputes_the_verdicts_with_the_current_code(tmp_path):
    from typer.testing import CliRunner

    from llpl.cli import app

    doc = _sweep_doc()
    # the verdicts as an older version wrote them: another status and sentence than today's code gives
    doc["comparison"] = [
        {**row, "status": "stale", "sentence": "a stale sentence"} for row in doc["comparison"]
    ]
    record = json.dumps(doc)
    (tmp_path / "results.json").write_text(record)
    r = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 0, r.output
    md = (tmp_path / "report.md").read_text()
    assert "a stale sentence" not in md and "| stale |" not in md
    assert md.count("not measured in this run") == len(paper.CLAIMS)
    assert (tmp_path / "results.json").read_text() == record  # the run's record stays as it was
    r = CliRunner().invoke(app, ["report", str(tmp_path / "missing")])
    assert r.exit_code != 0 and "no results to build a report from" in r.output


def test_llpl_report_on_a_sweep_adds_no_paper_table(tmp_path):
    """A sweep's results.json has an empty comparison: there are no verdicts to recompute."""
    from typer.testing import CliRunner

    from llpl.cli import app

    (tmp_path / "results.json").write_text(json.dumps({**_sweep_doc(), "comparison": []}))
    r = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 0, r.output
    md = (tmp_path / "report.md").read_text()
    assert "Paper versus us" not in md and "## Sweep" in md


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda d: d.update(meta=[]), "'meta' must be an object"),
        (lambda d: d.update(results=[]), "'results' must be an object"),
        (lambda d: d.update(configs=[]), "'configs' must be an object"),
        (lambda d: d.update(comparison={}), "'comparison' must be an array"),
        (lambda d: d["comparison"].__setitem__(0, {"what": "x"}), "'comparison[0]' must be an object with"),
        (lambda d: d["meta"].update(experiment_seconds=[]), "'meta.experiment_seconds' must be an object"),
        (lambda d: d["meta"].update(experiment_seconds={"sweep": "1 s"}), "'meta.experiment_seconds.sweep'"),
        (lambda d: d["meta"].update(resumed=3), "'meta.resumed' must be an object"),
        (lambda d: d["meta"].update(wall_seconds="3"), "'meta.wall_seconds' must be a number"),
        (lambda d: d["meta"].update(versions=[]), "'meta.versions' must be an object"),
    ],
)
def test_a_malformed_results_json_is_refused_naming_the_field(tmp_path, edit, field):
    from typer.testing import CliRunner

    from llpl.cli import app

    doc = _sweep_doc()
    edit(doc)
    (tmp_path / "results.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        build_report(tmp_path)
    r = CliRunner().invoke(app, ["report", str(tmp_path)], terminal_width=300)
    flat = "".join(r.output.split())  # the console wraps a long path, also within a name
    if field.startswith("'comparison["):  # `llpl report` recomputes the rows: the stale ones are not read
        assert r.exit_code == 0, r.output
    else:
        assert r.exit_code == 2 and "results.json:field" in flat and "Traceback" not in flat
    (tmp_path / "results.json").write_text("[]")
    with pytest.raises(ValueError, match="top level"):
        build_report(tmp_path)


def test_headings_and_titles_say_what_the_run_drove():
    """A --quick run's three iterations, a --road's sections, a --track's name: not the paper's words."""
    from llpl.report.html import heading

    one = {"lateral_rmse": [spread([0.1])] * 3, "mean_update_seconds": spread([1.0]),
           "stored_increment": [spread([5.0])] * 2}  # fmt: skip
    six = {"name": "six_epochs", "track": "dlc", "methods": ["il", "lll", "llpl"], "seeds": [0],
           "summary": dict.fromkeys(("il", "lll", "llpl"), one)}  # fmt: skip
    assert heading("six_epochs", six) == "2. Three iterations: IL, direct LLL and LLPL (paper Fig. 6-8)"
    assert tables.six_epochs(six)["title"].startswith("Three-iteration comparison on the double lane change")
    wave = {**six, "track": "wave"}
    assert heading("six_gap", wave) == (
        "2b. Three iterations on wave (not the paper's double lane change), from a demonstration at 15 and "
        "20 m/s only"
    )
    assert tables.six_epochs(wave)["title"].startswith("Three-iteration comparison on wave (lateral")
    road = {"name": "curved_road", "track": "hills", "summary": {"sections": ["A", "B"]}}
    assert (
        heading("curved_road", road)
        == "3. hills (not the paper's curved road), two sections (paper Fig. 9-11)"
    )
    paper_road = {
        "name": "curved_road",
        "track": "curved-road",
        "summary": {"sections": [f"S{i}" for i in range(7)]},
    }
    assert heading("curved_road", paper_road) == "3. Curved road, seven sections (paper Fig. 9-11)"
    dlc = {"name": "dlc_revisits", "track": "dlc", "labels": ["initial", "revisit 1", "revisit 2"]}
    assert (
        heading("dlc_revisits", dlc)
        == "1. Double lane change: initial policy and two revisits (paper Fig. 4-5)"
    )
    fixed = {"name": "fixed_scenario", "track": "hills", "section": "A"}
    assert heading("fixed_scenario", fixed).startswith(
        "4. Fixed scenario, A of hills (not the paper's curved road)"
    )


def test_evolve_figure_draws_every_drive_and_update_with_the_gate_decision():
    import numpy as np

    from llpl.report.figures import evolve_figure

    def drive(label, version, e, updates):
        metrics = {"all": {"lateral_mean_abs": e}, "S1": {"lateral_mean_abs": e * 0.9}, "S2": {}}
        return {"label": label, "policy_version": version, "metrics": metrics, "updates": updates}

    up = {"screened": 900, "kept": 400, "memory_size": 1400, "accepted": True}
    no = {"screened": 800, "kept": 100, "memory_size": 1400, "accepted": False, "rejected_by": "closed_loop"}
    summary = {"iterations": [drive("initial", 1, 0.03, [up]), drive("revisit 1", 2, 0.02, [no]),
                              drive("revisit 2", 2, 0.02, [])]}  # fmt: skip
    fig = evolve_figure(summary)
    drives, updates = fig.axes
    lines = {ln.get_label(): ln for ln in drives.get_lines()}
    assert list(lines["all"].get_ydata()) == [0.03, 0.02, 0.02]
    assert np.isnan(lines["section S2"].get_ydata()).all()  # a section the metrics lack: a gap, not an error
    lines = {ln.get_label(): ln for ln in updates.get_lines()}
    assert list(lines["memory after it"].get_ydata()) == [1400, 1400]
    assert list(lines["accepted"].get_xdata()) == [1] and list(lines["rejected"].get_xdata()) == [2]
    assert [p.get_height() for p in updates.patches] == [900, 800, 400, 100]
    assert "1 of 2 accepted" in updates.get_title() and "closed_loop 1" in updates.get_title()
    for it, ood in zip(summary["iterations"], (30, 10, 10), strict=True):  # as results.json holds them
        it["safety"] = {"steps": 1000, "ood": ood, "fallback": 0}
    drives, updates, share = evolve_figure(summary).axes
    assert list(share.get_lines()[0].get_ydata()) == [3.0, 1.0, 1.0]  # % of the steps, per drive
    no["road"] = {"rolled_back": True}  # the 2nd update began by rolling back the version the 1st accepted
    _, updates, _ = evolve_figure(summary).axes
    lines = {ln.get_label(): ln for ln in updates.get_lines()}
    assert list(lines["rolled back by the road"].get_xdata()) == [1]
    assert "1 of 2 accepted, 1 rolled back by the road" in updates.get_title()


def test_fig7_table_counts_per_update_over_seeds():
    def rows(kept, stored, accepted):  # three iterations, the last without an update
        rec = zip(kept, stored, accepted, strict=True)
        out = [{"kept": k, "stored_increment": s, "accepted": a} for k, s, a in rec]
        return [*out, {"iteration": 3}]

    result = {
        "methods": ["il", "llpl"],
        "per_seed": [
            {"methods": {"il": rows([10, 10], [10, 10], [True, True]),
                         "llpl": rows([9, 2], [4, 0], [True, False])}},
            {"methods": {"il": rows([10, 10], [10, 10], [True, True]),
                         "llpl": rows([8, 8], [0, 3], [False, True])}},
        ],
    }  # fmt: skip
    assert tables.per_update(result, "llpl", "kept") == [
        {"median": 8.5, "min": 8.0, "max": 9.0, "n": 2},
        {"median": 5.0, "min": 2.0, "max": 8.0, "n": 2},
    ]
    t = tables.six_epochs_storage(result)
    assert t["columns"] == ["", "update 1", "update 2"]
    assert t["rows"] == [
        ["il: samples stored", "10 [10, 10]", "10 [10, 10]"],
        ["llpl: samples stored", "2 [0, 4]", "1.5 [0, 3]"],
        ["llpl: kept by screening", "8.5 [8, 9]", "5 [2, 8]"],
        ["llpl: accepted (seeds)", "1 of 2", "1 of 2"],
    ]


def test_llpl_report_marks_an_experiment_it_cannot_draw_and_names_a_claim_it_cannot_judge(tmp_path):
    """A hand-edited results.json: an experiment without its rows gets a marked gap (and a note), not a
    traceback; one whose per-seed data the paper's claims need ends in one error line naming the file."""
    from typer.testing import CliRunner

    from llpl.cli import app

    doc = _sweep_doc()
    del doc["results"]["sweep"]["rows"]
    (tmp_path / "results.json").write_text(json.dumps(doc))
    r = CliRunner().invoke(app, ["report", str(tmp_path)], terminal_width=200)
    assert r.exit_code == 0, r.output
    assert "note: Not drawn: results.json's 'sweep' lacks" in " ".join(r.output.split())
    assert "**Not drawn: results.json's 'sweep' lacks" in (tmp_path / "report.md").read_text()
    doc = _sweep_doc()
    doc["results"]["dlc_revisits"] = {"per_seed": [{}]}  # no "summary", no "drives"
    (tmp_path / "results.json").write_text(json.dumps(doc))
    r = CliRunner().invoke(app, ["report", str(tmp_path)], terminal_width=200)
    assert r.exit_code == 2 and "cannot judge the paper's claims from it" in " ".join(r.output.split())


def test_a_matches_llpl_claim_counts_the_other_method_s_iterations_more_is_llpl_s_advantage():
    iterations = [{"accepted": False, "rejected_by": "closed_loop", "completed": True}] * 3
    seed = {"methods": {"llpl": {"rmse": [0.005, 0.0034], "iterations": iterations},
                        "actor-critic": {"rmse": [2.0, 0.9], "matches_llpl_at": None}}}  # fmt: skip
    result = {"name": "fixed_scenario", "per_seed": [seed]}
    rows = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}
    sentence = rows["fixed_ac_matches"]["sentence"]
    # never matching LLPL in 2 iterations, where the paper's needs about 100: a lower bound, no match
    assert rows["fixed_ac_matches"]["status"] == "not reached" and "updates were rejected" not in sentence
    assert "never came within the tolerance of LLPL's level in the 2 iterations run" in sentence
    assert "only a lower bound (a median of at least 3 iterations)" in sentence and "not a match" in sentence
    assert "it ends at 0.9 m RMSE against LLPL's 0.0034 m (medians over seeds)." in sentence
    # with its drives without the exploration noise, the sentence gives the last one's too
    seed["methods"]["actor-critic"]["greedy_rmse"] = [0.5, 0.04]
    sentence = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}["fixed_ac_matches"][
        "sentence"
    ]
    assert "(medians over seeds), 0.04 m in its drive without the exploration noise." in sentence
    del seed["methods"]["actor-critic"]["greedy_rmse"]
    assert rows["fixed_ac_matches"]["ours"]["never"] == 1
    assert (
        "lower bound: 1 of 1 seeds never matched"
        in tables.headline(paper.compare({"fixed_scenario": result}))["rows"][
            [c.key for c in paper.CLAIMS].index("fixed_ac_matches")
        ][2]
    )
    # never matching in as many iterations as the paper's count: at least the paper's, a match
    seed["methods"]["actor-critic"]["rmse"] = [2.0] * 99 + [0.9]
    row = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}["fixed_ac_matches"]
    assert (
        row["status"] == "matches" and "at least 101 iterations, the paper's count or more" in row["sentence"]
    )
    seed["methods"]["actor-critic"]["rmse"] = [2.0, 0.9]
    # a baseline that matches LLPL sooner than the paper's ~10 iterations shrinks LLPL's advantage: short
    seed["methods"]["lll"] = {"rmse": [0.006, 0.0035], "matches_llpl_at": 2}
    rows = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}
    assert rows["fixed_lll_matches"]["status"] == "short"
    assert "LLL reaches LLPL's level sooner than in the paper" in rows["fixed_lll_matches"]["sentence"]
    seed["methods"]["lll"]["matches_llpl_at"] = 12
    rows = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}
    assert rows["fixed_lll_matches"]["status"] == "matches"
    # a seed that never matched counts as more than the iterations it ran, not as no value: two seeds that
    # never matched in 8 iterations and one at 3 give a median of at least 9, not 3 over one seed
    never = {"rmse": [0.006] * 8, "matches_llpl_at": None}
    three = [
        {"methods": {**seed["methods"], "lll": m}} for m in (never, never, {**never, "matches_llpl_at": 3})
    ]
    row = {r["key"]: r for r in paper.compare({"fixed_scenario": {**result, "per_seed": three}})}[
        "fixed_lll_matches"
    ]
    assert (row["ours"]["median"], row["ours"]["n"], row["ours"]["never"]) == (9.0, 3, 2)
    assert row["status"] == "not reached" and "in 2 of 3 seeds in the 8 iterations run" in row["sentence"]
    # LLPL reaching its own level later than the paper's 2nd iteration because it kept improving: said so,
    # not blamed on the rejected updates
    seed["methods"]["llpl"]["matches_llpl_at"] = 3
    row = {r["key"]: r for r in paper.compare({"fixed_scenario": result})}["fixed_llpl_converges"]
    assert row["status"] == "short" and "updates were rejected" not in row["sentence"]
    assert (
        "LLPL goes on improving after the paper's 2nd iteration: it ends at 0.0034 m RMSE, 0.68"
        in row["sentence"]
    )


def test_reports_and_results_are_readable_as_a_plain_write_would_leave_them(tmp_path):
    """atomic_write's temporary file is 0600; the file it leaves has open()'s mode (0666 less the umask)."""
    import llpl.files

    fn = llpl.files.atomic_write(tmp_path / "sub" / "a.json", "{}")
    assert fn.read_text() == "{}" and (fn.stat().st_mode & 0o777) == 0o666 & ~llpl.files._UMASK
    assert not list(fn.parent.glob(".*.tmp"))


def test_the_timing_claims_name_what_was_measured_and_the_machine_recorded():
    """The sentences on update times are filled from the run (seconds, epochs, samples, the recorded cores),
    not fixed words about the machine or the network."""

    def rows(seconds, epochs, samples):
        update = {"update_seconds": seconds, "epochs_run": epochs, "train_samples": samples, "accepted": True,
                  "completed": True, "lateral_rmse": 0.1}  # fmt: skip
        return [update, update, {"completed": True, "lateral_rmse": 0.1}]

    seed = {"methods": {"il": rows(9.0, 30, 24000), "llpl": rows(6.0, 30, 3000)}}
    result = {"name": "six_epochs", "per_seed": [seed]}
    machine = {"cores": "2", "cpu": "Some CPU"}
    got = {r["key"]: r for r in paper.compare({"six_epochs": result}, machine)}
    ratio, time_ = got["il_over_llpl_time"], got["llpl_update_seconds"]
    assert ratio["status"] == "short" and time_["status"] == "short"
    assert (
        "IL retraining took 9 s per update (30 epochs on 24000 training samples) and LLPL's update 6 s (30 "
        "epochs on 3000 training samples) (medians over seeds, on 2 CPU cores (Some CPU))"
        in ratio["sentence"]
    )
    assert "took 6 s (median over seeds, on 2 CPU cores (Some CPU))" in time_["sentence"]
    for row in (ratio, time_):
        assert "2x64" not in row["sentence"] and "shared 2-core" not in row["sentence"]
    # without the machine recorded (an older results.json): the measured numbers alone
    assert (
        "CPU cores"
        not in {r["key"]: r for r in paper.compare({"six_epochs": result})}["llpl_update_seconds"]["sentence"]
    )


def test_the_road_traces_break_between_stretches_instead_of_a_line_across_what_was_not_driven():
    import numpy as np

    from llpl.report import figures

    def stretch(s0):
        return {"s": [s0, s0 + 1.0], "e_lat": [0.01, 0.02], "e_psi": [0.0, 0.0], "delta": [0.0, 0.01]}

    result = {"per_seed": [{"seed": 0, "methods": {"il-only": {"traces": [stretch(0.0), stretch(100.0)]},
                                                   "mpc": {"traces": []}}}],  # fmt: skip
              "road": {"spans": [("S1", 0.0, 10.0), ("S2", 100.0, 110.0)]}}  # fmt: skip
    fig = figures.curved_road_traces_figure(result)
    (line,) = fig.axes[0].lines[:1]  # il-only's; mpc has no traces and no line
    y = np.asarray(line.get_ydata(), dtype=float)
    assert len(y) == 6 and np.isnan(y[2]) and np.isnan(y[5]) and np.nansum(y) == pytest.approx(0.06)
    assert [ln.get_label() for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")] == [
        "il-only"
    ]
