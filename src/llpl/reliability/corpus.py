"""The malformed-log corpus: bad inputs made deterministically by mutating good logs (Parquet) and good
ROS 2 / ROS 1 bags, each fed to the reader or importer in a child process with a time limit.

Every case says what a careful reader must do with it:
- "reject": raise a ValueError (LogValidationError is one) whose message names the file and, where the case
  has one, the field (`imu.accel_y`, `wheelbase`) and the row (`row 17`);
- "repair": read with repair=True, succeed, and list the repair (exact duplicates dropped);
- "report": succeed and list the problem in the validation report or the import warnings (gaps, bag
  messages out of stamp order).

Outcomes: rejected clearly / rejected unclearly (a ValueError without the file, field or row) / repaired or
reported / accepted silently (a bad input taken as good) / crash (any other exception, or the child died) /
hang (the child ran past the time limit and was killed). Only "rejected clearly" and "repaired or reported"
are passes.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path as FsPath

import numpy as np

VEH = {"vehicle": "bmw_320i", "wheelbase": 2.58, "steer_max": 1.066}  # CommonRoad BMW 320i [m, rad]
L = VEH["wheelbase"]
G = 9.81  # [m/s^2]
TOPICS = ("/imu", "/steering", "/speed")


@dataclass(frozen=True)
class Case:
    name: str
    kind: str  # parquet | ros2 | ros1
    path: str
    expect: str  # reject | repair | report
    field: str | None = None  # must appear in the message (stream.channel or metadata key)
    row: int | None = None  # "row {row}" must appear in the message
    mutation: str = ""  # family: nan, inf, clock, missing, axes, dtype, units, magnitude, meta, bytes, type


@dataclass(frozen=True)
class Outcome:
    case: str
    kind: str
    mutation: str
    result: str  # rejected | unclear | repaired | silent | crash | hang
    error: str | None
    message: str
    seconds: float


# ------------------------------------------------------------------------------------------- good inputs
def good_signals(duration: float = 10.0):
    """A car weaving at about 10 m/s, physically consistent: a_y = v r, a_x = dv/dt, delta = atan(L r / v).
    IMU 100 Hz, speed 50 Hz, steering 10 Hz; SI units, REP-103 axes."""
    ti = np.arange(0.0, duration, 0.01)
    tv = np.arange(0.0, duration, 0.02)
    ts = np.arange(0.0, duration, 0.1)

    def v(t):
        return 10.0 + 0.5 * np.sin(0.3 * t)  # [m/s]

    def r(t):
        return 0.15 * np.sin(0.8 * t)  # [rad/s]

    return {
        "imu": {"t": ti, "yaw_rate": r(ti), "accel_x": 0.15 * np.cos(0.3 * ti), "accel_y": v(ti) * r(ti)},
        "speed": {"t": tv, "speed": v(tv)},
        "steering": {"t": ts, "angle": np.arctan(L * r(ts) / v(ts))},
    }


def good_log():
    from llpl.types import Log

    streams = good_signals()
    t = streams["imu"]["t"]
    streams["control"] = {
        "t": t.copy(),
        "command": np.interp(t, streams["steering"]["t"], streams["steering"]["angle"]),
    }
    return Log(streams, {**VEH, "source": "corpus", "rates": {"imu": 100.0, "speed": 50.0, "steering": 10.0}})


def _copy(log):
    from llpl.types import Log

    return Log(
        {k: {c: np.array(v) for c, v in s.items()} for k, s in log.streams.items()},
        json.loads(json.dumps(log.meta)),
    )


# ------------------------------------------------------------------------------------------- Parquet cases
VALUE_FIELDS = [("imu", "yaw_rate"), ("imu", "accel_x"), ("imu", "accel_y"), ("speed", "speed"),
                ("steering", "angle"), ("control", "command")]  # fmt: skip
REQUIRED_STREAMS = ("imu", "speed", "steering")


def _parquet_cases(folder: FsPath) -> list[Case]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from llpl.data.logs import META_KEY, write_log

    cases: list[Case] = []
    base = good_log()
    good = folder / "good.parquet"
    write_log(base, good)
    good_bytes = good.read_bytes()

    def add_log(name, log, expect="reject", field=None, row=None, mutation=""):
        fn = folder / f"{name}.parquet"
        write_log(log, fn)
        cases.append(Case(name, "parquet", str(fn), expect, field, row, mutation))

    def add_bytes(name, data: bytes, mutation="bytes", field=None):
        fn = folder / f"{name}.parquet"
        fn.write_bytes(data)
        cases.append(Case(name, "parquet", str(fn), "reject", field, None, mutation))

    def add_table(name, table, field=None, row=None, mutation=""):
        fn = folder / f"{name}.parquet"
        pq.write_table(table, fn)
        cases.append(Case(name, "parquet", str(fn), "reject", field, row, mutation))

    # NaN / +Inf / -Inf in every field, at the first, a middle and the last row
    for stream, ch in VALUE_FIELDS + [(s, "t") for s in REQUIRED_STREAMS]:
        n = len(base.streams[stream]["t"])
        for bad, label, rows in ((math.nan, "nan", (0, n // 2, n - 1)), (math.inf, "inf", (n // 3,)),
                                 (-math.inf, "neginf", (2 * n // 3,))):  # fmt: skip
            for row in rows:
                log = _copy(base)
                log.streams[stream][ch][row] = bad
                add_log(f"{label}-{stream}.{ch}-row{row}", log, field=f"{stream}.{ch}", row=row,
                        mutation="nan" if label == "nan" else "inf")  # fmt: skip
    # clocks: duplicated (exact: repairable; differing: not), backward, gapped, wrong time unit
    for stream in REQUIRED_STREAMS + ("control",):
        n = len(base.streams[stream]["t"])
        for row in (1, n // 2):
            log = _copy(base)
            s = log.streams[stream]
            for c in s:
                s[c] = np.insert(s[c], row, s[c][row - 1])  # an exact copy of the row before
            add_log(f"dup-exact-{stream}-row{row}", log, "repair", f"{stream}.t", row, "clock")
            # the same file read without repair=True must be refused, naming the row
            cases.append(Case(f"dup-exact-norepair-{stream}-row{row}", "parquet", cases[-1].path, "reject",
                              f"{stream}.t", row, "clock"))  # fmt: skip
        log = _copy(base)
        s = log.streams[stream]
        row = n // 2
        s["t"][row] = s["t"][row - 1]
        add_log(f"dup-differing-{stream}-row{row}", log, "reject", f"{stream}.t", row, "clock")
        for row in (1, n // 3, n - 1):
            log = _copy(base)
            t = log.streams[stream]["t"]
            t[row] = t[row - 1] - 0.005
            add_log(f"backward-{stream}-row{row}", log, "reject", f"{stream}.t", row, "clock")
        log = _copy(base)
        t = log.streams[stream]["t"]
        t[n // 2 :] += 1.5  # a 1.5 s gap: allowed, but it must be listed
        add_log(f"gap-{stream}", log, "report", stream, None, "clock")
        log = _copy(base)
        t = log.streams[stream]["t"]
        t[n // 2 :] -= 3.0  # the clock jumps back by 3 s (a restarted logger)
        add_log(f"clock-reset-{stream}", log, "reject", f"{stream}.t", n // 2, "clock")
    for stream in REQUIRED_STREAMS:
        for unit, factor in (("ms", 1e3), ("ns", 1e9)):
            log = _copy(base)
            log.streams[stream]["t"] = log.streams[stream]["t"] * factor
            add_log(f"time-in-{unit}-{stream}", log, "reject", f"{stream}.t", None, "units")
    # missing streams and columns
    for stream in REQUIRED_STREAMS:
        log = _copy(base)
        del log.streams[stream]
        add_log(f"missing-stream-{stream}", log, field=stream, mutation="missing")
        for ch in list(base.streams[stream]):
            if ch == "t":
                continue
            log = _copy(base)
            del log.streams[stream][ch]
            add_log(f"missing-column-{stream}.{ch}", log, field=f"{stream}.{ch}", mutation="missing")
        log = _copy(base)
        log.streams[stream] = {c: v[:1] for c, v in log.streams[stream].items()}
        add_log(f"one-sample-{stream}", log, field=stream, mutation="missing")
    log = _copy(base)
    log.streams = {}
    add_log("no-streams", log, mutation="missing")
    # swapped and flipped axes
    log = _copy(base)
    imu = log.streams["imu"]
    imu["accel_x"], imu["accel_y"] = imu["accel_y"].copy(), imu["accel_x"].copy()
    add_log("swapped-accel-x-y", log, field="imu.accel_y", mutation="axes")
    for ch in ("accel_y", "yaw_rate"):
        log = _copy(base)
        log.streams["imu"][ch] = -log.streams["imu"][ch]
        add_log(f"flipped-{ch}", log, field="imu.accel_y", mutation="axes")
    log = _copy(base)
    imu = log.streams["imu"]
    imu["yaw_rate"], imu["accel_y"] = imu["accel_y"].copy(), imu["yaw_rate"].copy()
    add_log("swapped-yaw-rate-accel-y", log, field="imu", mutation="axes")
    # units: degrees for radians, g for m/s^2, km/h for m/s
    for stream, ch, factor, label in (("steering", "angle", 180 / math.pi, "deg"),
                                      ("imu", "yaw_rate", 180 / math.pi, "deg-s"),
                                      ("imu", "accel_y", 1 / G, "g"),
                                      ("speed", "speed", 3.6, "kmh")):  # fmt: skip
        log = _copy(base)
        log.streams[stream][ch] = log.streams[stream][ch] * factor
        if label == "g":
            log.streams["imu"]["accel_x"] = log.streams["imu"]["accel_x"] / G
        add_log(f"units-{label}-{stream}.{ch}", log, field=f"{stream}", mutation="units")
    # absurd magnitudes
    for stream, ch in VALUE_FIELDS[:5]:
        for mag in (1e6, 1e300):
            log = _copy(base)
            log.streams[stream][ch] = log.streams[stream][ch] * 0 + mag
            add_log(f"absurd-{mag:g}-{stream}.{ch}", log, field=f"{stream}.{ch}", row=0, mutation="magnitude")
    log = _copy(base)
    log.streams["speed"]["speed"] = -np.abs(log.streams["speed"]["speed"])
    add_log("negative-speed", log, field="speed.speed", row=0, mutation="magnitude")
    # wrong vehicle metadata
    for key in ("vehicle", "wheelbase", "steer_max"):
        log = _copy(base)
        del log.meta[key]
        add_log(f"meta-missing-{key}", log, field=key, mutation="meta")
    for key, value in (("wheelbase", -2.58), ("wheelbase", 0.0), ("wheelbase", 2580.0), ("wheelbase", "2.58"),
                       ("wheelbase", True), ("wheelbase", None), ("steer_max", 61.1), ("steer_max", 0.0),
                       ("steer_max", "0.5"), ("steer_max", [1.0]), ("format_version", 99),
                       ("format_version", "1")):  # fmt: skip
        log = _copy(base)
        log.meta[key] = value
        add_log(f"meta-{key}-{str(value).replace('/', '')[:12]}", log, field=key, mutation="meta")
    log = _copy(base)
    log.meta["rates"] = {"imu": 1000.0}
    add_log("meta-rate-mismatch", log, field="imu.t", mutation="meta")
    log = _copy(base)
    log.streams["steering"]["t"] = log.streams["steering"]["t"] + 100.0
    add_log("streams-do-not-overlap", log, field="steering", mutation="clock")
    # table-level: wrong dtypes, nulls, foreign metadata, missing core columns
    table = pq.read_table(good)
    meta = table.schema.metadata
    for col in [c for c in table.column_names if c not in ("stream",)]:
        arr = table.column(col)
        for label in ("string", "bool"):
            if col.startswith("control.") and label == "bool":
                continue
            new = arr.cast(pa.string()) if label == "string" else pa.compute.not_equal(arr, 0.0)
            t2 = table.set_column(table.column_names.index(col), col, new).replace_schema_metadata(meta)
            add_table(f"dtype-{label}-{col}", t2, field=col, mutation="dtype")
    for col in ("imu.yaw_rate", "speed.speed", "t"):
        arr = table.column(col).to_numpy(zero_copy_only=False).copy()
        names = table.column("stream").to_numpy(zero_copy_only=False).astype(str)
        stream = col.split(".")[0] if col != "t" else "steering"
        rows = np.flatnonzero(names == stream)
        mask = np.zeros(len(arr), bool)
        mask[rows[5]] = True
        t2 = table.set_column(
            table.column_names.index(col), col, pa.array(arr, mask=mask)
        ).replace_schema_metadata(meta)
        ch = col.split(".")[1] if col != "t" else "t"
        add_table(f"null-{col}", t2, field=f"{stream}.{ch}", row=5, mutation="dtype")
    for col in ("stream", "t"):
        add_table(
            f"no-column-{col}",
            table.drop_columns([col]).replace_schema_metadata(meta),
            field=col,
            mutation="missing",
        )
    add_table("empty-table", table.slice(0, 0).replace_schema_metadata(meta), mutation="missing")
    for label, raw in (("garbage", b"{not json"), ("list", b"[1, 2]"), ("latin1", b"\xff\xfe")):
        add_table(
            f"meta-json-{label}",
            table.replace_schema_metadata({META_KEY: raw}),
            field="llpl",
            mutation="meta",
        )
    add_table("meta-absent", table.replace_schema_metadata({}), field="vehicle", mutation="meta")
    # bytes: empty, truncated, garbage
    add_bytes("empty", b"")
    for frac in (0.001, 0.1, 0.5, 0.9, 0.999):
        add_bytes(f"truncated-{frac:g}", good_bytes[: max(1, int(len(good_bytes) * frac))])
    add_bytes("truncated-minus-1", good_bytes[:-1])
    add_bytes("no-footer", good_bytes[:-8])
    rng = np.random.default_rng(7)
    add_bytes("garbage-1k", rng.bytes(1024))
    add_bytes("garbage-with-magic", b"PAR1" + rng.bytes(4096) + b"PAR1")
    add_bytes("csv-text", b"t,yaw_rate\n0,0.1\n0.01,0.2\n")
    add_bytes("zeros-64k", bytes(65536))
    for i, pos in enumerate((0.3, 0.6)):  # garbage spliced into the middle of a good file
        k = int(len(good_bytes) * pos)
        add_bytes(f"spliced-{i}", good_bytes[:k] + rng.bytes(512) + good_bytes[k + 512 :])
    return cases


# ------------------------------------------------------------------------------------------- bags
def _bag_messages(kind: str, typestore, mutate: dict):
    """(record_ns, topic, msgtype, message) of the good signals, with `mutate` applied:
    {"field": (stream, ch), "value": x, "row": i} or {"stamps": "backward" | "duplicate" | "zero"}."""
    T = typestore.types
    Header, Time, V3 = (
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
    )
    sig = good_signals(3.0)
    t0 = 1_700_000_000.0  # [s]

    def header(t, seq):
        stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return (
            Header(stamp=stamp, frame_id="base_link")
            if kind == "ros2"
            else Header(seq=seq, stamp=stamp, frame_id="base_link")
        )

    def value(stream, ch, i, v):
        f = mutate.get("field")
        if f == (stream, ch) and (mutate.get("row") is None or mutate["row"] == i):
            return float(mutate["value"]) if not callable(mutate["value"]) else float(mutate["value"](v))
        return float(v)

    out = []
    imu = sig["imu"]
    for i, t in enumerate(imu["t"]):
        stamp = t0 + t
        if mutate.get("stamps") == "backward" and i == 100:
            stamp -= 0.505  # between two earlier stamps: out of order, not a duplicate
        if mutate.get("stamps") == "duplicate" and i == 100:
            stamp = t0 + imu["t"][99]
        m = T["sensor_msgs/msg/Imu"](
            header=header(stamp, i),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9),
            angular_velocity=V3(x=0.0, y=0.0, z=value("imu", "yaw_rate", i, imu["yaw_rate"][i])),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V3(x=value("imu", "accel_x", i, imu["accel_x"][i]),
                                   y=value("imu", "accel_y", i, imu["accel_y"][i]), z=9.81),
            linear_acceleration_covariance=np.zeros(9),
        )  # fmt: skip
        out.append((t, "/imu", "sensor_msgs/msg/Imu", m))
    for i, (t, a) in enumerate(zip(sig["steering"]["t"], sig["steering"]["angle"], strict=True)):
        out.append(
            (
                t,
                "/steering",
                "std_msgs/msg/Float64",
                T["std_msgs/msg/Float64"](data=value("steering", "angle", i, a)),
            )
        )
    for i, (t, v) in enumerate(zip(sig["speed"]["t"], sig["speed"]["speed"], strict=True)):
        tw = T["geometry_msgs/msg/Twist"](
            linear=V3(x=value("speed", "speed", i, v), y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0)
        )
        stamp = 0.0 if mutate.get("stamps") == "zero" else t0 + t
        out.append(
            (
                t,
                "/speed",
                "geometry_msgs/msg/TwistStamped",
                T["geometry_msgs/msg/TwistStamped"](header=header(stamp, i), twist=tw),
            )
        )
    out.sort(key=lambda x: x[0])
    return [(int(round((t0 + t + 0.02) * 1e9)), topic, typ, m) for t, topic, typ, m in out]


def write_bag(path: FsPath, kind: str, mutate: dict | None = None, drop_topic: str | None = None,
              retype: dict | None = None) -> FsPath:  # fmt: skip
    """A bag of the good signals (3 s) written with rosbags; `retype` {topic: msgtype} writes a topic with
    another message type (its value carried in the first float field)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    mutate = mutate or {}
    retype = retype or {}
    ts = get_typestore(Stores.ROS2_HUMBLE if kind == "ros2" else Stores.ROS1_NOETIC)
    T = ts.types
    ser = ts.serialize_cdr if kind == "ros2" else ts.serialize_ros1
    msgs = _bag_messages(kind, ts, mutate)
    writer = Writer2(path, version=9) if kind == "ros2" else Writer1(path)
    with writer:
        conns = {}
        for _, topic, typ, _ in msgs:
            if topic == drop_topic or topic in conns:
                continue
            conns[topic] = writer.add_connection(topic, retype.get(topic, typ), typestore=ts)
        for record, topic, typ, m in msgs:
            if topic == drop_topic:
                continue
            new = retype.get(topic)
            if new == "std_msgs/msg/Float64":
                m, typ = T[new](data=0.0), new
            elif new == "std_msgs/msg/String":
                m, typ = T[new](data="ten metres per second"), new
            elif new == "geometry_msgs/msg/Vector3":
                m, typ = T[new](x=0.0, y=0.0, z=0.0), new
            writer.write(conns[topic], record, ser(m, typ))
    return path


def _bag_cases(folder: FsPath) -> list[Case]:
    cases: list[Case] = []
    for kind in ("ros2", "ros1"):
        ext = "" if kind == "ros2" else ".bag"

        def add(name, expect="reject", field=None, row=None, mutation="", kind=kind, ext=ext, **kw):
            p = folder / f"{kind}-{name}{ext}"
            write_bag(p, kind, **kw)
            cases.append(Case(f"{kind}-{name}", kind, str(p), expect, field, row, mutation))

        for stream, ch in (("imu", "yaw_rate"), ("imu", "accel_x"), ("imu", "accel_y"), ("steering", "angle"),
                           ("speed", "speed")):  # fmt: skip
            for bad, label in ((math.nan, "nan"), (math.inf, "inf")):
                add(f"{label}-{stream}.{ch}", field=f"{stream}.{ch}", row=7, mutation=label,
                    mutate={"field": (stream, ch), "value": bad, "row": 7})  # fmt: skip
        add("units-deg-steering", field="steering", mutation="units",
            mutate={"field": ("steering", "angle"), "value": lambda v: math.degrees(v)})  # fmt: skip
        add("units-deg-s-yaw-rate", field="imu", mutation="units",
            mutate={"field": ("imu", "yaw_rate"), "value": lambda v: math.degrees(v)})  # fmt: skip
        add("units-g-accel-y", field="imu.accel_y", mutation="units",
            mutate={"field": ("imu", "accel_y"), "value": lambda v: v / G})  # fmt: skip
        add("units-kmh-speed", field="speed", mutation="units",
            mutate={"field": ("speed", "speed"), "value": lambda v: 3.6 * v})  # fmt: skip
        add("absurd-speed", field="speed.speed", row=0, mutation="magnitude",
            mutate={"field": ("speed", "speed"), "value": 1e6})  # fmt: skip
        add("swapped-accel-x-y", field="imu.accel_y", mutation="axes",
            mutate={"field": ("imu", "accel_y"), "value": lambda v: 0.15})  # fmt: skip
        add("stamps-backward", "report", "imu", None, "clock", mutate={"stamps": "backward"})
        add("stamps-duplicate", field="imu.t", row=100, mutation="clock", mutate={"stamps": "duplicate"})
        add("stamps-zero", "report", "speed", None, "clock", mutate={"stamps": "zero"})
        for topic in TOPICS:
            add(f"missing-topic{topic.replace('/', '-')}", field=topic, mutation="missing", drop_topic=topic)
        add("wrong-type-imu", field="/imu", mutation="type", retype={"/imu": "std_msgs/msg/Float64"})
        add("wrong-type-steering-string", field="/steering", mutation="type",
            retype={"/steering": "std_msgs/msg/String"})  # fmt: skip
        add("wrong-type-speed-vector3", field="/speed", mutation="type",
            retype={"/speed": "geometry_msgs/msg/Vector3"})  # fmt: skip
        good = folder / f"{kind}-good{ext}"
        write_bag(good, kind)
        # byte-level damage of the bag's data file
        data_file = (
            good if kind == "ros1" else next(p for p in good.iterdir() if p.suffix in (".db3", ".mcap"))
        )
        raw = data_file.read_bytes()
        rng = np.random.default_rng(11 if kind == "ros2" else 12)
        for label, content in (("empty", b""), ("truncated-10", raw[: len(raw) // 10]),
                               ("truncated-50", raw[: len(raw) // 2]),
                               ("truncated-99", raw[: len(raw) * 99 // 100]),
                               ("garbage", rng.bytes(4096))):  # fmt: skip
            dest = folder / f"{kind}-{label}{ext}"
            if kind == "ros2":
                import shutil

                shutil.copytree(good, dest)
                (dest / data_file.name).write_bytes(content)
            else:
                dest.write_bytes(content)
            cases.append(Case(f"{kind}-{label}", kind, str(dest), "reject", None, None, "bytes"))
        if kind == "ros2":
            (folder / "ros2-empty-folder").mkdir()
            cases.append(
                Case(
                    "ros2-empty-folder",
                    kind,
                    str(folder / "ros2-empty-folder"),
                    "reject",
                    None,
                    None,
                    "bytes",
                )
            )
            import shutil

            dest = folder / "ros2-no-metadata"
            shutil.copytree(good, dest)
            (dest / "metadata.yaml").unlink()
            cases.append(Case("ros2-no-metadata", kind, str(dest), "reject", None, None, "bytes"))
            dest = folder / "ros2-garbage-metadata"
            shutil.copytree(good, dest)
            (dest / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
            cases.append(Case("ros2-garbage-metadata", kind, str(dest), "reject", None, None, "bytes"))
    return cases


def build_corpus(folder: str | os.PathLike) -> list[Case]:
    """Write every input of the corpus into `folder` (deterministic: same files every time)."""
    folder = FsPath(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return _parquet_cases(folder) + _bag_cases(folder)


def subset(cases: list[Case], every: int) -> list[Case]:
    """A deterministic share of the corpus that still holds every mutation family of every input kind."""
    seen, out = set(), []
    for i, c in enumerate(cases):
        key = (c.kind, c.mutation)
        if key not in seen or i % every == 0:
            out.append(c)
            seen.add(key)
    return out


# ------------------------------------------------------------------------------------------- running
def _read(case: Case):
    from llpl.data import read_log
    from llpl.data.importers import import_rosbag

    repair = case.expect == "repair"
    if case.kind == "parquet":
        log = read_log(case.path, repair=repair)
    else:
        log = import_rosbag(case.path, *TOPICS, vehicle_meta=VEH, repair=repair)
    v = log.meta.get("validation", {})
    return {"repairs": v.get("repairs", []), "warnings": v.get("warnings", []),
            "import_warnings": log.meta.get("import", {}).get("warnings", [])}  # fmt: skip


def _child(case: Case, conn) -> None:
    try:
        conn.send(("ok", _read(case)))
    except BaseException as e:  # report everything: the parent classifies
        conn.send(("error", type(e).__name__, isinstance(e, ValueError), str(e)))
    finally:
        conn.close()


def classify(case: Case, reply) -> tuple[str, str | None, str]:
    """(result, error type, message) of one reply from the child."""
    if reply[0] == "ok":
        info = reply[1]
        listed = info["repairs"] if case.expect == "repair" else info["warnings"] + info["import_warnings"]
        # about the case's own field: a good bag already lists one warning ("/steering: no header stamps"),
        # which had passed every "report" case whatever the reader made of its fault
        stream = None if case.field is None else case.field.split(".")[0]  # "imu.t": the imu stream's lines
        listed = [w for w in listed if stream is None or stream in w]
        if case.expect in ("repair", "report") and listed:
            return "repaired", None, "; ".join(listed)[:300]
        return "silent", None, json.dumps(info)[:300]
    _, etype, is_value, msg = reply
    if not is_value:
        return "crash", etype, msg[:500]
    if case.expect != "reject":  # a repairable or reportable input refused: clear, but not what was asked
        return "unclear", etype, msg[:500]
    ok = FsPath(case.path).name in msg or case.path in msg
    if case.field is not None:
        ok = ok and case.field in msg
    if case.row is not None:
        ok = ok and re.search(rf"\brow {case.row}\b", msg) is not None  # row 5, not row 50
    return ("rejected" if ok else "unclear"), etype, msg[:500]


def run_case(case: Case, timeout: float = 20.0) -> Outcome:
    """Feed one input to the reader in a forked child process; kill it after `timeout` [s]."""
    ctx = mp.get_context("fork")  # the parent has imported llpl already: a fork starts in milliseconds
    recv, send = ctx.Pipe(duplex=False)
    t0 = time.perf_counter()
    p = ctx.Process(target=_child, args=(case, send), daemon=True)
    p.start()
    send.close()
    reply = None
    if recv.poll(timeout):
        try:
            reply = recv.recv()
        except EOFError:
            reply = None
    p.join(1.0 if reply is not None else 0.0)
    seconds = time.perf_counter() - t0
    if reply is None:
        hung = p.is_alive()
        if hung:
            p.kill()
        p.join()
        if hung:
            return Outcome(
                case.name, case.kind, case.mutation, "hang", None, f"killed after {timeout} s", seconds
            )
        return Outcome(
            case.name,
            case.kind,
            case.mutation,
            "crash",
            "exit",
            f"child died (exit code {p.exitcode})",
            seconds,
        )
    if p.is_alive():
        p.kill()
        p.join()
    recv.close()
    result, etype, msg = classify(case, reply)
    return Outcome(case.name, case.kind, case.mutation, result, etype, msg, seconds)


def run_corpus(folder: str | os.PathLike, every: int = 1, timeout: float = 20.0, progress=None) -> dict:
    """Build the corpus in `folder`, run it (every `every`-th case, each family kept), return the figures."""
    import rosbags.highlevel  # noqa: F401
    import rosbags.typesys  # noqa: F401

    from llpl.data import read_log  # noqa: F401  (import before forking)
    from llpl.data.importers import import_rosbag  # noqa: F401

    t0 = time.perf_counter()
    cases = build_corpus(folder)
    built = time.perf_counter() - t0
    chosen = cases if every <= 1 else subset(cases, every)
    outcomes = []
    for i, c in enumerate(chosen):
        outcomes.append(run_case(c, timeout))
        if progress is not None:
            progress((i + 1) / len(chosen))
    counts = Counter(o.result for o in outcomes)
    by_kind = {
        k: dict(Counter(o.result for o in outcomes if o.kind == k)) for k in ("parquet", "ros2", "ros1")
    }
    failures = [asdict(o) for o in outcomes if o.result not in ("rejected", "repaired")]
    return {
        "generated": len(cases),
        "tried": len(outcomes),
        "rejected_clearly": counts.get("rejected", 0),
        "repaired_or_reported": counts.get("repaired", 0),
        "rejected_unclearly": counts.get("unclear", 0),
        "accepted_silently": counts.get("silent", 0),
        "crashes": counts.get("crash", 0),
        "hangs": counts.get("hang", 0),
        "by_kind": by_kind,
        "timeout_s": timeout,
        "slowest_s": max((o.seconds for o in outcomes), default=0.0),
        "build_seconds": built,
        "seconds": time.perf_counter() - t0,
        "failures": failures,
        "outcomes": [asdict(o) for o in outcomes],
    }
