"""The compiled right-hand sides are CommonRoad's own functions, bit for bit."""

import math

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


def _rough_states(model, p, rng, n=300):
    """States far from equilibrium: every state perturbed, some wheel speeds negative (MB's and STD's
    clipping), steering beyond its limits (the constraints), speeds on both sides of the kinematic switch."""
    out = []
    for k in range(n):
        x = model.initial_state(p, speed=rng.uniform(0.0, 0.2) if k % 5 == 0 else rng.uniform(0.2, 40.0))
        x = x + rng.normal(0, 0.05, size=x.shape) * np.maximum(1.0, np.abs(x))
        x[2] = rng.uniform(-1.5, 1.5) * p.steering.max
        out.append((x, np.array([rng.uniform(-1.5, 1.5) * p.steering.v_max, rng.uniform(-15, 15)])))
    return out


@pytest.mark.parametrize("model", list(MODELS))
def test_compiled_rhs_is_bit_identical_far_from_equilibrium(model, rng):
    """The rewritten, compiled functions (lists as locals or arrays: see llpl.vehicle.models) against the
    package's Python on rough states, exceptions included."""
    m = MODELS[model]
    p_py = setup_vehicle_parameters(vehicle_id=VEHICLES["bmw_320i"])
    p_nt = to_namedtuple(p_py)
    checked = 0
    for x, u in _rough_states(m, p_nt, rng):
        try:  # Python floats: numpy scalars would divide by zero with a warning instead
            ref = np.asarray(m.reference(x.tolist(), u.tolist(), p_py), dtype=float)
        except ZeroDivisionError:  # a wheel at standstill: the compiled code raises the same
            with pytest.raises(ZeroDivisionError):
                rhs(m.id, x.copy(), u, p_nt)
            continue
        xc = x.copy()
        np.testing.assert_array_equal(rhs(m.id, xc, u, p_nt), ref)
        checked += 1
    assert checked > 200


def _toy(x, p):
    """Exercises the rewrite: lists built by literal and append, passed on and returned, beside writes to
    the argument half-way."""
    a = []
    a.append(math.cos(x[0]) + math.cos(x[1]))
    x[1] = 2.0 * p
    a.append(math.cos(x[0]) * math.cos(x[1]))
    for i in range(2, 4):
        x[i] = math.sin(x[4]) + math.sin(x[4])
    b = [a[0], a[1], math.sin(x[3])]
    if x[0] > 0:
        b.append(math.tan(x[4]) + math.tan(x[4]))
    return _toy_sum(b) + math.cos(x[1]), a


def _toy_sum(v):
    return v[0] + 2.0 * v[1] + 3.0 * v[2] + 4.0 * v[len(v) - 1]


def _toy_pair(x):
    """A list of fixed length, only indexed and returned: it becomes two locals and a tuple."""
    r = [math.cos(x[0])]
    r.append(r[0] * 2.0 + math.cos(x[0]))
    r[0] += 1.0
    return r


def test_source_rewrite_keeps_the_semantics():
    from llpl.vehicle.models import _compile, _rewrite

    assert _rewrite(_toy, dict(_toy.__globals__)) is not None  # the rewrite applies
    helper = _compile(_toy_sum, {})
    toy = _compile(_toy, {"_toy_sum": helper})
    for x0 in (np.array([0.3, 0.7, 0.0, 0.0, -1.2]), np.array([-0.3, 1.7, 5.0, 0.0, 0.4])):
        x_py, x_nb = list(x0), x0.copy()
        total_py, a_py = _toy(x_py, 0.8)
        total_nb, a_nb = toy(x_nb, 0.8)
        assert total_nb == total_py and list(a_nb) == a_py and list(x_nb) == x_py
        assert list(_compile(_toy_pair, {})(x0)) == _toy_pair(list(x0))


def test_parameter_overrides_change_only_the_named_field():
    base = load_vehicle("bmw_320i")
    heavy = load_vehicle("bmw_320i", {"m": base.p.m * 1.2, "tire.p_ky1": base.p.tire.p_ky1 * 0.9})
    assert heavy.p.m == pytest.approx(1.2 * base.p.m)
    assert heavy.p.tire.p_ky1 == pytest.approx(0.9 * base.p.tire.p_ky1)
    assert heavy.p.a == base.p.a and heavy.p.tire.p_dy1 == base.p.tire.p_dy1


def test_parameter_scale_multiplies_the_set_s_own_values_after_the_overrides():
    base = load_vehicle("vw_vanagon")
    v = load_vehicle("vw_vanagon", {"m": 2000.0}, {"m": 1.3, "tire.p_ky1": 0.7})
    assert v.p.m == pytest.approx(2600.0) and v.p.tire.p_ky1 == pytest.approx(0.7 * base.p.tire.p_ky1)
    assert v.p.I_z == base.p.I_z and v.name == "vw_vanagon"
    with pytest.raises(ValueError, match="unknown vehicle parameter"):
        load_vehicle("bmw_320i", scale={"tire.grip": 0.7})
    with pytest.raises(ValueError, match=r"tire is a group of parameters, not one: .*tire\.p_ky1"):
        load_vehicle("bmw_320i", scale={"tire": 0.7})  # had been a TypeError from multiplying a namedtuple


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
