"""Manual demonstrations: a person drives the simulated vehicle in an open area (`llpl drive`).

The paper's demonstrations were driven by a person with a Logitech G29 wheel. Here a steering wheel or
gamepad (pygame joystick axis 0, mapped linearly to +-steer_max; left on the wheel is negative on the axis
and positive in our convention) or the keyboard (left/right arrows turn the wheels at a limited rate,
up/down change the cruise speed, Esc or closing the window ends the run) steer the same `Simulation` the
rest of the project uses, and the run is recorded in the same log format.

Input comes from an `InputDevice`: `PygameInput` reads pygame's events and joystick; tests inject a
scripted device. The window (a top view with a trail and a head-up display) is optional and works with
SDL's dummy video driver.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from llpl.sim.rollout import SimConfig, Simulation
from llpl.sim.sensors import SensorConfig
from llpl.types import Log, Observation
from llpl.vehicle.params import Vehicle


@dataclass(frozen=True)
class DriverInput:
    """One poll of the input device."""

    axis: float | None = None  # steering axis in [-1, 1] (wheel/gamepad), None without one
    left: bool = False  # arrow keys held
    right: bool = False
    faster: int = 0  # presses of "up" since the last poll
    slower: int = 0  # presses of "down"
    quit: bool = False


class InputDevice(Protocol):
    name: str

    def poll(self, t: float) -> DriverInput: ...


@dataclass(frozen=True)
class ManualConfig:
    key_rate: float = 0.3  # steering rate while an arrow key is held [rad/s] (front wheels)
    key_return: float = 0.15  # self-centring rate with no key held [rad/s]
    speed_step: float = 1.0  # cruise-speed change per up/down press [m/s]
    initial_speed: float = 5.0  # [m/s]
    max_speed: float = 30.0  # [m/s]
    axis_deadband: float = 0.02  # wheel/gamepad noise around the centre, ignored


def axis_to_steering(axis: float, steer_max: float, deadband: float = 0.0) -> float:
    """Map a joystick axis in [-1, 1] (G29: -1 full left) linearly to a steering angle [rad], left
    positive."""
    a = max(-1.0, min(1.0, float(axis)))
    if abs(a) < deadband:
        return 0.0
    return -a * steer_max


class ManualDriver:
    """A `Controller` that turns device input into a steering command and a cruise speed."""

    def __init__(self, vehicle: Vehicle, device: InputDevice, config: ManualConfig = ManualConfig()):
        self.c = config
        self.device = device
        self.steer_max = vehicle.steer_max
        self.reset()

    def reset(self) -> None:
        self.delta = 0.0  # commanded steering [rad]
        self.cruise = self.c.initial_speed  # [m/s]
        self.quit = False
        self._t = None

    def speed_profile(self, t: float) -> float:
        return self.cruise

    def __call__(self, obs: Observation) -> float:
        c = self.c
        dt = 0.0 if self._t is None else obs.t - self._t
        self._t = obs.t
        inp = self.device.poll(obs.t)
        self.quit = self.quit or inp.quit
        self.cruise = float(np.clip(self.cruise + c.speed_step * (inp.faster - inp.slower), 0.0, c.max_speed))
        if inp.axis is not None:
            self.delta = axis_to_steering(inp.axis, self.steer_max, c.axis_deadband)
        elif inp.left != inp.right:
            self.delta += (c.key_rate if inp.left else -c.key_rate) * dt
        else:  # let go: the wheel self-centres
            step = c.key_return * dt
            self.delta -= max(-step, min(step, self.delta))
        self.delta = max(-self.steer_max, min(self.steer_max, self.delta))
        return self.delta


class PygameInput:
    """Keyboard and the first joystick through pygame (call after pygame.init())."""

    name = "pygame"

    def __init__(self):
        import pygame

        self.pg = pygame
        pygame.joystick.init()
        self.stick = pygame.joystick.Joystick(0) if pygame.joystick.get_count() else None
        if self.stick is not None:
            self.stick.init()
            self.name = f"joystick:{self.stick.get_name()}"
        else:
            self.name = "keyboard"

    def poll(self, t: float) -> DriverInput:
        pg = self.pg
        faster = slower = 0
        quit_ = False
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                quit_ = True
            elif ev.type == pg.KEYDOWN:
                if ev.key == pg.K_ESCAPE:
                    quit_ = True
                elif ev.key == pg.K_UP:
                    faster += 1
                elif ev.key == pg.K_DOWN:
                    slower += 1
        keys = pg.key.get_pressed()
        axis = self.stick.get_axis(0) if self.stick is not None else None
        return DriverInput(axis, bool(keys[pg.K_LEFT]), bool(keys[pg.K_RIGHT]), faster, slower, quit_)


class TopView:
    """A pygame window: the vehicle from above, centred, with its trail and a head-up display."""

    def __init__(self, vehicle: Vehicle, size=(900, 700), scale=6.0):
        import pygame

        self.pg = pygame
        self.screen = pygame.display.set_mode(size)
        pygame.display.set_caption("llpl drive")
        self.font = pygame.font.Font(None, 26)
        self.size, self.scale = size, scale  # [px/m]
        self.length, self.width = vehicle.length, vehicle.width
        self.trail: list[tuple[float, float]] = []

    def draw(self, obs: Observation, driver: ManualDriver) -> None:
        pg, s = self.pg, self.scale
        cx, cy = self.size[0] / 2, self.size[1] / 2

        def px(x, y):  # world [m] -> screen [px], vehicle at the centre, north up
            return cx + (x - obs.x) * s, cy - (y - obs.y) * s

        self.screen.fill((235, 235, 230))
        grid = 10.0  # [m]
        x0, y0 = np.floor(obs.x / grid) * grid, np.floor(obs.y / grid) * grid
        for k in range(-8, 9):
            a, _ = px(x0 + k * grid, 0)
            _, b = px(0, y0 + k * grid)
            pg.draw.line(self.screen, (210, 210, 205), (a, 0), (a, self.size[1]))
            pg.draw.line(self.screen, (210, 210, 205), (0, b), (self.size[0], b))
        self.trail.append((obs.x, obs.y))
        if len(self.trail) > 2:
            pg.draw.lines(self.screen, (90, 120, 200), False, [px(*p) for p in self.trail[-3000:]], 2)
        c, sn = np.cos(obs.yaw), np.sin(obs.yaw)
        corners = [(self.length / 2, self.width / 2), (self.length / 2, -self.width / 2)]
        corners += [(-self.length / 2, -self.width / 2), (-self.length / 2, self.width / 2)]
        pts = [px(obs.x + c * u - sn * v, obs.y + sn * u + c * v) for u, v in corners]
        pg.draw.polygon(self.screen, (200, 60, 50), pts)
        hud = (
            f"t {obs.t:6.1f} s   speed {obs.speed:5.1f} m/s (cruise {driver.cruise:4.1f})   "
            f"steer {np.degrees(obs.steer):+6.1f} deg   a_y {obs.accel_y:+5.2f} m/s^2"
        )
        self.screen.blit(self.font.render(hud, True, (20, 20, 20)), (12, 10))
        help_ = "arrows: steer / cruise speed   wheel: axis 0   Esc: stop and save"
        self.screen.blit(self.font.render(help_, True, (90, 90, 90)), (12, self.size[1] - 30))
        pg.display.flip()


def drive(
    vehicle: Vehicle,
    device: InputDevice | None = None,
    duration: float = 600.0,
    model: str = "mb",
    sensors: SensorConfig = SensorConfig(),
    config: ManualConfig = ManualConfig(),
    seed: int = 0,
    realtime: bool = True,
    display: bool = True,
    fps: float = 30.0,
    on_frame: Callable[[Observation], None] | None = None,
) -> Log:
    """Let a person drive (or a scripted `device`) for up to `duration` seconds; returns the log.

    The loop only calls `Simulation.step`; with `realtime` it sleeps so simulated time keeps pace with
    the wall clock. Ends early when the device asks to quit or on Ctrl-C (the log so far is kept either
    way: `meta["quit_early"]`, `meta["interrupted"]`), or when the plant leaves its model's domain (a
    spinning or rolling car: `meta["plant_failure"]`, as `rollout` records it)."""
    import pygame

    pygame.init()
    try:
        device = device or PygameInput()
        driver = ManualDriver(vehicle, device, config)
        view = TopView(vehicle) if display else None
        sim = Simulation(
            None,
            vehicle,
            SimConfig(model=model, sensors=sensors),
            seed=seed,
            duration=duration,
            speed_profile=driver.speed_profile,
            lost=None,
        )
        obs = sim.reset()
        frame_every = max(1, int(round(1.0 / (fps * sim.config.dt))))
        start = time.perf_counter()
        steps, interrupted = 0, False
        try:
            while not sim.done and not driver.quit:
                obs = sim.step(driver(obs))
                steps += 1
                if steps % frame_every == 0:
                    if view is not None:
                        view.draw(obs, driver)
                    if on_frame is not None:
                        on_frame(obs)
                    if realtime:
                        ahead = obs.t - (time.perf_counter() - start)
                        if ahead > 0:
                            time.sleep(ahead)
        except KeyboardInterrupt:  # Ctrl-C in the terminal: the drive so far is the person's work, kept
            interrupted = True
        log = sim.log()
    finally:
        pygame.quit()
    log.meta.update({"source": "manual", "input": device.name, "quit_early": bool(driver.quit),
                     "interrupted": interrupted, "plant_failure": sim.diverged})  # fmt: skip
    return log
