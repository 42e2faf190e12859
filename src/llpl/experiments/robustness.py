"""Experiment 1c: how robust each seed's initial policy is, before any update (issue 4's "robust to the
seed"; the paper's Fig. 5 generalised). The gate keeps every later version no worse on the stretch it was
checked on, so what the initial policy does where nobody checked is where a lifelong lineage can fail.

Each initial policy drives, once each:
- the double lane change at 12 m/s from the path, and started `dlc_offsets` metres beside it;
- `perturbation` metres beside a straight road at each of `straight_speeds` (the demonstration's lowest
  speed, one between, the test speed, its highest);
- the double lane change on plants whose steering differs from the demonstration's (`actuators`: a slower
  servo, a dead time): what a policy trained on one vehicle does on another.

A drive fails when it is lost (the simulation abandons it beyond 8 m) or, on the double lane change, when
the vehicle's centre leaves a cone lane; a straight fails when it has not settled within `settle_band` by
its end. This is the matrix the controller's design (`llpl.policy.controller`, steps 1b-2d) was chosen on.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from llpl.experiments.common import Progress, Setup, prepare, section_metrics, spread, trace
from llpl.sim.rollout import SimConfig, rollout
from llpl.track.path import Path
from llpl.vehicle.actuator import ActuatorConfig

NAME = "robustness"


@dataclass(frozen=True)
class RobustnessConfig:
    setup: Setup = field(default_factory=Setup)
    track: str = "dlc"  # dlc, curved-road or a CSV file
    speed: float | None = 12.0  # constant speed on the track [m/s]
    section: str = "dlc"  # the section whose lane counts ("all" if the track has no such section)
    dlc_offsets: tuple[float, ...] = (0.0, 0.8)  # start offsets on the track [m]
    straight_speeds: tuple[float, ...] = (5.0, 7.5, 12.0, 20.0)  # [m/s]
    perturbation: float = 1.0  # start offset beside the straight [m]
    straight_length: float = 120.0  # [m]
    settle_band: float = 0.1  # |e_lat| below which a straight counts as settled [m]
    # (servo time constant [s], dead time [s]) of the other plants; the demonstration's is 0.1 s, 0 s
    actuators: tuple[tuple[float, float], ...] = ((0.2, 0.0), (0.1, 0.05))

    def __post_init__(self):
        if not (self.perturbation != 0 and self.straight_length > 0 and self.settle_band > 0):
            raise ValueError("perturbation must be non-zero, straight_length and settle_band > 0")
        for tau, dead in self.actuators:
            ActuatorConfig(tau, dead)  # refuses negative values with its own message


def straight(length: float, speed: float) -> Path:
    """A straight road along x of `length` [m] driven at `speed` [m/s]."""
    x = np.linspace(0.0, length, max(int(length), 2))
    return Path.from_points(x, np.zeros_like(x), speed=speed, name="straight")


def from_offset(
    policy, vehicle, sim_config, speed: float, offset: float, length: float, band: float, seed: int
) -> dict:
    """Start `offset` m beside a straight road of `length` m at `speed`: how the lateral error decays
    (settling distance to within `band`, overshoot beyond the centre line, mean error over the last 20 m)."""
    from llpl.policy.controller import PolicyController

    road = straight(length, speed)
    ctrl = PolicyController(policy, vehicle)
    r = rollout(road, vehicle, ctrl, sim_config, seed=seed, lateral_offset=offset)
    c = r.log["control"]
    e = np.abs(c["e_lat"])
    outside = np.flatnonzero(e > band)
    settled = bool(r.completed and (len(outside) == 0 or outside[-1] < len(e) - 1))
    settle = float(c["s"][outside[-1] + 1]) if len(outside) and settled else 0.0
    overshoot = float(max(0.0, -np.min(np.sign(offset) * c["e_lat"])))  # opposite side [m]
    tail = e[c["s"] > c["s"][-1] - 20.0]
    return {
        "completed": r.completed,
        "settled": settled,
        "settling_distance": settle if settled else float("nan"),
        "overshoot": overshoot,
        "final_abs": float(np.mean(tail)) if len(tail) else float("nan"),
        "trace": trace(r.log, every=5),
    }


def cases(config: RobustnessConfig) -> list[dict]:
    """The drives of every seed, in order: {"case" (label), "kind", "speed", "offset", "actuator"}."""
    base = ActuatorConfig()
    out = [
        {"case": "track from the path" if o == 0 else f"track from {o:g} m off", "kind": "track",
         "offset": o, "actuator": (base.tau, base.dead_time)}
        for o in config.dlc_offsets
    ]  # fmt: skip
    out += [
        {"case": f"{config.perturbation:g} m beside a straight at {v:g} m/s", "kind": "straight", "speed": v,
         "offset": config.perturbation, "actuator": (base.tau, base.dead_time)}
        for v in config.straight_speeds
    ]  # fmt: skip
    out += [
        {"case": f"track, servo {tau:g} s, dead time {1e3 * dead:g} ms", "kind": "track", "offset": 0.0,
         "actuator": (tau, dead)}
        for tau, dead in config.actuators
    ]  # fmt: skip
    return out


def _drive(case: dict, policy, vehicle, path: Path, sim: SimConfig, config: RobustnessConfig, seed: int):
    tau, dead = case["actuator"]
    sim = replace(sim, actuator=ActuatorConfig(tau, dead))
    if case["kind"] == "straight":
        d = from_offset(policy, vehicle, sim, case["speed"], case["offset"], config.straight_length,
                        config.settle_band, seed)  # fmt: skip
        return {**case, **d, "failed": not d["settled"]}
    from llpl.policy.controller import PolicyController

    ctrl = PolicyController(policy, vehicle)
    r = rollout(path, vehicle, ctrl, sim, seed=seed, lateral_offset=case["offset"])
    m = section_metrics(r.metrics, config.section)
    return {
        **case,
        "completed": r.completed,
        "left_lane": m["left_lane"],
        "lateral_mean_abs": m["lateral_mean_abs"],
        "lateral_max_abs": m["lateral_max_abs"],
        "failed": not r.completed or m["left_lane"],
        "trace": trace(r.log),
    }


def run(
    config: RobustnessConfig = RobustnessConfig(), seeds=(0,), cache=None, progress: Progress = None
) -> dict:
    from llpl.track import load_track

    setup = config.setup
    vehicle = setup.load_vehicle()
    path = load_track(config.track, config.speed, vehicle.width)
    sim = SimConfig(model=setup.model)
    todo = cases(config)
    per_seed, done = [], 0
    for seed in seeds:
        policy = prepare(setup, seed, cache).policy
        drives = []
        for case in todo:
            drives.append(_drive(case, policy, vehicle, path, sim, config, seed))
            done += 1
            if progress:
                progress(done / (len(seeds) * len(todo)))
        per_seed.append({"seed": seed, "drives": drives, "failed": sum(d["failed"] for d in drives)})
    summary = {}
    for i, case in enumerate(todo):
        ds = [s["drives"][i] for s in per_seed]
        row = {"failed": sum(d["failed"] for d in ds), "seeds": len(ds)}
        if case["kind"] == "straight":
            row["settling_distance"] = spread(d["settling_distance"] for d in ds)
            row["overshoot"] = spread(d["overshoot"] for d in ds)
        else:
            row["lateral_mean_abs"] = spread(d["lateral_mean_abs"] for d in ds)
            row["lateral_max_abs"] = spread(d["lateral_max_abs"] for d in ds if d["completed"])
        summary[case["case"]] = row
    return {
        "name": NAME,
        "track": path.name,
        "vehicle": vehicle.name,
        "seeds": list(seeds),
        "cases": [c["case"] for c in todo],
        "per_seed": per_seed,
        "summary": summary,
        "failed": sum(s["failed"] for s in per_seed),
        "drives": len(seeds) * len(todo),
        "seeds_without_failure": sum(s["failed"] == 0 for s in per_seed),
        "settle_band": config.settle_band,
    }
