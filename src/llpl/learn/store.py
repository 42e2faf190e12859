"""The knowledge store: one embedded SQLite database (`store.db`) per policy lineage.

It holds everything a lineage has learned, so that a vehicle can be trusted with updates:
- every policy version: weights (safetensors bytes, opaque here), their sha256, the normaliser and settings
  (JSON), parent, time, metrics (what its update's gate measured, or its training's; the road's verdict on
  it once it has driven: `add_metrics`), status (incumbent / accepted / rolled-back; the schema also
  admits 'rejected', which this code no longer writes: a rejection is a history row, its candidate is not
  kept);
- the episodic memory M (eq. 16-20): every sample with its row id and the version that added it;
- the data each version learned from (float32 blobs, one row per accepted update; the demonstration at
  init);
- the update history: screened, kept, memory size, update time, gate decision and reasons.

Durability: WAL journal, synchronous=FULL, and one update is ONE transaction (`commit_update`): the new
version becomes incumbent, the memory changes, the data and the history row are written together or not at
all. After a crash at any moment (SIGKILL, power loss) SQLite's recovery leaves the last committed state:
the store opens, the last committed incumbent loads, no committed sample is lost.

Memory with history: memory samples are never deleted. Each version stores the samples it added (one
`memory_added` row: consecutive row ids first_id.., float64 blobs of features, labels and scores) and the
row ids it removed (a sample replaced by a better one, eq. 17; one `memory_removed` row). The memory of
version v is what v and its ancestors added minus what they removed, so `rollback` restores the policy
*and* the memory it was trained against, and nothing committed is ever lost. Blobs per version rather than
one SQL row per sample: Python's sqlite3 needs ~0.5 s to fetch 50k rows, the blobs take milliseconds
(measured), and an update must stay well under 1 s.

Every blob read back is checked as it was on write (length, and finite values): a damaged one is a
StoreError that names the store, the table, the version and the column, never a numpy error.

Memory.ids link a Memory to rows of this store: `memory()` returns them, the knowledge functions keep them
for surviving samples and give -1 to new ones, and `commit_update` writes only the difference. A Memory built
by hand (ids -1) replaces the whole memory.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path as FsPath

import numpy as np

from llpl.data.features import FEATURES, Samples
from llpl.files import to_jsonable
from llpl.learn.knowledge import Memory

FORMAT = "llpl-knowledge-store"
SCHEMA_VERSION = "1"
DB_NAME = "store.db"
# what a store without a version (a start cut short) needs
NO_POLICY = "its start was cut short; `llpl train --store` starts it again (`init_lineage` in code)"
STATUSES = ("incumbent", "accepted", "rejected", "rolled-back")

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
CREATE TABLE memory_added (               -- the samples a version added to the memory
    version INTEGER PRIMARY KEY REFERENCES versions(id),
    first_id INTEGER NOT NULL,              -- their row ids are first_id .. first_id + n - 1
    n INTEGER NOT NULL, dim INTEGER NOT NULL,
    s BLOB NOT NULL,                        -- (n, dim) float64 raw features, FEATURES order
    delta BLOB NOT NULL,                    -- (n,) float64 steering label [rad]
    score BLOB NOT NULL                     -- (n,) float64 EVAL (eq. 19 by default)
);
CREATE TABLE memory_removed (             -- the row ids a version removed (replaced, eq. 17)
    version INTEGER PRIMARY KEY REFERENCES versions(id),
    n INTEGER NOT NULL,
    ids BLOB NOT NULL                       -- (n,) int64
);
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


class StoreError(RuntimeError):
    """A knowledge store that cannot be opened or written, or whose content fails its checks."""


class IncumbentChanged(StoreError):
    """An update trained from one version while the store's incumbent became another (an operator's
    `rollback`, or a second writer): nothing of it was written."""


def _json(obj) -> str:
    """A record, metadata or metrics as the store's JSON text."""
    return json.dumps(to_jsonable(obj), allow_nan=True)


def _member(sorted_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
    """x in sorted_ref, elementwise, by binary search (np.isin/np.unique hash and are ~10x slower here)."""
    if len(sorted_ref) == 0:
        return np.zeros(len(x), dtype=bool)
    i = np.minimum(np.searchsorted(sorted_ref, x), len(sorted_ref) - 1)
    return sorted_ref[i] == x


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


class KnowledgeStore:
    """One policy lineage in `folder/store.db`. `create=True` makes the folder and database if missing.

    Thread-safe (one lock; the lifelong loop may commit from a background thread). Use as a context manager
    or call close().
    """

    def __init__(self, folder, create: bool = False, readonly: bool = False):
        """`readonly`: to inspect, load or export (`llpl policy list|show|export`, a store as a controller);
        any write is refused. It also opens a store on a read-only file system, with every committed update:
        one still in the write-ahead log (a writer that stopped before SQLite's checkpoint) is read from a
        private copy of the database and its log (`_copy`), since SQLite can read that log only where it
        can write next to it.

        `create`: a store with no tables yet (a start cut short before its schema was committed) is
        started afresh; one with a schema but no version takes `init_lineage` (`holds_lineage` says no)."""
        self.folder = FsPath(folder)
        self.path = self.folder / DB_NAME
        self._lock = threading.RLock()
        self._conn = None
        # the private copy a read-only store with a write-ahead log is read from (`_private_copy`)
        self._copy: FsPath | None = None
        if create and readonly:
            raise ValueError("a store cannot be created read-only")
        if self.folder.exists() and not self.folder.is_dir():  # a policy file given where a store goes
            raise StoreError(f"{self.folder} is a file, not a knowledge store folder")
        if create:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise StoreError(f"cannot create knowledge store folder {self.folder}: {e.strerror}") from e
        elif not self.path.exists():
            raise StoreError(
                f"no knowledge store at {self.folder} ({DB_NAME} missing; `llpl train --store` starts one, "
                "KnowledgeStore(folder, create=True) in code)"
            )
        if not create and self.path.stat().st_size == 0:  # opening it would write a database header into it
            raise StoreError(f"{self.path} is empty: not a knowledge store (nothing was written to it)")
        for name in (DB_NAME, DB_NAME + "-wal", DB_NAME + "-shm"):
            self._inside(self.folder / name)
        # root passes os.access whatever the mode bits say: a folder or database with no write bit at all
        # is read-only by intent, so it is refused for everyone unless opened `readonly`
        protected = [p for p in (self.folder, self.path) if p.exists() and not p.stat().st_mode & 0o222]
        writable = (not protected and os.access(self.folder, os.W_OK)
                    and (not self.path.exists() or os.access(self.path, os.W_OK)))  # fmt: skip
        if not (writable or readonly):
            raise StoreError(
                f"knowledge store folder {self.folder} is read-only: a store needs write access to the "
                f"folder (SQLite keeps its write-ahead log {DB_NAME}-wal next to the database)"
            )
        source = self.path
        wal = self.folder / (DB_NAME + "-wal")
        if readonly and not writable and wal.exists() and wal.stat().st_size > 0:
            source = self._private_copy(wal)
        # read-only: mode=ro, and where nobody can write also immutable (SQLite's WAL readers would otherwise
        # need to create the -shm file next to the database; immutable ignores the -wal file, which is why
        # a non-empty one is read from a copy instead)
        immutable = not writable and self._copy is None
        target = f"{source.resolve().as_uri()}?mode=ro" + ("&immutable=1" if immutable else "")
        mode = "wal"
        try:
            self._conn = sqlite3.connect(target if readonly else self.path, uri=readonly, timeout=30.0,
                                         isolation_level=None, check_same_thread=False)  # fmt: skip
            if not readonly:
                mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                self._conn.execute("PRAGMA synchronous=FULL")
                self._conn.execute("PRAGMA foreign_keys=ON")
            # no table at all: nothing was committed to it (a start cut short), so it is started afresh
            if create and not self._conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
                self._create_schema()
            self._check_format()
        except sqlite3.DatabaseError as e:
            self._close_quietly()
            raise StoreError(
                f"{self.path} is not a readable knowledge store (corrupt or not a database): {e}"
            ) from e
        except BaseException:
            self._close_quietly()
            raise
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

    def _private_copy(self, wal: FsPath) -> FsPath:
        """The database and its write-ahead log copied into a temporary folder (removed on close), where
        SQLite can read the log: the store's folder cannot be written, and opened `immutable` SQLite would
        ignore the log and with it every update committed since the last checkpoint."""
        self._copy = FsPath(tempfile.mkdtemp(prefix="llpl-store-"))
        try:
            shutil.copyfile(self.path, self._copy / DB_NAME)
            shutil.copyfile(wal, self._copy / wal.name)
        except OSError as e:
            self._close_quietly()
            raise StoreError(
                f"{self.path} is read-only and its write-ahead log {wal.name} holds committed updates; "
                f"copying both to read them failed ({e.strerror}): nothing was opened"
            ) from e
        return self._copy / DB_NAME

    def _close_quietly(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            try:
                conn.close()
            except sqlite3.Error:
                pass
            self._conn = None
        if getattr(self, "_copy", None) is not None:
            shutil.rmtree(self._copy, ignore_errors=True)
            self._copy = None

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
        if not self._conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()[0]:
            raise StoreError(
                f"{self.path} holds no knowledge store yet (an empty database: its start was cut short); "
                "`llpl train --store` or KnowledgeStore(folder, create=True) starts one in it"
            )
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
            if isinstance(e, sqlite3.Error):
                raise self._translate(e) from e
            raise
        finally:
            c.close()

    @contextmanager
    def _snapshot(self):
        """A read transaction: several SELECTs see one committed state even while another process writes."""
        if self._conn is None:
            raise StoreError(f"knowledge store {self.path} is closed")
        c = self._conn.cursor()
        try:
            c.execute("BEGIN")
            yield c
        except sqlite3.Error as e:
            raise self._translate(e) from e
        finally:
            try:
                self._conn.execute("COMMIT")
            except sqlite3.Error:
                pass
            c.close()

    def _translate(self, e: sqlite3.Error) -> StoreError:
        """An SQLite error as the StoreError that says what it means for the store."""
        msg = str(e)
        keep = "nothing of this write was committed; the store keeps its last committed state"
        if "full" in msg:
            return StoreError(f"{self.path}: database or disk is full; {keep}")
        if "readonly" in msg or "read-only" in msg:
            return StoreError(f"{self.path} is read-only ({msg}); {keep}")
        if "Could not decode" in msg:  # a TEXT value damaged into bytes that are no UTF-8: a read fails too
            return StoreError(f"{self.path} is corrupt: {msg}; roll back past the version it names, or "
                              "restore the store from a copy")  # fmt: skip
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
            raise StoreError(f"{self.path} has no policy yet: {NO_POLICY}")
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

    def _ancestors(self, c, version_id: int) -> list[int]:
        """version_id and its ancestors, oldest first."""
        parents = dict(c.execute("SELECT id, parent FROM versions").fetchall())
        chain, v = [], int(version_id)
        while v is not None:
            if v not in parents or len(chain) > len(parents):
                raise StoreError(f"{self.path}: version {version_id} has a broken parent chain (at {v})")
            chain.append(v)
            v = parents[v]
        return chain[::-1]

    def _live(self, c, version_id: int, values: bool = True):
        """The memory of a version: (ids, version, s, delta, score) arrays, ids ascending."""
        anc = self._ancestors(c, version_id)
        q = ",".join("?" * len(anc))
        cols = "version, first_id, n, dim, s, delta, score" if values else "version, first_id, n, dim"
        segs = c.execute(
            f"SELECT {cols} FROM memory_added WHERE version IN ({q}) ORDER BY version", anc
        ).fetchall()
        rem = c.execute(f"SELECT version, n, ids FROM memory_removed WHERE version IN ({q})", anc).fetchall()
        removed = [
            self._blob(b, np.int64, (n,), f"memory_removed of version {v}, column ids") for v, n, b in rem
        ]
        ids = np.concatenate(
            [np.arange(r[1], r[1] + r[2], dtype=np.int64) for r in segs] or [np.zeros(0, np.int64)]
        )
        ver = np.concatenate([np.full(r[2], r[0], dtype=np.int64) for r in segs] or [np.zeros(0, np.int64)])
        keep = ~_member(np.sort(np.concatenate(removed)), ids) if removed else np.ones(len(ids), dtype=bool)
        if not values:
            return ids[keep], ver[keep]
        what = "memory_added of version {}, column {}"
        s = [self._blob(r[4], np.float64, (r[2], r[3]), what.format(r[0], "s")) for r in segs]
        d = [self._blob(r[5], np.float64, (r[2],), what.format(r[0], "delta")) for r in segs]
        sc = [self._blob(r[6], np.float64, (r[2],), what.format(r[0], "score")) for r in segs]
        dim = segs[0][3] if segs else len(FEATURES)
        s = np.concatenate(s) if s else np.zeros((0, dim))
        d = np.concatenate(d) if d else np.zeros(0)
        sc = np.concatenate(sc) if sc else np.zeros(0)
        return ids[keep], ver[keep], s[keep], d[keep], sc[keep]

    def _blob(self, b, dtype, shape: tuple, what: str) -> np.ndarray:
        """A stored array, checked as it was on write: whole values, the shape its row names and (floats)
        every value finite; else a StoreError naming `what` (table, version, column)."""
        size = np.dtype(dtype).itemsize
        if not isinstance(b, bytes) or len(b) % size:
            got = f"{len(b)} bytes" if isinstance(b, bytes) else f"a {type(b).__name__}, not a blob"
            raise StoreError(
                f"{self.path}: {what} is {got}, not whole {size}-byte values: the store is corrupt"
            )
        a = np.frombuffer(b, dtype=dtype)
        if a.size != int(np.prod(shape)):
            raise StoreError(
                f"{self.path}: {what} holds {a.size} values, expected {shape}: the store is corrupt"
            )
        bad = ~np.isfinite(a) if a.dtype.kind == "f" else None
        if bad is not None and bad.any():
            raise StoreError(
                f"{self.path}: {what} holds {int(bad.sum())} non-finite values (the first at value "
                f"{int(np.argmax(bad))}), which no write stores: the store is corrupt"
            )
        return a.reshape(shape)

    def _insert_memory(self, c, mem: Memory, idx: np.ndarray, version: int) -> np.ndarray:
        """Store mem[idx] as the samples `version` added; returns their row ids (consecutive)."""
        if mem.s.shape[1] != len(FEATURES):
            raise StoreError(
                f"memory features have {mem.s.shape[1]} columns, the store keeps {len(FEATURES)}"
            )
        s, d, sc = mem.s[idx], mem.delta[idx], mem.score[idx]
        bad = ~(np.isfinite(s).all(axis=1) & np.isfinite(d) & np.isfinite(sc))
        if bad.any():
            raise StoreError(
                f"memory sample {int(idx[np.flatnonzero(bad)[0]])} is not finite; nothing written"
            )
        first = int(c.execute("SELECT COALESCE(MAX(first_id + n), 1) FROM memory_added").fetchone()[0])
        c.execute(
            "INSERT INTO memory_added (version, first_id, n, dim, s, delta, score) VALUES (?,?,?,?,?,?,?)",
            (version, first, len(idx), s.shape[1], _f64(s), _f64(d), _f64(sc)),
        )
        return np.arange(first, first + len(idx), dtype=np.int64)

    def _write_memory(self, c, version: int, parent: int, mem: Memory):
        """Write the difference between the parent's memory and `mem` as of `version`; returns the
        (positions, row ids) of the samples added."""
        live = np.sort(self._live(c, parent, values=False)[0])
        ids = mem.ids
        known_pos = np.flatnonzero((ids >= 0) & _member(live, ids))  # live is ascending
        # a row id may survive once; a second copy of the same row is a new sample
        order = known_pos[np.argsort(ids[known_pos], kind="stable")]
        first = np.ones(len(order), dtype=bool)
        first[1:] = ids[order[1:]] != ids[order[:-1]]
        keep_pos = np.sort(order[first])
        is_new = np.ones(len(mem), dtype=bool)
        is_new[keep_pos] = False
        new_pos = np.flatnonzero(is_new)
        removed = live[~_member(np.sort(ids[keep_pos]), live)]
        if len(removed):
            c.execute(
                "INSERT INTO memory_removed (version, n, ids) VALUES (?, ?, ?)",
                (version, len(removed), np.ascontiguousarray(removed, dtype=np.int64).tobytes()),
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
        bad = ~(np.isfinite(s).all(axis=1) & np.isfinite(d) & np.isfinite(t))
        if bad.any():  # as the memory's (`_insert_memory`): a reader refuses what is not finite
            raise StoreError(f"data sample {int(np.flatnonzero(bad)[0])} is not finite; nothing written")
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
        """The lineage's first version (incumbent), its initial memory and its demonstration data; `metrics`:
        what its training measured (`new_lineage`: the imitation's validation)."""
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
        parent: int | None = None,
    ) -> int:
        """One accepted update, ONE transaction: the candidate becomes incumbent (the old one 'accepted'),
        the memory becomes `new_memory`, the data it learned from and the history row are written, the
        version with `metrics` (what its gate measured, `Updater`). On success
        new_memory.ids / .version of the new rows are filled in. `parent`: the version the candidate was
        trained from; when the incumbent is another by now, `IncumbentChanged` and nothing is written (the
        candidate and its memory belong to a lineage the operator has left)."""
        with self._lock, self._txn() as c:
            incumbent = self._incumbent_id(c)
            if parent is not None and int(parent) != incumbent:
                raise IncumbentChanged(
                    f"{self.path}: the update was trained from version {parent}, but the incumbent is now "
                    f"version {incumbent} (a rollback, or another writer's update, meanwhile); nothing of it "
                    "was written"
                )
            parent = incumbent
            c.execute("UPDATE versions SET status = 'accepted' WHERE id = ?", (parent,))
            vid = self._insert_version(c, parent, "incumbent", candidate_bytes, meta, metrics)
            pos, row_ids = self._write_memory(c, vid, parent, new_memory)
            uid = self._write_history(c, "update", vid, parent, "accepted", record, len(new_memory))
            self._write_data(c, uid, vid, "update", data_samples)
        self._adopt(new_memory, pos, row_ids, vid)
        return vid

    def record_rejection(self, record: dict) -> int:
        """A rejected update: the incumbent and the memory stay; only its history row (with its reasons,
        record["gate_reasons"] or ["reasons"]) is written. Returns its id."""
        with self._lock, self._txn() as c:
            parent = self._incumbent_id(c)
            size = len(self._live(c, parent, values=False)[0])
            uid = self._write_history(c, "rejection", None, parent, "rejected", record, size)
        return uid

    def rollback(
        self, version_id: int, reason: str = "", details: dict | None = None, expected: int | None = None
    ) -> int:
        """Make an earlier version incumbent again, with the memory it had; the current incumbent becomes
        'rolled-back'. Recorded in the history (with `details` in its record). Returns version_id. Its
        weights are checked against their sha256 in the same transaction: a version that would not load is
        refused, and nothing changes. `expected`: the version the caller means to roll back from; when the
        incumbent is another by now (an operator's rollback, a second writer), `IncumbentChanged` and
        nothing changes (checked inside the transaction, so no other writer comes between)."""
        with self._lock, self._txn() as c:
            if expected is not None and (current := self._incumbent_id(c)) != int(expected):
                raise IncumbentChanged(
                    f"{self.path}: a rollback from version {expected} was asked, but the incumbent is now "
                    f"version {current}; nothing was changed"
                )
            row = c.execute(
                "SELECT status, CAST(weights AS BLOB), sha256 FROM versions WHERE id = ?", (int(version_id),)
            ).fetchone()
            if row is None:
                raise StoreError(f"{self.path}: no policy version {version_id}")
            if row[0] == "rejected":  # a status only older stores hold (the schema admits it)
                raise StoreError(f"version {version_id} was rejected by the gate and cannot become incumbent")
            self._checked(version_id, row[1], row[2], "cannot roll back to it; nothing was changed")
            current = self._incumbent_id(c)
            if current == version_id:
                return version_id
            c.execute("UPDATE versions SET status = 'rolled-back' WHERE id = ?", (current,))
            c.execute("UPDATE versions SET status = 'incumbent' WHERE id = ?", (int(version_id),))
            size = len(self._live(c, int(version_id), values=False)[0])
            rec = {**(details or {}), "reason": reason, "from": current, "to": int(version_id)}
            self._write_history(c, "rollback", int(version_id), current, "rollback", rec, size)
        return int(version_id)

    # ------------------------------------------------------------------ reading
    def load_version(self, version_id: int) -> tuple[bytes, dict]:
        """(policy bytes, meta) of a version; the bytes are checked against their sha256."""
        with self._lock:
            rows = self._read(
                "SELECT CAST(weights AS BLOB), sha256, meta FROM versions WHERE id = ?", (int(version_id),)
            )
        if not rows:
            raise StoreError(f"{self.path}: no policy version {version_id}")
        weights, sha, meta = rows[0]
        then = "this version cannot be loaded or exported; if it is the incumbent, roll back to another one"
        weights = self._checked(version_id, weights, sha, then)
        return weights, self._loads(meta, "versions", version_id, "meta")

    def _checked(self, version_id: int, weights, sha: str, then: str) -> bytes:
        """A version's weights, checked against their sha256 (a StoreError ending with `then`)."""
        weights = bytes(weights) if isinstance(weights, bytes | bytearray | memoryview) else b""
        if _sha256(weights) != sha:
            raise StoreError(
                f"{self.path}: the weights of version {version_id} do not match their sha256 (stored "
                f"{str(sha)[:12]}..., actual {_sha256(weights)[:12]}...): the store is corrupt; {then}"
            )
        return weights

    def _loads(self, text, table: str, row, column: str):
        """A JSON column, or a StoreError that says where it is damaged."""
        try:
            return json.loads(text)
        except (TypeError, ValueError, RecursionError) as e:
            raise StoreError(f"{self.path}: {table} row {row}, column {column}: not valid JSON ({e})") from e

    def incumbent(self) -> tuple[int, bytes, dict]:
        with self._lock:
            vid = self.incumbent_version()
            b, meta = self.load_version(vid)
        return vid, b, meta

    def incumbent_version(self) -> int:
        """The incumbent's version id alone (its weights are neither read nor checked)."""
        rows = self._read("SELECT id FROM versions WHERE status = 'incumbent'")
        if not rows:
            raise StoreError(f"{self.path} has no policy yet: {NO_POLICY}")
        return int(rows[0][0])

    def versions(self) -> list[dict]:
        with self._lock:
            rows = self._read(
                "SELECT id, parent, created, status, sha256, length(weights), meta, metrics "
                "FROM versions ORDER BY id"
            )
        keys = ("id", "parent", "created", "status", "sha256", "size", "meta", "metrics")
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for v in out:
            v["meta"], v["metrics"] = (self._loads(v[k], "versions", v["id"], k) for k in ("meta", "metrics"))
        return out

    def memory(self, version_id: int | None = None) -> Memory:
        """The episodic memory of the incumbent (or of `version_id`), with store ids and adding version."""
        with self._lock:
            if version_id is None:
                version_id = self.incumbent_version()
            with self._snapshot() as c:  # one read transaction: a consistent view against other writers
                if c.execute("SELECT 1 FROM versions WHERE id = ?", (int(version_id),)).fetchone() is None:
                    raise StoreError(f"{self.path}: no policy version {version_id}")
                ids, ver, s, d, sc = self._live(c, int(version_id))
        return Memory(s.copy(), d.copy(), sc.copy(), ids=ids, version=ver)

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
            u["reasons"], u["record"] = (
                self._loads(u[k], "updates", u["id"], k) for k in ("reasons", "record")
            )
        return out

    def data(self, kinds: tuple[str, ...] = ("demo", "update")) -> Samples:
        """All learned-from samples of the given kinds (demo: the demonstration, update: each accepted
        update's), in the order they were stored (e.g. for the offline IL comparison scheme, which retrains
        on everything); each blob checked (`_blob`)."""
        with self._lock:
            rows = self._read(
                f"SELECT id, version, kind, n, dim, s, delta, t FROM data "
                f"WHERE kind IN ({','.join('?' * len(kinds))}) ORDER BY id",
                tuple(kinds),
            )
        parts = []
        for row, version, kind, n, dim, s, d, t in rows:
            what = f"data row {row} ({kind} of version {version}), column {{}}"
            parts.append(Samples(self._blob(s, np.float32, (n, dim), what.format("s")).astype(float),
                                 self._blob(d, np.float32, (n,), what.format("delta")).astype(float),
                                 self._blob(t, np.float64, (n,), what.format("t")).copy()))  # fmt: skip
        return Samples.concat(parts)

    def add_metrics(self, version_id: int, metrics: dict) -> None:
        """Add to a version's metrics what is known only later (the road's verdict once it has driven,
        `Updater._road`); one transaction, the keys it had stay unless given again."""
        with self._lock, self._txn() as c:
            row = c.execute("SELECT metrics FROM versions WHERE id = ?", (int(version_id),)).fetchone()
            if row is None:
                raise StoreError(f"{self.path}: no policy version {version_id}")
            merged = {**self._loads(row[0], "versions", version_id, "metrics"), **metrics}
            c.execute("UPDATE versions SET metrics = ? WHERE id = ?", (_json(merged), int(version_id)))


def holds_lineage(folder) -> bool:
    """Whether `folder` holds a lineage (a knowledge store with a policy version), to refuse before
    minutes of training rather than after. A store whose start was cut short (no schema yet, or no version)
    holds none: it is opened as `create=True` opens it, and `init_lineage` starts it. StoreError: a file
    that is not a knowledge store, or a folder that cannot be written."""
    if FsPath(folder).exists() and not FsPath(folder).is_dir():
        raise StoreError(f"{folder} is a file, not a knowledge store folder")
    path = FsPath(folder) / DB_NAME
    if not path.exists() or path.stat().st_size == 0:
        return False
    with KnowledgeStore(folder, create=True) as store:
        return bool(store._read("SELECT COUNT(*) FROM versions")[0][0])
