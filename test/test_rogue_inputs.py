"""Rogue and bad inputs: every node refuses them before they reach the math core.

In-process on a private rclpy Context: a rogue node publishes messages with NaN/inf, a wrong
vector length, wrong or misordered names, garbage bytes, a stamp of the wrong step (lockstep) or
an old / far-future stamp (realtime) to the controller, an actuator and the plant. Each must be
rejected, counted by topic and reason in the node's /diagnostics values, and leave the core
state (estimates, hysteresis state, plant input) unchanged; a valid message is still accepted.
"""
from __future__ import annotations

import math
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from hyst_adaptive import record as R
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_STATE, actuator_topic,  # noqa: E402
                                     signal_names)
from hyst_adaptive.stack.base import release_executor  # noqa: E402
from stack_support import CONFIG, ctx, isolate, plan_message, spin_composed  # noqa: E402,F401

pytestmark = pytest.mark.timeout(120)

NAN, INF = math.nan, math.inf


def _scenario():
    return load_scenario(CONFIG).replace(duration=0.3)


def _overrides(mode="lockstep", **extra):
    ps = [Parameter("scenario", value=str(CONFIG)), Parameter("mode", value=mode)]
    ps += [Parameter(k, value=v) for k, v in extra.items()]
    return ps


class Rogue:
    """A second node on the same Context: publishes anything anywhere, listens to /diagnostics."""

    def __init__(self, ctx, target):
        from diagnostic_msgs.msg import DiagnosticArray

        from hyst_adaptive.stack import messages as M
        self.M = M
        self.node = rclpy.create_node("rogue", context=ctx)
        self.target = target
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(target)
        self.ex.add_node(self.node)
        self.raw = {}
        self.obj = {}
        self.diag = []
        self.node.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS, self.diag.append,
                                      M.DIAG_QOS)

    def _pub(self, topic, raw):
        cache = self.raw if raw else self.obj
        if topic not in cache:
            cache[topic] = self.node.create_publisher(JointState, topic,
                                                      self.M.step_qos(True))
        return cache[topic]

    def send(self, topic, payload):
        """payload: CDR bytes, or a JointState (serialized by rclpy: the general path)."""
        pub = self._pub(topic, isinstance(payload, bytes))
        self.spin_until(lambda: pub.get_subscription_count() >= 1, what=f"match on {topic}")
        pub.publish(payload)

    def spin_until(self, cond, timeout=30.0, what="condition"):
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting for {what}")
            self.ex.spin_once(timeout_sec=0.02)

    def expect_reject(self, topic, payload, reason, resend=False):
        """Send one rogue message; wait until the target counted it under (topic, reason)."""
        key = (topic, reason)
        before = self.target.rejects.counts.get(key, 0)
        total = self.target.rejects.total
        self.send(topic, payload)
        end = time.monotonic() + 30.0
        while self.target.rejects.counts.get(key, 0) <= before:
            if time.monotonic() > end:
                raise AssertionError(f"{topic}: not rejected as {reason}; counts "
                                     f"{self.target.rejects.counts}")
            if resend:                      # best-effort subscriptions (realtime) may drop
                self.send(topic, payload)
            self.ex.spin_once(timeout_sec=0.05)
        assert self.target.rejects.total >= total + 1
        assert self.target.rejects.last.startswith(f"{topic}: {reason}: ")

    def diag_value(self, key):
        """The newest value of ``key`` the target reported on /diagnostics."""
        for arr in reversed(self.diag):
            for st in arr.status:
                if st.hardware_id == self.target.role:
                    v = self.M.values_of(st)
                    if key in v:
                        return v[key]
        return None

    def wait_diag(self, key, value):
        """Ask the target for a fresh report (one with every rejection so far: reports already
        in flight carry older counts); then it must show ``key`` = ``value``."""
        total = str(self.target.rejects.total)
        self.target.publish_diagnostics()
        self.spin_until(lambda: self.diag_value("rejected_total") == total,
                        what="a /diagnostics report with every rejection")
        assert self.diag_value(key) == str(value)

    def close(self):
        release_executor(self.ex)
        self.node.destroy_node()
        self.target.destroy_node()


def _js(ns, names, values):
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = ns // 10**9, ns % 10**9
    m.header.frame_id = "rogue"
    m.name = list(names)
    m.position = [float(v) for v in values]
    return m


def _raw(ns, names, values):
    from hyst_adaptive.record import JointStateEncoder
    return JointStateEncoder(names).encode(ns, values)


def _hyst(act):
    """The actuator's core state: hysteresis (u_c, v) and its output (u, v)."""
    h = act.actuator.hysteresis
    return (h.uc, h.v, act.actuator.output)


def _bad_vectors(names, good):
    """(reason, payload factory(ns)) for every kind of bad vector message of a topic."""
    k = len(names)
    wrong = [f"{n}_x" for n in names]
    return [
        ("nonfinite", lambda ns: _raw(ns, names, [NAN] + good[1:])),
        ("nonfinite", lambda ns: _raw(ns, names, good[:-1] + [INF])),
        ("nonfinite", lambda ns: _js(ns, names, [-INF] * k)),
        ("length", lambda ns: _raw(ns, names + ["extra"], good + [0.0])),
        ("length", lambda ns: _js(ns, names[:-1], good[:-1])),
        ("length", lambda ns: _js(ns, names, good + [1.0])),        # more positions than names
        ("names", lambda ns: _raw(ns, wrong, good)),
        ("names", lambda ns: _js(ns, list(reversed(names)), good)) if k > 1 else
        ("names", lambda ns: _js(ns, ["nope"], good)),
        ("malformed", lambda ns: b"\x00\x01\x00\x00" + b"\xff" * 20),
    ]


def test_controller_rejects_rogue_states_lockstep(ctx):
    from hyst_adaptive.stack.controller_node import ControllerNode
    sc = _scenario()
    ctl = ControllerNode(scenario=sc, context=ctx, parameter_overrides=_overrides())
    rogue = Rogue(ctx, ctl)
    try:
        ctl.state_in._on_plan(plan_message(sc, 10**6))          # everything released
        names = signal_names(sc.n, sc.m, sc.p)[TOPIC_STATE]
        good = [0.5] + [0.0] * (sc.n - 1)
        est0 = list(ctl.ctrl.estimates())
        for reason, make in _bad_vectors(names, good):
            rogue.expect_reject(TOPIC_STATE, make(0), reason)
        rogue.expect_reject(TOPIC_STATE, _raw(ctl.step_ns(5), names, good), "step")  # future
        assert ctl.samples == 0 and list(ctl.ctrl.estimates()) == est0
        # a valid state of the expected step is still handled; then step 0 again is an old stamp
        rogue.send(TOPIC_STATE, _raw(0, names, good))
        rogue.spin_until(lambda: ctl.samples == 1, what="valid state handled")
        est1 = list(ctl.ctrl.estimates())
        rogue.expect_reject(TOPIC_STATE, _raw(0, names, good), "step")            # past
        assert ctl.samples == 1 and list(ctl.ctrl.estimates()) == est1
        for reason in ("nonfinite", "length", "names", "malformed", "step"):
            assert ctl.rejects.counts[(TOPIC_STATE, reason)] >= 1
        rogue.wait_diag(f"rejected:{TOPIC_STATE}:nonfinite", 3)
        assert rogue.diag_value(f"rejected:{TOPIC_STATE}:step") == "2"
        assert rogue.diag_value("rejected_total") == str(ctl.rejects.total)
    finally:
        rogue.close()


def test_actuator_rejects_rogue_commands_lockstep(ctx):
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    sc = _scenario()
    act = ActuatorNode(index=1, scenario=sc, context=ctx,
                       parameter_overrides=_overrides(index=1))
    rogue = Rogue(ctx, act)
    try:
        sent = []
        act.out_pub.publish = lambda data: sent.append(R.InputCheck("/o", ["u", "v"]).decode(data))
        act.cmd_in._on_plan(plan_message(sc, 10**6))           # everything released
        names = signal_names(sc.n, sc.m, sc.p)[TOPIC_COMMAND]
        good = [0.3] * sc.m
        hyst0 = _hyst(act)
        for reason, make in _bad_vectors(names, good):
            rogue.expect_reject(TOPIC_COMMAND, make(0), reason)
        rogue.expect_reject(TOPIC_COMMAND, _raw(act.step_ns(7), names, good), "step")
        assert sent == [] and act.samples == 0
        assert _hyst(act) == hyst0          # hysteresis state untouched
        rogue.send(TOPIC_COMMAND, _raw(0, names, good))
        rogue.spin_until(lambda: act.samples == 1, what="valid command handled")
        assert len(sent) == 1 and all(math.isfinite(v) for v in sent[0][1])
        hyst1 = _hyst(act)
        rogue.expect_reject(TOPIC_COMMAND, _raw(0, names, [5.0] * sc.m), "step")   # replayed
        assert _hyst(act) == hyst1 and act.samples == 1
        rogue.wait_diag(f"rejected:{TOPIC_COMMAND}:names", 2)
        assert rogue.diag_value(f"rejected:{TOPIC_COMMAND}:step") == "2"
    finally:
        rogue.close()


def test_plant_rejects_rogue_actuator_outputs_and_duplicates(ctx):
    from hyst_adaptive.stack.plant_node import PlantNode
    sc = _scenario()
    plant = PlantNode(scenario=sc, context=ctx,
                      parameter_overrides=_overrides(require_recorder=False))
    rogue = Rogue(ctx, plant)
    try:
        topic = actuator_topic(1)
        u0, x0 = list(plant.u), list(plant.x)
        for reason, make in _bad_vectors(["u", "v"], [1.0, 1.0]):
            rogue.expect_reject(topic, make(0), reason)
        rogue.expect_reject(topic, _raw(plant.step_ns(3), ["u", "v"], [1.0, 1.0]), "step")
        assert plant.u == u0 and plant.x == x0 and plant.k == 0
        # one valid output of step 0 is taken; a second one for the same step is a duplicate
        plant._n_missing = plant.m + 2
        rogue.send(topic, _raw(0, ["u", "v"], [1.25, 1.0]))
        rogue.spin_until(lambda: plant.u[0] == 1.25, what="valid output taken")
        rogue.expect_reject(topic, _raw(0, ["u", "v"], [9.0, 9.0]), "duplicate")
        assert plant.u[0] == 1.25 and plant._n_missing == plant.m + 1 and plant.x == x0
        rogue.wait_diag(f"rejected:{topic}:duplicate", 1)
    finally:
        rogue.close()


def test_realtime_old_and_far_future_stamps_are_rejected(ctx):
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.controller_node import ControllerNode
    sc = _scenario()
    ctl = ControllerNode(scenario=sc, context=ctx,
                         parameter_overrides=_overrides("realtime", future_limit=0.5))
    rogue = Rogue(ctx, ctl)
    act = ActuatorNode(index=2, scenario=sc, context=ctx,
                       parameter_overrides=_overrides("realtime", index=2))
    rogue.ex.add_node(act)
    try:
        ctl.epoch_ns = act.epoch_ns = time.time_ns()          # the run started just now
        # sensor-driven: the controller answers each state at once; only the rogue's commands
        # may reach the actuator here
        ctl.cmd_pub.publish = lambda data: None
        names = signal_names(sc.n, sc.m, sc.p)
        xs, cs = names[TOPIC_STATE], names[TOPIC_COMMAND]
        now = ctl.now_stamp()          # stamps are ROS time (ns since the epoch)
        run = now - ctl.stamp_offset   # ... and the links run on the run clock
        rogue.send(TOPIC_STATE, _raw(now, xs, [0.1] * sc.n))
        rogue.spin_until(lambda: ctl.state_in.rx.offered == 1, what="valid state")
        x1 = ctl.state_in.rx.poll(run)[0]
        rogue.expect_reject(TOPIC_STATE, _raw(now - 10**6, xs, [9.0] * sc.n), "past", True)
        rogue.expect_reject(TOPIC_STATE, _raw(now + 10 * 10**9, xs, [9.0] * sc.n), "future",
                            True)
        rogue.expect_reject(TOPIC_STATE, _raw(now + 10**7, xs, [NAN] * sc.n), "nonfinite", True)
        assert ctl.state_in.rx.poll(run)[0] == x1 and ctl.state_in.newest_ns == now
        assert ctl.state_in.rx.offered == 1          # the rejected ones never reached the link
        # the actuator: same rules on /controller/command
        rogue.target = act
        rogue.send(TOPIC_COMMAND, _raw(now, cs, [0.2] * sc.m))
        rogue.spin_until(lambda: act.cmd_in.rx.offered == 1, what="valid command")
        assert act.cmd_in.rx.poll(run)[0] == (0.2,)
        rogue.expect_reject(TOPIC_COMMAND, _raw(now - 1, cs, [7.0] * sc.m), "past", True)
        rogue.expect_reject(TOPIC_COMMAND, _raw(now + 3600 * 10**9, cs, [7.0] * sc.m),
                            "future", True)
        assert act.cmd_in.rx.poll(run)[0] == (0.2,) and act.cmd_in.rx.offered == 1
        rogue.wait_diag(f"rejected:{TOPIC_COMMAND}:future", act.rejects.counts[
            (TOPIC_COMMAND, "future")])
    finally:
        act.destroy_node()
        rogue.close()


def test_composed_run_with_rogue_traffic_equals_simulate_and_records_rejections(ctx):
    """A rogue node floods the lockstep chain (NaN, wrong names, wrong length, stale steps) on
    /plant/state, /controller/command and /actuator_1/output during a composed run: the run
    still equals simulate and the recording's /diagnostics count the rejections per topic."""
    import tempfile
    from pathlib import Path

    import numpy as np

    from hyst_adaptive.stack.launcher import build_composed
    from hyst_adaptive.stack import messages as M
    from hyst_adaptive.record import TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR
    from hyst_adaptive.core.simulator import simulate
    sc = load_scenario(CONFIG).replace(duration=0.3)
    names = signal_names(sc.n, sc.m, sc.p)
    out = Path(tempfile.mkdtemp()) / "rogue.mcap"
    common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
              "dt": sc.simulation.dt, "duration": sc.simulation.duration,
              "startup_timeout": 20.0, "diagnostics_period": 0.05}
    nodes = build_composed(sc, CONFIG, out, common, {}, ctx)
    rogue = rclpy.create_node("rogue", context=ctx)
    targets = [TOPIC_STATE, TOPIC_COMMAND, actuator_topic(1)]
    pubs = {t: rogue.create_publisher(JointState, t, M.step_qos(True)) for t in targets}
    sent = {"n": 0}

    def flood():
        k = nodes[0].k
        i = sent["n"]
        sent["n"] += 1
        for t in targets:
            ns_old = nodes[0].step_ns(max(k - 1, 0))
            good = names[t]
            kind = i % 3
            if kind == 0:
                data = _raw(nodes[0].step_ns(k), good, [NAN] * len(good))
            elif kind == 1:
                data = _raw(ns_old, [g + "_rogue" for g in good], [0.0] * len(good))
            else:
                data = _raw(ns_old, good + ["extra"], [0.0] * (len(good) + 1))
            pubs[t].publish(data)
    rogue.create_timer(0.005, flood)
    assert spin_composed(ctx, nodes, extra=[rogue]), [f"{n.role}: {n.state} {n.detail}"
                                                      for n in nodes]
    assert sent["n"] > 3
    ref = simulate(sc)
    # (the recorder records every message on its topics, the rogue ones too, so the topics the
    # rogue did not write are compared, read with a plain MCAP reader)
    from mcap_ros2.reader import read_ros2_messages
    rows = {TOPIC_ESTIMATES: [], TOPIC_TRACKING_ERROR: [], actuator_topic(2): []}
    for m in read_ros2_messages(str(out), topics=list(rows)):
        rows[m.channel.topic].append(list(m.ros_msg.position))
    assert np.array_equal(np.array(rows[TOPIC_ESTIMATES]), ref.estimates)
    z = np.array(rows[TOPIC_TRACKING_ERROR])
    assert z.shape == ref.z.shape and np.max(np.abs(z[:, 0] - ref.z[:, 0])) <= 1e-9
    assert np.array_equal(np.array(rows[actuator_topic(2)])[:, 0], ref.u[:, 1])
    # the rejections are in the recording: /diagnostics of the receiving nodes
    last = {}
    for m in read_ros2_messages(str(out), topics=[R.TOPIC_DIAGNOSTICS]):
        for st in m.ros_msg.status:
            for kv in st.values:
                if kv.key.startswith("rejected:"):
                    last[(st.hardware_id, kv.key)] = int(kv.value)
    by_topic = {}
    for (role, key), n in last.items():
        topic = key.split(":")[1]
        by_topic.setdefault(topic, set()).add((role, key.split(":")[2]))
    assert {("controller", "nonfinite")} <= by_topic.get(TOPIC_STATE, set()), last
    assert ("actuator_1", "nonfinite") in by_topic.get(TOPIC_COMMAND, set()), last
    assert ("plant", "nonfinite") in by_topic.get(actuator_topic(1), set()), last
