"""The synthetic human demonstrator: a driver who cruises in an open area and steers "as varied as
possible" while staying within what a person does (paper sec. II and IV: ten minutes of human driving at
cruise speeds of 5, 10, 15 and 20 m/s).

The policy learns the inverse dynamics (eq. 5-7) from this data, so what matters most is coverage of
(speed x curvature x steering, and how the steering changes within the window dt), not tracking anything.
The driver is imperfect on purpose, in the ways people are:

- intention in lateral acceleration: a manoeuvre picks a target a_y = u * a_comfort(t) with u in [-1, 1],
  so that every speed sees the full range of curvatures a person would drive at that speed;
- manoeuvres: holds, smooth ramps, weaving at 0.2-1.2 Hz, quick corrections, returns to straight;
- a reaction delay (the hands act on what was decided `reaction_delay` ago) and hands that follow with a
  first-order lag and a rate limit (band-limited steering);
- a comfort bound that grows with confidence: a_comfort(t) rises from `a_lat_start` towards `a_lat_final`;
  feeling more lateral acceleration than that, the driver backs off;
- imperfect speed keeping: the cruise speed wanders a few per cent (an Ornstein-Uhlenbeck process), and
  the driver moves between cruise speeds with human accelerations (`speed_schedule`).

Everything random comes from the np.random.Generator passed in: same seed, same demonstration.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from llpl.sim.rollout import SimConfig, rollout
from llpl.sim.sensors import SensorConfig
from llpl.types import Log, Observation
from llpl.vehicle.params import Vehicle

PAPER_SPEEDS = (5.0, 10.0, 15.0, 20.0)  # cruise speeds of the paper's demonstration [m/s]
MODES = ("hold", "ramp", "weave", "correction", "centre")


@dataclass(frozen=True)
class DemonstratorConfig:
    reaction_delay: float = 0.25  # decision to hand movement [s]
    hand_tau: float = 0.12  # first-order lag of the hands on the wheel [s]
    hand_rate: float = 0.35  # fastest steering a driver applies, at the front wheels [rad/s]
    a_lat_start: float = 2.0  # comfort bound on lateral acceleration at the start [m/s^2]
    a_lat_final: float = 5.5  # ... once confident [m/s^2]
    confidence_time: float = 150.0  # time constant of the growth of confidence [s]
    backoff: float = 1.1  # feeling more than backoff * a_comfort, the driver eases off
    min_manoeuvre: float = 0.6  # shortest manoeuvre [s]
    max_manoeuvre: float = 4.0  # longest manoeuvre [s]
    # how often each manoeuvre is chosen, in MODES order (hold, ramp, weave, correction, centre)
    mode_weights: tuple[float, ...] = (0.2, 0.3, 0.25, 0.15, 0.1)
    weave_hz: tuple[float, float] = (0.2, 1.2)  # weaving frequency range [Hz]
    alternate: float = 0.65  # probability that a new turn goes the other way
    rebalance: float = 0.8  # ... the other way than the recent average turn (`balance_time`)
    balance_time: float = 10.0  # memory of the recent average turn [s]

    def __post_init__(self):
        if len(self.mode_weights) != len(MODES) or min(self.mode_weights) < 0 or sum(self.mode_weights) <= 0:
            raise ValueError(f"mode_weights needs {len(MODES)} non-negative weights for {MODES}")
        if not 0 < self.a_lat_start <= self.a_lat_final:
            raise ValueError("need 0 < a_lat_start <= a_lat_final [m/s^2]")
        if not 0 < self.min_manoeuvre <= self.max_manoeuvre:
            raise ValueError("need 0 < min_manoeuvre <= max_manoeuvre [s]")


def comfort_bound(t: float, c: DemonstratorConfig) -> float:
    """a_comfort(t) [m/s^2]: grows from a_lat_start to a_lat_final with time constant confidence_time."""
    return c.a_lat_final - (c.a_lat_final - c.a_lat_start) * math.exp(-t / c.confidence_time)


def steering_for(a_lat: float, speed: float, wheelbase: float, steer_max: float) -> float:
    """Kinematic steering angle [rad] for a lateral acceleration a_lat = v^2 kappa at `speed`: the
    driver's rough mental model (no understeer; the feedback through the felt a_y corrects it)."""
    v = max(speed, 1.0)  # at walking pace, a curvature, not an acceleration, is what a person aims for
    delta = math.atan(wheelbase * a_lat / (v * v))
    return max(-steer_max, min(steer_max, delta))


class HumanDemonstrator:
    """A `Controller` that steers like a person exploring the car (see the module docstring).

    `dt` is the control period it is called at [s]: it sizes the reaction-delay FIFO (in calls) and the
    first call's step; a call at another period raises ValueError."""

    def __init__(
        self,
        vehicle: Vehicle,
        rng: np.random.Generator,
        config: DemonstratorConfig = DemonstratorConfig(),
        dt: float = 0.01,
    ):
        if not 0.0 < dt <= 0.1:
            raise ValueError(f"control period dt must be in (0, 0.1] s, got {dt}")
        self.c = config
        self.dt = dt
        self.rng = rng
        self.wheelbase = vehicle.wheelbase
        self.steer_max = vehicle.steer_max
        self._weights = np.asarray(config.mode_weights, float) / sum(config.mode_weights)
        self.reset()

    def reset(self) -> None:
        self.mode = "hold"
        self.u = 0.0  # current intention, fraction of a_comfort (signed)
        self._u_mean = 0.0  # recent average of u (exponential, balance_time)
        self._start, self._end = 0.0, 0.0  # current manoeuvre [s]
        self._u0 = self._u1 = 0.0  # ramp from, to
        self._amp = self._freq = self._phase = 0.0  # weave
        self._scale = 1.0  # backoff factor after too much lateral acceleration
        self._delay: deque | None = None
        self.delta = 0.0  # hand position [rad]

    # --------------------------------------------------------------------------------- manoeuvres
    def _target_fraction(self) -> float:
        """A new intention u in [-1, 1]: a quarter near straight, the rest spread over the range. People
        alternate turns, so the sign flips more often than not (keeps left and right balanced in every
        stretch of the demonstration, not only on average)."""
        r = self.rng
        mag = r.uniform(0.0, 0.1) if r.random() < 0.25 else r.uniform(0.1, 1.0)
        if abs(self._u_mean) > 0.05:  # been turning one way lately (any speed): turn the other way
            side, p = -math.copysign(1.0, self._u_mean), self.c.rebalance
        else:
            side, p = (-math.copysign(1.0, self.u) if self.u != 0.0 else 1.0), self.c.alternate
        return float(mag * (side if r.random() < p else -side))

    def _next_manoeuvre(self, t: float) -> None:
        r, c = self.rng, self.c
        self.mode = MODES[int(r.choice(len(MODES), p=self._weights))]
        duration = r.uniform(c.min_manoeuvre, c.max_manoeuvre)
        self._start, self._u0 = t, self.u
        if self.mode == "hold":
            self._u1 = self.u
        elif self.mode == "ramp":
            self._u1 = self._target_fraction()
        elif self.mode == "correction":  # a quick change, then holding it
            duration = r.uniform(0.3, 0.8)
            self._u1 = float(np.clip(0.6 * self.u + r.uniform(-0.6, 0.6), -1.0, 1.0))  # mean-reverting
        elif self.mode == "centre":
            self._u1 = 0.0
        else:  # weave around the current intention, whole periods so it ends where it began
            self._freq = r.uniform(*c.weave_hz)
            periods = max(1, int(round(r.uniform(1.0, 4.0))))
            duration = periods / self._freq
            self._amp = r.uniform(0.2, 1.0) * (1.0 - 0.5 * abs(self.u))
            self._phase = 0.0 if r.random() < 0.5 else math.pi
            self._u1 = self.u
        self._end = t + duration

    def _intention(self, t: float) -> float:
        if t >= self._end:
            self._next_manoeuvre(t)
        f = (t - self._start) / max(self._end - self._start, 1e-9)
        if self.mode == "weave":
            u = self._u0 + self._amp * math.sin(2.0 * math.pi * self._freq * (t - self._start) + self._phase)
        elif self.mode == "correction":
            u = self._u1
        else:  # hold, ramp, centre: a smooth (cosine) blend from u0 to u1
            u = self._u0 + (self._u1 - self._u0) * 0.5 * (1.0 - math.cos(math.pi * min(f, 1.0)))
        self.u = max(-1.0, min(1.0, u))
        return self.u

    # --------------------------------------------------------------------------------- the controller
    def __call__(self, obs: Observation) -> float:
        c = self.c
        if self._delay is None:  # first call: size the reaction-delay FIFO from the control period
            dt = self.dt
            self._delay = deque([0.0] * max(1, int(round(c.reaction_delay / dt))))
        else:
            dt = max(obs.t - self._t_prev, 1e-4)
            if abs(dt - self.dt) > 1e-6 * self.dt + 1e-9:
                raise ValueError(
                    f"the demonstrator was built for a control period of {self.dt:g} s (its reaction-delay "
                    f"FIFO counts calls) but is called {dt:g} s apart at t = {obs.t:.3f} s: pass dt"
                )
        self._t_prev = obs.t
        a_comf = comfort_bound(obs.t, c)
        self._u_mean += (self.u - self._u_mean) * min(1.0, dt / c.balance_time)
        # feeling too much lateral acceleration, ease off (and regain the full range slowly)
        if abs(obs.accel_y) > c.backoff * a_comf:
            self._scale = max(0.3, self._scale - 2.0 * dt)
        else:
            self._scale = min(1.0, self._scale + 0.2 * dt)
        decided = steering_for(
            self._intention(obs.t) * a_comf * self._scale, obs.speed, self.wheelbase, self.steer_max
        )
        self._delay.append(decided)
        wanted = self._delay.popleft()  # what was decided reaction_delay ago
        step = (wanted - self.delta) * min(1.0, dt / c.hand_tau)
        limit = c.hand_rate * dt
        self.delta += max(-limit, min(limit, step))
        return self.delta


# ------------------------------------------------------------------------------------------ speed keeping
@dataclass(frozen=True)
class SpeedPlanConfig:
    segments_per_speed: int = 5  # each cruise speed is visited this many times
    duration_spread: float = 0.3  # segment durations vary +- this fraction
    accel: tuple[float, float] = (0.8, 2.0)  # human acceleration between cruise speeds [m/s^2]
    wander: float = 0.03  # std of the relative cruise-speed error (imperfect keeping)
    wander_time: float = 6.0  # time between its random levels [s]


def speed_schedule(
    duration: float,
    speeds: tuple[float, ...],
    rng: np.random.Generator,
    config: SpeedPlanConfig = SpeedPlanConfig(),
    dt: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """A cruise-speed reference v(t) on a grid of dt [s]: the cruise speeds in a shuffled order (each
    visited `segments_per_speed` times, equal time for each), ramps between them, and an OU wander."""
    if not speeds or min(speeds) <= 0:
        raise ValueError(f"cruise speeds must be positive [m/s], got {speeds}")
    c = config
    order: list[float] = []
    for _ in range(c.segments_per_speed):
        block = list(rng.permutation(np.asarray(speeds, float)))
        if order and len(block) > 1 and block[0] == order[-1]:  # no repeat across blocks
            block[0], block[-1] = block[-1], block[0]
        order += block
    lengths = rng.uniform(1 - c.duration_spread, 1 + c.duration_spread, len(order))
    ends = np.cumsum(lengths) / lengths.sum() * duration  # (S,) segment end times [s]
    t = np.arange(0.0, duration + dt, dt)
    cruise = np.asarray(order)[np.minimum(np.searchsorted(ends, t, side="right"), len(order) - 1)]
    # ramps: rate-limit the steps with a per-transition human acceleration
    v = np.empty_like(t)
    v[0] = cruise[0]
    a = rng.uniform(*c.accel)
    for i in range(1, len(t)):
        if cruise[i] != cruise[i - 1]:
            a = rng.uniform(*c.accel)
        v[i] = v[i - 1] + np.clip(cruise[i] - v[i - 1], -a * dt, a * dt)
    # imperfect keeping: v (1 + w), w drifting smoothly between random levels of std `wander` set every
    # `wander_time` seconds (a cosine blend, so the wander adds well under 1 m/s^2 of acceleration)
    knots = np.arange(0.0, duration + c.wander_time, c.wander_time)
    levels = rng.normal(0.0, c.wander, len(knots))
    j = np.minimum((t // c.wander_time).astype(int), len(knots) - 2)
    f = 0.5 * (1.0 - np.cos(np.pi * (t - knots[j]) / c.wander_time))
    w = levels[j] + (levels[j + 1] - levels[j]) * f
    return t, v * (1.0 + w)


def record_demonstration(
    minutes: float = 10.0,
    vehicle: Vehicle | None = None,
    seed: int = 0,
    speeds: tuple[float, ...] = PAPER_SPEEDS,
    model: str = "mb",
    sensors: SensorConfig = SensorConfig(),
    config: DemonstratorConfig = DemonstratorConfig(),
    speed_plan: SpeedPlanConfig = SpeedPlanConfig(),
    progress: Callable[[float], None] | None = None,
) -> Log:
    """Record `minutes` of the synthetic human driving in an open area on `model`; returns the log
    (streams imu, speed, steering at the sensors' rates, plus control and truth)."""
    from llpl.vehicle import load_vehicle

    if not minutes > 0:
        raise ValueError(f"minutes must be positive, got {minutes}")
    vehicle = vehicle or load_vehicle("bmw_320i")
    duration = 60.0 * minutes
    rng_speed, rng_steer = np.random.default_rng(seed).spawn(2)
    tg, vg = speed_schedule(duration, tuple(speeds), rng_speed, speed_plan)
    sim_config = SimConfig(model=model, sensors=sensors)
    driver = HumanDemonstrator(vehicle, rng_steer, config, dt=sim_config.dt)
    result = rollout(
        None,
        vehicle,
        driver,
        sim_config,
        seed=seed,
        duration=duration,
        speed_profile=lambda t: float(np.interp(t, tg, vg)),
        progress=progress,
    )
    log = result.log
    log.meta.update(
        {
            "source": "demonstrator",
            "speeds": list(map(float, speeds)),
            "demonstrator": asdict(config),
            "speed_plan": asdict(speed_plan),
        }
    )
    return log
