"""The lifelong loop (Algorithm 1): an update end to end through knowledge evaluation, A-GEM, gate, store."""

import numpy as np
import pytest
import torch

from llpl.data.features import Samples
from llpl.learn.agem import AgemConfig
from llpl.learn.gate import REJECTED_BY
from llpl.learn.imitation import ILConfig, train_il
from llpl.learn.lifelong import (
    LifelongConfig,
    LifelongController,
    ObservationRecorder,
    Updater,
    UpdateResult,
    new_lineage,
)
from llpl.policy.controller import PolicyController
from llpl.policy.mlp import Policy
from llpl.types import Observation

L, T = 2.58, 0.3


def _arcs(n, rng, t0=0.0, sign=1.0):
    """Kinematic-bicycle steady arcs (see test_imitation); sign=-1 gives labels that contradict them."""
    v = rng.uniform(8, 16, n)
    delta = rng.uniform(-0.06, 0.06, n)
    r = v * np.tan(delta) / L
    s = np.column_stack([v, r, v * T * r * T / 2, r * T])
    return Samples(s, sign * delta, t0 + np.arange(n) * 0.01, {"window": T})


@pytest.fixture(scope="module")
def rough_policy():
    # an under-trained imitation policy: room for an update to improve it
    demo = _arcs(3000, np.random.default_rng(0))
    pol, _ = train_il(demo, ILConfig(max_epochs=2, lr=1e-3), torch.Generator().manual_seed(0), steer_max=0.5)
    return pol, demo


def _updater(pol, demo, folder, method="llpl", epochs=15, **settings):
    from llpl.learn.lifelong import open_lineage

    new_lineage(pol.copy(), demo, folder, 0.1, np.random.default_rng(0)).close()
    store, policy = open_lineage(folder)  # the updater starts from the store's incumbent
    cfg = LifelongConfig(method=method, agem=AgemConfig(epochs=epochs, lr=1e-3), **settings)
    return Updater(policy, store.memory(), cfg, torch.Generator().manual_seed(0), store, demo), store


def test_an_update_on_consistent_data_is_accepted_and_committed_as_the_new_incumbent(rough_policy, tmp_path):
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    m0 = len(store.memory())
    res = up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))  # 16 s of data at 100 Hz
    rec = res.record
    assert res.accepted and rec["rejected_by"] == "", rec["gate_reasons"]
    assert rec["screened"] + rec["heldout"] == rec["samples"] == 1600 and 0 < rec["kept"] <= rec["screened"]
    vid, _, _ = store.incumbent()
    assert vid == res.version == 2 and up.policy is res.policy
    assert len(store.memory()) == rec["memory_size"] >= m0
    assert [u["decision"] for u in store.updates()] == ["init", "accepted"]
    # each version's metrics: the imitation's validation for the first, its gate's MSEs for the update
    first, second = (v["metrics"] for v in store.versions())
    assert first["val_mse"] == pol.meta["il"]["val_mse"] and first["train_samples"] > 0
    held, mem = rec["gate"]["held-out"], rec["gate"]["memory"]
    assert second == {"heldout_mse": held["mse_candidate"], "heldout_mse_parent": held["mse_incumbent"],
                      "memory_mse": mem["mse_candidate"],
                      "memory_mse_parent": mem["mse_incumbent"]}  # fmt: skip
    # what the policy learned from grew by the kept data: the coverage cells of the out-of-distribution flag
    old, new = pol.normaliser.cells, res.policy.normaliser.cells
    assert len(new) > len(old) and {tuple(c) for c in old} <= {tuple(c) for c in new}
    np.testing.assert_array_equal(Policy.from_bytes(store.incumbent()[1]).normaliser.cells, new)
    store.close()


def test_an_update_on_contradicting_labels_is_rejected_and_the_incumbent_stays(rough_policy, tmp_path):
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", method="lll", epochs=30)
    before = up.policy
    s_probe = demo.s[:20]
    out_before = before.predict(s_probe)
    res = up.update(_arcs(1600, np.random.default_rng(2), t0=100.0, sign=-1.0))
    assert not res.accepted and res.record["gate_reasons"]
    assert res.record["rejected_by"] in (*REJECTED_BY, "nothing_learned")
    assert up.policy is before and store.incumbent()[0] == 1
    np.testing.assert_array_equal(before.predict(s_probe), out_before)  # trained on a copy, never in place
    assert store.updates()[-1]["decision"] == "rejected"
    store.close()


def test_the_gate_judges_with_the_settings_of_a_config_file(rough_policy, tmp_path, monkeypatch):
    """`[lifelong.gate]` of `llpl evolve --config` reaches the gate; the keys it leaves out keep the lineage's
    defaults."""
    from llpl import config
    from llpl.learn import lifelong

    fn = tmp_path / "c.toml"
    fn.write_text("[lifelong]\nmethod = 'llpl'\n[lifelong.agem]\nepochs = 15\nlr = 1e-3\n"
                  "[lifelong.gate]\nmemory_rel_tol = 0.5\n")  # fmt: skip
    cfg = config.load_config(fn, config.learn_schema())["lifelong"]
    seen = []
    real = lifelong.evaluate_gate

    def spy(*args, **kwargs):
        seen.append(kwargs["config"])
        return real(*args, **kwargs)

    monkeypatch.setattr(lifelong, "evaluate_gate", spy)
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    up.config = cfg
    up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))
    store.close()
    default = LifelongConfig().gate
    assert len(seen) == 1 and seen[0].memory_rel_tol == 0.5
    assert seen[0].slice_abs_tol == default.slice_abs_tol and seen[0].memory_abs_tol == default.memory_abs_tol


def test_rehearsal_trains_on_the_memory_and_the_kept_data_and_goes_through_the_gate(rough_policy, tmp_path):
    from dataclasses import replace

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    schedule = ILConfig(max_epochs=5, patience=5, block=2.0)
    up.config = replace(up.config, update="rehearsal", rehearsal=schedule)
    memory, before = up.memory, up.policy

    def mse(p):
        return float(np.mean((p.predict(memory.s) - memory.delta) ** 2))

    res = up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))
    rec = res.record
    assert res.accepted, rec["gate_reasons"]
    # eq. (8) ran on M_{i-1} plus the kept data (not A-GEM on the kept data alone), epochs counted from 1
    assert rec["fit"]["samples"] == len(memory.delta) + rec["kept"] and rec["fit"]["best_epoch"] >= 1
    assert "projections" not in rec["fit"]
    # the under-trained incumbent's memory error falls: the memory is trained on, not only protected
    assert mse(res.policy) < 0.5 * mse(before)
    assert store.incumbent()[0] == res.version == 2
    # the stored version does not carry its parent's number (the store gives it one when it commits)
    assert store.versions()[-1]["meta"]["version"] is None and store.versions()[-1]["meta"]["parent"] == 1
    assert res.policy.meta["version"] == 2
    store.close()
    with pytest.raises(ValueError, match="update must be one of"):
        LifelongConfig(update="replay")


@pytest.mark.parametrize("refuse", ["", "rehearsal"])
def test_update_best_trains_both_candidates_and_keeps_the_gate_s_best(rough_policy, tmp_path, refuse):
    from dataclasses import replace

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    up.config = replace(up.config, update="best", rehearsal=ILConfig(max_epochs=5, patience=5, block=2.0))
    lateral = {"agem": 0.02, "rehearsal": 0.01}  # the closed-loop drive: rehearsal's drives better ...
    judged = []

    def closed_loop(candidate, incumbent):
        how = candidate.meta["update"]
        judged.append(how)
        ok = how != refuse  # ... unless it is refused
        drive = {"lateral_mean_abs": lateral[how]}
        return ok, {
            "candidate": drive,
            "incumbent": {"lateral_mean_abs": 0.03},
            "reason": "" if ok else "worse",
        }

    up.closed_loop = closed_loop
    res = up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))
    rec = res.record
    kept = "agem" if refuse == "rehearsal" else "rehearsal"
    assert res.accepted and rec["update"] == kept == res.policy.meta["update"], rec["gate_reasons"]
    assert sorted(judged) == ["agem", "rehearsal"]  # each candidate went through the gate on its own
    verdicts = {c["update"]: (c["accepted"], c["closed_loop_lateral"]) for c in rec["candidates"]}
    assert verdicts == {"agem": (True, 0.02), "rehearsal": (refuse != "rehearsal", 0.01)}
    # the kept one is the incumbent in memory and in the store
    assert up.policy is res.policy and store.incumbent()[0] == res.version == 2
    from llpl.policy.mlp import Policy

    stored = Policy.from_bytes(store.incumbent()[1], "store")
    assert stored.meta["update"] == kept
    np.testing.assert_array_equal(stored.predict(demo.s[:50]), res.policy.predict(demo.s[:50]))
    store.close()


def test_the_gate_holds_out_a_holdout_fraction_of_the_drive_and_the_candidate_trains_on_the_rest(
    rough_policy, tmp_path
):
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", epochs=2, holdout_fraction=0.2, holdout_block=2.0)
    rec = up.update(_arcs(2000, np.random.default_rng(1), t0=100.0)).record  # 20 s: ten 2 s blocks
    # two of the ten blocks held out (+-2 samples: where the float clock puts a block's edge), eight screened
    assert rec["heldout"] == pytest.approx(400, abs=2) and rec["screened"] == 2000 - rec["heldout"]
    assert rec["gate"]["held-out"]["n"] == rec["heldout"]
    store.close()


def test_lll_adds_a_random_tenth_of_each_execution_to_the_memory(rough_policy, tmp_path):
    pol, demo = rough_policy
    cfg = LifelongConfig(method="lll", use_gate=False, agem=AgemConfig(epochs=1))
    from llpl.learn.knowledge import initial_memory

    mem = initial_memory(demo, fraction=0.1, rng=np.random.default_rng(0))
    up = Updater(pol.copy(), mem, cfg, torch.Generator().manual_seed(0))
    res = up.update(_arcs(1000, np.random.default_rng(3), t0=50.0))
    assert res.accepted and res.record["memory_size"] == len(mem) + 100


def test_il_method_retrains_on_demonstration_plus_everything_driven(rough_policy):
    pol, demo = rough_policy
    cfg = LifelongConfig(method="il", use_gate=False, il=ILConfig(max_epochs=2))
    from llpl.learn.knowledge import initial_memory

    up = Updater(
        pol.copy(), initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0), demo=demo
    )
    up.update(_arcs(800, np.random.default_rng(4), t0=50.0))
    res = up.update(_arcs(800, np.random.default_rng(5), t0=70.0))
    assert res.record["fit"]["samples"] == len(demo) + 2 * res.record["screened"]


def test_an_il_retraining_best_at_its_first_epoch_goes_to_the_gate(rough_policy, monkeypatch):
    # train_il counts epochs from 0: its best epoch 0 is a trained candidate, not "nothing learned"
    import llpl.learn.lifelong as lifelong
    from llpl.learn.knowledge import initial_memory

    real = lifelong.train_il

    def first_epoch_best(*args, **kwargs):
        policy, stats = real(*args, **kwargs)
        return policy, {**stats, "best_epoch": 0}

    monkeypatch.setattr(lifelong, "train_il", first_epoch_best)
    pol, demo = rough_policy
    cfg = LifelongConfig(method="il", il=ILConfig(max_epochs=2))
    up = Updater(
        pol.copy(), initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0), demo=demo
    )
    rec = up.update(_arcs(1600, np.random.default_rng(4), t0=50.0)).record
    assert rec["rejected_by"] != "nothing_learned" and "held-out" in rec["gate"], rec["gate_reasons"]


def _obs(t, steer, section=0, speed=10.0):
    return Observation(
        t, 0.0, 0.0, 0.0, speed, 0.01, 0.0, 0.0, steer, 0.0, 0.0, 0.0, 0.0, 10.0, section, 0, None
    )


def test_recorder_keeps_each_10hz_steering_sample_once():
    rec = ObservationRecorder()
    for k in range(100):  # 1 s at 100 Hz; the steering sensor changes every 10 steps
        rec.add(_obs(k * 0.01, 0.001 * (k // 10)))
    log = rec.log()
    assert len(log["imu"]["t"]) == 100 and len(log["steering"]["t"]) == 10
    np.testing.assert_allclose(log["steering"]["t"], np.arange(10) * 0.1)
    assert len(rec) == 0


class _Ctrl:
    class policy:  # noqa: N801 (stands in for a Policy: only its window is read)
        window = 0.3

    def __call__(self, obs):
        return 0.0

    def reset(self):
        pass


class _CountingUpdater:
    # only when updates fire matters here (no gate: so few samples could not be split for one)
    config = LifelongConfig(t_update=2.0, min_samples=10, update_at_sections=True, use_gate=False)
    policy = _Ctrl.policy

    def __init__(self):
        self.calls = []
        self.starts = []  # the first sample's time of each update [s]

    def update(self, data):
        self.calls.append(len(data))
        self.starts.append(float(data.t[0]))
        return UpdateResult(False, None, self.policy, {})


def test_updates_fire_when_t_update_has_elapsed_and_at_section_boundaries():
    up = _CountingUpdater()
    lc = LifelongController(_Ctrl(), up)
    for k in range(500):  # 5 s, a section boundary at 1.5 s
        t = k * 0.01
        lc(_obs(t, 0.0, section=0 if t < 1.5 else 1))
    # boundary at 1.5 s, then t_update at 3.5 s: two updates. The data runs from the first to the last
    # 10 Hz steering sample (0 ... 1.4 s, then 1.5 ... 3.4 s), minus one window (0.3 s), at 100 Hz
    assert up.calls == pytest.approx([111, 161], abs=1)  # +-1: where the float clock falls


def test_judge_and_close_wait_for_an_update_in_flight_up_to_a_timeout():
    """judge() had waited for a running update without a bound (close() had the timeout)."""
    import threading

    release = threading.Event()

    class Slow(_CountingUpdater):
        def update(self, data):
            release.wait(10.0)
            return super().update(data)

        def judge(self, drive):
            return {"rolled_back": False}

    up = Slow()
    lc = LifelongController(_Ctrl(), up, background=True)
    for k in range(250):  # 2.5 s: the update at 2 s starts in the background and blocks
        lc(_obs(k * 0.01, 0.0))
    assert lc._busy()
    for call in (lc.judge, lc.close):
        with pytest.raises(TimeoutError, match="still runs after 0.05 s"):
            call(timeout=0.05)
    release.set()
    assert lc.judge(timeout=10.0) == {"rolled_back": False} and up.calls and not lc._busy()


def test_with_update_at_sections_off_a_section_boundary_starts_no_update():
    from dataclasses import replace

    up = _CountingUpdater()
    up.config = replace(up.config, update_at_sections=False)
    lc = LifelongController(_Ctrl(), up)
    for k in range(500):  # the same 5 s and boundary at 1.5 s as above
        t = k * 0.01
        lc(_obs(t, 0.0, section=0 if t < 1.5 else 1))
    # t_update alone: at 2 s and 4 s, each 0 ... 1.9 s (2.0 ... 3.9 s) of steering minus one window, not
    # the boundary's 111 samples first
    assert up.calls == pytest.approx([161, 161], abs=1)
    assert up.starts == pytest.approx([0.0, 2.0])


def test_a_50hz_control_loop_collects_as_much_driving_before_an_update():
    up = _CountingUpdater()
    lc = LifelongController(_Ctrl(), up)
    for k in range(250):  # the same 5 s and boundary, at 50 Hz: the thresholds count seconds, not steps
        t = k * 0.02
        lc(_obs(t, 0.0, section=0 if t < 1.5 else 1))
    assert up.calls == pytest.approx([111, 161], abs=2)  # the samples are on the features' 100 Hz grid


def test_the_recorder_keeps_the_imu_accelerations():
    rec = ObservationRecorder()
    for k in range(20):
        rec.add(_obs(k * 0.01, 0.0)._replace(accel_x=0.1 * k, accel_y=-0.2))
    imu = rec.log()["imu"]
    np.testing.assert_allclose(imu["accel_x"], 0.1 * np.arange(20))
    np.testing.assert_allclose(imu["accel_y"], -0.2)


def test_background_update_publishes_a_complete_policy_and_leaves_the_incumbent_intact(rough_policy, bmw):
    pol, demo = rough_policy
    from llpl.learn.knowledge import initial_memory

    incumbent = pol.copy()
    probe = demo.s[:10]
    out = incumbent.predict(probe)
    cfg = LifelongConfig(method="llpl", use_gate=False, agem=AgemConfig(epochs=3), min_samples=10)
    up = Updater(incumbent, initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0))
    lc = LifelongController(PolicyController(incumbent, bmw), up, background=True)
    rec = lc.recorder
    for k in range(600):
        rec.add(_obs(k * 0.01, 0.02 * np.sin(k * 0.01)))
    lc.flush()
    lc.join(60)
    assert lc.results and lc.results[0].accepted
    assert lc.controller.policy is lc.results[0].policy is not incumbent
    np.testing.assert_array_equal(incumbent.predict(probe), out)


def _drive_with_a_nan(lc, n=600, nan_at=300):
    """n steps at 100 Hz into the lifelong controller, the IMU's yaw rate NaN at one of them (a dropout)."""
    from llpl.track import double_lane_change

    path = double_lane_change(10.0, 1.8)  # straight for the first 6 s at 10 m/s
    commands = []
    for k in range(n):
        t = k * 0.01
        obs = _obs(t, 0.02 * np.sin(t))._replace(x=10.0 * t, s=10.0 * t, path=path)
        commands.append(lc(obs._replace(yaw_rate=np.nan) if k == nan_at else obs))
    return np.array(commands)


def test_a_nan_from_a_sensor_costs_its_samples_not_the_update(rough_policy, bmw, tmp_path):
    """The safety filter holds the command at the NaN step; the recorder leaves that step out and counts
    it, and the update of the stretch runs on the rest (it had raised out of the control step)."""
    pol, demo = rough_policy
    from llpl.learn.knowledge import initial_memory

    cfg = LifelongConfig(
        method="llpl", use_gate=False, agem=AgemConfig(epochs=2), min_samples=10, t_update=5.0
    )
    up = Updater(pol.copy(), initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0))
    lc = LifelongController(PolicyController(up.policy, bmw), up)
    commands = _drive_with_a_nan(lc)
    assert np.isfinite(commands).all() and lc.controller.safety.counts["nan"] == 1
    assert len(lc.results) == 1
    rec = lc.results[0].record
    assert rec["nonfinite"] == 1 and rec["samples"] > 450 and "update failed" not in str(rec)
    # and the store's history row says so too
    up, store = _updater(pol, demo, tmp_path / "ks", epochs=2, use_gate=False, min_samples=10, t_update=5.0)
    lc = LifelongController(PolicyController(up.policy, bmw), up)
    _drive_with_a_nan(lc)
    assert store.updates()[-1]["record"]["nonfinite"] == 1
    store.close()


def test_a_stretch_the_sensor_gaps_leave_too_short_is_recorded_as_skipped_not_dropped(
    rough_policy, bmw, tmp_path
):
    """A dropout of 0.1 s every 0.4 s: the span promised min_samples, but few windows lie between the gaps.
    The stretch is refused as "skipped" with its reason, in the results and the store's history (it used
    to vanish without a record)."""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", epochs=2, min_samples=300, t_update=5.0)
    lc = LifelongController(PolicyController(up.policy, bmw), up)
    from llpl.track import double_lane_change

    path = double_lane_change(10.0, 1.8)
    for k in range(600):
        t = k * 0.01
        obs = _obs(t, 0.02 * np.sin(t))._replace(x=10.0 * t, s=10.0 * t, path=path)
        lc(obs._replace(yaw_rate=np.nan) if k % 40 >= 30 else obs)
    assert len(lc.results) == 1
    rec = lc.results[0].record
    assert not lc.results[0].accepted and rec["rejected_by"] == "skipped" and rec["nonfinite"] >= 100
    assert rec["samples"] < 300
    assert "fewer than min_samples 300" in rec["gate_reasons"][0]
    row = store.updates()[-1]
    assert row["decision"] == "rejected" and "min_samples 300" in row["reasons"][0]
    store.close()


def test_an_update_that_fails_is_recorded_and_warned_about_and_the_loop_steers_on(rough_policy, bmw):
    pol, demo = rough_policy
    from llpl.learn.knowledge import initial_memory

    cfg = LifelongConfig(method="llpl", use_gate=False, min_samples=10, t_update=2.0)
    up = Updater(pol.copy(), initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0))

    def broken(data):
        raise OSError("disk full")

    up.update = broken
    lc = LifelongController(PolicyController(up.policy, bmw), up)
    with pytest.warns(RuntimeWarning, match="lifelong update failed.*disk full"):
        commands = _drive_with_a_nan(lc, nan_at=-1)
    assert np.isfinite(commands).all() and len(lc.results) == 2
    r = lc.results[0]
    assert not r.accepted and r.version is None and r.policy is up.policy is lc.controller.policy
    assert r.record["rejected_by"] == "error" and "disk full" in r.record["gate_reasons"][0]
    assert r.record["t_start"] == 0.0
    # with the fields every record has, so what prints and stores records prints and stores it too
    from llpl.cli.learn import update_line

    assert r.record["kept"] == 0 and r.record["memory_size"] == len(up.memory)
    assert "kept 0" in update_line(r.record) and "update failed: OSError('disk full')" in update_line(
        r.record
    )


def test_a_rollback_while_an_update_trains_wins_over_its_candidate(rough_policy, tmp_path):
    """The operator rolls back while an update trains: its candidate, trained from the version rolled away
    from, is not committed; the updater continues from the store's incumbent. (A rollback between updates
    is followed before the next one trains: the test above.)"""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    first = up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))
    assert first.accepted and first.version == 2
    train = up._candidate

    def rollback_meanwhile(*args, **kwargs):
        out = train(*args, **kwargs)
        store.rollback(1, "ops")
        return out

    up._candidate = rollback_meanwhile
    res = up.update(_arcs(1600, np.random.default_rng(2), t0=200.0))
    up._candidate = train
    assert not res.accepted and res.version is None and res.record["rejected_by"] == "store"
    assert "trained from version 2" in res.record["gate_reasons"][0]
    vid, data, _ = store.incumbent()
    assert vid == 1 and res.policy is up.policy and up.policy.meta["version"] == 1
    stored = Policy.from_bytes(data).tensors()
    assert all(np.array_equal(v, stored[k]) for k, v in up.policy.tensors().items())
    assert len(up.memory) == len(store.memory(1))
    assert [u["decision"] for u in store.updates()] == ["init", "accepted", "rollback", "rejected"]
    assert [v["status"] for v in store.versions()] == ["incumbent", "rolled-back"]
    again = up.update(_arcs(1600, np.random.default_rng(3), t0=300.0))  # from version 1 now: committed
    assert again.accepted and again.version == 3
    assert store.versions()[-1]["parent"] == 1 == again.policy.meta["parent"]
    store.close()


def test_the_closed_loop_check_simulates_a_model_of_the_vehicle_not_the_plant(monkeypatch, rough_policy, bmw):
    """With the plant's own model and seed, the check's drive of the incumbent was, bit for bit, the next
    evaluation drive. It simulates GATE_MODEL (or the one asked for) with the plant's actuator and sensors."""
    import importlib

    from llpl.learn.gate import GATE_MODEL, closed_loop_check
    from llpl.learn.lifelong import EvolveConfig
    from llpl.sim.rollout import SimConfig
    from llpl.sim.sensors import SensorConfig

    sim_rollout = importlib.import_module("llpl.sim.rollout")
    seen = []

    class Result:
        completed, metrics = True, {"all": {"lateral_mean_abs": 0.01, "left_lane": False}}

    def fake_rollout(path, vehicle, ctrl, sim_config, seed=0, s_start=0.0, s_end=None):
        seen.append(sim_config)
        return Result()

    monkeypatch.setattr(sim_rollout, "rollout", fake_rollout)
    plant = SimConfig(model="mb", dt=0.01, sensors=SensorConfig.field_grade())
    pol, _ = rough_policy
    assert GATE_MODEL == "st" and EvolveConfig().gate_model == GATE_MODEL
    closed_loop_check("path", bmw, plant, 0)(pol.copy(), pol)
    closed_loop_check("path", bmw, plant, 0, model="std")(pol.copy(), pol)
    assert [c.model for c in seen] == ["st", "st", "std", "std"]
    assert all(c.dt == 0.01 and c.sensors == plant.sensors and c.actuator == plant.actuator for c in seen)
    with pytest.raises(ValueError, match="unknown vehicle model 'xx'"):
        EvolveConfig(gate_model="xx")


def test_closed_loop_check_rule_and_one_drive_per_policy(monkeypatch, rough_policy, bmw):
    """The rule: lost or off the lane only where the incumbent is too; mean |e_lat| within (1 + tol) x the
    incumbent's + abs_tol. The stretch's bounds reach the rollout; each policy drives once."""
    import importlib

    from llpl.learn.gate import closed_loop_check

    sim_rollout = importlib.import_module("llpl.sim.rollout")  # the module (llpl.sim.rollout is the function)

    pol, _ = rough_policy
    outcome, calls = {}, []

    class Result:
        def __init__(self, completed, e, left):
            self.completed, self.metrics = completed, {"all": {"lateral_mean_abs": e, "left_lane": left}}

    def fake_rollout(path, vehicle, ctrl, sim_config, seed=0, s_start=0.0, s_end=None):
        calls.append((ctrl.policy, s_start, s_end))
        return Result(*outcome[id(ctrl.policy)])

    monkeypatch.setattr(sim_rollout, "rollout", fake_rollout)
    inc = pol.copy()
    cases = [((True, 0.050, False), True), ((True, 0.0565, False), False),  # bound 1.1 * 0.05 + 0.001 = 0.056
             ((True, 0.020, True), False), ((False, 0.020, False), False)]  # fmt: skip
    check = closed_loop_check("path", bmw, None, 0, tol=0.1, abs_tol=0.001, s_start=5.0, s_end=50.0)
    outcome[id(inc)] = (True, 0.050, False)
    for result, expected in cases:
        cand = pol.copy()
        outcome[id(cand)] = result
        assert check(cand, inc)[0] is expected, result
    assert sum(c[0] is inc for c in calls) == 1  # the incumbent drove once for four candidates
    assert {(c[1], c[2]) for c in calls} == {(5.0, 50.0)}
    # the default bound asks for a gain: 0.25 % better passes; equal, 0.2 % better or worse do not
    strict = closed_loop_check("path", bmw, None, 0)
    for e, expected in ((0.04987, True), (0.0498, True), (0.0499, False), (0.050, False), (0.05005, False)):
        cand = pol.copy()
        outcome[id(cand)] = (True, e, False)
        ok, details = strict(cand, inc)
        assert ok is expected and bool(details["reason"]) is not expected, e
    assert details["reason"] == "mean |e_lat| 0.05005 m against the incumbent's 0.05 m (bound 0.04988 m)"
    # a tolerance of 0 is the bound without slack: equal passes
    tie = closed_loop_check("path", bmw, None, 0, tol=0.0)
    cand = pol.copy()
    outcome[id(cand)] = (True, 0.050, False)
    assert tie(cand, inc)[0]
    cand = pol.copy()
    outcome[id(cand)] = (True, 0.01, True)
    assert strict(cand, inc)[1]["reason"] == "the candidate left the lane, the incumbent did not"
    lost_inc = pol.copy()
    outcome[id(lost_inc)] = (False, 3.0, True)
    cand = pol.copy()
    outcome[id(cand)] = (False, 2.0, True)
    assert check(cand, lost_inc)[0]  # a failure the incumbent shares is no reason to keep it


def test_the_lineage_s_eval_decides_what_screening_keeps(rough_policy):
    """EVAL is a setting (the paper names lateral acceleration beside control effort): the memory is scored
    with it, and the same drive keeps different samples. Here the drive steers less than the memory at
    similar features (less effort) but turns harder (more lateral acceleration)."""
    from llpl.learn.knowledge import Memory, lateral_acceleration

    pol, demo = rough_policy
    with pytest.raises(ValueError, match="evaluate must be one of control_effort, lateral_acceleration"):
        LifelongConfig(evaluate="jerk")
    rng = np.random.default_rng(1)
    mem_s = np.column_stack(
        [np.full(400, 12.0), np.full(400, 0.10), rng.normal(0, 0.01, 400), np.full(400, 0.03)]
    )
    memory = Memory.from_samples(mem_s, np.full(400, 0.03))
    drive = Samples(mem_s + [0.0, 0.002, 0.0, 0.0], np.full(400, 0.02), np.arange(400) * 0.01, {"window": T})
    kept = {}
    for evaluate in ("control_effort", "lateral_acceleration"):
        cfg = LifelongConfig(evaluate=evaluate, use_gate=False, select_epoch=False, eta_D=0.5, eta_M=0.5,
                             agem=AgemConfig(epochs=1))  # fmt: skip
        up = Updater(pol.copy(), memory, cfg, torch.Generator().manual_seed(0))
        if evaluate == "lateral_acceleration":
            np.testing.assert_allclose(up.memory.score, lateral_acceleration(mem_s, memory.delta))
            np.testing.assert_allclose(memory.score, 0.03**2)  # the caller's memory is not rescored
        kept[evaluate] = up.update(drive).record["kept"]
    assert kept == {"control_effort": 400, "lateral_acceleration": 0}


def test_a_stretch_the_memory_already_holds_is_a_clean_rejection_not_an_error(rough_policy, tmp_path):
    """Screening that keeps nothing (a familiar stretch) crashed the update in time_blocks; it is now a
    recorded rejection, "nothing_kept", the incumbent and the memory unchanged, in the store's history too."""
    from llpl.learn.knowledge import Memory

    pol, demo = rough_policy
    rng = np.random.default_rng(1)
    s = np.column_stack(
        [np.full(400, 12.0), np.full(400, 0.10), rng.normal(0, 0.01, 400), np.full(400, 0.03)]
    )
    drive = Samples(s, np.full(400, 0.02), np.arange(400) * 0.01, {"window": T})
    up, store = _updater(pol, demo, tmp_path / "st", eta_D=0.5, eta_M=0.5)
    up.memory = Memory.concat(
        [up.memory, Memory.from_samples(s, np.full(400, 0.01))]
    )  # the same, steered less
    before = up.policy
    res = up.update(drive)
    assert not res.accepted and res.policy is before and res.record["rejected_by"] == "nothing_kept"
    assert res.record["kept"] == 0 and res.record["screened"] == len(drive) - res.record["heldout"]
    assert "kept none of the" in res.record["gate_reasons"][0]
    assert store.updates()[-1]["decision"] == "rejected" and store.updates()[-1]["kept"] == 0
    store.close()


def test_a_nan_time_stamp_does_not_stop_the_time_triggered_updates():
    """Taken as the start of an interval, a NaN stamp made every later one NaN long: no update came due."""
    up = _CountingUpdater()
    lc = LifelongController(_Ctrl(), up)
    for k in range(500):  # 5 s, one section: t_update 2 s
        t = float("nan") if k == 0 else k * 0.01
        lc(_obs(t, 0.0))
    # the interval starts at the first finite stamp, 0.01 s: updates at 2.01 s (0.01 ... 1.91 s of steering
    # minus one window) and at 4.02 s (4.01 - 2.01 is just short of 2 s on the float clock: 2.01 ... 4.01 s)
    assert up.starts == pytest.approx([0.01, 2.01])
    assert up.calls == pytest.approx([161, 171], abs=1)


def test_close_waits_for_the_update_in_flight_and_learns_the_rest_of_the_drive():
    up = _CountingUpdater()
    with LifelongController(_Ctrl(), up, background=True) as lc:
        for k in range(300):  # 3 s: one update due at 2 s, 1 s left in the buffer
            lc(_obs(k * 0.01, 0.0))
    assert len(up.calls) == 2 and not lc._busy() and len(lc.recorder) == 0


def _driven(samples, lateral, s=(0.0, 300.0), path="wave"):
    """Samples as the lifelong loop hands them over: with the drive's stretch and tracking (`drive()`)."""
    samples.meta["drive"] = {"path": path, "s": list(s), "lateral_mean_abs": lateral}
    return samples


def _model_says(candidate, incumbent):
    """A closed-loop check whose model always finds the candidate 20 % better (0.8 against 1.0 cm)."""
    return True, {"candidate": {"lateral_mean_abs": 0.008}, "incumbent": {"lateral_mean_abs": 0.010},
                  "reason": ""}  # fmt: skip


def test_the_road_rolls_back_a_version_that_drove_its_stretch_worse_and_widens_the_model_s_margin(
    rough_policy, tmp_path
):
    """A version the model found 20 % better drives the same stretch 10 % worse: the road rolls it back (the
    store's incumbent is its parent again, with its memory), and the model's optimism there, 1.1 / 0.8,
    makes the next candidate the model finds 20 % better fail: 0.8 x 1.375 = 1.1 times the incumbent."""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", road_check=True)
    up.closed_loop = _model_says
    memory_1 = len(store.memory(1))
    first = up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.010))
    assert first.accepted and first.version == 2 and "road" not in first.record  # nothing to compare yet
    res = up.update(_driven(_arcs(1600, np.random.default_rng(3), t0=200.0), 0.011))
    road = res.record["road"]
    assert road["rolled_back"] and road["to"] == 1 and road["version"] == 2
    assert road["change"] == pytest.approx(10.0) and road["model_change"] == pytest.approx(-20.0)
    assert up.road_margin({"path": "wave", "s": [1.0, 302.0]}) == pytest.approx(1.1 / 0.8)
    assert up.road_margin({"path": "wave", "s": [100.0, 300.0]}) == 1.0  # another stretch: nothing seen
    # the candidate trained from version 1 on the drive's data: the offline checks pass, the margin refuses
    assert not res.accepted and res.record["rejected_by"] == "closed_loop", res.record["gate_reasons"]
    assert "optimistic" in res.record["gate_reasons"][0]
    assert res.record["gate"]["closed_loop"]["road_margin"] == pytest.approx(1.375)
    assert store.incumbent()[0] == 1 and up.policy.meta["version"] == 1 and res.policy is up.policy
    assert len(up.memory) == memory_1 == res.record["memory_size"]
    assert [u["decision"] for u in store.updates()] == ["init", "accepted", "rollback", "rejected"]
    assert [v["status"] for v in store.versions()] == ["incumbent", "rolled-back"]
    metrics = store.versions()[1]["metrics"]  # with its gate's re-drive, the model's 0.8 against 1.0 cm
    assert metrics["closed_loop_lateral"] == 0.008 and metrics["closed_loop_lateral_parent"] == 0.010
    store.close()


@pytest.mark.parametrize(("lateral", "rolled_back"), [(0.0105, True), (0.0100, False)])
def test_the_last_drive_of_a_run_is_judged_by_the_road_too(rough_policy, tmp_path, lateral, rolled_back):
    """No update follows the last drive of `llpl evolve`, yet the road's verdict on the version that drove it
    comes (`Updater.judge`): 5 % worse than its parent's drive of the stretch, it is rolled back, in the store
    too; no worse, it stays. Judged once, it is not judged again."""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", road_check=True)
    up.closed_loop = _model_says
    assert up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.010)).accepted
    last = {"path": "wave", "s": [0.0, 300.0], "lateral_mean_abs": lateral}
    road = up.judge(last)
    assert road["version"] == 2 and road["rolled_back"] is rolled_back and "baseline" not in road
    assert road["change"] == pytest.approx(100 * (lateral / 0.010 - 1))
    assert store.incumbent()[0] == up.policy.meta["version"] == (1 if rolled_back else 2)
    assert up.judge(last) is None
    store.close()
    # after a restart it is not judged again either: a kept verdict is in the version's metrics (it had
    # re-armed the check on a version the road had already kept)
    from llpl.learn.lifelong import open_lineage

    st, policy = open_lineage(tmp_path / "ks")
    again = Updater(policy, st.memory(), up.config, torch.Generator().manual_seed(0), st, demo)
    assert again._accepted is None and again.judge(last) is None
    kept = st.versions()[1]["metrics"].get("road")
    assert (kept is None) if rolled_back else kept["change"] == pytest.approx(0.0, abs=1e-9)
    st.close()


class _JudgingUpdater(_CountingUpdater):
    def __init__(self, successor):
        super().__init__()
        self.judged, self.successor = [], successor

    def judge(self, drive):
        self.judged.append(drive)
        self.policy = self.successor  # as after a rollback
        return {"rolled_back": True}


def test_the_lifelong_loop_ends_with_the_road_s_verdict_on_what_it_drove_not_an_update():
    path = type("Path", (), {"name": "wave"})()  # the recorder reads only its name
    parent = _Ctrl.policy
    up = _JudgingUpdater(parent)
    steered = []
    ctrl = _Ctrl()
    ctrl.set_policy = steered.append
    ctrl.policy = object()  # the version that drove
    lc = LifelongController(ctrl, up)
    for k in range(100):
        lc(_obs(k * 0.01, 0.0)._replace(path=path, s=k * 0.1, e_lat=0.02))
    assert lc.judge() == {"rolled_back": True} and up.calls == []  # a verdict, no update
    assert up.judged[0]["lateral_mean_abs"] == pytest.approx(0.02) and len(lc.recorder) == 0
    assert steered == [parent]  # the parent steers from the next step on


def test_a_verdict_at_the_end_that_fails_is_recorded_and_warned_about_not_raised():
    """The store's rollback on a full disk raised out of `llpl evolve`'s last drive as a traceback, and
    results.json was not written; it is handled as a failed update is."""
    from llpl.learn.store import StoreError

    class Full(_JudgingUpdater):
        def judge(self, drive):
            raise StoreError("store.db: database or disk is full")

    path = type("Path", (), {"name": "wave"})()
    ctrl = _Ctrl()
    ctrl.set_policy = lambda policy: None
    lc = LifelongController(ctrl, Full(_Ctrl.policy))
    for k in range(100):
        lc(_obs(k * 0.01, 0.0)._replace(path=path, s=k * 0.1, e_lat=0.01))
    with pytest.warns(RuntimeWarning, match="road's verdict failed.*disk is full"):
        road = lc.judge()
    assert road["rolled_back"] is False and "the road's verdict failed: StoreError" in road["error"]


def test_the_verdict_at_the_end_waits_for_an_update_still_running_in_the_background():
    """On a vehicle the update runs in a thread: the end-of-run verdict must judge the version that update
    leaves in force, so it waits for it first."""
    import time

    order = []

    class Slow(_JudgingUpdater):
        def update(self, data):
            time.sleep(0.5)  # still running when the drive ends, even on a loaded machine
            order.append("update")
            return super().update(data)

        def judge(self, drive):
            order.append("judge")
            return super().judge(drive)

    path = type("Path", (), {"name": "wave"})()
    ctrl = _Ctrl()
    ctrl.set_policy = lambda policy: None
    lc = LifelongController(ctrl, Slow(_Ctrl.policy), background=True)
    for k in range(300):  # 3 s: an update due at 2 s starts in the thread, 1 s of driving after it
        lc(_obs(k * 0.01, 0.0)._replace(path=path, s=k * 0.1, e_lat=0.01))
    assert lc._busy()
    lc.judge()
    assert order == ["update", "judge"] and not lc._busy()


def test_a_flush_while_an_update_runs_starts_none_and_keeps_the_data_for_the_next():
    """`flush` is public: called again while the background update runs, it had started a second thread
    (join() then waited for that one only, and the two could publish out of order)."""
    import threading

    release, started = threading.Event(), []

    class Held(_CountingUpdater):
        def update(self, data):
            started.append(len(data))
            release.wait(30)
            return super().update(data)

    ctrl = _Ctrl()
    ctrl.set_policy = lambda policy: None
    up = Held()
    lc = LifelongController(ctrl, up, background=True)
    for k in range(300):
        lc.recorder.add(_obs(k * 0.01, 0.0))
    assert lc.flush() is None and lc._busy()
    first = lc._thread
    for k in range(300, 600):
        lc.recorder.add(_obs(k * 0.01, 0.0))
    assert lc.flush() is None and lc._thread is first  # nothing started beside it
    assert len(lc.recorder.t) == 300  # still collected, for the next update
    release.set()
    lc.join(30)
    assert len(started) == 1 and not lc._busy()
    lc.close()
    assert len(up.calls) == 2 and up.calls[1] > 200  # close() learned the second stretch


def test_the_road_s_verdict_survives_a_restart_of_the_loop(rough_policy, tmp_path):
    """The lineage is reopened between the drives (a restart): the next drive is still judged against the
    drive the incumbent learned from, and the model's optimism on the stretch is read back from the store."""
    from llpl.learn.lifelong import open_lineage

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")  # road_check is on by default
    up.closed_loop = _model_says
    assert up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.010)).accepted
    store.close()

    def reopened():
        st, policy = open_lineage(tmp_path / "ks")
        return Updater(
            policy, st.memory(), up.config, torch.Generator().manual_seed(0), st, demo, _model_says
        ), st

    again, store = reopened()
    res = again.update(_driven(_arcs(1600, np.random.default_rng(3), t0=200.0), 0.011))
    assert (
        res.record["road"]["rolled_back"] and store.incumbent()[0] == 1 and again.policy.meta["version"] == 1
    )
    assert res.record["rejected_by"] == "closed_loop" and "optimistic" in res.record["gate_reasons"][0]
    rollback = [u for u in store.updates() if u["kind"] == "rollback"][0]["record"]
    assert rollback["factor"] == pytest.approx(1.375) and rollback["stretch"] == {
        "path": "wave",
        "s": [0.0, 300.0],
    }
    store.close()
    third, store = reopened()
    assert third.road_margin({"path": "wave", "s": [0.0, 300.0]}) == pytest.approx(1.375)
    assert third._accepted is None  # the last row is a rejection: the next drive has nothing to be judged by
    store.close()


@pytest.mark.parametrize(
    "case",
    ["no worse", "another stretch", "another path", "off"],
)
def test_the_road_keeps_a_version_that_drove_no_worse_and_judges_only_its_own_stretch(
    rough_policy, tmp_path, case
):
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", road_check=case != "off")
    up.closed_loop = _model_says
    assert up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.010)).accepted
    second = {"another stretch": {"s": (0.0, 200.0)}, "another path": {"path": "dlc"}}.get(case, {})
    lateral = 0.0099 if case == "no worse" else 0.011  # 1 % better; else 10 % worse
    res = up.update(_driven(_arcs(1600, np.random.default_rng(3), t0=200.0), lateral, **second))
    if case == "no worse":
        assert res.record["road"]["rolled_back"] is False and res.record["road"]["change"] < 0
    else:  # off, or a drive that is not of the stretch the version was accepted on: nothing compared
        assert "road" not in res.record
    assert "rollback" not in [u["decision"] for u in store.updates()]
    assert up.road_margin({"path": "wave", "s": [0.0, 300.0]}) == 1.0
    store.close()


def test_the_recorder_sums_up_the_drive_s_stretch_and_tracking():
    from llpl.track import load_track

    path = load_track("dlc", 12.0)
    rec = ObservationRecorder()
    assert rec.drive() is None  # nothing driven
    for k in range(10):
        rec.add(_obs(k * 0.01, 0.0)._replace(path=path, s=5.0 + 0.12 * k, e_lat=(-1) ** k * 0.01 * k))
    rec.add(_obs(0.1, 0.0)._replace(path=path, s=6.2, e_lat=float("nan")))  # a localisation dropout
    drive = rec.drive()
    assert drive["path"] == path.name and drive["s"] == pytest.approx([5.0, 5.0 + 0.12 * 9])
    assert drive["lateral_mean_abs"] == pytest.approx(0.045)
    rec.log()
    assert rec.drive() is None  # drained with the log


def test_the_loop_hands_the_drive_s_stretch_and_tracking_to_the_update():
    from llpl.track import load_track

    path = load_track("dlc", 12.0)
    up = _CountingUpdater()
    seen = []
    up.update = lambda data: seen.append(data.meta.get("drive")) or UpdateResult(False, None, up.policy, {})
    lc = LifelongController(_Ctrl(), up)
    for k in range(150):  # 1.5 s on the path (before t_update), 2 cm to the left
        lc(_obs(k * 0.01, 0.0)._replace(path=path, s=0.12 * k, e_lat=0.02))
    lc.flush()
    [drive] = seen
    assert drive["path"] == path.name and drive["s"] == pytest.approx([0.0, 0.12 * 149])
    assert drive["lateral_mean_abs"] == pytest.approx(0.02)


def test_the_road_s_margin_is_read_against_the_closed_loop_check_s_own_bound():
    from llpl.learn.lifelong import _with_margin

    def details(c, bound=None):
        d = {"candidate": {"lateral_mean_abs": c}, "incumbent": {"lateral_mean_abs": 0.010}, "reason": ""}
        return d | ({"bound": bound} if bound is not None else {})

    # 0.0078 m x 1.28 = 0.009984 m: no worse than the incumbent's 0.010 m, but not 0.25 % better (0.009975)
    assert _with_margin(True, details(0.0078), 1.28)[0]
    ok, out = _with_margin(True, details(0.0078, bound=0.009975), 1.28)
    assert not ok and "optimistic" in out["reason"] and out["road_margin"] == 1.28
    assert _with_margin(True, details(0.0077, bound=0.009975), 1.28)[0]  # 0.009856: within it
    assert _with_margin(True, details(0.0078, bound=0.009975), 1.0) == (True, details(0.0078, 0.009975))
    assert not _with_margin(False, details(0.001, bound=0.009975), 1.28)[0]  # a refusal stays one


def test_after_a_rollback_the_next_version_is_judged_against_the_parent_s_drive(rough_policy, tmp_path):
    """v2 (learned from v1's drive, 10 mm) drives 11 mm: rolled back. v3, from v1 on that 11 mm drive, passes
    the margin; its drive of 10.5 mm beats the 11 mm it learned from but not v1's 10 mm: rolled back too."""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    up.closed_loop = _model_says
    assert up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.010)).accepted
    much_better = {"candidate": {"lateral_mean_abs": 0.005}, "incumbent": {"lateral_mean_abs": 0.010},
                   "bound": 0.009975}  # fmt: skip
    up.closed_loop = lambda c, i: (True, much_better)
    res = up.update(_driven(_arcs(1600, np.random.default_rng(3), t0=200.0), 0.011))
    assert res.record["road"]["rolled_back"] and res.accepted and res.version == 3, res.record["gate_reasons"]
    assert (
        res.record["baseline"]["lateral_mean_abs"] == 0.010
        and res.record["drive"]["lateral_mean_abs"] == 0.011
    )
    res = up.update(_driven(_arcs(1600, np.random.default_rng(4), t0=300.0), 0.0105))
    road = res.record["road"]
    assert road["rolled_back"] and road["before"] == 0.010 and road["change"] == pytest.approx(5.0)
    assert road["to"] == 1 and store.incumbent()[0] == up.policy.meta["version"]
    store.close()


def test_a_stretch_too_short_for_the_held_out_split_is_a_recorded_rejection(rough_policy, tmp_path):
    """block_split's ValueError had failed the update ("update failed", a RuntimeWarning, nothing in the
    store's history); it is a rejection, "skipped", its samples counted. A configuration whose shortest
    stretch cannot be split is refused where it is made."""
    with pytest.raises(ValueError, match="holdout_block 2 s is longer than the shortest stretch.*0.1 s"):
        LifelongConfig(min_samples=10)
    with pytest.raises(ValueError, match="holdout_block must be > 0"):
        LifelongConfig(holdout_block=0.0)
    LifelongConfig(min_samples=10, use_gate=False)  # nothing is held out without the gate
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", min_samples=150, holdout_block=1.5)
    before = up.policy
    res = up.update(_arcs(120, np.random.default_rng(1), t0=100.0))  # 1.2 s: one block (gaps, a direct call)
    rec = res.record
    assert not res.accepted and res.policy is before and rec["rejected_by"] == "skipped"
    assert rec["samples"] == 120 and rec["kept"] == 0 and rec["memory_size"] == len(up.memory)
    assert "update skipped: 120 samples, need at least two 1.5 s blocks" in rec["gate_reasons"][0]
    last = store.updates()[-1]
    assert last["decision"] == "rejected" and last["record"]["samples"] == 120
    store.close()


def test_an_operator_s_rollback_while_the_loop_drives_is_followed_by_a_refused_update_too(
    rough_policy, tmp_path
):
    """The loop had switched to the store's incumbent only on committing an accepted update: with every
    later update refused it steered on with the version the operator had rolled back."""
    from llpl.learn.store import KnowledgeStore

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    assert (
        up.update(_arcs(1600, np.random.default_rng(1), t0=100.0)).accepted and up.policy.meta["version"] == 2
    )
    operator = KnowledgeStore(tmp_path / "ks")
    operator.rollback(1, "ops")
    operator.close()
    res = up.update(_arcs(120, np.random.default_rng(2), t0=200.0))  # too short: refused before training
    assert not res.accepted and res.record["store_incumbent"] == {"from": 2, "to": 1}
    assert res.policy is up.policy and up.policy.meta["version"] == 1
    assert len(up.memory) == len(store.memory(1)) and res.record["memory_size"] == len(up.memory)
    store.close()


def test_a_split_into_one_block_and_a_sliver_is_skipped_not_judged_on_one_sample(rough_policy, tmp_path):
    """201 samples in 2 s blocks are one block and one sample: whichever is held out, the gate judged on one
    sample or the candidate trained on one."""
    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")  # the defaults: min_samples 200, holdout_block 2 s
    before = up.policy
    res = up.update(_arcs(201, np.random.default_rng(1), t0=100.0))
    rec = res.record
    assert not res.accepted and res.policy is before and rec["rejected_by"] == "skipped"
    assert "each side needs at least half a block (100 samples)" in rec["gate_reasons"][0]
    res = up.update(_arcs(400, np.random.default_rng(2), t0=200.0))  # two whole blocks: judged
    assert res.record["rejected_by"] != "skipped" and res.record["heldout"] == 200
    store.close()


def test_the_default_thresholds_are_quantiles_of_the_whole_initial_memory_standardised(
    rough_policy, tmp_path
):
    """eta_D and eta_M come from the memory M_0 (all of it: it is already the memory-sized share of the
    demonstration), standardised by the policy's normaliser, not from the drive's data or raw features."""
    from llpl.learn.knowledge import default_thresholds

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    want = default_thresholds(up.policy.normaliser(up.memory.s), fraction=1.0)
    assert up.thresholds() == want
    assert want != default_thresholds(up.memory.s, fraction=1.0)  # raw features would give others
    up.update(_arcs(1600, np.random.default_rng(1), t0=100.0))
    assert up.thresholds() == want  # fixed for the lineage, whatever the memory becomes
    store.close()


def test_the_thresholds_fixed_for_the_lineage_are_read_back_after_a_restart(rough_policy, tmp_path):
    """eta_D and eta_M are computed from the memory at the lineage's first update and then fixed; a new
    Updater on the store had computed them again from the memory it found (34 % apart here)."""
    from llpl.learn.lifelong import open_lineage

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks")
    rec = up.update(_arcs(1600, np.random.default_rng(1), t0=100.0)).record
    assert rec["accepted"], rec["gate_reasons"]
    store.close()
    st, policy = open_lineage(tmp_path / "ks")
    again = Updater(policy, st.memory(), up.config, torch.Generator().manual_seed(0), st, demo)
    assert again.thresholds() == (rec["eta_D"], rec["eta_M"]) == up.thresholds()
    st.close()


def test_il_after_a_restart_retrains_from_the_initial_policy_on_everything_driven(rough_policy, tmp_path):
    """After a restart the incumbent had become the "initial" policy and nothing had been driven: the
    lineage's first version and the stored data of its updates are read back."""
    from llpl.learn.lifelong import open_lineage

    pol, demo = rough_policy
    up, store = _updater(pol, demo, tmp_path / "ks", method="il", use_gate=False, il=ILConfig(max_epochs=2))
    assert up.update(_arcs(800, np.random.default_rng(4), t0=50.0)).version == 2
    store.close()
    st, policy = open_lineage(tmp_path / "ks")
    assert policy.meta["version"] == 2
    again = Updater(policy, st.memory(), up.config, torch.Generator().manual_seed(0), st, demo)
    probe = demo.s[:50]
    np.testing.assert_allclose(again.initial.predict(probe), pol.predict(probe), rtol=1e-6, atol=1e-9)
    assert sum(len(d) for d in again.driven) == 800
    res = again.update(_arcs(800, np.random.default_rng(5), t0=70.0))
    assert res.record["fit"]["samples"] == len(demo) + 800 + 800
    st.close()


def test_each_update_s_closed_loop_check_is_built_for_the_stretch_it_was_driven_on(rough_policy):
    """`closed_loop_for(drive)` builds the check of an update from its data's stretch, once for every
    candidate of the update; the re-drive's bounds snap to the path's ends within STRETCH_TOL."""
    from dataclasses import replace

    from llpl.learn.gate import redrive_stretch
    from llpl.learn.knowledge import initial_memory

    path = type("Path", (), {"length": 300.0})()
    assert redrive_stretch(path, None) == (0.0, None)
    assert redrive_stretch(path, {"s": [0.3, 296.0]}) == (0.0, None)  # a whole drive: the whole path
    assert redrive_stretch(path, {"s": [120.0, 180.0]}) == (120.0, 180.0)
    pol, demo = rough_policy
    built = []

    def closed_loop_for(drive):
        built.append(drive["s"])
        return _model_says

    cfg = LifelongConfig(update="best", agem=AgemConfig(epochs=2),
                         rehearsal=ILConfig(max_epochs=2, patience=2, block=2.0))  # fmt: skip
    up = Updater(pol.copy(), initial_memory(demo, fraction=0.1), cfg, torch.Generator().manual_seed(0),
                 closed_loop_for=closed_loop_for)  # fmt: skip
    up.config = replace(up.config, road_check=False)
    up.update(_driven(_arcs(1600, np.random.default_rng(1), t0=100.0), 0.01, s=(120.0, 180.0)))
    assert built == [[120.0, 180.0]]


def test_evolve_re_drives_each_section_s_stretch_not_the_whole_track(
    rough_policy, bmw, tmp_path, monkeypatch
):
    """With updates at every section the check had re-driven the whole track for each one."""
    import llpl.learn.lifelong as lifelong
    from llpl.learn.knowledge import initial_memory
    from llpl.track import load_track

    spans = []

    def spy(path, vehicle, sim_config, seed, tol, abs_tol, s_start=0.0, s_end=None, *args, **kwargs):
        spans.append((s_start, s_end))
        return lambda candidate, incumbent: (False, {"reason": "spy"})

    monkeypatch.setattr(lifelong, "closed_loop_check", spy)
    track = tmp_path / "two.csv"
    track.write_text("x,y,section\n" + "".join(f"{x},0,{'A' if x < 60 else 'B'}\n" for x in range(0, 125, 5)))
    path = load_track(str(track), 8.0)
    pol, demo = rough_policy
    cfg = LifelongConfig(rehearsal=ILConfig(max_epochs=1, patience=1, block=2.0), road_check=False)
    sections = lifelong.EvolveConfig(iterations=1, update_every="section")
    summary, _ = lifelong.evolve(
        pol.copy(), path, bmw, cfg, sections, memory=initial_memory(demo, fraction=0.1)
    )
    records = summary["iterations"][0]["updates"]
    assert len(spans) == len(records) == 2, records
    (a0, a1), (b0, b1) = spans
    assert a0 == 0.0 and 50.0 < a1 < 62.0 and 55.0 < b0 < 62.0 and b1 is None
