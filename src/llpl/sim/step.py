"""The simulation's control step as one compiled call (used by `llpl.sim.rollout.Simulation`).

One call does, in this order: record the control row (previous observation and the command) and the true
outputs, the dead time (a ring buffer of whole steps), the PI speed controller, the plant (servo + RK4,
`llpl.vehicle.integrate.integrate`), the outputs (`llpl.vehicle.models.outputs`), the domain check, the
sensors at their rates (`llpl.sim.sensors.sample`, consuming standard normals drawn from Python in blocks),
the path projection (incremental, with a hint), the lost/done checks and the next observation's fields.
Python keeps: the controller, this call, building the `Observation`, and the slow paths (a `disturbance`
callable, which splits the step in two calls after the plant, a `speed_profile` callable, growing the log,
refilling the normals).

All state lives in two arrays laid out by the constants below (`layout` builds them): `fs` (float64:
settings, time, the speed controller's integral, sensor clocks and readings, the observation, then the
plant state, outputs, a pending state, the step's mean derivative, the dead-time buffer and the normals)
and `ints` (int64: ids, sizes, offsets, counters), next to the path (a (7, N) array) and the log (one row
per control step: control, truth and each sensor stream's records side by side, each with its own
counter). Four arrays instead of dozens of values keep numba's per-call argument handling to about a
microsecond.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np

from llpl.sim.sensors import sample
from llpl.track.path import _project_pose
from llpl.vehicle.integrate import integrate
from llpl.vehicle.models import A_DOMAIN, outputs
from llpl.vehicle.params import ParamsNT

# ---- fs: float64 ---------------------------------------------------------------------------------
DT, TAU, KP, KI, A_MAX, S_END, DURATION, LOST_LIMIT, CHORD = range(9)  # settings (inf: no limit)
PERIOD, JITTER, NOISY = 9, 12, 15  # per sensor stream (3 each)
BIAS, NOISE = 18, 23  # per channel value (5 each)
T, INTEGRAL = 28, 29  # time [s], speed-controller integral
NEXT_T, LATEST = 30, 33  # next sample time per stream (3), latest readings (5)
OBS = 38  # the observation's 16 numeric fields (t, x, y, yaw, speed, ..., section, index)
N_FS = 54  # then the blocks at the offsets in ints

# ---- ints: int64 ------------------------------------------------------------------------------------
MODEL, N_SUB, N_X, DEAD, HAS_PATH, V_EXT, DISTURB = range(7)  # settings
X_AT, OUT_AT, PEND_AT, FIFO_AT, Z_AT, Z_LEN = range(7, 13)  # blocks of fs
FIFO_POS, HINT, N_ROWS, N_REC, Z_POS = 13, 14, 15, 16, 19  # counters (N_REC: per sensor stream, 3)
XDOT_AT, RESUME = 20, 21  # block of the step's mean derivative; 1: finish the step a disturbance split
N_INTS = 22

# ---- log columns -------------------------------------------------------------------------------------
CONTROL = ("t", "command", "s", "e_lat", "e_psi", "kappa", "v_ref", "section")  # 0-7
TRUTH_AT = 8  # 9 outputs (rollout.TRUTH)
REC_AT = np.array([17, 21, 23])  # imu (stamp + 3), speed (stamp + 1), steering (stamp + 1)
N_COLS = 25

# ---- status bits returned with the observation -----------------------------------------------------------
DONE, LOST, DIVERGED, GROW, REFILL = 1, 2, 4, 8, 16
Z_PER_STEP = 8  # at most 5 channel normals + 3 stamp normals a step

WINDOW = 200  # projection search window [samples] around the hint
_F, _I = numba.float64, numba.int64
_SIGNATURE = (_F, _F, _F[::1], _I[::1], _F[:, ::1], _F[:, ::1])  # step(command, v_ext, fs, ints, path, log)


def layout(n_x: int, dead: int, z_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed fs and ints for a plant of n_x states, `dead` steps of dead time, z_len normals."""
    ints = np.zeros(N_INTS, dtype=np.int64)
    ints[N_X], ints[DEAD], ints[Z_LEN], ints[HINT] = n_x, dead, z_len, -1
    ints[X_AT] = N_FS
    ints[OUT_AT] = ints[X_AT] + n_x
    ints[PEND_AT] = ints[OUT_AT] + 9
    ints[XDOT_AT] = ints[PEND_AT] + n_x
    ints[FIFO_AT] = ints[XDOT_AT] + n_x
    ints[Z_AT] = ints[FIFO_AT] + dead
    return np.zeros(ints[Z_AT] + z_len), ints


def block(fs: np.ndarray, ints: np.ndarray, at: int, size: int) -> np.ndarray:
    """A view of one block of fs (X_AT / N_X, OUT_AT / 9, PEND_AT / N_X, XDOT_AT / N_X, Z_AT / Z_LEN)."""
    return fs[ints[at] : ints[at] + size]


@numba.njit(cache=True)
def before_plant(command, fs, ints, log):
    """Record the control row and the outputs, pass the command through the dead time, run the speed
    controller on the previous observation; returns (applied steering command, acceleration)."""
    row = ints[N_ROWS]
    log[row, 0] = fs[OBS]
    log[row, 1] = command
    for c in range(6):  # s, e_lat, e_psi, kappa, v_ref, section
        log[row, 2 + c] = fs[OBS + 9 + c]
    out = ints[OUT_AT]
    for c in range(9):
        log[row, TRUTH_AT + c] = fs[out + c]
    ints[N_ROWS] = row + 1
    applied = command
    if ints[DEAD] > 0:
        k = ints[FIFO_AT] + ints[FIFO_POS]
        applied = fs[k]
        fs[k] = command
        ints[FIFO_POS] = (ints[FIFO_POS] + 1) % ints[DEAD]
    # PI with anti-windup: integrate only while unsaturated (written as Python's min/max evaluate)
    err = fs[OBS + 13] - fs[OBS + 4]  # v_ref - wheel speed
    a = fs[KP] * err + fs[KI] * fs[INTEGRAL]
    if -fs[A_MAX] < a < fs[A_MAX]:
        fs[INTEGRAL] += err * fs[DT]
    accel = a
    if -fs[A_MAX] > accel:
        accel = -fs[A_MAX]
    if fs[A_MAX] < accel:
        accel = fs[A_MAX]
    return applied, accel


@numba.njit(cache=True)
def observe(v_ext, fs, ints, path, log):
    """Sensors, projection and checks at the current time; returns (status, 16 observation fields).

    `path` rows: x, y, s, psi, kappa, speed, section (a (7, 2) dummy when driving in an open area);
    `v_ext` replaces the path's reference speed when ints[V_EXT] (a speed_profile callable)."""
    t = fs[T]
    o = ints[OUT_AT]
    out = fs[o : o + 9]
    ints[Z_POS] = sample(
        t, fs[DT], out, fs[NEXT_T : NEXT_T + 3], fs[PERIOD : PERIOD + 3], fs[JITTER : JITTER + 3],
        fs[NOISY : NOISY + 3], fs[BIAS : BIAS + 5], fs[NOISE : NOISE + 5], fs[LATEST : LATEST + 5],
        fs[ints[Z_AT] : ints[Z_AT] + ints[Z_LEN]], ints[Z_POS], log, ints[N_REC : N_REC + 3], REC_AT,
    )  # fmt: skip
    i, s, e_lat, e_psi, kappa, v_ref, section = 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0
    if ints[HAS_PATH]:
        hint, window = ints[HINT], WINDOW
        if hint < 0:  # the first projection searches the whole path
            hint, window = path.shape[1] // 2, path.shape[1]
        xs, ys, ss, psis = path[0], path[1], path[2], path[3]
        i, s, e_lat, e_psi, _ = _project_pose(
            xs, ys, ss, psis, out[0], out[1], out[2], hint, window, fs[CHORD]
        )
        ints[HINT] = i
        kappa, v_ref, section = path[4, i], path[5, i], int(path[6, i])
    if ints[V_EXT]:
        v_ref = v_ext
    lost = abs(e_lat) > fs[LOST_LIMIT]
    done = s >= fs[S_END] or lost or t >= fs[DURATION] - 1e-9
    status = (DONE if done else 0) | (LOST if lost else 0)
    if ints[N_ROWS] + 2 >= log.shape[0]:
        status |= GROW
    if ints[Z_POS] + Z_PER_STEP > ints[Z_LEN]:
        status |= REFILL
    r = fs[LATEST : LATEST + 5]  # readings: yaw rate, a_x, a_y (IMU), speed, steering angle
    f = fs[OBS : OBS + 16]
    f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7] = t, out[0], out[1], out[2], r[3], r[0], r[1], r[2]
    f[8], f[9], f[10], f[11], f[12], f[13], f[14], f[15] = r[4], s, e_lat, e_psi, kappa, v_ref, section, i
    return (status, t, out[0], out[1], out[2], r[3], r[0], r[1], r[2], r[4], s, e_lat, e_psi, kappa, v_ref,
            section, i)  # fmt: skip


@lru_cache(maxsize=32)
def control_step(p: ParamsNT):
    """The whole step for one vehicle, its parameters baked in as compile-time constants (see
    integrate.plant_step; cached on disk, keyed by them): step(command, v_ext, fs, ints, path, log) ->
    (status, fields).

    With ints[DISTURB] (a disturbance callable follows in Python) it stops after the plant, leaving the new
    state in the pending block and the step's mean derivative in the XDOT block, and returns the status
    (DIVERGED or 0) with the old fields; Python perturbs the pending state and calls it again with
    ints[RESUME] set (`command` unused), which finishes the step from the perturbed state: outputs, domain
    check, sensors, projection. One path for both: the outputs and the checks always see the state the
    step ends in."""

    @numba.njit(cache=True)
    def step(command, v_ext, fs, ints, path, log):
        n_x = ints[N_X]
        x = fs[ints[X_AT] : ints[X_AT] + n_x]
        if ints[RESUME]:  # the pending block holds the disturbed state, the XDOT block the step's derivative
            ints[RESUME] = 0
            new = fs[ints[PEND_AT] : ints[PEND_AT] + n_x].copy()
            xdot = fs[ints[XDOT_AT] : ints[XDOT_AT] + n_x].copy()
        else:
            applied, accel = before_plant(command, fs, ints, log)
            xdot = np.zeros(n_x)  # plain arrays, as in advance: integrate is compiled (and cached) for those
            new = integrate(
                ints[MODEL], np.ascontiguousarray(x), applied, accel, p, fs[DT], ints[N_SUB], fs[TAU], xdot
            )
            fs[T] += fs[DT]
            if ints[DISTURB]:
                fs[ints[PEND_AT] : ints[PEND_AT] + n_x] = new
                fs[ints[XDOT_AT] : ints[XDOT_AT] + n_x] = xdot
                return previous(fs, 0 if np.isfinite(new).all() else DONE | LOST | DIVERGED)
        out = np.empty(9)
        outputs(ints[MODEL], new, xdot, p, out)
        fs[ints[OUT_AT] : ints[OUT_AT] + 9] = out
        if not (np.isfinite(new).all() and np.isfinite(out).all()) or out[6] ** 2 + out[7] ** 2 > A_DOMAIN**2:
            return previous(fs, DONE | LOST | DIVERGED)  # the plant left its domain: non-finite or beyond 2 g
        x[:] = new
        return observe(v_ext, fs, ints, path, log)

    step.compile(_SIGNATURE)  # now (compiled or loaded from the cache), not inside the first step's timing
    return step


@numba.njit(cache=True)
def previous(fs, status):
    """The status with the last observation's fields (what a step that ends the run returns)."""
    f = fs[OBS : OBS + 16]
    return (status, f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], f[9], f[10], f[11], f[12], f[13],
            int(f[14]), int(f[15]))  # fmt: skip
