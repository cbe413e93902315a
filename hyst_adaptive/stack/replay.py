"""Republish a recording onto ROS 2 topics with /clock (sim time): ``hyst-adaptive replay``.

Messages are published as the recorded CDR bytes (``Publisher.publish(bytes)``), in log-time
order, paced so that log time advances ``rate`` times faster than wall time. ``/clock``
(rosgraph_msgs/Clock) carries the recorded sample time: the recording's own /clock messages when
it has them, otherwise one Clock per distinct log time, published before the messages of that
time. Subscribers using ``use_sim_time`` therefore see the recorded time line.

QoS: each topic is published with the reliability, durability and depth its publishers offered
when it was recorded (the channel's ``offered_qos_profiles``, rosbag2's convention), so the
transient-local latching of /faults/events, /links/events and /faults/plan comes back, as with
``ros2 bag play``. History is always keep-last of that depth, as rosbag2's player does: a
keep-all publisher would block the replay on a subscriber that does not keep up. A recording
without that metadata (written before it existed) gets the profiles used before: data
reliable keep-last 1000 (the node stack's step QoS), /faults/events transient-local, /clock
reliable keep-last 1000 (compatible with rclpy's best-effort time-source subscription).

Names: the topics are republished under the names recorded (a stack run in namespace ``/rig1``
was recorded as ``/rig1/plant/state``, its clock as ``/rig1/clock``), or, with ``namespace``,
under that namespace instead (``/`` for the plain names): the recording's namespace is
replaced. ``topics`` may name a topic in full or by the table's name (``/plant/state``).
"""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.duration import Duration

from hyst_adaptive import record as R
from hyst_adaptive.record import (CLOCK, TOPIC_CLOCK, TOPIC_FAULT_EVENTS, RecordingError,
                                  read_raw_messages)
from hyst_adaptive.record.topics import Qos
from hyst_adaptive.stack import messages as M

__all__ = ["replay", "message_class", "replay_qos"]

#: the stack's own profiles: data reliable keep-last 1000, fault events transient-local (late
#: joiners still see the faults), /clock reliable keep-last 1000 (compatible with rclpy's
#: best-effort time-source subscription)
DATA_QOS = M.STEP_QOS
EVENTS_QOS = M.EVENTS_QOS
CLOCK_QOS = M.STEP_QOS


def replay_qos(topic: str, recorded: Qos | None):
    """The profile ``topic`` is replayed with: the recorded offer (keep-last of its depth), or,
    for a file without it, the profiles used before the recordings carried their QoS."""
    if recorded is None:
        return (EVENTS_QOS if topic == TOPIC_FAULT_EVENTS else
                CLOCK_QOS if topic == TOPIC_CLOCK else DATA_QOS)
    return M.qos(Qos(reliability=recorded.reliability, durability=recorded.durability,
                     history="keep_last", depth=max(recorded.depth, 1)))


def message_class(datatype: str):
    """The rclpy class of a type of the recording format ('sensor_msgs/msg/JointState' ->
    sensor_msgs.msg.JointState); another type is refused with the reason."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    known = {R.JOINT_STATE: JointState, R.CLOCK: Clock, R.DIAGNOSTIC_ARRAY: DiagnosticArray}
    try:
        return known[datatype]
    except KeyError:
        raise RecordingError(f"message type {datatype!r} is not one of the recording format's "
                             f"({', '.join(sorted(known))})") from None


def _clock_bytes(ns: int) -> bytes:
    from rclpy.serialization import serialize_message
    cls = message_class(CLOCK)
    msg = cls()
    msg.clock.sec = ns // 1_000_000_000
    msg.clock.nanosec = ns % 1_000_000_000
    return serialize_message(msg)


def replay(path, rate: float = 1.0, topics=None, loop: bool = False, clock: bool = True,
           wait_subscribers: int = 0, wait_timeout: float = 5.0, start: float = 0.0,
           verbose: bool = False, context: Context | None = None,
           stop: threading.Event | None = None, node_name: str = "hyst_adaptive_replay",
           max_loops: int | None = None, ack_timeout: float = 10.0,
           namespace: str | None = None) -> dict:
    """Republish ``path``; returns {published, counts, topics, wall_s, loops, max_lag_s,
    truncation} (``max_lag_s``: how far publishing fell behind the paced schedule).

    ``context``: an initialised rclpy Context to use (default: a private one, initialised and
    shut down here). ``stop``: an Event that ends the replay early (also ends --loop).
    ``max_loops``: with ``loop``, stop after that many passes (tests). ``ack_timeout``: at the
    end, how long to wait for the subscribers to acknowledge every message. ``namespace``:
    republish under this namespace instead of the recorded one (None: the recorded names)."""
    if not rate > 0:
        raise ValueError("rate must be > 0")
    target = None if namespace is None else R.normalize_namespace(namespace, "--namespace")
    raw = read_raw_messages(path, topics=topics)
    if target is None:
        target = raw.namespace

    def name(topic: str) -> str:          # the recorded stack's topics, under ``target``
        rel = R.strip_namespace(raw.namespace, topic)
        if rel == topic and raw.namespace != "/":
            return topic                  # not the stack's: as recorded
        return R.in_namespace(target, rel)
    types = {name(t): dt for t, dt in raw.types.items()}
    qos_of = {name(t): q for t, q in raw.qos.items()}
    msgs = (raw.messages if target == raw.namespace else
            [(lg, pb, name(t), data) for lg, pb, t, data in raw.messages])
    clock_topic = R.in_namespace(target, TOPIC_CLOCK)
    if start > 0 and msgs:
        t0 = msgs[0][0] + int(start * 1e9)
        msgs = [m for m in msgs if m[0] >= t0]
    if not msgs:
        raise RecordingError(f"{path}: no messages to replay")
    synth_clock = clock and clock_topic not in types
    if not clock:
        types.pop(clock_topic, None)
        msgs = [m for m in msgs if m[2] != clock_topic]
    own = context is None
    if own:
        context = Context()
        rclpy.init(context=context)
    counts = {t: 0 for t in types}
    if synth_clock:
        counts[clock_topic] = 0
    loops = 0
    max_lag = 0.0
    wall_start = time.perf_counter()
    try:
        node = rclpy.create_node(node_name, context=context)
        try:
            pubs = {}
            for topic, dt in types.items():
                pubs[topic] = node.create_publisher(
                    message_class(dt), topic,
                    replay_qos(R.strip_namespace(target, topic), qos_of.get(topic)))
            if synth_clock:
                pubs[clock_topic] = node.create_publisher(message_class(CLOCK), clock_topic,
                                                          CLOCK_QOS)
            if wait_subscribers > 0:
                deadline = time.monotonic() + wait_timeout
                while time.monotonic() < deadline:
                    if all(p.get_subscription_count() >= wait_subscribers for p in pubs.values()):
                        break
                    if stop is not None and stop.is_set():
                        break
                    time.sleep(0.01)
                else:
                    short = [t for t, p in pubs.items()
                             if p.get_subscription_count() < wait_subscribers]
                    if verbose:
                        print(f"replay: after {wait_timeout:g} s still waiting for subscribers "
                              f"on {', '.join(short)}; starting anyway", file=sys.stderr)
            log0 = msgs[0][0]
            span = (msgs[-1][0] - log0) * 1e-9
            while True:
                loops += 1
                wall0 = time.perf_counter()
                next_report = wall0 + 1.0
                last_clock = None
                for lg, _pb, topic, data in msgs:
                    if stop is not None and stop.is_set():
                        break
                    target = wall0 + (lg - log0) * 1e-9 / rate
                    delay = target - time.perf_counter()
                    if delay > 0.0005:
                        time.sleep(delay)
                    elif -delay > max_lag:
                        max_lag = -delay
                    if synth_clock and lg != last_clock:
                        pubs[clock_topic].publish(_clock_bytes(lg))
                        counts[clock_topic] += 1
                        last_clock = lg
                    pubs[topic].publish(data)
                    counts[topic] += 1
                    if verbose:
                        now = time.perf_counter()
                        if now >= next_report:
                            next_report = now + 1.0
                            print(f"  replay: t = {(lg - log0) * 1e-9:.3f} / {span:.3f} s",
                                  file=sys.stderr)
                if stop is not None and stop.is_set():
                    break
                if not loop or (max_loops is not None and loops >= max_loops):
                    break
            # reliable delivery ends with the writer: a subscriber that lags (a loaded
            # machine) would lose the tail if the node went away before it acknowledged it
            end = time.monotonic() + ack_timeout
            for p in pubs.values():
                left = max(0.0, end - time.monotonic())
                p.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
        finally:
            node.destroy_node()
    finally:
        if own:
            context.try_shutdown()
    return {"published": sum(counts.values()), "counts": counts, "topics": sorted(counts),
            "wall_s": time.perf_counter() - wall_start, "loops": loops, "max_lag_s": max_lag,
            "truncation": raw.truncation, "file": str(Path(path))}
