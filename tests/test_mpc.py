import numpy as np
import pytest
import scipy.optimize
from threadpoolctl import threadpool_limits

from llpl.baselines.mpc import (
    MPC,
    MPCConfig,
    curvature_preview,
    discretise,
    error_dynamics,
    prediction_model,
    with_servo,
)
from llpl.sim.rollout import rollout
from llpl.track import curved_road, double_lane_change
from llpl.track.path import Path
from llpl.types import Observation

threadpool_limits(1)  # 2 shared cores: BLAS threads fighting make tiny products 10x slower


def _batch(Ad, Bd, Ed, z0, d, N):
    """Z_{1..N} = Phi z0 + Gamma U + psi, the horizon by repeated substitution (numpy, no solver)."""
    nx = len(z0)
    Phi = np.zeros((N * nx, nx))
    Gamma = np.zeros((N * nx, N))
    psi = np.zeros(N * nx)
    Ak = np.eye(nx)
    for i in range(N):
        Ak = Ad @ Ak
        Phi[i * nx : (i + 1) * nx] = Ak
    for i in range(N):  # z_{i+1} = sum_j A^{i-j} (B u_j + E d_j)
        for j in range(i + 1):
            Aij = np.linalg.matrix_power(Ad, i - j)
            Gamma[i * nx : (i + 1) * nx, j] = Aij @ Bd
            psi[i * nx : (i + 1) * nx] += Aij @ Ed * d[j]
    return Phi, Gamma, psi


def _closed_form(mpc, z0, v, s, kappa):
    """Unconstrained minimiser of sum xi'Q xi + R u^2: U = -(G'QG + R)^-1 G'Q (Phi z0 + psi)."""
    c, N = mpc.c, mpc.c.horizon
    Ad, Bd, Ed = prediction_model(mpc.vehicle, v, c)
    d = v * curvature_preview(kappa, s, v, N, c.ts)
    Phi, G, psi = _batch(Ad, Bd, Ed, z0, d, N)
    q = list(c.q) + ([0.0] if c.servo else [])
    Qb = np.kron(np.eye(N), np.diag(q))
    H = G.T @ Qb @ G + c.r * np.eye(N)
    return -np.linalg.solve(H, G.T @ Qb @ (Phi @ z0 + psi)), (Phi, G, psi, Qb)


def _obs(path: Path, e_lat=0.0, e_psi=0.0, speed=12.0, s=20.0, t=0.0, yaw_rate=None) -> Observation:
    i = path.index_at(s)
    kappa = float(path.kappa[i])
    r = speed * kappa if yaw_rate is None else yaw_rate
    x, y, psi = path.pose_at(s)
    x -= e_lat * np.sin(psi)
    y += e_lat * np.cos(psi)
    return Observation(
        t, x, y, psi + e_psi, speed, r, 0.0, speed * r, 0.0, s, e_lat, e_psi, kappa, speed, 0, i, path
    )


def _circle(radius: float, length: float = 400.0) -> Path:
    th = np.arange(0.0, length / abs(radius), 0.5 / abs(radius))
    sign = np.sign(radius)
    return Path.from_points(abs(radius) * np.sin(th), sign * abs(radius) * (1 - np.cos(th)), speed=12.0)


@pytest.mark.parametrize("servo", [True, False])
def test_qp_solution_equals_unconstrained_closed_form_when_no_bound_is_active(bmw, servo):
    path = double_lane_change(12.0, bmw.width)
    mpc = MPC(bmw, MPCConfig(servo=servo, eps=1e-9, rate_bound=False))
    z0 = np.array([0.05, 0.01, 0.01, -0.005] + ([0.0] if servo else []))
    s = 60.0  # the lane change ahead: curvature preview nonzero
    mpc.solve(z0, 12.0, s, path.kappa)
    U = mpc.last_solution[mpc.qp.iu :]
    U_ref, _ = _closed_form(mpc, z0, 12.0, s, path.kappa)
    assert np.max(np.abs(U_ref)) < 0.5 * bmw.steer_max  # really unconstrained
    np.testing.assert_allclose(U, U_ref, atol=1e-6)


def test_states_in_the_qp_solution_follow_the_discrete_model(bmw):
    path = double_lane_change(12.0, bmw.width)
    mpc = MPC(bmw, MPCConfig(eps=1e-9))
    z0 = np.array([0.3, 0.0, -0.02, 0.0, 0.01])
    mpc.solve(z0, 12.0, 60.0, path.kappa)
    x, nx, N = mpc.last_solution, mpc.nx, mpc.c.horizon
    Z = x[: nx * (N + 1)].reshape(N + 1, nx)
    U = x[mpc.qp.iu :]
    Ad, Bd, Ed = prediction_model(bmw, 12.0, mpc.c)
    d = 12.0 * curvature_preview(path.kappa, 60.0, 12.0, N, mpc.c.ts)
    np.testing.assert_allclose(Z[0], z0, atol=1e-7)
    for i in range(N):
        np.testing.assert_allclose(Z[i + 1], Ad @ Z[i] + Bd * U[i] + Ed * d[i], atol=1e-6)


def test_in_place_update_gives_the_same_solution_as_a_fresh_setup(bmw):
    path = double_lane_change(12.0, bmw.width)
    z0 = np.array([0.2, 0.1, 0.03, 0.0, 0.0])
    used = MPC(bmw, MPCConfig(eps=1e-9))
    used.solve(np.array([-1.0, 0.0, 0.1, 0.0, 0.05]), 25.0, 10.0, path.kappa)  # other speed, other s
    used.solve(z0, 9.0, 55.0, path.kappa)
    fresh = MPC(bmw, MPCConfig(eps=1e-9))
    fresh.solve(z0, 9.0, 55.0, path.kappa)
    np.testing.assert_allclose(used.last_solution, fresh.last_solution, atol=1e-6)


def test_steering_and_rate_bounds_hold_when_active(bmw):
    path = double_lane_change(12.0, bmw.width)
    mpc = MPC(bmw, MPCConfig(eps=1e-7))
    z0 = np.array([3.0, 0.0, 0.0, 0.0, 0.0])  # 3 m to the left: wants a hard right turn
    mpc.solve(z0, 12.0, 0.0, path.kappa)
    x, nx, N = mpc.last_solution, mpc.nx, mpc.c.horizon
    delta = x[: nx * (N + 1)].reshape(N + 1, nx)[:, 4]
    U = x[mpc.qp.iu :]
    step = bmw.steer_v_max * mpc.c.ts
    assert np.all(np.abs(U) <= bmw.steer_max + 1e-6)
    assert np.all(np.abs(np.diff(delta)) <= step + 1e-6)
    assert np.max(np.abs(np.diff(delta))) == pytest.approx(step, abs=1e-5)  # the rate bound is active
    U_free, _ = _closed_form(mpc, z0, 12.0, 0.0, path.kappa)
    assert np.max(np.abs(U - U_free)) > 0.05  # ... and changes the answer
    assert U[0] < 0.0  # right


def test_angle_bound_active_matches_an_independent_box_constrained_solver(bmw):
    path = double_lane_change(12.0, bmw.width)
    mpc = MPC(bmw, MPCConfig(servo=False, rate_bound=False, r=1e-3, eps=1e-9))
    z0 = np.array([-4.0, 0.0, 0.0, 0.0])
    mpc.solve(z0, 12.0, 0.0, path.kappa)
    U = mpc.last_solution[mpc.qp.iu :]
    _, (Phi, G, psi, Qb) = _closed_form(mpc, z0, 12.0, 0.0, path.kappa)
    f = Phi @ z0 + psi

    # the same problem as bounded least squares, solved by BVLS: ||Qb^1/2 (f + G u)||^2 + r ||u||^2
    w = np.sqrt(np.diag(Qb))
    lim = bmw.steer_max
    M = np.vstack([w[:, None] * G, np.sqrt(mpc.c.r) * np.eye(len(U))])
    rhs = np.concatenate([-w * f, np.zeros(len(U))])
    ref = scipy.optimize.lsq_linear(M, rhs, bounds=(-lim, lim), method="bvls", tol=1e-14)
    assert U[0] == pytest.approx(lim, abs=1e-6)  # 4 m to the right: full left lock
    np.testing.assert_allclose(U, ref.x, atol=2e-4)


def test_zero_error_on_a_straight_path_gives_zero_steering(bmw):
    path = Path.from_points(np.linspace(0, 300, 61), np.zeros(61), speed=12.0)
    mpc = MPC(bmw)
    assert mpc(_obs(path)) == pytest.approx(0.0, abs=1e-6)


def test_an_unconverged_qp_uses_its_last_iterate_and_a_failed_one_holds_the_command(bmw):
    path = _circle(60.0)
    mpc = MPC(bmw)
    first = mpc(_obs(path, e_lat=0.3, t=0.0))
    assert mpc.outcomes == {"solved": 1} and np.isfinite(first)
    mpc.qp.solver.update_settings(max_iter=2)  # OSQP stops long before its tolerance
    u = mpc(_obs(path, e_lat=-0.5, t=0.01))
    assert mpc.outcomes == {"solved": 1, "max_iter": 1} and np.isfinite(u) and abs(u) <= bmw.steer_max
    mpc.qp.solve = lambda: (None, "primal infeasible")  # no solution at all: the last command stays
    assert mpc(_obs(path, e_lat=0.8, t=0.02)) == u and mpc.outcomes["primal infeasible"] == 1


def test_a_left_curve_gives_left_steering_and_a_right_curve_the_mirror_image(bmw):
    left, right = _circle(50.0), _circle(-50.0)
    dl = MPC(bmw, MPCConfig(eps=1e-8))(_obs(left, s=100.0))
    dr = MPC(bmw, MPCConfig(eps=1e-8))(_obs(right, s=100.0))
    assert dl > 0.005
    assert dr == pytest.approx(-dl, rel=1e-3)


def test_discretisation_matches_fine_integration_of_the_continuous_model(bmw):
    A, B, E = with_servo(*error_dynamics(bmw, 12.0), tau=0.1)
    Ad, Bd, Ed = discretise(A, B, E, 0.1)
    z = np.array([0.5, -0.1, 0.05, 0.02, 0.01])
    u, d = 0.03, 0.2

    def f(x):
        return A @ x + B * u + E * d

    h, zz = 1e-3, z.copy()
    for _ in range(100):  # classical RK4 at 1 ms
        k1 = f(zz)
        k2 = f(zz + 0.5 * h * k1)
        k3 = f(zz + 0.5 * h * k2)
        k4 = f(zz + h * k3)
        zz = zz + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(Ad @ z + Bd * u + Ed * d, zz, atol=1e-9)


def test_curvature_preview_samples_mid_step_ahead_at_the_current_speed():
    kappa = np.arange(1000) * 1e-4  # kappa(s) = 1e-3 s on a 0.1 m grid
    k = curvature_preview(kappa, s=10.0, v=10.0, horizon=3, ts=0.1)
    np.testing.assert_allclose(k, 1e-3 * np.array([10.5, 11.5, 12.5]), atol=1e-9)


def test_mpc_tracks_the_double_lane_change_at_12_mps_on_the_multibody_plant(bmw):
    path = double_lane_change(12.0, bmw.width)
    result = rollout(path, bmw, MPC(bmw))
    assert result.completed
    assert not result.metrics["dlc"]["left_lane"]
    assert result.metrics["dlc"]["lateral_max_abs"] < 0.1


@pytest.mark.slow
def test_mpc_drives_the_whole_curved_road_inside_the_lane(bmw):
    path = curved_road()
    result = rollout(path, bmw, MPC(bmw))
    assert result.completed
    assert not any(m["left_lane"] for m in result.metrics.values())
