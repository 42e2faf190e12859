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
   offline checks pass, since it is the expensive one.

Which memory: pass the memory the candidate was constrained by or trained on (M_{i-1}), not the one
updated with the new data. Its labels, demonstration ones included, are true inverse-dynamics examples
(eq. 5-6), so a better inverse model fits them too. Any failure rejects with the reasons; the incumbent stays.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from llpl.data.features import FEATURES, Samples
from llpl.learn.knowledge import Memory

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
