"""The compiled right-hand sides are CommonRoad's own functions, bit for bit."""

import numpy as np
import pytest
from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

from llpl.vehicle import MODELS, VEHICLES, load_vehicle
from llpl.vehicle.models import rhs
from llpl.vehicle.params import to_namedtuple


def _states(model, p, rng, n=25):
    """Random but physical states: speeds 0-30 m/s (incl. the kinematic switch below 0.1 m/s)."""
    out = []
    for k in range(n):
        speed = 0.05 if k == 0 else rng.uniform(1.0, 30.0)
        x = model.initial_state(
            p, x=rng.normal(), y=rng.normal(), yaw=rng.uniform(-3, 3), speed=speed,
            steer=rng.uniform(-0.3, 0.3), yaw_rate=rng.normal(0, 0.3), slip=rng.normal(0, 0.05),
        )  # fmt: skip
        x = x + rng.normal(0, 1e-3, size=x.shape)  # leave the exact equilibrium of init_mb
        out.append((x, np.array([rng.uniform(-0.5, 0.5), rng.uniform(-5, 5)])))
    return out


@pytest.mark.parametrize("vehicle", list(VEHICLES))
@pytest.mark.parametrize("model", list(MODELS))
def test_compiled_rhs_is_bit_identical_to_commonroad_python(model, vehicle, rng):
    m = MODELS[model]
    p_py = setup_vehicle_parameters(vehicle_id=VEHICLES[vehicle])
    p_nt = to_namedtuple(p_py)
    for x, u in _states(m, p_nt, rng):
        ours = rhs(m.id, x.copy(), u, p_nt)
        ref = np.asarray(m.reference(list(x), list(u), p_py), dtype=float)
        np.testing.assert_array_equal(ours, ref)


def test_parameter_overrides_change_only_the_named_field():
    base = load_vehicle("bmw_320i")
    heavy = load_vehicle("bmw_320i", {"m": base.p.m * 1.2, "tire.p_ky1": base.p.tire.p_ky1 * 0.9})
    assert heavy.p.m == pytest.approx(1.2 * base.p.m)
    assert heavy.p.tire.p_ky1 == pytest.approx(0.9 * base.p.tire.p_ky1)
    assert heavy.p.a == base.p.a and heavy.p.tire.p_dy1 == base.p.tire.p_dy1


def test_unknown_vehicle_or_parameter_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown vehicle 'tesla'"):
        load_vehicle("tesla")
    with pytest.raises(ValueError, match="unknown vehicle parameter"):
        load_vehicle("bmw_320i", {"mass": 1.0})


def test_cornering_stiffness_is_the_pacejka_slope_at_zero_slip(bmw):
    """C_axle = -p_ky1 * F_z,axle; check against a finite difference of the package's tyre formula."""
    from vehiclemodels.utils.tire_model import formula_lateral

    p = bmw.p
    c_f, c_r = bmw.cornering_stiffness
    fz_f = p.m * 9.81 * p.b / bmw.wheelbase / 2  # per tyre
    h = 1e-5
    slope = (formula_lateral(h, 0.0, fz_f, p.tire)[0] - formula_lateral(-h, 0.0, fz_f, p.tire)[0]) / (2 * h)
    assert 2 * -slope == pytest.approx(c_f, rel=1e-4)  # the tyre's sign convention: force opposes slip
    assert c_r / c_f == pytest.approx(p.a / p.b, rel=1e-9)
