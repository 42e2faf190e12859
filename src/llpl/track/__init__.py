"""Reference paths: arc length, heading, curvature, projection, and the paper's roads."""

from llpl.track.builders import curved_road, double_lane_change
from llpl.track.io import read_track_csv
from llpl.track.path import Path, Projection

__all__ = ["Path", "Projection", "curved_road", "double_lane_change", "read_track_csv", "load_track"]


def load_track(name: str, speed: float | None = None, vehicle_width: float | None = None) -> Path:
    """A track by name (`dlc`, `curved-road`) or from a CSV file; `speed` overrides the speed profile;
    `vehicle_width` [m]: the vehicle that drives it, which sizes the double lane change's cone lanes (ISO
    3888-1; default the BMW 320i's 1.61 m). The other tracks' lanes do not depend on it."""
    if name == "dlc":
        width = {} if vehicle_width is None else {"vehicle_width": vehicle_width}
        path = double_lane_change(speed=12.0 if speed is None else speed, **width)
    elif name == "curved-road":
        path = curved_road()
    else:
        path = read_track_csv(name)
    return path.with_speed(speed) if speed is not None else path
