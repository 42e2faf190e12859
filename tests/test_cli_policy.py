"""`llpl policy list|show|rollback|export` on a real lineage: an accepted update, a rejection, a rollback."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from llpl.cli import app
from llpl.data.features import Samples
from llpl.learn.knowledge import Memory
from llpl.learn.lifelong import new_lineage, open_lineage
from llpl.policy.mlp import Normaliser, Policy, PolicyNet

REASON = (
    "closed-loop check failed: mean |e_lat| 0.001556 m against the incumbent's 0.001359 m (bound 0.001359 m)"
)


def _policy(seed: int, s: np.ndarray) -> Policy:
    torch.manual_seed(seed)
    return Policy(PolicyNet(0.5), Normaliser.fit(s), window=0.3, meta={"trained_by": "imitation"})


@pytest.fixture(autouse=True)
def wide_console(monkeypatch):
    from llpl.cli import console

    monkeypatch.setattr(console, "width", 250)  # whole table rows, whatever terminal the tests run in


def _run(*argv):
    r = CliRunner().invoke(app, [str(a) for a in argv])
    return r.exit_code, r.output


@pytest.fixture
def lineage(tmp_path, rng):
    s = rng.normal([12.0, 0.0, 0.0, 0.0], [5.0, 0.2, 0.3, 0.1], size=(2000, 4))
    demo = Samples(s, 0.05 * rng.normal(size=2000), np.arange(2000) / 100.0, {"window": 0.3})
    store = new_lineage(_policy(0, s), demo, tmp_path / "store")
    new = Memory.from_samples(s[:300], demo.delta[:300])
    second = _policy(1, s)
    meta = {**second.meta, "settings": second.settings(), "update": "agem"}
    store.commit_update(second.to_bytes(), meta, new, demo.subset(np.arange(2000) < 300),
                        {"screened": 400, "kept": 300, "update_time": 0.25})  # fmt: skip
    rejected = {"screened": 350, "kept": 200, "update_time": 0.31, "gate_reasons": [REASON, "more"]}
    store.record_rejection(rejected)
    store.close()
    return tmp_path / "store", s


def test_list_shows_versions_and_each_decision_with_its_reason(lineage):
    folder, _ = lineage
    code, out = _run("policy", "list", str(folder))
    assert code == 0, out
    rows = {ln.split("│")[1].strip(): [c.strip() for c in ln.split("│")[1:-1]] for ln in out.splitlines()
            if ln.count("│") == 9}  # fmt: skip
    assert [rows[i][1] for i in ("1", "2", "3")] == ["init", "accepted", "rejected"]
    assert rows["2"][3:7] == ["400", "300", "300", "0.25"]
    assert rows["3"][2] == "–" and rows["3"][5] == "300"  # no version: the memory stayed
    assert rows["3"][7].startswith("closed-loop check failed") and rows["3"][7].endswith("(+1 more)")
    assert rows["1"][3] == "–" and "None" not in out
    assert "incumbent" in out and "rejected" in out and "imitation" in out


def test_show_a_version_and_an_update_in_full(lineage):
    folder, _ = lineage
    code, out = _run("policy", "show", str(folder))
    assert code == 0, out
    info = json.loads(out)
    assert info["version"] == 2 and info["memory_samples"] == 300 and info["meta"]["update"] == "agem"
    assert info["coverage_cells"] > 0  # what the out-of-distribution flag counts as learned
    code, out = _run("policy", "show", str(folder), "--update", "3")
    assert code == 0, out
    row = json.loads(out)
    assert (
        row["decision"] == "rejected" and row["reasons"] == [REASON, "more"] and row["record"]["kept"] == 200
    )
    code, out = _run("policy", "show", str(folder), "--update", "9")
    assert code == 2 and "no update 9" in out


def test_rollback_and_export_round_trip(lineage, tmp_path):
    folder, s = lineage
    code, out = _run("policy", "rollback", str(folder), "--version", "1", "--reason", "drove worse on S3")
    assert code == 0 and "version 1 is the incumbent" in out
    store, incumbent = open_lineage(folder)
    assert incumbent.meta["version"] == 1 and len(store.memory()) == 200  # 10 % of the demonstration
    store.close()
    code, out = _run("policy", "list", str(folder))
    assert "rollback" in out and "drove worse on S3" in out
    code, out = _run(
        "policy", "export", str(folder), "--out", str(tmp_path / "v2.safetensors"), "--version", "2"
    )
    assert code == 0, out
    np.testing.assert_array_equal(Policy.load(tmp_path / "v2.safetensors").predict(s[:50]),
                                  _policy(1, s).predict(s[:50]))  # fmt: skip
    assert Policy.load(tmp_path / "v2.safetensors").meta["version"] == 2  # the file says which it is
    # refusals name what is wrong and change nothing
    code, out = _run("policy", "rollback", str(folder), "--version", "3")
    assert code == 2 and "no policy version 3" in out
    code, out = _run("policy", "export", str(folder), "--out", str(tmp_path))
    assert code == 2 and "is a folder" in out
    code, out = _run("policy", "list", str(tmp_path / "nothing"))
    assert code == 2 and "no knowledge store" in out and "llpl train --store" in out
    store, incumbent = open_lineage(folder)
    assert incumbent.meta["version"] == 1
    store.close()


def test_evolve_prints_each_update_with_the_epoch_its_candidate_came_from():
    from llpl.cli.learn import road_text, update_line

    base = {"screened": 1441, "kept": 495, "memory_size": 6656, "seconds": 0.71, "gate_reasons": []}
    agem = {**base, "update": "agem", "accepted": True, "fit": {"best_epoch": 47, "epochs": 50}}
    want = "  update: screened 1441, kept 495, memory 6656, agem epoch 47 of 50, 0.71 s; [green]accepted"
    assert update_line(agem) == want
    none = {**agem, "accepted": False, "gate_reasons": ["no epoch improved"]}
    none["fit"] = {"best_epoch": 0, "epochs": 50}
    line = update_line(none)
    assert "agem epoch 0 of 50" in line and "[red]rejected: no epoch improved" in line
    il = {**base, "update": "il", "accepted": True, "fit": {"best_epoch": 12, "epochs": 40}}
    assert "epoch" not in update_line(il)  # retraining from the initial weights: its epochs are another count
    back = {**none, "road": {"rolled_back": True, "to": 3, "reason": "the road: it drove dlc +4.1 %"}}
    assert update_line(back).startswith("  update: [yellow]rolled back to version 3: the road: it drove dlc")
    kept = {**agem, "road": {"rolled_back": False, "version": 4, "change": -2.5}}
    assert "the road kept version 4 (-2.50 % mean |e_lat|); screened 1441" in update_line(kept)
    # the last drive has no update, only the verdict (`llpl evolve` prints it alone)
    assert road_text(kept["road"]) == "the road kept version 4 (-2.50 % mean |e_lat|)"
    assert road_text(None) == ""


def test_damaged_json_in_a_store_is_named_not_a_traceback(lineage):
    import sqlite3

    folder, _ = lineage
    with sqlite3.connect(folder / "store.db") as c:
        c.execute("UPDATE versions SET meta = '{bad json' WHERE id = 1")
    for argv in (("policy", "list", str(folder)), ("policy", "show", str(folder), "--version", "1")):
        code, out = _run(*argv)
        assert code == 2 and "versions row 1, column meta: not valid JSON" in " ".join(out.split()), out


def test_weights_damaged_into_text_are_named_as_a_hash_mismatch_not_a_decoding_error(lineage, tmp_path):
    """A blob turned into TEXT that is no UTF-8 had given SQLite's "Could not decode to UTF-8 column
    'weights'", and "nothing of this write was committed" for a read."""
    import sqlite3

    folder, _ = lineage
    with sqlite3.connect(folder / "store.db") as c:
        c.execute("UPDATE versions SET weights = CAST(X'80FF0041' AS TEXT) WHERE id = 2")
    for argv in (
        ("policy", "show", folder),
        ("policy", "export", folder, "--out", tmp_path / "v.safetensors"),
    ):
        code, out = _run(*argv)
        flat = " ".join(out.split())
        assert code == 2 and "the weights of version 2 do not match their sha256" in flat, out
        assert "decode" not in flat and "roll back to another one" in flat


def test_text_damaged_into_bytes_that_are_no_utf8_is_named_as_corruption(lineage):
    import sqlite3

    folder, _ = lineage
    with sqlite3.connect(folder / "store.db") as c:
        c.execute("UPDATE versions SET sha256 = CAST(X'FF6162' AS TEXT) WHERE id = 1")
    code, out = _run("policy", "list", folder)
    flat = " ".join(out.split())
    assert code == 2 and "is corrupt: Could not decode to UTF-8" in flat and "restore the store" in flat, out


def test_an_output_inside_a_store_folder_is_refused_before_it_overwrites_the_database(lineage, tmp_path):
    folder, _ = lineage
    before = (folder / "store.db").read_bytes()
    code, out = _run("policy", "export", folder, "--out", folder / "store.db")
    assert code == 2 and "is a file of the knowledge store" in " ".join(out.split()), out
    assert (folder / "store.db").read_bytes() == before
    code, out = _run("policy", "list", folder)
    assert code == 0, out


def test_a_policy_file_given_as_a_store_is_named_a_file(lineage, tmp_path):
    folder, _ = lineage
    code, _ = _run("policy", "export", folder, "--out", tmp_path / "p.safetensors")
    for argv in (("policy", "list", tmp_path / "p.safetensors"),
                 ("train", "--logs", tmp_path / "none.parquet", "--out", tmp_path / "q.safetensors",
                  "--store", tmp_path / "p.safetensors")):  # fmt: skip
        code, out = _run(*argv)
        assert code == 2 and "is a file, not a knowledge store folder" in " ".join(out.split()), out


def test_a_damaged_update_record_or_memory_is_named_not_a_traceback(lineage, tmp_path):
    """`llpl policy show --update N` on a record that is not JSON, and `llpl evolve --policy STORE` on a
    memory blob cut short, had printed tracebacks."""
    import sqlite3

    folder, _ = lineage
    with sqlite3.connect(folder / "store.db") as c:
        c.execute("UPDATE updates SET record = '{broken' WHERE id = 2")
        c.execute("UPDATE memory_added SET s = substr(s, 1, 81) WHERE version = 2")
    code, out = _run("policy", "show", str(folder), "--update", "2")
    flat = " ".join(out.split())
    assert code == 2 and "updates row 2, column record: not valid JSON" in flat and "Traceback" not in out, (
        out
    )
    argv = ("evolve", "--policy", folder, "--track", _straight_track(tmp_path), "--speed", "8", "--out",
            tmp_path / "ev")  # fmt: skip
    code, out = _run(*argv)
    flat = " ".join(out.split())
    assert code == 2 and "memory_added of version 2, column s is 81 bytes" in flat, out
    assert "initial drive" not in out  # refused before any drive


def test_a_followed_rollback_is_printed_with_the_update_and_the_verdict():
    from llpl.cli.learn import road_text, update_line

    switch = {"from": 3, "to": 1}
    assert "incumbent is version 1 (rolled back from 3" in road_text(
        {"rolled_back": False, "store_incumbent": switch}
    )
    u = {"accepted": False, "gate_reasons": ["worse"], "screened": 10, "kept": 5, "memory_size": 7,
         "seconds": 0.1, "store_incumbent": switch}  # fmt: skip
    line = update_line(u)
    assert "incumbent is version 1" in line and "screened 10" in line


def test_the_road_s_verdict_that_failed_is_printed_as_such():
    from llpl.cli.learn import road_text

    failed = {"rolled_back": False, "error": "the road's verdict failed: StoreError('full')"}
    assert road_text(failed) == "[red]the road's verdict failed: StoreError('full')[/]"


@pytest.mark.parametrize(
    ("flags", "want", "note"),
    [
        ((), {"use_gate": True, "select_epoch": True, "update": "rehearsal", "road_check": True}, True),
        (("--no-gate",), {"use_gate": False, "select_epoch": False, "update": "agem", "road_check": False},
         False),
        (("--no-gate", "--update", "rehearsal"),
         {"use_gate": False, "update": "rehearsal", "road_check": False}, False),
    ],
)  # fmt: skip
def test_evolve_no_gate_runs_the_paper_s_algorithm_as_reproduce_does(tmp_path, rng, monkeypatch, flags, want,
                                                                     note):  # fmt: skip
    """--no-gate had only turned the gate off (rehearsal, epoch selection and the road's verdict stayed);
    it is `as_in_the_paper`, a typed --update winning, as `llpl reproduce --no-gate`. The sensor-noise note
    on the road's verdict comes exactly when the verdict runs."""
    import llpl.learn.lifelong as lifelong

    seen = []

    def record(policy, path, vehicle, settings, *args, **kwargs):
        seen.append(settings)
        raise KeyboardInterrupt

    monkeypatch.setattr(lifelong, "evolve", record)
    s = rng.normal([8.0, 0.0, 0.0, 0.0], [2.0, 0.2, 0.3, 0.1], size=(500, 4))
    demo = Samples(s, 0.05 * rng.normal(size=500), np.arange(500) / 100.0, {"window": 0.3})
    new_lineage(_policy(0, s), demo, tmp_path / "store").close()
    code, text = _run("evolve", "--policy", tmp_path / "store", "--track", _straight_track(tmp_path),
                      "--speed", "8", "--sensor-noise", "1", "--out", tmp_path / "o", *flags)  # fmt: skip
    assert code == 130, text
    assert {k: getattr(seen[0], k) for k in want} == want
    assert ("--sensor-noise the road's verdict" in " ".join(text.split())) is note, text


def test_an_interrupted_evolve_writes_the_drives_before_it_and_exits_130(lineage, tmp_path, monkeypatch):
    import llpl.learn.lifelong as lifelong
    from llpl.baselines.geometric import Stanley
    from llpl.sim.rollout import rollout

    def two_drives_then_ctrl_c(policy, path, vehicle, *args, on_drive=None, **kwargs):
        r = rollout(path, vehicle, Stanley(vehicle))
        safety = {"steps": len(r.log["control"]["t"]), "nan": 0, "ood": 0}
        drive = {"iteration": 0, "label": "initial", "policy_version": 1, "completed": r.completed,
                 "metrics": r.metrics, "safety": safety}  # fmt: skip
        on_drive({"method": "llpl", "iterations": [drive]}, [r.log])  # the drive
        drive["updates"] = []
        on_drive({"method": "llpl", "iterations": [drive]}, [r.log])  # and its update (none)
        raise KeyboardInterrupt  # the user's Ctrl-C during the first revisit

    monkeypatch.setattr(lifelong, "evolve", two_drives_then_ctrl_c)
    folder, _ = lineage
    track = tmp_path / "straight.csv"
    track.write_text("x,y\n" + "".join(f"{x},0\n" for x in range(0, 80, 5)))
    out = tmp_path / "evolve"
    code, text = _run("evolve", "--policy", str(folder), "--track", str(track), "--speed", "8", "--out", out)
    assert code == 130, text
    assert "interrupted during revisit 1: wrote" in " ".join(text.split()), text
    assert "initial (policy version 1)" in text  # the drive's table, printed as it finished
    assert json.loads((out / "results.json").read_text())["interrupted"] == "revisit 1"
    for name in ("drive_0.parquet", "drives.png", "progress.png", "settings.toml"):
        assert (out / name).stat().st_size > 0, name
    store, incumbent = open_lineage(folder)  # the store is untouched
    assert incumbent.meta["version"] == 2
    store.close()


def test_an_evolve_interrupted_in_the_update_keeps_the_drive_before_it(lineage, tmp_path, monkeypatch):
    """The drive is handed over before its update: Ctrl-C during a long update had lost the finished drive
    and named the next drive as the one interrupted."""
    import llpl.learn.lifelong as lifelong
    from llpl.baselines.geometric import Stanley
    from llpl.sim.rollout import rollout

    def drive_then_ctrl_c_in_its_update(policy, path, vehicle, *args, on_drive=None, **kwargs):
        r = rollout(path, vehicle, Stanley(vehicle))
        safety = {"steps": len(r.log["control"]["t"]), "nan": 0, "ood": 0}
        drive = {"iteration": 0, "label": "initial", "policy_version": 1, "completed": r.completed,
                 "metrics": r.metrics, "safety": safety}  # fmt: skip
        on_drive({"method": "llpl", "iterations": [drive]}, [r.log])  # no "updates": the update runs
        raise KeyboardInterrupt

    monkeypatch.setattr(lifelong, "evolve", drive_then_ctrl_c_in_its_update)
    folder, _ = lineage
    out = tmp_path / "evolve"
    code, text = _run("evolve", "--policy", folder, "--track", _straight_track(tmp_path), "--speed", "8",
                      "--out", out)  # fmt: skip
    flat = " ".join(text.split())
    assert code == 130 and "interrupted during the update after the initial drive: wrote" in flat, text
    assert "initial (policy version 1)" in text and "updating on this drive" in text
    assert (
        json.loads((out / "results.json").read_text())["interrupted"] == "the update after the initial drive"
    )
    assert (out / "drive_0.parquet").stat().st_size > 0
    code, text = _run("evolve", "--policy", folder, "--track", _straight_track(tmp_path), "--out", out)
    assert code == 2 and "holds an earlier run's results" in " ".join(text.split()), text  # nothing mixed


def _straight_track(tmp_path):
    track = tmp_path / "straight.csv"
    track.write_text("x,y\n" + "".join(f"{x},0\n" for x in range(0, 80, 5)))
    return track


@pytest.mark.parametrize(
    ("learned_on", "given", "drives", "note"),
    [
        ("vw_vanagon", None, "vw_vanagon", None),  # the vehicle of the policy's logs, unasked
        ("vw_vanagon", "bmw_320i", "bmw_320i", "the policy learned on vw_vanagon; this drives bmw_320i"),
        ("my_car", None, "bmw_320i", "the policy learned on my_car; this drives bmw_320i (not a preset"),
        (None, None, "bmw_320i", None),  # a policy file from before its vehicle was recorded
        (
            "ford_escort",
            "m=1.3",
            "ford_escort",
            "the policy learned on ford_escort; this drives ford_escort (m x 1.3)",
        ),
    ],
)
def test_simulate_drives_the_vehicle_the_policy_learned_on(tmp_path, rng, learned_on, given, drives, note):
    """Without --vehicle a policy drives the vehicle its logs came from, not always the BMW; a vehicle other
    than that one is said, since the policy's inverse dynamics are then another vehicle's; so is one whose
    parameters --vehicle-scale changed ("given" = "m=1.3")."""
    s = rng.normal([8.0, 0.0, 0.0, 0.0], [2.0, 0.2, 0.3, 0.1], size=(500, 4))
    policy = _policy(0, s)
    if learned_on:
        policy.meta["vehicle"] = learned_on
    policy.save(tmp_path / "p.safetensors")
    out = tmp_path / "run"
    argv = ["simulate", "--track", _straight_track(tmp_path), "--controller", tmp_path / "p.safetensors",
            "--speed", "8", "--out", out]  # fmt: skip
    scale = given and "=" in given
    if given:
        argv += ["--vehicle-scale" if scale else "--vehicle", given]
    code, text = _run(*argv)
    assert code == 0, text
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["vehicle"] == drives and summary["vehicle_scale"] == ({"m": 1.3} if scale else {})
    flat = " ".join(text.split())
    assert (note in flat) if note else ("learned on" not in flat), text
    if scale:
        code, text = _run(*argv[:-2], "--vehicle-scale", "m=-1")
        assert code == 2 and "--vehicle-scale takes comma-separated name=factor pairs" in text, text


def test_evolve_drives_the_vehicle_the_lineage_learned_on(tmp_path, rng, monkeypatch):
    import llpl.learn.lifelong as lifelong

    driven, masses = [], []

    def record_the_vehicle(policy, path, vehicle, *args, **kwargs):
        driven.append(vehicle.name)
        masses.append(vehicle.p.m)
        raise KeyboardInterrupt  # stop before any drive: only the vehicle matters here

    monkeypatch.setattr(lifelong, "evolve", record_the_vehicle)
    s = rng.normal([8.0, 0.0, 0.0, 0.0], [2.0, 0.2, 0.3, 0.1], size=(500, 4))
    demo = Samples(s, 0.05 * rng.normal(size=500), np.arange(500) / 100.0, {"window": 0.3})
    policy = _policy(0, s)
    policy.meta["vehicle"] = "ford_escort"  # as `llpl train` records it from the logs
    new_lineage(policy, demo, tmp_path / "store").close()
    argv = ["evolve", "--policy", tmp_path / "store", "--track", _straight_track(tmp_path), "--speed", "8"]
    code, text = _run(*argv, "--out", tmp_path / "a")
    assert code == 130 and driven == ["ford_escort"] and "learned on" not in text, text
    code, text = _run(*argv, "--vehicle", "vw_vanagon", "--out", tmp_path / "b")
    assert code == 130 and driven[-1] == "vw_vanagon", text
    assert "the policy learned on ford_escort; this drives vw_vanagon" in " ".join(text.split()), text
    code, text = _run(*argv, "--vehicle-scale", "m=1.5", "--out", tmp_path / "c")
    assert code == 130 and driven[-1] == "ford_escort" and masses[-1] == pytest.approx(1.5 * masses[0])
    assert "this drives ford_escort (m x 1.5)" in " ".join(text.split()), text


def test_evolve_reports_the_store_s_incumbent_as_it_is_when_the_run_ends(lineage, tmp_path, monkeypatch):
    """A rollback landing after the loop's last look at the store had been reported as the old incumbent."""
    import llpl.learn.lifelong as lifelong
    from llpl.learn.store import KnowledgeStore

    folder, _ = lineage
    real = lifelong.evolve

    def then_an_operator_rolls_back(*args, **kwargs):
        summary, logs = real(*args, **kwargs)
        with KnowledgeStore(folder) as st:
            st.rollback(1, "by hand, while the run ended")
        return summary, logs

    monkeypatch.setattr(lifelong, "evolve", then_an_operator_rolls_back)
    argv = ("evolve", "--policy", folder, "--track", _straight_track(tmp_path), "--speed", "8",
            "--iterations", "0", "--out", tmp_path / "ev")  # fmt: skip
    code, out = _run(*argv)
    assert code == 0 and "the store's incumbent is version 1" in " ".join(out.split()), out
    assert json.loads((tmp_path / "ev" / "results.json").read_text())["incumbent_version"] == 1
