"""Experiment 4, the paper's Fig. 12: one fixed scenario (section S4 of the curved road) driven again and
again; after every drive each method updates on that drive's data.

Per iteration: lateral RMSE of the drive and its running mean (the paper's dashed and solid lines) for
LLPL, direct LLL (A-GEM, 10 % random memory) and the actor-critic. The paper's actor-critic needs about 100
iterations to match LLPL (about 100 times the data); `ac_iterations` sets how far ours is followed. The
actor-critic's drive is its online one, with the exploration noise it learns from (the paper's curve: "due
to random exploration ... more erratic"); each iteration it also drives the section once without the noise
(`greedy_rmse`), which it does not learn from, so what its policy has learned is told apart from what the
noise costs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from llpl.experiments.common import (
    Progress,
    Setup,
    drive_and_update,
    gate_drive,
    lifelong_updater,
    prepare,
    spread,
)
from llpl.experiments.curved_road import stretches
from llpl.learn.lifelong import LifelongConfig, as_in_the_paper
from llpl.sim.rollout import rollout

NAME = "fixed_scenario"
METHODS = ("llpl", "lll", "actor-critic")


@dataclass(frozen=True)
class FixedScenarioConfig:
    setup: Setup = field(default_factory=Setup)
    track: str = "curved-road"
    section: str = "S4"  # the fixed scenario (paper: S4)
    section_fraction: float = 1.0  # drive the first share of the section [-]
    iterations: int = 10  # drives for llpl and lll
    ac_iterations: int = 30  # drives for the actor-critic (paper: about 100)
    methods: tuple[str, ...] = METHODS
    # methods whose updates pass the update gate; the paper's direct LLL has none (`as_in_the_paper`)
    gated: tuple[str, ...] = ("llpl",)
    closed_loop: bool = True  # the gate's closed-loop check (gated methods only)
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    ac_steps_per_update: int = 500
    match_tolerance: float = 0.10  # "matches LLPL": RMSE within this share of LLPL's final RMSE [-]


def running_mean(values) -> list[float]:
    v = np.asarray(values, dtype=float)
    return (np.cumsum(v) / np.arange(1, len(v) + 1)).tolist() if len(v) else []


def first_match(rmse: list[float], target: float, tol: float, start: int = 1) -> int | None:
    """The first iteration (1-based, from `start`) whose RMSE is within (1 + tol) * target, or None."""
    for i, r in enumerate(rmse):
        if i + 1 >= start and np.isfinite(r) and r <= (1 + tol) * target:
            return i + 1
    return None


def run(
    config: FixedScenarioConfig = FixedScenarioConfig(), seeds=(0,), cache=None, progress: Progress = None
):
    from llpl.sim.rollout import SimConfig
    from llpl.track import load_track

    setup = config.setup
    vehicle = setup.load_vehicle()
    path = load_track(config.track, vehicle_width=vehicle.width)
    if config.section not in path.sections:
        raise ValueError(f"track {path.name}: no section {config.section!r}; it has {list(path.sections)}")
    _, s0, s1 = stretches(path, [config.section], config.section_fraction)[0]
    sim = SimConfig(model=setup.model)
    counts = {m: (config.ac_iterations if m == "actor-critic" else config.iterations) for m in config.methods}
    total = len(seeds) * sum(counts.values())
    done = 0
    per_seed = []
    for seed in seeds:
        prepared = prepare(setup, seed, cache)
        methods = {}
        for method in config.methods:
            rows = []
            if method == "actor-critic":
                from llpl.baselines.actor_critic import ACConfig, ActorCriticAgent

                agent = ActorCriticAgent(
                    replace(ACConfig(), steps_per_update=config.ac_steps_per_update),
                    torch.Generator().manual_seed(2000 + seed),
                )
                agent.pretrain(prepared.demo, policy=prepared.policy)
                rng = np.random.default_rng(seed)
                for it in range(counts[method]):
                    ctrl = agent.controller(vehicle, explore=True, rng=rng)
                    r = rollout(path, vehicle, ctrl, sim, seed=seed + it, s_start=s0, s_end=s1)
                    m = r.metrics.get(config.section, r.metrics["all"])
                    greedy = agent.noise_free_controller(vehicle)  # the update learns from the online drive
                    g = rollout(path, vehicle, greedy, sim, seed=seed + it, s_start=s0, s_end=s1)
                    rows.append(
                        {
                            "iteration": it + 1,
                            "lateral_rmse": m["lateral_rmse"],
                            "completed": r.completed,
                            "greedy_rmse": g.metrics.get(config.section, g.metrics["all"])["lateral_rmse"],
                            "greedy_completed": g.completed,
                            "transitions": sum(len(c) for c in agent.collected),
                        }
                    )
                    if it < counts[method] - 1:
                        agent.update(r.log)
                    done += 1
                    if progress:
                        progress(done / total)
            else:
                gated = method in config.gated
                lifelong = config.lifelong if gated else as_in_the_paper(config.lifelong)
                updater = lifelong_updater(prepared, setup, method, lifelong, seed)
                for it in range(counts[method]):
                    d = drive_and_update(
                        updater,
                        path,
                        vehicle,
                        sim,
                        seed + it,
                        s0,
                        s1,
                        update=it < counts[method] - 1,
                        closed_loop=config.closed_loop and gated,
                    )
                    m = d.metrics.get(config.section, d.metrics["all"])
                    u = d.update or {}
                    rows.append(
                        {
                            "iteration": it + 1,
                            "lateral_rmse": m["lateral_rmse"],
                            "completed": d.completed,
                            "accepted": u.get("accepted"),
                            "gate_reasons": u.get("gate_reasons", []),
                            "rejected_by": u.get("rejected_by", ""),
                            "kept": u.get("kept"),
                            "gate_drive": gate_drive(u),
                        }
                    )
                    done += 1
                    if progress:
                        progress(done / total)
            rmse = [r["lateral_rmse"] for r in rows]
            methods[method] = {"iterations": rows, "rmse": rmse, "running_mean": running_mean(rmse)}
            if rows and "greedy_rmse" in rows[0]:
                methods[method]["greedy_rmse"] = [r["greedy_rmse"] for r in rows]
        if "llpl" in methods:
            target = methods["llpl"]["rmse"][-1]
            for name, m in methods.items():
                # a baseline from its 2nd drive: its 1st is the initial policy's, before any update of its own
                # (LLL's is LLPL's own first drive, so it "matched" at 1 whenever LLPL gained under 10 %)
                start = 1 if name == "llpl" else 2
                m["matches_llpl_at"] = first_match(m["rmse"], target, config.match_tolerance, start)
        per_seed.append({"seed": seed, "methods": methods})
    summary = {}
    for method in config.methods:
        n = counts[method]
        summary[method] = {
            "rmse": [spread(s["methods"][method]["rmse"][i] for s in per_seed) for i in range(n)],
            "running_mean": [
                spread(s["methods"][method]["running_mean"][i] for s in per_seed) for i in range(n)
            ],
            "matches_llpl_at": spread(s["methods"][method].get("matches_llpl_at") for s in per_seed),
            "matched": sum(s["methods"][method].get("matches_llpl_at") is not None for s in per_seed),
            "iterations": n,
        }
        if all("greedy_rmse" in s["methods"][method] for s in per_seed):
            summary[method]["greedy_rmse"] = [
                spread(s["methods"][method]["greedy_rmse"][i] for s in per_seed) for i in range(n)
            ]
    return {
        "name": NAME,
        "track": path.name,
        "section": config.section,
        "vehicle": vehicle.name,
        "seeds": list(seeds),
        "methods": list(config.methods),
        "per_seed": per_seed,
        "summary": summary,
    }
