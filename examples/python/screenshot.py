"""Screenshot a recording as the viewer opens it, without its notification toasts.

    python3 examples/python/screenshot.py auvtwin-demo.rrd docs/drift.png

Starts `rerun --headless` on the recording (pip install rerun-sdk==0.36.3),
waits until the viewer's start-up notifications have faded, asks it for a
screenshot over its gRPC port, and stops it. `rerun --screenshot-to` takes
its picture on the first frames, under the toasts.
"""

import argparse
import os
import subprocess
import sys
import time

import rerun.experimental as rx


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording")
    p.add_argument("out")
    p.add_argument("--size", default="1600x1000", help="window size in points")
    p.add_argument("--port", type=int, default=9876)
    p.add_argument("--wait", type=float, default=20.0, help="seconds before the screenshot")
    a = p.parse_args()
    if not os.path.exists(a.recording):
        print(f"{a.recording}: no such recording", file=sys.stderr)
        return 2
    viewer = subprocess.Popen(
        ["rerun", "--headless", "--window-size", a.size, "--port", str(a.port), a.recording],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(a.wait)
        client = rx.ViewerClient(f"rerun+http://127.0.0.1:{a.port}/proxy")
        out = os.path.abspath(a.out)
        if os.path.exists(out):
            os.remove(out)
        client.save_screenshot(out)
        for _ in range(100):
            if os.path.exists(out) and os.path.getsize(out) > 0:
                break
            time.sleep(0.1)
        else:
            print(f"{out}: the viewer wrote no screenshot", file=sys.stderr)
            return 1
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
