"""CSV and ROS bag import: real bags written with rosbags itself, read back to the same values and stamps."""

import json
import math
import re

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from llpl.data import LogValidationError, read_log, write_log
from llpl.data.features import samples_from_log
from llpl.data.importers import import_csv, import_rosbag

VEH = {"vehicle": "bmw_320i", "wheelbase": 2.58, "steer_max": 1.066}
T0 = 1700000000.0  # a real epoch [s]: stamps keep their absolute time


def _signals(duration=5.0):
    """IMU 100 Hz, steering 10 Hz, speed 50 Hz of a car weaving at 10 m/s (SI units)."""
    ti = np.arange(0.0, duration, 0.01)
    ts = np.arange(0.0, duration, 0.1)
    tv = np.arange(0.0, duration, 0.02)
    r = 0.2 * np.sin(ti)
    return {
        "imu": (ti, r, 0.1 * np.cos(ti), 10.0 * r),
        "steering": (ts, 0.05 * np.sin(ts)),
        "speed": (tv, 10.0 + 0.1 * np.sin(tv)),
    }


ACKERMANN_MSG = """
std_msgs/Header header
AckermannDrive drive
================================================================================
MSG: ackermann_msgs/AckermannDrive
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
"""


def _write_bag(path, kind, header_offset=-0.02, steering="float64", speed="twist"):
    """Header stamps = true sample time; record time = stamp - header_offset (a logger that is late)."""
    ts = get_typestore(Stores.ROS2_HUMBLE if kind == "ros2" else Stores.ROS1_NOETIC)
    if steering == "ackermann" or speed == "ackermann":
        ts.register(get_types_from_msg(ACKERMANN_MSG, "ackermann_msgs/msg/AckermannDriveStamped"))
    T = ts.types
    Header, Time, V3 = (
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
    )
    ser = ts.serialize_cdr if kind == "ros2" else ts.serialize_ros1
    writer = Writer2(path, version=9) if kind == "ros2" else Writer1(path)

    def header(t, seq):
        stamp = Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return (
            Header(stamp=stamp, frame_id="base_link")
            if kind == "ros2"
            else Header(seq=seq, stamp=stamp, frame_id="base_link")
        )

    def ack(t, seq, angle=0.0, v=0.0):
        Ack, Drive = T["ackermann_msgs/msg/AckermannDriveStamped"], T["ackermann_msgs/msg/AckermannDrive"]
        return Ack(
            header=header(t, seq),
            drive=Drive(
                steering_angle=angle, steering_angle_velocity=0.0, speed=v, acceleration=0.0, jerk=0.0
            ),
        )

    sig = _signals()
    types = {
        "imu": "sensor_msgs/msg/Imu",
        "steering": {
            "float64": "std_msgs/msg/Float64",
            "ackermann": "ackermann_msgs/msg/AckermannDriveStamped",
        }[steering],
        "speed": {
            "twist": "geometry_msgs/msg/TwistStamped",
            "ackermann": "ackermann_msgs/msg/AckermannDriveStamped",
        }[speed],
    }
    with writer:
        conns = {n: writer.add_connection(f"/{n}", types[n], typestore=ts) for n in types}
        msgs = []
        for i, (t, r, ax, ay) in enumerate(zip(*sig["imu"], strict=True)):
            m = _imu(T, header(T0 + t, i), r, ax, ay)
            msgs.append((t, "imu", m))
        for i, (t, a) in enumerate(zip(*sig["steering"], strict=True)):
            m = T["std_msgs/msg/Float64"](data=a) if steering == "float64" else ack(T0 + t, i, angle=a)
            msgs.append((t, "steering", m))
        for i, (t, v) in enumerate(zip(*sig["speed"], strict=True)):
            if speed == "twist":
                tw = T["geometry_msgs/msg/Twist"](
                    linear=V3(x=v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0)
                )
                m = T["geometry_msgs/msg/TwistStamped"](header=header(T0 + t, i), twist=tw)
            else:
                m = ack(T0 + t, i, v=v)
            msgs.append((t, "speed", m))
        for t, name, m in sorted(msgs, key=lambda x: x[0]):
            record = T0 + t - header_offset
            writer.write(conns[name], int(round(record * 1e9)), ser(m, types[name]))
    return sig


@pytest.mark.parametrize("kind", ["ros2", "ros1"])
def test_bag_imports_with_header_stamps_and_exact_values(tmp_path, kind):
    path = tmp_path / ("bag" if kind == "ros2" else "drive.bag")
    sig = _write_bag(path, kind)
    log = import_rosbag(path, "/imu", "/steering", "/speed", vehicle_meta=VEH)
    ti, r, ax, ay = sig["imu"]
    np.testing.assert_allclose(log["imu"]["t"], T0 + ti, atol=2e-6)  # header stamps, not record time
    np.testing.assert_allclose(log["imu"]["yaw_rate"], r, atol=1e-12)
    np.testing.assert_allclose(log["imu"]["accel_x"], ax, atol=1e-12)
    np.testing.assert_allclose(log["imu"]["accel_y"], ay, atol=1e-12)
    np.testing.assert_allclose(log["speed"]["speed"], sig["speed"][1], atol=1e-12)
    np.testing.assert_allclose(log["speed"]["t"], T0 + sig["speed"][0], atol=2e-6)
    # Float64 has no header: its stamps are the record time (0.02 s late here), and the import says so
    np.testing.assert_allclose(log["steering"]["t"], T0 + sig["steering"][0] + 0.02, atol=2e-6)
    np.testing.assert_allclose(log["steering"]["angle"], sig["steering"][1], atol=1e-12)
    assert any("/steering: no header stamps" in w for w in log.meta["import"]["warnings"])
    assert log.meta["validation"]["rates"]["speed"] == pytest.approx(50.0, rel=1e-3)


def test_imported_bag_round_trips_and_becomes_features(tmp_path):
    _write_bag(tmp_path / "bag", "ros2")
    log = import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", vehicle_meta={"preset": "bmw_320i"})
    write_log(log, tmp_path / "bag.parquet")
    back = read_log(tmp_path / "bag.parquet")
    s = samples_from_log(back)
    assert len(s) > 400
    np.testing.assert_allclose(s.s[:, 0], 10.0, atol=0.11)  # speed [m/s]


def test_large_offset_between_header_stamp_and_record_time_is_reported(tmp_path):
    _write_bag(tmp_path / "bag", "ros2", header_offset=-0.5)
    log = import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", vehicle_meta=VEH)
    warnings = "\n".join(log.meta["import"]["warnings"])
    assert "/imu: header stamps differ from record time by up to -0.500 s" in warnings
    assert "/speed: header stamps differ" in warnings


def test_small_offset_is_not_reported(tmp_path):
    _write_bag(tmp_path / "bag", "ros2", header_offset=-0.02)
    log = import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", vehicle_meta=VEH)
    assert not any("differ" in w for w in log.meta["import"]["warnings"])


def test_ackermann_steering_and_speed_from_a_ros1_bag(tmp_path):
    # ROS 1 bags carry their message definitions, so a type missing from rosbags' store still reads
    sig = _write_bag(tmp_path / "a.bag", "ros1", steering="ackermann", speed="ackermann")
    log = import_rosbag(tmp_path / "a.bag", "/imu", "/steering", "/speed", vehicle_meta=VEH)
    assert log.meta["import"]["fields"] == {"steering": "drive.steering_angle", "speed": "drive.speed"}
    np.testing.assert_allclose(log["steering"]["angle"], sig["steering"][1], atol=1e-7)  # float32
    np.testing.assert_allclose(log["steering"]["t"], T0 + sig["steering"][0], atol=2e-6)  # header stamps


def test_steering_scale_converts_a_steering_wheel_angle(tmp_path):
    sig = _write_bag(tmp_path / "bag", "ros2")
    log = import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", vehicle_meta=VEH, steering_scale=0.5)
    np.testing.assert_allclose(log["steering"]["angle"], 0.5 * sig["steering"][1], atol=1e-12)


@pytest.mark.parametrize(
    "args, message",
    [
        (("/nope", "/steering", "/speed"), "topic /nope not in the bag"),
        (("/speed", "/steering", "/speed"), "expected sensor_msgs/msg/Imu"),
        (("/imu", "/speed", "/speed"), "give --steering-field"),
    ],
)
def test_bag_with_wrong_topics_is_rejected_clearly(tmp_path, args, message):
    _write_bag(tmp_path / "bag", "ros2")
    with pytest.raises(ValueError, match=message):
        import_rosbag(tmp_path / "bag", *args, vehicle_meta=VEH)


def test_wrong_field_names_the_fields_there_are(tmp_path):
    _write_bag(tmp_path / "bag", "ros2")
    with pytest.raises(ValueError, match=r"no field 'twist.linear.q'.*\['x', 'y', 'z'\]"):
        import_rosbag(
            tmp_path / "bag", "/imu", "/steering", "/speed", speed_field="twist.linear.q", vehicle_meta=VEH
        )


def _imu(T, header, yaw_rate, ax, ay):
    """A sensor_msgs/Imu message of the typestore's types `T`: yaw rate and planar accelerations."""
    V3 = T["geometry_msgs/msg/Vector3"]
    return T["sensor_msgs/msg/Imu"](
        header=header,
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9),
        angular_velocity=V3(x=0.0, y=0.0, z=yaw_rate),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V3(x=ax, y=ay, z=9.81),
        linear_acceleration_covariance=np.zeros(9),
    )


def _write_ros1(path, connections):
    """A ROS 1 bag of the weaving signals with connections of our choice: (topic, msgtype, callerid, which)
    where `which` picks the IMU messages a connection carries (i -> bool) or is "ack" (AckermannDriveStamped
    steering and speed at 10 Hz) or "float" (Float64 at 10 Hz)."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(ACKERMANN_MSG, "ackermann_msgs/msg/AckermannDriveStamped"))
    T = ts.types

    def header(t, i):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        return T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="base_link")

    sig = _signals()
    msgs = []
    with Writer1(path) as writer:
        for topic, msgtype, caller, which in connections:
            conn = writer.add_connection(topic, msgtype, typestore=ts, callerid=caller)
            if which in ("ack", "float"):
                for i, (t, a) in enumerate(zip(*sig["steering"], strict=True)):
                    if which == "float":
                        m = T["std_msgs/msg/Float64"](data=a)
                    else:
                        drive = T["ackermann_msgs/msg/AckermannDrive"](
                            steering_angle=a,
                            steering_angle_velocity=0.0,
                            speed=10.0,
                            acceleration=0.0,
                            jerk=0.0,
                        )
                        m = T[msgtype](header=header(T0 + t, i), drive=drive)
                    msgs.append((t, conn, ts.serialize_ros1(m, msgtype)))
                continue
            for i, (t, r, ax, ay) in enumerate(zip(*sig["imu"], strict=True)):
                if not which(i):
                    continue
                m = _imu(T, header(T0 + t, i), r, ax, ay)
                msgs.append((t, conn, ts.serialize_ros1(m, "sensor_msgs/msg/Imu")))
        for t, conn, raw in sorted(msgs, key=lambda x: x[0]):
            writer.write(conn, int(round((T0 + t) * 1e9)), raw)
    return sig


ACK = "ackermann_msgs/msg/AckermannDriveStamped"
IMU = "sensor_msgs/msg/Imu"


def test_one_ackermann_topic_gives_both_steering_and_speed(tmp_path):
    sig = _write_ros1(tmp_path / "a.bag", [("/imu", IMU, "/a", lambda i: True), ("/ack", ACK, "/a", "ack")])
    log = import_rosbag(tmp_path / "a.bag", "/imu", "/ack", "/ack", vehicle_meta=VEH)
    np.testing.assert_allclose(log["steering"]["angle"], sig["steering"][1], atol=1e-7)  # float32
    np.testing.assert_allclose(log["steering"]["t"], T0 + sig["steering"][0], atol=2e-6)
    np.testing.assert_allclose(log["speed"]["speed"], 10.0)
    np.testing.assert_array_equal(log["speed"]["t"], log["steering"]["t"])  # each message read once


def test_every_publisher_of_a_topic_is_read(tmp_path):
    # two nodes publish on /imu (one connection each, ROS 1): every IMU message is imported
    sig = _write_ros1(
        tmp_path / "two.bag",
        [("/imu", IMU, "/a", lambda i: i % 2 == 0), ("/imu", IMU, "/b", lambda i: i % 2 == 1),
         ("/ack", ACK, "/a", "ack")],
    )  # fmt: skip
    log = import_rosbag(tmp_path / "two.bag", "/imu", "/ack", "/ack", vehicle_meta=VEH)
    np.testing.assert_allclose(log["imu"]["t"], T0 + sig["imu"][0], atol=2e-6)
    np.testing.assert_allclose(log["imu"]["yaw_rate"], sig["imu"][1], atol=1e-12)


def test_a_topic_published_with_two_message_types_is_refused(tmp_path):
    _write_ros1(
        tmp_path / "mixed.bag",
        [("/imu", IMU, "/a", lambda i: True), ("/steer", ACK, "/a", "ack"),
         ("/steer", "std_msgs/msg/Float64", "/b", "float")],
    )  # fmt: skip
    with pytest.raises(
        ValueError, match=r"mixed\.bag: topic /steer is published with different message types"
    ):
        import_rosbag(tmp_path / "mixed.bag", "/imu", "/steer", "/steer", vehicle_meta=VEH)


@pytest.mark.parametrize(
    "field, message",
    [
        (
            "twist.linear",
            "field 'twist.linear' is a geometry_msgs__msg__Vector3 message (fields ['x', 'y', 'z'])",
        ),
        ("header.frame_id", "field 'header.frame_id' is str 'base_link', not a number"),
    ],
)
def test_a_field_that_holds_no_number_is_named(tmp_path, field, message):
    _write_bag(tmp_path / "bag", "ros2")
    with pytest.raises(ValueError) as err:
        import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", speed_field=field, vehicle_meta=VEH)
    assert f"{tmp_path / 'bag'}: topic /speed: {message}" in str(err.value)


def test_not_a_bag_is_rejected(tmp_path):
    (tmp_path / "x.bag").write_text("hello")
    with pytest.raises(LogValidationError, match="not a readable ROS bag"):
        import_rosbag(tmp_path / "x.bag", "/imu", "/steering", "/speed", vehicle_meta=VEH)


def test_bag_without_vehicle_metadata_fails_validation(tmp_path):
    _write_bag(tmp_path / "bag", "ros2")
    with pytest.raises(LogValidationError, match="metadata 'wheelbase': missing"):
        import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed")


# ------------------------------------------------------------------------------------------------- CSV
MAPPING = {
    "time": {"column": "time_ms", "unit": "ms"},
    "channels": {
        "imu.yaw_rate": {"column": "gyro_z", "unit": "deg/s"},
        "imu.accel_x": {"column": "acc_x", "unit": "g"},
        "imu.accel_y": {"column": "acc_y", "unit": "g"},
        "speed.speed": {"column": "v", "unit": "km/h"},
        "steering.angle": {"column": "wheel", "unit": "deg", "scale": 1.0 / 16.0},  # steering ratio 16
    },
}


def _write_csv(fn, sig=None, edit=None):
    """One CSV at the IMU rate; speed (50 Hz) and steering (10 Hz) cells are empty between their samples."""
    sig = sig or _signals()
    ti, r, ax, ay = sig["imu"]
    lines = ["time_ms,gyro_z,acc_x,acc_y,v,wheel"]
    sv = dict(zip(np.rint(sig["speed"][0] * 100).astype(int), sig["speed"][1], strict=True))
    ss = dict(zip(np.rint(sig["steering"][0] * 100).astype(int), sig["steering"][1], strict=True))
    for k, t in enumerate(ti):
        v = f"{sv[k] * 3.6:.12g}" if k in sv else ""
        w = f"{math.degrees(ss[k]) * 16:.12g}" if k in ss else ""
        g = 9.80665
        lines.append(f"{t * 1000:.6f},{math.degrees(r[k]):.12g},{ax[k] / g:.12g},{ay[k] / g:.12g},{v},{w}")
    if edit:
        lines = edit(lines)
    fn.write_text("\n".join(lines) + "\n")
    return sig


def test_csv_import_converts_declared_units_to_si(tmp_path):
    sig = _write_csv(tmp_path / "drive.csv")
    log = import_csv(tmp_path / "drive.csv", MAPPING, VEH)
    ti, r, ax, ay = sig["imu"]
    np.testing.assert_allclose(log["imu"]["t"], ti, atol=1e-9)
    np.testing.assert_allclose(log["imu"]["yaw_rate"], r, atol=1e-9)
    np.testing.assert_allclose(log["imu"]["accel_y"], ay, atol=1e-9)
    np.testing.assert_allclose(log["speed"]["speed"], sig["speed"][1], atol=1e-9)
    np.testing.assert_allclose(log["speed"]["t"], sig["speed"][0], atol=1e-9)
    np.testing.assert_allclose(log["steering"]["angle"], sig["steering"][1], atol=1e-9)
    assert len(log["steering"]["t"]) == len(sig["steering"][0])
    assert log.meta["source"] == "csv:drive.csv"


def test_csv_mapping_from_a_json_file_and_round_trip(tmp_path):
    sig = _write_csv(tmp_path / "drive.csv")
    (tmp_path / "map.json").write_text(json.dumps(MAPPING))
    log = import_csv(tmp_path / "drive.csv", tmp_path / "map.json", {"preset": "bmw_320i"})
    same = import_csv(tmp_path / "drive.csv", MAPPING, {"preset": "bmw_320i"})  # the mapping as a dict
    for stream in ("imu", "speed", "steering"):
        assert set(log[stream]) == set(same[stream])
        for ch, v in same[stream].items():
            np.testing.assert_array_equal(log[stream][ch], v)
    (ti, r, ax, ay), (tv, v), (ts, a) = sig["imu"], sig["speed"], sig["steering"]
    np.testing.assert_allclose(log["imu"]["t"], ti, atol=1e-9)
    np.testing.assert_allclose(log["imu"]["yaw_rate"], r, atol=1e-9)
    np.testing.assert_allclose(log["imu"]["accel_x"], ax, atol=1e-9)
    np.testing.assert_allclose(log["imu"]["accel_y"], ay, atol=1e-9)
    np.testing.assert_allclose(log["speed"]["t"], tv, atol=1e-9)
    np.testing.assert_allclose(log["speed"]["speed"], v, atol=1e-9)
    np.testing.assert_allclose(log["steering"]["t"], ts, atol=1e-9)
    np.testing.assert_allclose(log["steering"]["angle"], a, atol=1e-9)
    write_log(log, tmp_path / "drive.parquet")
    back = read_log(tmp_path / "drive.parquet")
    for stream in ("imu", "speed", "steering"):  # the Parquet file holds exactly what was imported
        for ch, values in log[stream].items():
            np.testing.assert_array_equal(back[stream][ch], values)
    assert len(samples_from_log(back)) > 400


def test_a_mapping_s_offset_is_added_after_the_unit_conversion(tmp_path):
    _write_csv(tmp_path / "drive.csv")
    plain = import_csv(tmp_path / "drive.csv", MAPPING, VEH)
    m = _mapping_with("steering.angle", {**MAPPING["channels"]["steering.angle"], "offset": 0.01})  # [rad]
    m["time"] = {**MAPPING["time"], "offset": 100.0}  # [s]
    log = import_csv(tmp_path / "drive.csv", m, VEH)
    np.testing.assert_array_equal(log["steering"]["angle"], plain["steering"]["angle"] + 0.01)
    for stream in ("imu", "speed", "steering"):  # the time offset moves every stream's clock
        np.testing.assert_array_equal(log[stream]["t"], plain[stream]["t"] + 100.0)
    np.testing.assert_array_equal(log["imu"]["yaw_rate"], plain["imu"]["yaw_rate"])  # no offset: unchanged


def _mapping_with(key, spec):
    m = json.loads(json.dumps(MAPPING))
    m["channels"][key] = spec
    return m


def _renamed(key, typo):
    m = json.loads(json.dumps(MAPPING))
    m["channels"][typo] = m["channels"].pop(key)
    return m


@pytest.mark.parametrize(
    "mapping, message",
    [
        # a typo of a required channel is named as the mapping's, not blamed on the CSV
        (_renamed("steering.angle", "steering.angel"), "'steering.angel' .* did you mean 'steering.angle'"),
        (_mapping_with("imu.yaw_rate", {"column": "gyro_z"}), "imu.yaw_rate: 'unit' missing"),
        (_mapping_with("imu.yaw_rate", {"column": "gyro_z", "unit": "rpm"}), "unit 'rpm' is not one of"),
        (
            _mapping_with("imu.yaw_rate", {"column": "gz", "unit": "deg/s"}),
            "CSV column 'gz': missing from the CSV",
        ),
        (_mapping_with("yaw_rate", {"column": "gyro_z", "unit": "deg/s"}), "name it stream.channel"),
        ({"channels": {}}, "needs 'time' and 'channels'"),
        # malformed entries: each a ValueError naming the mapping's key, never a KeyError or TypeError
        (_mapping_with("truth.x", {"col": "v"}), "mapping truth.x: needs {'column'"),
        (_mapping_with("truth.x", "v"), "mapping truth.x: needs {'column'"),
        (
            _mapping_with("truth.x", {"column": "v", "scale": "abc"}),
            "mapping truth.x: 'scale' must be a finite",
        ),
        (_mapping_with("speed.speed", {"column": "v", "unit": "km/h", "scale": "abc"}), "'scale' must be a"),
        (_mapping_with("speed.speed", {"column": "v", "unit": "km/h", "scale": 0}), "'scale' 0"),
        (
            _mapping_with("speed.speed", {"column": "v", "unit": ["km/h"]}),
            "mapping speed.speed: unit must be",
        ),
        (_mapping_with("speed.speed", {"column": "v", "unit": "km/h", "sacle": 2}), "unknown key(s) 'sacle'"),
        (
            _mapping_with("truth.x", {"column": "v", "unit": "furlong"}),
            "mapping truth.x: unit 'furlong' is not",
        ),
        (_mapping_with("imu.t", {"column": "v"}), "mapping channel 'imu.t': t is the time column"),
        ({"time": MAPPING["time"], "channels": []}, "mapping channels: needs an object"),
        ({"time": "time_ms", "channels": MAPPING["channels"]}, "mapping time: needs {'column'"),
        ({**MAPPING, "delimiter": ""}, "mapping delimiter: one character"),
        ({**MAPPING, "delimiter": ";;"}, "mapping delimiter: one character"),
        ({**MAPPING, "delimeter": ";"}, "mapping: unknown key(s) 'delimeter'"),
        ([MAPPING], "mapping: a dict or a JSON file's path"),
    ],
)
def test_bad_csv_mapping_is_rejected_clearly(tmp_path, mapping, message):
    _write_csv(tmp_path / "drive.csv")
    with pytest.raises(ValueError) as err:
        import_csv(tmp_path / "drive.csv", mapping, VEH)
    assert message in str(err.value) or re.search(message, str(err.value)), str(err.value)


def test_a_malformed_mapping_file_is_named(tmp_path):
    _write_csv(tmp_path / "drive.csv")
    (tmp_path / "map.json").write_text(json.dumps(_mapping_with("truth.x", "v")))
    with pytest.raises(ValueError, match=r"map\.json: mapping truth\.x: needs"):
        import_csv(tmp_path / "drive.csv", tmp_path / "map.json", VEH)
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ValueError, match=r"list\.json: mapping: must be a JSON object"):
        import_csv(tmp_path / "drive.csv", tmp_path / "list.json", VEH)


def test_a_declared_unit_converts_a_channel_of_an_optional_stream(tmp_path):
    _write_csv(tmp_path / "drive.csv")
    m = _mapping_with("truth.yaw_rate", {"column": "gyro_z", "unit": "deg/s"})
    m["channels"]["odometry.speed"] = {"column": "v", "unit": "km/h", "scale": 2.0}
    log = import_csv(tmp_path / "drive.csv", m, VEH)
    np.testing.assert_allclose(log["truth"]["yaw_rate"], log["imu"]["yaw_rate"], rtol=1e-12)  # rad/s
    np.testing.assert_allclose(log["odometry"]["speed"], 2.0 * log["speed"]["speed"], rtol=1e-12)


def test_csv_lines_are_counted_across_blank_lines(tmp_path):
    def blank_then(edit):
        def f(lines):
            lines = edit(lines)
            lines.insert(20, "")  # line 21 blank: every later row one line further down
            return lines

        return f

    for edit, message in (
        (blank_then(_replace_cell(100, 1, "nan")), "imu.yaw_rate, row 98 (file row 101): value is nan"),
        (
            blank_then(_replace_cell(100, 1, "oops")),
            "CSV column 'gyro_z', file row 101: 'oops' is not a number",
        ),
        (blank_then(_replace_cell(102, 2, "")), "stream 'imu', file row 103: column(s) acc_x empty"),
    ):
        _write_csv(tmp_path / "drive.csv", edit=edit)
        with pytest.raises(LogValidationError) as err:
            import_csv(tmp_path / "drive.csv", MAPPING, VEH)
        assert message in str(err.value), str(err.value)


def test_a_column_named_twice_in_the_csv_header_is_refused(tmp_path):
    def twice(lines):
        return [line + ("," + line.split(",")[4]) for line in lines]  # the speed column "v" once more

    _write_csv(tmp_path / "drive.csv", edit=twice)
    with pytest.raises(LogValidationError, match="CSV column 'v', file row 1: appears twice in the header"):
        import_csv(tmp_path / "drive.csv", MAPPING, VEH)


def test_an_extra_channel_beside_the_required_one_it_resembles_is_kept(tmp_path):
    _write_csv(tmp_path / "drive.csv")
    m = _mapping_with("imu.accel_z", {"column": MAPPING["channels"]["imu.accel_y"]["column"]})
    log = import_csv(tmp_path / "drive.csv", m, VEH)
    # an optional channel is taken as the number it is (here g), a required one converted to SI
    np.testing.assert_allclose(log["imu"]["accel_z"] * 9.80665, log["imu"]["accel_y"])


def _replace_cell(line_no, col, value):
    def edit(lines):
        cells = lines[line_no - 1].split(",")
        cells[col] = value
        lines[line_no - 1] = ",".join(cells)
        return lines

    return edit


@pytest.mark.parametrize(
    "edit, message",
    [
        (_replace_cell(42, 1, "oops"), "CSV column 'gyro_z', file row 42: 'oops' is not a number"),
        (_replace_cell(52, 2, ""), "stream 'imu', file row 52: column(s) acc_x empty"),
        (_replace_cell(12, 1, "nan"), "imu.yaw_rate, row 10 (file row 12): value is nan"),
        (_replace_cell(30, 0, "2.0"), "imu.t, row 28 (file row 30): timestamp goes backwards"),
        (lambda lines: [*lines[:60], lines[60][:5]], "line 61 has another number of cells than the header"),
    ],
)
def test_bad_csv_cells_are_named_by_line(tmp_path, edit, message):
    _write_csv(tmp_path / "drive.csv", edit=edit)
    with pytest.raises(ValueError) as err:
        import_csv(tmp_path / "drive.csv", MAPPING, VEH)
    assert str(tmp_path / "drive.csv") in str(err.value)
    assert message in str(err.value)


@pytest.mark.parametrize("scale", [0.0, float("nan"), float("inf")])
def test_a_rosbag_steering_scale_of_zero_or_not_finite_is_refused(tmp_path, scale):
    """The CSV mapping refuses a 'scale' of 0; the bag importer had made every steering angle 0 (or NaN)."""
    with pytest.raises(ValueError, match="steering_scale must be finite and not 0"):
        import_rosbag(tmp_path / "bag", "/imu", "/steering", "/speed", steering_scale=scale)
