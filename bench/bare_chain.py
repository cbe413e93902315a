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

``--realtime RATE``: the floor of the realtime chain. The plant samples on a wall timer at RATE
Hz whatever comes back, as the stack's realtime plant does; the controller answers each state
and each actuator each command at once, carrying the state's stamp (the nodes do no other
work). The plant counts missed periods, outputs not back by its next tick, and the loop delay
(state sent -> output back), as ``analyze`` reports them for the stack (analysis/deadlines.py).

    .venv/bin/python bench/bare_chain.py --steps 5000 [--processes] [--m 2]
    .venv/bin/python bench/bare_chain.py --realtime 1000 --duration 20 [--processes]
"""
from __future__ import annotations

import argparse
import contextlib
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


def _stamped(fixed: bytes):
    """A function putting the stamp of a received JointState (CDR bytes 4:12, after the
    encapsulation header) into the fixed bytes of the message to send."""
    head, tail = fixed[:4], fixed[12:]
    return lambda data: head + data[4:12] + tail


def make_nodes(role: str, m: int, context, steps: int, forward: bool = False):
    """The bare node(s) of ``role`` (``all`` for every one, composed; or a tuple of roles).
    ``forward``: each answer
    carries the stamp of the message it answers (the realtime floor)."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from hyst_adaptive.record import (TOPIC_CLOCK, TOPIC_COMMAND, TOPIC_ESTIMATES,
                                      TOPIC_REFERENCE, TOPIC_STATE, TOPIC_TRACKING_ERROR,
                                      actuator_topic)
    q = _qos()
    enc, clock = _messages(m)
    nodes = []
    wanted = (roles(m) if role == "all" else (role,) if isinstance(role, str)
              else tuple(role))
    if "controller" in wanted:
        n = Node("bare_controller", context=context)
        pubs = [(n.create_publisher(JointState, t, q), enc[t]) for t in
                (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_REFERENCE, TOPIC_TRACKING_ERROR)]
        if forward:
            cmd_pub, cmd = pubs[0][0], _stamped(pubs[0][1])
            rest = pubs[1:]

            def on_state(d):
                cmd_pub.publish(cmd(d))
                for p, b in rest:
                    p.publish(b)
            n.create_subscription(JointState, TOPIC_STATE, on_state, q, raw=True)
        else:
            n.create_subscription(JointState, TOPIC_STATE,
                                  lambda d: [p.publish(b) for p, b in pubs], q, raw=True)
        nodes.append(n)
    for i in range(1, m + 1):
        if f"actuator_{i}" in wanted:
            n = Node(f"bare_actuator_{i}", context=context)
            p = n.create_publisher(JointState, actuator_topic(i), q)
            if forward:
                out = _stamped(enc[actuator_topic(i)])
                n.create_subscription(JointState, TOPIC_COMMAND,
                                      lambda d, p=p, out=out: p.publish(out(d)), q, raw=True)
            else:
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


@contextlib.contextmanager
def _chain(m: int, processes: bool, forward: bool = False):
    """(context, children, served roles): with ``processes`` one process per served role (this
    one is the plant), and this process's own rclpy context; both ended on the way out."""
    import rclpy
    from rclpy.context import Context
    children = []
    served = roles(m)[:-1]
    if processes:
        for role in served:
            children.append(subprocess.Popen(
                [sys.executable, __file__, "--serve", role, "--m", str(m)]
                + (["--forward"] if forward else []), stdin=subprocess.DEVNULL))
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx, children, served
    finally:
        rclpy.try_shutdown(context=ctx)
        for p in children:
            p.terminate()
        for p in children:
            p.wait(timeout=10)


def run(steps: int, m: int, processes: bool, timeout: float = 120.0) -> float:
    """Steps per second of the bare chain (composed in this process, or one process per role
    with this one the plant)."""
    return run_measured(steps, m, processes, timeout)["steps_per_s"]


def run_measured(steps: int, m: int, processes: bool, timeout: float = 120.0) -> dict:
    """``steps_per_s`` and ``cpu_s``: CPU seconds of each process over the steps, by role
    (``plant`` is this process; composed: ``composed``), read from /proc as the launcher does."""
    from hyst_adaptive.stack.launcher import cpu_seconds
    from rclpy.experimental import EventsExecutor
    with _chain(m, processes) as (ctx, children, served):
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


def _rt_plant(m: int, context, rate: float, ticks: int):
    """The realtime bare plant: a wall timer at ``rate`` publishing /clock, the state (stamped
    with the tick's monotonic time) and /plant/inputs (fixed bytes); the first output of each
    actuator for each stamp is timed on arrival."""
    import struct

    from rclpy.clock import Clock as RosClock, ClockType
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from hyst_adaptive.record import (JointStateEncoder, TOPIC_CLOCK, TOPIC_PLANT_INPUTS,
                                      TOPIC_STATE, actuator_topic, plant_input_names)
    from hyst_adaptive.stack.messages import STEP_QOS
    enc, clock = _messages(m)
    inputs = JointStateEncoder(plant_input_names(m)).encode(1_000_000, [0.5] * (2 * m))
    head, tail = enc[TOPIC_STATE][:4], enc[TOPIC_STATE][12:]
    n = Node("bare_plant", context=context)
    clk = n.create_publisher(Clock, TOPIC_CLOCK, STEP_QOS)
    st = n.create_publisher(JointState, TOPIC_STATE, STEP_QOS)
    inp = n.create_publisher(JointState, TOPIC_PLANT_INPUTS, STEP_QOS)
    sent: list[int] = []
    back = [dict() for _ in range(m)]          # per actuator: stamp -> first arrival [ns]
    n.bare_rt = {"sent": sent, "back": back, "warm": True, "answered": set(), "timer": None}

    def publish(stamp: int) -> None:
        clk.publish(clock)
        st.publish(head + struct.pack("<iI", *divmod(stamp, 1_000_000_000)) + tail)
        inp.publish(inputs)

    def tick() -> None:
        now = time.monotonic_ns()
        sent.append(now)
        publish(now)
        if len(sent) >= ticks:
            n.bare_rt["timer"].cancel()

    def output(i: int):
        got = back[i]

        def cb(data) -> None:
            if n.bare_rt["warm"]:
                n.bare_rt["answered"].add(i)
                return
            sec, nsec = struct.unpack_from("<iI", data, 4)
            got.setdefault(sec * 1_000_000_000 + nsec, time.monotonic_ns())
        return cb
    for i in range(m):
        n.create_subscription(JointState, actuator_topic(i + 1), output(i), STEP_QOS, raw=True)
    wall = RosClock(clock_type=ClockType.STEADY_TIME)
    n.bare_warm = lambda: publish(0)
    n.bare_start = lambda: n.bare_rt.__setitem__(
        "timer", n.create_timer(1.0 / rate, tick, clock=wall))
    n.bare_done = lambda: len(sent) >= ticks
    n.bare_ready = lambda: (st.get_subscription_count() >= 2
                            and clk.get_subscription_count() >= 2
                            and all(s.get_publisher_count() >= 1 for s in n.subscriptions))
    return n


def rt_report(sent, back, dt: float) -> dict:
    """Missed periods, outputs late for the next tick or never back, and the loop delay, from
    the ticks' send times and the outputs' arrivals [ns] (the rules of analysis/deadlines.py)."""
    import numpy as np
    t = np.asarray(sent, dtype=np.int64)
    periods = np.diff(t) * 1e-9
    missed = int(np.sum(np.clip(np.rint(periods / dt).astype(int) - 1, 0, None)))
    delays = np.full((t.size, len(back)), np.nan)
    for i, got in enumerate(back):
        for k, s in enumerate(sent):
            a = got.get(s)
            if a is not None:
                delays[k, i] = (a - s) * 1e-9
    judged, deadline = delays[:-1], periods[:, None]
    seen = np.isfinite(judged)
    late = seen & (judged > deadline)
    d = judged[seen]
    n = max(judged.size, 1)
    return {"ticks": int(t.size), "missed_share": missed / max(t.size + missed, 1),
            "late_share": float(late.sum() / n), "never_share": float((~seen).sum() / n),
            "loop_delay_p50_ms": float(np.percentile(d, 50) * 1e3) if d.size else float("nan"),
            "loop_delay_p99_ms": float(np.percentile(d, 99) * 1e3) if d.size else float("nan"),
            "loop_delay_max_ms": float(d.max() * 1e3) if d.size else float("nan")}


def run_realtime(rate: float, duration: float, m: int, processes: bool,
                 timeout: float = 120.0) -> dict:
    """The realtime floor: ``rt_report`` of ``duration`` s at ``rate`` Hz, with ``cpu_s`` by
    role and ``cores`` (all processes' CPU seconds over the wall time of the ticks)."""
    from hyst_adaptive.stack.launcher import cpu_seconds
    from rclpy.experimental import EventsExecutor
    with _chain(m, processes, forward=True) as (ctx, children, served):
        nodes = [] if processes else make_nodes(roles(m)[:-1], m, ctx, 0, forward=True)
        plant = _rt_plant(m, ctx, rate, int(round(duration * rate)) + 1)
        nodes.append(plant)
        ex = EventsExecutor(context=ctx)
        for n in nodes:
            ex.add_node(n)
        end = time.monotonic() + timeout
        while not plant.bare_ready() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        while len(plant.bare_rt["answered"]) < m and time.monotonic() < end:
            plant.bare_warm()
            for _ in range(10):
                ex.spin_once(timeout_sec=0.02)
        quiet = time.monotonic() + 0.3
        while time.monotonic() < quiet:
            ex.spin_once(timeout_sec=0.02)
        plant.bare_rt["warm"] = False
        pids = ({"plant": os.getpid()} | {r: p.pid for r, p in zip(served, children)}
                if processes else {"composed": os.getpid()})
        cpu0 = {r: cpu_seconds(p) for r, p in pids.items()}
        w0 = time.perf_counter()
        plant.bare_start()
        while not plant.bare_done() and time.monotonic() < end + duration:
            ex.spin_once(timeout_sec=0.1)
        tail = time.monotonic() + 0.2               # the last outputs on their way back
        while time.monotonic() < tail:
            ex.spin_once(timeout_sec=0.02)
        wall = time.perf_counter() - w0
        cpu = {r: cpu_seconds(p) - cpu0[r] for r, p in pids.items()}
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        if not plant.bare_done():
            raise RuntimeError(f"bare realtime chain ran {len(plant.bare_rt['sent'])} ticks")
        out = rt_report(plant.bare_rt["sent"], plant.bare_rt["back"], 1.0 / rate)
        out.update(cpu_s=cpu, cores=sum(cpu.values()) / wall)
        return out


def serve(role: str, m: int, forward: bool = False) -> None:
    import signal

    import rclpy
    from rclpy.experimental import EventsExecutor
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    nodes = make_nodes(role, m, None, 0, forward=forward)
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
    ap.add_argument("--forward", action="store_true",
                    help="with --serve: answers carry the received stamp (the realtime floor)")
    ap.add_argument("--realtime", type=float, metavar="RATE",
                    help="the realtime floor at RATE Hz (the plant on a wall timer)")
    ap.add_argument("--duration", type=float, default=20.0, help="with --realtime [s]")
    ap.add_argument("--json", help="with --realtime: write the report here")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.serve:
        serve(args.serve, args.m, args.forward)
        return 0
    layout = "processes" if args.processes else "composed"
    if args.realtime:
        r = run_realtime(args.realtime, args.duration, args.m, args.processes)
        print(f"bare realtime chain ({layout}, m = {args.m}, {args.realtime:g} Hz, "
              f"{args.duration:g} s): missed ticks {100 * r['missed_share']:.2f} %, outputs "
              f"late {100 * r['late_share']:.2f} %, never {100 * r['never_share']:.2f} %, "
              f"loop delay p50 {r['loop_delay_p50_ms']:.2f} / p99 {r['loop_delay_p99_ms']:.2f}"
              f" / max {r['loop_delay_max_ms']:.2f} ms, CPU {r['cores']:.2f} cores")
        if args.json:
            import json
            Path(args.json).write_text(json.dumps(r | {"rate": args.realtime, "layout": layout,
                                                       "duration": args.duration}, indent=1))
        return 0
    rate = run(args.steps, args.m, args.processes)
    print(f"bare chain ({'processes' if args.processes else 'composed'}, m = {args.m}): "
          f"{rate:,.0f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
