"""Importers: CSV files with a declared column mapping, and ROS 1 / ROS 2 bags through `rosbags`.

Both return a `Log` that has passed `check_log` (llpl.data.schema), with an `import` entry in its metadata
saying where every stream came from and what was converted. Units are never guessed: a CSV mapping must
name the unit of every column, and bags are taken to follow REP-103/145 (SI units, x forward, y left).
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
def load_mapping(mapping: dict | str | FsPath) -> dict:
    """A mapping as a dict, or read from a JSON file."""
    if isinstance(mapping, dict):
        return mapping
    fn = FsPath(mapping)
    try:
        return json.loads(fn.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{fn}: cannot read the column mapping: {exc}") from exc


def _conversion(where: str, spec: dict, si: str) -> tuple[str, float, float]:
    if not isinstance(spec, dict) or "column" not in spec:
        raise ValueError(f"mapping {where}: needs {{'column': ..., 'unit': ...}}, got {spec!r}")
    unit = spec.get("unit")
    if unit is None:
        raise ValueError(f"mapping {where}: 'unit' missing; declare it (one of {', '.join(UNITS[si])})")
    if unit not in UNITS[si]:
        raise ValueError(f"mapping {where}: unit {unit!r} is not one of {', '.join(UNITS[si])}")
    scale = float(spec.get("scale", 1.0))  # e.g. 1 / steering ratio, or -1 for a flipped axis
    offset = float(spec.get("offset", 0.0))  # [SI], added after the conversion
    return spec["column"], UNITS[si][unit] * scale, offset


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
    Rejected rows are named by their CSV line (1 = header) as the "file row".
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    fn = FsPath(file)
    m = load_mapping(mapping)
    src = str(fn)
    if "time" not in m or "channels" not in m:
        raise ValueError(f"mapping for {src}: needs 'time' and 'channels'")
    t_col, t_factor, t_offset = _conversion("time", m["time"], "s")
    channels, keys = {}, set(m["channels"])
    for key, spec in m["channels"].items():
        if key.count(".") != 1:
            raise ValueError(f"mapping channel {key!r}: name it stream.channel (e.g. imu.yaw_rate)")
        if key in CHANNEL_UNITS:
            channels[key] = _conversion(key, spec, CHANNEL_UNITS[key])
        elif near := [k for k in difflib.get_close_matches(key, CHANNEL_UNITS, cutoff=0.8) if k not in keys]:
            # close to a required channel the mapping lacks: a typo (imu.accel_z beside imu.accel_y is not)
            raise ValueError(f"mapping channel {key!r} is not one llpl knows: did you mean {near[0]!r}?")
        else:  # optional streams: declared numbers, taken as they are (scale/offset still apply)
            channels[key] = (spec["column"], float(spec.get("scale", 1.0)), float(spec.get("offset", 0.0)))
    if not fn.exists():
        raise LogValidationError(src, [Issue(None, None, None, "no such file")])
    try:
        table = pacsv.read_csv(
            fn,
            parse_options=pacsv.ParseOptions(delimiter=m.get("delimiter", ",")),
            # only an empty cell is "no sample"; a literal nan is a value (and validation rejects it)
            convert_options=pacsv.ConvertOptions(strings_can_be_null=True, null_values=[""]),
        )
    except (pa.ArrowInvalid, OSError) as exc:
        line = _ragged_line(fn, m.get("delimiter", ","))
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
                    raise LogValidationError(
                        src, [Issue(None, col, i, f"{v!r} is not a number", i + 2, "CSV column")]
                    ) from None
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
        raise LogValidationError(src, [Issue(None, t_col, i, "time is empty", i + 2, "CSV column")])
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
            raise LogValidationError(
                src,
                [Issue(stream, None, None, f"CSV line {i + 2}: column(s) {', '.join(empty)} empty", i + 2)],
            )
        idx = np.flatnonzero(rowmask)
        streams[stream] = {"t": t[idx], **{ch: v[idx] for ch, (v, _, _) in chans.items()}}
        rows[stream] = idx + 2  # CSV line numbers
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


def _get(msg, path: str, topic: str):
    value = msg
    for part in path.split("."):
        if not hasattr(value, part):
            fields = [f for f in getattr(value, "__dataclass_fields__", {}) if not f.startswith("__")]
            raise ValueError(f"topic {topic}: message has no field {path!r} ({part!r} not in {fields})")
        value = getattr(value, part)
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
    `twist.linear.x`, AckermannDriveStamped `drive.steering_angle` / `drive.speed`); `steering_scale`
    multiplies the steering (e.g. 1 / steering ratio for a steering-wheel angle). Stamps come from the
    message header where there is one, else from the record time; header-vs-record offsets larger than
    `max_stamp_offset` [s] are reported under meta['import']['warnings'].
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = FsPath(bag)
    src = str(path)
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
        by_topic = {c.topic: c for c in reader.connections}
        fields = {}
        for name, topic in topics.items():
            if topic not in by_topic:
                have = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections)
                raise ValueError(f"{src}: topic {topic} not in the bag (topics: {have})")
            msgtype = _normalise(by_topic[topic].msgtype)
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
        wanted = {by_topic[t].topic: n for n, t in topics.items()}
        conns = [by_topic[t] for t in topics.values()]
        for conn, record_ns, raw in reader.messages(connections=conns):
            name = wanted[conn.topic]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except KeyError as exc:  # the type is neither in the bag nor in the default typestore
                raise ValueError(
                    f"{src}: message type {conn.msgtype} of topic {conn.topic} is unknown to rosbags; "
                    "record the bag with its message definitions or register the type "
                    "(rosbags.typesys.get_types_from_msg)"
                ) from exc
            record = record_ns * 1e-9
            stamp = _stamp(msg)
            if stamp is None:
                stamp = record
            else:
                offsets[name].append(stamp - record)
            if name == "imu":
                row = (msg.angular_velocity.z, msg.linear_acceleration.x, msg.linear_acceleration.y)
            else:
                value = _get(msg, fields[name], conn.topic)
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
