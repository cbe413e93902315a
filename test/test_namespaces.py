"""Namespaces (docs/node_stack.md, "Namespaces"): a whole stack moves with one ROS namespace.

- names: what a valid namespace is (rmw's rules, checked against rclpy's own validator), the
  table's names under a namespace and back, and the namespace of a set of recorded topics;
- bad input: every command refuses an invalid ``--namespace`` with exit status 2 and a message
  naming the value, before anything starts;
- recordings: a namespaced recording stores the full names and the ``namespace`` metadata key;
  the reader strips the namespace, so it reads (and analyzes) to the same numbers as a plain
  one, also without the metadata key; the Foxglove layout takes the recording's namespace;
- nodes: a node created in a namespace publishes and subscribes under it (an actuator in
  ``/rig_a/actuator_1`` under ``/rig_a``), and a topic added to the table later follows; the
  live view in a namespace serves that stack's topics only; a realtime stack in a namespace
  records its realtime-only topics under it;
- two lockstep stacks at once on one domain, in ``rig_a`` and ``rig_b`` with different fault
  plans: composed in one process, and as two ``launch --namespace`` runs of six processes each
  with a fault injected into one of them by ``inject --namespace``; each recording equals
  ``simulate`` of its own scenario exactly.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from hyst_adaptive import record as R
from hyst_adaptive.analysis.synth import short_scenario
from hyst_adaptive.core.config import ConfigError, load_scenario
from hyst_adaptive.core.simulator import simulate
from stack_support import CONFIG, ROOT, ctx, env_for, fresh_domain  # noqa: F401

CLI = [sys.executable, "-m", "hyst_adaptive.cli"]


# ----------------------------------------------------------------------------- names
@pytest.mark.parametrize("given, full", [
    (None, "/"), ("", "/"), ("/", "/"), ("rig1", "/rig1"), ("/rig1", "/rig1"),
    ("lab/rig_2", "/lab/rig_2"), ("_x", "/_x"), ("/a/b/c9", "/a/b/c9")])
def test_valid_namespaces_are_made_absolute(given, full):
    assert R.normalize_namespace(given) == full


@pytest.mark.parametrize("bad, why", [
    ("1rig", "starts with a digit"), ("rig//x", "empty token"), ("rig 1", "characters"),
    ("rig1/", "must not end"), ("a-b", "characters"), ("/rig/9", "starts with a digit"),
    ("rig.1", "characters"), ("x" * 300, "longer than")])
def test_invalid_namespaces_are_refused_naming_the_value(bad, why):
    with pytest.raises(ValueError, match=why) as exc:
        R.normalize_namespace(bad, "--namespace")
    assert f"--namespace {bad!r}" in str(exc.value)


@pytest.mark.parametrize("ns", ["rig1", "/lab/rig_2", "1rig", "rig//x", "rig 1", "rig1/",
                                "a-b", "/_ok/x_9", "/9", "é"])
def test_validation_agrees_with_rclpy(ns):
    """The pure-Python rule (record/ must not import rclpy) is ROS's own."""
    pytest.importorskip("rclpy")
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace
    full = ns if ns.startswith("/") else "/" + ns
    try:
        validate_namespace(full)
        ros_ok = True
    except InvalidNamespaceException:
        ros_ok = False
    try:
        R.normalize_namespace(ns)
        ours = True
    except ValueError:
        ours = False
    assert ours == ros_ok


@pytest.mark.parametrize("ns, topic, full", [
    ("/", "/plant/state", "/plant/state"), ("/rig1", "/plant/state", "/rig1/plant/state"),
    ("/lab/rig1", "/clock", "/lab/rig1/clock"),
    ("/rig1", "/actuator_2/output", "/rig1/actuator_2/output")])
def test_table_names_under_a_namespace_and_back(ns, topic, full):
    assert R.in_namespace(ns, topic) == full
    assert R.strip_namespace(ns, full) == topic


def test_a_topic_outside_the_namespace_is_not_stripped():
    assert R.strip_namespace("/rig1", "/rig10/plant/state") == "/rig10/plant/state"
    assert R.strip_namespace("/rig1", "/tf") == "/tf"


@pytest.mark.parametrize("topics, ns", [
    (["/plant/state", "/clock", "/actuator_1/output"], "/"),
    (["/rig1/plant/state", "/rig1/clock", "/rig1/actuator_1/output", "/tf"], "/rig1"),
    (["/lab/rig_2/controller/command", "/lab/rig_2/diagnostics"], "/lab/rig_2"),
    (["/tf", "/odom"], "/"), ([], "/")])
def test_namespace_found_from_topic_names(topics, ns):
    assert R.find_namespace(topics) == ns


def test_every_topic_of_the_table_is_a_stack_topic():
    names = R.signal_names(1, 3, 1)
    for topic in [*names, R.TOPIC_CLOCK, R.TOPIC_DIAGNOSTICS, R.TOPIC_PLAN, R.TOPIC_START,
                  R.TOPIC_FAULT_EVENTS, R.TOPIC_LINK_EVENTS, R.TOPIC_PLANT_INPUTS]:
        assert R.is_stack_topic(topic), topic
    assert not R.is_stack_topic("/parameter_events")
    assert not R.is_stack_topic("/actuator_0/output")


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("argv", [
    ["launch", str(CONFIG)], ["inject", "--actuator", "1", "--rho", "0.5"], ["faults"],
    ["replay", "bags/none.mcap"], ["foxglove-layout"]],
    ids=["launch", "inject", "faults", "replay", "foxglove-layout"])
@pytest.mark.parametrize("bad", ["1rig", "rig//x", "rig 1"])
def test_cli_refuses_an_invalid_namespace(argv, bad, capsys, tmp_path, monkeypatch):
    from hyst_adaptive.cli.app import main
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--namespace", bad])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"namespace {bad!r}" in err and "--namespace" in err
    assert list(tmp_path.iterdir()) == []              # nothing started, nothing written


def test_launch_stack_refuses_an_invalid_namespace(tmp_path):
    from hyst_adaptive.stack.launcher import launch_stack
    with pytest.raises(ConfigError, match=r"--namespace 'rig//x': empty token"):
        launch_stack(CONFIG, out=tmp_path / "x.mcap", namespace="rig//x")
    assert list(tmp_path.iterdir()) == []


def test_injector_name_follows_the_namespace():
    from hyst_adaptive.stack.client import injector_name
    assert injector_name() == "/fault_injector"
    assert injector_name(namespace="rig1") == "/rig1/fault_injector"
    assert injector_name("/fault_injector", "/lab/rig1") == "/lab/rig1/fault_injector"
    with pytest.raises(ValueError, match="1rig"):
        injector_name(namespace="1rig")


# ----------------------------------------------------------------------------- recordings
@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """The same short simulate run written plain, in /rig1, and in /rig1 without the
    metadata key (as another tool would record the stack)."""
    d = tmp_path_factory.mktemp("ns_recordings")
    res = simulate(short_scenario(duration=3.0, dt=0.002))
    plain = R.write_simulation(res, d / "plain.mcap")
    ns = R.write_simulation(res, d / "rig1.mcap", namespace="rig1")
    bare = _without_namespace_key(ns, d / "rig1_no_key.mcap")
    return {"plain": plain, "ns": ns, "bare": bare}


def _without_namespace_key(src: Path, dst: Path) -> Path:
    """A copy of ``src`` whose metadata lacks the ``namespace`` key (same channels, messages)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        for m in reader.iter_metadata():
            meta = dict(m.metadata)
            if m.name == R.METADATA_NAME:
                meta.pop(R.NAMESPACE_KEY)
            if m.name != R.END_METADATA_NAME:
                w.add_metadata(m.name, meta)
        schemas, channels = {}, {}
        with open(src, "rb") as fh2:
            for schema, channel, message in make_reader(fh2).iter_messages():
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                           schema.data)
                if channel.id not in channels:
                    channels[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding, schemas[schema.id],
                        dict(channel.metadata))
                w.add_message(channels[channel.id], message.log_time, message.data,
                              message.publish_time)
        for m in reader.iter_metadata():
            if m.name == R.END_METADATA_NAME:
                w.add_metadata(m.name, dict(m.metadata))
        w.finish()
    return dst


def test_a_namespaced_recording_stores_full_names_and_the_key(recordings):
    raw = R.read_raw_messages(recordings["ns"])
    assert raw.namespace == "/rig1"
    assert raw.metadata[R.NAMESPACE_KEY] == "/rig1"
    assert sorted(raw.types) == sorted(R.in_namespace("/rig1", t)
                                       for t in R.read_raw_messages(recordings["plain"]).types)
    assert all(t.startswith("/rig1/") for t in raw.types)
    assert R.read_raw_messages(recordings["plain"]).metadata[R.NAMESPACE_KEY] == "/"


@pytest.mark.parametrize("which", ["ns", "bare"])
def test_the_reader_strips_the_namespace(recordings, which):
    plain = R.read_recording(recordings["plain"])
    rec = R.read_recording(recordings[which])
    assert rec.namespace == "/rig1" and plain.namespace == "/"
    assert sorted(rec.topics) == sorted(plain.topics)
    for topic, tc in plain.topics.items():
        got = rec.topics[topic]
        assert got.topic == topic and got.names == tc.names
        np.testing.assert_array_equal(got.log_ns, tc.log_ns)
        np.testing.assert_array_equal(got.stamp_ns, tc.stamp_ns)
        if tc.values is not None:
            np.testing.assert_array_equal(got.values, tc.values)
        # the QoS of each channel is the one of its table name (events latched)
        assert got.offered_qos == tc.offered_qos, topic
    assert rec.topics[R.TOPIC_FAULT_EVENTS].offered_qos == R.EVENTS_QOS
    assert rec.events == plain.events and len(rec.events) == 1


@pytest.mark.parametrize("which", ["ns", "bare"])
def test_a_namespaced_recording_analyzes_to_the_same_numbers(recordings, which):
    from hyst_adaptive.analysis.analyze import analyze_file

    def numbers(path):
        doc = json.loads(json.dumps(analyze_file(path), default=str))
        return _without_paths(doc, str(path))
    assert numbers(recordings[which]) == numbers(recordings["plain"])


#: what differs between two files of one run: not numbers of the run
_INCIDENTAL = {"analysis_wall_s", "file_size", "created"}


def _without_paths(doc, path):
    if isinstance(doc, dict):
        return {k: _without_paths(v, path) for k, v in doc.items()
                if not (isinstance(v, str) and path in v) and k not in _INCIDENTAL}
    if isinstance(doc, list):
        return [_without_paths(v, path) for v in doc]
    return doc


def test_recorder_drop_counts_read_by_table_names(recordings, tmp_path):
    """The recorder counts drops by the names it writes (full); the reader strips them."""
    from hyst_adaptive.analysis.drops import drop_report
    from hyst_adaptive.analysis.run import load_run
    from hyst_adaptive.analysis.synth import drop_messages
    out = drop_messages(recordings["ns"], tmp_path / "dropped.mcap",
                        {"/rig1/controller/command": [10, 11], "/rig1/faults/events": [0]})
    rec = R.read_recording(out)
    assert json.loads(rec.end["dropped_by_topic"]) == {R.TOPIC_COMMAND: 2,
                                                       R.TOPIC_FAULT_EVENTS: 1}
    assert drop_report(load_run(out))["fault_events_dropped"] == 1


@pytest.mark.parametrize("which", ["ns", "bare"])
def test_replay_selects_topics_by_either_name(recordings, which):
    a = R.read_raw_messages(recordings[which], topics=[R.TOPIC_STATE])
    b = R.read_raw_messages(recordings[which], topics=["/rig1/plant/state"])
    assert a.namespace == b.namespace == "/rig1"
    assert list(a.types) == list(b.types) == ["/rig1/plant/state"]
    assert len(a.messages) == len(b.messages) > 0
    assert {m[2] for m in a.messages} == {"/rig1/plant/state"}
    with pytest.raises(R.RecordingError, match="/nothing"):
        R.read_raw_messages(recordings["ns"], topics=["/nothing"])


def test_foxglove_layout_takes_the_recordings_namespace(recordings, tmp_path, capsys):
    from hyst_adaptive.analysis.layout import PATH_RE, foxglove_layout, layout_paths
    from hyst_adaptive.cli.app import main
    plain = [p for p, _ in layout_paths(json.loads(foxglove_layout(1, 2, 1)))]
    assert main(["foxglove-layout", str(recordings["ns"]), "--out",
                 str(tmp_path / "l.json")]) == 0
    paths = [p for p, _ in layout_paths(json.loads((tmp_path / "l.json").read_text()))]
    assert paths == ["/rig1" + p for p in plain]
    assert all(PATH_RE.match(p) for p in paths)
    assert main(["foxglove-layout", str(recordings["ns"]), "--namespace", "/"]) == 0
    assert [p for p, _ in layout_paths(json.loads(capsys.readouterr().out))] == plain


# ----------------------------------------------------------------------------- nodes
def _wait(pred, timeout=20.0, spin=None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if spin is not None:
            spin()
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_nodes_created_in_a_namespace_publish_under_it(ctx, monkeypatch):
    """In-process: plant in /rig_a, actuator 1 in /rig_a/actuator_1: every topic and service
    under /rig_a; the plant's reports reach /rig_a/diagnostics, not /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from hyst_adaptive.record import topics as T
    from hyst_adaptive.stack import messages as M
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.base import make_executor, release_executor
    from hyst_adaptive.stack.plant_node import PlantNode
    import rclpy
    sc = load_scenario(CONFIG).replace(duration=0.1)
    over = [Parameter("scenario", value=str(CONFIG)), Parameter("exit_when_finished", value=False)]
    plant = PlantNode(scenario=sc, context=ctx, namespace="/rig_a", parameter_overrides=over)
    act = ActuatorNode(index=1, scenario=sc, context=ctx, namespace="/rig_a/actuator_1",
                       parameter_overrides=over + [Parameter("index", value=1)])
    probe = rclpy.create_node("probe", context=ctx, start_parameter_services=False)
    got = {"/rig_a/diagnostics": [], "/diagnostics": []}
    for topic, box in got.items():
        probe.create_subscription(DiagnosticArray, topic,
                                  lambda m, box=box: box.extend(s.hardware_id for s in m.status),
                                  M.DIAG_QOS)
    ex = make_executor("single", ctx)
    for n in (plant, act, probe):
        ex.add_node(n)
    try:
        assert plant.stack_namespace == act.stack_namespace == "/rig_a"
        assert plant.state_pub.topic_name == "/rig_a/plant/state"
        assert plant.clock_pub.topic_name == "/rig_a/clock"       # the stack's own clock
        assert plant.start_pub.topic_name == "/rig_a/stack/start"
        assert act.out_pub.topic_name == "/rig_a/actuator_1/output"
        subs = {s.topic_name for s in act.subscriptions}
        assert {"/rig_a/controller/command", "/rig_a/faults/plan", "/rig_a/stack/start"} <= subs
        pubs = {p.topic_name for n in (plant, act) for p in n.publishers}
        assert all(t.startswith("/rig_a/") or t in ("/rosout", "/parameter_events")
                   for t in pubs), pubs
        assert _wait(lambda: "plant" in got["/rig_a/diagnostics"],
                     spin=lambda: ex.spin_once(timeout_sec=0.05))
        assert got["/diagnostics"] == []
        services = dict(probe.get_service_names_and_types_by_node("plant", "/rig_a"))
        assert "/rig_a/plant/set_parameters" in services
        # a topic added to the table later follows the namespace with no code of its own
        monkeypatch.setattr(T, "TOPIC_ADDED_LATER", "/controller/added_later", raising=False)
        pub = plant.create_publisher(JointState, T.TOPIC_ADDED_LATER, 10)
        assert pub.topic_name == "/rig_a/controller/added_later"
        assert plant.create_publisher(JointState, "~/private", 10).topic_name == \
            "/rig_a/plant/private"
    finally:
        release_executor(ex)    # before the nodes go (base.release_executor)
        for n in (plant, act, probe):
            n.destroy_node()


def test_live_view_in_a_namespace_serves_that_stacks_topics_only(ctx):
    pytest.importorskip("foxglove")
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState

    from hyst_adaptive.stack.foxglove_bridge_node import FoxgloveBridgeNode
    import rclpy
    probe = rclpy.create_node("probe", context=ctx, start_parameter_services=False)
    for topic in ("/rig_a/plant/state", "/rig_b/plant/state", "/plant/state"):
        probe.create_publisher(JointState, topic, 10)
    bridge = FoxgloveBridgeNode(context=ctx, cli_args=["--ros-args", "-r", "__ns:=/rig_a"],
                                parameter_overrides=[Parameter("port", value=0)])
    try:
        assert bridge.get_namespace() == "/rig_a"
        assert _wait(lambda: bridge._discover() or "/rig_a/plant/state" in bridge.channels)
        assert all(t.startswith("/rig_a/") for t in bridge.channels), sorted(bridge.channels)
    finally:
        bridge.close()
        bridge.destroy_node()
        probe.destroy_node()


# ----------------------------------------------------------------------------- two stacks
#: two fault plans, so that a stack that heard the other one would differ from its simulate
PLANS = {"rig_a": [{"actuator": 2, "time": 0.1, "stuck": 4.5}],
         "rig_b": [{"actuator": 1, "time": 0.15, "rho": 0.4}]}


def _assert_equals_simulate(path, sc, ns):
    ref = simulate(sc)
    rec = R.read_recording(path)
    assert rec.namespace == ns and rec.metadata[R.NAMESPACE_KEY] == ns
    raw_topics = R.read_raw_messages(path).types
    assert raw_topics and all(t.startswith(ns + "/") for t in raw_topics), sorted(raw_topics)
    np.testing.assert_array_equal(rec[R.TOPIC_TRACKING_ERROR].values, ref.z)
    np.testing.assert_array_equal(rec[R.TOPIC_STATE].values, ref.x)
    np.testing.assert_array_equal(rec[R.TOPIC_COMMAND].values, ref.uc)
    np.testing.assert_array_equal(rec[R.TOPIC_ESTIMATES].values, ref.estimates)
    for i in range(sc.m):
        np.testing.assert_array_equal(rec[R.actuator_topic(i + 1)].values[:, 0], ref.u[:, i])
    assert [(e["step"], e["actuator"], e["kind"]) for e in rec.events] == \
        [(e["step"], e["actuator"], e["kind"]) for e in ref.events]
    assert rec.end["complete"] == "true"
    return rec


@pytest.mark.timeout(240)
def test_two_composed_lockstep_stacks_on_one_domain(ctx, tmp_path):
    """Both stacks' nodes in this process on one executor and one domain, in /rig_a and
    /rig_b; each recording equals simulate of its own fault plan."""
    from hyst_adaptive.stack.base import make_executor, release_executor
    from hyst_adaptive.stack.launcher import build_composed
    scenarios = {ns: load_scenario(CONFIG).replace(duration=0.3, faults=plan)
                 for ns, plan in PLANS.items()}
    stacks = {}
    for ns, sc in scenarios.items():
        common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
                  "dt": sc.simulation.dt, "duration": sc.simulation.duration,
                  "startup_timeout": 60.0}
        stacks[ns] = build_composed(sc, CONFIG, tmp_path / f"{ns}.mcap", common, {}, ctx,
                                    namespace=ns)
    nodes = stacks["rig_a"] + stacks["rig_b"]
    recorders = [stacks["rig_a"][-1], stacks["rig_b"][-1]]
    ex = make_executor("events", ctx)
    for n in nodes:
        ex.add_node(n)
    try:
        end = time.monotonic() + 180
        while not all(r.done.done() for r in recorders) and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        assert all(r.complete for r in recorders), [f"{n.get_fully_qualified_name()}: "
                                                    f"{n.state} {n.detail}" for n in nodes]
    finally:
        for n in nodes:
            n.close()
        release_executor(ex)    # before the nodes go (base.release_executor)
        for n in nodes:
            n.destroy_node()
    for ns, sc in scenarios.items():
        _assert_equals_simulate(tmp_path / f"{ns}.mcap", sc, "/" + ns)


@pytest.mark.timeout(120)
def test_a_realtime_stack_in_a_namespace(ctx, tmp_path):
    """Realtime composed in /rig_rt: its realtime-only paths (/plant/inputs, the injector's
    reading of /diagnostics, the recorder's run record) follow the namespace too."""
    from hyst_adaptive.analysis.deadlines import deadline_report
    from hyst_adaptive.stack.launcher import build_composed
    from stack_support import spin_composed, tolerant_realtime_config
    cfg = tolerant_realtime_config(tmp_path)
    sc = load_scenario(cfg).replace(duration=0.6, dt=0.005)
    out = tmp_path / "rt.mcap"
    common = {"scenario": str(cfg), "mode": "realtime", "executor": "events",
              "dt": 0.005, "duration": 0.6, "startup_timeout": 20.0, "stamps": "ros"}
    assert spin_composed(ctx, build_composed(sc, cfg, out, common, {}, ctx, "rig_rt"),
                         timeout=60.0)
    rec = R.read_recording(out)
    assert rec.namespace == "/rig_rt" and rec.end["complete"] == "true"
    assert all(t.startswith("/rig_rt/") for t in R.read_raw_messages(out).types)
    assert rec[R.TOPIC_PLANT_INPUTS].count > 0 and rec[R.TOPIC_STATE].count > 0
    assert R.RUN_METADATA_NAME in rec.other_metadata
    assert deadline_report(rec)["available"]


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.timeout(420)
def test_two_launched_stacks_on_one_domain_and_injection_into_one(tmp_path):
    """``launch --namespace rig_a`` and ``--namespace rig_b`` at once on one domain (6
    processes each, lockstep, paced at real time so that the run lasts), ``faults`` and
    ``inject --namespace rig_b`` reach rig_b's injector only; each recording equals simulate
    of its own plan (rig_b's with the injected fault)."""
    dom = fresh_domain()
    env = dict(env_for(dom), PYTHONPATH=str(ROOT))
    duration, injected = 1.5, {"actuator": 2, "time": 1.0, "rho": 0.6}
    configs, procs, outs = {}, {}, {}
    for ns, plan in PLANS.items():
        d = load_scenario(CONFIG).replace(duration=duration, faults=plan).to_dict()
        configs[ns] = tmp_path / f"{ns}.yaml"
        configs[ns].write_text(yaml.safe_dump(d))
        outs[ns] = tmp_path / f"{ns}.mcap"
    report: dict = {}

    def cli(key, *args):
        p = subprocess.run([*CLI, *args, "--domain-id", str(dom), "--timeout", "120"],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=200)
        report[key] = (p.returncode, p.stdout, p.stderr)
    try:
        for ns in PLANS:
            procs[ns] = subprocess.Popen(
                [*CLI, "launch", str(configs[ns]), "--namespace", ns, "--out", str(outs[ns]),
                 "--domain-id", str(dom), "--real-time-factor", "1", "--startup-timeout",
                 "150", "--timeout", "300", "--log-dir", str(tmp_path / f"logs_{ns}")],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        # while the stacks start: the injectors answer as soon as they are up (before the
        # run starts, so the request for t = 1 s is ahead of rig_b's release horizon)
        calls = [threading.Thread(target=cli, args=(
                     "inject", "inject", "--namespace", "rig_b", "--actuator", "2", "--rho",
                     "0.6", "--at", "1.0")),
                 threading.Thread(target=cli, args=("faults_a", "faults", "--namespace",
                                                    "/rig_a", "--json"))]
        for t in calls:
            t.start()
        for t in calls:
            t.join(timeout=210)
        results = {ns: p.communicate(timeout=300) for ns, p in procs.items()}
    finally:
        for p in procs.values():
            _stop(p)
    rc, out, err = report["inject"]
    assert rc == 0, err
    assert out.startswith("accepted: actuator 2 partial loss, rho = 0.6"), out
    for ns, p in procs.items():
        assert p.returncode == 0, results[ns][1][-3000:]
        assert f"namespace /{ns}" in results[ns][1]
    rc, out, err = report["faults_a"]
    assert rc == 0, err
    rows = json.loads(out)["actuators"]            # rig_a's own plan, nothing of rig_b's
    assert [(r["state"], r["source"]) for r in rows] == [("normal", None),
                                                         ("stuck", "schedule")], rows
    sc_a = load_scenario(configs["rig_a"])
    sc_b = load_scenario(configs["rig_b"]).replace(faults=PLANS["rig_b"] + [injected])
    _assert_equals_simulate(outs["rig_a"], sc_a, "/rig_a")
    rec_b = _assert_equals_simulate(outs["rig_b"], sc_b, "/rig_b")
    assert [e["source"] for e in rec_b.events] == ["schedule", "service"]
