"""Gymnasium environment `llpl/PathTracking-v0`, a thin wrapper around `Simulation`.

Observation (float32, 8): [e_lat [m], e_psi [rad], speed [m/s], yaw_rate [rad/s], accel_y [m/s^2], steer
[rad], kappa now [1/m], kappa at the pose 1 s ahead [1/m]]. Action: normalised steering command in [-1, 1]
(times the vehicle's steering limit). Reward: the paper's eq. (21), `reward`, the function the actor-critic
baseline uses too (`llpl.baselines.actor_critic`): r = -e_lat^2 - e_psi^2 - delta^2 with delta the steering
command sent (the clipped action times the limit, not the wheel angle the servo reached) and the path errors
after the step, as Gymnasium's r(s, a, s') is read (the baseline's transitions take them from the state the
command was chosen in; its next state is 0.1 s later). Terminates when the path ends, the vehicle is lost
(more than 8 m off the path) or the plant leaves its domain; truncates after `max_steps`. Control period
`config.dt` (10 ms by default). Actions beyond [-1, 1] are clipped to it; a non-finite action raises
ValueError and does not advance the simulation (an agent's NaN is a bug to see, not a crash to learn from: no
safety filter stands between an agent and the plant here). The plant, sensors and actuator are `config`
(`model` overrides its model; by default the MB model with noise-free sensors); the start is on the path
unless `options={"lateral_offset": ...}` (within the 8 m of "lost"). `info`: the arc length `s` and
whether the run is `lost` or the plant `diverged`. Observations are clipped to the space's bounds (a spin
can reach the yaw-rate bound). It renders nothing. `reset(seed=...)` seeds the simulation, so episodes
differ only where `config.sensors` has noise or jitter.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from llpl.sim.rollout import SimConfig, Simulation
from llpl.track import load_track
from llpl.vehicle import load_vehicle


def reward(e_lat, e_psi, delta):
    """r = -e_lat^2 - e_psi^2 - delta^2, the paper's eq. (21) [m^2 and rad^2 as numbers], delta the steering
    command [rad]; works on arrays. The one reward of the environment and the actor-critic baseline."""
    return -np.square(e_lat) - np.square(e_psi) - np.square(delta)


class PathTrackingEnv(gym.Env):
    metadata = {"render_modes": []}  # no rendering: `llpl simulate` and `report.figures` draw drives

    def __init__(
        self,
        track: str = "dlc",
        vehicle: str = "bmw_320i",
        speed: float | None = None,
        model: str | None = None,
        max_steps: int = 20_000,
        config: SimConfig | None = None,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise ValueError(
                f"render_mode {render_mode!r}: this environment renders nothing (render_modes [])"
            )
        self.render_mode = None
        self.vehicle = load_vehicle(vehicle)
        self.path = load_track(track, speed, self.vehicle.width)
        config = config if config is not None else SimConfig()
        self.config = replace(config, model=model) if model is not None else config
        self.max_steps = max_steps
        self.limit = self.vehicle.steer_max
        high = np.array([10.0, np.pi, 60.0, 3.0, 30.0, self.limit, 1.0, 1.0], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._sim: Simulation | None = None

    def _vector(self, o) -> np.ndarray:
        k_ahead = self.path.kappa[self.path.index_at(o.s + max(o.speed, 0.0) * 1.0)]
        v = np.array(
            [o.e_lat, o.e_psi, o.speed, o.yaw_rate, o.accel_y, o.steer, o.kappa, k_ahead], dtype=np.float32
        )
        return np.clip(v, self.observation_space.low, self.observation_space.high)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        sim_seed = int(self.np_random.integers(2**31 - 1))
        self._sim = Simulation(
            self.path,
            self.vehicle,
            self.config,
            seed=sim_seed,
            lateral_offset=options.get("lateral_offset", 0.0),
        )
        self._steps = 0
        obs = self._sim.reset()
        return self._vector(obs), {"s": obs.s, "lost": False, "diverged": False}

    def step(self, action):
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64)
        if action.size != 1:
            raise ValueError(
                f"action must hold one value (the action space's shape (1,)), got {action.shape}"
            )
        a = float(action.reshape(-1)[0])
        if not np.isfinite(a):
            raise ValueError(f"action must be finite, got {a} (the simulation did not advance)")
        command = min(max(a, -1.0), 1.0) * self.limit
        obs = self._sim.step(command)
        self._steps += 1
        r = reward(obs.e_lat, obs.e_psi, command)
        terminated = bool(self._sim.done)
        truncated = (not terminated) and self._steps >= self.max_steps
        info = {"s": obs.s, "lost": self._sim.lost, "diverged": self._sim.diverged}
        return self._vector(obs), float(r), terminated, truncated, info


def register() -> None:
    if "llpl/PathTracking-v0" not in gym.registry:
        gym.register(id="llpl/PathTracking-v0", entry_point="llpl.sim.env:PathTrackingEnv")


register()
