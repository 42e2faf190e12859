"""Linear MPC on the path-error dynamics of the single-track model (paper eq. 25).

Error state (Rajamani, "Vehicle Dynamics and Control", 2nd ed., sec. 2.5, eq. 2.45)

    xi = [e_y, de_y/dt, e_psi, de_psi/dt]     lateral error [m] (left positive), its rate [m/s],
                                               heading error [rad], its rate [rad/s]

    d(xi)/dt = A(v) xi + B delta + E(v) psi_dot_des,      psi_dot_des = v kappa(s)

with the vehicle's mass m, yaw inertia I_z, axle distances a = l_f and b = l_r (`vehicle.p`) and the AXLE
cornering stiffnesses C_f, C_r (`vehicle.cornering_stiffness`: the slope p_ky1 F_z of the plant's Pacejka
tyre at zero slip, times the static axle load; Rajamani's per-tyre 2 C_alpha is our axle C). The model is
re-linearised at the current speed v each step and discretised with a zero-order hold at `ts` (0.1 s) by the
matrix exponential of the augmented matrix [[A, B, E], [0, 0, 0]].

The plant's steering servo (first-order lag tau, rate limit steer_v_max; `llpl.vehicle.actuator`) is, by
default, a fifth state: delta_dot = (u - delta) / tau, with the command u as the input, and the rate bound
|delta_{i+1} - delta_i| <= steer_v_max ts on the predicted steering angle. Measured on the MB plant
(BMW 320i, DLC at 12 m/s, re-solved every 10 ms control step): lateral RMSE 0.0052 m, max 0.016 m with the
servo state, against 0.0090 m and 0.035 m for the 4-state model with a bound on the command rate; re-solving
only every 0.1 s (holding the command) gave 0.0066 m and 0.026 m, so the default re-solves every call.

Road-curvature feed-forward: the path's kappa at s + v (i + 1/2) ts (the middle of prediction step i, the
second-order choice for a disturbance held over the step) enters as the known disturbance E_d v kappa_i.

Cost (eq. 25): sum_{i=1..N} xi_i' Q xi_i + sum_{i=0..N-1} R u_i^2, with |u_i| <= steer_max.

The QP is in sparse form (states and inputs are variables, the dynamics are equality constraints), set up
once in OSQP and updated in place each step: the dynamics matrix values (Ax), and the initial-state and
disturbance right-hand sides (l, u); warm-started from the previous solution. A solve that runs out of
iterations uses OSQP's last iterate; one with no finite solution holds the last command; `MPC.outcomes`
counts both (seen at 20 m/s on the DLC, once in 784 solves, 0.85 m off the path, before it was lost).
Measured on this machine: sparse ~0.7 ms a solve and correct at moderate tolerances; the condensed form is
faster but ill-conditioned (0.18 rad off at default tolerances with an active bound).

State estimation: e_y, e_psi come from the observation (ground-truth pose, like the paper's MPC); de_psi/dt =
r - v kappa; de_y/dt is the backward difference of e_y between calls (noise-free in simulation, but the mean
rate over the last step, half a step late; the observation carries no lateral velocity), v sin(e_psi) on the
first call; the steering angle is the MPC's own servo model run on its past commands (the 10 Hz steering
sensor is up to 0.1 s stale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from llpl.track.path import DS
from llpl.types import Observation
from llpl.vehicle.params import Vehicle


@dataclass(frozen=True)
class MPCConfig:
    horizon: int = 50  # prediction steps N_p
    ts: float = 0.1  # prediction step [s]
    q: tuple[float, float, float, float] = (1.0, 0.0, 1.0, 0.0)  # diag(Q) on (e_y, de_y, e_psi, de_psi)
    r: float = 1.0  # R on the steering command [1/rad^2]
    servo: bool = True  # model the steering servo as a fifth state (else: bound the command rate)
    servo_tau: float = 0.1  # servo time constant [s] (llpl.vehicle.actuator.ActuatorConfig.tau)
    rate_bound: bool = True  # bound the steering rate by the vehicle's steer_v_max
    solve_period: float = 0.0  # re-solve at most this often [s], holding the command between (0: each call)
    min_speed: float = 1.0  # linearisation speed floor [m/s] (A has 1/v terms)
    eps: float = 1e-5  # OSQP absolute and relative tolerance

    def __post_init__(self):
        if self.horizon < 1 or not self.ts > 0:
            raise ValueError("MPC horizon must be >= 1 step and ts > 0 s")
        if len(self.q) != 4 or min(self.q) < 0 or not self.r > 0:
            raise ValueError("MPC weights: q needs four entries >= 0 and r must be > 0")


# ---------------------------------------------------------------------------------------------------------
# model (pure functions)
def error_dynamics(vehicle: Vehicle, v: float):
    """Continuous (A (4, 4), B (4,), E (4,)) of Rajamani's eq. (2.45) at speed v [m/s]."""
    p = vehicle.p
    m, iz, lf, lr = p.m, p.I_z, p.a, p.b
    cf, cr = vehicle.cornering_stiffness  # axle stiffnesses [N/rad]
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -(cf + cr) / (m * v), (cf + cr) / m, (-cf * lf + cr * lr) / (m * v)],
            [0.0, 0.0, 0.0, 1.0],
            [
                0.0,
                -(cf * lf - cr * lr) / (iz * v),
                (cf * lf - cr * lr) / iz,
                -(cf * lf**2 + cr * lr**2) / (iz * v),
            ],
        ]
    )
    B = np.array([0.0, cf / m, 0.0, cf * lf / iz])
    E = np.array([0.0, -(cf * lf - cr * lr) / (m * v) - v, 0.0, -(cf * lf**2 + cr * lr**2) / (iz * v)])
    return A, B, E


def with_servo(A, B, E, tau: float):
    """Append the servo state delta: delta_dot = (u - delta) / tau; the input becomes the command u."""
    n = A.shape[0]
    As = np.zeros((n + 1, n + 1))
    As[:n, :n] = A
    As[:n, n] = B
    As[n, n] = -1.0 / tau
    Bs = np.zeros(n + 1)
    Bs[n] = 1.0 / tau
    return As, Bs, np.append(E, 0.0)


def discretise(A, B, E, ts: float):
    """Zero-order hold of u and the disturbance over ts [s]: expm of [[A, B, E], [0, 0, 0]] * ts."""
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n], M[:n, n + 1] = A, B, E
    Phi = scipy.linalg.expm(M * ts)
    return Phi[:n, :n], Phi[:n, n], Phi[:n, n + 1]


def prediction_model(vehicle: Vehicle, v: float, config: MPCConfig):
    """Discrete (A_d, B_d, E_d) used by the MPC at speed v (with the servo state if configured)."""
    A, B, E = error_dynamics(vehicle, max(v, config.min_speed))
    if config.servo:
        A, B, E = with_servo(A, B, E, config.servo_tau)
    return discretise(A, B, E, config.ts)


def curvature_preview(kappa: np.ndarray, s: float, v: float, horizon: int, ts: float) -> np.ndarray:
    """kappa at s + v (i + 1/2) ts for i = 0..N-1 (clamped to the path), from a path sampled every DS."""
    s_i = s + max(v, 0.0) * (np.arange(horizon) + 0.5) * ts
    idx = np.clip(np.rint(s_i / DS).astype(int), 0, len(kappa) - 1)
    return kappa[idx]


# ---------------------------------------------------------------------------------------------------------
# the QP
class _SparseQP:
    """min 0.5 x'Px s.t. l <= Ax <= u over x = [z_0 .. z_N, u_0 .. u_{N-1}], built once.

    Rows: [0, nx) z_0 = z_init; then nx N dynamics rows z_{i+1} - A_d z_i - B_d u_i = E_d d_i; then N input
    bounds; then N rate rows (servo: delta_{i+1} - delta_i, else u_i - u_{i-1}; row 0 of the latter is u_0
    alone, bounded around the previous command).
    """

    def __init__(self, nx: int, N: int, Q: np.ndarray, R: float, model, rate_rows: str, eps):
        Ad, Bd = model  # a nominal (A_d, B_d): its nonzeros are the structure, and OSQP's first values
        pattern_A, pattern_B = Ad != 0, Bd != 0
        self.nx, self.N = nx, N
        nz = nx * (N + 1) + N
        self.iu = nx * (N + 1)  # first input variable
        rows, cols, vals = [], [], []
        slots = []  # (coo index) of each dynamics entry, in the order of `dyn_values`

        def add(r, c, v):
            rows.append(r)
            cols.append(c)
            vals.append(v)
            return len(vals) - 1

        for r in range(nx):
            add(r, r, 1.0)
        self.pa = [(r, c) for r in range(nx) for c in range(nx) if pattern_A[r, c]]
        self.pb = [r for r in range(nx) if pattern_B[r]]
        for i in range(N):
            base = nx + i * nx
            for r in range(nx):
                add(base + r, nx * (i + 1) + r, 1.0)
            for r, c in self.pa:
                slots.append(add(base + r, nx * i + c, 0.0))
            for r in self.pb:
                slots.append(add(base + r, self.iu + i, 0.0))
        self.n_eq = nx * (N + 1)
        row = self.n_eq
        for i in range(N):
            add(row + i, self.iu + i, 1.0)
        row += N
        self.rate_rows = rate_rows
        if rate_rows == "servo":  # delta is the last state
            d = nx - 1
            for i in range(N):
                add(row + i, nx * (i + 1) + d, 1.0)
                add(row + i, nx * i + d, -1.0)
            row += N
        elif rate_rows == "command":
            for i in range(N):
                add(row + i, self.iu + i, 1.0)
                if i > 0:
                    add(row + i, self.iu + i - 1, -1.0)
            row += N
        self.m = row
        coo = sp.coo_matrix((np.arange(1, len(vals) + 1, dtype=float), (rows, cols)), shape=(self.m, nz))
        csc = coo.tocsc()
        csc.sort_indices()
        self.order = csc.data.astype(np.int64) - 1  # csc.data[k] is coo entry order[k]
        self.vals = np.asarray(vals)
        self.slots = np.asarray(slots, dtype=np.int64)
        self.vals[self.slots] = np.tile(self.dyn_values(Ad, Bd), N)
        self.A = sp.csc_matrix((self.vals[self.order], csc.indices, csc.indptr), shape=(self.m, nz))
        qdiag = np.concatenate([np.zeros(nx), np.tile(np.diag(Q), N), np.full(N, R)])
        self.P = sp.diags(2.0 * qdiag).tocsc()  # 0.5 x'Px = sum xi'Q xi + R u^2
        self.l = np.zeros(self.m)
        self.u = np.zeros(self.m)
        self.solver = osqp.OSQP()
        self.solver.setup(
            self.P, np.zeros(nz), self.A, self.l, self.u, eps_abs=eps, eps_rel=eps, polishing=False,
            warm_starting=True, verbose=False,
        )  # fmt: skip

    def dyn_values(self, Ad, Bd) -> np.ndarray:
        """Values for the dynamics slots: -A_d[r, c] for the pattern, then -B_d[r]."""
        return np.concatenate([-Ad[tuple(np.array(self.pa).T)], -Bd[self.pb]])

    def update(self, Ad, Bd, Ed, z0, d, u_lo, u_hi, rate_lo, rate_hi):
        """Refresh the dynamics values (Ax), z_init and the disturbances (l = u), and the bounds."""
        vals = self.vals.copy()
        vals[self.slots] = np.tile(self.dyn_values(Ad, Bd), self.N)
        N = self.N
        eq = np.concatenate([z0, np.outer(d, Ed).ravel()])  # (nx (N+1),)
        self.l[: self.n_eq] = self.u[: self.n_eq] = eq
        self.l[self.n_eq : self.n_eq + N], self.u[self.n_eq : self.n_eq + N] = u_lo, u_hi
        if self.rate_rows != "none":
            self.l[self.n_eq + N :], self.u[self.n_eq + N :] = rate_lo, rate_hi
        self.solver.update(Ax=vals[self.order], l=self.l, u=self.u)

    def solve(self) -> tuple[np.ndarray | None, str]:
        """(solution, outcome): "solved"; "max_iter" when OSQP ran out of iterations (its last iterate is
        finite, feasible to the tolerance it reached, and used); or OSQP's status with no solution."""
        res = self.solver.solve(raise_error=False)
        status = res.info.status_val
        if status in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            return res.x, "solved"
        finite = res.x is not None and bool(np.all(np.isfinite(res.x)))
        if status == osqp.SolverStatus.OSQP_MAX_ITER_REACHED and finite:
            return res.x, "max_iter"
        return None, str(res.info.status)


def _nominal_model(vehicle: Vehicle, config: MPCConfig):
    """(A_d, B_d) at 10 m/s with every structural nonzero set: the exact zeros of A_d (e_y's column, the
    servo row) are zero at every speed, so one sparsity pattern serves all speeds."""
    Ad, Bd, _ = prediction_model(vehicle, 10.0, config)
    for v in (2.0, 25.0, 40.0):  # a coincidental zero at one speed is not one at the others
        Ad2, Bd2, _ = prediction_model(vehicle, v, config)
        Ad = np.where((Ad == 0) & (Ad2 != 0), Ad2, Ad)
        Bd = np.where((Bd == 0) & (Bd2 != 0), Bd2, Bd)
    return Ad, Bd


# ---------------------------------------------------------------------------------------------------------
class MPC:
    """The linear MPC baseline as a `Controller`: obs -> steering command [rad]."""

    def __init__(self, vehicle: Vehicle, config: MPCConfig = MPCConfig()):
        self.vehicle, self.c = vehicle, config
        self.limit = vehicle.steer_max
        self.rate = vehicle.steer_v_max  # [rad/s]
        self.nx = 5 if config.servo else 4
        Q = np.diag(list(config.q) + ([0.0] if config.servo else []))
        rows = "none" if not config.rate_bound else ("servo" if config.servo else "command")
        self.qp = _SparseQP(
            self.nx, config.horizon, Q, config.r, _nominal_model(vehicle, config), rows, config.eps
        )
        # QP outcomes (`_SparseQP.solve`): solved, max_iter, or the status of a solve with no solution
        self.outcomes: dict[str, int] = {}
        self.reset()

    def reset(self) -> None:
        self._t = None  # time of the previous call [s]
        self._e_lat = 0.0
        self._cmd = 0.0  # last command [rad]
        self._delta = 0.0  # servo model's steering angle [rad]
        self._t_solve = -math.inf
        self.last_solution: np.ndarray | None = None

    def state(self, obs: Observation) -> np.ndarray:
        """The error state xi (plus the modelled steering angle with the servo) from an observation."""
        v = max(obs.speed, 0.0)
        if self._t is None or obs.t <= self._t:
            de_y = v * math.sin(obs.e_psi)
        else:
            de_y = (obs.e_lat - self._e_lat) / (obs.t - self._t)
        de_psi = obs.yaw_rate - v * obs.kappa
        xi = [obs.e_lat, de_y, obs.e_psi, de_psi]
        return np.array(xi + [self._delta] if self.c.servo else xi)

    def _advance_servo(self, t: float) -> None:
        """Run the servo model from the previous call to t with the command held: one explicit Euler step of
        the first-order lag (rate (command - angle) / max(servo_tau, h), within the rate limit) over the
        whole interval h, where the plant's servo takes the exact exponential step at every RK4 sub-step
        (`llpl.vehicle.integrate.servo_rate`): at h = 10 ms and servo_tau = 0.1 s this step closes 10 % of
        the gap to the command, the plant's 9.5 %."""
        if self._t is None:
            self._delta = 0.0
            return
        h = t - self._t
        if h > 0:
            rate = (self._cmd - self._delta) / max(self.c.servo_tau, h)
            self._delta += min(max(rate, -self.rate), self.rate) * h

    def __call__(self, obs: Observation) -> float:
        if obs.path is None:
            raise ValueError("the MPC needs a reference path (obs.path is None)")
        self._advance_servo(obs.t)
        z0 = self.state(obs)
        dt_call = obs.t - self._t_solve if math.isfinite(self._t_solve) else None
        self._t, self._e_lat = obs.t, obs.e_lat
        if obs.t - self._t_solve < self.c.solve_period - 1e-9:
            return self._cmd
        self._t_solve = obs.t
        self._cmd = self.solve(z0, obs.speed, obs.s, obs.path.kappa, dt_call)
        return self._cmd

    def commanded(self, u: float) -> None:
        """The command the actuator got this step, when someone else decided it (the MPC as a policy's
        fallback, `llpl.policy.controller` step 4): the servo model and the rate bound go on from it."""
        self._cmd = float(u)

    def solve(self, z0: np.ndarray, v: float, s: float, kappa: np.ndarray, dt_call: float | None = None):
        """Solve the QP from state z0 at speed v [m/s] and arc length s [m]; returns u_0 [rad]."""
        c, N = self.c, self.c.horizon
        Ad, Bd, Ed = prediction_model(self.vehicle, v, c)
        d = max(v, c.min_speed) * curvature_preview(kappa, s, v, N, c.ts)  # psi_dot_des [rad/s]
        u_lo, u_hi = np.full(N, -self.limit), np.full(N, self.limit)
        dr = self.rate * c.ts
        rate_lo, rate_hi = np.full(N, -dr), np.full(N, dr)
        if c.rate_bound and not c.servo:  # row 0: u_0 within reach of the last command
            step = self.rate * (dt_call if dt_call is not None else c.ts)
            rate_lo[0], rate_hi[0] = self._cmd - step, self._cmd + step
        self.qp.update(Ad, Bd, Ed, z0, d, u_lo, u_hi, rate_lo, rate_hi)
        x, outcome = self.qp.solve()
        self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
        if x is None:  # no solution this step (infeasible, non-finite): hold the last command
            return self._cmd
        self.last_solution = x
        u0 = float(x[self.qp.iu])
        return min(max(u0, -self.limit), self.limit)
