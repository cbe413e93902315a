#!/usr/bin/env python
"""What a 1 kHz wall timer of its own costs a node's process (issue 12, item 8).

    .venv/bin/python bench/timer_wakeups.py [--timers 0,1,4] [--period 0.001] [--seconds 3]

One rclpy node on an EventsExecutor (the stack's executor) with N wall timers at PERIOD and
empty callbacks, spun for SECONDS: the process's CPU share (user + system, of one core) and
the callbacks per second. The first timer costs its wake-ups; more timers in the same process
share them. This is why the realtime stack's driven inputs no longer keep a watchdog at dt
(docs/node_stack.md, "Modes and time"). A measurement, not a test.
"""
from __future__ import annotations

import argparse
import os
import sys
import time


def one(n: int, period: float, seconds: float) -> tuple[float, float]:
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.experimental import EventsExecutor
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("timer_wakeups", context=ctx)
        count = [0]

        def cb():
            count[0] += 1

        wall = Clock(clock_type=ClockType.STEADY_TIME)
        for _ in range(n):
            node.create_timer(period, cb, clock=wall)
        ex = EventsExecutor(context=ctx)
        ex.add_node(node)
        c0, w0 = time.process_time(), time.monotonic()
        while time.monotonic() < w0 + seconds:
            ex.spin_once(timeout_sec=0.1)
        wall_s = time.monotonic() - w0
        cpu = (time.process_time() - c0) / wall_s
        ex.shutdown()
        node.destroy_node()
        return cpu, count[0] / wall_s
    finally:
        rclpy.try_shutdown(context=ctx)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timers", default="0,1,4")
    ap.add_argument("--period", type=float, default=0.001)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"bench/timer_wakeups.py: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    print("| timers | CPU [% of a core] | callbacks/s |")
    print("|---|---|---|")
    for n in (int(v) for v in args.timers.split(",")):
        cpu, rate = one(n, args.period, args.seconds)
        print(f"| {n} at {1 / args.period:g} Hz | {100 * cpu:.1f} | {rate:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
