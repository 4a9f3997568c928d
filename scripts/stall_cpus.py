#!/usr/bin/env python3
"""Takes CPUs away from everything else on this machine for a while: the
host stall a shared virtual machine sees when its hypervisor runs another
guest, made on purpose to measure what the loop tolerates.

    python3 scripts/stall_cpus.py [--cpus 0,1] OFFSET_S:MS [OFFSET_S:MS ...]

At each OFFSET_S seconds from now, one busy loop per listed CPU, pinned to
it at SCHED_FIFO priority 99, spins for MS milliseconds. Needs root (or
CAP_SYS_NICE); the kernel's real-time throttling (by default 950 ms of
every second) bounds what it can take. Run it beside `auvtwin bench fleet
--clock realtime`, whose report gives the late commands of each second and
what the host did in it (see the README, "A fleet").
"""

import argparse
import os
import time


def spin(cpu, at, seconds):
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    while at - time.time() > 0.002:
        time.sleep(0.0005)
    end = at + seconds
    while time.time() < end:
        pass
    os._exit(0)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cpus", default="0,1", help="CPUs to take (default 0,1)")
    p.add_argument("plan", nargs="+", help="OFFSET_S:MS, e.g. 20:10")
    a = p.parse_args()
    cpus = [int(c) for c in a.cpus.split(",")]
    t0 = time.time()
    plan = []
    for item in a.plan:
        try:
            off, ms = (float(x) for x in item.split(":"))
        except ValueError:
            p.error(f"plan item {item!r}: expected OFFSET_S:MS")
        if not (off >= 0 and 0 < ms <= 500):
            p.error(f"plan item {item!r}: offset >= 0 s, 0 < ms <= 500")
        plan.append((off, ms))
    for off, ms in sorted(plan):
        at = t0 + off
        while time.time() < at - 0.5:
            time.sleep(0.1)
        pids = []
        for cpu in cpus:
            pid = os.fork()
            if pid == 0:
                spin(cpu, at, ms / 1000)
            pids.append(pid)
        for pid in pids:
            os.waitpid(pid, 0)
        print(f"took CPUs {a.cpus} for {ms:g} ms at {off:g} s (unix {at:.3f})", flush=True)


if __name__ == "__main__":
    main()
