"""Soak: the background-updating lifelong controller keeps driving while updates run in their thread."""

import pytest

from llpl.reliability.soak import SoakConfig, rss_kib, run_soak


def test_rss_is_read_from_proc():
    assert rss_kib() > 10_000  # a Python with numpy and torch loaded holds more than 10 MB


def test_short_soak_drives_every_step_while_background_updates_run(tmp_path):
    config = SoakConfig(sim_seconds=60.0, t_update=20.0, demo_minutes=1.0, il_epochs=3, agem_epochs=3, pace=0)
    r = run_soak(config, cache=tmp_path)
    assert r["control_steps"] == 6000
    assert r["updates_finished"] == r["updates_started"] >= 1
    assert r["step_while_updating"]["n"] > 0  # the control loop went on while an update ran
    assert r["updates_accepted"] + r["updates_rejected"] == r["updates_finished"]
    assert r["memory_size_max"] <= r["memory_size_initial"] + sum(r["memory_size_per_update"])
    # a NaN yaw rate every 37 s: held by the safety filter, left out of the data, no update failed on it
    assert r["sensor_dropouts"] == r["sensor_dropouts_held"] == 1 and r["updates_failed"] == 0


@pytest.mark.slow
def test_one_hour_soak_completes_with_bounded_memory(tmp_path):
    r = run_soak(SoakConfig(), cache=tmp_path)
    assert r["control_steps"] == 360_000 and r["simulated_seconds"] == pytest.approx(3600.0)
    assert r["updates_finished"] >= 5
    assert r["memory_size_max"] <= 10 * r["memory_size_initial"]
    assert (
        r["rss_kib_end"] - r["rss_kib_after_first_update"] < 512 * 1024
    )  # [KiB]: no leak of 0.5 GiB per hour


def test_memory_update_on_clustered_driving_data_is_not_quadratic_in_memory():
    """Straight driving at a constant speed gives thousands of near-identical samples; the thinning of
    eq. (16)-(20) once enumerated all their pairs (10k samples: +0.7 GB, found by the soak)."""
    import resource
    import time

    import numpy as np

    from llpl.learn.knowledge import Memory, update_memory

    rng = np.random.default_rng(0)
    mem = Memory.from_samples(rng.normal(size=(500, 4)), 0.01 * rng.normal(size=500))
    s = np.array([3.0, 0.0, 0.0, 0.0]) + 1e-4 * rng.normal(size=(20_000, 4))  # far from the memory: novel
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # [KiB]
    t0 = time.perf_counter()
    new, stats = update_memory(mem, s, np.zeros(20_000), np.zeros(4), np.ones(4), 0.01)
    grew = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    # one cluster, one representative: 4e8 pairs would need gigabytes
    assert stats["added"] == 1 and stats["thinned"] == 19_999 and len(new) == 501
    assert grew < 100 * 1024 and time.perf_counter() - t0 < 5.0
