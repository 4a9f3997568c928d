"""Read an auvtwin vehicle's state and send it a new reference, with Python's
eclipse-zenoh and the standard library only (see docs/PROTOCOL.md).

    pip install eclipse-zenoh==1.10.2
    python3 client.py --connect tcp/127.0.0.1:7447 --vehicle auv1 --reference 0:0.3,5:0.8

Prints a few states, publishes the reference, then prints states until the
speed is near the new setpoint (or --seconds pass). Exit code 0 on success.
"""

import argparse
import json
import sys
import threading
import time

import zenoh

SCHEMA = 1


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--vehicle", default="auv1")
    ap.add_argument("--reference", default="0:0.3")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)

    latest = {}
    got = threading.Event()

    def on_state(sample):
        msg = json.loads(sample.payload.to_bytes())
        if msg.get("schema") != SCHEMA:
            return
        latest.update(msg)
        got.set()

    sub = session.declare_subscriber(f"auv/{args.vehicle}/state", on_state)
    if not got.wait(10.0):
        print("no state received", file=sys.stderr)
        return 1
    print(f"state: k={latest['k']} t={latest['t']:.2f} s v={latest['v']:.4f} m/s s={latest['s']:.3f}")

    points = [[float(t), float(v)] for t, v in (p.split(":") for p in args.reference.split(","))]
    # Setpoint times are on the twin's clock: shift the schedule to start now.
    now = latest["t"]
    ref = {"schema": SCHEMA, "points": [[now + t, v] for t, v in points], "period": None}
    session.put(
        f"auv/{args.vehicle}/reference",
        json.dumps(ref).encode(),
        encoding=zenoh.Encoding.APPLICATION_JSON,
    )
    target = points[-1][1]
    print(f"reference published: {ref['points']}")

    deadline = time.time() + args.seconds
    while time.time() < deadline:
        time.sleep(0.5)
        print(f"state: k={latest['k']} t={latest['t']:.2f} s v={latest['v']:.4f} m/s s={latest['s']:.3f}")
        if abs(latest["v"] - target) < 0.01 and latest["t"] > now + points[-1][0] + 1.0:
            print("tracking the new reference")
            sub.undeclare()
            session.close()
            return 0
    sub.undeclare()
    session.close()
    print("did not reach the new reference in time", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
