"""The stack's Fast DDS profile (hyst_adaptive/stack/dds.py): named for every process of ours
unless the user named one, installed with the package, and what it sets."""
from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from hyst_adaptive.stack import dds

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
