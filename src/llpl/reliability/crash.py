"""Crash consistency: kill -9 at random moments while the knowledge store is written, then reopen it.

Three kinds of writer run in a forked child process, each reporting every commit it *completed* through a
pipe (the report is sent after `commit_update` returned, so a reported commit is durable by SQLite's
promise with synchronous=FULL):
- "insert":  memory inserts: commit_update with a memory grown by update_memory (eq. 16-20) and its data;
- "version": policy-version writes: a perturbed real policy saved to `policy.safetensors` (atomic rename)
             and committed as a new version;
- "update":  whole lifelong updates (Updater.update: screening, A-GEM, gate, commit or rejection).
The parent waits for a random number of commits, sleeps a random fraction of a commit, sends SIGKILL, then
reopens the store and checks: it opens; every reported version is there, its weights pass their sha256 and
load as a Policy; every reported memory is there sample for sample (hash of features and labels); every
reported data block is there; the policy file (version mode) loads.

Plus the full-disk (ENOSPC) and read-only cases: each must end in a clear error and leave the incumbent
byte-identical. Tests run as root, where chmod does not stop writes, so read-only is tested two ways: the
store refuses a folder or database with no write bit (an explicit mode-bit check in KnowledgeStore, which
root would otherwise bypass), and a connection opened with SQLite's URI `mode=ro` refuses the write.
"""

from __future__ import annotations

import errno
import hashlib
import multiprocessing as mp
import os
import shutil
import signal
import sqlite3
import stat
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path as FsPath

import numpy as np

MODES = ("insert", "version", "update")
L, T_WIN = 2.58, 0.3  # wheelbase [m], feature window [s]


@dataclass(frozen=True)
class CrashConfig:
    trials: int = 120  # kill -9 trials in all, shared evenly by MODES
    seed: int = 0
    max_commits_before_kill: int = 3  # the parent waits for 1..this many reported commits
    commit_timeout: float = 60.0  # a child that reports nothing for this long is a failure [s]


# ------------------------------------------------------------------------------------------- data
def arcs(n: int, rng: np.random.Generator, t0: float = 0.0):
    """Kinematic-bicycle steady arcs as samples (features FEATURES order, label delta [rad])."""
    from llpl.data.features import Samples

    v = rng.uniform(8, 16, n)
    delta = rng.uniform(-0.06, 0.06, n)
    r = v * np.tan(delta) / L
    s = np.column_stack([v, r, v * T_WIN * r * T_WIN / 2, r * T_WIN])
    return Samples(s, delta, t0 + np.arange(n) * 0.01, {"window": T_WIN})


def memory_hash(mem) -> str:
    """sha256 of a memory's features and labels in store row-id order."""
    order = np.argsort(mem.ids, kind="stable")
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mem.s[order], dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mem.delta[order], dtype=np.float64).tobytes())
    return h.hexdigest()


_POLICY_CACHE: dict[int, tuple[bytes, object]] = {}


def rough_policy(seed: int = 0):
    """(policy, demo samples): an under-trained IL policy on arcs, so updates have room to improve it."""
    import torch

    from llpl.learn.imitation import ILConfig, train_il

    if seed not in _POLICY_CACHE:
        torch.set_num_threads(1)
        demo = arcs(3000, np.random.default_rng(seed))
        pol, _ = train_il(
            demo, ILConfig(max_epochs=2, lr=1e-3), torch.Generator().manual_seed(seed), steer_max=0.5
        )
        _POLICY_CACHE[seed] = (pol.to_bytes(), demo)
    from llpl.policy.mlp import Policy

    b, demo = _POLICY_CACHE[seed]
    return Policy.from_bytes(b), demo


def new_store(folder: FsPath, seed: int):
    from llpl.learn.lifelong import new_lineage

    pol, demo = rough_policy(0)
    return new_lineage(pol, demo, folder, 0.1, np.random.default_rng(seed))


# ------------------------------------------------------------------------------------------- the writers
def _writer(mode: str, folder: str, seed: int, conn) -> None:
    """The child: write forever, reporting every completed commit. Never returns (killed)."""
    import torch

    torch.set_num_threads(1)
    from llpl.learn.knowledge import update_memory
    from llpl.learn.store import KnowledgeStore
    from llpl.policy.mlp import tensors_sha256

    rng = np.random.default_rng(seed)
    folder = FsPath(folder)
    if mode == "update":
        from llpl.learn.agem import AgemConfig
        from llpl.learn.lifelong import LifelongConfig, Updater, open_lineage

        store, policy = open_lineage(folder)
        cfg = LifelongConfig(method="llpl", update="agem", agem=AgemConfig(epochs=10))  # a short update
        up = Updater(policy, store.memory(), cfg, torch.Generator().manual_seed(seed), store)
        i = 0
        while True:
            res = up.update(arcs(800, rng, t0=100.0 * (i + 1)))
            rec = {"i": i, "accepted": bool(res.accepted), "vid": res.version}
            if res.accepted:
                rec.update(n=len(up.memory), hash=memory_hash(up.memory), data=int(res.record["kept"]),
                           sha=tensors_sha256(up.policy.tensors()))  # fmt: skip
            conn.send(rec)
            i += 1
    store = KnowledgeStore(folder)
    from llpl.learn.lifelong import open_lineage

    _, policy = open_lineage(folder)
    i = 0
    while True:
        mem = store.memory()
        if mode == "insert":
            d = arcs(400, rng, t0=10.0 * i)
            new, st = update_memory(mem, d.s, d.delta, np.zeros(4), np.ones(4), 0.5)
            b = policy.to_bytes()
        else:  # version: a new policy file (atomic write) and a new version with the memory unchanged
            import torch

            with torch.no_grad():
                for p in policy.net.parameters():
                    p.add_(
                        1e-3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed * 1000 + i))
                    )
            policy.refresh()
            policy.save(folder / "policy.safetensors")
            b = policy.to_bytes()
            new, st, d = mem, {}, arcs(50, rng, t0=10.0 * i)
        vid = store.commit_update(b, {"i": i}, new, d, {"screened": len(d), **st})
        conn.send({"i": i, "accepted": True, "vid": vid, "n": len(new), "hash": memory_hash(new),
                   "data": len(d),
                   "sha": tensors_sha256(policy.tensors())})  # fmt: skip
        i += 1


def _drain(recv, reports: list) -> None:
    while True:
        try:
            if not recv.poll(0):
                return
            reports.append(recv.recv())
        except (EOFError, OSError):
            return


def verify(folder: FsPath, reports: list[dict], mode: str) -> dict:
    """Reopen after the kill and check everything the child reported as committed."""
    from llpl.learn.store import KnowledgeStore, StoreError
    from llpl.policy.mlp import Policy, PolicyFileError, tensors_sha256

    out = {"opens": False, "incumbent_loads": False, "versions": 0, "versions_failed": 0, "lost_samples": 0,
           "missing_versions": 0, "missing_history": 0, "policy_file_ok": None, "error": None}  # fmt: skip
    try:
        store = KnowledgeStore(folder)
    except StoreError as e:
        out["error"] = str(e)
        return out
    out["opens"] = True
    try:
        vid, b, _ = store.incumbent()
        Policy.from_bytes(b, f"{folder} v{vid}")
        out["incumbent_loads"] = True
    except (StoreError, PolicyFileError) as e:
        out["error"] = str(e)
    versions = {v["id"]: v for v in store.versions()}
    out["versions"] = len(versions)
    tensor_sha = {}  # version -> sha256 of its tensors (the bytes also hold the meta, e.g. its version id)
    for v in versions:
        try:
            tensor_sha[v] = tensors_sha256(
                Policy.from_bytes(store.load_version(v)[0], f"{folder} v{v}").tensors()
            )
        except (StoreError, PolicyFileError) as e:
            out["versions_failed"] += 1
            out["error"] = str(e)
    rejections = sum(1 for u in store.updates() if u["decision"] == "rejected")
    out["missing_history"] = max(0, sum(1 for r in reports if not r.get("accepted")) - rejections)
    for r in reports:
        if not r.get("accepted"):
            continue
        v = r["vid"]
        if tensor_sha.get(v) != r["sha"]:
            out["missing_versions"] += 1
            out["lost_samples"] += r["n"] + r["data"]
            continue
        mem = store.memory(v)
        if len(mem) != r["n"] or memory_hash(mem) != r["hash"]:
            out["lost_samples"] += r["n"]
        n_data = store._read("SELECT COALESCE(SUM(n), 0) FROM data WHERE version = ?", (v,))[0][0]
        if n_data != r["data"]:
            out["lost_samples"] += abs(r["data"] - n_data)
    if mode == "version" and (folder / "policy.safetensors").exists():
        try:
            Policy.load(folder / "policy.safetensors")
            out["policy_file_ok"] = True
        except PolicyFileError as e:
            out["policy_file_ok"] = False
            out["error"] = str(e)
    store.close()
    return out


def crash_trial(folder: FsPath, mode: str, seed: int, config: CrashConfig = CrashConfig()) -> dict:
    """One kill -9 trial; returns the verification plus what the child had reported."""
    rng = np.random.default_rng([config.seed, seed])
    new_store(folder, seed).close()
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_writer, args=(mode, str(folder), seed, send), daemon=True)
    reports: list[dict] = []
    p.start()
    send.close()
    want = int(rng.integers(1, config.max_commits_before_kill + 1))
    stalled = False
    t_commit = []
    t_last = time.perf_counter()
    while len(reports) < want:
        if not recv.poll(config.commit_timeout):
            stalled = True
            break
        try:
            reports.append(recv.recv())
        except EOFError:
            stalled = True
            break
        now = time.perf_counter()
        t_commit.append(now - t_last)
        t_last = now
    # kill at a random moment within the next commit (its typical length: the median so far)
    delay = float(rng.uniform(0.0, 1.2)) * float(np.median(t_commit[1:] or t_commit or [0.05]))
    time.sleep(delay)
    os.kill(p.pid, signal.SIGKILL)
    p.join()
    _drain(recv, reports)
    recv.close()
    out = verify(folder, reports, mode)
    out.update(mode=mode, seed=seed, reported=len(reports), reports=reports, stalled=stalled, delay=delay,
               exitcode=p.exitcode, killed=p.exitcode == -signal.SIGKILL)  # fmt: skip
    return out


# figure name -> the trial field it counts
_TRIAL_FIELD = {
    "commits_reported": "reported",
    "killed_by_sigkill": "killed",
    "stores_open": "opens",
    "incumbent_loads": "incumbent_loads",
    "versions_checked": "versions",
    "versions_fail_to_load": "versions_failed",
    "committed_samples_lost": "lost_samples",
    "committed_versions_missing": "missing_versions",
    "rejections_missing": "missing_history",
}


def _totals(trials: list[dict], names: tuple[str, ...]) -> dict:
    """Each named figure summed over the trials."""
    return {name: sum(t[_TRIAL_FIELD[name]] for t in trials) for name in names}


def run_crash(base: FsPath, config: CrashConfig = CrashConfig(), progress=None) -> dict:
    """`config.trials` kill -9 trials over MODES; the figures."""
    import torch

    torch.set_num_threads(1)
    rough_policy(0)  # train before forking: every child inherits it
    base = FsPath(base)
    t0 = time.perf_counter()
    trials = []
    for k in range(config.trials):
        mode = MODES[k % len(MODES)]
        folder = base / f"trial-{k}"
        trials.append(crash_trial(folder, mode, k, config))
        shutil.rmtree(folder, ignore_errors=True)
        if progress is not None:
            progress((k + 1) / config.trials)
    per_mode = {}
    for m in MODES:
        tm = [t for t in trials if t["mode"] == m]
        per_mode[m] = {
            "trials": len(tm),
            **_totals(tm, ("commits_reported", "stores_open", "incumbent_loads", "versions_checked",
                           "versions_fail_to_load", "committed_samples_lost", "committed_versions_missing")),
            "accepted_reported": sum(1 for t in tm for r in t["reports"] if r.get("accepted")),
        }  # fmt: skip
    bad = [t for t in trials if not t["opens"] or not t["incumbent_loads"] or t["versions_failed"]
           or t["lost_samples"] or t["missing_versions"] or t["missing_history"] or t["stalled"]
           or t["policy_file_ok"] is False]  # fmt: skip
    return {
        "trials": len(trials),
        **_totals(
            trials,
            (
                "killed_by_sigkill",
                "stores_open",
                "incumbent_loads",
                "versions_fail_to_load",
                "committed_samples_lost",
                "committed_versions_missing",
                "rejections_missing",
            ),
        ),
        "policy_files_fail_to_load": sum(t["policy_file_ok"] is False for t in trials),
        "stalled_children": sum(t["stalled"] for t in trials),
        "per_mode": per_mode,
        "failures": bad,
        "seconds": time.perf_counter() - t0,
    }


# ---------------------------------------------------------------------------------- full disk, read-only
def _state(store) -> tuple:
    """What must not change: the incumbent id and bytes, and its memory."""
    vid, b, _ = store.incumbent()
    return vid, hashlib.sha256(b).hexdigest(), memory_hash(store.memory())


@contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class _HalfFull:
    """A file that writes half of what it is given and then raises ENOSPC: a disk that fills mid-write."""

    def __init__(self, f):
        self.f = f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()
        return False

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        _enospc()

    def __getattr__(self, name):  # flush, fileno: the real file's
        return getattr(self.f, name)


def fault_cases(base: FsPath) -> list[dict]:
    """Full disk and read-only: each row says whether the error was clear and the incumbent intact."""
    from llpl import files
    from llpl.data.logs import read_log, write_log
    from llpl.learn.knowledge import update_memory
    from llpl.learn.store import KnowledgeStore, StoreError
    from llpl.reliability.corpus import good_log

    base = FsPath(base)
    rows = []

    def row(case, how, error, clear, intact, extra=""):
        rows.append({"case": case, "how": how, "error": error[:300] if error else None,
                     "clear_error": bool(clear), "incumbent_identical": bool(intact),
                     "note": extra})  # fmt: skip

    def update_args(store, rng, n=400):
        mem = store.memory()
        d = arcs(n, rng)
        new, st = update_memory(mem, d.s, d.delta, np.zeros(4), np.ones(4), 0.5)
        return new, d, {"screened": n, **st}

    rng = np.random.default_rng(0)
    pol, _ = rough_policy(0)
    # 1. store: the disk fills up in the middle of an update (SQLite page limit: SQLITE_FULL)
    folder = base / "full"
    store = new_store(folder, 0)
    before = _state(store)
    pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
    store._conn.execute(f"PRAGMA max_page_count = {pages + 2}")
    new, d, rec = update_args(store, rng, n=5000)
    err = None
    try:
        store.commit_update(pol.to_bytes(), {}, new, d, rec)
    except StoreError as e:
        err = str(e)
    store.close()
    store = KnowledgeStore(folder)
    row("store commit, disk full", "PRAGMA max_page_count", err, err and "full" in err and str(folder) in err,
        _state(store) == before)  # fmt: skip
    store.close()
    # 2. the same when the OS answers ENOSPC on the write itself (no tmpfs for non-root: patched os.write
    #    below SQLite is not reachable from Python, so the policy file and the log writer are patched)
    fn = base / "policy.safetensors"
    pol.save(fn)
    old = fn.read_bytes()
    other = pol.copy()
    with _patched(files.os, "fsync", _enospc):
        err = None
        try:
            other.save(fn)
        except OSError as e:
            err = f"{type(e).__name__}: {e}"
    left = [p.name for p in base.iterdir() if p.name.startswith(".policy")]
    row("policy file save, disk full", "os.fsync raises ENOSPC", err, err and "No space" in err,
        fn.read_bytes() == old and not left, f"temp files left: {left}")  # fmt: skip
    lf = base / "log.parquet"
    write_log(good_log(), lf)
    old = lf.read_bytes()
    fdopen = files.os.fdopen

    def half_then_enospc(fd, mode):  # the log's temporary file takes half of the bytes, then the disk is full
        return _HalfFull(fdopen(fd, mode))

    with _patched(files.os, "fdopen", half_then_enospc):
        err = None
        try:
            write_log(good_log(), lf)
        except OSError as e:
            err = f"{type(e).__name__}: {e}"
    left = [p.name for p in base.iterdir() if p.name.startswith("log.parquet.") or p.name.startswith(".log")]
    read_log(lf)
    row("log write, disk full", "the file write raises ENOSPC halfway", err, err and "No space" in err,
        lf.read_bytes() == old and not left, f"temp files left: {left}")  # fmt: skip
    # 3. read-only store: no write bits on the folder and database (refused at open, also for root)
    folder = base / "ro"
    store = new_store(folder, 1)
    before = _state(store)
    store.close()
    db = folder / "store.db"
    db_bytes = db.read_bytes()
    mode_f, mode_d = folder.stat().st_mode, db.stat().st_mode
    os.chmod(db, stat.S_IRUSR | stat.S_IRGRP)
    os.chmod(folder, stat.S_IRUSR | stat.S_IXUSR)
    err = None
    try:
        KnowledgeStore(folder).close()
    except StoreError as e:
        err = str(e)
    intact = db.read_bytes() == db_bytes
    os.chmod(folder, mode_f)
    os.chmod(db, mode_d)
    store = KnowledgeStore(folder)
    row("store open, chmod read-only", "chmod a-w (mode-bit check; root ignores chmod)", err,
        err and "read-only" in err, intact and _state(store) == before)  # fmt: skip
    # 4. read-only database connection (SQLite URI mode=ro): the commit is refused
    rw = store._conn
    store._conn = sqlite3.connect(
        f"file:{db}?mode=ro", uri=True, isolation_level=None, check_same_thread=False
    )
    new, d, rec = update_args(store, rng)
    err = None
    try:
        store.commit_update(pol.to_bytes(), {}, new, d, rec)
    except StoreError as e:
        err = str(e)
    store._conn.close()
    store._conn = rw
    row("store commit, read-only database", "sqlite3 URI mode=ro", err, err and "read-only" in err,
        _state(store) == before)  # fmt: skip
    store.close()
    return rows
