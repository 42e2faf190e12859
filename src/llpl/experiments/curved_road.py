"""Experiment 3, the paper's Fig. 9-11: the 7 km curved road, seven sections S1-S7, driven one after the
other. The learning methods are updated after each section with the data of that section.

- "il-only": the initial IL policy, never updated;
- "llpl": the same initial policy, an LLPL update (with the gate) after every section;
- "actor-critic": the offline-to-online actor-critic (eq. 21-24) from the same initial policy, driving with
  exploration noise and updated after every section (`llpl.baselines.actor_critic`);
- "actor-critic, no noise": the same policy, section by section, driving each section again without the
  exploration noise (a drive it does not learn from): what its policy learned, apart from what the noise
  costs;
- "mpc": linear MPC (eq. 25) with the simulated vehicle's parameters.

Per section: mean lateral and heading deviation and steering smoothness (steering-rate RMS); overall: the
sample-weighted mean over sections; the reductions of LLPL against IL-only overall (paper -46.82 % lateral,
-41.22 % heading) and in S2 and S3 (paper -85.6 %, -75.7 % lateral). `section_fraction` < 1 drives only the
first part of each section (the quick run).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from llpl.experiments.common import (
    Progress,
    Setup,
    drive_and_update,
    lifelong_updater,
    prepare,
    reduction,
    spread,
    trace,
    update_summary,
)
from llpl.learn.lifelong import LifelongConfig
from llpl.sim.rollout import rollout

NAME = "curved_road"
METHODS = ("il-only", "llpl", "actor-critic", "mpc")
# the actor-critic's drives without its exploration noise, a row of its own
NO_NOISE = "actor-critic, no noise"
KEYS = (
    "lateral_mean_abs",
    "heading_mean_abs",
    "lateral_rmse",
    "heading_rmse",
    "steer_rate_rms",
    "lateral_accel_max",
)


@dataclass(frozen=True)
class CurvedRoadConfig:
    setup: Setup = field(default_factory=Setup)
    track: str = "curved-road"  # or a CSV with a section column
    sections: tuple[str, ...] | None = None  # None: every section of the track
    section_fraction: float = 1.0  # drive the first share of each section [-]
    methods: tuple[str, ...] = METHODS
    closed_loop: bool = True  # LLPL's gate re-drives the section with the candidate
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    ac_steps_per_update: int = 500  # actor-critic minibatch steps after each section
    mpc_solve_period: float = 0.1  # MPC re-solves every 0.1 s (the paper's sampling period), holding the
    # command between; re-solving every 10 ms step costs 10x the time for 0.0052 vs 0.0066 m lateral RMSE
    # on the DLC (llpl.baselines.mpc) and made MPC the slowest part of the whole reproduction
    trace_every: int = 10  # control steps between trace points in the results [-]
    trace_seeds: int = 1  # seeds whose traces are kept (the figures show the first)

    def __post_init__(self):
        if not 0.0 < self.section_fraction <= 1.0:
            raise ValueError(f"section_fraction must be in (0, 1], got {self.section_fraction}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {bad}; choose from {METHODS}")


def stretches(path, sections, fraction: float) -> list[tuple[str, float, float]]:
    """(label, s0, s1) of every section driven: its first `fraction` [m, m]."""
    out = []
    for label in sections:
        s0, s1 = path.section_range(label)
        out.append((label, s0, s0 + fraction * (s1 - s0)))
    return out


def _section_row(metrics: dict, label: str) -> dict:
    m = metrics.get(label, metrics["all"])
    return {k: m[k] for k in KEYS} | {"samples": m["samples"], "left_lane": m["left_lane"]}


def _drive_fixed(controller, path, vehicle, sim, seed, spans, keep_trace, every):

    rows, traces = [], []
    for k, (label, s0, s1) in enumerate(spans):
        r = rollout(path, vehicle, controller, sim, seed=seed + k, s_start=s0, s_end=s1)
        rows.append({"section": label, "completed": r.completed, **_section_row(r.metrics, label)})
        if keep_trace:
            traces.append(trace(r.log, every))
    return rows, traces


def run_method(
    method: str, prepared, config: CurvedRoadConfig, path, vehicle, sim, seed: int, keep_trace: bool
) -> dict:
    """One method over all stretches: per-section rows, traces and update records."""
    spans = stretches(path, config.sections or path.sections, config.section_fraction)
    every = config.trace_every
    updates: list = []
    if method == "il-only":
        from llpl.policy.controller import PolicyController

        rows, traces = _drive_fixed(
            PolicyController(prepared.policy, vehicle), path, vehicle, sim, seed, spans, keep_trace, every
        )
    elif method == "mpc":
        from llpl.baselines.mpc import MPC, MPCConfig

        mpc = MPC(vehicle, MPCConfig(solve_period=config.mpc_solve_period))
        rows, traces = _drive_fixed(mpc, path, vehicle, sim, seed, spans, keep_trace, every)
    elif method == "llpl":
        updater = lifelong_updater(prepared, config.setup, "llpl", config.lifelong, seed)
        rows, traces = [], []
        for k, (label, s0, s1) in enumerate(spans):
            last = k == len(spans) - 1
            d = drive_and_update(
                updater, path, vehicle, sim, seed + k, s0, s1, update=not last, closed_loop=config.closed_loop
            )
            rows.append({"section": label, "completed": d.completed, **_section_row(d.metrics, label)})
            if keep_trace:
                traces.append(trace(d.log, every))
            if d.update is not None:
                updates.append(update_summary(d.update))
    else:  # actor-critic
        from dataclasses import replace as _replace

        from llpl.baselines.actor_critic import ACConfig, ActorCriticAgent

        agent = ActorCriticAgent(
            _replace(ACConfig(), steps_per_update=config.ac_steps_per_update),
            torch.Generator().manual_seed(2000 + seed),
        )
        agent.pretrain(prepared.demo, policy=prepared.policy)
        rng = np.random.default_rng(seed)
        rows, traces, quiet = [], [], []
        for k, (label, s0, s1) in enumerate(spans):
            ctrl = agent.controller(vehicle, explore=True, rng=rng)
            r = rollout(path, vehicle, ctrl, sim, seed=seed + k, s_start=s0, s_end=s1)
            rows.append({"section": label, "completed": r.completed, **_section_row(r.metrics, label)})
            quiet_ctrl = agent.noise_free_controller(vehicle)  # the update learns from the online drive
            g = rollout(path, vehicle, quiet_ctrl, sim, seed=seed + k, s_start=s0, s_end=s1)
            quiet.append({"section": label, "completed": g.completed, **_section_row(g.metrics, label)})
            if keep_trace:
                traces.append(trace(r.log, every))
            if k < len(spans) - 1:
                u = agent.update(r.log)
                updates.append({k2: u[k2] for k2 in ("critic_loss", "actor_loss", "lambda", "transitions")})
        noise_free = {"sections": quiet, "traces": [], "updates": [], "overall": overall(quiet)}
        return {"sections": rows, "traces": traces, "updates": updates, "overall": overall(rows),
                NO_NOISE: noise_free}  # fmt: skip
    return {"sections": rows, "traces": traces, "updates": updates, "overall": overall(rows)}


def overall(rows: list[dict]) -> dict:
    """Sample-weighted means over the sections of the per-section means (RMS for the RMSEs)."""
    w = np.asarray([r["samples"] for r in rows], dtype=float)
    out = {}
    for k in KEYS:
        v = np.asarray([r[k] for r in rows], dtype=float)
        if k.endswith("rmse") or k == "steer_rate_rms":
            out[k] = float(np.sqrt(np.sum(w * v**2) / w.sum()))
        elif k.endswith("max"):
            out[k] = float(np.max(v))
        else:
            out[k] = float(np.sum(w * v) / w.sum())
    out["completed"] = all(r["completed"] for r in rows)
    return out


def run(
    config: CurvedRoadConfig = CurvedRoadConfig(), seeds=(0,), cache=None, progress: Progress = None
) -> dict:
    from llpl.sim.rollout import SimConfig
    from llpl.track import load_track

    setup = config.setup
    vehicle = setup.load_vehicle()
    path = load_track(config.track)
    sim = SimConfig(model=setup.model)
    sections = list(config.sections or path.sections)
    missing = [s for s in sections if s not in path.sections]
    if missing:
        raise ValueError(f"track {path.name}: no section(s) {missing}; it has {list(path.sections)}")
    per_seed = []
    total = len(seeds) * len(config.methods)
    done = 0
    mpc_result = None
    for i, seed in enumerate(seeds):
        prepared = prepare(setup, seed, cache)
        methods = {}
        for method in config.methods:
            if method == "mpc" and mpc_result is not None and not _noisy(sim):
                methods[method] = {**mpc_result, "traces": [], "reused_from_seed": seeds[0]}
            else:
                methods[method] = run_method(
                    method, prepared, config, path, vehicle, sim, seed, i < config.trace_seeds
                )
                if NO_NOISE in methods[method]:
                    methods[NO_NOISE] = methods[method].pop(NO_NOISE)
                if method == "mpc":  # MPC has no randomness: noise-free sensors give the same drive
                    mpc_result = {k: v for k, v in methods[method].items() if k != "traces"}
            done += 1
            if progress:
                progress(done / total)
        il, ll = methods.get("il-only"), methods.get("llpl")
        red = {}
        if il and ll:
            red["overall_lateral"] = reduction(
                ll["overall"]["lateral_mean_abs"], il["overall"]["lateral_mean_abs"]
            )
            red["overall_heading"] = reduction(
                ll["overall"]["heading_mean_abs"], il["overall"]["heading_mean_abs"]
            )
            for a, b in zip(il["sections"], ll["sections"], strict=True):
                red[f"{a['section']}_lateral"] = reduction(b["lateral_mean_abs"], a["lateral_mean_abs"])
        per_seed.append({"seed": seed, "methods": methods, "reductions": red})
    summary = {"sections": sections, "methods": {}}
    names = list(per_seed[0]["methods"])  # config.methods, with the actor-critic's no-noise row after it
    for method in names:
        summary["methods"][method] = {
            "overall": {k: spread(s["methods"][method]["overall"][k] for s in per_seed) for k in KEYS},
            "sections": {
                lab: {k: spread(s["methods"][method]["sections"][j][k] for s in per_seed) for k in KEYS}
                for j, lab in enumerate(sections)
            },
            "completed": sum(s["methods"][method]["overall"]["completed"] for s in per_seed),
        }
    keys = per_seed[0]["reductions"].keys()
    summary["reductions"] = {k: spread(s["reductions"][k] for s in per_seed) for k in keys}
    road = {
        "x": np.round(path.x[::20], 2).tolist(),
        "y": np.round(path.y[::20], 2).tolist(),
        "s": np.round(path.s[::20], 1).tolist(),
        "kappa": np.round(path.kappa[::20], 6).tolist(),
        "section": path.section[::20].tolist(),
        "labels": list(path.sections),
        "spans": stretches(path, sections, config.section_fraction),
    }
    return {
        "name": NAME,
        "track": path.name,
        "vehicle": vehicle.name,
        "seeds": list(seeds),
        "methods": names,
        "road": road,
        "per_seed": per_seed,
        "summary": summary,
    }


def _noisy(sim) -> bool:
    s = sim.sensors
    return any(any(spec.noise) or any(spec.bias) or spec.jitter for spec in (s.imu, s.speed, s.steering))
