"""Experiment 5, the paper's Fig. 13-14: learning from noisy logs of a vehicle that is not the simulated one.

These are SYNTHETIC FIELD LOGS, not real ones: the paper used 36 minutes of a Jeep on off-road terrain; we
have no such data, so we make logs with the properties that matter and say so everywhere:
- a different vehicle: the simulated parameter set with mass, yaw inertia, weight distribution and tyre
  stiffness changed (`field_overrides`), the way a real car differs from its simulation model;
- rough terrain: random yaw-rate and lateral-velocity kicks on the plant state at every step
  (`Simulation`'s disturbance hook);
- field-grade sensors: IMU at 100 Hz and steering at 10 Hz with white noise, constant bias and timestamp
  jitter (`SensorConfig.field_grade`);
- written as real ROS 2 bags with the `rosbags` writer (sensor_msgs/Imu, geometry_msgs/Vector3Stamped for
  the steering angle, geometry_msgs/TwistStamped for the speed; header stamps = sensor stamps, record time
  a few ms later) and read back through the project's importer, `llpl.data.importers.import_rosbag`.

IL trains on the first `initial_minutes`; LLPL starts from the same policy and is updated every
`update_seconds` (paper: 100 s) of further logged driving. Both are then evaluated in simulation, on the
nominal (simulated) vehicle, along a path extracted from the logs: the dead-reckoned trajectory (speed and
IMU yaw rate) of a stretch of the further driving, smoothed into a `Path`. Paper: LLPL -23.30 % lateral and
-21.64 % heading deviation against IL.

That path lies in the stretch the first update learned from (and its gate re-drove), as in the paper. So
both are also evaluated on a held-out path (`heldout_seconds`): one dead-reckoned from a field log of its
own, recorded with a seed of its own, that neither policy learned from and no gate drove: whether what the
updates learned holds on a road they did not see.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath

import numpy as np
import torch

from llpl.experiments.common import (
    Prepared,
    Progress,
    Setup,
    code_fingerprint,
    lifelong_updater,
    reduction,
    short_hash,
    source_hash,
    spread,
    to_jsonable,
    trace,
    update_summary,
)
from llpl.learn.lifelong import LifelongConfig
from llpl.sim.rollout import rollout
from llpl.types import Log

NAME = "field_logs"
T0 = 1_700_000_000.0  # epoch of the first message [s]: bags carry absolute time


@dataclass(frozen=True)
class FieldConfig:
    setup: Setup = field(default_factory=Setup)
    # how the logged vehicle differs from the simulated one (factors on the simulated parameters)
    mass_factor: float = 1.12  # m and the sprung mass m_s
    inertia_factor: float = 1.18  # I_z
    cog_shift: float = 0.05  # centre of gravity moved forward by this share of the wheelbase
    tyre_factor: float = 0.9  # lateral tyre stiffness p_ky1
    yaw_kick: float = 0.004  # rough terrain: yaw-rate kick std per control step [rad/s]
    lateral_kick: float = 0.01  # lateral-velocity kick std per control step [m/s]
    noise_scale: float = 1.0  # SensorConfig.field_grade(scale)
    initial_minutes: float = 36.0  # logs for the initial policy (paper: 36 min)
    updates: int = 6  # LLPL updates
    update_seconds: float = 100.0  # logged driving per update (paper: 100 s)
    eval_seconds: float = 60.0  # length of the logged stretch turned into the evaluation path [s]
    path_smoothing: float = 0.0  # smoothing of the extracted path (Path.from_points smooth) [m^2]; 0: the
    # dead-reckoned trajectory is an integral of speed and yaw rate, already smooth; a smoothing spline
    # (smooth > 0) picks few knots and put the curvature of an exact 100 m circle 10-15 % off (measured)
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    # the gate's closed-loop check: the candidate and the incumbent drive, on the simulated vehicle, the path
    # dead-reckoned from the logged stretch the update learns from (as the other experiments re-drive the
    # stretch just driven); off: the gate judges on held-out blocks of the same noisy logs alone
    closed_loop: bool = True
    # the held-out evaluation path: this many seconds of a field log that no policy learns from [s]; 0: none
    heldout_seconds: float = 60.0


def field_overrides(setup: Setup, config: FieldConfig) -> dict[str, float]:
    """Parameter overrides of the logged vehicle (SI units)."""
    p = setup.load_vehicle().p
    l = p.a + p.b
    a = p.a - config.cog_shift * l
    return {
        "m": p.m * config.mass_factor,
        "m_s": p.m_s * config.mass_factor,
        "I_z": p.I_z * config.inertia_factor,
        "a": a,
        "b": l - a,
        "tire.p_ky1": p.tire.p_ky1 * config.tyre_factor,
    }


def rough_terrain(yaw_kick: float, lateral_kick: float):
    """disturbance(t, x, rng) -> x: independent Gaussian kicks on yaw rate (state 5 of ST, STD and MB) and,
    on MB, the lateral velocity (state 10)."""

    def disturb(t, x, rng):
        x = x.copy()
        x[5] += rng.normal(0.0, yaw_kick)
        if len(x) == 29:
            x[10] += rng.normal(0.0, lateral_kick)
        return x

    return disturb


def record_field_log(minutes: float, setup: Setup, config: FieldConfig, seed: int) -> Log:
    """Synthetic field driving: the synthetic human on the field vehicle, rough terrain, field sensors."""
    from llpl.sim.drivers import HumanDemonstrator, speed_schedule
    from llpl.sim.rollout import SimConfig, rollout
    from llpl.sim.sensors import SensorConfig
    from llpl.vehicle import load_vehicle

    if setup.model == "ks":
        raise ValueError("the field logs need a plant with a yaw-rate state (st, std or mb), not ks")
    vehicle = load_vehicle(setup.vehicle, {**dict(setup.vehicle_overrides), **field_overrides(setup, config)})
    duration = 60.0 * minutes
    rng_speed, rng_steer = np.random.default_rng(seed).spawn(2)
    tg, vg = speed_schedule(duration, tuple(setup.demo_speeds), rng_speed)
    sim = SimConfig(model=setup.model, sensors=SensorConfig.field_grade(config.noise_scale))
    r = rollout(
        None,
        vehicle,
        HumanDemonstrator(vehicle, rng_steer),
        sim,
        seed=seed,
        duration=duration,
        speed_profile=lambda t: float(np.interp(t, tg, vg)),
        disturbance=rough_terrain(config.yaw_kick, config.lateral_kick),
    )
    r.log.meta.update({"source": "synthetic field log", "field_overrides": field_overrides(setup, config)})
    return r.log


def write_bag(log: Log, folder: str | FsPath, latency: float = 0.004, seed: int = 0) -> FsPath:
    """Write the IMU, steering and speed streams as a ROS 2 bag (rosbags writer). Header stamps are the
    sensor stamps (+ T0); the record time is `latency` [s] later plus up to 2 ms of logger jitter."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    folder = FsPath(folder)
    if folder.exists():
        raise FileExistsError(f"{folder} exists; a bag is never overwritten")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time, V3 = (
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
    )
    rng = np.random.default_rng(seed)

    def header(t):
        sec = math.floor(t)
        return Header(
            stamp=Time(sec=int(sec), nanosec=min(int(round((t - sec) * 1e9)), 999_999_999)),
            frame_id="base_link",
        )

    types = {
        "imu": "sensor_msgs/msg/Imu",
        "steering": "geometry_msgs/msg/Vector3Stamped",
        "speed": "geometry_msgs/msg/TwistStamped",
    }
    zero9 = np.zeros(9)
    quat = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    msgs = []
    imu, steer, spd = log["imu"], log["steering"], log["speed"]
    for t, r, ax, ay in zip(imu["t"], imu["yaw_rate"], imu["accel_x"], imu["accel_y"], strict=True):
        m = T["sensor_msgs/msg/Imu"](
            header=header(T0 + t),
            orientation=quat,
            orientation_covariance=zero9,
            angular_velocity=V3(x=0.0, y=0.0, z=float(r)),
            angular_velocity_covariance=zero9,
            linear_acceleration=V3(x=float(ax), y=float(ay), z=9.81),
            linear_acceleration_covariance=zero9,
        )
        msgs.append((t, "imu", m))
    for t, a in zip(steer["t"], steer["angle"], strict=True):
        m = T["geometry_msgs/msg/Vector3Stamped"](header=header(T0 + t), vector=V3(x=float(a), y=0.0, z=0.0))
        msgs.append((t, "steering", m))
    zero = V3(x=0.0, y=0.0, z=0.0)
    for t, v in zip(spd["t"], spd["speed"], strict=True):
        tw = T["geometry_msgs/msg/Twist"](linear=V3(x=float(v), y=0.0, z=0.0), angular=zero)
        msgs.append((t, "speed", T["geometry_msgs/msg/TwistStamped"](header=header(T0 + t), twist=tw)))
    record = np.asarray([t for t, _, _ in msgs]) + latency + rng.uniform(0.0, 0.002, len(msgs))
    order = np.argsort(record, kind="stable")
    with Writer(folder, version=9) as writer:
        conns = {n: writer.add_connection(f"/vehicle/{n}", types[n], typestore=ts) for n in types}
        for i in order:
            _, name, m = msgs[i]
            writer.write(conns[name], int(round((T0 + record[i]) * 1e9)), ts.serialize_cdr(m, types[name]))
    return folder


# the code that records a field log (beside this module's own `record_field_log` and `write_bag`)
RECORDING_CODE = ("llpl.sim.drivers", "llpl.sim.rollout", "llpl.sim.sensors", "llpl.vehicle")


def bags_key(config: FieldConfig) -> str:
    """A short hash of what the field bags of a seed are recorded from (the cache key): the field vehicle,
    terrain, sensors and lengths of `config`, the setup's vehicle, plant and speeds, the recording code and
    this module's source; not how the policies learn from them (the setup's imitation settings, window and
    demonstration, and the lifelong code had made every change to them record the 36 minutes again)."""
    learning = ("lifelong", "closed_loop", "path_smoothing", "setup")
    d = {k: v for k, v in to_jsonable(config).items() if k not in learning}
    s = config.setup
    recorded = {"vehicle": s.vehicle, "vehicle_overrides": s.vehicle_overrides, "model": s.model,
                "demo_speeds": s.demo_speeds}  # fmt: skip
    d["setup"] = to_jsonable(recorded)
    d["code"] = code_fingerprint(*RECORDING_CODE)
    d["recorder"] = source_hash(__file__)
    return short_hash(d)


def publish_bag(log: Log, bag: FsPath, seed: int = 0) -> None:
    """`write_bag` into a folder of this process's own, then renamed to `bag`: a bag appears complete or not
    at all, and two runs sharing a cache never write into one folder (the first to finish wins; the other
    drops its copy)."""
    tmp = bag.with_name(f".{bag.name}.{os.getpid()}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    write_bag(log, tmp, seed=seed)
    try:
        tmp.rename(bag)
    except OSError:
        if not bag.exists():
            raise
        shutil.rmtree(tmp)


def import_bag(folder: FsPath, setup: Setup) -> Log:
    """The bag through the project's importer (what a user does with their own bag)."""
    from llpl.data.importers import import_rosbag

    v = setup.load_vehicle()
    return import_rosbag(
        folder,
        "/vehicle/imu",
        "/vehicle/steering",
        "/vehicle/speed",
        steering_field="vector.x",
        vehicle_meta={"vehicle": f"{v.name} (field)", "wheelbase": v.wheelbase, "steer_max": v.steer_max},
    )


def extract_path(log: Log, seconds: float, smoothing: float, start: float = 5.0):
    """A `Path` from the dead-reckoned trajectory (speed, IMU yaw rate) of `seconds` of a log, starting
    `start` seconds in; the speed profile is the logged speed."""
    from llpl.data.features import dead_reckon, resample
    from llpl.track.path import Path

    rs = resample(log, rate=20.0)
    t = rs.t - rs.t[0]
    m = (t >= start) & (t <= start + seconds)
    x, y, _ = dead_reckon(rs.t[m], rs.speed[m], rs.yaw_rate[m])
    keep = np.concatenate([[True], np.hypot(np.diff(x), np.diff(y)) > 0.05])  # drop standstill repeats
    return Path.from_points(
        x[keep],
        y[keep],
        speed=np.maximum(rs.speed[m][keep], 3.0),
        half_width=1.75,
        name="extracted from synthetic field log",
        smooth=smoothing,
    )


def run(config: FieldConfig = FieldConfig(), seeds=(0,), cache=None, progress: Progress = None) -> dict:
    from llpl.data.features import samples_from_log
    from llpl.learn.gate import closed_loop_check
    from llpl.learn.imitation import train_il
    from llpl.sim.rollout import SimConfig

    setup = config.setup
    vehicle = setup.load_vehicle()  # the simulated vehicle the policies are evaluated on
    sim = SimConfig(model=setup.model)
    work = FsPath(cache) if cache is not None else FsPath("out/field-logs")
    per_seed = []
    steps = (4 + (config.heldout_seconds > 0)) * len(seeds)  # a tick per bag, training, updates, evaluation
    done = 0

    def tick():
        nonlocal done
        done += 1
        if progress:
            progress(done / steps)

    for seed in seeds:
        folder = work / f"field-bags-seed-{seed}-{bags_key(config)}"
        bags = {"initial": folder / "initial", "further": folder / "further"}
        minutes = {
            "initial": config.initial_minutes,
            "further": config.updates * config.update_seconds / 60.0,
        }
        minutes["further"] = max(minutes["further"], (config.eval_seconds + 10.0) / 60.0)
        if config.heldout_seconds > 0:  # its own seed (10_000 * 3 + seed): a road no policy learns from
            bags["heldout"] = folder / f"heldout-{config.heldout_seconds:g}s"
            minutes["heldout"] = (config.heldout_seconds + 10.0) / 60.0
        logs = {}
        for k, (name, bag) in enumerate(bags.items()):
            if not bag.exists():
                log = record_field_log(minutes[name], setup, config, seed=10_000 * (k + 1) + seed)
                publish_bag(log, bag, seed)
            logs[name] = import_bag(bag, setup)
            tick()
        demo = samples_from_log(logs["initial"], window=setup.window)
        policy, stats = train_il(
            demo, setup.il, torch.Generator().manual_seed(seed), steer_max=vehicle.steer_max
        )
        tick()
        prepared = Prepared(seed, policy, demo, stats, False)
        updater = lifelong_updater(prepared, setup, "llpl", replace(config.lifelong), seed)
        further = samples_from_log(logs["further"], window=setup.window)
        t_rel = further.t - further.t[0]
        records = []
        for i in range(config.updates):
            chunk = further.subset(
                np.flatnonzero(
                    (t_rel >= i * config.update_seconds) & (t_rel < (i + 1) * config.update_seconds)
                )
            )
            if len(chunk) < 200:
                continue
            if config.closed_loop:
                stretch = extract_path(logs["further"], config.update_seconds, config.path_smoothing,
                                       start=i * config.update_seconds)  # fmt: skip
                updater.closed_loop = closed_loop_check(stretch, vehicle, sim, seed)
            res = updater.update(chunk)
            records.append(update_summary(res.record))
        tick()
        policies = {"il": policy, "llpl": updater.policy}
        path = extract_path(logs["further"], config.eval_seconds, config.path_smoothing)
        evals = evaluate(policies, path, vehicle, sim, seed)
        heldout = None
        if "heldout" in logs:
            held_path = extract_path(logs["heldout"], config.heldout_seconds, config.path_smoothing)
            heldout = evaluate(policies, held_path, vehicle, sim, seed)
        tick()
        imu = logs["initial"]["imu"]
        sl = slice(0, min(len(imu["t"]), 3000))  # 30 s of the raw imported IMU for Fig. 13
        st = logs["initial"]["steering"]
        ss = st["t"] <= imu["t"][sl][-1]
        per_seed.append(
            {
                "seed": seed,
                "bags": {k: str(v) for k, v in bags.items()},
                "import_warnings": logs["initial"].meta.get("import", {}).get("warnings", []),
                "initial_samples": len(demo),
                "further_samples": len(further),
                "il": to_small(stats),
                "updates": records,
                "path": path_points(path),
                "eval": evals,
                "heldout_path": path_points(held_path) if heldout else None,
                "reduction_lateral": reduction(
                    evals["llpl"]["lateral_mean_abs"], evals["il"]["lateral_mean_abs"]
                ),
                "reduction_heading": reduction(
                    evals["llpl"]["heading_mean_abs"], evals["il"]["heading_mean_abs"]
                ),
                "eval_heldout": heldout,
                "reduction_lateral_heldout": reduction(
                    heldout["llpl"]["lateral_mean_abs"], heldout["il"]["lateral_mean_abs"]
                )
                if heldout
                else math.nan,
                "raw": {
                    "t": np.round(imu["t"][sl] - imu["t"][0], 3).tolist(),
                    "yaw_rate": np.round(imu["yaw_rate"][sl], 4).tolist(),
                    "accel_y": np.round(imu["accel_y"][sl], 3).tolist(),
                    "steer_t": np.round(st["t"][ss] - imu["t"][0], 3).tolist(),
                    "steer": np.round(st["angle"][ss], 5).tolist(),
                },
            }
        )
    summary = {
        "reduction_lateral": spread(s["reduction_lateral"] for s in per_seed),
        "reduction_heading": spread(s["reduction_heading"] for s in per_seed),
        "il_lateral": spread(s["eval"]["il"]["lateral_mean_abs"] for s in per_seed),
        "llpl_lateral": spread(s["eval"]["llpl"]["lateral_mean_abs"] for s in per_seed),
        "completed": {m: sum(s["eval"][m]["completed"] for s in per_seed) for m in ("il", "llpl")},
        "reduction_lateral_heldout": spread(
            s["reduction_lateral_heldout"] for s in per_seed if s["eval_heldout"] is not None
        ),
        "updates_accepted": sum(bool(u["accepted"]) for s in per_seed for u in s["updates"]),
        "updates": sum(len(s["updates"]) for s in per_seed),
    }
    return {
        "name": NAME,
        "vehicle": vehicle.name,
        "seeds": list(seeds),
        "field_overrides": field_overrides(setup, config),
        "per_seed": per_seed,
        "summary": summary,
        "note": "synthetic field logs (simulated), not real ones",
    }


def path_points(path) -> dict:
    """Every 10th point of a path and its length, for the figures."""
    x, y = np.round(path.x[::10], 2).tolist(), np.round(path.y[::10], 2).tolist()
    return {"x": x, "y": y, "length": path.length}


def evaluate(policies: dict, path, vehicle, sim, seed: int) -> dict:
    """Each policy drives `path` on the simulated vehicle: its metrics and a trace."""
    from llpl.policy.controller import PolicyController

    out = {}
    for name, pol in policies.items():
        r = rollout(path, vehicle, PolicyController(pol, vehicle), sim, seed=seed)
        m = r.metrics["all"]
        out[name] = {
            "completed": r.completed,
            "lateral_mean_abs": m["lateral_mean_abs"],
            "heading_mean_abs": m["heading_mean_abs"],
            "lateral_rmse": m["lateral_rmse"],
            "steer_rate_rms": m["steer_rate_rms"],
            "trace": trace(r.log, 5),
        }
    return out


def to_small(stats: dict) -> dict:
    return {k: stats.get(k) for k in ("samples", "epochs", "val_rmse", "seconds")}
