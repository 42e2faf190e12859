"""Vehicle parameter sets from CommonRoad, as numba-friendly namedtuples.

CommonRoad ships its parameters as nested dataclasses (`vehiclemodels.vehicle_parameters`). numba cannot
take a dataclass, so we convert them into namedtuples of floats with the same field names, which the
package's own dynamics functions accept unchanged (they only use attribute access). The namedtuple
classes are defined at module level so numba's on-disk cache recognises the type across processes.
"""

from __future__ import annotations

import dataclasses
from collections import namedtuple
from dataclasses import dataclass
from functools import cached_property

from vehiclemodels.utils.longitudinal_parameters import LongitudinalParameters
from vehiclemodels.utils.steering_parameters import SteeringParameters
from vehiclemodels.utils.tireParameters import TireParameters
from vehiclemodels.vehicle_parameters import VehicleParameters, setup_vehicle_parameters

# CommonRoad vehicle ids (Althoff & Wuersching, "CommonRoad: Vehicle Models", 2020).
VEHICLES: dict[str, int] = {"ford_escort": 1, "bmw_320i": 2, "vw_vanagon": 3}


def _names(dc: type) -> list[str]:
    return [f.name for f in dataclasses.fields(dc)]


SteeringNT = namedtuple("SteeringNT", _names(SteeringParameters))
LongitudinalNT = namedtuple("LongitudinalNT", _names(LongitudinalParameters))
TireNT = namedtuple("TireNT", _names(TireParameters))
# The trailer block is only used by CommonRoad's truck model, which we do not expose.
ParamsNT = namedtuple("ParamsNT", [n for n in _names(VehicleParameters) if n != "trailer"])
_NESTED = {"steering": SteeringNT, "longitudinal": LongitudinalNT, "tire": TireNT}


def _flat(obj, cls, overrides: dict[str, float]):
    values = {}
    for name in cls._fields:
        value = overrides.get(name, getattr(obj, name))
        values[name] = float("nan") if value is None else float(value)
    return cls(**values)


def to_namedtuple(p: VehicleParameters, overrides: dict[str, float] | None = None) -> ParamsNT:
    """Convert CommonRoad parameters to `ParamsNT`; `overrides` may name nested fields as `tire.p_ky1`."""
    overrides = dict(overrides or {})
    unknown = [k for k in overrides if k.split(".")[0] not in ParamsNT._fields]
    if unknown:
        raise ValueError(f"unknown vehicle parameter(s): {', '.join(sorted(unknown))}")
    top = {k: v for k, v in overrides.items() if "." not in k}
    values = {}
    for name in ParamsNT._fields:
        if name in _NESTED:
            cls = _NESTED[name]
            sub = {k.split(".", 1)[1]: v for k, v in overrides.items() if k.startswith(name + ".")}
            bad = [k for k in sub if k not in cls._fields]
            if bad:
                raise ValueError(f"unknown vehicle parameter(s): {', '.join(name + '.' + b for b in bad)}")
            values[name] = _flat(getattr(p, name), cls, sub)
        else:
            value = top.get(name, getattr(p, name))
            values[name] = float("nan") if value is None else float(value)
    return ParamsNT(**values)


@dataclass(frozen=True)
class Vehicle:
    """A named vehicle: CommonRoad parameters plus the quantities controllers and metrics need."""

    name: str
    p: ParamsNT  # CommonRoad parameters (SI units), as a namedtuple

    @property
    def wheelbase(self) -> float:  # [m]
        return self.p.a + self.p.b

    @property
    def width(self) -> float:  # [m]
        return self.p.w

    @property
    def length(self) -> float:  # [m]
        return self.p.l

    @property
    def steer_max(self) -> float:  # steering angle limit [rad]
        return self.p.steering.max

    @property
    def steer_v_max(self) -> float:  # steering rate limit [rad/s]
        return self.p.steering.v_max

    @cached_property
    def cornering_stiffness(self) -> tuple[float, float]:
        """Axle cornering stiffnesses (C_f, C_r) [N/rad] of the plant's Pacejka tyres at small slip.

        The magic formula's slope at zero slip is K_y = p_ky1 * F_z (CommonRoad simplifies K_y0 so), and the
        sign convention of CommonRoad's tyre gives a negative p_ky1, hence the minus. Each axle carries two
        tyres with the static axle load F_z = m g l_other / l. This is the linear single-track model's
        stiffness used by the MPC baseline (see llpl.baselines.mpc).
        """
        g = 9.81
        l = self.wheelbase
        fz_front = self.p.m * g * self.p.b / l  # static front axle load [N]
        fz_rear = self.p.m * g * self.p.a / l
        k = -self.p.tire.p_ky1
        return k * fz_front, k * fz_rear


def load_vehicle(
    name: str = "bmw_320i", overrides: dict[str, float] | None = None, scale: dict[str, float] | None = None
) -> Vehicle:
    """Load one of CommonRoad's parameter sets by name, optionally changing some parameters: `overrides` sets
    them [SI units], `scale` multiplies them (after the overrides; e.g. {"tire.p_ky1": 0.7}: 30 % less
    cornering stiffness). Both may name nested fields as `tire.p_ky1`."""
    if name not in VEHICLES:
        raise ValueError(f"unknown vehicle {name!r}; choose one of {', '.join(VEHICLES)}")
    p = setup_vehicle_parameters(vehicle_id=VEHICLES[name])
    nt = to_namedtuple(p, overrides)
    if scale:
        to_namedtuple(p, dict.fromkeys(scale, 0.0))  # a clear error for an unknown name
        scaled = {}
        for key, factor in scale.items():
            value = nt
            for part in key.split("."):
                value = getattr(value, part)
            if isinstance(value, tuple):  # a group of parameters (tire, steering), not one
                fields = ", ".join(f"{key}.{f}" for f in value._fields)
                raise ValueError(f"{key} is a group of parameters, not one: scale one of them ({fields})")
            scaled[key] = factor * value
        nt = to_namedtuple(p, {**(overrides or {}), **scaled})
    return Vehicle(name=name, p=nt)
