"""Gymnasium environment `llpl/PathTracking-v0`, a thin wrapper around `Simulation`.

Observation (float32, 8): [e_lat [m], e_psi [rad], speed [m/s], yaw_rate [rad/s], accel_y [m/s^2],
steer [rad], kappa now [1/m], kappa at the pose 1 s ahead [1/m]]. Action: normalised steering command in
[-1, 1] (times the vehicle's steering limit). Reward, as the paper's actor-critic (eq. 21):
r = -e_lat^2 - e_psi^2 - delta^2. Terminates when the path ends, the vehicle is lost (more than 8 m off
the path) or the plant leaves its domain; truncates after `max_steps`. Control period 10 ms. Actions beyond
[-1, 1] are clipped to it; a non-finite action raises ValueError and does not advance the simulation (an
agent's NaN is a bug to see, not a crash to learn from: no safety filter stands between an agent and the
plant here). The sensors are noise-free and the start is on the path unless `options={"lateral_offset":
...}`: `reset(seed=...)` seeds the simulation, but episodes differ only with noise in `SimConfig`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from llpl.sim.rollout import SimConfig, Simulation
from llpl.track import load_track
from llpl.vehicle import load_vehicle


class PathTrackingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        track: str = "dlc",
        vehicle: str = "bmw_320i",
        speed: float | None = None,
        model: str = "mb",
        max_steps: int = 20_000,
    ):
        self.path = load_track(track, speed)
        self.vehicle = load_vehicle(vehicle)
        self.config = SimConfig(model=model)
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
        return self._vector(obs), {"s": obs.s}

    def step(self, action):
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not np.isfinite(a):
            raise ValueError(f"action must be finite, got {a} (the simulation did not advance)")
        a = min(max(a, -1.0), 1.0)
        obs = self._sim.step(a * self.limit)
        self._steps += 1
        delta = float(self._sim.out[8])
        reward = -(obs.e_lat**2) - obs.e_psi**2 - delta**2
        terminated = bool(self._sim.done)
        truncated = (not terminated) and self._steps >= self.max_steps
        info = {"s": obs.s, "lost": self._sim.lost}
        return self._vector(obs), float(reward), terminated, truncated, info


def register() -> None:
    if "llpl/PathTracking-v0" not in gym.registry:
        gym.register(id="llpl/PathTracking-v0", entry_point="llpl.sim.env:PathTrackingEnv")


register()
