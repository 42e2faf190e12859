"""The knowledge store: one embedded SQLite database (`store.db`) per policy lineage.

It holds everything a lineage has learned, so that a vehicle can be trusted with updates:
- every policy version: weights (safetensors bytes, opaque here), their sha256, the normaliser and settings
  (JSON), parent, time, metrics, status (incumbent / accepted / rejected / rolled-back);
- the episodic memory M (eq. 16-20), one row per sample with the version that added it;
- the data each version learned from (float32 blobs, one row per update; the demonstration at init);
- the update history: screened, kept, memory size, update time, gate decision and reasons.

Durability: WAL journal, synchronous=FULL, and one update is ONE transaction (`commit_update`): the new
version becomes incumbent, the memory changes, the data and the history row are written together or not at
all. After a crash at any moment (SIGKILL, power loss) SQLite's recovery leaves the last committed state:
the store opens, the last committed incumbent loads, no committed sample is lost.

Memory with history: memory rows are never deleted. A row records the version that added it; a removal
(a sample replaced by a better one, eq. 17) is a row of `memory_removed` naming the version that removed it.
The memory of version v is what v and its ancestors added minus what they removed, so `rollback` restores
the policy *and* the memory it was trained against, and nothing committed is ever lost.

Memory.ids link a Memory to rows of this store: `memory()` returns them, the knowledge functions keep them
for surviving samples and give -1 to new ones, and `commit_update` writes only the difference. A Memory built
by hand (ids -1) replaces the whole memory.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path as FsPath

import numpy as np

from llpl.data.features import FEATURES, Samples
from llpl.learn.knowledge import Memory

FORMAT = "llpl-knowledge-store"
SCHEMA_VERSION = "1"
DB_NAME = "store.db"
STATUSES = ("incumbent", "accepted", "rejected", "rolled-back")
_FEATURE_COLS = ", ".join(FEATURES)

SCHEMA = f"""
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE versions (
    id INTEGER PRIMARY KEY,
    parent INTEGER REFERENCES versions(id),
    created REAL NOT NULL,                  -- unix time [s]
    status TEXT NOT NULL CHECK (status IN ({", ".join(repr(s) for s in STATUSES)})),
    sha256 TEXT NOT NULL,                   -- of weights
    weights BLOB NOT NULL,                  -- the policy file's bytes (safetensors)
    meta TEXT NOT NULL,                     -- JSON: normaliser, settings, ...
    metrics TEXT NOT NULL DEFAULT '{{}}'    -- JSON
);
CREATE UNIQUE INDEX one_incumbent ON versions(status) WHERE status = 'incumbent';
CREATE TABLE memory (
    id INTEGER PRIMARY KEY,
    added_in INTEGER NOT NULL REFERENCES versions(id),
    {", ".join(f"{f} REAL NOT NULL" for f in FEATURES)},   -- raw features [m/s, rad/s, m, rad]
    delta REAL NOT NULL,                    -- steering label [rad]
    score REAL NOT NULL                     -- EVAL (eq. 19 by default)
);
CREATE INDEX memory_added ON memory(added_in);
CREATE TABLE memory_removed (
    row INTEGER NOT NULL REFERENCES memory(id),
    version INTEGER NOT NULL REFERENCES versions(id),
    PRIMARY KEY (row, version)
);
CREATE INDEX memory_removed_version ON memory_removed(version);
CREATE TABLE updates (
    id INTEGER PRIMARY KEY,
    created REAL NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('init', 'update', 'rejection', 'rollback')),
    version INTEGER REFERENCES versions(id), -- the version it made incumbent (or the rejected candidate)
    parent INTEGER REFERENCES versions(id), -- the incumbent before it
    decision TEXT,                          -- accepted / rejected / rollback / init
    screened INTEGER, kept INTEGER, memory_size INTEGER,
    update_time REAL,                       -- [s]
    reasons TEXT NOT NULL DEFAULT '[]',     -- JSON list
    record TEXT NOT NULL DEFAULT '{{}}'     -- JSON: the caller's full record
);
CREATE TABLE data (
    id INTEGER PRIMARY KEY,
    update_id INTEGER NOT NULL REFERENCES updates(id),
    version INTEGER REFERENCES versions(id),
    kind TEXT NOT NULL,                     -- demo / update / rejected
    n INTEGER NOT NULL, dim INTEGER NOT NULL,
    s BLOB NOT NULL,                        -- (n, dim) float32, FEATURES order
    delta BLOB NOT NULL,                    -- (n,) float32 [rad]
    t BLOB NOT NULL,                        -- (n,) float64 [s]
    meta TEXT NOT NULL DEFAULT '{{}}'
);
"""

# memory of a version: rows added by it or an ancestor, minus rows removed by it or an ancestor
_ANCESTORS = """WITH RECURSIVE anc(id) AS (
    SELECT ? UNION ALL
    SELECT v.parent FROM versions v JOIN anc ON v.id = anc.id WHERE v.parent IS NOT NULL)"""
_LIVE = f"""{_ANCESTORS}
SELECT m.id, m.added_in, {", ".join("m." + f for f in FEATURES)}, m.delta, m.score FROM memory m
WHERE m.added_in IN anc AND m.id NOT IN (SELECT r.row FROM memory_removed r WHERE r.version IN anc)
ORDER BY m.id"""
_LIVE_IDS = f"""{_ANCESTORS}
SELECT m.id FROM memory m
WHERE m.added_in IN anc AND m.id NOT IN (SELECT r.row FROM memory_removed r WHERE r.version IN anc)"""


class StoreError(RuntimeError):
    """A knowledge store that cannot be opened or written, or whose content fails its checks."""


def _json(obj) -> str:
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, FsPath):
            return str(o)
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")

    return json.dumps(obj, default=default, allow_nan=True)


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


class KnowledgeStore:
    """One policy lineage in `folder/store.db`. `create=True` makes the folder and database if missing.

    Thread-safe (one lock; the lifelong loop may commit from a background thread). Use as a context manager
    or call close().
    """

    def __init__(self, folder, create: bool = False):
        self.folder = FsPath(folder)
        self.path = self.folder / DB_NAME
        self._lock = threading.RLock()
        if create:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise StoreError(f"cannot create knowledge store folder {self.folder}: {e.strerror}") from e
        elif not self.path.exists():
            raise StoreError(
                f"no knowledge store at {self.folder} ({DB_NAME} missing; create it with create=True)"
            )
        for name in (DB_NAME, DB_NAME + "-wal", DB_NAME + "-shm"):
            self._inside(self.folder / name)
        if not os.access(self.folder, os.W_OK) or (self.path.exists() and not os.access(self.path, os.W_OK)):
            raise StoreError(
                f"knowledge store folder {self.folder} is read-only: a store needs write access to the "
                f"folder (SQLite keeps its write-ahead log {DB_NAME}-wal next to the database)"
            )
        fresh = create and (not self.path.exists() or self.path.stat().st_size == 0)
        try:
            self._conn = sqlite3.connect(
                self.path, timeout=30.0, isolation_level=None, check_same_thread=False
            )
            mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            if fresh:
                self._create_schema()
            self._check_format()
        except sqlite3.DatabaseError as e:
            self._close_quietly()
            raise StoreError(
                f"{self.path} is not a readable knowledge store (corrupt or not a database): {e}"
            ) from e
        if mode.lower() != "wal":
            self._close_quietly()
            raise StoreError(f"{self.path}: the file system does not support SQLite's WAL mode (got {mode})")

    # ------------------------------------------------------------------ plumbing
    def _inside(self, p: FsPath) -> None:
        """Refuse store files that resolve outside the folder (a symlink planted in the folder)."""
        root = self.folder.resolve()
        target = p.resolve()
        if target != root and root not in target.parents:
            raise StoreError(f"{p} resolves to {target}, outside the knowledge store folder {root}")

    def _close_quietly(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            try:
                conn.close()
            except sqlite3.Error:
                pass
            self._conn = None

    def close(self) -> None:
        with self._lock:
            self._close_quietly()

    def __enter__(self) -> KnowledgeStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _create_schema(self) -> None:
        with self._txn() as c:
            for stmt in SCHEMA.split(";"):
                if stmt.strip():
                    c.execute(stmt)
            c.executemany(
                "INSERT INTO meta VALUES (?, ?)",
                [("format", FORMAT), ("schema_version", SCHEMA_VERSION), ("created", repr(time.time()))],
            )

    def _check_format(self) -> None:
        try:
            rows = dict(self._conn.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.OperationalError as e:
            raise StoreError(f"{self.path} is an SQLite database but not a knowledge store ({e})") from e
        if rows.get("format") != FORMAT:
            raise StoreError(f"{self.path} is not a knowledge store (format {rows.get('format')!r})")
        if rows.get("schema_version") != SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} has schema version {rows.get('schema_version')}, "
                f"this llpl reads {SCHEMA_VERSION}"
            )
        check = self._conn.execute("PRAGMA quick_check").fetchone()[0]
        if check != "ok":
            raise StoreError(f"{self.path} failed SQLite's integrity check: {check}")

    @contextmanager
    def _txn(self):
        """BEGIN IMMEDIATE ... COMMIT; anything raised inside rolls everything back."""
        if self._conn is None:
            raise StoreError(f"knowledge store {self.path} is closed")
        c = self._conn.cursor()
        try:
            c.execute("BEGIN IMMEDIATE")
            yield c
            c.execute("COMMIT")
        except BaseException as e:
            try:
                self._conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            raise self._translate(e) from e
        finally:
            c.close()

    def _translate(self, e: BaseException) -> BaseException:
        if not isinstance(e, sqlite3.Error):
            return e
        msg = str(e)
        keep = "nothing of this write was committed; the store keeps its last committed state"
        if "full" in msg:
            return StoreError(f"{self.path}: database or disk is full; {keep}")
        if "readonly" in msg or "read-only" in msg:
            return StoreError(f"{self.path} is read-only ({msg}); {keep}")
        if isinstance(e, sqlite3.DatabaseError) and ("malformed" in msg or "not a database" in msg):
            return StoreError(f"{self.path} is corrupt ({msg}); {keep}")
        return StoreError(f"{self.path}: {msg}; {keep}")

    def _read(self, sql: str, args=()) -> list:
        if self._conn is None:
            raise StoreError(f"knowledge store {self.path} is closed")
        try:
            return self._conn.execute(sql, args).fetchall()
        except sqlite3.Error as e:
            raise self._translate(e) from e

    def _incumbent_id(self, c) -> int:
        row = c.execute("SELECT id FROM versions WHERE status = 'incumbent'").fetchone()
        if row is None:
            raise StoreError(f"{self.path} has no policy yet (init_lineage first)")
        return int(row[0])

    def _insert_version(
        self, c, parent, status, policy_bytes: bytes, meta: dict, metrics: dict | None
    ) -> int:
        if not isinstance(policy_bytes, bytes | bytearray | memoryview) or len(policy_bytes) == 0:
            raise StoreError("policy bytes must be a non-empty bytes object")
        b = bytes(policy_bytes)
        c.execute(
            "INSERT INTO versions (parent, created, status, sha256, weights, meta, metrics) "
            "VALUES (?,?,?,?,?,?,?)",
            (parent, time.time(), status, _sha256(b), b, _json(meta or {}), _json(metrics or {})),
        )
        return int(c.lastrowid)

    def _insert_memory(self, c, mem: Memory, idx: np.ndarray, version: int) -> np.ndarray:
        """Insert mem[idx] as rows added by `version`; returns their row ids (explicit, consecutive)."""
        if mem.s.shape[1] != len(FEATURES):
            raise StoreError(
                f"memory features have {mem.s.shape[1]} columns, the store keeps {len(FEATURES)}"
            )
        bad = ~(
            np.isfinite(mem.s[idx]).all(axis=1) & np.isfinite(mem.delta[idx]) & np.isfinite(mem.score[idx])
        )
        if bad.any():
            raise StoreError(
                f"memory sample {int(idx[np.flatnonzero(bad)[0]])} is not finite; nothing written"
            )
        first = int(c.execute("SELECT COALESCE(MAX(id), 0) FROM memory").fetchone()[0]) + 1
        row_ids = np.arange(first, first + len(idx), dtype=np.int64)
        s, d, sc = mem.s[idx].tolist(), mem.delta[idx].tolist(), mem.score[idx].tolist()
        c.executemany(
            f"INSERT INTO memory (id, added_in, {_FEATURE_COLS}, delta, score) VALUES (?,?,?,?,?,?,?,?)",
            [(int(r), version, *s[i], d[i], sc[i]) for i, r in enumerate(row_ids.tolist())],
        )
        return row_ids

    def _write_memory(self, c, version: int, parent: int, mem: Memory):
        """Write the difference between the parent's memory and `mem` as of `version`; returns the
        (positions, row ids) of the rows inserted."""
        live = np.array([r[0] for r in c.execute(_LIVE_IDS, (parent,)).fetchall()], dtype=np.int64)
        ids = mem.ids
        known = (ids >= 0) & np.isin(ids, live)
        # a row id may survive once; a second copy of the same row is a new sample
        _, first = np.unique(ids[known], return_index=True)
        keep_pos = np.flatnonzero(known)[first]
        kept_ids = ids[keep_pos]
        new_pos = np.setdiff1d(np.arange(len(mem)), keep_pos)
        removed = np.setdiff1d(live, kept_ids)
        c.executemany(
            "INSERT INTO memory_removed (row, version) VALUES (?, ?)", [(int(r), version) for r in removed]
        )
        return new_pos, self._insert_memory(c, mem, new_pos, version)

    @staticmethod
    def _adopt(mem: Memory, pos: np.ndarray, row_ids: np.ndarray, version: int) -> None:
        """After a commit: give the caller's Memory the row ids and version of the rows just written, so
        its next update is written as a difference too (the only in-place change made to an argument)."""
        mem.ids[pos] = row_ids
        mem.version[pos] = version

    def _write_data(self, c, update_id: int, version, kind: str, samples: Samples | None) -> None:
        if samples is None:
            return
        s = np.ascontiguousarray(np.asarray(samples.s, dtype=np.float32))
        d = np.ascontiguousarray(np.asarray(samples.delta, dtype=np.float32).reshape(-1))
        t = np.ascontiguousarray(np.asarray(samples.t, dtype=np.float64).reshape(-1))
        if s.ndim != 2 or not (len(s) == len(d) == len(t)):
            raise StoreError(f"data samples: s {s.shape}, delta {d.shape} and t {t.shape} do not match")
        c.execute(
            "INSERT INTO data (update_id, version, kind, n, dim, s, delta, t, meta) "
            "VALUES (?,?,?,?,?,?,?,?,?)",
            (
                update_id,
                version,
                kind,
                len(d),
                s.shape[1],
                s.tobytes(),
                d.tobytes(),
                t.tobytes(),
                _json(samples.meta),
            ),
        )

    def _write_history(self, c, kind, version, parent, decision, record: dict, memory_size) -> int:
        record = dict(record or {})
        c.execute(
            "INSERT INTO updates (created, kind, version, parent, decision, screened, kept, memory_size, "
            "update_time, reasons, record) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (
                time.time(),
                kind,
                version,
                parent,
                decision,
                record.get("screened"),
                record.get("kept"),
                memory_size,
                # the lifelong loop names these gate_reasons and train_seconds
                record.get("update_time", record.get("train_seconds", record.get("seconds"))),
                _json(list(record.get("reasons", record.get("gate_reasons", [])))),
                _json(record),
            ),
        )
        return int(c.lastrowid)

    # ------------------------------------------------------------------ writing
    def init_lineage(
        self, policy_bytes: bytes, meta: dict, memory: Memory, demo_samples: Samples | None, metrics=None
    ) -> int:
        """The lineage's first version (incumbent), its initial memory and its demonstration data."""
        with self._lock, self._txn() as c:
            if c.execute("SELECT COUNT(*) FROM versions").fetchone()[0]:
                raise StoreError(f"{self.path} already holds a lineage; open it instead of initialising it")
            vid = self._insert_version(c, None, "incumbent", policy_bytes, meta, metrics)
            pos = np.arange(len(memory))
            row_ids = self._insert_memory(c, memory, pos, vid)
            uid = self._write_history(c, "init", vid, None, "init", {}, len(memory))
            self._write_data(c, uid, vid, "demo", demo_samples)
        self._adopt(memory, pos, row_ids, vid)
        return vid

    def commit_update(
        self,
        candidate_bytes: bytes,
        meta: dict,
        new_memory: Memory,
        data_samples: Samples | None,
        record: dict,
        metrics: dict | None = None,
    ) -> int:
        """One accepted update, ONE transaction: the candidate becomes incumbent (the old one 'accepted'),
        the memory becomes `new_memory`, the data it learned from and the history row are written. On success
        new_memory.ids / .version of the new rows are filled in."""
        with self._lock, self._txn() as c:
            parent = self._incumbent_id(c)
            c.execute("UPDATE versions SET status = 'accepted' WHERE id = ?", (parent,))
            vid = self._insert_version(
                c, parent, "incumbent", candidate_bytes, meta, metrics or record.get("metrics")
            )
            pos, row_ids = self._write_memory(c, vid, parent, new_memory)
            uid = self._write_history(c, "update", vid, parent, "accepted", record, len(new_memory))
            self._write_data(c, uid, vid, "update", data_samples)
        self._adopt(new_memory, pos, row_ids, vid)
        return vid

    def record_rejection(
        self,
        record: dict,
        candidate_bytes: bytes | None = None,
        meta: dict | None = None,
        data_samples: Samples | None = None,
    ) -> int:
        """A rejected update: the incumbent and the memory stay; the history row (with record["reasons"]),
        and optionally the rejected candidate (status 'rejected') and the data, are kept. Returns its id."""
        with self._lock, self._txn() as c:
            parent = self._incumbent_id(c)
            vid = None
            if candidate_bytes is not None:
                vid = self._insert_version(
                    c, parent, "rejected", candidate_bytes, meta or {}, record.get("metrics")
                )
            size = len(c.execute(_LIVE_IDS, (parent,)).fetchall())
            uid = self._write_history(c, "rejection", vid, parent, "rejected", record, size)
            self._write_data(c, uid, vid, "rejected", data_samples)
        return uid

    def rollback(self, version_id: int, reason: str = "") -> int:
        """Make an earlier version incumbent again, with the memory it had; the current incumbent becomes
        'rolled-back'. Recorded in the history. Returns version_id."""
        with self._lock, self._txn() as c:
            row = c.execute("SELECT status FROM versions WHERE id = ?", (int(version_id),)).fetchone()
            if row is None:
                raise StoreError(f"{self.path}: no policy version {version_id}")
            if row[0] == "rejected":
                raise StoreError(f"version {version_id} was rejected by the gate and cannot become incumbent")
            current = self._incumbent_id(c)
            if current == version_id:
                return version_id
            c.execute("UPDATE versions SET status = 'rolled-back' WHERE id = ?", (current,))
            c.execute("UPDATE versions SET status = 'incumbent' WHERE id = ?", (int(version_id),))
            size = len(c.execute(_LIVE_IDS, (int(version_id),)).fetchall())
            rec = {"reason": reason, "from": current, "to": int(version_id)}
            self._write_history(c, "rollback", int(version_id), current, "rollback", rec, size)
        return int(version_id)

    def set_metrics(self, version_id: int, metrics: dict) -> None:
        """Attach (replace) a version's metrics, e.g. measured after it drove."""
        with self._lock, self._txn() as c:
            if (
                c.execute(
                    "UPDATE versions SET metrics = ? WHERE id = ?", (_json(metrics), int(version_id))
                ).rowcount
                != 1
            ):
                raise StoreError(f"{self.path}: no policy version {version_id}")

    # ------------------------------------------------------------------ reading
    def load_version(self, version_id: int) -> tuple[bytes, dict]:
        """(policy bytes, meta) of a version; the bytes are checked against their sha256."""
        with self._lock:
            rows = self._read("SELECT weights, sha256, meta FROM versions WHERE id = ?", (int(version_id),))
        if not rows:
            raise StoreError(f"{self.path}: no policy version {version_id}")
        weights, sha, meta = rows[0]
        weights = bytes(weights)
        if _sha256(weights) != sha:
            raise StoreError(
                f"{self.path}: the weights of version {version_id} do not match their sha256 "
                f"(stored {sha[:12]}..., actual {_sha256(weights)[:12]}...): "
                "the store is corrupt; roll back to another version"
            )
        return weights, json.loads(meta)

    def incumbent(self) -> tuple[int, bytes, dict]:
        with self._lock:
            rows = self._read("SELECT id FROM versions WHERE status = 'incumbent'")
            if not rows:
                raise StoreError(f"{self.path} has no policy yet (init_lineage first)")
            vid = int(rows[0][0])
            b, meta = self.load_version(vid)
        return vid, b, meta

    def versions(self) -> list[dict]:
        with self._lock:
            rows = self._read(
                "SELECT id, parent, created, status, sha256, length(weights), meta, metrics "
                "FROM versions ORDER BY id"
            )
        keys = ("id", "parent", "created", "status", "sha256", "size", "meta", "metrics")
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for v in out:
            v["meta"], v["metrics"] = json.loads(v["meta"]), json.loads(v["metrics"])
        return out

    def memory(self, version_id: int | None = None) -> Memory:
        """The episodic memory of the incumbent (or of `version_id`), with store ids and adding version."""
        with self._lock:
            if version_id is None:
                rows = self._read("SELECT id FROM versions WHERE status = 'incumbent'")
                if not rows:
                    raise StoreError(f"{self.path} has no policy yet (init_lineage first)")
                version_id = rows[0][0]
            rows = self._read(_LIVE, (int(version_id),))
        if not rows:
            return Memory.empty()
        a = np.array(rows, dtype=float)  # (M, 2 + 4 + 2)
        nf = len(FEATURES)
        return Memory(
            a[:, 2 : 2 + nf],
            a[:, 2 + nf],
            a[:, 3 + nf],
            ids=a[:, 0].astype(np.int64),
            version=a[:, 1].astype(np.int64),
        )

    def updates(self) -> list[dict]:
        with self._lock:
            rows = self._read(
                "SELECT id, created, kind, version, parent, decision, screened, kept, memory_size, "
                "update_time, reasons, record FROM updates ORDER BY id"
            )
        keys = ("id", "created", "kind", "version", "parent", "decision", "screened", "kept", "memory_size",
                "update_time", "reasons", "record")  # fmt: skip
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for u in out:
            u["reasons"], u["record"] = json.loads(u["reasons"]), json.loads(u["record"])
        return out

    def data(self, kinds: tuple[str, ...] = ("demo", "update")) -> Samples:
        """All learned-from samples of the given kinds, in the order they were stored (e.g. for the offline
        IL comparison scheme, which retrains on everything)."""
        with self._lock:
            rows = self._read(
                f"SELECT n, dim, s, delta, t FROM data WHERE kind IN ({','.join('?' * len(kinds))}) "
                "ORDER BY id",
                tuple(kinds),
            )
        parts = [
            Samples(
                np.frombuffer(s, dtype=np.float32).reshape(n, dim).astype(float),
                np.frombuffer(d, dtype=np.float32).astype(float),
                np.frombuffer(t, dtype=np.float64).copy(),
            )
            for n, dim, s, d, t in rows
        ]
        return Samples.concat(parts)

    def export(self, version_id: int, file) -> FsPath:
        """Write a version's policy file (its safetensors bytes, checked) to `file`, atomically (temp file +
        rename). `file` is the caller's explicit destination and may lie anywhere."""
        b, _ = self.load_version(version_id)
        dest = FsPath(file)
        if dest.is_dir():
            raise StoreError(f"export destination {dest} is a folder; give a file name")
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", dir=dest.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(b)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, dest)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return dest
