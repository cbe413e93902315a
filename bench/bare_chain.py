#!/usr/bin/env python
"""The floor of one lockstep step through rclpy: the stack's topology with nodes that do no work.

The same message graph as the lockstep stack: plant -> controller -> actuator_1..m -> plant;
/clock to the fault injector and the recorder (the only nodes that read it); the command to the
plant and every actuator; a recorder subscribed to every per-sample topic. Each message is the
serialized JointState (or Clock) the stack sends (fixed CDR bytes), published raw and taken raw,
on EventsExecutors, reliable keep-last 100. The plant sends the next sample once the command,
the estimates and every actuator output have come back, as the stack's lockstep plant does.
``--processes``: one process per node, as ``launch`` runs the stack (controller, each actuator,
fault injector, recorder; this process is the plant). bench/cpu_per_sample.py and
bench/bench_stack.py run this beside the stack in the same machine state, so its steps/s is the
yardstick of the stack's own per-sample work.

    .venv/bin/python bench/bare_chain.py --steps 5000 [--processes] [--m 2]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

def roles(m: int) -> tuple:
    """The nodes of the chain, the plant last (one process each with ``--processes``)."""
    return (("controller",) + tuple(f"actuator_{i}" for i in range(1, m + 1))
            + ("fault_injector", "recorder", "plant"))


def _qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      history=HistoryPolicy.KEEP_LAST)


def _messages(m: int):
    from hyst_adaptive.record import JointStateEncoder, clock_message, signal_names, typestore
    names = signal_names(1, m, 1)
    enc = {t: JointStateEncoder(n).encode(1_000_000, [0.5] * len(n)) for t, n in names.items()}
    clock = typestore().serialize_cdr(clock_message(1_000_000), "rosgraph_msgs/msg/Clock")
    return enc, clock.tobytes()


def make_nodes(role: str, m: int, context, steps: int):
    """The bare node(s) of ``role`` (``all`` for every one, composed)."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from hyst_adaptive.record import (TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_ESTIMATES,
                                      TOPIC_REFERENCE, TOPIC_STATE, TOPIC_TRACKING_ERROR,
                                      actuator_topic)
    q = _qos()
    enc, clock = _messages(m)
    nodes = []
    wanted = roles(m) if role == "all" else (role,)
    if "controller" in wanted:
        n = Node("bare_controller", context=context)
        pubs = [(n.create_publisher(JointState, t, q), enc[t]) for t in
                (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_REFERENCE, TOPIC_TRACKING_ERROR)]
        n.create_subscription(JointState, TOPIC_STATE,
                              lambda d: [p.publish(b) for p, b in pubs], q, raw=True)
        nodes.append(n)
    for i in range(1, m + 1):
        if f"actuator_{i}" in wanted:
            n = Node(f"bare_actuator_{i}", context=context)
            p = n.create_publisher(JointState, actuator_topic(i), q)
            n.create_subscription(JointState, TOPIC_COMMAND,
                                  lambda d, p=p, i=i: p.publish(enc[actuator_topic(i)]), q,
                                  raw=True)
            nodes.append(n)
    if "fault_injector" in wanted:
        n = Node("bare_fault_injector", context=context)
        n.create_subscription(Clock, TOPIC_CLOCK, lambda d: None, q, raw=True)
        nodes.append(n)
    if "recorder" in wanted:
        n = Node("bare_recorder", context=context)
        seen = [0]
        for t in [TOPIC_CLOCK, TOPIC_STATE, TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_REFERENCE,
                  TOPIC_TRACKING_ERROR] + [actuator_topic(i) for i in range(1, m + 1)]:
            n.create_subscription(Clock if t == TOPIC_CLOCK else JointState, t,
                                  lambda d: seen.__setitem__(0, seen[0] + 1), q, raw=True)
        nodes.append(n)
    if "plant" in wanted:
        n = Node("bare_plant", context=context)
        clk = n.create_publisher(Clock, TOPIC_CLOCK, q)
        st = n.create_publisher(JointState, TOPIC_STATE, q)
        state = {"k": 0, "got": 0, "t0": None, "t1": None, "warm": False}
        answered = set()               # warm-up: the topics that answered a sample

        def step():
            clk.publish(clock)
            st.publish(enc[TOPIC_STATE])

        def back(_data):
            state["got"] += 1
            if state["got"] < m + 2:
                return
            state["got"] = 0
            state["k"] += 1
            if state["k"] >= steps:
                state["t1"] = time.perf_counter()
                return
            step()
        def answer(topic):
            def cb(data):
                if state["warm"]:
                    answered.add(topic)
                else:
                    back(data)
            return cb
        answers = [TOPIC_COMMAND, TOPIC_ESTIMATES] + [actuator_topic(i) for i in range(1, m + 1)]
        for t in answers:
            n.create_subscription(JointState, t, answer(t), q, raw=True)
        n.bare_state = state
        n.bare_start = step
        n.bare_answered = lambda: len(answered) == len(answers)
        n.bare_ready = lambda: (st.get_subscription_count() >= 2
                                and clk.get_subscription_count() >= 2
                                and all(s.get_publisher_count() >= 1 for s in n.subscriptions))
        nodes.append(n)
    return nodes


def run(steps: int, m: int, processes: bool, timeout: float = 120.0) -> float:
    """Steps per second of the bare chain (composed in this process, or one process per role
    with this one the plant)."""
    return run_measured(steps, m, processes, timeout)["steps_per_s"]


def run_measured(steps: int, m: int, processes: bool, timeout: float = 120.0) -> dict:
    """``steps_per_s`` and ``cpu_s``: CPU seconds of each process over the steps, by role
    (``plant`` is this process; composed: ``composed``), read from /proc as the launcher does."""
    import rclpy

    from hyst_adaptive.stack.launcher import cpu_seconds
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    children = []
    served = roles(m)[:-1]
    if processes:
        for role in served:
            children.append(subprocess.Popen([sys.executable, __file__, "--serve", role,
                                              "--m", str(m)], stdin=subprocess.DEVNULL))
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        nodes = make_nodes("plant" if processes else "all", m, ctx, steps)
        ex = EventsExecutor(context=ctx)
        for n in nodes:
            ex.add_node(n)
        plant = nodes[-1]
        end = time.monotonic() + timeout
        while not plant.bare_ready() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        # the graph shows this process's matches only: until a sample has come back on every
        # topic the chain waits for, one of its hops may not be matched yet (its first message
        # lost, the chain stalled); so send samples, not timed, until one has
        state = plant.bare_state
        state["warm"] = True
        while not plant.bare_answered() and time.monotonic() < end:
            plant.bare_start()
            for _ in range(10):
                ex.spin_once(timeout_sec=0.02)
        quiet = time.monotonic() + 0.3            # late answers to the warm-up samples
        while time.monotonic() < quiet:
            ex.spin_once(timeout_sec=0.02)
        state["warm"] = False
        pids = ({"plant": os.getpid()} | {r: p.pid for r, p in zip(served, children)}
                if processes else {"composed": os.getpid()})
        cpu0 = {r: cpu_seconds(p) for r, p in pids.items()}
        state["t0"] = time.perf_counter()
        plant.bare_start()
        while state["t1"] is None and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        cpu = {r: cpu_seconds(p) - cpu0[r] for r, p in pids.items()}
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        if state["t1"] is None:
            raise RuntimeError(f"bare chain stalled at step {state['k']}")
        return {"steps_per_s": state["k"] / (state["t1"] - state["t0"]), "steps": state["k"],
                "cpu_s": cpu}
    finally:
        rclpy.try_shutdown(context=ctx)
        for p in children:
            p.terminate()
        for p in children:
            p.wait(timeout=10)


def serve(role: str, m: int) -> None:
    import signal

    import rclpy
    from rclpy.experimental import EventsExecutor
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    nodes = make_nodes(role, m, None, 0)
    ex = EventsExecutor()
    for n in nodes:
        ex.add_node(n)
    while not stop:
        ex.spin_once(timeout_sec=0.1)
    for n in nodes:
        n.destroy_node()
    rclpy.try_shutdown()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--m", type=int, default=2)
    ap.add_argument("--processes", action="store_true")
    ap.add_argument("--serve", help="run this one node (controller, actuator_<i>, "
                    "fault_injector, recorder) until SIGTERM")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.serve:
        serve(args.serve, args.m)
        return 0
    rate = run(args.steps, args.m, args.processes)
    print(f"bare chain ({'processes' if args.processes else 'composed'}, m = {args.m}): "
          f"{rate:,.0f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
