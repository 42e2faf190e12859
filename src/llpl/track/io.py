"""Tracks from CSV files: columns x, y [m], optional speed [m/s], section (a label), half_width [m]."""

from __future__ import annotations

import csv
import math
from pathlib import Path as FsPath

import numpy as np

from llpl.track.path import MAX_SPEED, Path

TURN_BACK = 170.0  # [deg] a turn this sharp between consecutive segments: waypoints out of order
# [1/m] a path curvature beyond this (a radius under 1 m; a car's tightest is about 0.2-0.3 1/m) is not a
# road but waypoints that zig-zag: noise, or points too close for their scatter
KAPPA_MAX = 1.0


class TrackFileError(ValueError):
    """A track CSV that cannot be used; the message names the file, the row and the column."""


def read_track_csv(filename: str | FsPath) -> Path:
    """A track from a CSV file of waypoints (UTF-8, a byte-order mark allowed). A row is named by its line
    in the file (1: the header, blank lines counted); each row has one cell per header column."""
    fn = FsPath(filename)
    if not fn.exists():
        raise TrackFileError(f"{fn}: no such track file (expected 'dlc', 'curved-road' or a CSV path)")
    try:
        with open(fn, newline="", encoding="utf-8-sig") as fh:  # -sig: the BOM a spreadsheet writes
            reader = csv.reader(fh)
            cols = [c.strip() for c in next(reader, [])]
            # (line, cells); blank lines skipped, also those of only spaces
            rows = [(reader.line_num, cells) for cells in reader if any(c.strip() for c in cells)]
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TrackFileError(f"{fn}: not a readable CSV file ({exc})") from None
    twice = [c for c in dict.fromkeys(cols) if c and cols.count(c) > 1]
    if twice:
        raise TrackFileError(f"{fn}: column {twice[0]!r} appears twice in the header")
    for required in ("x", "y"):
        if required not in cols:
            raise TrackFileError(f"{fn}: missing column {required!r} (found: {', '.join(cols) or 'none'})")
    if len(rows) < 2:
        raise TrackFileError(f"{fn}: a track needs at least 2 rows, found {len(rows)}")
    data: dict[str, list] = {c: [] for c in ("x", "y", "speed", "half_width", "section")}
    for row_no, cells in rows:
        if len(cells) != len(cols):
            raise TrackFileError(
                f"{fn}: row {row_no} has {len(cells)} cells, the header {len(cols)} (a cell too many or "
                "missing?)"
            )
        row = {k: v.strip() for k, v in zip(cols, cells, strict=True)}
        for col in ("x", "y", "speed", "half_width"):
            if col not in cols:
                continue
            text = row[col]
            try:
                value = float(text)
            except ValueError:
                raise TrackFileError(
                    f"{fn}: row {row_no}, column {col!r}: {text!r} is not a number"
                ) from None
            if not np.isfinite(value):
                raise TrackFileError(f"{fn}: row {row_no}, column {col!r}: value {text!r} is not finite")
            if col == "speed" and not 0.0 < value < MAX_SPEED:
                raise TrackFileError(
                    f"{fn}: row {row_no}, column 'speed': {value} m/s is outside (0, {MAX_SPEED:g})"
                )
            if col == "half_width" and value <= 0.0:
                raise TrackFileError(f"{fn}: row {row_no}, column 'half_width': {value} m must be positive")
            data[col].append(value)
        if "section" in cols:
            data["section"].append(row["section"])
    lines = [row_no for row_no, _ in rows]
    x, y = np.array(data["x"]), np.array(data["y"])
    dx, dy = np.diff(x), np.diff(y)
    step = np.hypot(dx, dy)
    if np.any(step < 1e-6):
        raise TrackFileError(
            f"{fn}: row {lines[int(np.argmax(step < 1e-6)) + 1]} repeats the previous waypoint"
        )
    if np.any(step > 50.0):
        k = int(np.argmax(step > 50.0))
        raise TrackFileError(
            f"{fn}: row {lines[k + 1]} is {step[k]:.1f} m from the previous waypoint (max 50 m: the spline "
            "between waypoints further apart does not follow a road; add points in between)"
        )
    cos_turn = (dx[:-1] * dx[1:] + dy[:-1] * dy[1:]) / (step[:-1] * step[1:])
    back = np.flatnonzero(cos_turn < math.cos(math.radians(TURN_BACK)))
    if back.size:
        k = int(back[0])
        turn = math.degrees(math.acos(max(-1.0, float(cos_turn[k]))))
        raise TrackFileError(
            f"{fn}: row {lines[k + 2]} turns back by {turn:.0f} deg from the segment before it (waypoints "
            "out of order? a hairpin needs waypoints around it)"
        )
    try:
        path = Path.from_points(
            x,
            y,
            speed=np.array(data["speed"]) if data["speed"] else None,
            section=np.array(data["section"]) if data["section"] else None,
            half_width=np.array(data["half_width"]) if data["half_width"] else None,
            name=fn.stem,
        )
    except ValueError as exc:
        raise TrackFileError(f"{fn}: {exc}") from None
    worst = int(np.argmax(np.abs(path.kappa)))
    if abs(path.kappa[worst]) > KAPPA_MAX:  # the MPC's and Stanley's feed-forward would steer by it
        k = abs(float(path.kappa[worst]))
        near = lines[min(int(np.searchsorted(np.concatenate([[0.0], np.cumsum(step)]), path.s[worst])),
                         len(lines) - 1)]  # fmt: skip
        raise TrackFileError(
            f"{fn}: the path through the waypoints curves at {k:.3g} 1/m (a radius of {1 / k:.2g} m) near "
            f"row {near}, more than {KAPPA_MAX:g} 1/m: no car turns that tightly; the waypoints zig-zag "
            "(noise?): smooth them, or leave out points closer together than their scatter"
        )
    return path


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
