"""The log schema and its validation (docs/log-format.md).

A log is a set of multi-rate streams, each with its own time column `t` [s]. Three streams are required,
in SI units and REP-145 conventions (body frame x forward, y left, z up):

  imu       t, yaw_rate [rad/s], accel_x [m/s^2], accel_y [m/s^2]
  speed     t, speed [m/s]
  steering  t, angle [rad] (front wheels, left positive)

`control`, `truth` and any other stream are optional; their columns must be finite numbers (not strings
or booleans) and their clocks in order. The metadata must name the vehicle and give its wheelbase [m] and
steering limit [rad], which both the features and the unit checks need.

`validate_log` never changes a log silently: it raises `LogValidationError` listing every problem with the
file, the field and the row, or (with `repair=True`) applies only the repairs it can make exactly and lists
them in the returned `ValidationReport`. Gaps are not errors; they are listed in the report (the features
never bridge them, see llpl.data.features).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from llpl.data.features import GAP_PERIODS
from llpl.types import Log

FORMAT_VERSION = 1  # the newest log format this code reads

# stream -> {channel: unit}; `t` [s] is implied for every stream
REQUIRED: dict[str, dict[str, str]] = {
    "imu": {"yaw_rate": "rad/s", "accel_x": "m/s^2", "accel_y": "m/s^2"},
    "speed": {"speed": "m/s"},
    "steering": {"angle": "rad"},
}
REQUIRED_META = ("vehicle", "wheelbase", "steer_max")

# physical plausibility bounds for a road vehicle
SPEED_MIN = -1.0  # slow reversing is allowed [m/s]
SPEED_MAX = 80.0  # [m/s]
YAW_RATE_MAX = 3.0  # [rad/s]
ACCEL_MAX = 30.0  # [m/s^2], about 3 g: beyond crash levels for a tyre-limited car
STEER_DEGREES = 1.2  # a steering angle above this [rad] (69 deg) is almost surely in degrees
STEER_MARGIN = 1.05  # tolerated excess over the vehicle's steer_max (sensor noise, bias)
WHEELBASE_RANGE = (0.3, 15.0)  # [m]: from a 1:10 model car to a long bus
STEER_MAX_RANGE = (0.05, 1.5)  # [rad]
LATERAL_ACCEL_MAX = 20.0  # |v r| above this [m/s^2] means yaw rate in deg/s (or speed in km/h)
# the logged front-wheel angle against the kinematic one, L r / v, in turns: understeer makes a car steer
# up to about twice the kinematic angle (more only on ice); outside these bounds the angle is not the
# front wheel's in rad (a steering-wheel angle, degrees, a scale applied twice) or its sign is flipped
STEER_KINEMATIC_RANGE = (0.25, 6.0)
MAX_PERIOD = 1.0  # a required stream sampled slower than this [s] is not a driving log (or not seconds)
G = 9.81  # [m/s^2]
MAX_LISTED = 12  # problems spelled out in an error message


@dataclass(frozen=True)
class Issue:
    """One problem: where (stream, field, row) and what. `row` is the row within the stream; `file_row`
    the row in the file (the Parquet file's row in long format, a CSV file's line), when known. A problem
    in no stream's row (a CSV cell that is not a number) has a `file_row` alone."""

    stream: str | None
    field: str | None
    row: int | None
    message: str
    file_row: int | None = None
    scope: str = "metadata"  # what `field` names when there is no stream (metadata key, CSV column)

    def where(self) -> str:
        parts = []
        if self.stream is not None:
            parts.append(f"{self.stream}.{self.field}" if self.field else f"stream '{self.stream}'")
        elif self.field is not None:
            parts.append(f"{self.scope} '{self.field}'")
        if self.row is not None:
            parts.append(
                f"row {self.row}" + (f" (file row {self.file_row})" if self.file_row is not None else "")
            )
        elif self.file_row is not None:
            parts.append(f"file row {self.file_row}")
        return ", ".join(parts)

    def __str__(self) -> str:
        w = self.where()
        return f"{w}: {self.message}" if w else self.message


class LogValidationError(ValueError):
    """A log that does not follow the schema. `issues` lists every problem found; the message names the
    file and, for each problem, the stream.field and row."""

    def __init__(self, source: str, issues: list[Issue]):
        self.source = str(source)
        self.issues = list(issues)
        lines = [str(i) for i in self.issues[:MAX_LISTED]]
        if len(self.issues) > MAX_LISTED:
            lines.append(f"... and {len(self.issues) - MAX_LISTED} more")
        n = len(self.issues)
        head = f"{self.source}: invalid log ({n} problem{'s' if n != 1 else ''})"
        super().__init__(head + ":\n  " + "\n  ".join(lines))


@dataclass(frozen=True)
class Gap:
    stream: str
    row: int  # first row after the gap
    t_start: float  # last stamp before the gap [s]
    t_end: float  # first stamp after it [s]

    @property
    def duration(self) -> float:
        return self.t_end - self.t_start


@dataclass
class ValidationReport:
    """What validation found in a log that passed: rates, spans, gaps, repairs made, warnings."""

    source: str
    rates: dict[str, float] = field(default_factory=dict)  # median sample rate per stream [Hz]
    spans: dict[str, tuple[float, float]] = field(default_factory=dict)  # first and last stamp [s]
    gaps: list[Gap] = field(default_factory=list)
    repairs: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "source": self.source,
            "rates": self.rates,
            "spans": {k: list(v) for k, v in self.spans.items()},
            "gaps": [
                {"stream": g.stream, "row": g.row, "t_start": g.t_start, "t_end": g.t_end} for g in self.gaps
            ],
            "repairs": list(self.repairs),
            "warnings": list(self.warnings),
        }


# ------------------------------------------------------------------------------------------- pure checks
def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def _check_metadata(meta: dict) -> list[Issue]:
    issues = []
    for key in REQUIRED_META:
        if key not in meta or meta[key] is None:
            issues.append(Issue(None, key, None, "missing (vehicle name, wheelbase [m], steer_max [rad])"))
    for key, (lo, hi), unit in (
        ("wheelbase", WHEELBASE_RANGE, "m"),
        ("steer_max", STEER_MAX_RANGE, "rad"),
    ):
        if key not in meta or meta[key] is None:
            continue
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            issues.append(Issue(None, key, None, f"must be a finite number [{unit}], got {v!r}"))
        elif not lo <= v <= hi:
            hint = " (degrees instead of rad?)" if key == "steer_max" and v > hi else ""
            issues.append(Issue(None, key, None, f"{v} {unit} is outside [{lo}, {hi}]{hint}"))
    version = meta.get("format_version", FORMAT_VERSION)
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        # llpl has only ever written the integer: "1", 1.0 or True are not its logs
        message = f"{version!r} is not a format version (llpl writes the integer {FORMAT_VERSION})"
        issues.append(Issue(None, "format_version", None, message))
    elif version > FORMAT_VERSION:
        message = f"{version!r} is newer than this llpl reads ({FORMAT_VERSION})"
        issues.append(Issue(None, "format_version", None, message))
    rates = meta.get("rates")
    if rates is not None and not isinstance(rates, dict):
        issues.append(Issue(None, "rates", None, f"must be an object {{stream: rate [Hz]}}, got {rates!r}"))
    elif rates:
        for name, hz in rates.items():
            if isinstance(hz, bool) or not isinstance(hz, int | float) or not (math.isfinite(hz) and hz > 0):
                message = f"the rate of stream {name!r} must be a finite number > 0 [Hz], got {hz!r}"
                issues.append(Issue(None, "rates", None, message))
    return issues


def _same_as_previous(stream: dict, i: int) -> bool:
    """Row i equals row i - 1 in every column (NaN equal to NaN, in float columns only: isnan takes no
    strings)."""
    return all(np.array_equal(v[i], v[i - 1], equal_nan=v.dtype.kind in "fc") for v in stream.values())


def _check_clock(name: str, t: np.ndarray, rows, repair: bool, stream: dict, report: ValidationReport):
    """Finite, strictly increasing stamps. With `repair`, duplicated stamps are dropped when every one of
    them is an exact duplicate of the row before; returns the (possibly repaired) stream, its file rows
    (`rows` without the dropped ones, so later messages name the right file row) and the issues."""
    issues = []
    bad = ~np.isfinite(t)
    if bad.any():
        i = _first(bad)
        return stream, rows, [Issue(name, "t", i, f"timestamp is {t[i]}", _row(rows, i))]
    dup = np.flatnonzero(np.diff(t) == 0) + 1  # second row of each equal pair
    if len(dup):
        same = np.array([_same_as_previous(stream, int(i)) for i in dup])
        if not same.all():  # the first that a repair cannot drop
            i = int(dup[np.argmin(same)])
            message = f"duplicated timestamp {t[i]:.6f} s: same timestamp, different values"
            return stream, rows, [Issue(name, "t", i, message, _row(rows, i))]
        if not repair:
            i = int(dup[0])
            message = (
                f"duplicated timestamp {t[i]:.6f} s: exact duplicate of the previous row ({len(dup)} such "
                "rows; read with repair=True, or --repair of `llpl import csv|rosbag`, `train` or `evolve`, "
                "to drop exact duplicates)"
            )
            return stream, rows, [Issue(name, "t", i, message, _row(rows, i))]
        keep = np.ones(len(t), dtype=bool)
        keep[dup] = False
        stream = {k: v[keep] for k, v in stream.items()}
        rows = None if rows is None else np.asarray(rows)[keep]
        report.repairs.append(
            f"{name}: dropped {len(dup)} exactly duplicated row(s) (first: row {int(dup[0])}, "
            f"t = {t[dup[0]]:.6f} s)"
        )
        t = stream["t"]
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        issues.append(
            Issue(name, "t", i, f"timestamp goes backwards: {t[i - 1]:.6f} -> {t[i]:.6f} s", _row(rows, i))
        )
    return stream, rows, issues


def _row(rows, i):
    return None if rows is None or i is None else int(rows[i])


def _check_values(name: str, stream: dict, rows, meta: dict) -> list[Issue]:
    issues = []
    for ch, v in stream.items():
        if ch == "t":
            continue
        if v.dtype.kind not in "fiu":  # booleans and strings are not numbers, in any stream
            issues.append(Issue(name, ch, None, f"wrong dtype {v.dtype} (expected a number)"))
            continue
        if v.dtype.kind == "f":
            bad = ~np.isfinite(v)
            if bad.any():
                i = _first(bad)
                issues.append(
                    Issue(name, ch, i, f"value is {v[i]} ({int(bad.sum())} such rows)", _row(rows, i))
                )
    if issues or name not in REQUIRED:
        return issues

    def bound(ch, mask, msg):
        if mask.any():
            i = _first(mask)
            issues.append(Issue(name, ch, i, msg.format(v=stream[ch][i], n=int(mask.sum())), _row(rows, i)))

    if name == "speed":
        v = stream["speed"]
        bound("speed", v < SPEED_MIN, f"speed {{v:.3f}} m/s below {SPEED_MIN} m/s ({{n}} rows)")
        bound(
            "speed",
            v > SPEED_MAX,
            f"speed {{v:.3f}} m/s above {SPEED_MAX} m/s (km/h instead of m/s?) ({{n}} rows)",
        )
    elif name == "imu":
        r = stream["yaw_rate"]
        bound(
            "yaw_rate",
            np.abs(r) > YAW_RATE_MAX,
            f"yaw rate {{v:.3f}} rad/s, |yaw rate| above {YAW_RATE_MAX} rad/s (deg/s instead of rad/s?) "
            "({n} rows)",
        )
        for ch in ("accel_x", "accel_y"):
            bound(
                ch,
                np.abs(stream[ch]) > ACCEL_MAX,
                f"{ch} {{v:.3f}} m/s^2, |{ch}| above {ACCEL_MAX} m/s^2 ({{n}} rows)",
            )
    elif name == "steering":
        a = np.abs(stream["angle"])
        limit = meta.get("steer_max")
        if (a > STEER_DEGREES).any():
            bound(
                "angle",
                a > STEER_DEGREES,
                f"angle {{v:.3f}} rad, |angle| above {STEER_DEGREES} rad (degrees?) ({{n}} rows)",
            )
        elif isinstance(limit, int | float) and STEER_MAX_RANGE[0] <= limit <= STEER_MAX_RANGE[1]:
            bound(
                "angle",
                a > STEER_MARGIN * limit,
                f"angle {{v:.3f}} rad, |angle| above the vehicle's steer_max {limit:.3f} rad ({{n}} rows)",
            )
    return issues


def _check_steering_scale(imu: dict, v: np.ndarray, steering: dict, wheelbase: float) -> list[Issue]:
    """The steering angle against the kinematic front-wheel angle L r / v in turns (speed > 3 m/s, a
    kinematic angle above 0.5 deg, at least 1 s of such samples at 100 Hz): the slope of the one on the
    other must lie within STEER_KINEMATIC_RANGE. A constant factor (16 for a steering-wheel angle, 57 for
    degrees, 1/16 for a ratio applied twice) or a flipped sign is unmistakable there, small or large the
    angles. Called only once the metadata and the streams passed their own checks."""
    moving = v > 3.0
    kinematic = np.zeros_like(v)
    kinematic[moving] = wheelbase * imu["yaw_rate"][moving] / v[moving]
    turning = moving & (np.abs(kinematic) > math.radians(0.5))
    if turning.sum() < 100:
        return []
    delta = np.interp(imu["t"][turning], steering["t"], steering["angle"])
    k = kinematic[turning]
    slope = float(np.dot(delta, k) / np.dot(k, k))
    lo, hi = STEER_KINEMATIC_RANGE
    if lo <= slope <= hi:
        return []
    if slope < 0:
        what = "its sign is flipped (left turns positive)?"
    elif slope > hi:
        what = "a steering-wheel angle (divide by the steering ratio: `scale` 1/ratio) or degrees, not rad?"
    else:
        what = "a scale applied twice, or the steering ratio applied to a front-wheel angle?"
    return [
        Issue(
            "steering",
            "angle",
            None,
            f"the steering angle is about {slope:.3g} x the kinematic front-wheel angle wheelbase x yaw "
            f"rate / speed in turns, expected 1 to 2: {what}",
        )
    ]


def _check_cross_streams(streams: dict, meta: dict) -> list[Issue]:
    """Unit checks that need two streams: lateral acceleration against speed x yaw rate (a_y = v r in
    steady cornering, so a slope near 1/g means the IMU reports g; a huge |v r| means deg/s or km/h), and
    the steering angle against the kinematic one (`_check_steering_scale`)."""
    issues = []
    imu, spd = streams["imu"], streams["speed"]
    v = np.interp(imu["t"], spd["t"], spd["speed"])
    vr = v * imu["yaw_rate"]  # (N,) centripetal acceleration [m/s^2]
    big = np.abs(vr) > LATERAL_ACCEL_MAX
    if big.mean() > 0.01:
        i = _first(big)
        issues.append(
            Issue(
                "imu",
                "yaw_rate",
                i,
                f"speed x yaw rate = {vr[i]:.1f} m/s^2 in {100 * big.mean():.0f}% of rows: yaw rate in deg/s "
                "or speed in km/h?",
            )
        )
        return issues
    turning = np.abs(vr) > 0.5  # enough lateral excitation to tell the units apart
    if turning.sum() >= 50:
        ay = imu["accel_y"][turning]
        slope = float(np.dot(ay, vr[turning]) / np.dot(vr[turning], vr[turning]))
        for lo, hi, what in (
            (0.5 / G, 2.0 / G, "acceleration in g instead of m/s^2?"),
            (0.7 / 3.6, 1.4 / 3.6, "speed in km/h instead of m/s?"),
            (-1.4, -0.7, "one axis is flipped (REP-145: y left, z up)?"),
            # anything else far from 1: channels swapped (accel_x or the yaw rate in accel_y) or mixed up
            (-math.inf, 0.5, "axes or channels swapped (accel_x/accel_y, yaw_rate/accel_y)?"),
            (2.0, math.inf, "axes or channels swapped (accel_x/accel_y, yaw_rate/accel_y)?"),
        ):
            if lo < slope < hi:
                issues.append(
                    Issue(
                        "imu",
                        "accel_y",
                        None,
                        f"accel_y is about {slope:.3f} x (speed x yaw rate), expected 1 in cornering: {what}",
                    )
                )
                break  # the first (most specific) explanation only
    if not issues:
        issues += _check_steering_scale(imu, v, streams["steering"], meta["wheelbase"])
    return issues


def find_gaps(name: str, t: np.ndarray) -> list[Gap]:
    """Gaps: consecutive stamps further apart than GAP_PERIODS nominal (median) periods."""
    if len(t) < 3:
        return []
    d = np.diff(t)
    limit = GAP_PERIODS * float(np.median(d))
    idx = np.flatnonzero(d > limit)
    return [Gap(name, int(i) + 1, float(t[i]), float(t[i + 1])) for i in idx]


# ------------------------------------------------------------------------------------------- validation
def validate_log(
    log: Log, source: str = "<log>", repair: bool = False, rows: dict[str, np.ndarray] | None = None
) -> tuple[Log, ValidationReport]:
    """Check a log against the schema; return it (repaired if `repair`, as a new Log) and the report.

    `rows` maps each stream to the file row of each of its rows, so messages can point into the file.
    Raises LogValidationError listing every problem found.
    """
    report = ValidationReport(str(source))
    issues = _check_metadata(log.meta)
    streams: dict[str, dict[str, np.ndarray]] = {}
    incomplete = set()
    for name, required in REQUIRED.items():
        if name not in log.streams:
            issues.append(
                Issue(name, None, None, f"required stream missing (columns t, {', '.join(required)})")
            )
            continue
        missing = [ch for ch in ("t", *required) if ch not in log.streams[name]]
        if missing:
            incomplete.add(name)
        for ch in missing:
            unit = required.get(ch, "s")
            issues.append(Issue(name, ch, None, f"required column missing [{unit}]"))
    for name, stream in log.streams.items():
        if name in incomplete:
            continue
        if "t" not in stream:
            if name not in REQUIRED:
                issues.append(Issue(name, "t", None, "stream has no time column"))
            continue
        stream = {k: np.asarray(v) for k, v in stream.items()}
        lengths = {k: len(v) for k, v in stream.items()}
        if len(set(lengths.values())) > 1:
            issues.append(Issue(name, None, None, f"columns differ in length: {lengths}"))
            continue
        srows = None if rows is None else rows.get(name)
        t = stream["t"]
        if t.dtype.kind not in "fiu":
            issues.append(Issue(name, "t", None, f"wrong dtype {t.dtype} (expected seconds as a float)"))
            continue
        stream["t"] = t = t.astype(np.float64)
        value_issues = _check_values(name, stream, srows, log.meta)
        stream, srows, clock_issues = _check_clock(name, t, srows, repair, stream, report)
        issues += value_issues + clock_issues
        t = stream["t"]
        if name in REQUIRED and len(t) < 2:  # counted after a repair, which may drop rows
            issues.append(Issue(name, None, None, f"{len(t)} sample(s); a stream needs at least 2"))
            continue
        if value_issues or clock_issues:
            continue
        if len(t) >= 2:  # stamps strictly increase here: the period is > 0
            period = float(np.median(np.diff(t)))
            if name in REQUIRED and period > MAX_PERIOD:
                issues.append(
                    Issue(
                        name,
                        "t",
                        None,
                        f"median sample period {period:.3g} s: timestamps not in seconds (ms, ns?) or the "
                        f"stream is far too slow",
                    )
                )
            report.rates[name] = 1.0 / period
            report.spans[name] = (float(t[0]), float(t[-1]))
            report.gaps += find_gaps(name, t)
        streams[name] = stream
    if not issues:
        spans = [report.spans[n] for n in REQUIRED]
        if max(s[0] for s in spans) >= min(s[1] for s in spans):
            issues.append(
                Issue(
                    None,
                    None,
                    None,
                    "the imu, speed and steering streams do not overlap in time: "
                    + ", ".join(
                        f"{n} [{a:.3f}, {b:.3f}] s" for n, (a, b) in zip(REQUIRED, spans, strict=True)
                    ),
                )
            )
        else:
            issues += _check_cross_streams(streams, log.meta)
    declared = log.meta.get("rates")
    if isinstance(declared, dict):  # its values were checked with the metadata
        clean = not issues
        for name, hz in declared.items():
            if name not in log.streams:
                have = ", ".join(log.streams)
                issues.append(Issue(None, "rates", None, f"names stream {name!r}, not in the log ({have})"))
            elif clean and name in report.rates:
                ratio = report.rates[name] / hz
                if not 0.67 < ratio < 1.5:
                    issues.append(
                        Issue(
                            name,
                            "t",
                            None,
                            f"metadata says {hz} Hz but the stamps are at {report.rates[name]:.3g} Hz",
                        )
                    )
    if issues:
        raise LogValidationError(source, issues)
    for g in report.gaps:
        report.warnings.append(
            f"{g.stream}: gap of {g.duration:.3f} s after t = {g.t_start:.3f} s (between rows {g.row - 1} "
            f"and {g.row})"
        )
    return Log(streams, dict(log.meta)), report


def check_log(log: Log, source: str = "<log>", repair: bool = False) -> Log:
    """Validate an in-memory log (e.g. one just imported); return it with the report under
    meta['validation']. Raises LogValidationError."""
    out, report = validate_log(log, source, repair)
    out.meta["validation"] = report.to_dict()
    return out
