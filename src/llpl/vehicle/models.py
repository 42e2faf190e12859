"""CommonRoad's vehicle models, compiled with numba.

We do not rewrite the dynamics: we compile the package's own Python functions. Each function's code object
is rebound to a globals dict whose helpers (steering and acceleration constraints, the Pacejka tyre
formulas, the kinematic centre-of-gravity model) are their compiled versions, then `numba.njit` compiles
it. The result is bit-identical to the Python reference (tests/test_vehicle_models.py checks this), and the
package's Python functions remain the test reference.

States follow CommonRoad's numbering (see `Model.names`); inputs are u = [steering velocity [rad/s],
longitudinal acceleration [m/s^2]].
"""

from __future__ import annotations

import types
from dataclasses import dataclass

import numba
import numpy as np
import vehiclemodels.utils.acceleration_constraints as _acc
import vehiclemodels.utils.steering_constraints as _steer
import vehiclemodels.utils.tire_model as _tire
import vehiclemodels.utils.vehicle_dynamics_ks_cog as _ks_cog
import vehiclemodels.vehicle_dynamics_ks as _ks
import vehiclemodels.vehicle_dynamics_mb as _mb
import vehiclemodels.vehicle_dynamics_st as _st
import vehiclemodels.vehicle_dynamics_std as _std
from vehiclemodels.init_ks import init_ks
from vehiclemodels.init_mb import init_mb
from vehiclemodels.init_st import init_st
from vehiclemodels.init_std import init_std


def _compile(func, helpers: dict):
    """njit `func` with the given globals replaced by compiled helpers (cached on disk)."""
    g = dict(func.__globals__)
    g.update(helpers)
    clone = types.FunctionType(func.__code__, g, func.__name__, func.__defaults__, func.__closure__)
    clone.__module__ = func.__module__
    clone.__qualname__ = func.__qualname__
    return numba.njit(cache=True)(clone)


_sign = numba.njit(cache=True)(_tire.sign)
_tire_jit = types.ModuleType("tire_model_jit")
for _name in ("formula_longitudinal", "formula_lateral", "formula_longitudinal_comb", "formula_lateral_comb"):
    setattr(_tire_jit, _name, _compile(getattr(_tire, _name), {"sign": _sign}))
_constraints = {
    "steering_constraints": numba.njit(cache=True)(_steer.steering_constraints),
    "acceleration_constraints": numba.njit(cache=True)(_acc.acceleration_constraints),
}
_ks_cog_jit = _compile(_ks_cog.vehicle_dynamics_ks_cog, _constraints)
_helpers = {
    **_constraints,
    "vehicle_dynamics_ks_cog": _ks_cog_jit,
    "tireModel": _tire_jit,
    "tire_model": _tire_jit,
}

ks_rhs = _compile(_ks.vehicle_dynamics_ks, _helpers)
st_rhs = _compile(_st.vehicle_dynamics_st, _helpers)
std_rhs = _compile(_std.vehicle_dynamics_std, _helpers)
mb_rhs = _compile(_mb.vehicle_dynamics_mb, _helpers)

KS, ST, STD, MB = 0, 1, 2, 3  # model ids used inside compiled code


@numba.njit(cache=True)
def rhs(model: int, x, u, p):
    """x_dot = f(x, u, p) for the model id; returns a float64 array like x."""
    if model == KS:
        return np.asarray(ks_rhs(x, u, p))
    if model == ST:
        return np.asarray(st_rhs(x, u, p))
    if model == STD:
        return np.asarray(std_rhs(x, u, p))
    return np.asarray(mb_rhs(x, u, p))


@numba.njit(cache=True)
def outputs(model: int, x, xdot, p, out):
    """Write the quantities sensors and metrics need into `out` (9,).

    out = [X, Y, yaw, v_x, v_y, yaw_rate, a_x, a_y, delta]: position of the centre of gravity [m],
    yaw [rad], body-frame velocity [m/s], yaw rate [rad/s], body-frame acceleration [m/s^2] (what an IMU
    at the reference point measures, gravity excluded), front-wheel steering angle [rad].
    """
    out[0] = x[0]
    out[1] = x[1]
    out[2] = x[4]
    out[8] = x[2]
    if model == KS:  # KS's reference point is the rear axle: report the centre of gravity like the others
        out[0] = x[0] + p.b * np.cos(x[4])
        out[1] = x[1] + p.b * np.sin(x[4])
        l_wb = p.a + p.b
        r = x[3] * np.tan(x[2]) / l_wb
        out[3] = x[3]
        out[4] = 0.0
        out[5] = r
        out[6] = xdot[3]
        out[7] = x[3] * r
    elif model == MB:  # states 3 and 10 are body-frame velocities
        out[3] = x[3]
        out[4] = x[10]
        out[5] = x[5]
        out[6] = xdot[3] - x[5] * x[10]
        out[7] = xdot[10] + x[5] * x[3]
    else:  # ST and STD: speed x[3] and slip angle x[6] at the centre of gravity
        v, beta = x[3], x[6]
        out[3] = v * np.cos(beta)
        out[4] = v * np.sin(beta)
        out[5] = x[5]
        # d/dt of body velocity plus the rotating-frame terms
        dvx = xdot[3] * np.cos(beta) - v * np.sin(beta) * xdot[6]
        dvy = xdot[3] * np.sin(beta) + v * np.cos(beta) * xdot[6]
        out[6] = dvx - x[5] * out[4]
        out[7] = dvy + x[5] * out[3]


@dataclass(frozen=True)
class Model:
    """One of CommonRoad's models: its id, state names, the Python reference and its initial state."""

    name: str
    id: int
    names: tuple[str, ...]
    reference: object  # the package's Python right-hand side f(x, u, p) -> list
    max_dt: float  # largest RK4 step that stays accurate [s] (measured: tests/test_integrate.py)

    @property
    def n_states(self) -> int:
        return len(self.names)

    def initial_state(
        self, p, x=0.0, y=0.0, yaw=0.0, speed=0.0, steer=0.0, yaw_rate=0.0, slip=0.0
    ) -> np.ndarray:
        """CommonRoad's own initialisation (init_ks/init_st/init_std/init_mb) from the core states."""
        core = [x, y, steer, speed, yaw, yaw_rate, slip]
        if self.id == KS:
            x0 = init_ks(core)
        elif self.id == ST:
            x0 = init_st(core)
        elif self.id == STD:
            x0 = init_std(core, p)
        else:
            x0 = init_mb(core, p)
        return np.asarray(x0, dtype=np.float64)


_CORE = ("x", "y", "delta", "v", "yaw", "yaw_rate", "slip")
_MB_NAMES = (
    "x", "y", "delta", "v_x", "yaw", "yaw_rate", "roll", "roll_rate", "pitch", "pitch_rate", "v_y", "z",
    "v_z", "roll_f", "roll_rate_f", "v_y_f", "z_f", "v_z_f", "roll_r", "roll_rate_r", "v_y_r", "z_r", "v_z_r",
    "omega_lf", "omega_rf", "omega_lr", "omega_rr", "delta_y_f", "delta_y_r",
)  # fmt: skip
MODELS: dict[str, Model] = {
    "ks": Model("ks", KS, _CORE[:5], _ks.vehicle_dynamics_ks, 0.01),
    "st": Model("st", ST, _CORE, _st.vehicle_dynamics_st, 0.005),
    "std": Model("std", STD, _CORE + ("omega_f", "omega_r"), _std.vehicle_dynamics_std, 0.002),
    "mb": Model("mb", MB, _MB_NAMES, _mb.vehicle_dynamics_mb, 0.005),
}


def get_model(name: str) -> Model:
    if name not in MODELS:
        raise ValueError(f"unknown vehicle model {name!r}; choose one of {', '.join(MODELS)}")
    return MODELS[name]
