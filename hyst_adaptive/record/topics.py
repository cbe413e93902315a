"""Topic names, message types, signal names and QoS of the recording format (version 1).

One message per topic per control period, stamped with the sample time t_k. Vector topics are
``sensor_msgs/msg/JointState`` with the values in ``position`` under fixed names; ``velocity``
and ``effort`` are empty (docs/recording.md has the table).

The QoS of each topic is plain data here (``Qos``), so that the node stack builds its rclpy
profiles from it and a recording can say what the publishers offered.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "FORMAT_VERSION", "READABLE_FORMAT_VERSIONS", "METADATA_NAME", "END_METADATA_NAME", "RUN_METADATA_NAME",
    "TOPIC_CLOCK", "TOPIC_REFERENCE", "TOPIC_STATE", "TOPIC_TRACKING_ERROR", "TOPIC_COMMAND",
    "TOPIC_ESTIMATES", "TOPIC_PLANT_INPUTS", "plant_input_names", "TOPIC_FAULT_EVENTS", "TOPIC_LINK_EVENTS", "TOPIC_PLAN", "TOPIC_START",
    "TOPIC_DIAGNOSTICS", "EVENT_TOPICS", "JOINT_STATE", "CLOCK", "DIAGNOSTIC_ARRAY",
    "actuator_topic", "signal_names", "required_topics", "Qos", "STEP_QOS", "LOCKSTEP_QOS",
    "LATEST_QOS", "LATCHED_QOS", "EVENTS_QOS", "DIAG_QOS", "step_qos", "topic_qos",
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

TOPIC_CLOCK = "/clock"
TOPIC_REFERENCE = "/reference"
TOPIC_STATE = "/plant/state"
TOPIC_TRACKING_ERROR = "/controller/tracking_error"
TOPIC_COMMAND = "/controller/command"
TOPIC_ESTIMATES = "/controller/estimates"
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


def actuator_topic(i: int) -> str:
    """/actuator_<i>/output, i from 1."""
    return f"/actuator_{i}/output"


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
