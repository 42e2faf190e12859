"""The paper's roads: the ISO 3888-1 double lane change and a 7 km curved road in seven sections."""

from __future__ import annotations

import numpy as np

from llpl.track.path import DS, Path

# ---------------------------------------------------------------------------------------------------------
# ISO 3888-1 double lane change
# Section lengths [m] and lane widths as functions of the vehicle width w [m] (ISO 3888-1:2018, table 1):
# 1: 15 m, 1.1 w + 0.25 | 2: 30 m transition | 3: 25 m, offset 3.5 m, 1.2 w + 0.25 | 4: 25 m transition |
# 5: 15 m, 1.3 w + 0.25 | 6: 15 m, 1.3 w + 0.25. The reference path joins the lane centre lines with a
# quintic smoothstep, whose curvature is continuous and zero at both ends.
DLC_LENGTHS = (15.0, 30.0, 25.0, 25.0, 15.0, 15.0)
DLC_OFFSET = 3.5  # lateral offset between lane centre lines [m]


def dlc_lane_widths(vehicle_width: float) -> tuple[float, float, float]:
    """Cone-lane widths [m] of sections 1, 3 and 5/6 for a vehicle of the given width."""
    w = vehicle_width
    return 1.1 * w + 0.25, 1.2 * w + 0.25, 1.3 * w + 0.25


def _smoothstep5(t):
    return t**3 * (10.0 - 15.0 * t + 6.0 * t * t)


def double_lane_change(
    speed: float = 12.0, vehicle_width: float = 1.61, lead_in: float = 50.0, lead_out: float = 50.0
) -> Path:
    """ISO 3888-1 double lane change with straight lead-in and lead-out (sections `lead-in`, `dlc`,
    `lead-out`; metrics usually look at `dlc`). Default width: the BMW 320i's."""
    l1, l2, l3, l4, l5, l6 = DLC_LENGTHS
    w1, w3, w5 = dlc_lane_widths(vehicle_width)
    x0 = lead_in
    breaks = np.cumsum([x0, l1, l2, l3, l4, l5 + l6])  # ends of lead-in, 1, 2, 3, 4, 5+6
    total = breaks[-1] + lead_out
    xs = np.arange(0.0, total + 1e-9, 0.25)
    y = np.zeros_like(xs)
    up = (xs >= breaks[1]) & (xs < breaks[2])
    y[up] = DLC_OFFSET * _smoothstep5((xs[up] - breaks[1]) / l2)
    y[(xs >= breaks[2]) & (xs < breaks[3])] = DLC_OFFSET
    down = (xs >= breaks[3]) & (xs < breaks[4])
    y[down] = DLC_OFFSET * (1.0 - _smoothstep5((xs[down] - breaks[3]) / l4))
    # lane half-widths: cone lanes where they exist, linear blend across the transitions
    knots = [0, breaks[0], breaks[1], breaks[2], breaks[3], breaks[4], breaks[5], total]
    widths = [w1, w1, w1, w3, w3, w5, w5, w5]
    half = np.interp(xs, knots, widths) / 2.0
    section = np.where(xs < breaks[0], "lead-in", np.where(xs < breaks[5], "dlc", "lead-out"))
    path = Path.from_points(xs, y, speed=speed, section=section, half_width=half, name="dlc")
    path.meta.update({"standard": "ISO 3888-1", "vehicle_width": vehicle_width, "gates": breaks.tolist()})
    return path


# ---------------------------------------------------------------------------------------------------------
# 7 km curved road
# Each section is a list of curves (radius [m], arc length [m]); a positive radius turns left. Each curve is
# preceded by a straight and entered and left through clothoids (linear curvature), so curvature is
# continuous. S1-S3: sharp curves driven at 12 m/s; S4-S6: smooth, wide curves at 20 m/s; S7: sharp curves
# again at 10 m/s. All fixed numbers: the road is the same on every machine.
_SECTIONS: dict[str, tuple[float, float, float, float, list[tuple[float, float]]]] = {
    # name: (speed [m/s], straight [m], clothoid [m], lane width [m], curves)
    "S1": (12.0, 35.0, 20.0, 3.5, [(45, 60), (-55, 70), (40, 55), (-60, 80), (50, 75), (-45, 60), (-50, 70)]),
    "S2": (12.0, 30.0, 20.0, 3.5, [(-40, 65), (50, 80), (-45, 60), (35, 50), (-55, 75), (60, 90), (-50, 40)]),
    "S3": (12.0, 35.0, 20.0, 3.5, [(38, 55), (-42, 60), (55, 85), (-38, 55), (45, 70), (-60, 90), (50, 65)]),
    "S4": (20.0, 60.0, 45.0, 3.5, [(260, 140), (-320, 160), (240, 130), (-300, 120)]),
    "S5": (20.0, 55.0, 45.0, 3.5, [(-220, 150), (280, 170), (-250, 140), (300, 110)]),
    "S6": (20.0, 60.0, 45.0, 3.5, [(350, 160), (-230, 150), (270, 140), (-320, 110)]),
    "S7": (
        10.0,
        30.0,
        15.0,
        3.5,
        [(30, 45), (-35, 50), (28, 40), (-40, 60), (32, 45), (-30, 45), (45, 70), (-35, 55), (38, 50)],
    ),
}
A_LONG = 1.0  # acceleration and deceleration used to blend the speed steps between sections [m/s^2]


def _curvature_profile(straight: float, clothoid: float, curves) -> np.ndarray:
    parts = []
    for radius, arc in curves:
        k = 1.0 / radius
        parts.append(np.zeros(int(straight / DS)))
        parts.append(np.linspace(0.0, k, int(clothoid / DS), endpoint=False))
        parts.append(np.full(int(arc / DS), k))
        parts.append(np.linspace(k, 0.0, int(clothoid / DS), endpoint=False))
    return np.concatenate(parts)


def _blend_speed(v: np.ndarray, a: float) -> np.ndarray:
    """Limit speed changes to |dv/dt| <= a: accelerate after a step up, brake before a step down."""
    v = v.copy()
    for i in range(1, len(v)):  # forward: v^2 <= v_prev^2 + 2 a ds
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * a * DS))
    for i in range(len(v) - 2, -1, -1):  # backward
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a * DS))
    return v


def curved_road(sections: tuple[str, ...] = tuple(_SECTIONS), lead_in: float = 30.0) -> Path:
    """The paper's curved road: seven sections S1-S7 of about 1 km (7.4 km in all)."""
    kappa, speed, half, label = [np.zeros(int(lead_in / DS))], [], [], []
    first = _SECTIONS[sections[0]]
    speed.append(np.full(len(kappa[0]), first[0]))
    half.append(np.full(len(kappa[0]), first[3] / 2))
    label.append(np.full(len(kappa[0]), 0))
    for k, name in enumerate(sections):
        v, straight, clothoid, lane, curves = _SECTIONS[name]
        kp = _curvature_profile(straight, clothoid, curves)
        kappa.append(kp)
        speed.append(np.full(len(kp), v))
        half.append(np.full(len(kp), lane / 2))
        label.append(np.full(len(kp), k))
    kappa_all = np.concatenate(kappa)
    n = len(kappa_all)
    s = np.arange(n) * DS
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa_all[1:] + kappa_all[:-1]) * DS)])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(psi[1:]) + np.cos(psi[:-1])) * DS)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(psi[1:]) + np.sin(psi[:-1])) * DS)])
    path = Path(
        x=x,
        y=y,
        s=s,
        psi=psi,
        kappa=kappa_all,
        speed=_blend_speed(np.concatenate(speed), A_LONG),
        half_width=np.concatenate(half),
        section=np.concatenate(label).astype(np.int64),
        sections=tuple(sections),
        name="curved-road",
    )
    return path
