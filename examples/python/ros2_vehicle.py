"""A ROS 2 vehicle stand-in on rmw_zenoh's wire, for users without ROS.

    pip install eclipse-zenoh==1.10.2 rosbags==0.11.9
    auvtwin router -l tcp/127.0.0.1:7447 &
    python3 examples/python/ros2_vehicle.py --connect tcp/127.0.0.1:7447 --rtf 4

A Gazebo-like LRAUV: surge speed from its own plant (parameters that are
not auvtwin's lrauv preset), integrated at 100 Hz of simulated time and run
`--rtf` times faster than real time. It publishes `nav_msgs/msg/Odometry` on
/model/{v}/odometry at 10 Hz of its simulated time, `header.stamp` that
time, and applies each `std_msgs/msg/Float64` on
/model/{v}/joint/propeller_joint/cmd_vel as it comes: the topics Gazebo's
LRAUV has under ros_gz_bridge.

It speaks rmw_zenoh as rmw_zenoh_cpp does (written from its sources:
liveliness_utils.cpp, attachment_helpers.cpp, rmw_publisher_data.cpp,
qos.cpp; see docs/PROTOCOL.md): samples on
`<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>`, the hash as
rosbags computes it; a 33-byte attachment (sequence, source timestamp, gid)
on each; liveliness tokens for its node, its publisher and its
subscription. With `--naming dds-bridge` it speaks as zenoh-bridge-ros2dds
does instead (the topic's name is the key, no attachment, no tokens).

It writes what it saw: `--log` a CSV of its simulated time, true speed and
propeller command per step; `--summary` a JSON object (odometry sent,
commands received, their sequence numbers and latencies, the ROS 2 graph
it found on `@ros2_lv/<domain>/**`). `--faults` sends what a real vehicle
sometimes does (see FAULTS).
"""

import argparse
import hashlib
import json
import math
import random
import struct
import sys
import threading
import time

FAULTS = """faults, comma-separated, each KIND@T (simulated seconds):
  nan@T        odometry with a NaN speed
  wrongtype@T  a TwistStamped on the odometry topic, its key naming that type
  badcdr@T     three bytes that are not CDR, on the odometry key
  dup@T        the last odometry again, same stamp
  reorder@T    an odometry stamped half a period before the last
  stop@T:D     no odometry for D simulated seconds
  deaf@T:D     no subscriber on the command topic for D simulated seconds
and plant changes, KIND@T:X (the vehicle itself, not its wire):
  drag@T:X     the hull's drag times X from T on (fouling)
  thrust@T:X   the propeller's thrust times X from T on (wear)"""

ODOM_T = "nav_msgs/msg/Odometry"
CMD_T = "std_msgs/msg/Float64"
TWIST_T = "geometry_msgs/msg/TwistStamped"
# rmw_zenoh's default QoS: reliable, volatile, keep last 42; what equals it is
# left empty. Reliable, volatile, keep last 10 (rclcpp's default profile):
QOS_10 = "::,10:,:,:,,"


def dds_type(ros_type):
    pkg, _, name = ros_type.split("/")
    return f"{pkg}::msg::dds_::{name}_"


def mangle(name):
    return name.replace("/", "%")


class Plant:
    """Surge: (m - X_udot) v' = X_|u|u |v| v + (1 - t) rho D^4 a1 |s| s."""

    def __init__(self, drag_scale, thrust_scale, noise, seed):
        self.m = 146.471 + 4.876161
        self.drag = -6.2282 * drag_scale
        self.k_thrust = 1000.0 * 0.2**4 * 0.004422 * thrust_scale
        self.v = 0.0
        self.s = 0.0
        self.noise = noise
        self.rng = random.Random(seed)

    def vdot(self, v):
        return (self.drag * abs(v) * v + self.k_thrust * abs(self.s) * self.s) / self.m

    def step(self, dt):
        v = self.v
        k1 = self.vdot(v)
        k2 = self.vdot(v + 0.5 * dt * k1)
        k3 = self.vdot(v + 0.5 * dt * k2)
        k4 = self.vdot(v + dt * k3)
        self.v = v + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def measured(self):
        return self.v + self.rng.gauss(0.0, self.noise)


def parse_faults(text):
    out = []
    for item in filter(None, (text or "").split(",")):
        kind, _, rest = item.partition("@")
        at, _, dur = rest.partition(":")
        out.append((kind, float(at), float(dur or 0.0)))
    return out


def percentile(xs, p):
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(math.ceil(p / 100.0 * len(xs))) - 1)]


class Vehicle:
    def __init__(self, a):
        import zenoh
        from rosbags.typesys import Stores, get_typestore

        self.a = a
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.T = self.ts.types
        self.hash = {t: self.ts.hash_rihs01(t) for t in (ODOM_T, CMD_T, TWIST_T)}
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(a.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if a.connect:
            conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
        self.session = zenoh.open(conf)
        self.zid = str(self.session.zid())
        v = a.vehicle
        self.odom_topic = f"/model/{v}/odometry"
        self.cmd_topic = f"/model/{v}/joint/propeller_joint/cmd_vel"
        self.plant = Plant(a.drag_scale, a.thrust_scale, a.noise, a.seed)
        self.lock = threading.Lock()
        self.commands = []  # (wall s, sim s, value, sequence or None)
        self.bad_attachments = 0
        self.undecodable = 0
        self.sent = []  # (wall s, sim s) of each odometry
        self.seq = 0
        self.t = 0.0
        self.tokens = []
        self.sub = None
        self.bag = [] if a.bag else None
        self.pub_odom = self.session.declare_publisher(self.key(self.odom_topic, ODOM_T))
        self.pub_wrong = None
        node = f"{v}_gazebo"
        if a.naming == "rmw-zenoh":
            d = a.domain
            base = f"@ros2_lv/{d}/{self.zid}/0"
            self.node_token = f"{base}/0/NN/%/%/{node}"
            self.pub_token = (
                f"{base}/1/MP/%/%/{node}/{mangle(self.odom_topic)}/"
                f"{dds_type(ODOM_T)}/{self.hash[ODOM_T]}/{QOS_10}"
            )
            self.sub_token = (
                f"{base}/2/MS/%/%/{node}/{mangle(self.cmd_topic)}/"
                f"{dds_type(CMD_T)}/{self.hash[CMD_T]}/{QOS_10}"
            )
            for k in (self.node_token, self.pub_token, self.sub_token):
                self.tokens.append(self.session.liveliness().declare_token(k))
            # rmw_zenoh's gid is the XXH3-128 of the token; any 16 bytes that
            # stay the same identify this publisher to a reader that does not
            # check it (the bridge does not).
            self.gid = hashlib.sha256(self.pub_token.encode()).digest()[:16]
        self.subscribe()

    def key(self, topic, ros_type):
        stripped = topic.strip("/")
        if self.a.naming == "dds-bridge":
            return stripped
        return f"{self.a.domain}/{stripped}/{dds_type(ros_type)}/{self.hash[ros_type]}"

    def subscribe(self):
        self.sub = self.session.declare_subscriber(self.key(self.cmd_topic, CMD_T), self.on_command)

    def on_command(self, sample):
        wall = time.monotonic()
        data = bytes(sample.payload.to_bytes())
        seq = None
        if self.a.naming == "rmw-zenoh":
            att = sample.attachment
            raw = bytes(att.to_bytes()) if att is not None else b""
            if len(raw) == 33 and raw[16] == 16:
                seq, _stamp = struct.unpack_from("<qq", raw)
            else:
                self.bad_attachments += 1
        try:
            value = float(self.ts.deserialize_cdr(data, CMD_T).data)
        except Exception:
            self.undecodable += 1
            return
        with self.lock:
            self.plant.s = value
            self.commands.append((wall, self.t, value, seq))

    def attachment(self):
        self.seq += 1
        return struct.pack("<qq", self.seq, time.time_ns()) + bytes([16]) + self.gid

    def put(self, payload, key_publisher=None):
        pub = key_publisher or self.pub_odom
        if self.a.naming == "rmw-zenoh":
            pub.put(payload, attachment=self.attachment())
        else:
            pub.put(payload)

    def stamp_of(self, t):
        """The stamp of simulated time t: the vehicle's clock (scaled by
        --clock-scale, jittered by --stamp-jitter ms)."""
        j = self.a.stamp_jitter * 1e-3
        return t * self.a.clock_scale + (self.plant.rng.gauss(0.0, j) if j > 0 else 0.0)

    def odometry(self, t, v):
        T = self.T
        ns = int(round(t * 1e9))
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        import numpy as np

        m = T[ODOM_T](
            header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="odom"),
            child_frame_id=f"{self.a.vehicle}/base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=-5.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                covariance=np.zeros(36),
            ),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.zeros(36),
            ),
        )
        return bytes(self.ts.serialize_cdr(m, ODOM_T))

    def fault(self, kind, t, last):
        """`last`: the odometry just sent."""
        if kind == "nan":
            self.put(self.odometry(t, float("nan")))
        elif kind == "wrongtype":
            T = self.T
            if self.pub_wrong is None:
                self.pub_wrong = self.session.declare_publisher(self.key(self.odom_topic, TWIST_T))
            sec = int(t)
            m = T[TWIST_T](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id="odom"
                ),
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=9.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
            )
            self.put(bytes(self.ts.serialize_cdr(m, TWIST_T)), self.pub_wrong)
        elif kind == "badcdr":
            self.put(b"\x00\x01\x00")
        elif kind == "dup":
            self.put(last)
        elif kind == "reorder":
            self.put(self.odometry(t - 0.05, self.plant.v))

    def graph(self):
        """The bridge's node, subscription and publisher, as a ROS 2 graph
        sees them: every token on @ros2_lv/<domain>/** that is not ours."""
        found = {"NN": [], "MS": [], "MP": []}
        replies = self.session.liveliness().get(f"@ros2_lv/{self.a.domain}/**", timeout=2.0)
        for r in replies:
            try:
                key = str(r.ok.key_expr)
            except Exception:
                continue
            parts = key.split("/")
            if len(parts) < 9 or parts[2] == self.zid:
                continue
            entity = parts[5]
            if entity not in found:
                continue
            item = {"key": key, "node": parts[8]}
            if entity != "NN" and len(parts) >= 13:
                item.update(
                    topic=parts[9].replace("%", "/"),
                    type=parts[10],
                    hash=parts[11],
                    qos=parts[12],
                )
            found[entity].append(item)
        expected = {
            "MS": (self.odom_topic, dds_type(ODOM_T), self.hash[ODOM_T]),
            "MP": (self.cmd_topic, dds_type(CMD_T), self.hash[CMD_T]),
        }
        ok = bool(found["NN"])
        for entity, (topic, ty, h) in expected.items():
            ok = ok and any(
                e.get("topic") == topic and e.get("type") == ty and e.get("hash") == h
                for e in found[entity]
            )
        return found, ok

    def run(self):
        a = self.a
        faults = parse_faults(a.faults)
        physics = 0.01
        per_odom = int(round(1.0 / a.odom_rate / physics))
        steps = int(round(a.duration / physics))
        log = open(a.log, "w") if a.log else None
        if log:
            log.write("t,v,s\n")
        graph, graph_ok = None, None
        # rosbags builds its serialisers on first use: not on the clock.
        self.odometry(0.0, 0.0)
        self.ts.deserialize_cdr(self.ts.serialize_cdr(self.T[CMD_T](data=0.0), CMD_T), CMD_T)
        # Gazebo runs whoever listens; the stand-in waits (--wait-listener)
        # for a subscriber of its odometry, so that a test's first steps count.
        deadline = time.monotonic() + a.wait_listener
        while time.monotonic() < deadline and not self.pub_odom.matching_status.matching:
            time.sleep(0.02)
        start = time.monotonic() + a.start_delay
        while time.monotonic() < start:
            time.sleep(0.01)
        for i in range(steps + 1):
            t = i * physics
            self.t = t
            # Paced to the real-time factor.
            delay = start + t / a.rtf - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if i % per_odom == 0:
                stopped = any(k == "stop" and at <= t < at + d for k, at, d in faults)
                for k, at, d in faults:
                    if k == "deaf" and abs(t - at) < physics / 2 and self.sub is not None:
                        self.sub.undeclare()
                        self.sub = None
                    if k == "deaf" and abs(t - at - d) < physics / 2 and self.sub is None:
                        self.subscribe()
                if not stopped:
                    stamp = self.stamp_of(t)
                    payload = self.odometry(stamp, self.plant.measured())
                    self.put(payload)
                    self.sent.append((time.monotonic(), t))
                    if self.bag is not None:
                        self.bag.append((stamp, "odom", payload))
                    for k, at, _ in faults:
                        if abs(t - at) < physics / 2:
                            self.fault(k, t, payload)
                if log:
                    with self.lock:
                        log.write(f"{t:.2f},{self.plant.v:.6f},{self.plant.s:.6f}\n")
                if graph is None and a.naming == "rmw-zenoh" and t >= a.graph_at:
                    graph, graph_ok = self.graph()
            with self.lock:
                for k, at, x in faults:
                    if abs(t - at) < physics / 2:
                        if k == "drag":
                            self.plant.drag *= x
                        elif k == "thrust":
                            self.plant.k_thrust *= x
                self.plant.step(physics)
        if log:
            log.close()
        # The answer to the last odometry is on its way (1 s of wall time:
        # a host that stalls the loop for a moment still gets it in).
        time.sleep(1.0)
        if self.bag is not None:
            self.write_bag()
        return self.summary(graph, graph_ok)

    def write_bag(self):
        """What `ros2 bag record --use-sim-time` of the two topics would
        hold: each message logged at the vehicle's time it was sent (the
        odometry's stamp) or came (a command)."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        storage = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[self.a.bag_storage]
        with self.lock:
            cmds = [(self.stamp_of(t), "cmd", bytes(self.ts.serialize_cdr(self.T[CMD_T](data=v), CMD_T)))
                    for _, t, v, _ in self.commands]
        msgs = sorted(self.bag + cmds, key=lambda m: m[0])
        with Writer(self.a.bag, version=9, storage_plugin=storage) as w:
            conns = {
                "odom": w.add_connection(self.odom_topic, ODOM_T, typestore=self.ts),
                "cmd": w.add_connection(self.cmd_topic, CMD_T, typestore=self.ts),
            }
            for stamp, which, data in msgs:
                w.write(conns[which], int(round(stamp * 1e9)), data)

    def summary(self, graph, graph_ok):
        with self.lock:
            cmds = list(self.commands)
        seqs = [c[3] for c in cmds if c[3] is not None]
        # Each command answers the newest odometry sent before it.
        lat, j = [], 0
        for wall, _, _, _ in cmds:
            while j + 1 < len(self.sent) and self.sent[j + 1][0] <= wall:
                j += 1
            if self.sent and self.sent[j][0] <= wall:
                lat.append((wall - self.sent[j][0]) * 1e3)
        return {
            "vehicle": self.a.vehicle,
            "naming": self.a.naming,
            "rtf": self.a.rtf,
            "odometry_sent": len(self.sent),
            "commands": len(cmds),
            "sequence_first": seqs[0] if seqs else None,
            "sequence_last": seqs[-1] if seqs else None,
            "sequence_increasing": all(b > a for a, b in zip(seqs, seqs[1:])),
            "sequence_gaps": sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1),
            "bad_attachments": self.bad_attachments,
            "undecodable_commands": self.undecodable,
            "latency_ms_p50": percentile(lat, 50),
            "latency_ms_p99": percentile(lat, 99),
            "command_values": [c[2] for c in cmds],
            "command_times": [c[1] for c in cmds],
            "graph": graph,
            "graph_ok": graph_ok,
        }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=FAULTS,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicle", default="tethys")
    p.add_argument("--connect", help="a Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--mode", default="client", choices=["client", "peer"])
    p.add_argument("--domain", type=int, default=0)
    p.add_argument("--naming", default="rmw-zenoh", choices=["rmw-zenoh", "dds-bridge"])
    p.add_argument("--rtf", type=float, default=4.0, help="real-time factor")
    p.add_argument("--duration", type=float, default=120.0, help="simulated seconds")
    p.add_argument("--odom-rate", type=float, default=10.0, help="Hz of simulated time")
    p.add_argument("--drag-scale", type=float, default=1.15)
    p.add_argument("--thrust-scale", type=float, default=0.9)
    p.add_argument("--noise", type=float, default=0.002, help="speed noise (m/s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--start-delay", type=float, default=0.5, help="wall seconds before the first step")
    p.add_argument("--wait-listener", type=float, default=10.0,
                   help="wall seconds to wait for a subscriber of the odometry (0: none)")
    p.add_argument("--graph-at", type=float, default=5.0, help="simulated time to read the graph at")
    p.add_argument("--faults", default="")
    p.add_argument("--clock-scale", type=float, default=1.0,
                   help="the stamps' clock runs this much faster (1.000063: a mean period of 0.1000063 s)")
    p.add_argument("--stamp-jitter", type=float, default=0.0, help="stamp jitter, sd in ms")
    p.add_argument("--bag", help="also write the two topics as a rosbag2 folder here")
    p.add_argument("--bag-storage", default="mcap", choices=["mcap", "sqlite3"])
    p.add_argument("--log")
    p.add_argument("--summary")
    a = p.parse_args()
    if not (a.rtf > 0 and a.duration > 0 and a.odom_rate > 0):
        sys.exit("--rtf, --duration and --odom-rate must be > 0")
    vehicle = Vehicle(a)
    try:
        out = vehicle.run()
    finally:
        vehicle.session.close()
    text = json.dumps(out)
    if a.summary:
        with open(a.summary, "w") as f:
            f.write(text)
    else:
        print(text)


if __name__ == "__main__":
    main()
