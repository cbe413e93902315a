"""Conversions between rclpy messages and plain lists, stamps, QoS profiles, topic names.

The recording format (``hyst_adaptive.recording``) fixes topics, types and names; this module
only builds and reads the rclpy objects for it.
"""
from __future__ import annotations

import struct

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from .. import recording as rec

__all__ = [
    "STEP_QOS", "LOCKSTEP_QOS", "step_qos", "LATEST_QOS", "LATCHED_QOS", "EVENTS_QOS",
    "DIAG_QOS", "TOPIC_PLAN", "TOPIC_START", "TOPIC_DIAGNOSTICS", "VectorMsg", "decode_vector",
    "stamp_ns", "set_time", "cdr_stamp_ns",
    "status", "values_of", "fault_event_msg", "plan_msg", "parse_plan",
]

#: Step-by-step data: reliable and deep, so neither the lockstep chain nor the recorder loses
#: a message (depth 10 dropped messages at 1 kHz on this machine; 1000 dropped none).
STEP_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: Lockstep: keep everything. The recorder is not part of the lockstep chain, so the chain can
#: run ahead of it; with KEEP_LAST(1000) a starved recorder lost a block of samples here.
#: KEEP_ALL on writer and reader makes a lagging recorder throttle the chain instead.
LOCKSTEP_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_ALL)


def step_qos(lockstep: bool) -> QoSProfile:
    """Per-sample topics: KEEP_ALL in lockstep, deep KEEP_LAST (never blocking) in realtime."""
    return LOCKSTEP_QOS if lockstep else STEP_QOS


#: Real-time consumers want only the newest sample: best effort, depth 1 (the sensor-data
#: pattern). A reliable depth-1 reader stalled here for >1 s under CPU starvation (Fast DDS
#: repairing old samples) while the recorder kept receiving; best effort never waits.
LATEST_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: State that late joiners must see (fault plan, run start).
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         history=HistoryPolicy.KEEP_LAST)
#: Accepted fault events: latched too, so a late `ros2 topic echo` still sees them.
EVENTS_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL,
                        history=HistoryPolicy.KEEP_LAST)
DIAG_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

#: The injector's cumulative fault plan (every accepted fault + the lockstep release horizon).
TOPIC_PLAN = "/faults/plan"
#: The run start: rosgraph_msgs/Clock whose value is the wall (system) time of t = 0.
TOPIC_START = "/stack/start"
TOPIC_DIAGNOSTICS = "/diagnostics"

_NS = 1_000_000_000


def set_time(t: Time, ns: int) -> None:
    t.sec = ns // _NS
    t.nanosec = ns % _NS


def stamp_ns(msg) -> int:
    st = msg.header.stamp
    return st.sec * _NS + st.nanosec


_STAMP = struct.Struct("<iI")
_STAMP_BE = struct.Struct(">iI")


def cdr_stamp_ns(data: bytes) -> int:
    """The leading builtin_interfaces/Time of a CDR message (Header.stamp or Clock.clock).

    Every message of the recording format starts with it, after the 4-byte encapsulation
    header, so the recorder can stamp raw messages without deserializing them.
    """
    sec, nsec = (_STAMP if data[1] & 1 else _STAMP_BE).unpack_from(data, 4)
    return sec * _NS + nsec


class VectorMsg:
    """Serialized JointStates with a fixed list of names, values in ``position``.

    ``fill`` returns CDR bytes (the core's ``JointStateEncoder``: a template and two
    ``struct.pack_into``), which ``Publisher.publish`` sends as they are: no Python message
    object is built or serialized per sample.
    """

    __slots__ = ("names", "_enc")

    def __init__(self, names):
        self.names = list(names)
        self._enc = rec.JointStateEncoder(self.names)

    def fill(self, ns: int, values) -> bytes:
        return self._enc.encode(ns, values)


_U32 = struct.Struct("<I")


def _al(o: int, a: int) -> int:
    """Align absolute offset o to a, relative to the CDR body (after the 4-byte header)."""
    return 4 + ((o - 4 + a - 1) // a) * a


def decode_vector(data: bytes) -> tuple[int, tuple]:
    """(stamp ns, position values) of a little-endian CDR JointState (subscriptions raw=True)."""
    if not data[1] & 1:
        msg = deserialize_message(data, JointState)
        return stamp_ns(msg), tuple(msg.position)
    u32 = _U32.unpack_from
    sec, nsec = _STAMP.unpack_from(data, 4)
    o = 12 + 4 + u32(data, 12)[0]                 # header.frame_id
    o = _al(o, 4)
    count = u32(data, o)[0]
    o += 4
    for _ in range(count):                        # name[]
        o = _al(o, 4)
        o += 4 + u32(data, o)[0]
    o = _al(o, 4)
    n = u32(data, o)[0]
    o += 4
    if n:
        o = _al(o, 8)
    return sec * _NS + nsec, struct.unpack_from(f"<{n}d", data, o)


def status(name: str, hardware_id: str, level: int, message: str, values: dict) -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = bytes([level])   # diagnostic_msgs level is a byte in rclpy
    st.name = name
    st.hardware_id = hardware_id
    st.message = message
    st.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    return st


def level_of(st: DiagnosticStatus) -> int:
    lv = st.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


def values_of(st: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in st.values}


def fault_event_msg(ns: int, ev: dict) -> DiagnosticArray:
    """The /faults/events message of the recording format, built by the core's own layout."""
    ts = rec.typestore()
    data = ts.serialize_cdr(rec.fault_event_message(ns, ev), rec.DIAGNOSTIC_ARRAY).tobytes()
    return deserialize_message(data, DiagnosticArray)


# ----------------------------------------------------------------------------- fault plan
_FAULT_KEYS = ("actuator", "kind", "rho", "u_stuck", "source", "requested_time", "time", "step",
               "repaired_step", "repaired_time")


def plan_msg(ns: int, horizon: int, generation: int, entries: list) -> DiagnosticArray:
    """Cumulative plan: status[0] carries the horizon, then one status per accepted fault.

    Each message holds everything, so a latched depth-1 topic is enough and a late joiner is
    never missing a fault; one writer and reliable delivery keep plans in order.
    """
    arr = DiagnosticArray()
    set_time(arr.header.stamp, ns)
    head = status("fault_injector/plan", "fault_injector", 0, "plan",
                  {"horizon_step": horizon, "generation": generation})
    arr.status = [head] + [
        status(f"actuator_{e['actuator']}", f"actuator_{e['actuator']}", 0, e["kind"],
               {k: (repr(float(e[k])) if isinstance(e[k], float) else e[k])
                for k in _FAULT_KEYS if e.get(k) is not None})
        for e in entries]
    return arr


def parse_plan(msg: DiagnosticArray) -> tuple[int, int, list]:
    head = values_of(msg.status[0])
    entries = []
    for st in msg.status[1:]:
        v = values_of(st)
        e = {"actuator": int(v["actuator"]), "kind": v["kind"], "rho": float(v["rho"]),
             "u_stuck": float(v["u_stuck"]), "source": v["source"],
             "requested_time": float(v["requested_time"]), "time": float(v["time"]),
             "step": int(v["step"]),
             "repaired_step": int(v["repaired_step"]) if "repaired_step" in v else None,
             "repaired_time": float(v["repaired_time"]) if "repaired_time" in v else None}
        entries.append(e)
    return int(head["horizon_step"]), int(head["generation"]), entries
