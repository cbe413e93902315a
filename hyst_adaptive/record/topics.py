"""Topic names, message types, signal names and QoS of the recording format (version 2).

One message per topic per control period, stamped with the sample time t_k. Vector topics are
``sensor_msgs/msg/JointState`` with the values in ``position`` under fixed names; ``velocity``
and ``effort`` are empty (docs/recording.md has the table).

The QoS of each topic is plain data here (``Qos``), so that the node stack builds its rclpy
profiles from it and a recording can say what the publishers offered.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from hyst_adaptive.core.links import link_receiver_role

__all__ = [
    "FORMAT_VERSION", "READABLE_FORMAT_VERSIONS", "METADATA_NAME", "END_METADATA_NAME", "RUN_METADATA_NAME",
    "TOPIC_CLOCK", "TOPIC_REFERENCE", "TOPIC_STATE", "TOPIC_TRACKING_ERROR", "TOPIC_COMMAND",
    "TOPIC_ESTIMATES", "TOPIC_ADAPTATION", "adaptation_names", "TOPIC_PLANT_INPUTS", "plant_input_names", "TOPIC_FAULT_EVENTS", "TOPIC_LINK_EVENTS", "TOPIC_PLAN", "TOPIC_START",
    "TOPIC_DIAGNOSTICS", "EVENT_TOPICS", "JOINT_STATE", "CLOCK", "DIAGNOSTIC_ARRAY",
    "actuator_topic", "actuator_namespace", "is_actuator_topic", "link_topic", "signal_names", "required_topics", "Qos", "STEP_QOS", "LOCKSTEP_QOS",
    "LATEST_QOS", "LATCHED_QOS", "EVENTS_QOS", "DIAG_QOS", "step_qos", "topic_qos",
    "NAMESPACE_KEY", "stack_topics", "is_stack_topic", "normalize_namespace", "in_namespace",
    "strip_namespace", "find_namespace",
]

#: 2 (issue 11): /controller/estimates at t_k holds the estimates the law used at t_k, before
#: that sample's update; 1 held them after it, i.e. theta_hat(t_k+1) (read by shifting them
#: back one sample: analysis/run.py)
FORMAT_VERSION = "2"
#: versions this code reads
READABLE_FORMAT_VERSIONS = ("1", "2")
#: MCAP metadata record with the resolved scenario (JSON) and the run's settings
METADATA_NAME = "hyst_adaptive"
#: MCAP metadata record written on a clean finish (a file without it was cut off)
END_METADATA_NAME = "hyst_adaptive.end"
#: MCAP metadata record written when a realtime run starts: ``epoch_ns`` (wall time of t = 0)
#: and ``stamps`` (ros: stamps are wall-clock ROS time; run: seconds since t = 0)
RUN_METADATA_NAME = "hyst_adaptive.run"
#: key of the ``hyst_adaptive`` metadata record: the ROS namespace of the recorded stack ("/"
#: for none); the channels carry the full names under it (``/rig1/plant/state``)
NAMESPACE_KEY = "namespace"

TOPIC_CLOCK = "/clock"
TOPIC_REFERENCE = "/reference"
TOPIC_STATE = "/plant/state"
TOPIC_TRACKING_ERROR = "/controller/tracking_error"
TOPIC_COMMAND = "/controller/command"
TOPIC_ESTIMATES = "/controller/estimates"
#: per sample, the update laws' activity at t_k (core.controller ACTIVITY_NAMES: each law
#: frozen / projected / leaking, the input stale) as 0.0 / 1.0; files before it lack the topic
TOPIC_ADAPTATION = "/controller/adaptation"
#: realtime: at each plant tick, for each actuator the sample time of the output in force and
#: when it reached the plant (run time [s]): every sample's loop delay, exactly
TOPIC_PLANT_INPUTS = "/plant/inputs"
#: fault events: one status per failure (or test-rig repair) taking effect
TOPIC_FAULT_EVENTS = "/faults/events"
#: link fault start/end (injector) and receiver state changes (fresh / held / safe)
TOPIC_LINK_EVENTS = "/links/events"
#: the injector's cumulative fault plan (every accepted fault + the lockstep release horizon)
TOPIC_PLAN = "/faults/plan"
#: the run start: rosgraph_msgs/Clock whose value is the wall (system) time of t = 0
TOPIC_START = "/stack/start"
TOPIC_DIAGNOSTICS = "/diagnostics"
#: topics whose messages are events, not samples of the loop
EVENT_TOPICS = frozenset({TOPIC_FAULT_EVENTS, TOPIC_DIAGNOSTICS, TOPIC_PLAN, TOPIC_START,
                          TOPIC_LINK_EVENTS})

JOINT_STATE = "sensor_msgs/msg/JointState"
CLOCK = "rosgraph_msgs/msg/Clock"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"


_ACTUATOR, _OUTPUT = "/actuator_", "/output"


def actuator_namespace(i: int) -> str:
    """/actuator_<i>, i from 1: actuator i's node namespace (under the stack's), and so the
    prefix of its output topic."""
    return f"{_ACTUATOR}{i}"


def actuator_topic(i: int) -> str:
    """/actuator_<i>/output, i from 1."""
    return actuator_namespace(i) + _OUTPUT


def link_topic(link: str) -> str:
    """The topic a link of core/links.py carries: the state to the controller, the command to
    each actuator (the link names are the core's, the topic names this table's)."""
    return TOPIC_STATE if link_receiver_role(link) == "controller" else TOPIC_COMMAND


def stack_topics() -> frozenset:
    """Every fixed topic name of the table above (each ``TOPIC_*`` of this module, so that a
    topic added here is known to the namespace handling at once); actuator outputs are
    ``is_stack_topic``'s pattern."""
    return frozenset(v for k, v in globals().items()
                     if k.startswith("TOPIC_") and isinstance(v, str))


_ACTUATOR_RE = re.compile(f"^{_ACTUATOR}[1-9][0-9]*{_OUTPUT}$")


def is_actuator_topic(topic: str) -> bool:
    """``topic`` is an actuator's output (un-namespaced: ``/actuator_2/output``)."""
    return bool(_ACTUATOR_RE.match(topic))


def is_stack_topic(topic: str) -> bool:
    """``topic`` is a name of the table (un-namespaced: ``/plant/state``,
    ``/actuator_2/output``)."""
    return topic in stack_topics() or is_actuator_topic(topic)


# ----------------------------------------------------------------------------- namespaces
#: a namespace token (rmw's rule: letters, digits and underscores, not starting with a digit)
_TOKEN_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: rmw's limit on a namespace (RMW_NAMESPACE_MAX_LENGTH less room for a node name)
_NAMESPACE_MAX = 255 - 1


def normalize_namespace(ns: str | None, what: str = "namespace") -> str:
    """The absolute form of a ROS namespace: None, "" and "/" are the root "/"; ``rig1`` is
    ``/rig1`` (as ``-r __ns:=`` and ``ros2 launch`` take it). Raises ValueError naming ``what``
    and the value for a name ROS refuses (rmw's rules: tokens of letters, digits and
    underscores not starting with a digit, no empty token such as ``rig//x``, no trailing
    "/")."""
    if ns is None or ns in ("", "/"):
        return "/"
    if not isinstance(ns, str):
        raise ValueError(f"{what}: must be a string, got {ns!r}")
    full = ns if ns.startswith("/") else "/" + ns
    if len(full) > _NAMESPACE_MAX:
        raise ValueError(f"{what} {ns!r}: longer than {_NAMESPACE_MAX} characters")
    if full.endswith("/"):
        raise ValueError(f"{what} {ns!r}: must not end with '/'")
    for token in full[1:].split("/"):
        if not token:
            raise ValueError(f"{what} {ns!r}: empty token (repeated '/')")
        if not _TOKEN_RE.match(token):
            why = ("starts with a digit" if token[0].isdigit() else
                   "has characters other than letters, digits and '_'")
            raise ValueError(f"{what} {ns!r}: token {token!r} {why}")
    return full


def in_namespace(ns: str, topic: str) -> str:
    """The full name of the table's ``topic`` in the stack namespace ``ns`` (absolute, e.g.
    "/rig1"): ``in_namespace("/rig1", "/plant/state") == "/rig1/plant/state"``."""
    return topic if ns in ("", "/") else ns.rstrip("/") + topic


def strip_namespace(ns: str, topic: str) -> str:
    """The table name of ``topic`` recorded in namespace ``ns``; a topic outside ``ns`` is
    returned unchanged."""
    if ns in ("", "/"):
        return topic
    prefix = ns.rstrip("/")
    return topic[len(prefix):] if topic.startswith(prefix + "/") else topic


def find_namespace(topics) -> str:
    """The namespace of a stack from the names it published (a recording without the metadata
    key): the prefix under which most of ``topics`` are names of the table; "/" when they are
    the table's own names (or none is)."""
    votes: dict[str, int] = {}
    for topic in topics:
        if is_stack_topic(topic):
            votes["/"] = votes.get("/", 0) + 1
        for i in range(1, len(topic)):
            if topic[i] == "/" and is_stack_topic(topic[i:]):
                votes[topic[:i]] = votes.get(topic[:i], 0) + 1
    if not votes:
        return "/"
    # ties go to the shorter prefix (the root first): a name of the table is never taken apart
    return max(sorted(votes, key=len), key=lambda ns: votes[ns])


def signal_names(n: int, m: int, p: int) -> dict[str, list[str]]:
    """The JointState names of each vector topic for a plant of order n, m actuators, p params."""
    names = {
        TOPIC_REFERENCE: ["y_r"] + [f"y_r_d{k}" for k in range(1, n + 1)],
        TOPIC_STATE: [f"x{i}" for i in range(1, n + 1)],
        TOPIC_TRACKING_ERROR: [f"z{i}" for i in range(1, n + 1)],
        TOPIC_COMMAND: [f"uc{i}" for i in range(1, m + 1)],
        TOPIC_ESTIMATES: ([f"theta_hat_{j}" for j in range(1, p + 1)] + ["kappa_hat_1"]
                          + [f"kappa_hat_2_{i}" for i in range(1, m + 1)] + ["D_hat", "b_hat"]),
    }
    for i in range(1, m + 1):
        names[actuator_topic(i)] = ["u", "v"]
    return names


def adaptation_names() -> list[str]:
    """The names of /controller/adaptation (the controller's activity flags, in order)."""
    from hyst_adaptive.core.controller import ACTIVITY_NAMES
    return list(ACTIVITY_NAMES)


def plant_input_names(m: int) -> list[str]:
    """The names of /plant/inputs: sample_i (the state sample actuator i's output in force
    answers) and arrival_i (when it reached the plant), run time [s], i = 1..m."""
    return [f"{what}_{i}" for i in range(1, m + 1) for what in ("sample", "arrival")]


def required_topics(m: int) -> list[str]:
    """The topics the control analysis needs for m actuators."""
    return ([TOPIC_TRACKING_ERROR, TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE]
            + [actuator_topic(i) for i in range(1, m + 1)])


# ----------------------------------------------------------------------------- QoS
@dataclass(frozen=True)
class Qos:
    """A QoS profile as data: reliability, durability, history and depth (rosbag2's words)."""

    reliability: str = "reliable"        # reliable | best_effort
    durability: str = "volatile"         # volatile | transient_local
    history: str = "keep_last"           # keep_last | keep_all
    depth: int = 10


#: Step-by-step data: reliable and deep, so neither the lockstep chain nor the recorder loses
#: a message (depth 10 dropped messages at 1 kHz on this machine; 1000 dropped none).
STEP_QOS = Qos(depth=1000)
#: Lockstep: keep everything. The recorder is not part of the lockstep chain, so the chain can
#: run ahead of it; with keep_last(1000) a starved recorder lost a block of samples here.
#: keep_all on writer and reader makes a lagging recorder throttle the chain instead.
LOCKSTEP_QOS = Qos(history="keep_all", depth=1000)
#: Real-time consumers want only the newest sample: best effort, depth 1 (the sensor-data
#: pattern). A reliable depth-1 reader stalled here for >1 s under CPU starvation (Fast DDS
#: repairing old samples) while the recorder kept receiving; best effort never waits.
LATEST_QOS = Qos(reliability="best_effort", depth=1)
#: State that late joiners must see (fault plan, run start).
LATCHED_QOS = Qos(durability="transient_local", depth=1)
#: Accepted fault and link events: latched too, so a late `ros2 topic echo` still sees them.
EVENTS_QOS = Qos(durability="transient_local", depth=100)
DIAG_QOS = Qos(depth=100)


def step_qos(lockstep: bool) -> Qos:
    """Per-sample topics: keep_all in lockstep, deep keep_last (never blocking) in realtime."""
    return LOCKSTEP_QOS if lockstep else STEP_QOS


def topic_qos(topic: str, mode: str) -> Qos:
    """What the stack's publisher of ``topic`` offers in ``mode`` (lockstep, realtime; a
    ``simulate`` recording counts as lockstep): written into every recording's channel
    (record/qos.py) so that ROS tools replay it with the same latching and reliability."""
    if topic in (TOPIC_FAULT_EVENTS, TOPIC_LINK_EVENTS):
        return EVENTS_QOS
    if topic in (TOPIC_PLAN, TOPIC_START):
        return LATCHED_QOS
    if topic == TOPIC_DIAGNOSTICS:
        return DIAG_QOS
    return step_qos(mode != "realtime")
