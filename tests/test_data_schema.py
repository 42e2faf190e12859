"""Validated log reading: every malformed input is rejected with the file, the field and the row named;
repairs happen only when asked for and are reported."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from llpl.data import LogValidationError, read_log, write_log
from llpl.data.logs import META_KEY
from llpl.types import Log

WHEELBASE = 2.58  # [m]
STEER_MAX = 1.066  # [rad]


def good_log(duration=20.0) -> Log:
    """A consistent hand-made log: 10 m/s, yaw rate 0.2 sin(0.5 t) rad/s, a_y = v r, kinematic steering."""
    t = np.arange(0.0, duration, 0.01)  # 100 Hz
    v = np.full_like(t, 10.0)
    r = 0.2 * np.sin(0.5 * t)
    ts = np.arange(0.0, duration, 0.1)  # 10 Hz
    return Log(
        {
            "imu": {"t": t, "yaw_rate": r, "accel_x": 0.1 * np.cos(t), "accel_y": v * r},
            "speed": {"t": t.copy(), "speed": v},
            "steering": {"t": ts, "angle": WHEELBASE * 0.2 * np.sin(0.5 * ts) / 10.0},
            "control": {"t": t.copy(), "command": np.zeros_like(t), "section": np.zeros(len(t), np.int64)},
        },
        {"vehicle": "bmw_320i", "wheelbase": WHEELBASE, "steer_max": STEER_MAX, "source": "test"},
    )


def _set(stream, ch, row, value):
    def f(log):
        log.streams[stream][ch] = log.streams[stream][ch].astype(float)
        log.streams[stream][ch][row] = value
        return log

    return f


def _drop_stream(name):
    def f(log):
        del log.streams[name]
        return log

    return f


def _drop_column(stream, ch):
    def f(log):
        del log.streams[stream][ch]
        return log

    return f


def _meta(key, value):
    def f(log):
        if value is _DELETE:
            del log.meta[key]
        else:
            log.meta[key] = value
        return log

    return f


_DELETE = object()


def _scale(stream, ch, factor):
    def f(log):
        log.streams[stream][ch] = log.streams[stream][ch] * factor
        return log

    return f


def _stamp(stream, row, value):
    def f(log):
        log.streams[stream]["t"] = log.streams[stream]["t"].copy()
        log.streams[stream]["t"][row] = value
        return log

    return f


def _duplicate_row_changed(log):
    imu = log.streams["imu"]
    for k in imu:
        imu[k] = np.insert(imu[k], 101, imu[k][100])
    imu["yaw_rate"][101] += 0.01  # same stamp, another value
    return log


def _shift(stream, dt):
    def f(log):
        log.streams[stream]["t"] = log.streams[stream]["t"] + dt
        return log

    return f


def _as_strings(stream, ch):
    def f(log):
        log.streams[stream][ch] = np.array([f"{x:.3f}" for x in log.streams[stream][ch]])
        return log

    return f


def _as_bool(stream, ch):
    def f(log):
        log.streams[stream][ch] = log.streams[stream][ch] > 0
        return log

    return f


def _strings_and_duplicate(log):
    c = log.streams["control"]
    c["mode"] = np.array(["auto"] * len(c["t"]))  # a string column: isnan cannot compare it
    c["t"] = c["t"].copy()
    c["t"][10] = c["t"][9]
    return log


def _int_ns(stream):
    def f(log):
        log.streams[stream]["t"] = (log.streams[stream]["t"] * 1e9).astype(np.int64)
        return log

    return f


def _speed_kmh_consistent(log):
    log.streams["speed"]["speed"] = log.streams["speed"]["speed"] * 3.6
    return log


def _yaw_rate_deg_small(log):
    # 0.2 rad/s in deg/s is 11.5 deg/s: above the 3 rad/s bound, and v r is absurd
    log.streams["imu"]["yaw_rate"] = np.degrees(log.streams["imu"]["yaw_rate"]) * 0.2
    return log


# (id, mutation of a good Log, substrings the message must contain)
LOG_CASES = [
    ("missing-imu", _drop_stream("imu"), ["stream 'imu'", "required stream missing"]),
    ("missing-speed", _drop_stream("speed"), ["stream 'speed'", "required stream missing"]),
    ("missing-steering", _drop_stream("steering"), ["stream 'steering'", "required stream missing"]),
    ("missing-yaw-rate", _drop_column("imu", "yaw_rate"), ["imu.yaw_rate", "required column missing"]),
    ("missing-accel-x", _drop_column("imu", "accel_x"), ["imu.accel_x", "required column missing"]),
    ("missing-accel-y", _drop_column("imu", "accel_y"), ["imu.accel_y", "required column missing"]),
    ("missing-speed-col", _drop_column("speed", "speed"), ["speed.speed", "required column missing"]),
    ("missing-angle", _drop_column("steering", "angle"), ["steering.angle", "required column missing"]),
    ("nan-yaw-rate", _set("imu", "yaw_rate", 123, np.nan), ["imu.yaw_rate", "row 123", "nan"]),
    ("inf-accel-x", _set("imu", "accel_x", 77, np.inf), ["imu.accel_x", "row 77", "inf"]),
    ("nan-speed", _set("speed", "speed", 5, np.nan), ["speed.speed", "row 5", "nan"]),
    ("nan-angle", _set("steering", "angle", 17, np.nan), ["steering.angle", "row 17", "nan"]),
    ("nan-optional", _set("control", "command", 250, np.nan), ["control.command", "row 250", "nan"]),
    ("nan-stamp", _stamp("imu", 300, np.nan), ["imu.t", "row 300", "timestamp is nan"]),
    ("backward-stamp", _stamp("speed", 400, 3.0), ["speed.t", "row 400", "backwards"]),
    ("backward-steering", _stamp("steering", 50, 1.0), ["steering.t", "row 50", "backwards"]),
    ("duplicate-stamp", _stamp("imu", 200, 1.99), ["imu.t", "row 200", "duplicated timestamp"]),
    ("duplicate-changed", _duplicate_row_changed, ["imu.t", "row 101", "different values"]),
    ("speed-negative", _set("speed", "speed", 42, -3.0), ["speed.speed", "row 42", "below"]),
    ("speed-huge", _set("speed", "speed", 43, 95.0), ["speed.speed", "row 43", "above 80"]),
    ("speed-kmh", _speed_kmh_consistent, ["imu.accel_y", "km/h"]),
    ("accel-y-flipped", _scale("imu", "accel_y", -1.0), ["imu.accel_y", "flipped"]),
    ("yaw-rate-huge", _set("imu", "yaw_rate", 9, 4.0), ["imu.yaw_rate", "row 9", "above 3.0 rad/s"]),
    # the bounds hold on both sides: a negative yaw rate or acceleration is as implausible as a positive one
    (
        "yaw-rate-huge-negative",
        _set("imu", "yaw_rate", 9, -4.0),
        ["imu.yaw_rate", "row 9", "above 3.0 rad/s"],
    ),
    ("yaw-rate-degrees", _yaw_rate_deg_small, ["imu.yaw_rate", "deg/s"]),
    ("accel-huge", _set("imu", "accel_y", 11, 45.0), ["imu.accel_y", "row 11", "above 30"]),
    ("accel-x-huge", _set("imu", "accel_x", 12, 45.0), ["imu.accel_x", "row 12", "above 30"]),
    ("accel-x-huge-negative", _set("imu", "accel_x", 13, -45.0), ["imu.accel_x", "row 13", "above 30"]),
    ("accel-in-g", _scale("imu", "accel_y", 1.0 / 9.81), ["imu.accel_y", "in g instead of m/s^2"]),
    ("steering-degrees", _scale("steering", "angle", 180.0 / np.pi), ["steering.angle", "degrees"]),
    ("steering-over-limit", _set("steering", "angle", 33, 1.15), ["steering.angle", "row 33", "steer_max"]),
    # a steering-wheel angle (16:1) stays below the steer_max and degree bounds here (0.83 rad at most)
    ("steering-wheel-angle", _scale("steering", "angle", 16.0), ["steering.angle", "16 x", "steering-wheel"]),
    ("steering-ratio-twice", _scale("steering", "angle", 1 / 16), ["steering.angle", "applied twice"]),
    ("steering-sign-flipped", _scale("steering", "angle", -1.0), ["steering.angle", "sign is flipped"]),
    ("no-wheelbase", _meta("wheelbase", _DELETE), ["metadata 'wheelbase'", "missing"]),
    ("no-vehicle", _meta("vehicle", _DELETE), ["metadata 'vehicle'", "missing"]),
    ("wheelbase-negative", _meta("wheelbase", -2.5), ["metadata 'wheelbase'", "outside"]),
    ("wheelbase-mm", _meta("wheelbase", 2580.0), ["metadata 'wheelbase'", "outside"]),
    ("wheelbase-string", _meta("wheelbase", "2.58"), ["metadata 'wheelbase'", "finite number"]),
    ("steer-max-degrees", _meta("steer_max", 61.0), ["metadata 'steer_max'", "degrees"]),
    ("steer-max-zero", _meta("steer_max", 0.0), ["metadata 'steer_max'", "outside"]),
    ("future-version", _meta("format_version", 99), ["metadata 'format_version'", "newer"]),
    ("declared-rate-wrong", _meta("rates", {"imu": 50.0}), ["imu.t", "metadata says 50.0 Hz"]),
    ("no-overlap", _shift("steering", 100.0), ["do not overlap"]),
    ("string-values", _as_strings("speed", "speed"), ["speed.speed", "wrong dtype"]),
    ("bool-values", _as_bool("imu", "yaw_rate"), ["imu.yaw_rate", "wrong dtype"]),
    ("stamps-in-ns", _int_ns("imu"), ["imu.t", "not in seconds"]),
    ("bool-optional", _as_bool("control", "command"), ["control.command", "wrong dtype bool"]),
    (
        "string-optional-duplicate",
        _strings_and_duplicate,
        ["control.mode", "wrong dtype", "control.t, row 10"],
    ),
    ("version-string", _meta("format_version", "1"), ["metadata 'format_version'", "not a format version"]),
    ("version-float", _meta("format_version", 1.0), ["metadata 'format_version'", "not a format version"]),
    ("version-bool", _meta("format_version", True), ["metadata 'format_version'", "not a format version"]),
    ("version-negative", _meta("format_version", -5), ["metadata 'format_version'", "not a format version"]),
    ("rates-not-object", _meta("rates", [100.0]), ["metadata 'rates'", "must be an object"]),
    ("rate-string", _meta("rates", {"imu": "100"}), ["metadata 'rates'", "stream 'imu' must be a finite"]),
    ("rate-negative", _meta("rates", {"imu": -100.0}), ["metadata 'rates'", "stream 'imu' must be a finite"]),
    ("rate-unknown-stream", _meta("rates", {"IMU": 100.0}), ["metadata 'rates'", "names stream 'IMU'"]),
]


@pytest.mark.parametrize("case", LOG_CASES, ids=[c[0] for c in LOG_CASES])
def test_malformed_log_is_rejected_naming_file_field_and_row(tmp_path, case):
    _, mutate, expected = case
    fn = tmp_path / "bad_log.parquet"
    write_log(mutate(good_log()), fn)
    with pytest.raises(LogValidationError) as err:
        read_log(fn)
    msg = str(err.value)
    assert str(fn) in msg
    for part in expected:
        assert part.lower() in msg.lower(), f"{part!r} not in {msg!r}"


def _write_table(fn, table):
    pq.write_table(table, fn)


def _table(fn):
    return pq.read_table(fn)


def _file_truncated(fn):
    data = fn.read_bytes()
    fn.write_bytes(data[: len(data) // 2])


def _file_empty(fn):
    fn.write_bytes(b"")


def _file_text(fn):
    fn.write_text("t,yaw_rate\n0,0\n")


def _file_removed(fn):
    fn.unlink()


def _file_a_folder(fn):
    fn.unlink()
    fn.mkdir()
    (fn / "part-0.parquet").write_bytes(b"")


def _file_bad_json(fn):
    table = _table(fn)
    _write_table(fn, table.replace_schema_metadata({META_KEY: b"{not json"}))


def _file_drop(col):
    def f(fn):
        table = _table(fn)
        _write_table(fn, table.drop_columns([col]))

    return f


def _file_null(col, row):
    def f(fn):
        table = _table(fn)
        i = table.column_names.index(col)
        values = table.column(col).to_pylist()
        values[row] = None
        _write_table(fn, table.set_column(i, col, pa.array(values, table.schema.field(col).type)))

    return f


def _file_no_rows(fn):
    table = _table(fn)
    _write_table(fn, table.slice(0, 0))


def _file_stream_of_lists(fn):
    """A foreign file whose 'stream' column holds lists (pyarrow cannot cast them to strings)."""
    table = _table(fn)
    i = table.column_names.index("stream")
    _write_table(fn, table.set_column(i, "stream", pa.array([[k] for k in range(table.num_rows)])))


FILE_CASES = [
    ("truncated", _file_truncated, ["not a readable parquet"]),
    ("empty", _file_empty, ["empty file"]),
    ("csv-not-parquet", _file_text, ["not a readable parquet"]),
    ("missing-file", _file_removed, ["no such file"]),
    ("a-folder", _file_a_folder, ["a folder, not a log file"]),  # it had said "column 'stream' missing"
    ("bad-metadata-json", _file_bad_json, ["metadata 'llpl'", "not valid json"]),
    ("no-stream-column", _file_drop("stream"), ["Parquet column 'stream'", "column 'stream' missing"]),
    ("no-t-column", _file_drop("t"), ["column 't' missing"]),
    ("no-rows", _file_no_rows, ["no rows"]),
    # had escaped as pyarrow's ArrowNotImplementedError, a traceback in the CLI
    ("stream-of-lists", _file_stream_of_lists, ["not a log of llpl's format", "unsupported cast"]),
    ("null-value", _file_null("imu.accel_y", 10), ["imu.accel_y", "row 10 (file row 10)", "null"]),
    ("null-stamp", _file_null("t", 2005), ["speed.t", "row 5 (file row 2005)", "null"]),
    (
        "null-stream-name",
        _file_null("stream", 7),
        ["Parquet column 'stream', file row 7", "stream name is null"],
    ),
]


@pytest.mark.parametrize("case", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_malformed_file_is_rejected_naming_file_field_and_row(tmp_path, case):
    _, mutate, expected = case
    fn = tmp_path / "bad_file.parquet"
    write_log(good_log(), fn)
    mutate(fn)
    with pytest.raises(LogValidationError) as err:
        read_log(fn)
    msg = str(err.value)
    assert str(fn) in msg
    for part in expected:
        assert part.lower() in msg.lower(), f"{part!r} not in {msg!r}"


def test_at_least_thirty_distinct_malformed_inputs():
    ids = [c[0] for c in LOG_CASES + FILE_CASES]
    assert len(set(ids)) == len(ids) >= 30


def test_good_log_round_trips_exactly(tmp_path):
    log = good_log()
    write_log(log, tmp_path / "a.parquet")
    back = read_log(tmp_path / "a.parquet")
    for name, stream in log.streams.items():
        for ch, v in stream.items():
            np.testing.assert_array_equal(back[name][ch], v)
    assert back.meta["validation"]["rates"]["steering"] == pytest.approx(10.0)
    assert back.meta["validation"]["gaps"] == [] and back.meta["validation"]["repairs"] == []


def test_validation_error_is_a_value_error():
    assert issubclass(LogValidationError, ValueError)


def test_exact_duplicate_is_dropped_only_with_repair_and_reported(tmp_path):
    log = good_log()
    spd = log.streams["speed"]
    for k in spd:
        spd[k] = np.insert(spd[k], 501, spd[k][500])
    fn = tmp_path / "dup.parquet"
    write_log(log, fn)
    with pytest.raises(LogValidationError, match=r"speed\.t, row 501 .*exact duplicate.*repair=True"):
        read_log(fn)
    fixed = read_log(fn, repair=True)
    assert len(fixed["speed"]["t"]) == len(spd["t"]) - 1
    (repair,) = fixed.meta["validation"]["repairs"]
    assert "speed: dropped 1 exactly duplicated row" in repair
    # the file itself is untouched: the repair lives in the returned log only
    import pyarrow.parquet as pq

    assert pq.read_metadata(fn).num_rows == sum(len(s["t"]) for s in log.streams.values())


def test_gaps_are_allowed_but_listed(tmp_path):
    log = good_log()
    imu = log.streams["imu"]
    keep = (imu["t"] < 5.0) | (imu["t"] >= 5.5)  # 0.5 s without IMU
    log.streams["imu"] = {k: v[keep] for k, v in imu.items()}
    fn = tmp_path / "gap.parquet"
    write_log(log, fn)
    back = read_log(fn)
    (gap,) = back.meta["validation"]["gaps"]
    assert gap["stream"] == "imu" and gap["row"] == 500
    assert gap["t_start"] == pytest.approx(4.99) and gap["t_end"] == pytest.approx(5.5)
    assert "gap of 0.510 s" in back.meta["validation"]["warnings"][0]


def test_validation_report_is_not_written_back(tmp_path):
    fn = tmp_path / "a.parquet"
    write_log(good_log(), fn)
    write_log(read_log(fn), tmp_path / "b.parquet")
    meta = json.loads(pq.read_schema(tmp_path / "b.parquet").metadata[META_KEY])
    assert "validation" not in meta


def test_every_problem_is_listed_not_only_the_first(tmp_path):
    log = _set("speed", "speed", 3, np.nan)(_set("imu", "yaw_rate", 7, np.inf)(good_log()))
    fn = tmp_path / "two.parquet"
    write_log(log, fn)
    with pytest.raises(LogValidationError) as err:
        read_log(fn)
    assert len(err.value.issues) == 2
    assert "imu.yaw_rate, row 7" in str(err.value) and "speed.speed, row 3" in str(err.value)


def _insert_copy(log, stream, at, change=None):
    """Row `at` of a stream once more after itself; `change`: a channel made to differ in the copy."""
    s = log.streams[stream]
    for k in s:
        s[k] = np.insert(s[k].astype(float) if k == change else s[k], at + 1, s[k][at])
    if change:
        s[change][at + 1] += 0.01
    return log


@pytest.mark.parametrize("repair", [False, True])
def test_the_first_differing_duplicate_is_named_and_no_repair_is_offered(tmp_path, repair):
    # an exact duplicate (row 101) before one with other values (row 302): a repair cannot fix the log
    log = _insert_copy(_insert_copy(good_log(), "imu", 300, change="yaw_rate"), "imu", 100)
    fn = tmp_path / "dups.parquet"
    write_log(log, fn)
    with pytest.raises(LogValidationError) as err:
        read_log(fn, repair=repair)
    (issue,) = err.value.issues
    assert (
        str(issue)
        == "imu.t, row 302 (file row 302): duplicated timestamp 3.000000 s: same timestamp, different values"
    )


def test_the_repair_hint_names_the_commands_that_exist(tmp_path):
    fn = tmp_path / "dup.parquet"
    write_log(_insert_copy(_insert_copy(good_log(), "imu", 300), "imu", 100), fn)
    with pytest.raises(LogValidationError) as err:
        read_log(fn)
    assert "imu.t, row 101 (file row 101): duplicated timestamp 1.000000 s: exact duplicate" in str(err.value)
    assert "(2 such rows; read with repair=True, or --repair of `llpl import csv|rosbag`, `train` or" in str(
        err.value
    )
    assert len(read_log(fn, repair=True)["imu"]["t"]) == len(good_log()["imu"]["t"])


def test_after_a_repair_later_problems_name_the_right_file_row(tmp_path):
    log = _insert_copy(_insert_copy(good_log(), "speed", 200), "speed", 100)
    log.streams["speed"]["t"][502] = 1.0  # row 502 of the file's speed rows goes backwards
    fn = tmp_path / "dup-back.parquet"
    write_log(log, fn)
    n_imu = len(log.streams["imu"]["t"])
    with pytest.raises(LogValidationError) as err:
        read_log(fn, repair=True)
    # row 500 of the repaired stream, two duplicates dropped before it: file row n_imu + 502
    assert f"speed.t, row 500 (file row {n_imu + 502}): timestamp goes backwards" in str(err.value)


def test_a_repair_that_leaves_one_sample_is_an_error_not_a_crash(tmp_path):
    log = good_log()
    log.streams["steering"] = {"t": np.array([5.0, 5.0]), "angle": np.array([0.01, 0.01])}
    fn = tmp_path / "one.parquet"
    write_log(log, fn)
    with pytest.raises(LogValidationError, match="stream 'steering': 1 sample"):
        read_log(fn, repair=True)


def test_write_log_goes_through_atomic_write(tmp_path, monkeypatch):
    """A failure while the file is flushed to disk (ENOSPC) leaves the old log and no temporary file."""
    import errno
    import os

    from llpl import files

    fn = tmp_path / "a.parquet"
    write_log(good_log(), fn)
    old = fn.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        write_log(good_log(5.0), fn)
    assert fn.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet"]


def test_format_version_1_is_read():
    from llpl.data import validate_log

    log = good_log()
    log.meta["format_version"] = 1
    back, report = validate_log(log)
    assert report.repairs == [] and back.meta["format_version"] == 1
    assert set(back.streams) == set(log.streams)
    for name, stream in log.streams.items():
        assert set(back[name]) == set(stream)
        for ch, v in stream.items():
            np.testing.assert_array_equal(back[name][ch], v)
