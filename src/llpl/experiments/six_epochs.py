"""Experiment 2, the paper's Fig. 6-8: three ways of learning from the same double lane change, six
iterations each, all from the same initial IL policy.

- "il": offline imitation, retrained after every drive on the demonstration plus everything driven;
- "lll": direct lifelong learning, A-GEM on all of the new data, memory += a random 10 % of it;
- "llpl": knowledge evaluation (eq. 12-13) + A-GEM + memory update (eq. 16-20), with the update gate.

Per iteration: lateral RMSE over the manoeuvre (Fig. 6), samples stored (Fig. 7: memory increment for
lll/llpl, the whole execution for il, which keeps all data) and update time (Fig. 8).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from llpl.experiments.common import (
    Progress,
    Setup,
    drive_and_update,
    gate_drive,
    lifelong_updater,
    prepare,
    section_metrics,
    spread,
)
from llpl.learn.imitation import ILConfig
from llpl.learn.lifelong import LifelongConfig, as_in_the_paper

NAME = "six_epochs"


@dataclass(frozen=True)
class SixEpochConfig:
    setup: Setup = field(default_factory=Setup)
    track: str = "dlc"
    speed: float | None = 12.0  # [m/s]
    section: str = "dlc"
    iterations: int = 6  # drives per method (paper: six)
    methods: tuple[str, ...] = ("il", "lll", "llpl")
    gated: tuple[str, ...] = ("llpl",)  # methods whose updates pass the update gate (the paper's baselines
    # have none: IL retrains, direct LLL takes every update; `learn.lifelong.as_in_the_paper`)
    closed_loop: bool = True  # the gate's closed-loop check (gated methods only)
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    il_retrain: ILConfig = field(default_factory=lambda: ILConfig(stride=4, max_epochs=40, patience=10))
    # the "il" scheme's retraining (stride and epochs cut so six retrains per seed fit the time budget)


def run(config: SixEpochConfig = SixEpochConfig(), seeds=(0,), cache=None, progress: Progress = None) -> dict:
    from llpl.sim.rollout import SimConfig
    from llpl.track import load_track

    setup = config.setup
    vehicle = setup.load_vehicle()
    path = load_track(config.track, config.speed, vehicle.width)
    sim = SimConfig(model=setup.model)
    total = len(seeds) * len(config.methods) * config.iterations
    done = 0
    per_seed = []
    for seed in seeds:
        prepared = prepare(setup, seed, cache)
        methods = {}
        for method in config.methods:
            gated = method in config.gated
            lifelong = replace(config.lifelong, il=config.il_retrain)
            lifelong = lifelong if gated else as_in_the_paper(lifelong)
            updater = lifelong_updater(prepared, setup, method, lifelong, seed)
            rows = []
            memory_before = len(updater.memory)
            for it in range(config.iterations):
                last = it == config.iterations - 1
                d = drive_and_update(
                    updater,
                    path,
                    vehicle,
                    sim,
                    seed,
                    update=not last,
                    closed_loop=config.closed_loop and gated,
                )
                m = section_metrics(d.metrics, config.section)
                row = {
                    "iteration": it + 1,
                    "completed": d.completed,
                    "lateral_rmse": m["lateral_rmse"],
                    "lateral_mean_abs": m["lateral_mean_abs"],
                    "heading_rmse": m["heading_rmse"],
                    "steer_rate_rms": m["steer_rate_rms"],
                }
                u = d.update
                if u is not None:
                    memory_after = len(updater.memory)
                    fit = u.get("fit") or {}
                    # what this update adds to what must be kept: il keeps every sample it ever drove
                    stored = u["kept"] if method == "il" else memory_after - memory_before
                    row.update(
                        {
                            "update_seconds": u["train_seconds"],
                            "screened": u["screened"],
                            "kept": u["kept"],
                            "stored_increment": stored,
                            "memory_size": memory_after,
                            "accepted": u["accepted"],
                            "gate_reasons": u["gate_reasons"],
                            "rejected_by": u["rejected_by"],
                            "update": u.get("update"),  # how the kept candidate was trained
                            # its training: epochs run and the samples trained on (None: not recorded)
                            "epochs_run": fit.get("epochs"),
                            "train_samples": fit.get("train_samples"),
                            "gate_drive": gate_drive(u),
                            "road": u.get("road"),  # the road's verdict (LifelongConfig.road_check)
                        }
                    )
                    memory_before = memory_after
                rows.append(row)
                done += 1
                if progress:
                    progress(done / total)
            methods[method] = rows
        per_seed.append({"seed": seed, "methods": methods})
    summary = {}
    for method in config.methods:
        its = range(config.iterations)

        def pick(key, i, method=method):
            return spread(s["methods"][method][i].get(key) for s in per_seed)

        summary[method] = {
            "lateral_rmse": [pick("lateral_rmse", i) for i in its],
            "stored_increment": [pick("stored_increment", i) for i in its[:-1]],
            "update_seconds": [pick("update_seconds", i) for i in its[:-1]],
            "final_over_initial": spread(
                s["methods"][method][-1]["lateral_rmse"] / s["methods"][method][0]["lateral_rmse"]
                for s in per_seed
            ),
            # per seed: the mean over the updates that ran (as the update-time claim has it), and the sum of
            # what the updates added to what must be kept
            "mean_update_seconds": spread(
                sum(t) / len(t)
                if (t := [r["update_seconds"] for r in s["methods"][method] if "update_seconds" in r])
                else float("nan")
                for s in per_seed
            ),
            "stored_sum": spread(
                sum(r["stored_increment"] for r in s["methods"][method] if "stored_increment" in r)
                for s in per_seed
            ),
        }
    return {
        "name": NAME,
        "track": path.name,
        "vehicle": vehicle.name,
        "seeds": list(seeds),
        "methods": list(config.methods),
        "per_seed": per_seed,
        "summary": summary,
    }
