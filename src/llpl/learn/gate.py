"""The update gate: a candidate policy replaces the incumbent only if it is demonstrably no worse.

A-GEM (eq. 9-11) keeps the loss on a memory *batch* from rising within a step; it does not promise that the
finished update is better where it matters. The gate checks that on two sets, which are not alike: the
held-out blocks of the incremental data, which the candidate never trained on (a test of what it learned),
and the memory, whose loss only constrains A-GEM's step but which rehearsal trains on, and "il" retraining
too (its samples come from the demonstration and the drives): a forgetting check (did the update lose what
the lineage knew?), not a test on unseen data:

1. outputs are finite and within +-steer_max on every evaluation input;
2. overall: MSE against delta (eq. 15) on the held-out incremental data and, separately, on the memory is
   no worse than the incumbent's, up to a small tolerance (relative and absolute);
3. per slice: no speed bin x curvature bin (curvature ~ yaw_rate / speed [1/m]) with enough samples is
   markedly worse (a larger tolerance: a slice is a small sample, but a candidate that trades one regime
   for the average must not pass);
4. when a closed-loop check is given (a short drive in simulation: `closed_loop() -> (ok, details)`), it
   passes; a failure's reason is `details["reason"]` (or the details themselves). It runs only after the
   offline checks pass, since it is the expensive one. `closed_loop_check` builds it: candidate and
   incumbent re-drive the stretch the data came from (`redrive_stretch`) on a model of the vehicle.

Which memory: pass the memory the candidate was constrained by or trained on (M_{i-1}), not the one
updated with the new data. Its labels, demonstration ones included, are true inverse-dynamics examples
(eq. 5-6), so a better inverse model fits them too. Any failure rejects with the reasons; the incumbent stays.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from llpl.data.features import FEATURES, Samples
from llpl.learn.knowledge import Memory
from llpl.policy.controller import PolicyController, TargetConfig
from llpl.policy.mlp import Policy

SPEED, YAW_RATE = FEATURES.index("speed"), FEATURES.index("yaw_rate")
Predict = Callable[[np.ndarray], np.ndarray]
ClosedLoop = Callable[[], tuple[bool, dict]]


@dataclass(frozen=True)
class GateConfig:
    overall_rel_tol: float = 0.005  # candidate MSE <= incumbent MSE * (1 + this) + overall_abs_tol
    # [rad^2]: (0.1 mrad)^2, so two near-perfect policies are not split by noise
    overall_abs_tol: float = 1e-8
    # the memory's own relative tolerance (None: overall_rel_tol). The memory is the "do not forget" set; with
    # Adam, A-GEM does not strictly prevent a small rise of its loss (see learn.agem), so a lineage may want
    # a looser bound here than on the held-out data of the regime being learned.
    memory_rel_tol: float | None = None
    memory_abs_tol: float | None = None  # the memory's own absolute tolerance [rad^2] (None: overall_abs_tol)
    slice_rel_tol: float = 0.25  # "markedly worse" on one slice: more than 25 % ...
    slice_abs_tol: float = 1e-6  # ... and more than (1 mrad)^2 [rad^2]
    min_slice_samples: int = 50  # slices with fewer samples (in the set being checked) are skipped
    speed_edges: tuple[float, ...] = (0.0, 7.5, 12.5, 17.5, math.inf)  # [m/s]
    curvature_edges: tuple[float, ...] = (-math.inf, -0.02, -0.005, 0.005, 0.02, math.inf)  # [1/m]
    min_speed: float = 1.0  # speed floor for curvature = yaw_rate / speed [m/s]
    steer_margin: float = 1e-6  # outputs up to steer_max + this [rad] count as within limits

    def __post_init__(self):
        for name in ("memory_rel_tol", "memory_abs_tol"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise ValueError(f"{name} must be >= 0 or None, got {v}")
        for name in ("overall_rel_tol", "overall_abs_tol", "slice_rel_tol", "slice_abs_tol"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("speed_edges", "curvature_edges"):
            e = getattr(self, name)
            if len(e) < 2 or any(b <= a for a, b in zip(e, e[1:], strict=False)):
                raise ValueError(f"{name} must be increasing with at least two edges, got {e}")

    def tolerance(self, name: str) -> tuple[float, float]:
        """(relative, absolute [rad^2]) tolerance of the overall check on the set `name`."""
        if name != "memory":
            return self.overall_rel_tol, self.overall_abs_tol
        rel = self.overall_rel_tol if self.memory_rel_tol is None else self.memory_rel_tol
        return rel, self.overall_abs_tol if self.memory_abs_tol is None else self.memory_abs_tol


@dataclass(frozen=True)
class GateDecision:
    accepted: bool
    reasons: tuple[str, ...]  # why it was rejected (empty when accepted)
    stats: dict = field(default_factory=dict)
    # which check refused first, one of REJECTED_BY ("" when accepted)
    rejected_by: str = ""


# the kinds of refusal: nothing to judge on; non-finite, missing or out-of-range outputs; worse on held-out
# or memory data (overall or in a slice); worse in the closed-loop drive
REJECTED_BY = ("no_data", "outputs", "offline", "closed_loop")


def slice_ids(s: np.ndarray, config: GateConfig) -> np.ndarray:
    """Slice index of each sample: speed bin * n_curvature_bins + curvature bin."""
    v = s[:, SPEED]
    kappa = s[:, YAW_RATE] / np.maximum(np.abs(v), config.min_speed)  # path curvature ~ r / v [1/m]
    iv = np.clip(np.searchsorted(config.speed_edges, v, side="right") - 1, 0, len(config.speed_edges) - 2)
    ik = np.clip(
        np.searchsorted(config.curvature_edges, kappa, side="right") - 1, 0, len(config.curvature_edges) - 2
    )
    return iv * (len(config.curvature_edges) - 1) + ik


def slice_name(i: int, config: GateConfig) -> str:
    nk = len(config.curvature_edges) - 1
    iv, ik = divmod(int(i), nk)
    ve, ke = config.speed_edges, config.curvature_edges
    return f"speed [{ve[iv]:g}, {ve[iv + 1]:g}) m/s x curvature [{ke[ik]:g}, {ke[ik + 1]:g}) 1/m"


def _mse(pred: np.ndarray, delta: np.ndarray) -> float:
    return float(np.mean((pred - delta) ** 2)) if len(delta) else math.nan


def _change(cand: float, inc: float) -> str:
    """The candidate's MSE against the incumbent's, in per cent; an incumbent with none has no ratio."""
    return f"{100 * (cand / inc - 1):+.1f} %" if inc != 0 else "the incumbent's is 0"


def _worse(cand: float, inc: float, rel: float, abs_: float) -> bool:
    if not math.isfinite(inc):
        return not math.isfinite(cand)  # anything finite beats a broken incumbent
    return cand > inc * (1.0 + rel) + abs_


def _check_set(name, s, delta, cand, inc, config: GateConfig, reasons: list, stats: dict) -> None:
    mc, mi = _mse(cand, delta), _mse(inc, delta)
    stats[name] = {"n": len(delta), "mse_candidate": mc, "mse_incumbent": mi, "slices": {}}
    rel, abs_ = config.tolerance(name)
    if _worse(mc, mi, rel, abs_):
        reasons.append(
            f"{name}: MSE {mc:.4g} rad^2 vs incumbent {mi:.4g} rad^2 ({_change(mc, mi)}, "
            f"tolerance {100 * rel:.1f} %)"
        )
    ids = slice_ids(s, config)
    for i in np.unique(ids):
        m = ids == i
        n = int(m.sum())
        if n < config.min_slice_samples:
            continue
        sc, si = _mse(cand[m], delta[m]), _mse(inc[m], delta[m])
        stats[name]["slices"][slice_name(i, config)] = {"n": n, "mse_candidate": sc, "mse_incumbent": si}
        if _worse(sc, si, config.slice_rel_tol, config.slice_abs_tol):
            reasons.append(
                f"{name}, slice {slice_name(i, config)} ({n} samples): MSE {sc:.4g} vs incumbent {si:.4g} "
                f"rad^2 ({_change(sc, si)}, tolerance {100 * config.slice_rel_tol:.0f} %)"
            )


def evaluate_gate(
    candidate_predict: Predict,
    incumbent_predict: Predict,
    heldout: Samples,
    memory: Memory,
    steer_max: float,
    closed_loop: ClosedLoop | None = None,
    config: GateConfig = GateConfig(),
) -> GateDecision:
    """Accept the candidate only if every check in the module doc passes; otherwise reject with reasons.

    candidate_predict / incumbent_predict: raw features s (N, 4) -> delta (N,) [rad] (Policy.predict).
    heldout: incremental samples the candidate did not train on; memory: M_{i-1} (the forgetting check:
    the candidate may have trained on it); steer_max [rad].
    """
    sets = [(name, np.asarray(s, float), np.asarray(d, float).reshape(-1))
            for name, s, d in (("held-out", heldout.s, heldout.delta), ("memory", memory.s, memory.delta))
            if len(d)]  # fmt: skip
    reasons: list[str] = []
    stats: dict = {"steer_max": float(steer_max)}
    if not sets:
        why = ("no held-out data or memory to judge the candidate on",)
        return GateDecision(False, why, stats, "no_data")
    kind = ""
    for name, s, d in sets:
        cand = np.asarray(candidate_predict(s), dtype=float).reshape(-1)
        inc = np.asarray(incumbent_predict(s), dtype=float).reshape(-1)
        if len(cand) != len(d):
            reasons.append(f"{name}: candidate returned {len(cand)} outputs for {len(d)} inputs")
            kind = kind or "outputs"
            continue
        bad = ~np.isfinite(cand)
        if bad.any():
            reasons.append(
                f"{name}: {int(bad.sum())} non-finite candidate outputs (first at row {int(np.argmax(bad))})"
            )
            kind = kind or "outputs"
            continue
        over = np.abs(cand) > steer_max + config.steer_margin
        if over.any():
            reasons.append(
                f"{name}: {int(over.sum())} candidate outputs beyond +-{steer_max:.4g} rad "
                f"(largest {float(np.abs(cand).max()):.4g} rad)"
            )
            kind = kind or "outputs"
        _check_set(name, s, d, cand, inc, config, reasons, stats)
        kind = kind or ("offline" if reasons else "")
    if not reasons and closed_loop is not None:
        ok, details = closed_loop()
        stats["closed_loop"] = details
        if not ok:
            why = details.get("reason") if isinstance(details, dict) else None
            reasons.append(f"closed-loop check failed: {why or details}")
            kind = "closed_loop"
    return GateDecision(not reasons, tuple(reasons), stats, kind)


# ---------------------------------------------------------------------------------------------------------
# the closed-loop check: a short drive in simulation
# two drives are of the same stretch when they start and end within this of each other on the same path [m]
STRETCH_TOL = 5.0


# the closed-loop gate check's bound (`closed_loop_check`): a negative tolerance, so the candidate must drive
# the stretch at least this share better than the incumbent, in mean |e_lat|; a tie is no evidence of a gain
CLOSED_LOOP_TOL, CLOSED_LOOP_ABS = -0.0025, 0.0
# the vehicle model the closed-loop gate check simulates (`closed_loop_check`): a model of the vehicle, not
# the plant being driven, as on a real vehicle (CommonRoad's single-track model, linear tyres, no roll)
GATE_MODEL = "st"


def closed_loop_check(
    path, vehicle, sim_config, seed: int, tol: float = CLOSED_LOOP_TOL, abs_tol: float = CLOSED_LOOP_ABS,
    s_start=0.0, s_end=None, target: TargetConfig = TargetConfig(), model: str = GATE_MODEL,
):  # fmt: skip
    """A gate check: candidate and incumbent drive `path` from s_start to s_end (short: the stretch just
    driven; `evolve` builds one per stretch, `redrive_stretch`); the candidate passes if it does not lose the
    path or leave the lane where the incumbent did not, and its mean |e_lat| is at most (1 + tol) *
    incumbent's + abs_tol [m]. A policy's drive is computed once (the simulation is deterministic).

    The drives simulate `model` (default GATE_MODEL, the single-track model), with `sim_config`'s actuator,
    sensors and step otherwise: a model of the vehicle, as a real vehicle's gate has, not the plant. With
    the plant's own model and the same seed, the check's drive of the incumbent would be, bit for bit, the
    next drive of the stretch (the simulation is deterministic and noise-free by default): the gate would
    select each update on the very drive that then measures it.

    The default bound has no slack, and more: the candidate must drive the stretch 0.25 % better
    (`CLOSED_LOOP_TOL`). Both drives are the same deterministic simulation (same seed, same sensor noise), so
    a candidate that drives the stretch worse is worse there, not unlucky; but the model is not the plant, and
    a candidate the model finds no better is no evidence of a gain. Of 33 accepted updates whose re-drive was
    kept (six 5-seed experiments at e4d7710 and a2674cf, docs/results.md), the two the model found 0.06 and
    0.08 % better drove the plant 1.6 and 4.6 % worse; every update that drove the plant better was at least
    0.41 % better on the model. 0.5 % would also refuse two of those (0.12 and 0.86 % gains). The five other
    losses (0.1-1.5 %) the model saw 1.5-3.7 % better: no margin tells them apart. Ties are not all losses:
    two seen after it was set (A-GEM, 0.17 and 0.18 % better on the model) drove the plant 2.0 and 11.4 %
    better, and the margin refuses them too. Of the four ties in 64 accepted updates two were losses: a tie
    says nothing either way, and the gate errs on the incumbent's side. A bound of +5 % and 1 mm let updates
    through that made the next drive of the DLC up to 1.7 % worse (paper's demonstration), and 2-3 % worse
    twice in a row on a vehicle with 30 % less cornering stiffness than the demonstration's; an earlier +10 %
    and 1 cm let a candidate through that was up to three times worse (the incumbents drive the scenarios at
    5-25 mm mean |e_lat|). `EvolveConfig` can set it."""
    from llpl.sim.rollout import SimConfig, rollout

    sim_config = replace(sim_config or SimConfig(), model=model)
    cache: dict[int, tuple[Policy, dict]] = {}  # id -> (the policy itself, so the id is not reused, result)

    def drive(policy: Policy) -> dict:
        hit = cache.get(id(policy))
        if hit is None or hit[0] is not policy:
            ctrl = PolicyController(policy, vehicle, target=target)
            r = rollout(path, vehicle, ctrl, sim_config, seed=seed, s_start=s_start, s_end=s_end)
            m = r.metrics["all"]
            hit = policy, {"completed": r.completed, "lateral_mean_abs": m["lateral_mean_abs"],
                           "left_lane": m["left_lane"]}  # fmt: skip
            cache[id(policy)] = hit
        return hit[1]

    def check(candidate: Policy, incumbent: Policy) -> tuple[bool, dict]:
        c, i = drive(candidate), drive(incumbent)
        # a failure the incumbent also has is no reason to keep the incumbent; the bound: `closed_loop_check`
        bound = (1 + tol) * i["lateral_mean_abs"] + abs_tol
        if not c["completed"] and i["completed"]:
            reason = "the candidate lost the path, the incumbent did not"
        elif c["left_lane"] and not i["left_lane"]:
            reason = "the candidate left the lane, the incumbent did not"
        elif not c["lateral_mean_abs"] <= bound:
            reason = (f"mean |e_lat| {c['lateral_mean_abs']:.4g} m against the incumbent's "
                      f"{i['lateral_mean_abs']:.4g} m (bound {bound:.4g} m)")  # fmt: skip
        else:
            reason = ""
        return not reason, {"candidate": c, "incumbent": i, "bound": bound, "reason": reason}

    return check


def redrive_stretch(path, drive: dict | None) -> tuple[float, float | None]:
    """(s_start, s_end) [m] of the closed-loop re-drive of an update's data: the stretch they were driven on
    (`ObservationRecorder.drive`), from the path's start when it began within STRETCH_TOL of it and to its
    end when it ended within STRETCH_TOL of that (so a whole drive is re-driven as the drive itself was:
    the recorder's first and last positions lie a step inside it); the whole path without a drive."""
    if not drive:
        return 0.0, None
    s0, s1 = drive["s"]
    return (0.0 if s0 <= STRETCH_TOL else s0), (None if s1 >= path.length - STRETCH_TOL else s1)
