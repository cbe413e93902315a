#!/usr/bin/env python
"""How late a reliable sample arrives after its reader was starved, with Fast DDS's default
heartbeat (3 s) and with the stack's profile (hyst_adaptive/stack/fastdds.xml, 100 ms).

    .venv/bin/python bench/dds_repair.py [--runs 3] [--stall 0.8] [--topics 10] [--rate 400]

A publisher process sends TOPICS reliable topics at RATE Hz; a subscriber process (an
EventsExecutor, as the stack's nodes) takes them and is stopped (SIGSTOP) for STALL s in the
middle. A sample the stalled reader missed is re-sent only after the writer's next heartbeat, and
every later sample of that writer waits behind it, so the largest arrival delay is about the
stall with a short heartbeat and up to the stall + 3 s without. Prints, per run and setting, the
largest and the 99.9 % delay and whether any sample was lost; then the ratio of the medians.
Each run uses its own ROS_DOMAIN_ID (90..99) with localhost discovery. A measurement, not a test.
"""
from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "hyst_adaptive" / "stack" / "fastdds.xml"


def publisher(topics: int, rate: float, seconds: float) -> None:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node("dds_repair_pub")
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [node.create_publisher(Header, f"repair_{i}", qos) for i in range(topics)]
    while sum(p.get_subscription_count() for p in pubs) < topics:
        time.sleep(0.05)
    time.sleep(0.5)                                # discovery settled on both sides
    end, k = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        for p in pubs:
            h = Header()
            h.stamp.sec, h.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            h.frame_id = str(k)
            p.publish(h)
        k += 1
        time.sleep(1.0 / rate)
    print(k, flush=True)
    time.sleep(4.0)                                # alive while the repairs happen


def subscriber(topics: int, seconds: float) -> None:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node("dds_repair_sub")
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    delays, counts = [], [0] * topics

    def make(i):
        def cb(msg):
            delays.append(time.time() - (msg.stamp.sec + msg.stamp.nanosec * 1e-9))
            counts[i] += 1
        return cb
    subs = [node.create_subscription(Header, f"repair_{i}", make(i), qos)  # noqa: F841
            for i in range(topics)]
    ex = EventsExecutor()
    ex.add_node(node)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.1)
    delays.sort()
    p999 = delays[int(0.999 * (len(delays) - 1))] if delays else float("nan")
    print(f"{max(delays) if delays else float('nan')} {p999} {min(counts)}", flush=True)


def one(profile: bool, domain: int, args) -> tuple[float, float, bool]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("ROS_LOCALHOST_ONLY", None)
    for var in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
        env.pop(var, None)
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    me = [sys.executable, __file__]
    send = args.seconds
    sub = subprocess.Popen(me + ["--role", "sub", "--topics", str(args.topics),
                                 "--seconds", str(send + 12.0)], env=env, stdout=subprocess.PIPE,
                           text=True)
    pub = subprocess.Popen(me + ["--role", "pub", "--topics", str(args.topics), "--rate",
                                 str(args.rate), "--seconds", str(send)], env=env,
                           stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(4.0 + send / 2)                 # start-up, discovery, half the sending
        sub.send_signal(signal.SIGSTOP)
        time.sleep(args.stall)
        sub.send_signal(signal.SIGCONT)
        sent = int(pub.communicate(timeout=60)[0].split()[0])
        worst, p999, got = sub.communicate(timeout=60)[0].split()
        return float(worst), float(p999), int(got) < sent
    finally:
        for p in (sub, pub):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("bench", "pub", "sub"), default="bench")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--stall", type=float, default=0.8, help="seconds the reader is stopped")
    ap.add_argument("--topics", type=int, default=10)
    ap.add_argument("--rate", type=float, default=400.0, help="samples per second per topic")
    ap.add_argument("--seconds", type=float, default=8.0, help="how long the publisher sends")
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.topics, args.rate, args.seconds)
        return 0
    if args.role == "sub":
        subscriber(args.topics, args.seconds)
        return 0
    print(f"dds_repair: {args.runs} run(s), {args.topics} topics at {args.rate:g} Hz, reader "
          f"stopped {args.stall:g} s, {time.strftime('%Y-%m-%dT%H:%MZ', time.gmtime())}")
    worst = {False: [], True: []}
    for r in range(args.runs):
        for profile in (False, True):
            w, p, lost = one(profile, 90 + (2 * r + profile) % 10, args)
            worst[profile].append(w)
            name = "stack profile (100 ms)" if profile else "Fast DDS default (3 s)"
            print(f"run {r + 1} {name:24s} largest delay {w:5.2f} s  99.9 % {p:5.2f} s"
                  f"{'  SAMPLES LOST' if lost else ''}", flush=True)
    a, b = statistics.median(worst[False]), statistics.median(worst[True])
    print(f"median largest delay: default {a:.2f} s, stack profile {b:.2f} s "
          f"(ratio {a / b:.2f}; the stall alone is {args.stall:g} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
