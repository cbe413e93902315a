"""Recordings that ROS tools replay faithfully (docs/recording.md, "Topics" and "Times"):

* every channel carries ``offered_qos_profiles`` in rosbag2's (Jazzy, version 9) form, with the
  QoS the stack's publisher offers (record/topics.py ``topic_qos``), read here with an
  independent parser (rosbags'), for ``simulate``'s writer and for the recorder node;
* ``replay`` republishes each topic with the recorded reliability and durability (latching of
  /faults/events comes back; a late subscriber still gets it), and falls back to the old
  profiles for a file without the metadata;
* absolute (ROS time) stamps read onto the run's time axis, whatever gives the origin;
* the shipped Foxglove layout names only paths that exist in a recording's schema.
"""
from __future__ import annotations

import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hyst_adaptive import record as R
from hyst_adaptive.analysis.synth import short_scenario, simulate_to

from stack_support import CONFIG, ROOT, ctx  # noqa: F401

OLD = Path(__file__).parent / "data" / "paper_stuck_links_v1_pre_layers.mcap"
LAYOUT = ROOT / "foxglove" / "hyst_adaptive_layout.json"


def _channels(path) -> dict:
    """{topic: (schema name, schema text, channel metadata)} straight from the MCAP."""
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return {c.topic: (summary.schemas[c.schema_id].name,
                      summary.schemas[c.schema_id].data.decode(), dict(c.metadata))
            for c in summary.channels.values()}


def _check_qos(path, mode):
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos
    chans = _channels(path)
    assert chans
    for topic, (_name, _text, meta) in chans.items():
        text = meta["offered_qos_profiles"]
        want = R.topic_qos(topic, mode)
        (got,) = parse_qos(text)                       # rosbags' reader of rosbag2 metadata
        assert got.reliability == {"reliable": QosReliability.RELIABLE,
                                   "best_effort": QosReliability.BEST_EFFORT}[want.reliability]
        assert got.durability == {"volatile": QosDurability.VOLATILE,
                                  "transient_local": QosDurability.TRANSIENT_LOCAL}[
            want.durability], topic
        assert got.history == {"keep_last": QosHistory.KEEP_LAST,
                               "keep_all": QosHistory.KEEP_ALL}[want.history], topic
        assert got.depth == want.depth
        # rosbag2 Jazzy's own form: names, not enum numbers; infinite durations
        assert f"durability: {want.durability}" in text and "liveliness: automatic" in text
        assert got.deadline.sec == 9223372036 and got.deadline.nsec == 854775807
        assert R.read_recording(path)[topic].offered_qos == want
    return chans


def test_simulate_channels_carry_offered_qos(tmp_path):
    path = tmp_path / "sim.mcap"
    simulate_to(path, short_scenario(duration=0.3, faults=[
        {"actuator": 2, "time": 0.1, "stuck": 4.5}], communication={
        "faults": [{"link": "plant_to_controller", "time": 0.1, "duration": 0.05,
                    "outage": True}]}))
    chans = _check_qos(path, "lockstep")
    assert {"/faults/events", "/links/events", "/plant/state"} <= set(chans)
    assert R.topic_qos("/faults/events", "lockstep").durability == "transient_local"


def test_recorder_channels_carry_offered_qos(ctx, tmp_path):
    from hyst_adaptive.core.config import load_scenario
    from stack_support import composed_lockstep
    sc = load_scenario(CONFIG).replace(duration=0.5, faults=[
        {"actuator": 2, "time": 0.2, "stuck": 4.5}])
    out = tmp_path / "stack.mcap"
    composed_lockstep(ctx, sc, out)
    chans = _check_qos(out, "lockstep")
    # the plan and the run's start are recorded (latched topics, so replay latches them)
    assert {"/faults/plan", "/stack/start", "/faults/events", "/diagnostics"} <= set(chans)
    assert R.topic_qos("/faults/plan", "lockstep") == R.LATCHED_QOS
    rec = R.read_recording(out)
    assert rec.time_origin_ns == 0 and rec["/stack/start"].stamp_ns.tolist() == [0]
    assert rec.end["epoch_ns"] == "0"


# ----------------------------------------------------------------------------- replay
def _publisher_qos(node, topic, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        infos = [i for i in node.get_publishers_info_by_topic(topic)
                 if i.node_name == "hyst_adaptive_replay"]
        if infos:
            return infos[0].qos_profile
        time.sleep(0.05)
    raise AssertionError(f"no replay publisher of {topic}")


@pytest.mark.timeout(120)
def test_replay_honours_the_recorded_qos(ctx, tmp_path):
    """A late transient-local subscriber still gets the fault event the replay published
    before it joined; the old file (no metadata) keeps the old profiles."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from hyst_adaptive.stack import messages as M
    from hyst_adaptive.stack.base import release_executor
    from hyst_adaptive.stack.replay import replay
    bag = tmp_path / "latch.mcap"
    simulate_to(bag, short_scenario(duration=0.3, faults=[
        {"actuator": 2, "time": 0.02, "stuck": 4.5}]))
    import rclpy
    node = rclpy.create_node("qos_probe", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    early, late = [], []
    node.create_subscription(DiagnosticArray, "/faults/events", early.append, M.DIAG_QOS)
    stop = threading.Event()
    th = threading.Thread(target=replay, args=(bag,), kwargs=dict(
        rate=0.05, context=ctx, stop=stop, clock=False), daemon=True)
    th.start()
    try:
        qos = _publisher_qos(node, "/faults/events")
        assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert qos.reliability == ReliabilityPolicy.RELIABLE
        assert _publisher_qos(node, "/plant/state").durability == DurabilityPolicy.VOLATILE
        deadline = time.monotonic() + 30
        while not early and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert early, "the replay never published the fault event"
        # joins after the event went out (the replay is still running: 0.3 s at rate 0.05)
        node.create_subscription(DiagnosticArray, "/faults/events", late.append, M.EVENTS_QOS)
        deadline = time.monotonic() + 20
        while not late and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert late, "a late transient-local subscriber did not get the latched fault event"
        assert late[0].status[0].values == early[0].status[0].values
    finally:
        stop.set()
        th.join(timeout=30)
    # a file written before the metadata existed: the profiles used before
    th = threading.Thread(target=replay, args=(OLD,), kwargs=dict(
        rate=0.01, context=ctx, stop=stop, clock=False, node_name="hyst_adaptive_replay"),
        daemon=True)
    stop.clear()
    th.start()
    try:
        assert _publisher_qos(node, "/faults/events").durability == \
            DurabilityPolicy.TRANSIENT_LOCAL
        assert _publisher_qos(node, "/links/events").durability == DurabilityPolicy.VOLATILE
    finally:
        stop.set()
        th.join(timeout=30)
        release_executor(ex)
        node.destroy_node()


def test_replay_profiles_from_metadata():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy
    from hyst_adaptive.stack.replay import replay_qos
    raw = R.read_raw_messages(OLD)
    assert all(q is None for q in raw.qos.values())
    q = replay_qos("/faults/plan", R.LATCHED_QOS)
    assert (q.durability, q.history, q.depth) == (DurabilityPolicy.TRANSIENT_LOCAL,
                                                  HistoryPolicy.KEEP_LAST, 1)
    q = replay_qos("/plant/state", R.LOCKSTEP_QOS)        # keep_all is replayed keep_last
    assert (q.history, q.depth) == (HistoryPolicy.KEEP_LAST, 1000)


def test_rosbag2_v8_integers_are_read():
    from hyst_adaptive.record.qos import parse_offered_qos_profiles
    text = ("- history: 1\n  depth: 100\n  reliability: 1\n  durability: 1\n"
            "  deadline: {sec: 0, nsec: 0}\n  lifespan: {sec: 0, nsec: 0}\n  liveliness: 1\n"
            "  liveliness_lease_duration: {sec: 0, nsec: 0}\n"
            "  avoid_ros_namespace_conventions: false")
    assert parse_offered_qos_profiles(text) == R.EVENTS_QOS
    assert parse_offered_qos_profiles("not: [valid") is None
    assert parse_offered_qos_profiles("- {history: weird}") is None


# ----------------------------------------------------------------------------- absolute stamps
E = 1_797_000_000_123_456_789          # an absolute ROS time [ns] for t = 0


def _absolute_copy(src, dst, start: bool, shift_log: bool = True):
    """``src`` with every stamp (and log/publish time) moved by E, as a realtime stack stamping
    with ROS time would write it; with ``start``, a /stack/start message holding E."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        w = Writer(out)
        w.start(profile="ros2", library="test")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data)
                   for sid, s in summary.schemas.items()}
        chans = {cid: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id],
                                         dict(c.metadata))
                 for cid, c in summary.channels.items()}
        for meta in reader.iter_metadata():
            if meta.name != R.END_METADATA_NAME:
                w.add_metadata(meta.name, dict(meta.metadata))
        if start:
            sid = w.register_schema(R.CLOCK, "ros2msg", R.msgdef(R.CLOCK).encode())
            cid = w.register_channel(R.TOPIC_START, "cdr", sid)
            data = bytearray(R.typestore().serialize_cdr(R.clock_message(0), R.CLOCK).tobytes())
            struct.pack_into("<iI", data, 4, E // 10**9, E % 10**9)
            w.add_message(cid, log_time=0, publish_time=E, data=bytes(data))
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = bytearray(msg.data)
            sec, nsec = struct.unpack_from("<iI", data, 4)
            ns = sec * 10**9 + nsec + E
            struct.pack_into("<iI", data, 4, ns // 10**9, ns % 10**9)
            w.add_message(chans[channel.id], log_time=msg.log_time + (E if shift_log else 0),
                          publish_time=msg.publish_time + E, data=bytes(data))
        for meta in reader.iter_metadata():
            if meta.name == R.END_METADATA_NAME:
                w.add_metadata(meta.name, dict(meta.metadata))
        w.finish()


@pytest.mark.parametrize("start,shift_log", [(True, True), (True, False), (False, True)],
                         ids=["stack-start", "relative-log-time", "first-clock"])
def test_absolute_stamps_read_on_the_run_axis(tmp_path, start, shift_log):
    from hyst_adaptive.analysis.run import load_run
    from hyst_adaptive.analysis.summary import summarize
    src, dst = tmp_path / "rel.mcap", tmp_path / "abs.mcap"
    simulate_to(src, short_scenario(duration=0.5, faults=[
        {"actuator": 2, "time": 0.2, "stuck": 4.5}], communication={
        "faults": [{"link": "plant_to_controller", "time": 0.1, "duration": 0.05,
                    "outage": True}]}))
    _absolute_copy(src, dst, start, shift_log)
    a, b = R.read_recording(src), R.read_recording(dst)
    assert b.time_origin_ns == E
    assert int(b["/plant/state"].stamp_ns.max()) >= R.ABSOLUTE_NS - E   # relative again
    for topic, tc in a.topics.items():
        np.testing.assert_array_equal(b[topic].stamp_ns, tc.stamp_ns, err_msg=topic)
        np.testing.assert_array_equal(b[topic].log_ns, tc.log_ns, err_msg=topic)
        np.testing.assert_array_equal(b[topic].values, tc.values)
    assert [(e["t"], e["kind"]) for e in b.events] == [(e["t"], e["kind"]) for e in a.events]
    assert [e["t"] for e in b.link_events] == pytest.approx([e["t"] for e in a.link_events])
    sa, sb = summarize(load_run(src)), summarize(load_run(dst))
    for key in ("bounded", "samples", "t_end", "rms_z1", "max_abs_z1"):
        if key in sa:
            assert sb[key] == sa[key], key


# ----------------------------------------------------------------------------- Foxglove layout
def test_shipped_foxglove_layout():
    from hyst_adaptive.analysis.layout import PAPER_SHAPE, PATH_RE, foxglove_layout, layout_paths
    text = LAYOUT.read_text()
    doc = json.loads(text)                                  # valid JSON
    assert text == foxglove_layout(*PAPER_SHAPE), "regenerate: hyst-adaptive foxglove-layout " \
                                                  "--out foxglove/hyst_adaptive_layout.json"
    assert doc["version"] == 1
    paths = layout_paths(doc)
    labels = {lab for _p, lab in paths}
    assert {"z1", "uc1", "uc2", "u1", "u2", "theta_hat_1", "b_hat"} <= labels
    for p, _lab in paths:
        assert PATH_RE.match(p), p


@pytest.mark.parametrize("config", ["paper_stuck.yaml", "third_order.yaml"])
def test_layout_paths_exist_in_a_recording(tmp_path, config):
    from hyst_adaptive.analysis.layout import PATH_RE, foxglove_layout, layout_paths
    from hyst_adaptive.core.config import load_scenario
    sc = load_scenario(ROOT / "config" / config).replace(duration=0.02)
    bag = tmp_path / "r.mcap"
    simulate_to(bag, sc)
    chans = _channels(bag)
    rec = R.read_recording(bag)
    text = LAYOUT.read_text() if config == "paper_stuck.yaml" else \
        foxglove_layout(sc.n, sc.m, sc.p)
    for path, label in layout_paths(json.loads(text)):
        m = PATH_RE.match(path)
        topic, fld, idx = m["topic"], m["field"], int(m["index"])
        assert topic in chans, path
        name, schema, _meta = chans[topic]
        assert any(line.split()[-1] == fld for line in schema.splitlines()
                   if line and not line.startswith("#") and "[]" in line.split()[0]), path
        names = rec[topic].names
        assert idx < len(names), path
        if topic.startswith("/actuator_"):             # u of actuator i, labelled u<i>
            assert names[idx] == "u" and label == "u" + topic.split("/")[1].split("_")[1]
        else:
            assert label == names[idx], (path, label)
