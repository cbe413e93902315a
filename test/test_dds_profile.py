"""The stack's Fast DDS profile (hyst_adaptive/stack/dds.py): named for every process of ours
unless the user named one, installed with the package, and what it sets."""
from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from hyst_adaptive.stack import dds
from stack_support import ctx  # noqa: F401  (ctx: fixture)

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_the_profile_sets_a_100_ms_heartbeat_for_every_writer():
    root = ET.parse(dds.PROFILE).getroot()
    writers = root.findall("f:data_writer", NS)
    assert len(writers) == 1 and writers[0].get("is_default_profile") == "true"
    hb = writers[0].find("f:times/f:heartbeatPeriod", NS)
    period = int(hb.find("f:sec", NS).text) + int(hb.find("f:nanosec", NS).text) * 1e-9
    assert period == pytest.approx(0.1, abs=1e-12)


@pytest.mark.parametrize("given", [{}, {"FASTRTPS_DEFAULT_PROFILES_FILE": "/mine.xml"},
                                   {"FASTDDS_DEFAULT_PROFILES_FILE": "/mine3.xml"}])
def test_a_profile_the_user_named_is_left_alone(given):
    env = dict(given)
    used = dds.use_profile(env)
    if given:
        assert env == given and used == next(iter(given.values()))
    else:
        assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": str(dds.PROFILE)} == \
            {"FASTRTPS_DEFAULT_PROFILES_FILE": used}


def test_importing_the_stack_names_the_profile_before_rclpy():
    """A node started by hand (``ros2 run``) imports the stack before its first rclpy.init."""
    env = {k: v for k, v in os.environ.items() if k not in dds.PROFILE_VARIABLES}
    out = subprocess.run(
        [sys.executable, "-c", "import os, hyst_adaptive.stack.plant_node; "
                               "print(os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'])"],
        env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(dds.PROFILE)


@pytest.mark.timeout(180)
def test_a_leaving_node_waits_for_its_readers_to_acknowledge(ctx):
    """``flush_publishers``: a reader that cannot acknowledge (its process stopped) makes the
    topic late after FLUSH_TIMEOUT; once it runs again, everything is acknowledged."""
    import signal
    import time
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header
    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.base import flush_publishers
    from rclpy.parameter import Parameter
    from stack_support import CONFIG
    sc = load_scenario(CONFIG).replace(duration=3.0)
    node = ActuatorNode(index=1, scenario=sc, context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in {"scenario": str(CONFIG), "mode": "realtime",
                                            "duration": 3.0, "index": 1}.items()])
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(Header, "/flush_probe", qos)   # absolute: the node has a namespace
    reader = subprocess.Popen([sys.executable, "-c", (
        "import rclpy, time\n"
        "from rclpy.qos import QoSProfile, ReliabilityPolicy\n"
        "from std_msgs.msg import Header\n"
        "rclpy.init(); n = rclpy.create_node('flush_reader')\n"
        "n.create_subscription(Header, '/flush_probe', lambda m: None,"
        " QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))\n"
        "print('ready', flush=True)\n"
        "rclpy.spin(n)\n")], env=dict(os.environ), stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() < 1:              # discovery, however slow
            assert time.monotonic() < deadline, "the reader was never matched"
            time.sleep(0.02)
        reader.send_signal(signal.SIGSTOP)
        for _ in range(10):
            pub.publish(Header())
        assert "/flush_probe" in flush_publishers(node)      # nobody can acknowledge
        reader.send_signal(signal.SIGCONT)
        # returns once acknowledged
        assert "/flush_probe" not in flush_publishers(node, timeout=60.0)
    finally:
        reader.send_signal(signal.SIGCONT)
        reader.kill()
        reader.wait()
        node.destroy_node()
