"""replay republishes the recorded messages (right counts, stamps, values) with /clock.

The subscriber runs in this process on a private rclpy Context; the DDS domain is derived from
a free id (1..100, see stack_support.fresh_domain) and discovery is kept on this host, so
parallel sessions do not cross-talk.
"""
import os
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from hyst_adaptive.record import read_recording  # noqa: E402
from hyst_adaptive.analysis.synth import short_scenario, simulate_to  # noqa: E402
from hyst_adaptive.cli import main  # noqa: E402
from hyst_adaptive.record import RecordingError  # noqa: E402
from hyst_adaptive.stack.base import release_executor  # noqa: E402
from hyst_adaptive.stack.replay import CLOCK_QOS, DATA_QOS, EVENTS_QOS, message_class, replay  # noqa

from stack_support import fresh_domain  # noqa: E402



@pytest.fixture(scope="module", autouse=True)
def ros_domain():
    """This module's own DDS domain, kept on this host; restored afterwards (rcl reads the
    environment when a Context is initialised)."""
    keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")
    old = {k: os.environ.get(k) for k in keys}
    domain = fresh_domain()        # 1..100, not used by any other test process on this machine
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield domain
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "small.mcap"
    simulate_to(path, short_scenario(duration=0.3, dt=0.001,
                                     faults=[{"actuator": 2, "time": 0.1, "stuck": 4.5}]))
    return path


class Listener:
    """Subscribes to every topic of a recording on its own context, spinning in a thread."""

    def __init__(self, types):
        assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 100
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("replay_listener", context=self.ctx)
        self.got = {t: [] for t in types}
        self.lock = threading.Lock()
        for topic, dt in types.items():
            qos = EVENTS_QOS if topic == "/faults/events" else (
                CLOCK_QOS if topic == "/clock" else DATA_QOS)
            self.node.create_subscription(message_class(dt), topic, self._cb(topic), qos)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._spin, daemon=True)
        self.th.start()

    def _cb(self, topic):
        def f(msg):
            with self.lock:
                self.got[topic].append(msg)
        return f

    def _spin(self):
        while not self.stop.is_set():
            self.ex.spin_once(timeout_sec=0.02)

    def wait_for(self, counts, timeout=30.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if all(len(self.got[t]) >= n for t, n in counts.items()):
                    return True
            time.sleep(0.02)
        return False

    def close(self):
        self.stop.set()
        self.th.join(timeout=5)
        release_executor(self.ex)
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture
def listener_factory():
    made = []

    def make(types):
        lis = Listener(types)
        made.append(lis)
        return lis
    yield make
    for lis in made:
        lis.close()


def _stamp(msg):
    st = msg.clock if hasattr(msg, "clock") else msg.header.stamp
    return st.sec * 1_000_000_000 + st.nanosec


def test_replay_counts_stamps_and_values(bag, listener_factory):
    rec = read_recording(bag)
    types = {t: tc.datatype for t, tc in rec.topics.items()}
    lis = listener_factory(types)
    rate = 2.0
    st = replay(bag, rate=rate, wait_subscribers=1, wait_timeout=30.0)
    expected = {t: tc.count for t, tc in rec.topics.items()}
    assert st["counts"] == expected and st["loops"] == 1
    span = (rec["/clock"].log_ns[-1] - rec["/clock"].log_ns[0]) * 1e-9
    assert st["wall_s"] >= 0.9 * span / rate             # paced, not dumped
    assert lis.wait_for(expected), {t: len(v) for t, v in lis.got.items()}
    for topic, tc in rec.topics.items():
        msgs = lis.got[topic]
        assert len(msgs) == tc.count, topic
        np.testing.assert_array_equal([_stamp(m) for m in msgs], tc.stamp_ns)
        if tc.values is not None:
            np.testing.assert_array_equal(np.array([list(m.position) for m in msgs]),
                                          tc.values)
            assert list(msgs[0].name) == tc.names
    ev = lis.got["/faults/events"][0]
    kv = {v.key: v.value for v in ev.status[0].values}
    assert kv["kind"] == "stuck" and kv["actuator"] == "2" and _stamp(ev) == 100_000_000


def test_replay_topic_subset_with_synthesized_clock_and_loop(bag, listener_factory):
    rec = read_recording(bag)
    cmd = "/controller/command"
    lis = listener_factory({cmd: rec[cmd].datatype, "/clock": "rosgraph_msgs/msg/Clock"})
    st = replay(bag, rate=20.0, topics=[cmd], loop=True, max_loops=2, wait_subscribers=1,
                wait_timeout=30.0)
    n = rec[cmd].count
    assert st["loops"] == 2 and st["counts"] == {cmd: 2 * n, "/clock": 2 * n}
    assert lis.wait_for({cmd: 2 * n, "/clock": 2 * n})
    stamps = [_stamp(m) for m in lis.got[cmd]]
    assert stamps == list(rec[cmd].stamp_ns) * 2
    # the synthesized clock runs on the recorded (log) time line
    assert [_stamp(m) for m in lis.got["/clock"]][:n] == list(rec[cmd].log_ns)


def test_replay_cli_and_errors(bag, tmp_path, capsys):
    assert main(["replay", str(bag), "--rate", "100", "--quiet"]) == 0
    bad = tmp_path / "bad.mcap"
    bad.write_text("nope")
    assert main(["replay", str(bad), "--quiet"]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    with pytest.raises(RecordingError, match="no topic"):
        replay(bag, topics=["/nonexistent"])


@pytest.fixture(scope="module")
def ns_bag(tmp_path_factory):
    """A recording of a stack in namespace /rig1 (full names + the metadata key)."""
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.record import write_simulation
    path = tmp_path_factory.mktemp("replay_ns") / "rig1.mcap"
    write_simulation(simulate(short_scenario(duration=0.1, dt=0.001)), path, namespace="rig1")
    return path


@pytest.mark.parametrize("namespace, prefix", [(None, "/rig1"), ("rig_c", "/rig_c"),
                                               ("/", "")],
                         ids=["as-recorded", "another", "plain"])
def test_replay_of_a_namespaced_recording(ns_bag, listener_factory, namespace, prefix):
    """Republished under the recorded names, or with the recording's namespace replaced."""
    rec = read_recording(ns_bag)
    assert rec.namespace == "/rig1"
    want = {prefix + t: tc for t, tc in rec.topics.items()}
    lis = listener_factory({t: tc.datatype for t, tc in want.items()})
    st = replay(ns_bag, rate=5.0, wait_subscribers=1, wait_timeout=30.0, namespace=namespace)
    assert st["counts"] == {t: tc.count for t, tc in want.items()}
    assert lis.wait_for({t: tc.count for t, tc in want.items()})
    state = lis.got[prefix + "/plant/state"]
    np.testing.assert_array_equal([list(m.position) for m in state], rec["/plant/state"].values)
    np.testing.assert_array_equal([_stamp(m) for m in lis.got[prefix + "/clock"]],
                                  rec["/clock"].stamp_ns)
