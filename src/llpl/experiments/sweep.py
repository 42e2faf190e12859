"""Sweeps on Ray: a grid of methods x seeds x vehicles x tracks, each cell the lifelong loop driving a
track `iterations + 1` times from that seed's initial IL policy. Local by default (`ray.init()` starts a
one-machine cluster), on a cluster with `address` ("ray://host:10001" or "auto"). Ray is the optional extra
`sweep` (`pip install -e '.[sweep]'` in the checkout); it is imported only here, when a sweep runs.

Each cell is a plain function of plain arguments returning a JSON-serialisable row, so the same function
runs in-process (`executor="local"`, no Ray) and on Ray workers.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

from llpl.experiments.common import Progress, Setup, drive_and_update, lifelong_updater, prepare
from llpl.files import to_jsonable

NAME = "sweep"
KEYS = ("lateral_mean_abs", "lateral_rmse", "heading_mean_abs", "steer_rate_rms")


@dataclass(frozen=True)
class SweepConfig:
    setup: Setup = field(default_factory=Setup)  # its vehicle is replaced by each of `vehicles`
    methods: tuple[str, ...] = ("llpl", "lll")
    seeds: tuple[int, ...] = (0, 1, 2)
    vehicles: tuple[str, ...] = ("bmw_320i",)
    tracks: tuple[str, ...] = ("dlc",)  # dlc, curved-road or CSV files
    iterations: int = 2  # updates (revisits) after the first drive (0: the first drive alone)
    speed: float | None = None  # constant speed [m/s] instead of the track's profile
    closed_loop: bool = True  # the gate's closed-loop check (gated methods only)
    # methods whose updates pass the update gate; the paper's baselines have none (`as_in_the_paper`), the
    # rule of every experiment (`llpl.experiments.configs`)
    gated: tuple[str, ...] = ("llpl",)

    def __post_init__(self):
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"iterations must be an integer >= 0, got {self.iterations!r}")
        if not self.seeds:
            raise ValueError("seeds: a sweep needs at least one seed")

    def cells(self) -> list[tuple[str, int, str, str]]:
        return list(itertools.product(self.methods, self.seeds, self.vehicles, self.tracks))


def ray_module():
    """Ray, or a clear error naming the extra to install."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError(
            "llpl sweep needs Ray: pip install -e '.[sweep]' in the checkout (or pip install 'ray[default]')"
        ) from exc
    return ray


def cell(config: dict, method: str, seed: int, vehicle: str, track: str, cache: str | None) -> dict:
    """One grid cell; arguments and result are plain data (they cross process boundaries). A method outside
    `gated` (the paper's baselines, lll and il) runs as the paper's Algorithm 1 (`as_in_the_paper`: A-GEM,
    no gate), as in every experiment of `llpl reproduce`."""
    from llpl.experiments.common import Setup
    from llpl.learn.imitation import ILConfig
    from llpl.learn.lifelong import LifelongConfig, as_in_the_paper
    from llpl.sim.rollout import SimConfig
    from llpl.track import load_track

    t0 = time.perf_counter()
    s = config["setup"]
    setup = Setup(
        **{
            **s,
            "il": ILConfig(**{**s["il"], "hidden": tuple(s["il"]["hidden"])}),
            "vehicle": vehicle,
            "demo_speeds": tuple(s["demo_speeds"]),
            "vehicle_overrides": tuple(tuple(x) for x in s["vehicle_overrides"]),
        }
    )
    veh = setup.load_vehicle()
    path = load_track(track, config["speed"], veh.width)
    sim = SimConfig(model=setup.model)
    prepared = prepare(setup, seed, cache)
    gated = method in config["gated"]
    updater = lifelong_updater(
        prepared, setup, method, None if gated else as_in_the_paper(LifelongConfig()), seed
    )
    drives = []
    for it in range(config["iterations"] + 1):
        d = drive_and_update(updater, path, veh, sim, seed, update=it < config["iterations"],
                             closed_loop=config["closed_loop"] and gated)  # fmt: skip
        m = d.metrics["all"]
        drives.append(
            {
                "completed": d.completed,
                **{k: m[k] for k in KEYS},
                "accepted": (d.update or {}).get("accepted"),
            }
        )
    return {
        "method": method,
        "seed": seed,
        "vehicle": vehicle,
        "track": path.name,
        "track_arg": track,
        "drives": drives,
        "first": drives[0],
        "final": drives[-1],
        "seconds": time.perf_counter() - t0,
    }


def run(
    config: SweepConfig = SweepConfig(),
    cache=None,
    address: str | None = None,
    executor: str = "ray",
    progress: Progress = None,
) -> dict:
    """Run every cell; `executor` "ray" (local cluster, or `address`) or "local" (in this process)."""
    plain = to_jsonable(config)
    cache = str(cache) if cache is not None else None
    cells = config.cells()
    rows = []
    if executor == "local":
        for i, (m, s, v, t) in enumerate(cells):
            rows.append(cell(plain, m, s, v, t, cache))
            if progress:
                progress((i + 1) / len(cells))
    elif executor == "ray":
        ray = ray_module()
        started_here = not ray.is_initialized()
        if started_here:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        try:
            remote = ray.remote(num_cpus=1)(cell)
            pending = [remote.remote(plain, m, s, v, t, cache) for m, s, v, t in cells]
            order = {ref: i for i, ref in enumerate(pending)}
            out: dict[int, dict] = {}
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    out[order[ref]] = ray.get(ref)
                if progress:
                    progress(len(out) / len(cells))
            rows = [out[i] for i in range(len(cells))]
        finally:
            if started_here:
                ray.shutdown()
    else:
        raise ValueError(f"executor must be 'ray' or 'local', got {executor!r}")
    return {"name": NAME, "executor": executor, "address": address, "rows": rows, "seeds": list(config.seeds)}
