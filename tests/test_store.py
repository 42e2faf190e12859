"""The knowledge store: one update is one transaction; crashes, rollbacks, corruption and full disks."""

import os
import shutil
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
from llpl.learn.store import DB_NAME, KnowledgeStore, StoreError, holds_lineage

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


def test_a_stored_row_held_twice_is_committed_as_that_row_plus_one_new_sample(tmp_path, rng):
    """A row id survives once: its second copy in the committed memory is written as a new sample."""
    store, v1, _ = _new_store(tmp_path, rng)
    mem = store.memory()
    twice = Memory.concat([mem, mem.subset([0])])
    rows_before = store._conn.execute("SELECT SUM(n) FROM memory_added").fetchone()[0]
    v2 = store.commit_update(b"policy-1", {}, twice, _samples(rng, 10), {"screened": 10})
    assert store._conn.execute("SELECT SUM(n) FROM memory_added").fetchone()[0] == rows_before + 1
    back = store.memory()
    assert len(back) == len(mem) + 1 == 501 and len(np.unique(back.ids)) == 501
    np.testing.assert_array_equal(back.ids[:500], mem.ids)  # every stored row kept, none removed
    new = back.version == v2
    assert new.sum() == 1 and back.ids[new][0] not in mem.ids
    np.testing.assert_array_equal(back.s[new][0], mem.s[0])
    assert back.delta[new][0] == mem.delta[0]
    # the caller's memory got the new row's id: its two copies are two rows now
    assert twice.ids[-1] == back.ids[new][0] and twice.ids[0] == mem.ids[0]
    store.close()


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


NAN = {"?": np.full(500, np.nan).tobytes(), "?f": np.full(2000, np.inf, dtype=np.float32).tobytes()}


@pytest.mark.parametrize(
    ("table", "column", "value", "read", "says"),
    [
        ("memory_added", "delta", "substr(delta, 1, 80)", "memory", "holds 10 values, expected (500,)"),
        ("memory_added", "delta", "substr(delta, 1, 81)", "memory", "is 81 bytes, not whole 8-byte values"),
        ("memory_added", "s", "x'00'", "memory", "is 1 bytes, not whole 8-byte values"),
        ("memory_added", "score", "?", "memory", "holds 500 non-finite values"),
        ("memory_added", "s", "'text'", "memory", "is a str, not a blob"),
        ("data", "s", "substr(s, 1, 81)", "data", "is 81 bytes, not whole 4-byte values"),
        ("data", "delta", "substr(delta, 1, 40)", "data", "holds 10 values, expected (2000,)"),
        ("data", "t", "?", "data", "holds 500 values"),
        ("data", "delta", "?f", "data", "holds 2000 non-finite values"),
        ("data", "delta", "zeroblob(8000)", "data", ""),  # zeros are finite: it reads
    ],
)
def test_a_damaged_memory_or_data_blob_is_a_store_error_naming_version_and_column(
    tmp_path, rng, table, column, value, read, says
):
    """A blob whose length is no whole number of values, whose count is not its row's, or that holds a
    non-finite value (which no write stores) is a StoreError naming store, table, version and column: it had
    been numpy's bare ValueError, or NaN labels taken into training."""
    store, v1, _ = _new_store(tmp_path, rng)
    args = (NAN[value],) if value in NAN else ()
    store._conn.execute(f"UPDATE {table} SET {column} = {'?' if args else value}", args)
    if not says:
        assert len(store.data()) == 2000
        return
    where = f"memory_added of version {v1}, column {column}" if table == "memory_added" else (
        f"data row 1 (demo of version {v1}), column {column}")  # fmt: skip
    with pytest.raises(StoreError) as err:
        store.memory() if read == "memory" else store.data()
    msg = str(err.value)
    assert str(store.path) in msg and where in msg and says in msg and "corrupt" in msg, msg


def test_non_finite_data_is_refused_on_write_as_on_read(tmp_path, rng):
    store, _, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    new, data, rec = _update(store, rng)
    data.delta[7] = np.inf
    with pytest.raises(StoreError, match="data sample 7 is not finite; nothing written"):
        store.commit_update(b"policy-1", {}, new, data, rec)
    assert _snapshot(store) == before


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


def test_rollback_refuses_a_version_whose_weights_fail_their_checksum(tmp_path, rng):
    """It had made the damaged version incumbent, which then would not load: now nothing changes."""
    store, v1, _ = _new_store(tmp_path, rng)
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {}, new, data, rec)
    before = _snapshot(store)
    store._conn.execute("UPDATE versions SET weights = x'00' WHERE id = ?", (v1,))
    with pytest.raises(StoreError, match=f"version {v1} do not match their sha256.*cannot roll back to it"):
        store.rollback(v1, "ops")
    assert _snapshot(store) == before and store.incumbent()[0] == v2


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


def test_a_rollback_from_a_version_no_longer_incumbent_changes_nothing(tmp_path, rng):
    """The road's verdict rolls back the version it judged; checked inside the rollback's transaction, an
    operator's rollback landing between its check and its write is not silently overridden."""
    from llpl.learn.store import IncumbentChanged

    store, v1, _ = _new_store(tmp_path, rng)
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {}, new, data, rec)
    new, data, rec = _update(store, rng)
    v3 = store.commit_update(b"policy-2", {}, new, data, rec)
    operator = KnowledgeStore(tmp_path / "lineage")
    operator.rollback(v1, "ops")  # a second writer, meanwhile
    operator.close()
    before = _snapshot(store)
    with pytest.raises(IncumbentChanged, match=f"rollback from version {v3}.*now version {v1}"):
        store.rollback(v2, "the road", expected=v3)
    assert _snapshot(store) == before and store.incumbent()[0] == v1
    assert store.rollback(v2, "the road", expected=v1) == v2  # from the incumbent it names: done


def test_rejection_keeps_incumbent_and_memory(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    before = _snapshot(store)
    uid = store.record_rejection({"reasons": ["worse on held-out data"], "screened": 100})
    vid, b, meta, *rest = _snapshot(store)
    assert (vid, b, meta) == before[:3] and rest[:4] == list(before[3:7])  # no version added
    last = store.updates()[-1]
    assert (
        last["id"] == uid and last["decision"] == "rejected" and last["reasons"] == ["worse on held-out data"]
    )
    assert last["version"] is None and last["parent"] == v1 and last["memory_size"] == 500


def test_a_version_s_metrics_are_kept_and_added_to(tmp_path, rng):
    store, v1, _ = _new_store(tmp_path, rng)
    new, data, rec = _update(store, rng)
    v2 = store.commit_update(b"policy-1", {}, new, data, rec, metrics={"heldout_mse": 1e-6})
    store.add_metrics(v2, {"road": {"change": -1.5}})
    assert store.versions()[1]["metrics"] == {"heldout_mse": 1e-6, "road": {"change": -1.5}}
    with pytest.raises(StoreError, match="no policy version 9"):
        store.add_metrics(9, {})


def test_a_read_only_store_shows_the_updates_still_in_its_write_ahead_log(tmp_path, rng):
    """A store copied (or mounted read-only) while its writer still held it: its last updates are in
    store.db-wal only. Opened immutable, SQLite ignored that log, and `llpl policy export` exported a stale
    version; the database and its log are now read from a private copy, removed on close."""
    store, _, _ = _new_store(tmp_path, rng)
    store._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    store._conn.execute("PRAGMA wal_autocheckpoint = 0")  # the updates stay in the log
    for i in range(2):
        new, data, rec = _update(store, rng)
        store.commit_update(b"policy-%d" % (i + 1), {}, new, data, rec)
    latest = _snapshot(store)
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    for name in (DB_NAME, DB_NAME + "-wal"):
        shutil.copyfile(tmp_path / "lineage" / name, shipped / name)
    assert (shipped / (DB_NAME + "-wal")).stat().st_size > 0
    for p in (*shipped.iterdir(), shipped):
        os.chmod(p, 0o555 if p.is_dir() else 0o444)
    try:
        ro = KnowledgeStore(shipped, readonly=True)
        copy = ro._copy
        assert _snapshot(ro) == latest and ro.incumbent()[:2] == (3, b"policy-2")
        new, data, rec = _update(ro, rng)
        with pytest.raises(StoreError, match="read-only"):
            ro.commit_update(b"policy-3", {}, new, data, rec)
        ro.close()
        assert not copy.exists()
        assert sorted(q.name for q in shipped.iterdir()) == [DB_NAME, DB_NAME + "-wal"]  # untouched
    finally:
        for p in (shipped, *shipped.iterdir()):
            os.chmod(p, 0o755 if p.is_dir() else 0o644)
    store.close()


def test_a_store_whose_start_was_cut_short_is_started_afresh(tmp_path, rng):
    """A crash between creating store.db and committing its schema, or between the schema and the first
    version, had left a store nothing could fix ("not a knowledge store", or "already holds a lineage" to
    `llpl train --store` against "no policy yet" to everything else)."""
    header_only = tmp_path / "header"
    header_only.mkdir()
    conn = sqlite3.connect(header_only / DB_NAME)
    conn.execute("PRAGMA journal_mode=WAL")  # the database header is written, no table yet
    conn.close()
    assert (header_only / DB_NAME).stat().st_size > 0
    with pytest.raises(StoreError, match="holds no knowledge store yet.*start was cut short"):
        KnowledgeStore(header_only)
    assert not holds_lineage(header_only)  # completed to an empty store, which init_lineage takes
    schema_only = tmp_path / "schema"
    KnowledgeStore(schema_only, create=True).close()
    assert not holds_lineage(schema_only) and not holds_lineage(tmp_path / "nothing")
    for folder in (header_only, schema_only):
        store = KnowledgeStore(folder, create=True)
        demo = _samples(rng, 200)
        store.init_lineage(b"policy-0", {}, Memory.from_samples(demo.s[:50], demo.delta[:50]), demo)
        store.close()
        assert holds_lineage(folder) and KnowledgeStore(folder, readonly=True).incumbent()[1] == b"policy-0"
    other = tmp_path / "other"
    other.mkdir()
    sqlite3.connect(other / DB_NAME).execute("CREATE TABLE x (a)").connection.commit()
    with pytest.raises(StoreError, match="not a knowledge store"):
        holds_lineage(other)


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
