"""The stack's Fast DDS profile (``fastdds.xml`` beside this module; docs/node_stack.md, "DDS
settings"): a reliable writer's heartbeat every 100 ms instead of Fast DDS's 3 s, so a sample a
busy reader missed is repaired before it matters.

The profile only takes effect if it is named in the environment before the process creates its
first DDS participant (its first ``rclpy.init``). ``use_profile`` does that unless the user has
named a profile of their own, which is left alone.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PROFILE", "PROFILE_VARIABLES", "use_profile"]

PROFILE = Path(__file__).with_name("fastdds.xml")
#: the variables Fast DDS reads its XML profiles from (2.x; 3.x)
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def use_profile(environ=os.environ) -> str | None:
    """Name the stack's profile in ``environ`` (default: this process's environment, which the
    nodes a launcher starts inherit) unless a profile is named there already; the profile in
    force, or None if the stack's file is missing."""
    for var in PROFILE_VARIABLES:
        if environ.get(var):
            return environ[var]
    if not PROFILE.is_file():
        return None
    environ[PROFILE_VARIABLES[0]] = str(PROFILE)
    return str(PROFILE)
