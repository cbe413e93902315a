"""The QoS of a recorded topic as rosbag2 stores it: MCAP channel metadata key
``offered_qos_profiles``, a YAML list of profiles in rosbag2's metadata version 9 form (Jazzy:
policies as lower-case names, durations as ``{sec, nsec}``, RMW_DURATION_INFINITE for the
unset deadline/lifespan/lease). ``ros2 bag play`` restores a topic's reliability and durability
from it (transient-local latching of /faults/events and /faults/plan); ``replay`` reads it back
(docs/recording.md, "Topics").
"""
from __future__ import annotations

import yaml

from hyst_adaptive.record.topics import Qos

__all__ = ["QOS_KEY", "offered_qos_profiles", "parse_offered_qos_profiles"]

QOS_KEY = "offered_qos_profiles"
#: RMW_DURATION_INFINITE as rosbag2 (Jazzy) writes it
INFINITE = {"sec": 9223372036, "nsec": 854775807}
# rosbag2 metadata version <= 8 wrote the rmw enum values as integers
_V8 = {"history": {1: "keep_last", 2: "keep_all"},
       "reliability": {1: "reliable", 2: "best_effort"},
       "durability": {1: "transient_local", 2: "volatile"}}
_NAMES = {"history": ("keep_last", "keep_all"), "reliability": ("reliable", "best_effort"),
          "durability": ("volatile", "transient_local")}


def offered_qos_profiles(qos: Qos) -> str:
    """The channel metadata value for one publisher offering ``qos``."""
    profile = {"history": qos.history, "depth": qos.depth, "reliability": qos.reliability,
               "durability": qos.durability, "deadline": dict(INFINITE),
               "lifespan": dict(INFINITE), "liveliness": "automatic",
               "liveliness_lease_duration": dict(INFINITE),
               "avoid_ros_namespace_conventions": False}
    return yaml.safe_dump([profile], sort_keys=False, default_flow_style=False).strip()


def parse_offered_qos_profiles(text) -> Qos | None:
    """The first profile of an ``offered_qos_profiles`` value (either rosbag2 form), or None
    when it is missing or not understood (the caller falls back to its own profile)."""
    if not text:
        return None
    try:
        items = yaml.safe_load(text)
        item = items[0]
        fields = {}
        for key in ("history", "reliability", "durability"):
            value = item[key]
            if isinstance(value, int) and not isinstance(value, bool):
                value = _V8[key][value]
            value = str(value).lower()
            if value not in _NAMES[key]:
                return None
            fields[key] = value
        depth = item.get("depth", 0)
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
            return None
        return Qos(depth=depth, **fields)
    except (yaml.YAMLError, KeyError, IndexError, TypeError, AttributeError, ValueError):
        return None
