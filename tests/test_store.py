"""The knowledge store: one update is one transaction; crashes, rollbacks, corruption and full disks."""

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from llpl.data.features import Samples
from llpl.learn.knowledge import Memory, update_memory
from llpl.learn.store import DB_NAME, KnowledgeStore, StoreError

Z4, O4 = np.zeros(4), np.ones(4)


def _samples(rng, n):
    return Samples(rng.normal(size=(n, 4)), 0.1 * rng.normal(size=n), np.arange(n) / 100.0, {"window": 0.3})


def _new_store(tmp_path, rng, m=500):
    store = KnowledgeStore(tmp_path / "lineage", create=True)
    demo = _samples(rng, 2000)
    mem = Memory.from_samples(demo.s[:m], demo.delta[:m])
    vid = store.init_lineage(b"policy-0", {"normaliser": {"mean": Z4, "std": O4}}, mem, demo)
    return store, vid, demo


def _update(store, rng, n=300, eta=0.5):
    mem = store.memory()
    data = _samples(rng, n)
    new, stats = update_memory(mem, data.s, data.delta, Z4, O4, eta)
    return new, data, {"screened": n, "kept": n, "update_time": 0.1, **stats}


def _snapshot(store):
    vid, b, meta = store.incumbent()
    m = store.memory()
    return (
        vid,
        b,
        meta,
        m.s.tobytes(),
        m.delta.tobytes(),
        m.ids.tobytes(),
        len(store.versions()),
        len(store.updates()),
    )


def test_store_round_trip_and_history(tmp_path, rng):
    store, v1, demo = _new_store(tmp_path, rng)
    assert store._conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store._conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    vid, b, meta = store.incumbent()
    assert (vid, b) == (v1, b"policy-0") and meta["normaliser"]["std"] == [1.0] * 4
    assert len(store.memory()) == 500 and (store.memory().version == v1).all()
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {"n": 1}, new, data, rec)
    assert store.incumbent()[:2] == (v2, b"policy-1")
    m = store.memory()
    assert len(m) == len(new) == rec["size"]
    np.testing.assert_array_equal(np.sort(m.delta), np.sort(new.delta))
    assert [v["status"] for v in store.versions()] == ["accepted", "incumbent"]
    assert store.versions()[1]["parent"] == v1
    ups = store.updates()
    assert [u["kind"] for u in ups] == ["init", "update"]
    assert ups[1]["memory_size"] == len(new) and ups[1]["record"]["added"] == rec["added"]
    # demo + update data, float32
    all_data = store.data()
    assert len(all_data) == 2000 + 300
    np.testing.assert_allclose(all_data.s[:2000], demo.s, rtol=1e-6, atol=1e-6)
    store.close()
    again = KnowledgeStore(tmp_path / "lineage")
    assert again.incumbent()[:2] == (v2, b"policy-1") and len(again.memory()) == len(new)


def test_memory_changes_are_written_as_a_difference(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {}, new, data, rec)
    n_rows = store._conn.execute("SELECT SUM(n) FROM memory_added").fetchone()[0]
    assert n_rows == 500 + rec["added"] + rec["replaced"]  # survivors were not re-inserted
    removed = store._conn.execute("SELECT n FROM memory_removed WHERE version = ?", (v2,)).fetchone()[0]
    assert removed == rec["removed"]


def test_callers_memory_gets_the_store_ids_after_a_commit(tmp_path, rng):
    """The lifelong loop keeps its own Memory object: after init and each commit it matches the store's,
    ids included, so the next commit again writes only the difference."""
    store = KnowledgeStore(tmp_path / "lineage", create=True)
    demo = _samples(rng, 1000)
    mem = Memory.from_samples(demo.s[:300], demo.delta[:300])
    v1 = store.init_lineage(b"p0", {}, mem, demo)
    assert (mem.ids >= 0).all() and (mem.version == v1).all()
    np.testing.assert_array_equal(mem.ids, store.memory().ids)
    for i in range(2):
        data = _samples(rng, 200)
        mem, st = update_memory(mem, data.s, data.delta, Z4, O4, 0.5)
        rows_before = store._conn.execute("SELECT SUM(n) FROM memory_added").fetchone()[0]
        v = store.commit_update(b"p%d" % (i + 1), {}, mem, data, st)
        rows_after = store._conn.execute("SELECT SUM(n) FROM memory_added").fetchone()[0]
        assert rows_after - rows_before == st["added"] + st["replaced"]
        stored = store.memory()
        order = np.argsort(mem.ids)
        np.testing.assert_array_equal(mem.ids[order], stored.ids)
        np.testing.assert_array_equal(mem.s[order], stored.s)
        assert (mem.version == v).sum() == st["added"] + st["replaced"]


def test_history_reads_the_lifelong_loops_record_names(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    store.record_rejection({"gate_reasons": ["memory: MSE worse"], "train_seconds": 0.4, "screened": 10})
    last = store.updates()[-1]
    assert last["reasons"] == ["memory: MSE worse"] and last["update_time"] == 0.4 and last["screened"] == 10


def test_exception_in_the_middle_of_commit_update_changes_nothing(tmp_path, rng, monkeypatch):
    store, _, _ = _new_store(tmp_path, rng)
    new, data, rec = _update(store, rng)
    store.commit_update(b"policy-1", {}, new, data, rec)
    before = _snapshot(store)

    def boom(*a, **k):
        raise RuntimeError("power cut")

    new, data, rec = _update(store, rng)
    # the version row and the memory difference are already written when the data write fails
    monkeypatch.setattr(KnowledgeStore, "_write_data", boom)
    with pytest.raises(RuntimeError, match="power cut"):
        store.commit_update(b"policy-2", {}, new, data, rec)
    assert _snapshot(store) == before
    monkeypatch.undo()
    reopened = KnowledgeStore(tmp_path / "lineage")
    assert _snapshot(reopened) == before


def test_full_disk_is_a_clear_error_and_the_incumbent_survives(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
    store._conn.execute(f"PRAGMA max_page_count = {pages + 2}")  # the next big write hits SQLITE_FULL
    new, data, rec = _update(store, rng, n=5000)
    with pytest.raises(StoreError, match="disk is full.*nothing of this write was committed"):
        store.commit_update(b"policy-1", {}, new, data, rec)
    assert _snapshot(store) == before


def test_read_only_database_is_a_clear_error(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    store._conn.execute("PRAGMA query_only = ON")  # SQLite answers like a read-only file
    new, data, rec = _update(store, rng)
    with pytest.raises(StoreError, match="read-only"):
        store.commit_update(b"policy-1", {}, new, data, rec)
    store._conn.execute("PRAGMA query_only = OFF")
    assert _snapshot(store) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only folders")
def test_read_only_folder_is_refused_with_a_clear_error(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    store.close()
    os.chmod(tmp_path / "lineage", 0o500)
    try:
        with pytest.raises(StoreError, match="read-only"):
            KnowledgeStore(tmp_path / "lineage")
    finally:
        os.chmod(tmp_path / "lineage", 0o700)


def test_a_read_only_store_can_be_inspected_and_exported_not_written(tmp_path, rng):
    """A store shipped on a read-only file system (mode bits off: even root's open is read-only then)."""
    store, vid, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    store.close()
    folder = tmp_path / "lineage"
    for p in (folder / DB_NAME, folder):
        os.chmod(p, 0o555 if p.is_dir() else 0o444)
    try:
        with pytest.raises(StoreError, match="read-only"):
            KnowledgeStore(folder)
        ro = KnowledgeStore(folder, readonly=True)
        assert _snapshot(ro) == before and ro.incumbent()[0] == vid
        new, data, rec = _update(ro, rng)
        with pytest.raises(StoreError, match="read-only"):
            ro.commit_update(b"policy-1", {}, new, data, rec)
        ro.close()
        assert sorted(q.name for q in folder.iterdir()) == [DB_NAME]  # nothing created beside it
    finally:
        os.chmod(folder, 0o755)
        os.chmod(folder / DB_NAME, 0o644)
    with pytest.raises(ValueError, match="created read-only"):
        KnowledgeStore(tmp_path / "new", create=True, readonly=True)


def test_an_empty_database_file_is_refused_and_left_empty(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / DB_NAME).write_bytes(b"")
    for readonly in (False, True):
        with pytest.raises(StoreError, match="is empty"):
            KnowledgeStore(folder, readonly=readonly)
    assert (folder / DB_NAME).stat().st_size == 0


def test_corrupt_database_file_is_a_clear_error(tmp_path):
    folder = tmp_path / "broken"
    folder.mkdir()
    (folder / DB_NAME).write_bytes(b"this is not an sqlite database" * 100)
    with pytest.raises(StoreError, match="not a readable knowledge store"):
        KnowledgeStore(folder)
    other = tmp_path / "other"
    other.mkdir()
    sqlite3.connect(other / DB_NAME).execute("CREATE TABLE x (a)").connection.commit()
    with pytest.raises(StoreError, match="not a knowledge store"):
        KnowledgeStore(other)
    with pytest.raises(StoreError, match="no knowledge store"):
        KnowledgeStore(tmp_path / "missing")


def test_tampered_weights_fail_their_checksum(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    store._conn.execute("UPDATE versions SET weights = ? WHERE id = ?", (b"policy-X", v1))
    with pytest.raises(StoreError, match=f"version {v1} do not match their sha256"):
        store.load_version(v1)
    with pytest.raises(StoreError, match="sha256"):
        store.incumbent()


def test_truncated_memory_blob_is_reported_as_corrupt(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    store._conn.execute("UPDATE memory_added SET delta = substr(delta, 1, 80) WHERE version = ?", (v1,))
    with pytest.raises(StoreError, match=f"memory_added of version {v1} holds 10 values.*corrupt"):
        store.memory()


def test_store_file_symlinked_outside_the_folder_is_refused(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    store.close()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    folder = tmp_path / "planted"
    folder.mkdir()
    os.replace(tmp_path / "lineage" / DB_NAME, elsewhere / DB_NAME)
    os.symlink(elsewhere / DB_NAME, folder / DB_NAME)
    with pytest.raises(StoreError, match="outside the knowledge store folder"):
        KnowledgeStore(folder)


def test_rollback_restores_policy_and_memory(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    mem1 = store.memory()
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {}, new, data, rec)
    mem2 = store.memory()
    new, data, rec = _update(store, rng)
    v3 = store.commit_update(b"policy-2", {}, new, data, rec)
    assert store.rollback(v1, reason="test") == v1
    assert store.incumbent()[:2] == (v1, b"policy-0")
    np.testing.assert_array_equal(store.memory().s, mem1.s)
    assert {v["id"]: v["status"] for v in store.versions()} == {
        v1: "incumbent",
        v2: "accepted",
        v3: "rolled-back",
    }
    assert store.updates()[-1]["kind"] == "rollback" and store.updates()[-1]["record"]["from"] == v3
    # forward again to v2, whose memory is also intact
    store.rollback(v2)
    np.testing.assert_array_equal(store.memory().s, mem2.s)
    # an update on top of the rolled-back-to version branches from it
    new, data, rec = _update(store, rng)
    v4 = store.commit_update(b"policy-3", {}, new, data, rec)
    assert store.versions()[-1]["parent"] == v2 and store.incumbent()[0] == v4
    with pytest.raises(StoreError, match="no policy version"):
        store.rollback(99)


def test_rejection_keeps_incumbent_and_memory(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    data = _samples(rng, 100)
    uid = store.record_rejection(
        {"reasons": ["worse on held-out data"], "screened": 100}, b"bad", {"x": 1}, data_samples=data
    )
    vid, b, meta, *rest = _snapshot(store)
    assert (vid, b, meta) == before[:3] and rest[:3] == list(before[3:6])
    last = store.updates()[-1]
    assert (
        last["id"] == uid and last["decision"] == "rejected" and last["reasons"] == ["worse on held-out data"]
    )
    rejected = store.versions()[-1]
    assert rejected["status"] == "rejected"
    with pytest.raises(StoreError, match="rejected"):
        store.rollback(rejected["id"])
    assert len(store.data(("rejected",))) == 100


def test_init_twice_is_refused(tmp_path, rng):
    store, _, demo = _new_store(tmp_path, rng)
    with pytest.raises(StoreError, match="already holds a lineage"):
        store.init_lineage(b"p", {}, Memory.empty(), demo)


CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from llpl.data.features import Samples
    from llpl.learn.knowledge import update_memory
    from llpl.learn.store import KnowledgeStore
    store = KnowledgeStore(sys.argv[1])
    rng = np.random.default_rng(int(sys.argv[2]))
    print("ready", flush=True)
    i = 0
    while True:
        mem = store.memory()
        d = Samples(rng.normal(size=(400, 4)), 0.1 * rng.normal(size=400), np.arange(400) / 100.0)
        new, st = update_memory(mem, d.s, d.delta, np.zeros(4), np.ones(4), 0.5)
        vid = store.commit_update(b"policy-%d" % i, {"i": i}, new, d, {"screened": 400, **st})
        print(vid, len(new), flush=True)
        i += 1
    """
)


@pytest.mark.parametrize("trial", range(3))
def test_sigkill_during_writes_loses_nothing_committed(tmp_path, trial):
    """A writer killed with SIGKILL at a random moment: the store opens, the last version it reported as
    committed (or a later one whose commit had completed) is incumbent and loads, and every reported
    version's data and memory are there."""
    rng = np.random.default_rng(trial)
    store, _, _ = _new_store(tmp_path, rng)
    store.close()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path / "lineage"), str(trial)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    committed = []
    try:
        assert proc.stdout.readline().strip() == "ready"
        for _ in range(3 + trial):
            vid, size = map(int, proc.stdout.readline().split())
            committed.append((vid, size))
        time.sleep(float(rng.uniform(0.0, 0.05)))  # kill somewhere inside a later write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    reopened = KnowledgeStore(tmp_path / "lineage")
    vid, b, meta = reopened.incumbent()  # loads, checksum verified
    last_vid, _ = committed[-1]
    assert vid >= last_vid
    assert b == b"policy-%d" % meta["i"]
    versions = {v["id"]: v for v in reopened.versions()}
    updates = {u["version"]: u for u in reopened.updates()}
    for v, size in committed:
        assert v in versions
        assert len(reopened.memory(v)) == size == updates[v]["memory_size"]
    n = reopened._conn.execute("SELECT COUNT(*) FROM data WHERE kind = 'update'").fetchone()[0]
    assert n == len(versions) - 1  # every committed update has its data, none half-written
    assert len(reopened.memory()) == updates[vid]["memory_size"]
