"""`llpl bench`: the performance figures, each pair measured side by side in the same run.

A timed figure is a median over repeats after a warm-up, and the timings a ratio compares are taken in the
same process with their repeats interleaved (one repeat of each in turn, `_median_times`), so a change of
machine load falls on both as far as it can. Two figures are single runs, not medians: the IL retraining
(one training run: its mean epoch time times the epochs it took to reach the LLPL candidate's validation
loss) and the whole job. Nothing here asserts a time: the numbers are printed, written as JSON and plotted.

1. control step: the LLPL policy's full step (features from the path, inference, safety filter) against
   MPC (OSQP) and Stanley, replayed on the same recorded observations;
2. update: an LLPL update on 16 s of driving (and the same by A-GEM, by rehearsal on a larger memory, by
   both) against IL retraining on all data (demonstration plus the same 16 s) to the same validation loss;
3. plant: the MB model's real-time factor, our compiled step against CommonRoad's Python functions, and
   the whole rollout loop with Stanley;
4. knowledge evaluation: screening time against memory/incremental size, k-d tree against brute force;
5. whole job: wall time of `llpl reproduce --quick` (and of the default with `--full-job`), each into a
   fresh folder, so that no cached initial policy of an earlier bench is timed instead of the training.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path as FsPath

import numpy as np

from llpl.files import save_json
from llpl.vehicle import get_model, load_vehicle

UPDATE_REPEATS = 3  # timed repeats of each whole update (after a warm-up), at most `BenchConfig.repeats`


@dataclass(frozen=True)
class BenchConfig:
    quick: bool = False
    repeats: int = 7  # timing repeats; the median is reported
    vehicle: str = "bmw_320i"
    demo_minutes: float = 10.0  # demonstration for the update benchmark
    scaling_sizes: tuple[int, ...] = (1_000, 3_000, 10_000, 30_000, 100_000)
    brute_max: int = 30_000  # largest size timed by brute force (quadratic)
    full_job: bool = False  # also time the full default `llpl reproduce`
    seed: int = 0

    @staticmethod
    def make(quick: bool, full_job: bool = False) -> BenchConfig:
        if quick:
            sizes = (1_000, 3_000, 10_000)
            return BenchConfig(True, 3, demo_minutes=3.0, scaling_sizes=sizes, brute_max=10_000,
                               full_job=full_job)  # fmt: skip
        return BenchConfig(full_job=full_job)


def _median_times(fns: dict[str, tuple[Callable[[], object], int]]) -> dict[str, float]:
    """{name: median time of one call [s]} of `fns` ({name: (fn, repeats)}): each warmed up once
    (compilation, caches), then timed in turns, one repeat of each after the other, until each has had its
    repeats, so that the timings a ratio compares see the same machine load."""
    for fn, _ in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in fns}
    for k in range(max(repeats for _, repeats in fns.values())):
        for name, (fn, repeats) in fns.items():
            if k < repeats:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(t)) for name, t in times.items()}


# ------------------------------------------------------------------------------------------- control step
def bench_control_step(config: BenchConfig) -> dict:
    from llpl.baselines.geometric import Stanley
    from llpl.baselines.mpc import MPC
    from llpl.data.features import samples_from_log
    from llpl.policy.controller import PolicyController
    from llpl.policy.mlp import Normaliser, Policy, PolicyNet
    from llpl.sim.rollout import rollout
    from llpl.track import double_lane_change

    vehicle = load_vehicle(config.vehicle)
    path = double_lane_change(12.0, vehicle.width)
    observations = []
    driven = rollout(path, vehicle, Stanley(vehicle), on_step=lambda obs, cmd: observations.append(obs))
    # the policy's arithmetic does not depend on the values of its weights: an untrained 2x64 net with a
    # normaliser fitted on real features costs exactly what a trained one does
    s = samples_from_log(driven.log).s
    policy = Policy(PolicyNet(vehicle.steer_max), Normaliser.fit(s))
    n = policy.normaliser  # the same policy with its range only: what the coverage lookup costs
    range_only = Policy(policy.net, replace(n, cells=None))
    controllers = {
        "llpl_policy": PolicyController(policy, vehicle),
        "llpl_policy_range_only": PolicyController(range_only, vehicle),
        "mpc": MPC(vehicle),
        "stanley": Stanley(vehicle),
    }

    def replay(ctrl):
        if hasattr(ctrl, "reset"):
            ctrl.reset()
        for obs in observations:
            ctrl(obs)

    timed = _median_times({name: (lambda c=c: replay(c), config.repeats) for name, c in controllers.items()})
    per_step = {name: t / len(observations) for name, t in timed.items()}
    return {
        "steps_replayed": len(observations),
        "us_per_step": {k: v * 1e6 for k, v in per_step.items()},
        "ratio_mpc_over_policy": per_step["mpc"] / per_step["llpl_policy"],
        "ratio_policy_over_stanley": per_step["llpl_policy"] / per_step["stanley"],
        "ratio_coverage_over_range_only": per_step["llpl_policy"] / per_step["llpl_policy_range_only"],
        "targets": {"policy_us_max": 20.0, "ratio_mpc_over_policy_min": 20.0},
    }


# ------------------------------------------------------------------------------------------------ plant
def _python_rk4_step(f, x: list, u: list, p, h: float, n: int) -> list:
    """The same RK4 as ours, on CommonRoad's plain Python right-hand side."""
    for _ in range(n):
        k1 = f(list(x), u, p)
        k2 = f([xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=True)], u, p)
        k3 = f([xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=True)], u, p)
        k4 = f([xi + h * ki for xi, ki in zip(x, k3, strict=True)], u, p)
        x = [xi + h / 6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)]
    return x


def bench_plant(config: BenchConfig) -> dict:
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    from llpl.baselines.geometric import Stanley
    from llpl.sim.rollout import rollout
    from llpl.track import curved_road
    from llpl.vehicle.integrate import plant_step, substeps
    from llpl.vehicle.params import VEHICLES

    vehicle = load_vehicle(config.vehicle)
    model = get_model("mb")
    dt = 0.01
    n_sub = substeps(dt, model.max_dt)
    step = plant_step(vehicle.p)
    x0 = model.initial_state(vehicle.p, speed=15.0)
    out = np.zeros(9)
    n_ours, n_py = 500, 20

    def ours():
        x = x0
        for k in range(n_ours):
            x = step(model.id, x, 0.02 * np.sin(0.01 * k), 0.0, dt, n_sub, 0.1, out)

    p_py = setup_vehicle_parameters(vehicle_id=VEHICLES[config.vehicle])

    def python():
        _python_rk4_step(model.reference, list(x0), [0.05, 0.0], p_py, dt / n_sub, n_sub * n_py)

    timed = _median_times({"ours": (ours, config.repeats), "python": (python, max(3, config.repeats // 2))})
    t_ours, t_py = timed["ours"] / n_ours, timed["python"] / n_py
    # the whole loop: Stanley on the first kilometre of the curved road
    road = curved_road().sub_path(0.0, 600.0 if config.quick else 1500.0)
    loop = [rollout(road, vehicle, Stanley(vehicle)) for _ in range(max(2, config.repeats // 3))]
    rtf_loop = float(np.median([r.real_time_factor for r in loop]))
    return {
        "control_period_s": dt,
        "rk4_substeps": n_sub,
        "us_per_control_step": {"compiled": t_ours * 1e6, "commonroad_python": t_py * 1e6},
        "real_time_factor": {
            "plant_compiled": dt / t_ours,
            "plant_python": dt / t_py,
            "loop_stanley": rtf_loop,
        },
        "ratio_python_over_compiled": t_py / t_ours,
        "targets": {"loop_real_time_factor_min": 300.0},
    }


# ----------------------------------------------------------------------------------- knowledge scaling
def _screen_brute(s_new, delta_new, mem_s, mem_score, mean, std, eta, chunk: int = 2048) -> np.ndarray:
    """eq. (12)-(13) by all pairs (the reference for the tree): kept if eval <= min score of similar."""
    z_new, z_mem = (s_new - mean) / std, (mem_s - mean) / std
    best = np.full(len(s_new), np.inf)
    mem_sq = np.sum(z_mem**2, axis=1)
    for i in range(0, len(z_new), chunk):
        zi = z_new[i : i + chunk]
        d2 = np.sum(zi**2, axis=1)[:, None] + mem_sq[None, :] - 2.0 * zi @ z_mem.T  # (chunk, M)
        scores = np.where(d2 < eta, mem_score[None, :], np.inf)
        best[i : i + chunk] = scores.min(axis=1)
    return delta_new**2 <= best


def bench_knowledge_scaling(config: BenchConfig) -> dict:
    from llpl.learn.knowledge import Memory, default_thresholds, screen

    rng = np.random.default_rng(config.seed)
    mean, std = np.array([12.0, 0.0, 0.0, 0.0]), np.array([5.0, 0.2, 0.3, 0.06])

    def draw(n):  # feature-like samples: speed, yaw rate, lateral and heading displacement
        s = mean + std * rng.standard_normal((n, 4))
        return s, 0.05 * rng.standard_normal(n)

    def one_size(n: int) -> dict:
        mem_s, mem_d = draw(n)
        new_s, new_d = draw(n)
        memory = Memory.from_samples(mem_s, mem_d)
        eta_d, _ = default_thresholds((mem_s - mean) / std, fraction=1.0)
        tree = lambda: screen(new_s, new_d, memory, mean, std, eta_d)  # noqa: E731
        brute = lambda: _screen_brute(new_s, new_d, mem_s, memory.score, mean, std, eta_d)  # noqa: E731
        fns = {"tree": (tree, max(3, config.repeats // 2))}
        if n <= config.brute_max:  # brute force only up to brute_max (quadratic)
            fns["brute"] = (brute, 3 if n < 10_000 else 1)
        timed = _median_times(fns)
        row = {"n": n, "tree_s": timed["tree"], "brute_s": timed.get("brute"), "agree": None}
        if "brute" in timed:
            row["agree"] = float(np.mean(tree() == brute()))  # the same samples kept, both ways
        return row

    rows = [one_size(n) for n in config.scaling_sizes]
    ns = np.array([r["n"] for r in rows], float)
    slope_tree = float(np.polyfit(np.log(ns), np.log([r["tree_s"] for r in rows]), 1)[0])
    brute = [(r["n"], r["brute_s"]) for r in rows if r["brute_s"] is not None]
    slope_brute = float(np.polyfit(np.log([b[0] for b in brute]), np.log([b[1] for b in brute]), 1)[0])
    return {"rows": rows, "loglog_slope": {"tree": slope_tree, "brute": slope_brute}}


# ---------------------------------------------------------------------------------------------- update
def bench_update(config: BenchConfig) -> dict:
    import torch

    from llpl.data.features import Samples, samples_from_log
    from llpl.learn.imitation import ILConfig, block_split, mse, train_il
    from llpl.learn.knowledge import initial_memory
    from llpl.learn.lifelong import LifelongConfig, Updater
    from llpl.policy.controller import PolicyController
    from llpl.sim.drivers import record_demonstration
    from llpl.sim.rollout import rollout
    from llpl.track import double_lane_change

    torch.set_num_threads(1)
    vehicle = load_vehicle(config.vehicle)
    demo = samples_from_log(record_demonstration(config.demo_minutes, vehicle, seed=config.seed))
    il_config = ILConfig()
    policy, _ = train_il(demo, il_config, torch.Generator().manual_seed(config.seed))
    # 16 s of driving: the initial policy on the double lane change at 12 m/s
    path = double_lane_change(12.0, vehicle.width)
    driven = rollout(path, vehicle, PolicyController(policy, vehicle))
    data = samples_from_log(driven.log)
    data = data.subset(data.t <= data.t[0] + 16.0)
    memory = initial_memory(demo, min(5_000, len(demo)), np.random.default_rng(config.seed))
    lifelong = LifelongConfig(method="llpl", use_gate=False)  # the default update (rehearsal)
    repeats = min(config.repeats, UPDATE_REPEATS)

    def update(settings, m=memory):  # one whole update from the same state: a fresh Updater each time
        up = Updater(policy.copy(), m, settings, torch.Generator().manual_seed(1), demo=demo)
        return up.update(data)

    # like every figure here, after a warm-up: the first update of a process took 1.05-1.25 s where the
    # same update repeated took 0.73-0.92 s (torch's first calls)
    results = []  # every repeat's (all the same: same state and seed); the IL retraining needs its policy
    fns = {"llpl": (lambda: results.append(update(lifelong)), repeats)}
    # the paper's update, A-GEM (eq. 9-11): the memory only constrains the step
    fns["agem"] = (lambda: update(replace(lifelong, update="agem")), repeats)
    # rehearsal passes over all of M each epoch, so it is timed on a memory four times larger too
    rehearsal = replace(lifelong, update="rehearsal")
    own = {len(memory)} if lifelong.update == "rehearsal" else set()  # the LLPL update's own: timed above
    sizes = sorted({len(memory), min(4 * len(memory), len(demo))} - own)
    for size in sizes:
        m = memory if size == len(memory) else initial_memory(demo, size, np.random.default_rng(config.seed))
        fns[f"rehearsal {size}"] = (lambda m=m: update(rehearsal, m), repeats)
    # both candidates, the gate keeping the better (update "best"; gate on, without its closed-loop drives)
    fns["best"] = (lambda: update(replace(lifelong, update="best", use_gate=True)), repeats)
    timed = _median_times(fns)
    t_llpl, t_agem, t_best = timed["llpl"], timed["agem"], timed["best"]
    t_rehearsal = {len(memory): t_llpl} if lifelong.update == "rehearsal" else {}
    t_rehearsal |= {size: timed[f"rehearsal {size}"] for size in sizes}
    t_rehearsal = dict(sorted(t_rehearsal.items()))
    result = results[-1]
    candidate = result.policy
    # IL retraining on all data, timed until its validation loss reaches the LLPL candidate's loss on the
    # very same validation blocks (the split is reproduced from the same generator seed): one training run,
    # its mean epoch time times the epochs it took (not a median over repeats)
    everything = Samples.concat([demo, Samples(data.s, data.delta, data.t + demo.t[-1] + 1.0, data.meta)])
    _, va = block_split(
        everything.t, il_config.val_fraction, il_config.block, torch.Generator().manual_seed(7)
    )
    z_va = torch.as_tensor(candidate.normaliser(everything.s[va]), dtype=torch.float32)
    target = mse(candidate.net, z_va, torch.as_tensor(everything.delta[va], dtype=torch.float32))
    retrained, stats = train_il(everything, il_config, torch.Generator().manual_seed(7))
    history = stats.get("history") or []
    reached = next((i for i, v in enumerate(history) if v <= target), None)
    per_epoch = stats["seconds"] / max(stats["epochs"], 1)
    t_il = per_epoch * (reached + 1) if reached is not None else stats["seconds"]
    return {
        "incremental_seconds": float(data.t[-1] - data.t[0]),
        "incremental_samples": len(data),
        "update": lifelong.update,
        "llpl_update_s": t_llpl,
        "llpl_kept": result.record.get("kept"),
        "agem_update_s": t_agem,
        "memory_samples": len(memory),
        "rehearsal_update_s": t_rehearsal[len(memory)],
        "rehearsal_update_s_by_memory": t_rehearsal,
        "best_update_s": t_best,
        "il_retrain_s": t_il,  # one run: mean epoch time x epochs to reach the LLPL candidate's loss
        "il_reached_llpl_loss": reached is not None,
        "il_full_training_s": stats["seconds"],
        "validation_mse": {"llpl_candidate": target, "il_best": stats["val_mse"]},
        "ratio_il_over_llpl": t_il / t_llpl,
        "demonstration_samples": len(demo),
        "targets": {"llpl_update_s_max": 1.0, "agem_update_s_max": 1.0, "ratio_il_over_llpl_min": 100.0},
    }


# ------------------------------------------------------------------------------------------- whole job
def bench_whole_job(config: BenchConfig, out: FsPath) -> dict:
    """Wall time of `llpl reproduce --quick` (with `full_job`, of the default too), each into a fresh folder
    under `out` (named in the result), so that its initial policies are trained, not taken from the cache
    of an earlier bench."""
    result = {}
    runs = [("reproduce_quick", ["--quick"])] + ([("reproduce_default", [])] if config.full_job else [])
    out.mkdir(parents=True, exist_ok=True)
    for name, extra in runs:
        folder = FsPath(tempfile.mkdtemp(prefix=f"{name}-", dir=out))
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "llpl.cli", "reproduce", "--out", str(folder), *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        result[name] = {"wall_s": time.perf_counter() - t0, "exit_code": proc.returncode, "out": str(folder)}
        if proc.returncode:
            result[name]["stderr_tail"] = proc.stderr[-2000:]
    return result


PARTS: dict[str, Callable] = {
    "control_step": bench_control_step,
    "plant": bench_plant,
    "knowledge_scaling": bench_knowledge_scaling,
    "update": bench_update,
}


def run_bench(config: BenchConfig, out: FsPath, parts=None, progress=None) -> dict:
    """Run the chosen parts (default: all); returns the results dict (also written to out/bench.json)."""
    import torch

    torch.set_num_threads(1)
    results: dict = {"config": asdict(config)}
    names = list(parts or [*PARTS, "whole_job"])
    for k, name in enumerate(names):
        if progress:
            progress(name, k, len(names))
        if name == "whole_job":
            results[name] = bench_whole_job(config, out)
        else:
            results[name] = PARTS[name](config)
    save_json(results, out / "bench.json")
    return results
