"""Importers: CSV files with a declared column mapping, and ROS 1 / ROS 2 bags through `rosbags`.

Both return a `Log` that has passed `check_log` (llpl.data.schema), with an `import` entry in its metadata
saying where every stream came from and what was converted. Units are never guessed: a CSV mapping must
name the unit of every required channel (a channel of an optional stream is converted where it names one,
else taken as it is), and bags are taken to follow REP-103/145 (SI units, x forward, y left).
See docs/log-format.md for the mapping format and examples.
"""

from __future__ import annotations

import difflib
import json
import math
from pathlib import Path as FsPath

import numpy as np

from llpl.data.schema import REQUIRED, Issue, LogValidationError, validate_log
from llpl.types import Log

# unit name -> factor to SI, per SI unit
UNITS: dict[str, dict[str, float]] = {
    "s": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "rad/s": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "m/s^2": {"m/s^2": 1.0, "g": 9.80665},
    "m/s": {"m/s": 1.0, "km/h": 1.0 / 3.6, "mph": 0.44704},
    "rad": {"rad": 1.0, "deg": math.pi / 180.0},
}
# SI unit of every channel a mapping may fill; other channels of optional streams keep their values
CHANNEL_UNITS = {f"{s}.{c}": u for s, chans in REQUIRED.items() for c, u in chans.items()}


def _vehicle_meta(vehicle_meta: dict | None) -> dict:
    meta = dict(vehicle_meta or {})
    if "preset" in meta:  # fill wheelbase and steer_max from a CommonRoad parameter set
        from llpl.vehicle import load_vehicle

        v = load_vehicle(meta.pop("preset"))
        meta = {"vehicle": v.name, "wheelbase": v.wheelbase, "steer_max": v.steer_max, **meta}
    return meta


def _ragged_line(fn: FsPath, delimiter: str) -> int | None:
    """The first line (1: the header) with another number of cells than the header; None: none (or the
    file cannot be read as text). Only on the error path: pyarrow's parse error names no line."""
    try:
        with open(fn, encoding="utf-8", errors="replace") as f:
            width = None
            for number, line in enumerate(f, 1):
                cells = line.rstrip("\r\n").count(delimiter) + 1
                if width is None:
                    width = cells
                elif cells != width and line.strip():
                    return number
    except OSError:
        pass
    return None


def _finish(streams, meta, source, rows=None, repair=False) -> Log:
    log, report = validate_log(Log(streams, meta), source, repair, rows)
    log.meta["validation"] = report.to_dict()
    return log


# ------------------------------------------------------------------------------------------------- CSV
MAPPING_KEYS = ("time", "channels", "delimiter")
SPEC_KEYS = ("column", "unit", "scale", "offset")


def load_mapping(mapping: dict | str | FsPath) -> dict:
    """A mapping as a dict, or read from a JSON file."""
    if isinstance(mapping, dict):
        return mapping
    if not isinstance(mapping, str | FsPath):
        raise ValueError(f"mapping: a dict or a JSON file's path, got {type(mapping).__name__}")
    fn = FsPath(mapping)
    try:
        return json.loads(fn.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{fn}: cannot read the column mapping: {exc}") from exc


def _number(where: str, spec: dict, key: str, default: float) -> float:
    value = spec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"mapping {where}: {key!r} must be a finite number, got {value!r}")
    return float(value)


def _conversion(where: str, spec, si: str | None) -> tuple[str, float, float]:
    """(column, factor, offset [SI]) of one entry {"column", "unit", "scale", "offset"} of a mapping, checked:
    a malformed entry is a ValueError("mapping <where>: ..."). `si`: the SI unit of a required channel, whose
    `unit` must be given; None for a channel of an optional stream, whose `unit`, where given, converts it
    to the SI unit of that quantity (deg/s to rad/s), and whose numbers are taken as they are without one."""
    if not isinstance(spec, dict) or not isinstance(spec.get("column"), str) or not spec["column"]:
        raise ValueError(f"mapping {where}: needs {{'column': NAME, 'unit': UNIT}}, got {spec!r}")
    unknown = [k for k in spec if k not in SPEC_KEYS]
    if unknown:
        raise ValueError(f"mapping {where}: unknown key(s) {', '.join(map(repr, unknown))} "
                         f"(known: {', '.join(SPEC_KEYS)})")  # fmt: skip
    unit = spec.get("unit")
    if unit is not None and not isinstance(unit, str):
        raise ValueError(f"mapping {where}: unit must be a name such as 'deg/s', got {unit!r}")
    if si is not None:
        if unit is None:
            raise ValueError(f"mapping {where}: 'unit' missing; declare it (one of {', '.join(UNITS[si])})")
        if unit not in UNITS[si]:
            raise ValueError(f"mapping {where}: unit {unit!r} is not one of {', '.join(UNITS[si])}")
    elif unit is not None:
        si = next((k for k, units in UNITS.items() if unit in units), None)
        if si is None:
            known = ", ".join(u for units in UNITS.values() for u in units)
            raise ValueError(f"mapping {where}: unit {unit!r} is not one llpl converts ({known}); leave "
                             "'unit' out to take the numbers as they are")  # fmt: skip
    scale = _number(where, spec, "scale", 1.0)  # e.g. 1 / steering ratio, or -1 for a flipped axis
    if scale == 0.0:
        raise ValueError(f"mapping {where}: 'scale' 0 would make every value 0")
    offset = _number(where, spec, "offset", 0.0)  # [SI], added after the conversion
    return spec["column"], (1.0 if unit is None else UNITS[si][unit]) * scale, offset


def _parse_mapping(m) -> tuple[tuple[str, float, float], dict[str, tuple[str, float, float]], str]:
    """The time conversion, the channel conversions and the delimiter of a mapping, every entry checked:
    ValueError("mapping <key>: ...") for anything malformed, a typo of a required channel included."""
    if not isinstance(m, dict):
        raise ValueError(f"mapping: must be a JSON object with 'time' and 'channels', got {m!r:.60}")
    unknown = [k for k in m if k not in MAPPING_KEYS]
    if unknown:
        raise ValueError(f"mapping: unknown key(s) {', '.join(map(repr, unknown))} "
                         f"(known: {', '.join(MAPPING_KEYS)})")  # fmt: skip
    if "time" not in m or "channels" not in m:
        raise ValueError("mapping: needs 'time' and 'channels'")
    spec = m["channels"]
    if not isinstance(spec, dict) or not spec:
        example = "{'imu.yaw_rate': {'column': ..., 'unit': ...}, ...}"
        raise ValueError(f"mapping channels: needs an object {example}, got {spec!r:.60}")
    delimiter = m.get("delimiter", ",")
    if not isinstance(delimiter, str) or len(delimiter) != 1 or delimiter in '\r\n"':
        raise ValueError(f"mapping delimiter: one character such as ',' or ';', got {delimiter!r}")
    channels = {}
    for key, entry in spec.items():
        stream, _, ch = key.partition(".") if isinstance(key, str) else ("", "", "")
        if not stream or not ch or "." in ch:
            raise ValueError(f"mapping channel {key!r}: name it stream.channel (e.g. imu.yaw_rate)")
        if ch == "t":
            raise ValueError(f"mapping channel {key!r}: t is the time column, which 'time' maps")
        if key in CHANNEL_UNITS:
            channels[key] = _conversion(key, entry, CHANNEL_UNITS[key])
        elif near := [k for k in difflib.get_close_matches(key, CHANNEL_UNITS, cutoff=0.8) if k not in spec]:
            # close to a required channel the mapping lacks: a typo (imu.accel_z beside imu.accel_y is not)
            raise ValueError(f"mapping channel {key!r} is not one llpl knows: did you mean {near[0]!r}?")
        else:  # optional streams: converted where a unit is declared, else taken as they are
            channels[key] = _conversion(key, entry, None)
    return _conversion("time", m["time"], "s"), channels, delimiter


def _data_lines(fn: FsPath, n: int) -> np.ndarray | None:
    """The line (1: the header) of each of the CSV's n data rows, counting the blank lines the parser skips;
    None where the count does not come out at n, so no message names a wrong line."""
    with open(fn, encoding="utf-8", errors="replace") as f:
        lines = [number for number, line in enumerate(f, 1) if line.strip("\r\n")]
    return np.asarray(lines[1:], dtype=np.int64) if len(lines) == n + 1 else None


def import_csv(
    file: str | FsPath, mapping: dict | str | FsPath, vehicle_meta: dict | None = None, repair: bool = False
) -> Log:
    """A CSV with a time column and one column per channel (multi-rate: a stream's rows are those where
    all its columns are filled). `mapping` (dict or JSON file) says which column is which, in which unit:

        {"time": {"column": "stamp", "unit": "s"},
         "channels": {"imu.yaw_rate": {"column": "gz", "unit": "deg/s"},
                      "imu.accel_x": {"column": "ax", "unit": "g"}, "imu.accel_y": {...},
                      "speed.speed": {"column": "v", "unit": "km/h"},
                      "steering.angle": {"column": "sw", "unit": "deg", "scale": 0.0625}},
         "delimiter": ","}

    `vehicle_meta`: {"vehicle", "wheelbase" [m], "steer_max" [rad]} or {"preset": "bmw_320i"}.
    Rejected rows are named by their CSV line (1 = header, blank lines counted) as the "file row".
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    fn = FsPath(file)
    src = str(fn)
    m = load_mapping(mapping)
    try:
        (t_col, t_factor, t_offset), channels, delimiter = _parse_mapping(m)
    except ValueError as exc:  # name the file the mapping came from, or the CSV it was given for
        raise ValueError(f"{src if isinstance(mapping, dict) else mapping}: {exc}") from None
    if not fn.exists():
        raise LogValidationError(src, [Issue(None, None, None, "no such file")])
    try:
        table = pacsv.read_csv(
            fn,
            parse_options=pacsv.ParseOptions(delimiter=delimiter),
            # only an empty cell is "no sample"; a literal nan is a value (and validation rejects it)
            convert_options=pacsv.ConvertOptions(strings_can_be_null=True, null_values=[""]),
        )
    except (pa.ArrowInvalid, OSError) as exc:
        line = _ragged_line(fn, delimiter)
        where = f"line {line} has another number of cells than the header (truncated?): " if line else ""
        raise LogValidationError(src, [Issue(None, None, None, f"not a readable CSV: {where}{exc}")]) from exc
    needed = [t_col] + [c for c, _, _ in channels.values()]
    missing = [c for c in dict.fromkeys(needed) if c not in table.column_names]
    if missing:
        have = ", ".join(table.column_names)
        issues = [
            Issue(None, c, None, f"missing from the CSV (have: {have})", scope="CSV column") for c in missing
        ]
        raise LogValidationError(src, issues)
    twice = [c for c in dict.fromkeys(needed) if table.column_names.count(c) > 1]
    if twice:
        issues = [Issue(None, c, None, "appears twice in the header", 1, "CSV column") for c in twice]
        raise LogValidationError(src, issues)
    lines = _data_lines(fn, table.num_rows)

    def line(i: int) -> int | None:
        return None if lines is None else int(lines[i])

    def numeric(col: str) -> tuple[np.ndarray, np.ndarray]:
        """(values, filled) of a column; values are NaN where the cell is empty."""
        arr = table.column(col)
        filled = ~arr.is_null().to_numpy(zero_copy_only=False)
        if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
            values = arr.to_pylist()
            out = np.full(len(values), np.nan)
            for i, v in enumerate(values):
                if v is None:
                    continue
                try:
                    out[i] = float(v)
                except ValueError:
                    issue = Issue(None, col, None, f"{v!r} is not a number", line(i), "CSV column")
                    raise LogValidationError(src, [issue]) from None
            return out, filled
        if not (
            pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type) or pa.types.is_null(arr.type)
        ):
            issue = Issue(None, col, None, f"column type {arr.type} is not numeric", scope="CSV column")
            raise LogValidationError(src, [issue])
        return arr.to_numpy(zero_copy_only=False).astype(np.float64), filled

    t, present = numeric(t_col)
    if not present.all():
        i = int(np.flatnonzero(~present)[0])
        raise LogValidationError(src, [Issue(None, t_col, None, "time is empty", line(i), "CSV column")])
    t = t * t_factor + t_offset
    by_stream: dict[str, dict[str, tuple[np.ndarray, np.ndarray, str]]] = {}
    for key, (col, factor, offset) in channels.items():
        stream, ch = key.split(".")
        values, filled = numeric(col)
        by_stream.setdefault(stream, {})[ch] = (values * factor + offset, filled, col)
    streams, rows = {}, {}
    for stream, chans in by_stream.items():
        filled = np.column_stack([f for _, f, _ in chans.values()])
        rowmask = filled.all(axis=1)
        partial = filled.any(axis=1) & ~rowmask  # some of the stream's cells empty: an error, not a skip
        if partial.any():
            i = int(np.flatnonzero(partial)[0])
            empty = [c for (_, _, c), f in zip(chans.values(), filled[i], strict=True) if not f]
            message = f"column(s) {', '.join(empty)} empty (a line fills all of a stream's columns or none)"
            raise LogValidationError(src, [Issue(stream, None, None, message, line(i))])
        idx = np.flatnonzero(rowmask)
        streams[stream] = {"t": t[idx], **{ch: v[idx] for ch, (v, _, _) in chans.items()}}
        rows[stream] = None if lines is None else lines[idx]  # CSV line numbers
    meta = {
        **_vehicle_meta(vehicle_meta),
        "source": f"csv:{fn.name}",
        "import": {"file": src, "mapping": m},
    }
    return _finish(streams, meta, src, rows, repair)


# ------------------------------------------------------------------------------------------------- bags
# default field for a message type: (steering field, speed field)
DEFAULT_FIELDS: dict[str, tuple[str | None, str | None]] = {
    "std_msgs/msg/Float32": ("data", "data"),
    "std_msgs/msg/Float64": ("data", "data"),
    "geometry_msgs/msg/TwistStamped": (None, "twist.linear.x"),
    "geometry_msgs/msg/Twist": (None, "linear.x"),
    "nav_msgs/msg/Odometry": (None, "twist.twist.linear.x"),
    "ackermann_msgs/msg/AckermannDriveStamped": ("drive.steering_angle", "drive.speed"),
    "ackermann_msgs/msg/AckermannDrive": ("steering_angle", "speed"),
}
MAX_STAMP_OFFSET = 0.1  # header stamp vs record time [s] beyond which the import warns


def _fields(msg) -> list[str]:
    return [f for f in getattr(msg, "__dataclass_fields__", {}) if not f.startswith("__")]


def _get(msg, path: str, where: str) -> float:
    """The number in the dotted field `path` of a message; a ValueError naming `where` (the bag and topic)
    and the field where there is no such field or it holds no number (a message, a string, an array)."""
    value = msg
    for part in path.split("."):
        if part.startswith("__") or not hasattr(value, part):
            raise ValueError(f"{where}: message has no field {path!r} ({part!r} not in {_fields(value)})")
        value = getattr(value, part)
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        if hasattr(value, "__dataclass_fields__"):
            what = f"a {type(value).__name__} message (fields {_fields(value)})"
        else:
            what = f"{type(value).__name__} {value!r:.40}"
        raise ValueError(f"{where}: field {path!r} is {what}, not a number; name a numeric field")
    return float(value)


def _normalise(msgtype: str) -> str:
    """ROS 1 names (std_msgs/Float64) and ROS 2 names (std_msgs/msg/Float64) alike, as ROS 2 names."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 2 else msgtype


def _stamp(msg) -> float | None:
    header = getattr(msg, "header", None)
    if header is None:
        return None
    st = header.stamp
    value = st.sec + 1e-9 * st.nanosec
    return value if value > 0 else None  # an unset stamp (0) is no stamp


def import_rosbag(
    bag: str | FsPath,
    imu_topic: str,
    steering_topic: str,
    speed_topic: str,
    steering_field: str | None = None,
    speed_field: str | None = None,
    vehicle_meta: dict | None = None,
    steering_scale: float = 1.0,
    max_stamp_offset: float = MAX_STAMP_OFFSET,
    repair: bool = False,
) -> Log:
    """Import a ROS 1 (.bag) or ROS 2 (folder) bag: `sensor_msgs/Imu` on `imu_topic` (angular_velocity.z,
    linear_acceleration.x/y), a steering angle [rad] and a speed [m/s] on topics of the user's choice.

    Fields default by message type (DEFAULT_FIELDS; std_msgs Float32/Float64 `data`, TwistStamped
    `twist.linear.x`, AckermannDriveStamped `drive.steering_angle` / `drive.speed`); one topic may give both
    the steering and the speed, and every connection of a topic (one per publisher) is read, all of one
    message type. `steering_scale` multiplies the steering (e.g. 1 / steering ratio for a steering-wheel
    angle). Stamps come from the message header where there is one, else from the record time;
    header-vs-record offsets larger than `max_stamp_offset` [s] are reported under
    meta['import']['warnings'].
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = FsPath(bag)
    src = str(path)
    if not (math.isfinite(steering_scale) and steering_scale != 0.0):  # as the CSV mapping's 'scale'
        raise ValueError(f"steering_scale must be finite and not 0, got {steering_scale}")
    if not path.exists():
        raise LogValidationError(src, [Issue(None, None, None, "no such bag")])
    topics = {"imu": imu_topic, "steering": steering_topic, "speed": speed_topic}
    data: dict[str, list[tuple[float, ...]]] = {k: [] for k in topics}
    offsets: dict[str, list[float]] = {k: [] for k in topics}
    warnings: list[str] = []
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own error types per format
        raise LogValidationError(src, [Issue(None, None, None, f"not a readable ROS bag: {exc}")]) from exc
    try:
        by_topic: dict[str, list] = {}  # a topic has one connection per publisher (and per recording)
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        roles: dict[str, list[str]] = {}  # topic -> the streams it fills (one topic may fill two)
        fields = {}
        for name, topic in topics.items():
            if topic not in by_topic:
                have = ", ".join(dict.fromkeys(f"{c.topic} ({c.msgtype})" for c in reader.connections))
                raise ValueError(f"{src}: topic {topic} not in the bag (topics: {have})")
            types = sorted({_normalise(c.msgtype) for c in by_topic[topic]})
            if len(types) > 1:
                raise ValueError(
                    f"{src}: topic {topic} is published with different message types ({', '.join(types)}); "
                    "llpl reads one type per topic"
                )
            msgtype = types[0]
            roles.setdefault(topic, []).append(name)
            if name == "imu":
                if msgtype != "sensor_msgs/msg/Imu":
                    raise ValueError(f"{src}: topic {topic} is {msgtype}, expected sensor_msgs/msg/Imu")
                continue
            chosen = steering_field if name == "steering" else speed_field
            default = DEFAULT_FIELDS.get(msgtype, (None, None))[0 if name == "steering" else 1]
            if chosen is None and default is None:
                raise ValueError(
                    f"{src}: topic {topic} is {msgtype}; give --{name}-field (the dotted field holding the "
                    f"{'steering angle [rad]' if name == 'steering' else 'speed [m/s]'})"
                )
            fields[name] = chosen or default
        conns = [c for topic in roles for c in by_topic[topic]]
        for conn, record_ns, raw in reader.messages(connections=conns):  # each message once
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except KeyError as exc:  # the type is neither in the bag nor in the default typestore
                raise ValueError(
                    f"{src}: message type {conn.msgtype} of topic {conn.topic} is unknown to rosbags; "
                    "record the bag with its message definitions or register the type "
                    "(rosbags.typesys.get_types_from_msg)"
                ) from exc
            record = record_ns * 1e-9
            header = _stamp(msg)
            stamp = record if header is None else header
            for name in roles[conn.topic]:
                if header is not None:
                    offsets[name].append(header - record)
                if name == "imu":
                    row = (msg.angular_velocity.z, msg.linear_acceleration.x, msg.linear_acceleration.y)
                else:
                    value = _get(msg, fields[name], f"{src}: topic {conn.topic}")
                    row = (value * steering_scale,) if name == "steering" else (value,)
                data[name].append((stamp, *row))
    except ValueError:
        raise
    except Exception as exc:  # rosbags' own errors for a damaged data file (e.g. a truncated .db3)
        issue = Issue(None, None, None, f"damaged ROS bag, reading stopped ({type(exc).__name__}: {exc})")
        raise LogValidationError(src, [issue]) from exc
    finally:
        reader.close()
    streams = {}
    for name, rows in data.items():
        chans = ("t", *REQUIRED[name])
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, len(chans))
        order = np.argsort(arr[:, 0], kind="stable")  # header stamps may arrive out of order
        if np.any(order != np.arange(len(order))):
            warnings.append(f"{topics[name]}: messages recorded out of header-stamp order; sorted by stamp")
            arr = arr[order]
        streams[name] = {c: arr[:, i] for i, c in enumerate(chans)}
        if offsets[name]:
            off = np.asarray(offsets[name])
            worst = float(off[np.argmax(np.abs(off))])
            if abs(worst) > max_stamp_offset:
                warnings.append(
                    f"{topics[name]}: header stamps differ from record time by up to {worst:+.3f} s "
                    f"(median {float(np.median(off)):+.3f} s); header stamps used"
                )
        elif streams[name]["t"].size:
            warnings.append(f"{topics[name]}: no header stamps; record time used")
    meta = {
        **_vehicle_meta(vehicle_meta),
        "source": f"rosbag:{path.name}",
        "import": {
            "bag": src,
            "topics": topics,
            "fields": fields,
            "steering_scale": steering_scale,
            "warnings": warnings,
        },
    }
    return _finish(streams, meta, src, None, repair)
