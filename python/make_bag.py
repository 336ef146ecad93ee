"""Writes a small ROS bag with an independent writer (PyPI rosbags), for
selfcal's bag import tests: two LiDAR topics with unlike point layouts and
a /tf_static tree.

    python3 python/make_bag.py {mcap,db3,ros1} OUT

- /lidar/front/points: Ouster-like, organized 4 rows, x y z f32, padding,
  intensity f32, t u32 (ns from the stamp), ring u16; one NaN point.
- /lidar/rear/points: Hesai-like, unorganized, x y z f32, intensity f32,
  timestamp f64 (absolute seconds), ring u16; its fourth cloud is stamped
  before its third.
- /tf_static: base_link -> roof -> front_lidar, base_link -> rear_lidar.

The values are a function of (scan, point) that the tests recompute.
"""

import math
import struct
import sys
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

SCANS = 5
POINTS = 40
START_S = 1_700_000_000
START_NS = 500_000_000
PERIOD_NS = 100_000_000


def quat_rpy(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def point(scan, k):
    return (10.0 + 0.1 * k, 0.01 * scan, -1.5 + 0.001 * k, float(k), k % 16)


def main():
    kind, out = sys.argv[1], Path(sys.argv[2])
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    PointField, Header, Time = T["sensor_msgs/msg/PointField"], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]

    def header(sec, nsec, frame):
        stamp = Time(sec=sec, nanosec=nsec)
        return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    def tf(parent, child, xyz, rpy):
        x, y, z, w = quat_rpy(*rpy)
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(START_S, 0, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
            ),
        )

    tf_msg = T["tf2_msgs/msg/TFMessage"](
        transforms=[
            tf("base_link", "roof", (0.1, 0.0, 1.5), (0.0, 0.0, 0.0)),
            tf("roof", "front_lidar", (1.0, 0.0, 0.2), (0.0, 0.0, math.radians(5.0))),
            tf("base_link", "rear_lidar", (-1.5, 0.1, 1.7), (0.0, math.radians(2.0), math.radians(180.0))),
        ]
    )

    def field(name, offset, datatype):
        return PointField(name=name, offset=offset, datatype=datatype, count=1)

    def front(scan):
        step = 32
        data = bytearray(step * POINTS)
        for k in range(POINTS):
            x, y, z, inten, ring = point(scan, k)
            if k == 7:
                x = float("nan")
            struct.pack_into("<fff4xfIH", data, k * step, x, y, z, inten, k * 10_000, ring)
        sec, nsec = divmod(START_NS + scan * PERIOD_NS, 1_000_000_000)
        return T["sensor_msgs/msg/PointCloud2"](
            header=header(START_S + sec, nsec, "front_lidar"),
            height=4,
            width=POINTS // 4,
            fields=[field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("intensity", 16, 7), field("t", 20, 6), field("ring", 24, 4)],
            is_bigendian=False,
            point_step=step,
            row_step=step * POINTS // 4,
            data=np.frombuffer(bytes(data), dtype=np.uint8),
            is_dense=False,
        )

    def rear(scan, stamp_ns):
        step = 26
        data = bytearray(step * POINTS)
        stamp_s = START_S + stamp_ns * 1e-9
        for k in range(POINTS):
            x, y, z, inten, ring = point(scan, k)
            struct.pack_into("<ffffdH", data, k * step, -x, y, z, inten, stamp_s + k * 1e-4, ring)
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return T["sensor_msgs/msg/PointCloud2"](
            header=header(START_S + sec, nsec, "rear_lidar"),
            height=1,
            width=POINTS,
            fields=[field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("intensity", 12, 7), field("timestamp", 16, 8), field("ring", 24, 4)],
            is_bigendian=False,
            point_step=step,
            row_step=step * POINTS,
            data=np.frombuffer(bytes(data), dtype=np.uint8),
            is_dense=True,
        )

    cloud_t = "sensor_msgs/msg/PointCloud2"
    tf_t = "tf2_msgs/msg/TFMessage"
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(out)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(out, version=8, storage_plugin=plugin)
        ser = ts.serialize_cdr
    with writer as w:
        c_tf = w.add_connection("/tf_static", tf_t, typestore=ts)
        c_front = w.add_connection("/lidar/front/points", cloud_t, typestore=ts)
        c_rear = w.add_connection("/lidar/rear/points", cloud_t, typestore=ts)
        log0 = START_S * 1_000_000_000
        w.write(c_tf, log0, ser(tf_msg, tf_t))
        for i in range(SCANS):
            stamp = START_NS + i * PERIOD_NS
            # The rear's fourth cloud is stamped before its third.
            rear_stamp = stamp - 2 * PERIOD_NS if i == 3 else stamp
            log = log0 + stamp + 20_000_000
            w.write(c_front, log, ser(front(i), cloud_t))
            w.write(c_rear, log + 1, ser(rear(i, rear_stamp), cloud_t))


if __name__ == "__main__":
    main()
