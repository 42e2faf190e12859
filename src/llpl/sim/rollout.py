"""THE simulation loop. `Simulation.step` is the only place where the plant advances; `rollout` drives a
controller through it, and the Gymnasium environment wraps the same `Simulation`.

One control step (period dt, 10 ms by default):
  controller(obs) -> steering command -> [dead time -> speed controller -> servo + RK4 plant -> sensors
  -> projection -> checks, one compiled call: llpl.sim.step] -> obs
The Python side of a step is the controller, that call and building the `Observation` (about 2 us);
`disturbance` and `speed_profile` callables add their own cost when given.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from llpl.sim import step as S
from llpl.sim.metrics import tracking_metrics
from llpl.sim.sensors import CHANNELS, SensorConfig, flat_config
from llpl.sim.step import control_step
from llpl.track.path import Path
from llpl.types import Controller, Log, Observation
from llpl.vehicle.actuator import ActuatorConfig, SpeedControllerConfig
from llpl.vehicle.integrate import advance, substeps
from llpl.vehicle.models import get_model
from llpl.vehicle.params import Vehicle

_observation = tuple.__new__  # Observation(*fields) without the keyword-argument handling (0.4 us less)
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
        for name in CHANNELS:  # a stream samples at most once a control step (llpl.sim.sensors.sample)
            rate = getattr(self.sensors, name).rate
            if rate * self.dt > 1.0 + 1e-9:
                raise ValueError(
                    f"sensor {name!r} at {rate:g} Hz is faster than the control rate {1.0 / self.dt:g} Hz "
                    f"(dt = {self.dt:g} s): the simulation samples a stream at most once a control step"
                )


class Simulation:
    """A vehicle on a path. `reset()` returns the first observation, `step(cmd)` the next.

    With `path=None` the vehicle drives in an open area (the demonstrator's case): path-relative fields of
    the observation are zero, the speed reference comes from `speed_profile(t)`, and the run ends after
    `duration` seconds. `disturbance(t, x, rng) -> x` may perturb the plant state after each step (rough
    terrain): the step's outputs, sensors, observation and checks are those of the perturbed state (the
    accelerations keep the plant's mean derivative over the step; the kick itself is not a force the IMU
    integrates). `lost` is the lateral error [m] at which a run is abandoned (None: never). The initial
    speed (`initial_speed`, else `speed_profile(0)`, else the path's reference speed at s_start) must be
    finite and >= 0; so must every steering command (ValueError).

    Each step is one compiled call (`llpl.sim.step`): the state lives in its arrays; `x` (plant state) and
    `out` (outputs, see `models.outputs`) are views into them. The two callables cost a Python call each
    when given (and a disturbance a second compiled call).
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
        top = lost if lost is not None else np.inf
        if not abs(lateral_offset) < top:  # (NaN too): a start beyond it is lost before the first step
            raise ValueError(f"lateral_offset must be finite and within +-{top:g} m (the lost limit), "
                             f"got {lateral_offset}")  # fmt: skip
        self.lateral_offset = lateral_offset
        self.disturbance = disturbance
        self.duration = duration
        self.speed_profile = speed_profile
        self.lost_limit = lost
        self.initial_speed = initial_speed
        self._step = control_step(vehicle.p)
        self._n_sub = substeps(config.dt, config.max_sub_dt or self.model.max_dt)
        self._dead_steps = int(round(config.actuator.dead_time / config.dt))
        if path is not None:
            cols = (path.x, path.y, path.s, path.psi, path.kappa, path.speed, path.section)
            self._path = np.ascontiguousarray(np.vstack(cols), dtype=np.float64)
        else:
            self._path = np.zeros((7, 2))
        self._noisy = bool(flat_config(config.sensors)[2].any())

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> Observation:
        p, path, c = self.vehicle.p, self.path, self.config
        self.rng = np.random.default_rng(self.seed)
        x0, y0, psi0 = path.pose_at(self.s_start) if path is not None else (0.0, 0.0, 0.0)
        x0 -= self.lateral_offset * np.sin(psi0)
        y0 += self.lateral_offset * np.cos(psi0)
        if self.initial_speed is not None:
            v0 = float(self.initial_speed)
        elif self.speed_profile is not None:
            v0 = float(self.speed_profile(0.0))
        else:
            v0 = float(path.speed[path.index_at(self.s_start)])
        if not (np.isfinite(v0) and v0 >= 0.0):
            raise ValueError(f"initial speed must be finite and >= 0 m/s, got {v0}")
        # (x0, y0) is the centre of gravity; the kinematic model's state is the rear axle
        ref = p.b if self.model.name == "ks" else 0.0
        state = self.model.initial_state(
            p, x=x0 - ref * np.cos(psi0), y=y0 - ref * np.sin(psi0), yaw=psi0, speed=v0
        )
        fs, ints = S.layout(len(state), self._dead_steps, 4096 if self._noisy else S.Z_PER_STEP)
        ints[S.MODEL], ints[S.N_SUB] = self.model.id, self._n_sub
        ints[S.HAS_PATH], ints[S.V_EXT] = path is not None, self.speed_profile is not None
        ints[S.DISTURB] = self.disturbance is not None
        sc = c.speed_controller
        fs[: S.PERIOD] = (c.dt, c.actuator.tau, sc.kp, sc.ki, sc.a_max, self.s_end,
                          np.inf if self.duration is None else self.duration,
                          np.inf if self.lost_limit is None else self.lost_limit,
                          path.chord if path is not None else 0.0)  # fmt: skip
        fs[S.PERIOD : S.NOISE + 5] = np.concatenate(flat_config(c.sensors))
        self._fs, self._ints = fs, ints
        self.x = S.block(fs, ints, S.X_AT, len(state))
        self.out = S.block(fs, ints, S.OUT_AT, 9)
        self._z = S.block(fs, ints, S.Z_AT, ints[S.Z_LEN])
        self.x[:] = state
        advance(self.model.id, state.copy(), 0.0, 0.0, p, 1e-6, 1, 0.1, self.out)  # outputs at t = 0
        self.out[:3] = (x0, y0, psi0)
        if self._noisy:
            self._z[:] = self.rng.standard_normal(len(self._z))
        if self.duration is not None:  # the log's first size; doubled when full
            rows = self.duration / c.dt
        else:  # at the reference speed
            rows = (self.s_end - self.s_start) / max(float(np.mean(path.speed)) * c.dt, 1e-3)
        self._log = np.zeros((int(min(max(rows, 0.0), 2.0**16)) + 16, S.N_COLS))
        # diverged: the plant left its domain (non-finite, or beyond 2 g)
        self.done = self.lost = self.diverged = False
        v_ext = float(self.speed_profile(0.0)) if self.speed_profile is not None else 0.0
        return self._finish(S.observe(v_ext, fs, ints, self._path, self._log))

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return float(self._fs[S.T])

    def step(self, command: float) -> Observation:
        if self.done:
            raise RuntimeError("step() called on a finished simulation; call reset()")
        command = float(command)
        if not math.isfinite(command):  # a bug upstream, not a plant failure (policies: the safety filter)
            raise ValueError(f"steering command must be finite, got {command} at t = {self.t:.3f} s")
        v_ext = 0.0
        if self.speed_profile is not None:
            v_ext = float(self.speed_profile(self.t + self.config.dt))
        try:
            r = self._step(command, v_ext, self._fs, self._ints, self._path, self._log)
        except ZeroDivisionError:  # CommonRoad's tyre slip divides by wheel speeds: a spinning car
            self._fs[S.T] += self.config.dt
            r = (S.DONE | S.LOST | S.DIVERGED,)
        if self.disturbance is not None and not r[0]:
            r = self._disturb(v_ext)
        if r[0]:
            return self._finish(r)
        self._obs = obs = _observation(Observation, (*r[1:], self.path))
        return obs

    # ------------------------------------------------------------------ internals
    def _disturb(self, v_ext: float) -> tuple:
        """Perturb the state the step stopped at (the pending block) and finish the step from it: outputs,
        domain check, sensors, projection (llpl.sim.step.control_step)."""
        ints = self._ints
        pending = self._fs[ints[S.PEND_AT] : ints[S.PEND_AT] + ints[S.N_X]]
        pending[:] = self.disturbance(self.t, pending.copy(), self.rng)
        ints[S.RESUME] = 1
        try:
            return self._step(0.0, v_ext, self._fs, ints, self._path, self._log)
        except ZeroDivisionError:  # as in step(); the clock has moved already
            return (S.DONE | S.LOST | S.DIVERGED,)

    def _finish(self, r: tuple) -> Observation:
        """The slow part of a step: end of the run, a full log, used-up normals."""
        status = r[0]
        if status & S.DIVERGED:
            # the vehicle left the model's domain (spun out, rolled over): the run ends here, as lost; the log
            # keeps everything up to the last valid step
            self.done = self.lost = self.diverged = True
            return self._obs
        if status & S.GROW:
            log = np.zeros((2 * len(self._log), S.N_COLS))
            log[: len(self._log)] = self._log
            self._log = log
        if status & S.REFILL and self._noisy:  # keep the unused normals: one stream, drawn in blocks
            z, k = self._z, int(self._ints[S.Z_POS])
            rest = len(z) - k
            z[:rest] = z[k:]
            z[rest:] = self.rng.standard_normal(len(z) - rest)
            self._ints[S.Z_POS] = 0
        self.done, self.lost = bool(status & S.DONE), bool(status & S.LOST)
        self._obs = _observation(Observation, (*r[1:], self.path))
        return self._obs

    def log(self) -> Log:
        """The log so far: sensor streams at their rates, plus ground truth and control at dt."""
        ints, log = self._ints, self._log
        rows = log[: ints[S.N_ROWS]]
        control = {c: rows[:, i].copy() for i, c in enumerate(S.CONTROL)}
        control["section"] = control["section"].astype(np.int64)
        streams = {}
        for k, (name, channels) in enumerate(CHANNELS.items()):
            rec = log[: ints[S.N_REC + k], S.REC_AT[k] : S.REC_AT[k] + 1 + len(channels)]
            streams[name] = {
                "t": rec[:, 0].copy(),
                **{ch: rec[:, 1 + j].copy() for j, ch in enumerate(channels)},
            }
        streams["control"] = control
        truth = rows[:, S.TRUTH_AT : S.TRUTH_AT + 9]
        streams["truth"] = {"t": control["t"], **{c: truth[:, i].copy() for i, c in enumerate(TRUTH)}}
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
    if progress is not None:  # the drive is over (the end reached, lost or out of time): a full bar
        progress(1.0)
    wall = time.perf_counter() - t0
    log = sim.log()
    log.meta["plant_failure"] = sim.diverged  # the plant left its domain (a spinning or rolling car)
    metrics = tracking_metrics(log, path, vehicle) if path is not None else {}
    return RolloutResult(log, metrics, not sim.lost, wall, steps)
