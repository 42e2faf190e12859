"""Experiment 1, the paper's Fig. 4-5: the double lane change at 12 m/s driven by the initial IL policy,
then revisited twice, each time after an LLPL update on the data of the previous drive.

Measured per seed: the path, lateral and heading deviation over distance of every drive; the mean lateral
deviation over the manoeuvre (paper: 2nd revisit -66.76 % against the initial policy, -23.78 % against the
1st); and convergence (Fig. 5): each policy starts `perturbation` metres beside a straight road and we
record how its lateral error decays (settling distance to within `settle_band`, overshoot).

The ceiling: what learning can gain is bounded by what the policy structure (the inverse model of eq. 7
driven through the tracking target) achieves with complete data of the test scenario. `ceiling_drives` > 0
trains a policy by the same imitation scheme on the demonstration plus that many drives of the test
scenario itself (Stanley at several gains and start offsets: the scenario's states and transitions, labelled
by eq. 7 like any log) and drives it once. Its mean deviation against the initial policy's is the room the
lifelong updates have, and `share_of_ceiling` how much of it the 2nd revisit took (100 %: all of it; a
scale that stays meaningful where the ceiling itself is far from the paper's -66.76 %). `inverse_residual`
is the incumbent's RMS steering error on its own execution data (the gate's held-out set), the signal an
update learns from.

Away from the learned speed (the paper's "without forgetting"): after the last revisit the initial and the
final policy each drive the scenario at `other_speeds`, speeds the updates did not drive, and `other_speeds`
in the results holds the final policy's change against the initial one's there (positive: worse). The
revisits' own drives measure only what the updates gained at the speed they learned at; these measure
what they cost elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from llpl.experiments.common import (
    Progress,
    Setup,
    drive_and_update,
    lifelong_updater,
    prepare,
    reduction,
    section_metrics,
    spread,
    trace,
    update_summary,
)
from llpl.experiments.robustness import from_offset
from llpl.learn.lifelong import LifelongConfig
from llpl.sim.rollout import rollout

NAME = "dlc_revisits"
# the demonstration of the gap variant (`llpl reproduce` runs it as "dlc_gap"): cruise speeds of 15 and
# 20 m/s only, so the test speed of 12 m/s lies outside the demonstrated range instead of between 10 and 15
# m/s. With the paper's demonstration the initial policy already drives the DLC as well as a policy
# imitated from complete data of the scenario (the ceiling), and there is nothing left to learn; the gap
# variant gives the updates something to learn and shows how much of it they learn.
GAP_SPEEDS = (15.0, 20.0)
# below this gain of the ceiling [%] there is no room to take a share of (the share would be noise / noise)
MIN_ROOM = 1.0


# (Stanley cross-track gain [1/s], start offset [m]) of the ceiling's drives: varied, so the data cover the
# scenario's neighbourhood and not one trajectory
CEILING_DRIVES = ((1.5, 0.0), (1.0, 0.3), (2.0, -0.3), (0.7, 0.5), (3.0, -0.5), (1.5, 0.8), (1.0, -0.8))


@dataclass(frozen=True)
class RevisitConfig:
    setup: Setup = field(default_factory=Setup)
    track: str = "dlc"  # dlc, curved-road or a CSV file
    speed: float | None = 12.0  # constant speed [m/s] (paper: 12 m/s, not in the demonstration)
    section: str = "dlc"  # section the metrics are taken over ("all" if the track has no such section)
    revisits: int = 2  # paper: 1st and 2nd revisit
    closed_loop: bool = True  # the update gate re-drives the stretch with the candidate
    # the updates; its `method` picks the scheme (the paper's Fig. 4 is "llpl"; "il" and "lll" compare)
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    perturbation: float = 1.0  # initial lateral offset of the convergence test [m]
    perturbation_length: float = 120.0  # straight road of the convergence test [m]
    settle_band: float = 0.1  # |e_lat| below which the vehicle counts as converged [m]
    ceiling_drives: int = 5  # drives of the test scenario for the ceiling policy (0: no ceiling)
    # after the revisits, the initial and final policy drive the scenario at these speeds too [m/s]: 8 m/s, a
    # cruise speed of neither demonstration; 10, one of the paper's; 15, one of both (what the initial memory
    # holds). Not 20: there the DLC asks 8.5 m/s^2, beyond the demonstrator's comfort bound (5.5 m/s^2,
    # reached at 15), so it tests extrapolation, not memory. Only with a constant `speed`; () for none.
    other_speeds: tuple[float, ...] = (8.0, 10.0, 15.0)
    # the vehicle the policies drive (revisits, ceiling, other speeds), when it is not the demonstration's:
    # a CommonRoad preset (None: the setup's), and factors on its parameters, e.g. (("tire.p_ky1", 0.7),)
    drive_vehicle: str | None = None
    drive_scale: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        if not all(v > 0 for v in self.other_speeds):
            raise ValueError(f"other_speeds must be positive [m/s], got {self.other_speeds}")
        if not all(math.isfinite(f) and f > 0 for _, f in self.drive_scale):
            raise ValueError(f"drive_scale factors must be finite and > 0, got {self.drive_scale}")
        if not 0 <= self.ceiling_drives <= len(CEILING_DRIVES):
            raise ValueError(
                f"ceiling_drives must be in [0, {len(CEILING_DRIVES)}], got {self.ceiling_drives}"
            )
        if self.drive_vehicle is not None or self.drive_scale:
            self.driven()  # a clear error for an unknown vehicle or parameter (the setup's is checked there)

    def driven(self):
        """The `Vehicle` the policies drive: the setup's (with its overrides) unless `drive_vehicle` names
        another preset, with `drive_scale` on it."""
        from llpl.vehicle import load_vehicle

        if self.drive_vehicle is None:
            overrides, name = dict(self.setup.vehicle_overrides), self.setup.vehicle
        else:
            overrides, name = {}, self.drive_vehicle
        return load_vehicle(name, overrides, dict(self.drive_scale))


def convergence(policy, vehicle, sim_config, config: RevisitConfig, seed: int) -> dict:
    """Fig. 5: start `perturbation` m off a straight road; the decay of the lateral error."""
    return from_offset(policy, vehicle, sim_config, config.speed or 12.0, config.perturbation,
                       config.perturbation_length, config.settle_band, seed)  # fmt: skip


def share_of_ceiling(gained: float, room: float) -> float:
    """How much of the ceiling's reduction [%] the updates took, in % of it (NaN where the ceiling is less
    than `MIN_ROOM` % better than the initial policy: then nothing bounds the share)."""
    if not (math.isfinite(gained) and math.isfinite(room)) or room > -MIN_ROOM:
        return math.nan
    return 100.0 * gained / room + 0.0  # + 0.0: no "-0 %" where nothing was gained


def ceiling(prepared, setup, path, vehicle, sim_config, config: RevisitConfig, seed: int) -> dict:
    """The policy imitated from the demonstration plus `ceiling_drives` drives of the test scenario."""
    import torch

    from llpl.baselines.geometric import Stanley, StanleyConfig
    from llpl.data.features import Samples, samples_from_log
    from llpl.learn.imitation import train_il
    from llpl.policy.controller import PolicyController

    n = config.ceiling_drives
    parts = [prepared.demo]
    for k, offset in CEILING_DRIVES[:n]:
        r = rollout(path, vehicle, Stanley(vehicle, StanleyConfig(k=k)), sim_config, seed=seed,
                    lateral_offset=offset)  # fmt: skip
        parts.append(samples_from_log(r.log, window=setup.window))
    data = Samples.concat(parts)
    policy, stats = train_il(data, setup.il, torch.Generator().manual_seed(seed), steer_max=vehicle.steer_max)
    r = rollout(path, vehicle, PolicyController(policy, vehicle), sim_config, seed=seed)
    return {
        "drives": n,
        "samples": len(data),
        "scenario_samples": len(data) - len(prepared.demo),
        "completed": r.completed,
        "metrics": section_metrics(r.metrics, config.section),
    }


def away(initial, final, vehicle, sim_config, config: RevisitConfig, seed: int) -> dict:
    """The initial and the final policy drive the scenario at each of `other_speeds`: {speed: {"initial",
    "final" (mean |e_lat| over `section` [m]), "change" [%], "completed": both drives completed}}."""
    from llpl.policy.controller import PolicyController
    from llpl.track import load_track

    out = {}
    for v in config.other_speeds:
        path = load_track(config.track, v, vehicle.width)
        r = [rollout(path, vehicle, PolicyController(p, vehicle), sim_config, seed=seed)
             for p in (initial, final)]  # fmt: skip
        lat = [section_metrics(x.metrics, config.section)["lateral_mean_abs"] for x in r]
        out[f"{v:g}"] = {"initial": lat[0], "final": lat[1], "change": reduction(lat[1], lat[0]),
                         "completed": all(x.completed for x in r)}  # fmt: skip
    return out


def _away_summary(rows: list[dict]) -> dict:
    """`away`'s drives at one speed over the seeds: spreads, and how many seeds were worse and completed."""
    out = {key: spread(r[key] for r in rows) for key in ("initial", "final", "change")}
    return out | {"worse": sum(r["change"] > 0 for r in rows), "completed": sum(r["completed"] for r in rows)}


def run(config: RevisitConfig = RevisitConfig(), seeds=(0,), cache=None, progress: Progress = None) -> dict:
    from llpl.sim.rollout import SimConfig
    from llpl.track import load_track

    setup = config.setup
    vehicle = config.driven()
    path = load_track(config.track, config.speed, vehicle.width)
    sim = SimConfig(model=setup.model)
    per_seed = []
    far = bool(config.other_speeds) and config.speed is not None  # drive the scenario at other speeds too
    total = len(seeds) * (config.revisits + 1 + bool(config.ceiling_drives) + far)
    done = 0
    for seed in seeds:
        prepared = prepare(setup, seed, cache)
        updater = lifelong_updater(prepared, setup, config.lifelong.method, config.lifelong, seed)
        drives = []
        for it in range(config.revisits + 1):
            last = it == config.revisits
            d = drive_and_update(
                updater, path, vehicle, sim, seed, update=not last, closed_loop=config.closed_loop
            )
            m = section_metrics(d.metrics, config.section)
            drives.append(
                {
                    "label": "initial" if it == 0 else f"revisit {it}",
                    "completed": d.completed,
                    "metrics": m,
                    "trace": trace(d.log),
                    "update": update_summary(d.update),
                    "convergence": convergence(d.policy_before, vehicle, sim, config, seed),
                }
            )
            done += 1
            if progress:
                progress(done / total)
        lat = [d["metrics"]["lateral_mean_abs"] for d in drives]
        head = [d["metrics"]["heading_mean_abs"] for d in drives]
        top = None
        if config.ceiling_drives:
            top = ceiling(prepared, setup, path, vehicle, sim, config, seed)
            done += 1
            if progress:
                progress(done / total)
        other = {}
        if far:
            other = away(prepared.policy, updater.policy, vehicle, sim, config, seed)
            done += 1
            if progress:
                progress(done / total)
        room = reduction(top["metrics"]["lateral_mean_abs"], lat[0]) if top else math.nan
        gained = reduction(lat[-1], lat[0])
        per_seed.append(
            {
                "seed": seed,
                "drives": drives,
                "ceiling": top,
                "ceiling_vs_initial": room,
                "share_of_ceiling": share_of_ceiling(gained, room),
                "reduction_last_vs_initial": gained,
                "reduction_last_vs_previous": reduction(lat[-1], lat[-2]) if len(lat) > 1 else float("nan"),
                "heading_reduction_last_vs_initial": reduction(head[-1], head[0]),
                "other_speeds": other,
            }
        )
    labels = [d["label"] for d in per_seed[0]["drives"]]
    summary = {
        **{
            key: {
                lab: spread(d["drives"][i]["metrics"][key] for d in per_seed) for i, lab in enumerate(labels)
            }
            for key in ("lateral_mean_abs", "heading_mean_abs", "lateral_rmse")
        },
        "settling_distance": {
            lab: spread(s["drives"][i]["convergence"]["settling_distance"] for s in per_seed)
            for i, lab in enumerate(labels)
        },
        "reduction_last_vs_initial": spread(s["reduction_last_vs_initial"] for s in per_seed),
        "reduction_last_vs_previous": spread(s["reduction_last_vs_previous"] for s in per_seed),
        "heading_reduction_last_vs_initial": spread(s["heading_reduction_last_vs_initial"] for s in per_seed),
        "ceiling_lateral_mean_abs": spread(
            s["ceiling"]["metrics"]["lateral_mean_abs"] for s in per_seed if s["ceiling"] is not None
        ),
        "ceiling_vs_initial": spread(s["ceiling_vs_initial"] for s in per_seed),
        "share_of_ceiling": spread(s["share_of_ceiling"] for s in per_seed),
        "inverse_residual": {
            lab: spread(
                s["drives"][i]["update"]["inverse_residual"] for s in per_seed if s["drives"][i]["update"]
            )
            for i, lab in enumerate(labels[:-1])
        },
        "other_speeds": {
            v: _away_summary([s["other_speeds"][v] for s in per_seed]) for v in per_seed[0]["other_speeds"]
        },
        "completed": sum(all(d["completed"] for d in s["drives"]) for s in per_seed),
        "updates_accepted": sum(
            1 for s in per_seed for d in s["drives"] if (d["update"] or {}).get("accepted")
        ),
        "updates": sum(1 for s in per_seed for d in s["drives"] if d["update"] is not None),
        # accepted versions the road's verdict rolled back after their next drive (LifelongConfig.road_check)
        "rolled_back": sum(
            1
            for s in per_seed
            for d in s["drives"]
            if ((d["update"] or {}).get("road") or {}).get("rolled_back")
        ),
    }
    return {
        "name": NAME,
        "method": config.lifelong.method,
        "update": config.lifelong.update,
        "track": path.name,
        "vehicle": vehicle.name,
        "drive_scale": dict(config.drive_scale),
        "demonstration_vehicle": setup.vehicle,
        "seeds": list(seeds),
        "labels": labels,
        "per_seed": per_seed,
        "summary": summary,
    }
