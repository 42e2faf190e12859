"""What every experiment shares: the setup (vehicle, plant, demonstration, imitation settings), the cached
initial policy per seed, a drive-and-update loop over the lifelong pieces, statistics over seeds and
atomic JSON results.

The expensive part of every experiment is the same: record the synthetic demonstration and train the
initial IL policy (eq. 8). `prepare()` does it once per (setup, seed) and caches the policy file and the
demonstration samples in the results folder, so the five experiments of `llpl reproduce` share them.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import platform
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath

import numpy as np
import torch

from llpl.data.features import DEFAULT_WINDOW, Samples, samples_from_log
from llpl.files import atomic_write, load_json, save_json, to_jsonable
from llpl.learn.imitation import ILConfig, train_il
from llpl.policy.mlp import Policy
from llpl.sim.rollout import rollout
from llpl.track.path import Path
from llpl.types import Log
from llpl.vehicle.params import Vehicle

Progress = Callable[[float], None] | None
# the modules `prepare` records a demonstration and trains the initial policy with (their llpl imports are
# followed by `code_fingerprint`); `Setup.key` adds this module's own source, where `prepare` is
INITIAL_POLICY_CODE = ("llpl.sim.drivers", "llpl.data.features", "llpl.learn.imitation")
# the libraries whose versions can change a result (`versions`)
NUMERIC_LIBRARIES = ("numpy", "scipy", "torch", "numba", "llvmlite", "osqp", "commonroad-vehicle-models")


@dataclass(frozen=True)
class Setup:
    """The vehicle, plant and initial policy shared by the experiments (the paper's sec. IV-A)."""

    vehicle: str = "bmw_320i"  # CommonRoad parameter set
    vehicle_overrides: tuple[tuple[str, float], ...] = ()  # e.g. (("m", 1600.0),) [SI units]
    model: str = "mb"  # the plant: CommonRoad multi-body model
    demo_minutes: float = 10.0  # synthetic human demonstration (paper: 10 min)
    demo_speeds: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0)  # its cruise speeds [m/s] (paper's)
    window: float = DEFAULT_WINDOW  # feature window dt [s] (eq. 5)
    il: ILConfig = field(default_factory=ILConfig)  # eq. (8) training (every sample: stride 2 drove worse)
    memory_fraction: float = 0.1  # initial episodic memory: share of the demonstration (Alg. 1 line 2)

    def load_vehicle(self) -> Vehicle:
        from llpl.vehicle import load_vehicle

        return load_vehicle(self.vehicle, dict(self.vehicle_overrides))

    def key(self) -> str:
        """A short hash of everything that determines the initial policy (the cache key): these settings, the
        code that records the demonstration and trains on it (`INITIAL_POLICY_CODE`), the source of this
        module (`prepare` itself; not the modules it imports, which would bring in the updates), and the
        numerical libraries' versions. A cache written by other code is not read."""
        d = {k: v for k, v in to_jsonable(self).items() if k != "memory_fraction"}
        d["code"] = code_fingerprint(*INITIAL_POLICY_CODE)
        d["prepare"] = _own_source_hash()
        return short_hash(d)


@dataclass
class Prepared:
    """A seed's initial policy, its demonstration samples and the initial episodic memory."""

    seed: int
    policy: Policy
    demo: Samples
    il_stats: dict
    cached: bool  # loaded from the cache (no demonstration recorded, no training)

    def memory(self, setup: Setup):
        from llpl.learn.knowledge import initial_memory

        return initial_memory(self.demo, fraction=setup.memory_fraction, rng=np.random.default_rng(self.seed))


def prepare(setup: Setup, seed: int, cache: FsPath | None = None, progress: Progress = None) -> Prepared:
    """Record the demonstration and train the initial policy for `seed`, or load both from `cache`. A cache
    folder is read only when it holds all three files (policy, demonstration, training statistics) and
    they load; anything less is a miss, trained again and written over. Each file is written atomically
    (a unique temporary name, then a rename), so runs sharing the cache (sweep cells) never read half a
    file or write into each other's."""
    torch.set_num_threads(1)  # 2 shared cores: one thread is faster than two fighting
    folder = FsPath(cache) / f"initial-{setup.key()}" / f"seed-{seed}" if cache is not None else None
    if folder is not None:
        hit = _load_prepared(folder, seed)
        if hit is not None:
            return hit
    from llpl.sim.drivers import record_demonstration

    vehicle = setup.load_vehicle()
    log = record_demonstration(
        setup.demo_minutes, vehicle, seed=seed, speeds=setup.demo_speeds, model=setup.model, progress=progress
    )
    demo = samples_from_log(log, window=setup.window)
    policy, stats = train_il(demo, setup.il, torch.Generator().manual_seed(seed), steer_max=vehicle.steer_max)
    policy.meta.update({"seed": seed, "vehicle": vehicle.name, "setup": setup.key()})
    stats = to_jsonable(stats)
    if folder is not None:
        buf = io.BytesIO()
        np.savez(buf, s=demo.s, delta=demo.delta, t=demo.t, window=setup.window)
        atomic_write(folder / "demo.npz", buf.getvalue())
        save_json(stats, folder / "il.json")
        policy.save(folder / "policy.safetensors")
    return Prepared(seed, policy, demo, stats, False)


PREPARED_FILES = ("policy.safetensors", "demo.npz", "il.json")  # a cache folder of `prepare`, whole


def _load_prepared(folder: FsPath, seed: int) -> Prepared | None:
    """The cached initial policy of `folder`, or None where a file is missing or does not load."""
    if not all((folder / name).is_file() for name in PREPARED_FILES):
        return None
    try:
        policy = Policy.load(folder / "policy.safetensors")
        with np.load(folder / "demo.npz") as z:
            demo = Samples(z["s"], z["delta"], z["t"], {"window": float(z["window"])})
        stats = load_json(folder / "il.json")
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None
    return Prepared(seed, policy, demo, stats, True)


# ---------------------------------------------------------------------------------------------------------
# driving and updating
def lifelong_updater(prepared: Prepared, setup: Setup, method: str, lifelong=None, seed: int = 0):
    """An `Updater` (Alg. 1 lines 9-12) for one lineage starting from the seed's initial policy."""
    from llpl.learn.lifelong import LifelongConfig, Updater

    config = replace(lifelong or LifelongConfig(), method=method)
    gen = torch.Generator().manual_seed(1000 + seed)
    return Updater(prepared.policy.copy(), prepared.memory(setup), config, gen, demo=prepared.demo)


@dataclass
class Drive:
    """One drive of a stretch and the update that followed it."""

    metrics: dict  # tracking metrics of the stretch ("all" plus per section)
    completed: bool
    log: Log
    update: dict | None  # the update record (None: no update)
    policy_before: Policy


def drive_and_update(
    updater,
    path: Path,
    vehicle: Vehicle,
    sim_config,
    seed: int,
    s0: float = 0.0,
    s1: float | None = None,
    update: bool = True,
    closed_loop: bool = True,
) -> Drive:
    """Drive [s0, s1] with the updater's incumbent (collecting what the sensors saw, Alg. 1 lines 5-7),
    then update on that data (lines 8-13). The closed-loop check re-drives the same stretch."""
    from llpl.learn.gate import closed_loop_check
    from llpl.learn.lifelong import LifelongController
    from llpl.policy.controller import PolicyController

    policy = updater.policy
    ctrl = LifelongController(PolicyController(policy, vehicle), updater)
    # no update while driving: the stretch is driven by one policy and the update follows it
    updater.config = replace(updater.config, t_update=float("inf"), update_at_sections=False)
    r = rollout(path, vehicle, ctrl, sim_config, seed=seed, s_start=s0, s_end=s1)
    record = None
    if update:
        s_end = s1 if s1 is not None else path.length
        updater.closed_loop = (
            closed_loop_check(path, vehicle, sim_config, seed, s_start=s0, s_end=s_end)
            if closed_loop
            else None
        )
        # a failed update comes back as a record (rejected_by "error"), a too-short one as "skipped"
        res = ctrl.flush()
        record = res.record if res is not None else None
    return Drive(r.metrics, r.completed, r.log, record, policy)


def gate_drive(record: dict | None) -> dict | None:
    """The gate's closed-loop re-drive of an update record on its model: {candidate, incumbent} mean |e_lat|
    [m]; None when the check did not run (off, or the offline checks refused the candidate first)."""
    loop = ((record or {}).get("gate") or {}).get("closed_loop")
    if isinstance(loop, dict) and "candidate" in loop:
        return {k: loop[k]["lateral_mean_abs"] for k in ("candidate", "incumbent")}
    return None


def update_summary(record: dict | None) -> dict | None:
    """What the results keep of an update record (`Updater.update`)."""
    if record is None:
        return None
    keep = (
        "method",
        "samples",
        "screened",
        "kept",
        "memory_size",
        "train_seconds",
        "seconds",
        "accepted",
        "gate_reasons",
        "rejected_by",
        "update",  # how the kept candidate was trained (agem | rehearsal | il)
        "road",  # the road's verdict on the version that drove (LifelongConfig.road_check)
    )
    out = {k: record.get(k) for k in keep}
    if "candidates" in record:  # update "best": each candidate's verdict
        out["candidates"] = record["candidates"]
    # the incumbent's RMS steering error [rad] on the held-out part of its own execution data
    out["inverse_residual"] = record.get("incumbent_residual")
    drive = gate_drive(record)
    if drive is not None:
        out["gate_drive"] = drive
    fit = record.get("fit") or {}
    # the epoch kept (0: none improved) and how many ran (rehearsal's schedule may stop early)
    if "best_epoch" in fit:
        out["best_epoch"], out["epochs_run"] = fit["best_epoch"], fit.get("epochs")
    return out


def section_metrics(metrics: dict, section: str) -> dict:
    """The metrics of `section`, or of the whole drive when the track has no such section."""
    return metrics.get(section, metrics["all"])


def trace(log: Log, every: int = 5) -> dict:
    """A log thinned for figures and JSON: s, x, y, e_lat, e_psi, steering every `every` control steps."""
    c, tr = log["control"], log["truth"]
    sl = slice(None, None, every)
    return {
        "t": _round(c["t"][sl]),
        "s": _round(c["s"][sl]),
        "x": _round(tr["x"][sl]),
        "y": _round(tr["y"][sl]),
        "e_lat": _round(c["e_lat"][sl], 5),
        "e_psi": _round(c["e_psi"][sl], 6),
        "delta": _round(tr["delta"][sl], 6),
    }


def _round(a: np.ndarray, digits: int = 3) -> list[float]:
    return np.round(np.asarray(a, dtype=float), digits).tolist()


# ---------------------------------------------------------------------------------------------------------
# statistics over seeds
def reduction(new: float, old: float) -> float:
    """Relative change [%] of `new` against `old` (negative: a reduction, as the paper reports it)."""
    if not (math.isfinite(new) and math.isfinite(old)) or old == 0:
        return float("nan")
    return 100.0 * (new - old) / old


def spread(values) -> dict:
    """Median and spread over seeds: {"median", "min", "max", "q1", "q3", "n", "values"} (NaNs dropped)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return {
            "median": float("nan"),
            "min": float("nan"),
            "max": float("nan"),
            "q1": float("nan"),
            "q3": float("nan"),
            "n": 0,
            "values": [],
        }
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {
        "median": float(med),
        "min": float(v.min()),
        "max": float(v.max()),
        "q1": float(q1),
        "q3": float(q3),
        "n": int(len(v)),
        "values": v.tolist(),
    }


# ---------------------------------------------------------------------------------------------------------
# results on disk
def save_result(name: str, config, result: dict, out: FsPath, run: dict | None = None) -> FsPath:
    """`out/<name>/config.json` (the frozen config), `out/<name>/result.json` and, last, `run.json` (the run's
    seeds, code and time: an experiment is finished once it is there). Returns result.json's path."""
    folder = FsPath(out) / name
    (folder / "run.json").unlink(missing_ok=True)  # until the new result is whole, none is finished
    save_json(config, folder / "config.json")
    fn = save_json(result, folder / "result.json")
    if run is not None:
        save_json(run, folder / "run.json")
    return fn


def versions() -> dict[str, str]:
    """Software versions and the machine, for the report: the same code can round differently on another
    CPU or numpy/numba/scipy build (`make setup` holds those at `constraints.txt`, a plain install does not),
    and a gate decision on a knife's edge then flips, so a result is only comparable with the machine and
    the commit that made it."""
    out = {"python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu(),
           "cores": str(os.cpu_count()), "commit": _commit()}  # fmt: skip
    return out | _installed("llpl", *NUMERIC_LIBRARIES, "rosbags")


def _installed(*packages: str) -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in packages:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def short_hash(obj) -> str:
    """12 hex digits of the sha256 of `obj` as sorted JSON: a cache folder's key."""
    return hashlib.sha256(json.dumps(to_jsonable(obj), sort_keys=True).encode()).hexdigest()[:12]


@functools.cache
def code_fingerprint(*modules: str, exclude: tuple[str, ...] = ()) -> str:
    """A hash of the code `modules` run (`_llpl_sources`) and of the Python and `NUMERIC_LIBRARIES` versions:
    what a cache or a finished result is keyed by, so that another version of the code, committed or not,
    never reads it. `exclude`: modules (and their submodules) left out, and not followed."""
    sources = _llpl_sources(*modules, exclude=exclude)
    h = hashlib.sha256()
    for name in sorted(sources):
        h.update(f"{name}\n{len(sources[name])}\n".encode() + sources[name])
    lib = {"python": platform.python_version(), **_installed(*NUMERIC_LIBRARIES)}
    h.update(json.dumps(lib, sort_keys=True).encode())
    return h.hexdigest()[:16]


@functools.cache
def source_hash(file: str) -> str:
    """The sha256 of one source file, alone (not the modules it imports: `code_fingerprint` follows them)."""
    return hashlib.sha256(FsPath(file).read_bytes()).hexdigest()[:16]


def _own_source_hash() -> str:
    """The sha256 of this module's source (where `prepare` is)."""
    return source_hash(__file__)


def _llpl_sources(*modules: str, exclude: tuple[str, ...] = ()) -> dict[str, bytes]:
    """The source of `modules` and of every llpl module they import, by module name: the import graph
    followed statically, imports inside functions included, so that it errs on the side of more; without
    the modules of `exclude` and their submodules."""
    import ast

    root = FsPath(__file__).resolve().parent.parent.parent  # the folder holding the llpl package
    sources: dict[str, bytes] = {}
    todo = list(modules)
    while todo:
        parts = todo.pop().split(".")
        for name in (".".join(parts[: i + 1]) for i in range(len(parts))):  # a module's packages run too
            stem = root.joinpath(*name.split("."))
            file = next((f for f in (stem.with_suffix(".py"), stem / "__init__.py") if f.is_file()), None)
            if name in sources or file is None or any(name == x or name.startswith(x + ".") for x in exclude):
                continue
            sources[name] = text = file.read_bytes()
            for node in ast.walk(ast.parse(text)):
                if isinstance(node, ast.Import):
                    todo += [a.name for a in node.names if a.name.split(".")[0] == "llpl"]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    if node.module.split(".")[0] == "llpl":
                        todo += [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
    return sources


def _cpu() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; elsewhere what `platform` knows)."""
    try:
        for line in FsPath("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _commit() -> str:
    """The git commit llpl runs from, '+changes' if its tracked files differ from it; 'unknown' unless llpl
    runs from its own checkout (an editable install)."""
    import subprocess

    here = FsPath(__file__).resolve().parent.parent  # .../src/llpl

    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10)
        if done.returncode:
            raise OSError(done.stderr)
        return done.stdout.strip()

    try:
        if FsPath(git("rev-parse", "--show-toplevel")).resolve() / "src" / "llpl" != here:
            return "unknown"
        changed = git("status", "--porcelain", "--untracked-files=no")
        return git("rev-parse", "HEAD") + ("+changes" if changed else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


__all__ = [
    "Drive",
    "Prepared",
    "Setup",
    "drive_and_update",
    "lifelong_updater",
    "prepare",
    "reduction",
    "save_result",
    "spread",
    "trace",
    "versions",
]
