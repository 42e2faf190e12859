"""Miniatures of every experiment (tiny demonstration, shortened tracks, few iterations, one seed): the
pipeline runs end to end and the results have the documented format; plus hand-computed checks of the
small functions the experiments are made of."""

import json
import math
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from llpl.experiments import (
    common,
    curved_road,
    dlc_revisits,
    field_logs,
    fixed_scenario,
    paper,
    robustness,
    six_epochs,
)
from llpl.files import to_jsonable
from llpl.learn.imitation import ILConfig
from llpl.learn.lifelong import LifelongConfig
from llpl.sim.rollout import rollout

TINY = common.Setup(demo_minutes=1.0, il=ILConfig(max_epochs=3, patience=3, stride=4))
# the tiny 3-epoch policy can leave the lane within about 2 s: update on what it drove, however short
SHORT_DRIVES = LifelongConfig(min_samples=100, holdout_block=0.5)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _json_round_trip(result):
    text = json.dumps(to_jsonable(result))
    return json.loads(text)


# ------------------------------------------------------------------------------------------ hand-computed
def test_reduction_is_the_relative_change_in_percent():
    assert common.reduction(1.0, 4.0) == pytest.approx(-75.0)
    assert common.reduction(3.0, 2.0) == pytest.approx(50.0)
    assert math.isnan(common.reduction(1.0, 0.0))


def test_spread_is_median_quartiles_and_range_without_nans():
    s = common.spread([3.0, 1.0, float("nan"), 2.0, None, 10.0])
    assert (s["median"], s["min"], s["max"], s["n"]) == (2.5, 1.0, 10.0, 4)
    assert s["q1"] == pytest.approx(1.75) and s["q3"] == pytest.approx(4.75)
    assert common.spread([])["n"] == 0


def test_running_mean_and_first_match():
    assert fixed_scenario.running_mean([4.0, 2.0, 0.0]) == [4.0, 3.0, 2.0]
    assert fixed_scenario.first_match([0.5, 0.3, 0.21, 0.2], target=0.2, tol=0.1) == 3
    assert fixed_scenario.first_match([0.5, 0.4], target=0.2, tol=0.1) is None
    # a baseline counts from its 2nd drive: its 1st is the shared initial policy's
    assert fixed_scenario.first_match([0.21, 0.3, 0.2], target=0.2, tol=0.1) == 1
    assert fixed_scenario.first_match([0.21, 0.3, 0.2], target=0.2, tol=0.1, start=2) == 3


def test_share_of_the_ceiling_is_the_updates_reduction_over_the_ceilings():
    assert dlc_revisits.share_of_ceiling(-7.0, -21.7) == pytest.approx(100 * 7.0 / 21.7)  # 32 %
    assert dlc_revisits.share_of_ceiling(-26.3, -21.1) == pytest.approx(124.6, abs=0.1)  # beyond the ceiling
    assert dlc_revisits.share_of_ceiling(0.4, -4.3) == pytest.approx(-9.30, abs=0.01)  # worse: negative
    assert math.copysign(1, dlc_revisits.share_of_ceiling(0.0, -22.5)) == 1  # nothing gained: 0 %, not -0 %
    # a ceiling within MIN_ROOM of the initial policy (or better than it by nothing) bounds no share
    for gained, room in ((-0.5, -0.9), (-1.0, 2.0), (math.nan, -20.0), (-5.0, math.nan)):
        assert math.isnan(dlc_revisits.share_of_ceiling(gained, room))


def test_versions_name_the_machine_and_the_commit_a_result_came_from(tmp_path, monkeypatch):
    v = common.versions()
    assert v["cpu"] and int(v["cores"]) >= 1 and v["torch"].startswith("2.13.0")
    commit = v["commit"]
    assert commit == "unknown" or len(commit.removesuffix("+changes")) == 40
    # installed inside some other repository (a virtual environment in a project): not that one's commit
    installed = tmp_path / "project" / ".venv" / "site-packages" / "llpl" / "experiments"
    installed.mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(tmp_path / "project")], check=True)
    monkeypatch.setattr(common, "__file__", str(installed / "common.py"))
    assert common._commit() == "unknown"


def test_the_code_fingerprint_covers_every_llpl_module_the_code_runs():
    import sys

    sources = common._llpl_sources(*common.INITIAL_POLICY_CODE)
    probe = (f"import sys; import {', '.join(common.INITIAL_POLICY_CODE)}; "
             "print(' '.join(m for m in sys.modules if m.split('.')[0] == 'llpl'))")  # fmt: skip
    ran = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert set(ran.stdout.split()) <= set(sources)  # imports inside functions too: more, never fewer
    assert {"llpl.vehicle.models", "llpl.sim.rollout", "llpl.learn.imitation"} <= set(sources)
    assert "llpl.learn.lifelong" not in sources  # a change to the updates keeps the cached initial policies
    assert len(common.code_fingerprint(*common.INITIAL_POLICY_CODE)) == 16


def test_finished_experiments_are_keyed_by_the_code_that_ran_them_not_by_the_report_s():
    """An edit to a table or a verdict sentence had made --resume run every finished experiment again,
    though `llpl report` rebuilds both from results.json."""
    from llpl.experiments import REPORT_CODE

    sources = common._llpl_sources("llpl.experiments", exclude=REPORT_CODE)
    assert not [m for m in sources if m.startswith("llpl.report") or m == "llpl.experiments.paper"]
    assert {"llpl.experiments", "llpl.experiments.dlc_revisits", "llpl.learn.lifelong"} <= set(sources)
    assert "llpl.report.tables" in common._llpl_sources("llpl.experiments")  # what it had followed


def test_caches_and_finished_experiments_are_keyed_by_their_code(monkeypatch):
    setup_key, bags_key = TINY.key(), field_logs.bags_key(field_logs.FieldConfig(setup=TINY))
    assert TINY.key() == setup_key and replace(TINY, memory_fraction=0.2).key() == setup_key
    assert replace(TINY, demo_minutes=2.0).key() != setup_key
    bags = field_logs.FieldConfig(setup=TINY)
    assert field_logs.bags_key(replace(bags, lifelong=LifelongConfig(road_check=False))) == bags_key
    assert field_logs.bags_key(replace(bags, mass_factor=1.3)) != bags_key  # the logged vehicle
    # how the policies learn from the logs does not record them again: imitation settings, window, demo
    for learning in ({"il": ILConfig(max_epochs=7)}, {"window": 0.2}, {"demo_minutes": 3.0}):
        assert field_logs.bags_key(replace(bags, setup=replace(TINY, **learning))) == bags_key, learning
    assert field_logs.bags_key(replace(bags, setup=replace(TINY, model="st"))) != bags_key  # what records
    monkeypatch.setattr(common, "code_fingerprint", lambda *modules: "other code")
    monkeypatch.setattr(field_logs, "code_fingerprint", lambda *modules: "other code")
    assert TINY.key() != setup_key and field_logs.bags_key(bags) != bags_key


def _counted_robustness(monkeypatch) -> list:
    """`reproduce`'s robustness experiment replaced by one that records the seeds of each run (the list
    returned), with no comparison and no report: what `--resume` runs again, cheaply."""
    import llpl.experiments as experiments
    import llpl.report.html as html

    runs = []

    def robustness_run(config, seeds, cache, progress):
        runs.append(tuple(seeds))
        return {"seeds": list(seeds), "value": len(runs)}

    cfg_class, _ = experiments.EXPERIMENTS["robustness"]
    monkeypatch.setitem(experiments.EXPERIMENTS, "robustness", (cfg_class, robustness_run))
    monkeypatch.setattr(experiments.paper, "compare", lambda results, machine=None: [])
    monkeypatch.setattr(html, "build_report", lambda out, doc: None)
    return runs


def test_reproduce_resume_takes_only_what_an_earlier_run_finished_the_same_way(tmp_path, monkeypatch):
    import llpl.experiments as experiments

    runs = _counted_robustness(monkeypatch)

    def go(seeds=(0,), resume=True, **kw):
        return experiments.reproduce(tmp_path, "quick", seeds, ("robustness",), resume=resume, **kw)

    assert go()["meta"]["resumed"] == {} and len(runs) == 1
    doc = go()  # finished the same way: taken from there
    assert len(runs) == 1 and list(doc["meta"]["resumed"]) == ["robustness"]
    assert doc["results"]["robustness"] == {"seeds": [0], "value": 1}
    go(seeds=(0, 1))  # other seeds
    go(seeds=(0, 1), track=str(_csv_track(tmp_path)))  # another config
    go(seeds=(0, 1), track=str(_csv_track(tmp_path)), resume=False)  # without --resume: run again
    assert len(runs) == 4
    (tmp_path / "robustness" / "run.json").write_text("{trunc")  # an interrupted write: not finished
    go(seeds=(0, 1), track=str(_csv_track(tmp_path)))
    monkeypatch.setattr(experiments, "code_fingerprint", lambda *modules, **kw: "other code")
    go(seeds=(0, 1), track=str(_csv_track(tmp_path)))
    assert len(runs) == 6


def _csv_track(folder):
    fn = folder / "track.csv"
    fn.write_text("x,y\n" + "".join(f"{x},0\n" for x in range(0, 200, 10)))
    return fn


def test_overall_weights_section_means_by_samples():
    rows = [
        {"samples": 100, "completed": True, **dict.fromkeys(curved_road.KEYS, 1.0)},
        {"samples": 300, "completed": True, **dict.fromkeys(curved_road.KEYS, 3.0)},
    ]
    o = curved_road.overall(rows)
    assert o["lateral_mean_abs"] == pytest.approx(2.5)  # (100 * 1 + 300 * 3) / 400
    assert o["lateral_rmse"] == pytest.approx(math.sqrt((100 + 300 * 9) / 400))  # RMS of RMSEs
    assert o["lateral_accel_max"] == 3.0


def test_field_vehicle_keeps_the_wheelbase_and_moves_the_centre_of_gravity_forward():
    setup = common.Setup()
    p = setup.load_vehicle().p
    o = field_logs.field_overrides(setup, field_logs.FieldConfig())
    assert o["a"] + o["b"] == pytest.approx(p.a + p.b)
    assert o["a"] == pytest.approx(p.a - 0.05 * (p.a + p.b))
    assert o["m"] == pytest.approx(1.12 * p.m)


def test_rough_terrain_kicks_only_yaw_rate_and_lateral_velocity():
    disturb = field_logs.rough_terrain(0.01, 0.02)
    x = np.zeros(29)
    kicked = np.array([disturb(0.0, x, np.random.default_rng(i)) for i in range(2000)])
    moved = np.flatnonzero(kicked.std(axis=0) > 0)
    assert list(moved) == [5, 10]
    assert kicked[:, 5].std() == pytest.approx(0.01, rel=0.1)
    assert kicked[:, 10].std() == pytest.approx(0.02, rel=0.1)
    assert np.all(x == 0)  # the plant state passed in is not modified


def test_path_extracted_from_a_constant_turn_has_its_curvature():
    from llpl.types import Log

    t = np.arange(0.0, 40.0, 0.01)
    v, r = 10.0, 0.1  # a 100 m radius circle
    log = Log({"imu": {"t": t, "yaw_rate": np.full_like(t, r), "accel_x": 0 * t, "accel_y": v * r + 0 * t},
               "speed": {"t": t, "speed": np.full_like(t, v)},
               "steering": {"t": t[::10], "angle": np.full(len(t[::10]), 0.03)}})  # fmt: skip
    path = field_logs.extract_path(log, seconds=20.0, smoothing=0.0, start=5.0)
    assert path.length == pytest.approx(v * 20.0, rel=0.02)
    inner = path.kappa[20:-20]
    np.testing.assert_allclose(inner, r / v, rtol=1e-3)


def test_bag_written_by_the_experiment_imports_to_the_same_values(tmp_path, monkeypatch):
    from llpl.types import Log

    ti = np.arange(0.0, 3.0, 0.01) + 1e-4 * np.sin(np.arange(300))  # jittered stamps
    ts = np.arange(0.0, 3.0, 0.1)
    r = 0.2 * np.sin(ti)  # yaw rate [rad/s]; accel_y = v r, as the importer's physics check expects
    log = Log({"imu": {"t": ti, "yaw_rate": r, "accel_x": 0.1 + 0 * ti, "accel_y": (10 + ti) * r},
               "speed": {"t": ti, "speed": 10 + ti},
               "steering": {"t": ts, "angle": 0.01 * ts}})  # fmt: skip
    bag = field_logs.write_bag(log, tmp_path / "bag")
    got = field_logs.import_bag(bag, common.Setup())
    np.testing.assert_allclose(got["imu"]["t"] - field_logs.T0, ti, atol=2e-6)
    np.testing.assert_allclose(got["imu"]["yaw_rate"], r, atol=1e-12)
    np.testing.assert_allclose(got["steering"]["angle"], 0.01 * ts, atol=1e-12)
    np.testing.assert_allclose(got["speed"]["speed"], 10 + ti, atol=1e-12)
    with pytest.raises(FileExistsError):
        field_logs.write_bag(log, bag)
    # published through a folder of its own: when another run sharing the cache publishes the same bag
    # first, this one keeps that bag and drops its own copy instead of failing or mixing the two
    real = field_logs.write_bag

    def another_run_finishes_first(log, folder, **kw):
        real(log, tmp_path / "winner", **kw)
        (tmp_path / "winner").rename(tmp_path / "shared")
        return real(log, folder, **kw)

    field_logs.publish_bag(log, tmp_path / "mine")
    assert (tmp_path / "mine" / "metadata.yaml").exists()
    monkeypatch.setattr(field_logs, "write_bag", another_run_finishes_first)
    field_logs.publish_bag(log, tmp_path / "shared")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "mine", "shared"]
    assert field_logs.import_bag(tmp_path / "shared", common.Setup())["imu"]["t"].size == ti.size


def test_a_plant_breakdown_ends_the_run_as_lost_instead_of_raising(bmw):
    """A plant that leaves its domain (here a kick to 3 rad/s of yaw rate, beyond 2 g) ends the drive as lost
    with `plant_failure` in the log: what the experiments count as a drive that did not complete. (A
    non-finite command is another matter: a bug upstream, refused by the simulation.)"""
    from llpl.sim.rollout import SimConfig
    from llpl.track import double_lane_change

    kicked = []

    def kick(t, x, rng):
        if len(kicked) == 50:
            x[5] += 3.0
        kicked.append(t)
        return x

    r = rollout(double_lane_change(12.0), bmw, lambda obs: 0.0, SimConfig(model="st"), disturbance=kick)
    assert not r.completed and r.log.meta["plant_failure"]
    assert r.steps == 51  # the 51st step's kick broke the plant; the log ends there
    with pytest.raises(ValueError, match="steering command must be finite"):
        rollout(double_lane_change(12.0), bmw, lambda obs: float("nan"), SimConfig(model="ks"))


def test_verdict_matches_or_names_the_cause_from_the_numbers():
    c = paper.CLAIMS[0]  # a reduction, paper -66.76 %
    ok = paper.verdict(c, common.spread([-70.0, -68.0]), {"updates": 2, "accepted": 2, "drives": 3,
                                                          "completed": 3, "initial_error": 0.5})  # fmt: skip
    assert ok[0] == "matches" and "-69.0 %" in ok[1]
    short = paper.verdict(c, common.spread([-5.0]), {"updates": 4, "accepted": 1, "drives": 3, "completed": 3,
                                                     "initial_error": 0.5})  # fmt: skip
    assert short[0] == "short" and "3 of 4 updates were rejected" in short[1]
    diag = {"updates": 4, "accepted": 1, "drives": 3, "completed": 3, "initial_error": 0.5}
    tiny = paper.verdict(c, common.spread([-0.0149]), diag)
    assert "ours: -0.015 % (paper" in tiny[1]  # not "-0.0 %"
    lost = paper.verdict(c, common.spread([10.0]), {"updates": 2, "accepted": 2, "drives": 3, "completed": 1,
                                                    "initial_error": 0.5})  # fmt: skip
    assert "2 of 3 drives lost the path" in lost[1]
    # a worsening is not "little left to learn" (the quick run's road: +25 %, 3 of 6 updates accepted)
    worse = paper.verdict(c, common.spread([25.0]), {"updates": 6, "accepted": 3, "drives": 7, "completed": 7,
                                                     "initial_error": 0.014})  # fmt: skip
    assert worse[0] == "short" and "drove worse than the one it is compared with: 3 of 6" in worse[1]
    assert "little for the updates" not in worse[1] and "falls short because" not in worse[1]
    # a ceiling short of the paper's reduction is the first cause named: no update could have reached it
    base = {"updates": 4, "accepted": 1, "drives": 3, "completed": 3, "initial_error": 0.04}
    capped = paper.verdict(
        c, common.spread([-1.0]), {**base, "ceiling_vs_initial": -4.0, "ceiling_error": 0.038}
    )
    assert capped[0] == "short" and "ceiling" in capped[1] and "0.038 m, -4.0 %" in capped[1]
    assert "holds far less to learn" in capped[1]  # what the ceiling measures, not a bound on every policy
    assert "took" not in capped[1]  # no share measured: none claimed
    shared = {**base, "ceiling_vs_initial": -4.0, "ceiling_error": 0.038, "share_of_ceiling": 25.0}
    took = paper.verdict(c, common.spread([-1.0]), shared)
    assert "-4.0 % against the initial policy; the updates took 25 % of that gain." in took[1]
    reachable = paper.verdict(
        c, common.spread([-1.0]), {**base, "ceiling_vs_initial": -80.0, "ceiling_error": 0.01}
    )
    assert "3 of 4 updates were rejected" in reachable[1]
    # the rejections are named by the check that refused them (the records' `rejected_by`)
    result = {"name": "field_logs", "per_seed": [{"eval": {}, "updates": [
        {"accepted": False, "rejected_by": "closed_loop"},
        {"accepted": False, "rejected_by": "closed_loop"},
        {"accepted": False, "rejected_by": "offline"},
        {"accepted": True, "rejected_by": ""}]}]}  # fmt: skip
    d = paper.diagnostics(result)
    assert d["updates"] == 4 and d["accepted"] == 1
    text = paper.verdict(c, common.spread([-1.0]), d)[1]
    assert "3 of 4 updates were rejected (2 worse in the closed-loop re-drive of the stretch; " in text
    assert "; 1 worse on held-out or memory data)" in text
    # a version the road rolled back (the record of the update after it says so) is named with the rest
    result["per_seed"][0]["updates"][1]["road"] = {"rolled_back": True}
    d = paper.diagnostics(result)
    assert d["rolled_back"] == 1 and d["accepted"] == 1
    text = paper.verdict(c, common.spread([-1.0]), d)[1]
    assert "data), and the road rolled back 1 of the 1 accepted after their next drive, so" in text


# ------------------------------------------------------------------------------------------ miniatures
def test_prepare_caches_the_initial_policy_per_seed(cache):
    first = common.prepare(TINY, 0, cache)
    again = common.prepare(TINY, 0, cache)
    assert again.cached
    np.testing.assert_array_equal(first.demo.s, again.demo.s)
    z = np.zeros((1, 4))
    assert first.policy.predict(z) == pytest.approx(again.policy.predict(z))
    assert len(first.memory(TINY)) == round(0.1 * len(first.demo))


def test_dlc_revisits_runs_the_scheme_its_lifelong_config_names(cache):
    cfg = dlc_revisits.RevisitConfig(
        setup=TINY, revisits=1, perturbation_length=40.0, ceiling_drives=0, other_speeds=(),
        lifelong=replace(SHORT_DRIVES, method="lll"),
    )  # fmt: skip
    r = dlc_revisits.run(cfg, seeds=(0,), cache=cache)
    assert r["method"] == "lll" and r["per_seed"][0]["drives"][0]["update"]["method"] == "lll"
    assert r["summary"]["other_speeds"] == {}  # none asked for: no drives, no table
    from llpl.report.tables import dlc_other_speeds

    assert dlc_other_speeds(r) is None
    from llpl.report.tables import dlc_revisits as revisit_table

    assert "LLL by rehearsal" in revisit_table(r)["title"]  # the report names the scheme that ran
    assert "LLL by A-GEM or rehearsal, the gate's pick" in revisit_table({**r, "update": "best"})["title"]


def test_other_speeds_of_one_policy_change_nothing(cache):
    from llpl.sim.rollout import SimConfig

    cfg = dlc_revisits.RevisitConfig(setup=TINY, other_speeds=(8.0, 15.0))
    p = common.prepare(TINY, 0, cache).policy
    out = dlc_revisits.away(p, p, TINY.load_vehicle(), SimConfig(model=TINY.model), cfg, seed=0)
    assert list(out) == ["8", "15"]
    assert all(o["change"] == 0 and o["initial"] == o["final"] > 0 for o in out.values())
    # each speed is its own drive of the scenario
    assert out["8"]["initial"] != out["15"]["initial"]
    with pytest.raises(ValueError, match="other_speeds"):
        dlc_revisits.RevisitConfig(other_speeds=(0.0,))


def test_dlc_revisits_miniature(cache, tmp_path):
    cfg = dlc_revisits.RevisitConfig(
        setup=TINY,
        revisits=1,
        perturbation_length=40.0,
        ceiling_drives=2,
        lifelong=SHORT_DRIVES,
        other_speeds=(8.0,),
    )
    r = _json_round_trip(dlc_revisits.run(cfg, seeds=(0,), cache=cache))
    # away from the learned speed: the initial and the final policy drove the scenario at 8 m/s
    far = r["per_seed"][0]["other_speeds"]["8"]
    assert far["initial"] > 0 and far["final"] > 0
    assert far["change"] == pytest.approx(100 * (far["final"] / far["initial"] - 1))
    assert r["summary"]["other_speeds"]["8"]["change"]["n"] == 1
    assert r["summary"]["other_speeds"]["8"]["worse"] == int(far["change"] > 0)
    top = r["per_seed"][0]["ceiling"]
    # the ceiling learned from the demonstration plus two drives of the scenario, and drove it
    assert top["drives"] == 2 and top["scenario_samples"] > 0
    assert top["samples"] == top["scenario_samples"] + len(common.prepare(TINY, 0, cache).demo)
    assert top["metrics"]["lateral_mean_abs"] > 0
    assert r["summary"]["ceiling_lateral_mean_abs"]["n"] == 1
    seed0 = r["per_seed"][0]
    share = dlc_revisits.share_of_ceiling(seed0["reduction_last_vs_initial"], seed0["ceiling_vs_initial"])
    assert seed0["share_of_ceiling"] == pytest.approx(share, nan_ok=True)
    assert r["summary"]["share_of_ceiling"]["n"] == int(math.isfinite(share))
    residual = r["per_seed"][0]["drives"][0]["update"]["inverse_residual"]
    assert 0 < residual < 0.5  # rad RMS, within the steering range (the tiny 3-epoch policy is poor)
    assert r["labels"] == ["initial", "revisit 1"]
    d0 = r["per_seed"][0]["drives"][0]
    assert r["method"] == "llpl" and d0["update"]["method"] == "llpl"
    # which epoch the update kept (0: none improved) of how many it ran: rehearsal's schedule, the default
    assert d0["update"]["update"] == "rehearsal"
    assert 0 <= d0["update"]["best_epoch"] <= d0["update"]["epochs_run"] == SHORT_DRIVES.rehearsal.max_epochs
    # the gate's re-drive on its model, kept with the update: candidate and incumbent mean |e_lat|
    if d0["update"]["rejected_by"] not in ("offline", "nothing_kept", "nothing_learned", "outputs"):
        assert d0["update"]["gate_drive"]["candidate"] > 0 and d0["update"]["gate_drive"]["incumbent"] > 0
    assert d0["update"]["screened"] > 0 and set(d0["convergence"]) >= {
        "settling_distance",
        "overshoot",
        "trace",
    }
    assert len(d0["trace"]["s"]) == len(d0["trace"]["e_lat"]) > 10
    assert r["summary"]["lateral_mean_abs"]["initial"]["n"] == 1
    lat = [d["metrics"]["lateral_mean_abs"] for d in r["per_seed"][0]["drives"]]
    assert r["per_seed"][0]["reduction_last_vs_initial"] == pytest.approx(common.reduction(lat[1], lat[0]))
    # the same result as the gap variant: its own report section and figure, and its own paper row
    from llpl.experiments import paper
    from llpl.report.html import build_report

    rows = {row["key"]: row for row in paper.compare({"dlc_gap": r})}
    assert rows["dlc_gap_2nd_vs_initial"]["status"] != "n/a" and rows["dlc_2nd_vs_initial"]["status"] == "n/a"
    doc = {"meta": {"seeds": [0]}, "results": {"dlc_gap": r}, "comparison": list(rows.values())}
    _, md_fn = build_report(tmp_path, doc)
    assert "1b. Double lane change, from a demonstration at 15 and 20 m/s only" in md_fn.read_text()
    assert (tmp_path / "figures" / "dlc_gap.png").stat().st_size > 1000


def test_robustness_miniature(cache, tmp_path):
    from llpl.report.html import build_report

    cfg = robustness.RobustnessConfig(
        setup=TINY, dlc_offsets=(0.0, 0.5), straight_speeds=(5.0, 12.0), straight_length=40.0
    )
    r = _json_round_trip(robustness.run(cfg, seeds=(0,), cache=cache))
    assert r["cases"] == [
        "track from the path",
        "track from 0.5 m off",
        "1 m beside a straight at 5 m/s",
        "1 m beside a straight at 12 m/s",
        "track, servo 0.2 s, dead time 0 ms",
        "track, servo 0.1 s, dead time 50 ms",
    ]
    drives = r["per_seed"][0]["drives"]
    assert [d["case"] for d in drives] == r["cases"] and r["drives"] == 6
    for d in drives:  # what counts as a failure, as the docstring says
        if d["kind"] == "track":
            assert d["failed"] == (not d["completed"] or d["left_lane"])
        else:
            assert d["failed"] == (not d["settled"]) and d["trace"]["e_lat"][0] == pytest.approx(
                1.0, abs=0.05
            )
    assert drives[1]["trace"]["e_lat"][0] == pytest.approx(0.5, abs=0.05)  # the start offset applies
    assert drives[4]["actuator"] == [0.2, 0.0] and drives[5]["actuator"] == [0.1, 0.05]
    assert drives[4]["trace"]["delta"] != drives[0]["trace"]["delta"]  # another plant, another drive
    assert r["failed"] == sum(d["failed"] for d in drives) == r["per_seed"][0]["failed"]
    assert r["summary"]["track from the path"]["failed"] == int(drives[0]["failed"])
    assert r["summary"]["track from the path"]["lateral_mean_abs"]["n"] == 1
    _, md_fn = build_report(tmp_path, {"meta": {"seeds": [0]}, "results": {"robustness": r}})
    assert "1c. Initial policies from an offset and on other plants" in md_fn.read_text()
    assert (tmp_path / "figures" / "robustness.png").stat().st_size > 1000


def test_robustness_refuses_a_negative_actuator_and_a_zero_offset():
    with pytest.raises(ValueError, match="tau"):
        robustness.RobustnessConfig(actuators=((-0.1, 0.0),))
    with pytest.raises(ValueError, match="perturbation"):
        robustness.RobustnessConfig(perturbation=0.0)


def test_reproduce_help_lists_every_experiment():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.experiments import EXPERIMENTS

    out = " ".join(CliRunner().invoke(app, ["reproduce", "--help"], terminal_width=250).output.split())
    assert all(name in out for name in EXPERIMENTS)


def test_the_gap_variants_are_their_experiments_with_a_15_20_demonstration():
    from dataclasses import replace

    from llpl.experiments import EXPERIMENTS, GAP_VARIANTS, configs

    assert dlc_revisits.GAP_SPEEDS == (15.0, 20.0)
    for scale in ("quick", "default"):
        cfgs = configs(scale)
        assert list(cfgs) == list(EXPERIMENTS)
        for gap, source in GAP_VARIANTS.items():
            assert EXPERIMENTS[gap] == EXPERIMENTS[source]
            base = cfgs[source]
            assert cfgs[gap] == replace(base, setup=replace(base.setup, demo_speeds=(15.0, 20.0)))
    assert configs("quick")["six_gap"].iterations == 3  # the quick scale's cuts apply to the variants too


def test_six_epochs_miniature(cache, tmp_path):
    # the gated LLPL lineage trains both candidates; the ungated LLL lineage is the paper's: A-GEM alone
    cfg = six_epochs.SixEpochConfig(setup=TINY, iterations=2, il_retrain=ILConfig(max_epochs=2, stride=8),
                                    lifelong=replace(SHORT_DRIVES, update="best"))  # fmt: skip
    r = _json_round_trip(six_epochs.run(cfg, seeds=(0,), cache=cache))
    assert r["per_seed"][0]["methods"]["lll"][0]["update"] == "agem"
    for m in ("il", "lll", "llpl"):
        rows = r["per_seed"][0]["methods"][m]
        assert [x["iteration"] for x in rows] == [1, 2]
        assert rows[0]["update_seconds"] > 0 and "stored_increment" in rows[0]
        assert len(r["summary"][m]["lateral_rmse"]) == 2
        # per seed, then the median: the table's "samples stored (sum)" and "update time"
        assert r["summary"][m]["stored_sum"]["values"] == [rows[0]["stored_increment"]]
        assert r["summary"][m]["mean_update_seconds"]["values"] == [rows[0]["update_seconds"]]
    il = r["per_seed"][0]["methods"]["il"][0]  # its training as the paper's timing claims name it
    assert il["epochs_run"] >= 1 and il["train_samples"] > 0
    lll = r["per_seed"][0]["methods"]["lll"][0]
    # direct LLL adds a random 10 % of what it trained on to the memory
    assert lll["stored_increment"] == round(0.1 * lll["screened"])
    # the gated lineage keeps the gate's re-drive on its model whenever the gate got that far
    assert lll["gate_drive"] is None
    llpl = r["per_seed"][0]["methods"]["llpl"][0]
    if llpl["rejected_by"] in ("", "closed_loop"):
        assert llpl["gate_drive"]["candidate"] > 0 and llpl["gate_drive"]["incumbent"] > 0
    else:
        assert llpl["gate_drive"] is None
    # a variant's result gets the experiment's table and figure under the variant's own name
    from llpl.report.html import build_report

    _, md_fn = build_report(tmp_path, {"meta": {"seeds": [0]}, "results": {"six_gap": r}})
    # the heading says how many iterations ran (two here, the paper's six)
    assert "2b. Two iterations, from a demonstration at 15 and 20 m/s only" in md_fn.read_text()
    assert (tmp_path / "figures" / "six_gap.png").stat().st_size > 1000


def test_curved_road_miniature(cache):
    cfg = curved_road.CurvedRoadConfig(setup=TINY, sections=("S1", "S2", "S3"), section_fraction=0.06,
                                       ac_steps_per_update=5, lifelong=SHORT_DRIVES)  # fmt: skip
    r = _json_round_trip(curved_road.run(cfg, seeds=(0,), cache=cache))
    assert r["summary"]["sections"] == ["S1", "S2", "S3"]
    for m in curved_road.METHODS:
        rows = r["per_seed"][0]["methods"][m]["sections"]
        assert [x["section"] for x in rows] == ["S1", "S2", "S3"]
    assert len(r["per_seed"][0]["methods"]["llpl"]["updates"]) == 2  # after S1 and S2
    assert len(r["per_seed"][0]["methods"]["actor-critic"]["updates"]) == 2
    # the actor-critic's noise-free drives are a row of their own, right after it: S1 before any update is
    # the initial policy's drive, the IL-only one to the bit; the online S1 has the noise
    assert r["methods"] == ["il-only", "llpl", "actor-critic", curved_road.NO_NOISE, "mpc"]
    by = r["per_seed"][0]["methods"]
    ac, quiet, il = (by[m]["sections"] for m in ("actor-critic", curved_road.NO_NOISE, "il-only"))
    assert [x["section"] for x in quiet] == ["S1", "S2", "S3"]
    assert quiet[0]["lateral_mean_abs"] == il[0]["lateral_mean_abs"] != ac[0]["lateral_mean_abs"]
    assert r["summary"]["methods"][curved_road.NO_NOISE]["completed"] in (0, 1)
    assert set(r["summary"]["reductions"]) >= {
        "overall_lateral",
        "overall_heading",
        "S2_lateral",
        "S3_lateral",
    }
    assert len(r["road"]["spans"]) == 3


def test_fixed_scenario_miniature(cache):
    cfg = fixed_scenario.FixedScenarioConfig(setup=TINY, section_fraction=0.05, iterations=2, ac_iterations=3,
                                             ac_steps_per_update=5)  # fmt: skip
    r = _json_round_trip(fixed_scenario.run(cfg, seeds=(0,), cache=cache))
    s = r["per_seed"][0]["methods"]
    assert len(s["llpl"]["rmse"]) == 2 and len(s["actor-critic"]["rmse"]) == 3
    target = 1.1 * s["llpl"]["rmse"][-1]  # "matches LLPL": the first iteration within 10 % of LLPL's last
    for name, m in s.items():
        at = m["matches_llpl_at"]
        start = 1 if name == "llpl" else 2  # a baseline's 1st drive is the shared initial policy's
        before = m["rmse"][start - 1 :] if at is None else m["rmse"][start - 1 : at - 1]
        assert all(x > target for x in before) and (at is None or m["rmse"][at - 1] <= target)
        assert at is None or at >= start
    assert fixed_scenario.first_match([0.5, 0.3, 0.105, 0.09], 0.1, 0.1) == 3
    assert fixed_scenario.first_match([0.5, 0.3], 0.1, 0.1) is None
    assert s["actor-critic"]["running_mean"][0] == pytest.approx(s["actor-critic"]["rmse"][0])
    # the actor-critic also drives each iteration without its noise: the first such drive is the initial
    # policy's (the actor starts as its copy), so it is the first LLPL and LLL drive to the bit, and it
    # does not add to what the actor learned from (one drive of transitions per update)
    ac = s["actor-critic"]
    assert len(ac["greedy_rmse"]) == 3 and ac["greedy_rmse"][0] == s["llpl"]["rmse"][0] == s["lll"]["rmse"][0]
    assert ac["rmse"][0] != ac["greedy_rmse"][0]  # the online drive has the noise
    per_drive = [row["transitions"] for row in ac["iterations"]]
    assert per_drive[0] == 0 and per_drive[2] == pytest.approx(2 * per_drive[1], rel=0.01)
    summary = r["summary"]["actor-critic"]
    assert (
        summary["greedy_rmse"][-1]["median"] == ac["greedy_rmse"][-1]
        and "greedy_rmse" not in r["summary"]["lll"]
    )
    # the gated lineage keeps the gate's re-drive whenever the gate got that far; the last drive updates none
    first, last = s["llpl"]["iterations"]
    if first["accepted"] is not None and first["rejected_by"] in ("", "closed_loop"):
        assert first["gate_drive"]["candidate"] > 0 and first["gate_drive"]["incumbent"] > 0
    else:
        assert first["gate_drive"] is None
    assert last["gate_drive"] is None


def test_field_logs_miniature(tmp_path, monkeypatch):
    import llpl.learn.gate as gate

    stretches = []  # the gate's closed-loop check re-drives the logged stretch of each update

    def spy(path, *args, **kwargs):
        stretches.append(path)
        return real(path, *args, **kwargs)

    real = gate.closed_loop_check
    monkeypatch.setattr(gate, "closed_loop_check", spy)
    cfg = field_logs.FieldConfig(
        setup=TINY, initial_minutes=0.5, updates=1, update_seconds=15.0, eval_seconds=10.0,
        heldout_seconds=10.0,
    )  # fmt: skip
    r = _json_round_trip(field_logs.run(cfg, seeds=(0,), cache=tmp_path))
    assert len(stretches) == len(r["per_seed"][0]["updates"]) == 1
    assert 100.0 < stretches[0].length < 15.0 * 25.0  # about 15 s of logged driving
    s = r["per_seed"][0]
    assert (tmp_path / s["bags"]["initial"].split("/")[-2] / "initial" / "metadata.yaml").exists()
    assert s["initial_samples"] > 1000 and s["further_samples"] > 500
    assert set(s["eval"]) == {"il", "llpl"} and "synthetic" in r["note"]
    # the held-out path: a log of its own (its own bag), driven by both policies, another road than the first
    assert (tmp_path / s["bags"]["heldout"].split("/")[-2] / "heldout-10s" / "metadata.yaml").exists()
    assert set(s["eval_heldout"]) == {"il", "llpl"}
    held, logged = s["eval_heldout"]["il"], s["eval"]["il"]
    assert math.isfinite(held["lateral_mean_abs"]) and held["lateral_mean_abs"] != logged["lateral_mean_abs"]
    want = 100 * (s["eval_heldout"]["llpl"]["lateral_mean_abs"] / held["lateral_mean_abs"] - 1)
    assert s["reduction_lateral_heldout"] == pytest.approx(want)
    assert r["summary"]["reduction_lateral_heldout"]["n"] == 1
    # the report's table has both evaluations; a result from before the held-out path has the first alone
    from llpl.report.tables import field_logs as field_table

    assert [row[0] for row in field_table(r)["rows"]] == [
        "il", "llpl", "LLPL vs IL [%]",
        "il, held-out path", "llpl, held-out path", "LLPL vs IL, held-out path [%]",
    ]  # fmt: skip
    old = {**r, "per_seed": [{k: v for k, v in s.items() if "heldout" not in k}]}
    assert len(field_table(old)["rows"]) == 3 and "held-out" not in field_table(old)["title"]
    row = next(c for c in paper.compare({"field_logs": old}) if c["key"] == "field_lateral_heldout")
    assert row["status"] == "n/a"
    # the figure draws the held-out drives in a row of their own
    from llpl.report.figures import field_logs_figure

    assert s["heldout_path"]["length"] > 0 and len(s["heldout_path"]["x"]) > 2
    assert len(field_logs_figure(r).axes) == 9 and len(field_logs_figure(old).axes) == 6
    assert len(s["raw"]["t"]) > 100 and len(s["raw"]["steer_t"]) < len(s["raw"]["t"])  # 10 Hz vs 100 Hz


def test_reproduce_demo_speeds_option_sets_the_demonstration_and_refuses_bad_values():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.cli.experiments import _setup

    assert _setup("bmw_320i", "mb", None, "15, 20").demo_speeds == (15.0, 20.0)
    assert _setup("bmw_320i", "mb", None).demo_speeds == common.Setup().demo_speeds
    for bad in ("fast", "10,-5"):
        r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--demo-speeds", bad])
        assert r.exit_code != 0 and "--demo-speeds" in r.output


def test_the_other_speeds_option_reaches_both_dlc_experiments_and_none_turns_the_drives_off():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.experiments import configs

    assert configs()["dlc_gap"].other_speeds == dlc_revisits.RevisitConfig().other_speeds
    cfgs = configs(other_speeds=(9.0, 14.0))
    assert cfgs["dlc_revisits"].other_speeds == cfgs["dlc_gap"].other_speeds == (9.0, 14.0)
    assert configs(other_speeds=())["dlc_gap"].other_speeds == ()
    for bad in ("fast", "10,-5", ","):
        r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--other-speeds", bad])
        assert r.exit_code == 2 and "--other-speeds" in r.output, r.output
    r = CliRunner().invoke(app, ["reproduce", "--only", "nope", "--other-speeds", "none"])
    assert r.exit_code == 2 and "unknown experiment" in r.output  # 'none' itself was accepted


def test_the_drive_vehicle_options_reach_both_dlc_experiments_and_refuse_bad_factors():
    """The revisits drive another vehicle than the demonstration's (`--drive-vehicle`, `--drive-scale`): both
    DLC experiments, only they, and the demonstration stays the setup's."""
    from typer.testing import CliRunner

    from llpl.cli import app, factor_pairs
    from llpl.experiments import configs

    base = common.Setup().load_vehicle()
    assert dlc_revisits.RevisitConfig().driven().p == base.p  # by default the demonstration's vehicle
    cfgs = configs(drive_vehicle="vw_vanagon", drive_scale=(("tire.p_ky1", 0.7),))
    for name in ("dlc_revisits", "dlc_gap"):
        v = cfgs[name].driven()
        assert v.name == "vw_vanagon" and cfgs[name].setup.vehicle == "bmw_320i"
    assert cfgs["dlc_gap"].setup.demo_speeds == dlc_revisits.GAP_SPEEDS
    assert not hasattr(cfgs["six_epochs"], "drive_vehicle")
    heavy = configs(drive_scale=(("m", 1.3),))["dlc_revisits"].driven()
    assert heavy.name == "bmw_320i" and heavy.p.m == pytest.approx(1.3 * base.p.m)
    assert factor_pairs("tire.p_ky1=0.7, m=1.3", "drive-scale") == (("tire.p_ky1", 0.7), ("m", 1.3))
    with pytest.raises(ValueError, match="unknown vehicle parameter"):
        dlc_revisits.RevisitConfig(drive_scale=(("grip", 0.7),))
    with pytest.raises(ValueError, match="finite and > 0"):
        dlc_revisits.RevisitConfig(drive_scale=(("m", 0.0),))
    with pytest.raises(ValueError, match="ceiling_drives must be in"):  # the checks before it still run
        dlc_revisits.RevisitConfig(ceiling_drives=99)
    for bad in ("m", "m=0", "m=heavy", "=1.3"):
        r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--drive-scale", bad])
        assert r.exit_code == 2 and "--drive-scale takes comma-separated name=factor" in r.output, r.output
    r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--drive-scale", "grip=0.7"])
    assert r.exit_code == 2 and "unknown vehicle parameter(s): grip" in r.output, r.output


def test_the_update_option_reaches_every_lifelong_lineage_and_refuses_unknown_ones():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.experiments import configs

    cfgs = configs(update="agem")
    lineages = {n: c.lifelong.update for n, c in cfgs.items() if hasattr(c, "lifelong")}
    assert len(lineages) == len(cfgs) - 1 and set(lineages.values()) == {"agem"}  # all but robustness
    assert {c.lifelong.update for c in configs().values() if hasattr(c, "lifelong")} == {"rehearsal"}
    r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--update", "replay"])
    assert r.exit_code == 2 and "--update must be one of agem, rehearsal" in r.output


def test_reproduce_without_the_gate_runs_every_lineage_as_the_paper_s_algorithm_1():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.experiments import configs

    lineages = [c.lifelong for c in configs(gate=False).values() if hasattr(c, "lifelong")]
    assert len(lineages) == len(configs()) - 1  # all but robustness
    assert all(not c.use_gate and not c.select_epoch and c.update == "agem" for c in lineages)
    assert all(c.lifelong.use_gate for c in configs().values() if hasattr(c, "lifelong"))
    # an update given with --no-gate is that update, ungated (the paper's baselines stay A-GEM)
    ungated = [c.lifelong for c in configs(update="rehearsal", gate=False).values() if hasattr(c, "lifelong")]
    assert all(not c.use_gate and c.update == "rehearsal" for c in ungated)
    with pytest.raises(ValueError, match="needs the gate"):
        configs(update="best", gate=False)
    r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--update", "best", "--no-gate"])
    assert r.exit_code == 2 and "needs the gate" in r.output


# ------------------------------------------------------------------------------------------ audit fixes
def _road_csv(folder):
    fn = folder / "road.csv"
    fn.write_text("x,y,section\n" + "".join(f"{x},0,{'A' if x < 200 else 'B'}\n" for x in range(0, 400, 10)))
    return fn


def test_a_road_s_first_section_is_the_fixed_scenario_at_every_scale(tmp_path):
    from llpl.experiments import SCALES, configs

    road = _road_csv(tmp_path)
    assert {configs(scale, road=str(road))["fixed_scenario"].section for scale in SCALES} == {"A"}
    assert {configs(scale)["fixed_scenario"].section for scale in SCALES} == {"S4"}  # the curved road's


def test_demo_minutes_given_is_the_length_at_every_scale_and_bad_values_are_refused():
    from typer.testing import CliRunner

    from llpl.cli import app
    from llpl.experiments import configs

    assert configs("quick")["dlc_revisits"].setup.demo_minutes == 3.0  # the quick scale's, not asked for
    assert configs("quick", demo_minutes=10.0)["dlc_revisits"].setup.demo_minutes == 10.0  # asked for: kept
    assert configs("default", demo_minutes=0.5)["six_gap"].setup.demo_minutes == 0.5
    with pytest.raises(ValueError, match="demo_minutes must be finite and > 0"):
        configs(demo_minutes=0.0)
    for bad in ("0", "-1", "nan", "inf"):
        r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--demo-minutes", bad])
        assert r.exit_code == 2 and "--demo-minutes must be finite and > 0" in r.output, (bad, r.output)
    for bad in ("nan", "10,inf"):
        r = CliRunner().invoke(app, ["reproduce", "--only", "dlc_revisits", "--demo-speeds", bad])
        assert r.exit_code == 2 and "--demo-speeds must be finite and > 0" in r.output, (bad, r.output)


def test_resume_runs_again_when_the_track_file_changed_or_its_record_lacks_a_field(tmp_path, monkeypatch):
    """The config holds the track file's name only: an edited file at the same path is another input."""
    import llpl.experiments as experiments

    runs = _counted_robustness(monkeypatch)
    track = _csv_track(tmp_path)

    def go():
        return experiments.reproduce(tmp_path, "quick", (0,), ("robustness",), resume=True, track=str(track))

    go()
    assert list(go()["meta"]["resumed"]) == ["robustness"] and len(runs) == 1
    track.write_text(track.read_text() + "200,0\n")  # the same path, another track
    assert go()["meta"]["resumed"] == {} and len(runs) == 2
    assert list(go()["meta"]["resumed"]) == ["robustness"] and len(runs) == 2
    run = json.loads((tmp_path / "robustness" / "run.json").read_text())
    for field in ("seconds", "finished"):  # a record without it is not a finished run: run again
        (tmp_path / "robustness" / "run.json").write_text(
            json.dumps({k: v for k, v in run.items() if k != field})
        )
        assert go()["meta"]["resumed"] == {}
    assert len(runs) == 4
    with pytest.raises(ValueError, match="run.json: field 'seconds' missing or not a number"):
        experiments._check_run({**run, "seconds": "1 s"}, tmp_path / "run.json")


def test_a_prepare_cache_is_read_only_whole_and_keyed_by_the_module_that_prepares(tmp_path, monkeypatch):
    first = common.prepare(TINY, 0, tmp_path)
    folder = next(tmp_path.glob("initial-*/seed-0"))
    assert sorted(p.name for p in folder.iterdir()) == sorted(common.PREPARED_FILES)  # no temporary left
    assert common.prepare(TINY, 0, tmp_path).cached
    # an incomplete folder (a run killed while writing it): a miss, trained and written again
    (folder / "il.json").unlink()
    again = common.prepare(TINY, 0, tmp_path)
    assert not again.cached and (folder / "il.json").exists()
    assert again.il_stats["val_mse"] == first.il_stats["val_mse"]  # the same training, not another
    (folder / "demo.npz").write_bytes(b"not a zip")  # unreadable: a miss too, not an error
    assert not common.prepare(TINY, 0, tmp_path).cached and common.prepare(TINY, 0, tmp_path).cached
    key = TINY.key()
    monkeypatch.setattr(common, "_own_source_hash", lambda: "another prepare()")
    assert TINY.key() != key


def test_the_sweep_runs_the_paper_s_baselines_ungated_as_the_experiments_do(monkeypatch):
    from llpl.experiments import sweep

    seen = {}

    class Stop(Exception):
        pass

    def updater(prepared, setup, method, lifelong, seed):
        seen[method] = lifelong
        raise Stop

    monkeypatch.setattr(sweep, "prepare", lambda setup, seed, cache: None)
    monkeypatch.setattr(sweep, "lifelong_updater", updater)
    plain = to_jsonable(sweep.SweepConfig(setup=TINY))
    for method in ("llpl", "lll", "il"):
        with pytest.raises(Stop):
            sweep.cell(plain, method, 0, "bmw_320i", "dlc", None)
    assert seen["llpl"] is None  # the gated default, LifelongConfig()
    for method in ("lll", "il"):
        assert not seen[method].use_gate and seen[method].update == "agem" and not seen[method].road_check
    with pytest.raises(ValueError, match="iterations must be an integer >= 0"):
        sweep.SweepConfig(iterations=-1)
    with pytest.raises(ValueError, match="at least one seed"):
        sweep.SweepConfig(seeds=())


def test_llpl_sweep_refuses_negative_iterations_and_no_seeds():
    from typer.testing import CliRunner

    from llpl.cli import app

    for argv in (["--iterations", "-1"], ["--seeds", "0"]):
        r = CliRunner().invoke(app, ["sweep", "--local", *argv])
        assert r.exit_code == 2 and "--seeds must be >= 1 and --iterations >= 0" in r.output, r.output
