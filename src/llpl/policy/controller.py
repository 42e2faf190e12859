"""The policy as a `Controller` for the one rollout loop: reference path -> target -> policy -> safety.

Per control step:
1. s = `path_target`(...): speed and yaw rate now, and the reference pose `window` seconds ahead at the
   current speed seen from the rear axle, in the frame of its course (heading minus the slip angle that
   `course_slip` measures between this step's pose and the last; `llpl.data.features` says why). This is
   `llpl.data.features`' own code, the one that made the training samples from logs, so training and
   driving cannot drift apart. The slip comes from two poses 10 ms apart, so it needs a localisation that
   is precise from one step to the next (the simulation's, an INS); with raw GNSS fixes, turn it off
   (`TargetConfig(course_frame=False)`) or give the controller a filtered pose. `TargetConfig.slip_filter`
   low-passes the measured slip (first order, its time constant; off by default). On the MB plant the raw
   slip carries a 2.1 Hz oscillation of about 1 mrad (the real rear-axle slip: it matches the plant's own
   to a correlation of 0.98) that the course frame feeds back into the steering (2.5 mrad RMS of command
   in 1.7-2.6 Hz on the DLC at 12 m/s, 0.25 on ST; 2.7 mrad on a gentle sine road, 3 m amplitude and 377 m
   wavelength, at 12 m/s, where ST has none). Measured with 0.1 s (hand-run; initial policies, seeds 0-4, mean
   |e_y| over the DLC's manoeuvre at 12 m/s / the whole curved road, MB): -10.5 / -11.3 % from the paper's
   demonstration, -7.6 / -11.4 % from the 15/20 m/s one, and on the ST and STD plants (seeds 0-2) -8.6 /
   -13.9 % and -7.6 / -13.2 %, so not only the oscillation; 0.05 s about half of that, 0.15 s better on the
   road and worse on the DLC. Against it (`llpl reproduce --only robustness --seeds 5`, side by side): no
   drive failed, but the DLC on the 0.2 s servo came out +6.8 % (max +28 %), the 20 m/s straight's overshoot
   from 1 m off 0.043 -> 0.077 m, and the sine road's mean |e_y| +27 % (0.95 -> 1.21 mm); and the lifelong
   lineage from the 15/20 m/s demonstration ended its two revisits at 0.0165 m with it, 0.0154 m without
   (docs/results.md, "The slip filter"). Not the default.
1b. The amended target (paper Fig. 2; `llpl.data.features.arc_target`, on by default): the pose `window`
   ahead along the arc that rejoins the path at `lookahead` (0.3 s by default, see 1c) ahead, but at least
   `min_lookahead` (7 m) ahead once the vehicle is `FULL_OFFSET` (0.25 m) or more off the path (in
   proportion below that), instead of the path's own pose `window` ahead. The minimum matters off the path
   up to about 20 m/s: from 1 m beside a straight at 5 and 7.5 m/s, 0.3 s alone (1.5 and 2.25 m)
   oscillated across the path and lost it in 2 and 2 of 5 seeds. A minimum that always applies kept all
   seeds, but cut the corners of curvy paths at low speed (the field-log path +73 % for the IL policy, S7
   of the curved road +10 %); one that applies only when the request is beyond the training range lost 1
   and 1 seeds; in proportion to the offset, in full from 0.5 m, none, but one seed still swayed 1.5 m at
   7.5 m/s; from 0.25 m none did, and on the path nothing changes (field logs, curved road and DLC as with
   0.3 s alone). 3.5 m (the design before) is still shorter than 0.3 s at 12 m/s, and there the policies
   overshot by 0.45-0.6 m from 1 m off; with the monotone prior (`llpl.learn.imitation`), which steers such
   a request harder, one of 5 paper seeds swayed off the straight and lost the DLC from 0.8 m off. 7 m:
   overshoot 0.01-0.05 m at 5-20 m/s, settled within 0.1 m in 11-20 m, no drive of the robustness matrix
   lost (`llpl reproduce --only robustness --seeds 5`, paper's demonstration; 10 m settled in 15-24 m).
   The plain target asks the vehicle to be back on the path within the window: a lateral gain of ~2 L /
   (v dt)^2, three times Stanley's, and a (d_lat, d_yaw) pair no vehicle can make (a lateral offset with no
   heading change), far from every demonstrated transition. Measured (human demonstrator, dt = 0.3 s, MB
   plant, IL seeds 0/2; mean |e_y| on the DLC at 12 m/s, S1, S4, S7): plain target lost the path;
   lateral-error fading over T_c = 2 s gave 0.047/0.148/0.178/0.175 m (seed 0) and 0.047/0.152/0.086/0.163
   m (seed 2); the arc with a 0.5 s look-ahead 0.030/0.044/0.043/0.048 m and 0.038/0.045/0.032/0.039 m (a
   0.7 s look-ahead: smoother, 20-50 % larger errors). An IL seed that drives badly (seed 1 of that run)
   stays bad under every target.
1c. Delay compensation (on by default, `predict` = 0.2 s): the target is formed from where the rear axle
   will be `predict` seconds from now at its current speed, course and yaw rate (`predicted_pose`), not
   from where it is. A command acts through the servo's lag (0.1 s), so pure pursuit from the current pose
   reacts late and needs a long look-ahead to stay stable, and a long look-ahead cuts the corners. With
   the prediction a shorter look-ahead stays stable.
   Measured (paper's demonstration, IL seeds 0-4, MB plant; median mean |e_y| in the DLC's lane-change
   part at 12 m/s / over the whole curved road; MPC: 0.005 / 0.005 m):
   - heading frame, look-ahead 0.5 s, no prediction (the design before): 0.040 / 0.039 m;
   - course frame, 0.5 s, no prediction: one seed lost the DLC / 0.0067 m;
   - course frame, predict 0.2 s, look-ahead 0.25 s: 0.0155 / 0.0046 m; 0.3 s (the defaults): 0.022 /
     0.0053 m, every seed;
   - course frame, predict 0.1 s, 0.25-0.3 s: 0.006-0.01 m for four seeds, the fifth lost the DLC;
   - course frame, 0.3 s without prediction: every seed lost the road.
   Against a plant the policy was not trained on (a 50 ms dead time; a 0.2 s servo), the defaults kept 4
   and 4 of the 5 seeds on the DLC, look-ahead 0.25 s only 2 and 4, the design before 4 and 2.
   Field-grade sensor noise changed none of these. (With the monotone prior and the 7 m minimum of 1b,
   5 and 5: `llpl reproduce --only robustness --seeds 5`, which drives exactly these two plants.)
   Also tried, a feed-forward target: the path's mean curvature over the window plus pure pursuit on the
   lateral and heading error alone (so a long, robust look-ahead need not cut corners). With predict
   0.2 s and look-ahead 0.3 / 0.5 / 0.8 s it drove the DLC at 0.028 / 0.054 / 0.084 m, worse than the arc;
   with 0.5 s and predict 0.1 / 0.05 s at 0.022 / 0.014 m median, but seeds spread to 0.033 m, and with
   0.3 s and 0.1 s one seed lost the DLC. Not taken. (Scripts not in the tree.)
2. Outside the demonstration. With a large tracking error the reference pose `window` ahead is
   unreachable within the window, and the target (d_lat, d_yaw) lies far outside anything the
   demonstration contains; at a speed the demonstration lacks, every target does. What an MLP outputs there
   is an accident of extrapolation (it can steer the wrong way). The request is made one the policy knows,
   on z = (s - mean) / std and the training range [z_lo, z_hi] the normaliser stores
   (`at_demonstrated_speed`; `edge_fraction` with `_extrapolated` for b, with `_arc_at` for c):
   a. at a speed outside the range, the same arc (the same curvature, so the same path) at the nearest
      speed inside it;
   b. near the path, an arc beyond the range is steered by extrapolating the policy along the arc:
      linearly in the curvature, from its commands for straight on and for the sharpest arc within the
      range, up to (1 + `TargetConfig.extrapolate`) times that arc's curvature (default 1: twice). The
      network itself only ever sees requests within its range. The command is blended with that of c-d
      by the same weight as 1b: all of b on the path, none from `FULL_OFFSET` off it. On the path a request
      beyond the range comes from the path's own curvature, which a short demonstration may not reach (its
      demonstrator never turned as hard); off it, from the error, and there a steering beyond the
      demonstrated one overshoots;
   c. an arc whose d_lat or d_yaw lies beyond the range by more than `TargetConfig.flatten_margin` (1 std)
      is flattened, in the same direction, to the sharpest arc within the range: a (d_lat, d_yaw) pair one arc
      makes, as in the demonstration;
   d. every feature clipped to the range. Within the margin this lets d_lat or d_yaw stand at its edge
      while the other goes on, which is how a demanding manoeuvre asks for more than the edge.
   Off the path the policy steers as hard as it saw a human steer for such a request, and the error
   shrinks until the target is reachable again. The unclipped z is what the out-of-distribution flag
   looks at. Why (IL seeds 0-4, MB plant; from 1 m beside a straight at 5 / 7.5 / 12 / 20 m/s, and the
   DLC at 12 m/s starting 0.8 m off): with the clip alone (the design before) the paper's demonstration
   lost the road in 1 / 2 / 3 / 1 of 5 seeds and 2 DLCs. The clip put (d_lat, d_yaw) at a corner of the
   range no arc reaches from the vehicle's yaw rate, and there the network steered nothing, or the wrong
   way. With a, c, d (and the minimum look-ahead of 1b) none was lost; the DLC from the path is unchanged
   (0.0195-0.0235 m). The 15 / 20 m/s demonstration drives the DLC at 12 m/s at 0.022-0.029 m instead of
   0.038-0.046 m (step a), and lost none of the 20 drives from an offset. Flattening every request into
   the range (c with no margin) drove that DLC at 0.028-0.044 m; flattening only to the margin and then
   clipping lost one paper seed at 20 m/s, again from a corner; widening the clip by 0.5-1 std (without
   a) lost more.
   Step b, on the same drives: a 2-minute demonstration (its demonstrator's lateral acceleration stays
   below ~3.9 m/s^2, the DLC needs 4.3) drove the DLC at 0.22 / 1.27 (off the road) / 0.056 / 0.14 / 2.2 m
   (off) without b, at 0.019 / 1.28 (off) / 0.017 / 0.017 / 0.41 m with it, at the 0.016-0.018 m of a
   policy imitated from data of the scenario itself; the paper's demonstration is unchanged, the 15 / 20
   m/s one drove at 0.020-0.021 m (4 seeds), and no drive from an offset was lost that was not lost
   without b. With 0.5: extrapolating at every offset (no fading) lost 4 of 5 paper DLCs from 0.8 m off
   and 3 of 5 straights at 12 m/s; only within the margin of c, a paper seed swayed at 20 m/s and the
   2-minute seeds gained little (0.20 / 0.094 m); fading as b does, but the factor rather than the
   command, gained less than 1 (seed 0: 0.050 m). Seed 1 of the 2-minute demonstration steers the wrong
   way under every variant: at a yaw rate to one side and a request to the other, a pair its 2 minutes
   lack. (Scripts not in the tree.)
3. delta = `mlp_forward`(z_clipped) on the policy's float64 copy of the weights (`Policy._wt`, `_bt`), in the
   same compiled call (microseconds).
4. Out of distribution (`llpl.policy.safety`: z beyond a feature's range by more than the margin, or
   farther than it from every sample the policy learned from) with a `fallback` controller (e.g. Stanley,
   MPC): the fallback's command is used instead, and stays in use until the input has been back in
   distribution for `SafetyConfig.fallback_hold` (`Handover`), so a request on the edge does not flip the
   command source from step to step. The fallback runs every step (a hot standby), and one
   with a `commanded(u)` method is told the command that was sent, so a stateful one (the MPC's servo
   model and rate bound) takes over from the actuator's real state, not from its own last command.
5. The safety filter (angle, rate, NaN hold) always has the last word.

`set_policy` swaps the policy (and its coverage table, built before the swap) for the next control step: one
reference assignment, atomic under the GIL, so a background updater can publish a new policy while the loop
drives and a step never sees half of one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path as FsPath

import numba
import numpy as np

from llpl.data.features import (
    arc_features,
    arc_target,
    course_slip,
    path_target,
    predicted_pose,
    window_displacement,
)
from llpl.policy.mlp import CELL, Policy, mlp_forward
from llpl.policy.safety import Coverage, Handover, SafetyConfig, SafetyFilter, out_of_distribution
from llpl.track.path import pose_at_arrays
from llpl.types import Controller, Observation
from llpl.vehicle.params import Vehicle

# the arc's minimum look-ahead (`TargetConfig.min_lookahead`) grows with the offset from the path and applies
# in full from this offset on [m] (step 1b)
FULL_OFFSET = 0.25


@numba.njit(cache=True)
def _beyond(f, mean, inv_std, z_lo, z_hi, margin):
    """Whether the target's d_lat or d_yaw lies beyond the training range by more than `margin` [std]."""
    for i in (2, 3):
        z = (f[i] - mean[i]) * inv_std[i]
        if z < z_lo[i] - margin or z > z_hi[i] + margin:
            return True
    return False


@numba.njit(cache=True)
def at_demonstrated_speed(f, window, mean, inv_std, z_lo, z_hi):
    """The arc target f = (v, r, d_lat, d_yaw) at the nearest speed of the training range: the same arc (the
    same curvature), so the same path (step 2a). f itself at a speed within the range, or standing still."""
    v = max(f[0], 0.0)
    v_lo, v_hi = mean[0] + z_lo[0] / inv_std[0], mean[0] + z_hi[0] / inv_std[0]
    vc = min(max(v, v_lo), v_hi)
    if vc == v or v * window <= 1e-6:
        return f
    return arc_features(vc, f[1], f[3] / (v * window), window)


@numba.njit(cache=True)
def edge_fraction(g, window, mean, inv_std, z_lo, z_hi):
    """The largest fraction of the arc target g's curvature whose arc has its d_lat and d_yaw in the training
    range: 1 when g's own does, -1 when even straight on does not, or standing still."""
    a = max(g[0], 0.0) * window
    if a <= 1e-6 or _beyond(arc_features(g[0], g[1], 0.0, window), mean, inv_std, z_lo, z_hi, 0.0):
        return -1.0
    if not _beyond(g, mean, inv_std, z_lo, z_hi, 0.0):
        return 1.0
    kappa = g[3] / a
    lo, hi = 0.0, 1.0  # fractions of kappa: within the range at lo, beyond it at hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _beyond(arc_features(g[0], g[1], mid * kappa, window), mean, inv_std, z_lo, z_hi, 0.0):
            hi = mid
        else:
            lo = mid
    return lo


@numba.njit(cache=True)
def _arc_at(g, frac, window):
    """The arc target g with `frac` of its curvature (`edge_fraction`); g itself when frac < 0."""
    if frac < 0.0:
        return g
    return arc_features(g[0], g[1], frac * g[3] / (g[0] * window), window)


@numba.njit(cache=True)
def _extrapolated(g, frac, window, mean, inv_std, z_lo, z_hi, ws, bs, steer_max, extrapolate):
    """Step 2b: the command for an arc target g beyond the training range, extrapolated along its arc from
    the policy's commands for straight on and for the sharpest arc within the range, `frac` of g's curvature
    (`edge_fraction`, 0 < frac < 1; linear in the curvature), up to (1 + extrapolate) times that arc's."""
    kappa = g[3] / (g[0] * window)
    edge = (arc_features(g[0], g[1], frac * kappa, window) - mean) * inv_std
    flat = (arc_features(g[0], g[1], 0.0, window) - mean) * inv_std
    d_edge = mlp_forward(np.minimum(np.maximum(edge, z_lo), z_hi), ws, bs, steer_max)
    d_flat = mlp_forward(np.minimum(np.maximum(flat, z_lo), z_hi), ws, bs, steer_max)
    d = d_flat + (d_edge - d_flat) * min(1.0, frac * (1.0 + extrapolate)) / frac
    return min(max(d, -steer_max), steer_max)


# `policy_step`'s settings, one float array (`step_settings`): one argument instead of ten, since every
# argument of a compiled call costs its unboxing on each control step
SETTINGS = ("rear", "lookahead", "min_lookahead", "predict", "extrapolate", "flatten_margin", "ood_margin",
            "course_frame", "clip", "slip_alpha")  # fmt: skip


@numba.njit(cache=True)
def policy_step(xs, ys, psis, x, y, yaw, s, speed, yaw_rate, state, settings, window, norm, mask, first,
                shape, ws, bs, steer_max, out):  # fmt: skip
    """Steps 1-3 in one compiled call: (raw command [rad], out of distribution).
    `state`: the rear axle's (x, y, yaw) at the last step (NaN: none) and its slip angle (heading minus
    course) [rad], kept while the vehicle does not move; overwritten with this step's. `settings`: the
    values named by `SETTINGS` (`step_settings`; `flatten_margin` is step 2c's margin [std], `ood_margin`
    the out-of-distribution flag's, `SafetyConfig.ood_margin`). `norm`: the policy's mean, 1 / std, z_lo,
    z_hi as rows (`Policy._norm`). Written into `out`: the standardised input z (row 0) and the input the
    network saw after steps 2a, c and d (row 1; near the path, step 2b also asks it about two arcs within
    its range and blends in their extrapolation)."""
    rear, lookahead, min_lookahead, predict = settings[0], settings[1], settings[2], settings[3]
    extrapolate, flatten, margin = settings[4], settings[5], settings[6]
    course_frame, clip, slip_alpha = settings[7] != 0.0, settings[8] != 0.0, settings[9]
    mean, inv_std, z_lo, z_hi = norm[0], norm[1], norm[2], norm[3]
    slip = state[3]
    rx, ry = x - rear * math.cos(yaw), y - rear * math.sin(yaw)
    if course_frame:
        if not math.isnan(state[0]):
            measured = course_slip(state[0], state[1], state[2], rx, ry, yaw, slip)
            slip = measured if slip_alpha >= 1.0 else slip + slip_alpha * (measured - slip)
            state[3] = slip
        state[0], state[1], state[2] = rx, ry, yaw
    course, sr = yaw - slip, s - rear
    if predict > 0.0:
        rx, ry, course, sr = predicted_pose(rx, ry, course, sr, speed, yaw_rate, predict)
    # the targets take the rear axle itself (rear offset 0)
    near = 0.0  # 1 on the path, 0 from FULL_OFFSET off it (steps 1b, 2b)
    if lookahead > 0.0:
        if min_lookahead > 0.0 or extrapolate > 0.0:
            px, py, ppsi = pose_at_arrays(xs, ys, psis, sr)
            off, _ = window_displacement(rx, ry, course, px, py, ppsi)
            near = max(0.0, 1.0 - abs(off) / FULL_OFFSET)
        ahead = min_lookahead * (1.0 - near)  # step 1b: the minimum in proportion to the offset
        f = arc_target(xs, ys, psis, rx, ry, course, sr, speed, yaw_rate, 0.0, window, lookahead, ahead)
    else:
        f = path_target(xs, ys, psis, rx, ry, course, sr, speed, yaw_rate, 0.0, window)
    z = (f - mean) * inv_std
    ood = out_of_distribution(z, z_lo, z_hi, margin, mask, first, shape, CELL)
    zc = z
    beyond, weight = 0.0, 0.0
    if clip:
        if lookahead > 0.0:  # step 2a-d: a request the demonstration contains
            g = at_demonstrated_speed(f, window, mean, inv_std, z_lo, z_hi)
            explore = extrapolate > 0.0 and near > 0.0
            far = _beyond(g, mean, inv_std, z_lo, z_hi, flatten)
            frac = edge_fraction(g, window, mean, inv_std, z_lo, z_hi) if explore or far else 1.0  # once
            if explore and 0.0 < frac < 1.0:  # step 2b
                beyond = _extrapolated(g, frac, window, mean, inv_std, z_lo, z_hi, ws, bs, steer_max,
                                       extrapolate)  # fmt: skip
                weight = near
            if far:  # step 2c: flattened, in the same direction, to the sharpest arc within the range
                g = _arc_at(g, frac, window)
            zc = (g - mean) * inv_std
        zc = np.minimum(np.maximum(zc, z_lo), z_hi)
    raw = mlp_forward(zc, ws, bs, steer_max)
    out[0], out[1] = z, zc
    return weight * beyond + (1.0 - weight) * raw, ood


@dataclass(frozen=True)
class TargetConfig:
    """How the controller forms the policy's target from the path (steps 1-1c); settings of the vehicle
    that drives, not of the policy (a slower actuator wants a longer `predict`)."""

    lookahead: float = 0.3  # where the arc rejoins the path [s]; 0: the plain target (step 1b)
    min_lookahead: float = 7.0  # ... but at least this far ahead [m] once FULL_OFFSET off the path (step 1b)
    predict: float = 0.2  # delay compensation horizon [s]; 0: none (step 1c)
    extrapolate: float = 1.0  # near the path, up to (1 + this) x the sharpest known arc; 0: never (step 2b)
    course_frame: bool = True  # see the path from the rear axle's course (step 1); False: from the heading
    slip_filter: float = 0.0  # the course frame's slip angle low-passed with this time constant [s]; 0: raw
    # a request beyond the range by more than this [std] is flattened to the sharpest arc within it (step 2c);
    # how the policy drives, apart from `SafetyConfig.ood_margin`, which says when a fallback takes over
    flatten_margin: float = 1.0

    def __post_init__(self):
        if not self.lookahead >= 0 or not self.predict >= 0:
            raise ValueError(f"lookahead and predict must be >= 0 s, got {self.lookahead}, {self.predict}")
        if not self.extrapolate >= 0:
            raise ValueError(f"extrapolate must be >= 0, got {self.extrapolate}")
        if not self.min_lookahead >= 0:
            raise ValueError(f"min_lookahead must be >= 0 m, got {self.min_lookahead}")
        if not self.flatten_margin >= 0:
            raise ValueError(f"flatten_margin must be >= 0 std, got {self.flatten_margin}")
        if not 0 <= self.slip_filter < math.inf:
            raise ValueError(f"slip_filter must be a finite time >= 0 s, got {self.slip_filter}")


def step_settings(rear: float, target: TargetConfig, ood_margin: float, clip: bool, dt: float) -> np.ndarray:
    """`policy_step`'s settings array, in the order of `SETTINGS`; dt: the control period [s]."""
    alpha = dt / (target.slip_filter + dt)  # the slip filter's weight of each new measurement (1: none)
    values = {"rear": rear, "ood_margin": ood_margin, "clip": clip, "slip_alpha": alpha, **vars(target)}
    return np.array([float(values[k]) for k in SETTINGS])


class PolicyController:
    """A learned policy driving along `obs.path`. Statistics of the safety layer in `self.safety.counts`."""

    def __init__(
        self,
        policy: Policy,
        vehicle: Vehicle,
        safety: SafetyConfig | None = None,
        fallback: Controller | None = None,
        clip_to_training_range: bool = True,
        target: TargetConfig = TargetConfig(),
    ):
        self.vehicle = vehicle
        self.rear_offset = vehicle.p.b  # CoG to rear axle [m]: the point the features describe
        self.safety = SafetyFilter(safety or SafetyConfig.for_vehicle(vehicle))
        self.fallback = fallback
        config = self.safety.config
        self.handover = Handover(round(config.fallback_hold / config.dt))
        self._max_offset = config.max_offset
        self._target = target
        # the rear axle's x, y and yaw at the last step (NaN: none yet) and its slip angle [rad]
        self._state = np.array([np.nan, np.nan, np.nan, 0.0])
        self._settings = step_settings(self.rear_offset, target, config.ood_margin, clip_to_training_range,
                                       config.dt)  # fmt: skip
        self._first = True
        self.set_policy(policy)
        # for inspection, overwritten by each step (copy to keep): the standardised input (unclipped) and what
        # the network saw
        self._seen = np.zeros((2, 4))
        self.last_z, self.last_input = self._seen[0], self._seen[1]
        self.last_ood = False
        self.last_fallback = False  # the fallback's command was used at the last step

    @property
    def policy(self) -> Policy:
        return self._active[0]

    @property
    def target(self) -> TargetConfig:
        """How the path becomes the policy's target (fixed per controller: it is in the step's settings)."""
        return self._target

    @property
    def slip(self) -> float:
        """The rear axle's slip angle at the last step [rad] (heading minus course)."""
        return float(self._state[3])

    def set_policy(self, policy: Policy) -> None:
        """Publish a new policy; takes effect at the next control step. Its coverage table is built here, in
        the caller's thread, and the pair goes in with one reference swap."""
        self._active = (policy, Coverage.of(policy.normaliser.cells, self.safety.config.ood_margin))

    def reset(self) -> None:
        self._first = True
        self._state[:] = np.nan, np.nan, np.nan, 0.0
        self.safety.reset(0.0)
        self.handover.reset()
        self.last_fallback = False
        if self.fallback is not None and hasattr(self.fallback, "reset"):
            self.fallback.reset()

    def warm_up(self, obs: Observation) -> None:
        """Run the control step once on `obs` and forget it (state and safety counts as after `reset`). The
        step is compiled code: the first call compiles it, or loads it from numba's cache, which took 3.9 s
        with a cold cache (0.1 ms after). A real-time loop calls this before its first period."""
        self(obs)
        self.reset()

    def __call__(self, obs: Observation) -> float:
        if obs.path is None:
            raise ValueError("PolicyController needs a reference path (obs.path is None)")
        p, cover = self._active  # read the reference once: the whole step uses one policy
        if self._first:  # start the rate limiter from the measured wheel angle, not from zero
            # (before the check below: a reset at the second step had wiped a first step's NaN count)
            self.safety.reset(obs.steer)
            self._first = False
        if not math.isfinite(obs.x + obs.y + obs.yaw + obs.s + obs.speed + obs.yaw_rate):
            # a sensor value is NaN or Inf: the safety filter holds the last command (and counts it); the
            # fallback is not asked (its command from such an input is no better), the slip restarts
            self._state[:3] = np.nan
            return self.safety(math.nan).command
        path = obs.path
        raw, ood = policy_step(
            path.x, path.y, path.psi, obs.x, obs.y, obs.yaw, obs.s, obs.speed, obs.yaw_rate, self._state,
            self._settings, p.window, p._norm, cover.mask, cover.first, cover.shape, p._wt, p._bt,
            p.steer_max, self._seen,
        )  # fmt: skip
        ood = ood or not abs(obs.e_lat) <= self._max_offset  # far beside the path: out of distribution too
        self.last_ood = ood
        self.safety.counts["ood"] += ood
        if self.fallback is None:
            return self.safety(raw).command
        backup = float(self.fallback(obs))  # a hot standby: run every step, its state current at a handover
        steers, took_over = self.handover(ood)
        self.last_fallback = steers
        if steers:
            self.safety.counts["fallback"] += 1
            self.safety.counts["handovers"] += took_over
            raw = backup
        command = self.safety(raw).command
        applied = getattr(self.fallback, "commanded", None)
        if applied is not None:  # a stateful fallback (the MPC's servo model) learns what was really sent
            applied(command)
        return command


def load_policy_controller(path: str | FsPath, vehicle: Vehicle, **options) -> PolicyController:
    """A policy file (safetensors), or a knowledge store folder (its incumbent version)."""
    return PolicyController(load_policy(path), vehicle, **options)


def load_policy(path: str | FsPath) -> Policy:
    """A policy from a file, or the incumbent of a knowledge store folder."""
    p = FsPath(path)
    if p.is_dir():
        from llpl.learn.store import KnowledgeStore

        store = KnowledgeStore(p, readonly=True)
        try:
            _, data, _ = store.incumbent()
        finally:
            store.close()
        return Policy.from_bytes(data, f"{p} (incumbent)")
    return Policy.load(p)
