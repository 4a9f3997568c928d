"""Test bags for `auvtwin fit --mcap`, written by rosbags and mcap (not by us).

    bags.py bag CSV OUT SEED [STORAGE [VERSION]]
                               a rosbag2 folder (STORAGE mcap, the default,
                               or sqlite3; metadata VERSION 9 by default, 5
                               as Humble writes it: no message definitions)
                               from the episodes of CSV (`fit --data-out`):
                               /odom (nav_msgs/Odometry, ~10 Hz, stamp
                               jitter), /surge (auv_interfaces/msg/Surge, a
                               type auvtwin does not know: the same speed at
                               the same stamps), /cmd (std_msgs/Float64,
                               20 Hz, another phase, s / 10), and unrelated
                               topics; 2 s between episodes.
    bags.py bad OUT.mcap       one MCAP file with the channels the error
                               cases need.
"""

import csv
import sys
from collections import defaultdict

import numpy as np


def episodes(path):
    eps = defaultdict(lambda: ([], [], []))
    order = []
    with open(path) as f:
        for row in csv.DictReader(f):
            e = row["episode"]
            if e not in eps:
                order.append(e)
            t, v, s = eps[e]
            t.append(float(row["t"]))
            v.append(float(row["v"]))
            s.append(float(row["s"]))
    return [tuple(np.array(a) for a in eps[e]) for e in order]


SURGE_T = "auv_interfaces/msg/Surge"
SURGE_MSG = "std_msgs/Header header\nfloat64 speed  # m/s, forward\n"


def write_bag(csv_path, out, seed, storage="mcap", version=9):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(SURGE_MSG, SURGE_T))
    T = ts.types
    rng = np.random.default_rng(seed)
    odom_t = "nav_msgs/msg/Odometry"
    f64_t = "std_msgs/msg/Float64"
    str_t = "std_msgs/msg/String"
    vec_t = "geometry_msgs/msg/Vector3Stamped"

    def stamp(t):
        ns = int(round(t * 1e9))
        return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(t, frame):
        return T["std_msgs/msg/Header"](stamp=stamp(t), frame_id=frame)

    def odom(t, v):
        G = T
        return G[odom_t](
            header=header(t, "odom"),
            child_frame_id="base_link",
            pose=G["geometry_msgs/msg/PoseWithCovariance"](
                pose=G["geometry_msgs/msg/Pose"](
                    position=G["geometry_msgs/msg/Point"](x=t, y=0.0, z=-5.0),
                    orientation=G["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                covariance=np.zeros(36),
            ),
            twist=G["geometry_msgs/msg/TwistWithCovariance"](
                twist=G["geometry_msgs/msg/Twist"](
                    linear=G["geometry_msgs/msg/Vector3"](x=v, y=0.01, z=0.0),
                    angular=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.eye(6).flatten(),
            ),
        )

    msgs = []  # (log time ns, topic, type, message)
    start = 1_700_000_000.0
    for t, v, s in episodes(csv_path):
        t = t - t[0] + start
        dt = t[1] - t[0]
        n = len(t)
        # Speed: one Odometry per step, its stamp jittered (sd 2 ms), logged
        # 1-3 ms later.
        for k in range(n):
            ts_k = t[k] + float(np.clip(rng.normal(0.0, 0.002), -0.005, 0.005))
            vk = float(np.interp(ts_k, t, v))
            log = ts_k + rng.uniform(0.001, 0.003)
            msgs.append((log, "/odom", odom_t, odom(ts_k, vk)))
            msgs.append((log, "/surge", SURGE_T, T[SURGE_T](header=header(ts_k, "base_link"), speed=vk)))
        # Command: at 20 Hz, 1 ms after each step starts and half a step
        # later, the command in force (s / 10: --input-scale 10 undoes it).
        for k in range(n - 1):
            for phase in (0.001, 0.001 + dt / 2):
                msgs.append((t[k] + phase, "/cmd", f64_t, T[f64_t](data=float(s[k]) / 10.0)))
        # Unrelated topics.
        for k in range(0, n, 20):
            msgs.append((t[k] + 0.004, "/diagnostics", str_t, T[str_t](data=f"ok {k}")))
        for k in range(0, n, 2):
            msgs.append((t[k] + 0.007, "/depth", vec_t, T[vec_t](header=header(t[k], "map"), vector=T["geometry_msgs/msg/Vector3"](x=-5.0, y=0.0, z=0.0))))
        start = t[-1] + 2.0
    msgs.sort(key=lambda m: m[0])
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer(out, version=max(version, 8), storage_plugin=plugin) as w:
        conns = {}
        for topic, ty in [("/odom", odom_t), ("/surge", SURGE_T), ("/cmd", f64_t), ("/diagnostics", str_t), ("/depth", vec_t)]:
            conns[topic] = w.add_connection(topic, ty, typestore=ts)
        for log, topic, ty, m in msgs:
            w.write(conns[topic], int(round(log * 1e9)), ts.serialize_cdr(m, ty))
    if version < 8:
        as_humble(out)


def as_humble(out):
    """A sqlite3 bag as Humble's rosbag2 writes it (rosbags writes version 8
    and 9 only): metadata version 5, no message definitions in the bag."""
    import pathlib
    import sqlite3

    import yaml

    for db in pathlib.Path(out).glob("*.db3"):
        con = sqlite3.connect(db)
        con.execute("DROP TABLE IF EXISTS message_definitions")
        con.execute("ALTER TABLE topics DROP COLUMN type_description_hash")
        con.execute("UPDATE schema SET schema_version = 3, ros_distro = 'humble'")
        con.commit()
        con.close()
    meta_path = pathlib.Path(out) / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    info = meta["rosbag2_bagfile_information"]
    info["version"] = 5
    for key in ("custom_data", "ros_distro"):
        info.pop(key, None)
    for t in info["topics_with_message_count"]:
        t["topic_metadata"].pop("type_description_hash", None)
    meta_path.write_text(yaml.safe_dump(meta, sort_keys=False))


def write_bad(out):
    from mcap.writer import Writer

    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        js = w.register_schema(name="Speed", encoding="jsonschema", data=b'{"type":"object"}')
        cj = w.register_channel(topic="/json", message_encoding="json", schema_id=js)
        f64 = w.register_schema(name="std_msgs/msg/Float64", encoding="ros2msg", data=b"float64 data")
        broken = w.register_channel(topic="/broken", message_encoding="cdr", schema_id=f64)
        short = w.register_channel(topic="/short", message_encoding="cdr", schema_id=f64)
        for k in range(3):
            t = 1_000_000_000 + k * 100_000_000
            w.add_message(cj, log_time=t, publish_time=t, data=b'{"v": 1.0}')
            w.add_message(broken, log_time=t, publish_time=t, data=b"\x00\x01\x00\x00\x01\x02")
            w.add_message(short, log_time=t, publish_time=t, data=b"\x00\x01\x00\x00" + np.float64(k).tobytes())
        w.finish()


if __name__ == "__main__":
    if sys.argv[1] == "bag":
        write_bag(sys.argv[2], sys.argv[3], int(sys.argv[4]), *sys.argv[5:6], *map(int, sys.argv[6:7]))
    elif sys.argv[1] == "surge-msg":
        # The definition --msgdef takes for /surge.
        with open(sys.argv[2], "w") as f:
            f.write(SURGE_MSG + "\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
    elif sys.argv[1] == "bad":
        write_bad(sys.argv[2])
    else:
        sys.exit(f"unknown mode {sys.argv[1]}")
