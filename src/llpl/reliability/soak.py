"""Soak: the background-updating lifelong controller drives a long simulated session.

The curved road is driven lap after lap (a lap that is lost, |e_lat| > 8 m, or whose plant breaks down ends
early and the next starts at the beginning of the road) with one `LifelongController(background=True)`:
an update every `t_update` seconds of driving runs in its own thread (screening, A-GEM, gate, store commit)
while the control loop goes on. The clock handed to the controller runs on across laps, so its data never
goes backwards.

Figures: control steps; the compute time of every control step (the controller call: features, policy,
safety filter, recorder, and, on the step an update is due, building its data) split into steps while an
update runs and steps while none does, worst and 99.9th percentile against the 10 ms period; updates
started, accepted, rejected and failed; sensor dropouts injected (a NaN yaw rate) and the steps the updates
left out for them; the memory size after every update (bounded?); resident memory (VmRSS from
/proc/self/status) over time.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path as FsPath

import numpy as np

PERIOD = 0.01  # control period [s]


@dataclass(frozen=True)
class SoakConfig:
    sim_seconds: float = 3600.0  # simulated driving [s]
    t_update: float = 100.0  # driving time between updates [s]
    track: str = "curved-road"
    seed: int = 0
    sample_every: float = 10.0  # memory size and RSS sampled this often [s simulated]
    demo_minutes: float = 10.0  # the initial policy's demonstration (cached), the paper's 10 min
    il_epochs: int = 200  # the default imitation schedule (40 epochs drove off the road: 1237 of 1238 laps)
    agem_epochs: int = 30
    # a sensor dropout every this many seconds of driving: the IMU's yaw rate is NaN for one step (0: none).
    # The safety filter must hold the command, the recorder leave the step out, and no update fail on it
    dropout_every: float = 37.0
    # at most this many simulated seconds per wall-clock second (0: as fast as it goes). The simulation runs
    # ~20x faster than real time; unpaced, one update (seconds of wall time) would span minutes of driving
    # and starve the next ones. Paced, the control thread sleeps between steps as a vehicle's would.
    pace: float = 10.0


def rss_kib() -> int:
    """Resident set size of this process [KiB] (Linux /proc)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return -1


def _percentiles(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {"n": 0, "max_ms": None, "p999_ms": None, "p99_ms": None, "median_ms": None, "over_period": 0}
    ms = x * 1e-6
    return {
        "n": int(len(x)),
        "max_ms": float(ms.max()),
        "p999_ms": float(np.percentile(ms, 99.9)),
        "p99_ms": float(np.percentile(ms, 99)),
        "median_ms": float(np.median(ms)),
        "over_period": int((ms > PERIOD * 1e3).sum()),
    }


def initial_policy(config: SoakConfig, cache: FsPath | None):
    """The IL policy of the shared experiment setup (demonstration + eq. 8), cached in `cache`."""
    from llpl.experiments.common import Setup, prepare
    from llpl.learn.imitation import ILConfig

    setup = Setup(demo_minutes=config.demo_minutes, il=ILConfig(max_epochs=config.il_epochs))
    p = prepare(setup, config.seed, cache=cache)
    return setup, p


def run_soak(config: SoakConfig = SoakConfig(), cache: FsPath | None = None, progress=None) -> dict:
    import torch

    from llpl.learn.agem import AgemConfig
    from llpl.learn.lifelong import LifelongConfig, LifelongController, Updater, new_lineage
    from llpl.policy.controller import PolicyController
    from llpl.sim.rollout import SimConfig, Simulation
    from llpl.track import load_track

    torch.set_num_threads(1)
    t_wall = time.perf_counter()
    setup, prep = initial_policy(config, cache)
    vehicle = setup.load_vehicle()
    path = load_track(config.track, None, vehicle.width)
    sim_config = SimConfig(model=setup.model)
    rss0 = rss_kib()
    with tempfile.TemporaryDirectory(prefix="llpl-soak-") as tmp:
        store = new_lineage(prep.policy.copy(), prep.demo, FsPath(tmp) / "store", setup.memory_fraction,
                            np.random.default_rng(config.seed))  # fmt: skip
        from llpl.learn.lifelong import open_lineage

        store.close()
        store, policy = open_lineage(FsPath(tmp) / "store")
        lifelong = LifelongConfig(method="llpl", t_update=config.t_update, update_at_sections=False,
                                  update="agem", agem=AgemConfig(epochs=config.agem_epochs))  # fmt: skip
        updater = Updater(policy, store.memory(), lifelong, torch.Generator().manual_seed(config.seed), store)
        ctrl = LifelongController(PolicyController(policy, vehicle), updater, background=True)
        n_max = int(round(config.sim_seconds / PERIOD))
        busy_ns = np.zeros(n_max, dtype=np.int64)
        busy_flag = np.zeros(n_max, dtype=bool)
        trigger = []  # steps on which an update was started (their data is built on the control thread)
        samples = []  # (t [s], memory size, RSS [KiB], updates finished)
        steps, laps, lost, broken, t_off = 0, 0, 0, 0, 0.0
        every = int(round(config.sample_every / PERIOD))
        dropout, dropouts, held, last = int(round(config.dropout_every / PERIOD)), 0, 0, math.nan
        ctrl.reset()
        # compiled before the vehicle moves, as at a vehicle's start-up: else the first timed step is the
        # one that compiles (3.3 s measured with a cold numba cache)
        ctrl.controller.warm_up(Simulation(path, vehicle, sim_config, config.seed).reset())
        t_start = time.perf_counter()
        while steps < n_max:
            sim = Simulation(path, vehicle, sim_config, config.seed + laps)
            obs = sim.reset()
            ctrl.controller.reset()  # the safety filter starts from this lap's wheel angle
            laps += 1
            t_lap = 0.0
            try:
                while not sim.done and steps < n_max:
                    o = obs._replace(t=obs.t + t_off)
                    dropped = dropout and steps % dropout == dropout - 1
                    if dropped:
                        o = o._replace(yaw_rate=float("nan"))
                    busy = ctrl._busy()
                    n_before = ctrl._thread
                    t0 = time.perf_counter_ns()
                    command = ctrl(o)
                    busy_ns[steps] = time.perf_counter_ns() - t0
                    if dropped:  # the safety filter holds the last command exactly
                        dropouts += 1
                        held += command == last
                    last = command
                    busy_flag[steps] = busy
                    if ctrl._thread is not n_before:
                        trigger.append(steps)
                    t_lap = obs.t
                    obs = sim.step(command)
                    steps += 1
                    if config.pace > 0 and steps % 10 == 0:
                        ahead = steps * PERIOD / config.pace - (time.perf_counter() - t_start)
                        if ahead > 0:
                            time.sleep(ahead)
                    if steps % every == 0:
                        samples.append((steps * PERIOD, len(updater.memory), rss_kib(), len(ctrl.results)))
                        if progress is not None:
                            progress(steps / n_max)
            except (ZeroDivisionError, FloatingPointError):
                broken += 1
            lost += bool(sim.lost)
            t_off += t_lap + PERIOD
        ctrl.join(600)
        store.close()
    dt = busy_ns[:steps]
    flags = busy_flag[:steps]
    is_trigger = np.zeros(steps, dtype=bool)
    is_trigger[trigger] = True
    results = [r.record for r in ctrl.results]
    drive_wall = time.perf_counter() - t_start
    mem_sizes = [s[1] for s in samples]
    rss = [s[2] for s in samples]
    return {
        "config": asdict(config),
        "simulated_seconds": steps * PERIOD,
        "control_steps": int(steps),
        "laps": laps,
        "laps_lost": lost,
        "plant_breakdowns": broken,
        "step_while_updating": _percentiles(dt[flags & ~is_trigger]),
        "step_idle": _percentiles(dt[~flags & ~is_trigger]),
        "step_starting_update": _percentiles(dt[is_trigger]),
        "updates_started": len(trigger),
        "updates_finished": len(results),
        "updates_accepted": sum(1 for r in results if r.get("accepted")),
        "updates_rejected": sum(1 for r in results if not r.get("accepted")),
        "updates_failed": sum(1 for r in results if r.get("rejected_by") == "error"),
        "sensor_dropouts": dropouts,
        "sensor_dropouts_held": held,
        "dropout_steps_left_out": sum(int(r.get("nonfinite", 0)) for r in results),
        "update_seconds_max": max((r.get("seconds", 0.0) for r in results), default=0.0),
        "memory_size_initial": len(prep.memory(setup)),
        "memory_size_max": max(mem_sizes, default=0),
        "memory_size_final": len(updater.memory),
        "memory_size_per_update": [int(r.get("memory_size", 0)) for r in results],
        "rss_kib_start": rss0,
        "rss_kib_after_first_update": next((s[2] for s in samples if s[3] >= 1), rss0),
        "rss_kib_end": rss_kib(),
        "rss_kib_max": max(rss, default=rss0),
        "samples": [{"t": t, "memory_size": m, "rss_kib": r, "updates": u} for t, m, r, u in samples],
        "safety": dict(ctrl.controller.safety.counts),
        "drive_wall_seconds": drive_wall,
        "wall_seconds": time.perf_counter() - t_wall,
    }
