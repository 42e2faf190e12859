"""Tracks from CSV files: columns x, y [m], optional speed [m/s], section (a label), half_width [m]."""

from __future__ import annotations

import csv
from pathlib import Path as FsPath

import numpy as np

from llpl.track.path import Path


class TrackFileError(ValueError):
    """A track CSV that cannot be used; the message names the file, the row and the column."""


def read_track_csv(filename: str | FsPath, smooth: float = 0.0) -> Path:
    fn = FsPath(filename)
    if not fn.exists():
        raise TrackFileError(f"{fn}: no such track file (expected 'dlc', 'curved-road' or a CSV path)")
    try:
        with open(fn, newline="") as fh:
            reader = csv.DictReader(fh)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            rows = list(reader)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TrackFileError(f"{fn}: not a readable CSV file ({exc})") from None
    for required in ("x", "y"):
        if required not in cols:
            raise TrackFileError(f"{fn}: missing column {required!r} (found: {', '.join(cols) or 'none'})")
    if len(rows) < 2:
        raise TrackFileError(f"{fn}: a track needs at least 2 rows, found {len(rows)}")
    data: dict[str, list] = {c: [] for c in ("x", "y", "speed", "half_width", "section")}
    for row_no, raw in enumerate(rows, start=2):  # row 1 is the header
        row = {k.strip(): (v.strip() if isinstance(v, str) else v) for k, v in raw.items() if k}
        for col in ("x", "y", "speed", "half_width"):
            if col not in cols:
                continue
            text = row.get(col)
            try:
                value = float(text)
            except (TypeError, ValueError):
                raise TrackFileError(
                    f"{fn}: row {row_no}, column {col!r}: {text!r} is not a number"
                ) from None
            if not np.isfinite(value):
                raise TrackFileError(f"{fn}: row {row_no}, column {col!r}: value {text!r} is not finite")
            if col == "speed" and not 0.0 < value < 70.0:
                raise TrackFileError(f"{fn}: row {row_no}, column 'speed': {value} m/s is outside (0, 70)")
            if col == "half_width" and value <= 0.0:
                raise TrackFileError(f"{fn}: row {row_no}, column 'half_width': {value} m must be positive")
            data[col].append(value)
        if "section" in cols:
            data["section"].append(row.get("section") or "")
    x, y = np.array(data["x"]), np.array(data["y"])
    step = np.hypot(np.diff(x), np.diff(y))
    if np.any(step < 1e-6):
        bad = int(np.argmax(step < 1e-6)) + 3
        raise TrackFileError(f"{fn}: row {bad} repeats the previous waypoint")
    if np.any(step > 50.0):
        bad = int(np.argmax(step > 50.0)) + 3
        raise TrackFileError(
            f"{fn}: row {bad} is {step[bad - 3]:.1f} m from the previous waypoint (max 50 m: the spline "
            "between waypoints further apart does not follow a road; add points in between)"
        )
    return Path.from_points(
        x,
        y,
        speed=np.array(data["speed"]) if data["speed"] else None,
        section=np.array(data["section"]) if data["section"] else None,
        half_width=np.array(data["half_width"]) if data["half_width"] else None,
        name=fn.stem,
        smooth=smooth,
    )


def write_track_csv(path: Path, filename: str | FsPath, every: int = 10) -> None:
    """Write a path as waypoints (every `every`-th sample) with speed, section and half_width."""
    idx = np.arange(0, len(path), every)
    with open(filename, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["x", "y", "speed", "section", "half_width"])
        for i in idx:
            w.writerow(
                [
                    f"{path.x[i]:.4f}",
                    f"{path.y[i]:.4f}",
                    f"{path.speed[i]:.3f}",
                    path.sections[path.section[i]],
                    f"{path.half_width[i]:.3f}",
                ]
            )
