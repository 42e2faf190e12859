"""Determinism: on one machine the same seed gives byte-identical logs and identical metrics; a different
seed gives different noise.

Three runs, each done twice with one seed and once with another:
- a rollout (Stanley on the double lane change, MB plant, field-grade sensors): Parquet file bytes and
  metrics;
- a demonstration (the synthetic human driver in the open area): Parquet file bytes;
- a lifelong update (Updater.update without the gate, so without its hold-out split: screening, the
  default update (rehearsal, cut to 5 epochs), memory update): the candidate's safetensors bytes, the memory
  (sha256), the update's record. Wall-clock timings are the only fields left out of the comparison.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path as FsPath

import numpy as np

TIMING_KEYS = {"train_seconds", "seconds", "update_time", "wall_time", "fit_seconds"}


def _log_bytes(log, folder: FsPath, name: str) -> bytes:
    from llpl.data.logs import write_log

    fn = folder / f"{name}.parquet"
    write_log(log, fn)
    return fn.read_bytes()


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def _strip_timing(obj):
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list | tuple):
        return [_strip_timing(v) for v in obj]
    return obj


def rollout_case(folder: FsPath, seed: int = 0, other: int = 1, s_end: float | None = None) -> dict:
    from llpl.controllers import make_controller
    from llpl.sim.rollout import SimConfig, rollout
    from llpl.sim.sensors import SensorConfig
    from llpl.track import double_lane_change
    from llpl.vehicle import load_vehicle

    veh = load_vehicle("bmw_320i")
    path = double_lane_change(speed=12.0, vehicle_width=veh.width)
    cfg = SimConfig(model="mb", sensors=SensorConfig.field_grade())
    runs = []
    for k, sd in enumerate((seed, seed, other)):
        r = rollout(path, veh, make_controller("stanley", veh), cfg, seed=sd, s_end=s_end)
        runs.append((_log_bytes(r.log, folder, f"rollout-{k}"), json.dumps(r.metrics, sort_keys=True), r.log))
    (b1, m1, l1), (b2, m2, _), (b3, _, l3) = runs
    n = min(len(l1["imu"]["yaw_rate"]), len(l3["imu"]["yaw_rate"]))
    return {
        "what": "rollout (Stanley, DLC, MB, field-grade sensors)",
        "same_seed_identical": b1 == b2 and m1 == m2,
        "bytes": len(b1),
        "sha256": _sha(b1)[:16],
        "other_seed_differs": b1 != b3
        and not np.array_equal(l1["imu"]["yaw_rate"][:n], l3["imu"]["yaw_rate"][:n]),
    }


def demonstration_case(folder: FsPath, seed: int = 0, other: int = 1, minutes: float = 0.25) -> dict:
    from llpl.sim.drivers import record_demonstration

    logs = [record_demonstration(minutes, seed=sd) for sd in (seed, seed, other)]
    b = [_log_bytes(log, folder, f"demo-{k}") for k, log in enumerate(logs)]
    return {
        "what": f"demonstration ({minutes * 60:.0f} s, MB)",
        "same_seed_identical": b[0] == b[1],
        "bytes": len(b[0]),
        "sha256": _sha(b[0])[:16],
        "other_seed_differs": b[0] != b[2]
        and not np.array_equal(logs[0]["steering"]["angle"][:100], logs[2]["steering"]["angle"][:100]),
    }


def update_case(seed: int = 0, other: int = 1) -> dict:
    import torch

    from llpl.learn.knowledge import initial_memory
    from llpl.learn.lifelong import LifelongConfig, Updater
    from llpl.reliability.crash import arcs, memory_hash, rough_policy

    torch.set_num_threads(1)
    policy, demo = rough_policy(0)
    data = arcs(1600, np.random.default_rng(5), t0=100.0)
    out = []
    for sd in (seed, seed, other):
        mem = initial_memory(demo, fraction=0.1, rng=np.random.default_rng(0))
        # without the gate the result is always the trained candidate (a rejection would hand back the
        # incumbent, identical for every seed); the gate's own determinism shows in the record
        # the default update (rehearsal), cut to 5 epochs
        short = replace(LifelongConfig().rehearsal, max_epochs=5, patience=5)
        cfg = LifelongConfig(method="llpl", use_gate=False, rehearsal=short)
        up = Updater(policy.copy(), mem, cfg, torch.Generator().manual_seed(sd))
        res = up.update(data)
        rec = json.dumps(_strip_timing(res.record), sort_keys=True, default=str)
        out.append((res.policy.to_bytes(), memory_hash(up.memory), rec))
    return {
        "what": "lifelong update (llpl, no gate: screening, rehearsal, memory)",
        "same_seed_identical": out[0] == out[1],
        "bytes": len(out[0][0]),
        "sha256": _sha(out[0][0])[:16],
        "other_seed_differs": out[0][0] != out[2][0],
    }


def run_determinism(quick: bool = False) -> dict:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="llpl-determinism-") as d:
        folder = FsPath(d)
        cases = [
            rollout_case(folder, s_end=60.0 if quick else None),
            demonstration_case(folder, minutes=0.1 if quick else 0.5),
            update_case(),
        ]
    return {"cases": cases, "seconds": time.perf_counter() - t0}
