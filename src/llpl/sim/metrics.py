"""Tracking metrics of a driven log, per path section and overall.

For each section: lateral and heading RMSE, mean and max absolute errors, steering-rate RMS (smoothness),
lateral acceleration RMS and max, lateral jerk RMS, distance, duration, and whether the vehicle left the
lane (its centre of gravity beyond the lane's half-width) or, stricter, its body touched the lane edge.
"""

from __future__ import annotations

import numpy as np

from llpl.track.path import Path
from llpl.types import Log
from llpl.vehicle.params import Vehicle

# the unit of every metric `tracking_metrics` gives (SI: headings in rad)
UNITS = {
    "lateral_rmse": "m", "heading_rmse": "rad", "lateral_mean_abs": "m", "heading_mean_abs": "rad",
    "lateral_max_abs": "m", "heading_max_abs": "rad", "steer_rate_rms": "rad/s", "lateral_accel_rms": "m/s^2",
    "lateral_accel_max": "m/s^2", "lateral_jerk_rms": "m/s^3", "left_lane": "", "body_left_lane": "",
    "min_lane_margin": "m", "distance": "m", "duration": "s", "samples": "",
}  # fmt: skip


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")


def _section_metrics(t, e_lat, e_psi, delta, a_y, half, body_half, s) -> dict:
    dt = np.diff(t)
    steer_rate = np.diff(delta) / dt if len(t) > 1 else np.zeros(0)
    jerk = np.diff(a_y) / dt if len(t) > 1 else np.zeros(0)
    margin = half - np.abs(e_lat)
    return {
        "lateral_rmse": _rms(e_lat),
        "heading_rmse": _rms(e_psi),
        "lateral_mean_abs": float(np.mean(np.abs(e_lat))) if len(e_lat) else float("nan"),
        "heading_mean_abs": float(np.mean(np.abs(e_psi))) if len(e_psi) else float("nan"),
        "lateral_max_abs": float(np.max(np.abs(e_lat))) if len(e_lat) else float("nan"),
        "heading_max_abs": float(np.max(np.abs(e_psi))) if len(e_psi) else float("nan"),
        "steer_rate_rms": _rms(steer_rate),
        "lateral_accel_rms": _rms(a_y),
        "lateral_accel_max": float(np.max(np.abs(a_y))) if len(a_y) else float("nan"),
        "lateral_jerk_rms": _rms(jerk),
        "left_lane": bool(np.any(margin < 0.0)),
        "body_left_lane": bool(np.any(margin < body_half)),
        "min_lane_margin": float(np.min(margin)) if len(margin) else float("nan"),
        "distance": float(s[-1] - s[0]) if len(s) else 0.0,
        "duration": float(t[-1] - t[0]) if len(t) else 0.0,
        "samples": len(t),
    }


def tracking_metrics(log: Log, path: Path, vehicle: Vehicle | None = None) -> dict[str, dict]:
    """Metrics for every section present in the log, plus "all"."""
    c, tr = log["control"], log["truth"]
    half = path.half_width[np.clip((c["s"] / (path.s[1] - path.s[0])).astype(int), 0, len(path) - 1)]
    body_half = vehicle.width / 2 if vehicle is not None else 0.0
    cols = (c["t"], c["e_lat"], c["e_psi"], tr["delta"], tr["a_y"], half)
    out = {"all": _section_metrics(*cols, body_half, c["s"])}
    for k, label in enumerate(path.sections):
        mask = c["section"] == k
        if mask.sum() > 1 and len(path.sections) > 1:
            out[label] = _section_metrics(*(a[mask] for a in cols), body_half, c["s"][mask])
    return out
