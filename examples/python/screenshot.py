"""Screenshot a recording as the viewer opens it, without its notification toasts.

    python3 examples/python/screenshot.py auvtwin-demo.rrd docs/drift.png

Starts `rerun --headless` on the recording (pip install rerun-sdk==0.36.3),
waits until the viewer's start-up notifications have faded, asks it for a
screenshot over its gRPC port, and stops it. `rerun --screenshot-to` takes
its picture on the first frames, under the toasts.
"""

import argparse
import os
import signal
import subprocess
import sys
import time

import rerun.experimental as rx


def stop(viewer: subprocess.Popen) -> None:
    """Ends the viewer and everything it started: `rerun` from pip is a
    launcher whose child is the viewer, so the whole process group goes
    (SIGTERM, then SIGKILL to what is left after 5 s)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(viewer.pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            viewer.poll()  # reaps the launcher, which would stay a member
            try:
                os.killpg(viewer.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
    viewer.poll()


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
        start_new_session=True,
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
        stop(viewer)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
