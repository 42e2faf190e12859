"""THE simulation loop. `Simulation.step` is the only place where the plant advances; `rollout` drives a
controller through it, and the Gymnasium environment wraps the same `Simulation`.

One control step (period dt, 10 ms by default):
  controller(obs) -> steering command -> dead time -> [servo + RK4 plant, compiled] -> sensors -> obs
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from llpl.sim.metrics import tracking_metrics
from llpl.sim.sensors import SensorBank, SensorConfig
from llpl.track.path import Path
from llpl.types import Controller, Log, Observation
from llpl.vehicle.actuator import ActuatorConfig, DeadTime, SpeedController, SpeedControllerConfig
from llpl.vehicle.integrate import plant_step, substeps
from llpl.vehicle.models import get_model
from llpl.vehicle.params import Vehicle

TRUTH = ("x", "y", "yaw", "v_x", "v_y", "yaw_rate", "a_x", "a_y", "delta")  # order of models.outputs
LOST = 8.0  # lateral error [m] beyond which the run is abandoned as lost


@dataclass(frozen=True)
class SimConfig:
    model: str = "mb"  # ks | st | std | mb
    dt: float = 0.01  # control period [s]
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    speed_controller: SpeedControllerConfig = field(default_factory=SpeedControllerConfig)
    max_sub_dt: float | None = None  # RK4 step; default: the model's accuracy limit

    def __post_init__(self):
        get_model(self.model)
        if not 0.0 < self.dt <= 0.1:
            raise ValueError(f"control period dt must be in (0, 0.1] s, got {self.dt}")


class Simulation:
    """A vehicle on a path. `reset()` returns the first observation, `step(cmd)` the next.

    With `path=None` the vehicle drives in an open area (the demonstrator's case): path-relative fields of
    the observation are zero, the speed reference comes from `speed_profile(t)`, and the run ends after
    `duration` seconds. `disturbance(t, x, rng) -> x` may perturb the plant state after each step (rough
    terrain); `lost` is the lateral error [m] at which a run is abandoned (None: never).
    """

    def __init__(
        self,
        path: Path | None,
        vehicle: Vehicle,
        config: SimConfig = SimConfig(),
        seed: int = 0,
        s_start: float = 0.0,
        s_end: float | None = None,
        lateral_offset: float = 0.0,
        disturbance: Callable[[float, np.ndarray, np.random.Generator], np.ndarray] | None = None,
        duration: float | None = None,
        speed_profile: Callable[[float], float] | None = None,
        lost: float | None = LOST,
        initial_speed: float | None = None,
    ):
        if path is None and duration is None:
            raise ValueError("open-area driving (path=None) needs a duration")
        if path is None and speed_profile is None:
            raise ValueError("open-area driving (path=None) needs a speed_profile")
        self.path, self.vehicle, self.config = path, vehicle, config
        self.model = get_model(config.model)
        self.seed = seed
        self.s_start = s_start
        length = path.length if path is not None else np.inf
        self.s_end = min(s_end if s_end is not None else length, length) - 0.5
        self.lateral_offset = lateral_offset
        self.disturbance = disturbance
        self.duration = duration
        self.speed_profile = speed_profile
        self.lost_limit = lost
        self.initial_speed = initial_speed
        self._step = plant_step(vehicle.p)
        self._n_sub = substeps(config.dt, config.max_sub_dt or self.model.max_dt)
        self._dead_steps = int(round(config.actuator.dead_time / config.dt))

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> Observation:
        p, path = self.vehicle.p, self.path
        self.rng = np.random.default_rng(self.seed)
        self.t = 0.0
        x0, y0, psi0 = path.pose_at(self.s_start) if path is not None else (0.0, 0.0, 0.0)
        x0 -= self.lateral_offset * np.sin(psi0)
        y0 += self.lateral_offset * np.cos(psi0)
        if self.initial_speed is not None:
            v0 = float(self.initial_speed)
        elif self.speed_profile is not None:
            v0 = float(self.speed_profile(0.0))
        else:
            v0 = float(path.speed[path.index_at(self.s_start)])
        # (x0, y0) is the centre of gravity; the kinematic model's state is the rear axle
        ref = p.b if self.model.name == "ks" else 0.0
        self.x = self.model.initial_state(
            p, x=x0 - ref * np.cos(psi0), y=y0 - ref * np.sin(psi0), yaw=psi0, speed=v0
        )
        self.out = np.zeros(9)
        self._step(self.model.id, self.x.copy(), 0.0, 0.0, 1e-6, 1, 0.1, self.out)  # outputs at t = 0
        self.out[:3] = (x0, y0, psi0)
        self.sensors = SensorBank(self.config.sensors, self.rng)
        self.delay = DeadTime(self._dead_steps)
        self.speed_ctrl = SpeedController(self.config.speed_controller)
        self.hint = -1
        self.done = False
        self.lost = False
        self.diverged = False  # the plant left its domain (non-finite state)
        self._rows: list[tuple] = []
        self._truth: list[np.ndarray] = []
        return self._observe()

    def step(self, command: float) -> Observation:
        if self.done:
            raise RuntimeError("step() called on a finished simulation; call reset()")
        c = self.config
        command = float(command)
        self._record(command)
        applied = self.delay(command)
        accel = self.speed_ctrl(self._obs.v_ref, self._obs.speed, c.dt)
        try:
            x = self._step(self.model.id, self.x, applied, accel, c.dt, self._n_sub, c.actuator.tau, self.out)
        except ZeroDivisionError:  # CommonRoad's tyre slip divides by wheel speeds: a spinning car
            x = np.full_like(self.x, np.nan)
        self.t += c.dt
        if not (np.isfinite(x).all() and np.isfinite(self.out).all()):
            # the vehicle left the model's domain (spun out): the run ends here, as lost; the log keeps
            # everything up to the last valid step
            self.done = self.lost = self.diverged = True
            return self._obs
        if self.disturbance is not None:
            x = self.disturbance(self.t, x, self.rng)
            if not np.isfinite(x).all():
                self.done = self.lost = self.diverged = True
                return self._obs
        self.x = x
        return self._observe()

    # ------------------------------------------------------------------ internals
    def _observe(self) -> Observation:
        o = self.out
        sensors = self.sensors
        sensors.sample(self.t, {"imu": o[5:8], "speed": o[3:4], "steering": o[8:9]}, self.config.dt)
        imu, spd, steer = sensors.latest["imu"], sensors.latest["speed"], sensors.latest["steering"]
        if self.path is not None:
            pr = self.path.project(o[0], o[1], o[2], self.hint)
            self.hint = i = pr.index
            s, e_lat, e_psi, kappa = pr.s, pr.e_lat, pr.e_psi, pr.kappa
            v_ref, section = float(self.path.speed[i]), int(self.path.section[i])
        else:
            i, s, e_lat, e_psi, kappa, v_ref, section = 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0
        if self.speed_profile is not None:
            v_ref = float(self.speed_profile(self.t))
        self.lost = self.lost_limit is not None and abs(e_lat) > self.lost_limit
        timeout = self.duration is not None and self.t >= self.duration - 1e-9
        self.done = s >= self.s_end or self.lost or timeout
        self._obs = Observation(
            self.t, o[0], o[1], o[2], spd[0], imu[0], imu[1], imu[2], steer[0], s, e_lat, e_psi,
            kappa, v_ref, section, i, self.path,
        )  # fmt: skip
        return self._obs

    def _record(self, command: float) -> None:
        ob = self._obs
        self._rows.append((ob.t, command, ob.s, ob.e_lat, ob.e_psi, ob.kappa, ob.v_ref, ob.section))
        self._truth.append(self.out.copy())

    def log(self) -> Log:
        """The log so far: sensor streams at their rates, plus ground truth and control at dt."""
        rows = np.asarray(self._rows, dtype=float).reshape(-1, 8)
        truth = np.asarray(self._truth, dtype=float).reshape(-1, 9)
        cols = ("t", "command", "s", "e_lat", "e_psi", "kappa", "v_ref", "section")
        control = {c: rows[:, i] for i, c in enumerate(cols)}
        control["section"] = control["section"].astype(np.int64)
        streams = self.sensors.streams()
        streams["control"] = control
        streams["truth"] = {"t": control["t"], **{c: truth[:, i] for i, c in enumerate(TRUTH)}}
        meta = {
            "source": "simulation",
            "vehicle": self.vehicle.name,
            "model": self.config.model,
            "dt": self.config.dt,
            "track": self.path.name if self.path is not None else "open-area",
            "sections": list(self.path.sections) if self.path is not None else [],
            "seed": self.seed,
            "wheelbase": self.vehicle.wheelbase,
            "steer_max": self.vehicle.steer_max,
        }
        return Log(streams, meta)


@dataclass
class RolloutResult:
    log: Log
    metrics: dict  # per section and "all"; see llpl.sim.metrics
    completed: bool  # reached the end without getting lost
    wall_time: float  # [s]
    steps: int

    @property
    def real_time_factor(self) -> float:
        sim_time = self.steps * self.log.meta["dt"]
        return sim_time / self.wall_time if self.wall_time > 0 else float("inf")


def rollout(
    path: Path | None,
    vehicle: Vehicle,
    controller: Controller,
    config: SimConfig = SimConfig(),
    *,
    seed: int = 0,
    s_start: float = 0.0,
    s_end: float | None = None,
    lateral_offset: float = 0.0,
    progress: Callable[[float], None] | None = None,
    on_step: Callable[[Observation, float], None] | None = None,
    **options,
) -> RolloutResult:
    """Drive `controller` along `path` from s_start to s_end; returns the log and the metrics.

    `progress(fraction)` is called about every simulated second; `on_step(obs, command)` after every
    control step (the lifelong controller uses it to collect data). Other keyword `options` go to
    `Simulation` (disturbance, duration, speed_profile, lost, initial_speed)."""
    sim = Simulation(path, vehicle, config, seed, s_start, s_end, lateral_offset, **options)
    obs = sim.reset()
    if hasattr(controller, "reset"):
        controller.reset()
    span = max(sim.s_end - s_start, 1e-9) if path is not None else sim.duration
    every = max(1, int(round(1.0 / config.dt)))
    steps = 0
    t0 = time.perf_counter()
    while not sim.done:
        command = controller(obs)
        obs = sim.step(command)
        steps += 1
        if on_step is not None:
            on_step(obs, command)
        if progress is not None and steps % every == 0:
            done = obs.s - s_start if path is not None else obs.t
            progress(min(done / span, 1.0))
    wall = time.perf_counter() - t0
    log = sim.log()
    log.meta["plant_failure"] = sim.diverged  # the plant left its domain (a spinning car)
    metrics = tracking_metrics(log, path, vehicle) if path is not None else {}
    return RolloutResult(log, metrics, not sim.lost, wall, steps)
