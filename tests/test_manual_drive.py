"""Manual driving, headless (SDL dummy video driver, set in conftest.py) with a scripted input device."""

import numpy as np
import pytest

from llpl.data import check_log
from llpl.sim.manual import DriverInput, ManualConfig, ManualDriver, axis_to_steering, drive


class Scripted:
    """Input as a function of simulated time: a list of (t_from, t_to, DriverInput) segments; presses
    (faster/slower) are delivered once, at the first poll of their segment."""

    name = "scripted"

    def __init__(self, segments):
        self.segments = segments
        self.delivered = set()

    def poll(self, t):
        for k, (t0, t1, inp) in enumerate(self.segments):
            if t0 <= t < t1:
                if k in self.delivered:
                    return DriverInput(inp.axis, inp.left, inp.right, 0, 0, inp.quit)
                self.delivered.add(k)
                return inp
        return DriverInput()


def test_axis_maps_linearly_to_steer_max_left_positive():
    assert axis_to_steering(-1.0, 0.5) == 0.5  # G29 full left
    assert axis_to_steering(0.5, 0.5) == -0.25
    assert axis_to_steering(2.0, 0.5) == -0.5  # clipped
    assert axis_to_steering(0.01, 0.5, deadband=0.02) == 0.0


def test_scripted_keyboard_drive_is_recorded_and_validates(bmw):
    c = ManualConfig(key_rate=0.3, key_return=0.15, initial_speed=5.0, speed_step=1.0)
    script = Scripted(
        [
            (1.0, 2.0, DriverInput(left=True)),  # 1 s of left arrow: +0.3 rad
            (2.0, 4.0, DriverInput()),  # let go: self-centres at 0.15 rad/s, back to 0 at t = 4 s
            (4.0, 4.5, DriverInput(faster=3)),  # cruise 5 -> 8 m/s
            (6.0, 6.5, DriverInput(right=True)),  # 0.5 s of right arrow: -0.15 rad
        ]
    )
    log = drive(bmw, script, duration=12.0, model="ks", config=c, realtime=False, display=True)
    log = check_log(log)
    assert log.meta["source"] == "manual" and log.meta["input"] == "scripted"
    ctl = log["control"]
    t, cmd = ctl["t"], ctl["command"]

    def at(x):
        return cmd[np.argmin(np.abs(t - x))]

    assert at(0.5) == 0.0
    assert at(2.0) == pytest.approx(0.3, abs=0.004)
    assert at(3.0) == pytest.approx(0.15, abs=0.004)
    assert at(5.0) == 0.0
    assert at(6.5) == pytest.approx(-0.15, abs=0.004)
    assert np.abs(np.diff(cmd)).max() <= 0.3 * 0.01 + 1e-12  # the key rate limit
    # the cruise speed followed the presses and the plant followed the speed reference
    assert ctl["v_ref"][t < 4.0].max() == 5.0 and ctl["v_ref"][t > 4.6].min() == 8.0
    assert log["speed"]["speed"][-1] == pytest.approx(8.0, abs=0.3)
    # the steering sensor saw the steering
    assert log["steering"]["angle"].max() > 0.25


def test_scripted_wheel_drive_and_quit_keep_the_log_so_far(bmw):
    script = Scripted([(0.0, 2.0, DriverInput(axis=-0.2)), (2.0, 2.1, DriverInput(axis=-0.2, quit=True))])
    log = drive(bmw, script, duration=60.0, model="ks", realtime=False, display=False)
    log = check_log(log)
    assert log.meta["quit_early"] and log.duration == pytest.approx(2.0, abs=0.05)
    np.testing.assert_allclose(log["control"]["command"][10:], 0.2 * bmw.steer_max)
    # steady state of the servo: the wheels reach the command
    assert log["truth"]["delta"][-1] == pytest.approx(0.2 * bmw.steer_max, abs=0.01)


def test_ctrl_c_ends_the_drive_and_keeps_the_log_so_far(bmw):
    """Ctrl-C in the terminal had thrown the whole drive away (Esc and closing the window kept it)."""

    class CtrlC(Scripted):
        def poll(self, t):
            if t >= 3.0:
                raise KeyboardInterrupt
            return super().poll(t)

    log = drive(bmw, CtrlC([(0.0, 5.0, DriverInput(axis=0.1))]), duration=60.0, model="ks", realtime=False,
                display=False)  # fmt: skip
    assert log.meta["interrupted"] and not log.meta["quit_early"] and not log.meta["plant_failure"]
    assert check_log(log).duration == pytest.approx(3.0, abs=0.05)


def test_manual_driver_self_centres_without_input(bmw):
    class Idle:
        name = "idle"

        def poll(self, t):
            return DriverInput()

    d = ManualDriver(bmw, Idle(), ManualConfig(key_return=0.1))
    d.delta = 0.05
    from llpl.types import Observation

    out = [d(Observation(0.01 * k, *([0.0] * 15), None)) for k in range(100)]
    assert out[-1] == 0.0 and out[20] == pytest.approx(0.05 - 0.1 * 0.2)
