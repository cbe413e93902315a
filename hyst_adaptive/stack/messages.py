"""The node stack's side of the format: rclpy QoS profiles and diagnostic messages.

Topics, QoS (as data), the CDR codec, input checks and the event/plan codecs are the recording
format's (``hyst_adaptive.record``); this module only builds and reads the rclpy objects for
them: a ``QoSProfile`` per ``record.Qos``, DiagnosticArrays from ``record.Status`` lists and back,
stamps, and the per-node count of refused inputs.
"""
from __future__ import annotations

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from hyst_adaptive import record as R
from hyst_adaptive.record.cdr import RejectedInput
from hyst_adaptive.record.events import Status

__all__ = [
    "qos", "STEP_QOS", "LOCKSTEP_QOS", "step_qos", "LATEST_QOS", "LATCHED_QOS", "EVENTS_QOS",
    "DIAG_QOS", "stamp_ns", "set_time", "RejectCounter", "declare_future_limit", "status",
    "values_of", "level_of", "diag_array", "statuses_of",
]

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
_HISTORY = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}


def qos(spec: R.Qos) -> QoSProfile:
    """The rclpy profile of a QoS of the format (record/topics.py says why each is what it is)."""
    return QoSProfile(depth=spec.depth, reliability=_RELIABILITY[spec.reliability],
                      durability=_DURABILITY[spec.durability], history=_HISTORY[spec.history])


STEP_QOS = qos(R.STEP_QOS)
LOCKSTEP_QOS = qos(R.LOCKSTEP_QOS)
LATEST_QOS = qos(R.LATEST_QOS)
LATCHED_QOS = qos(R.LATCHED_QOS)
EVENTS_QOS = qos(R.EVENTS_QOS)
DIAG_QOS = qos(R.DIAG_QOS)


def step_qos(lockstep: bool) -> QoSProfile:
    """Per-sample topics: keep_all in lockstep, deep keep_last (never blocking) in realtime."""
    return LOCKSTEP_QOS if lockstep else STEP_QOS


_NS = 1_000_000_000


def set_time(t: Time, ns: int) -> None:
    t.sec = ns // _NS
    t.nanosec = ns % _NS


def stamp_ns(msg) -> int:
    st = msg.header.stamp
    return st.sec * _NS + st.nanosec


def declare_future_limit(node) -> int:
    """Declare the ``future_limit`` parameter (seconds); returns it in nanoseconds."""
    from hyst_adaptive.stack.params import declare
    return int(round(declare(
        node, "future_limit", 0.5, "Realtime: an input stamped more than this many seconds "
        "ahead of this node's run clock is rejected (far-future stamp); older than the newest "
        "accepted one too. Lockstep: any sample other than the expected step is rejected.",
        lo=0.0, hi=3600.0) * 1e9))


class RejectCounter:
    """Per-node counts of refused inputs by topic and reason, a throttled warning for each
    refusal, and an immediate /diagnostics report the first time a (topic, reason) occurs (then
    the periodic report carries the counts: ``rejected:<topic>:<reason>``, ``rejected_total``,
    ``last_rejected``)."""

    __slots__ = ("node", "counts", "total", "last", "throttle")

    def __init__(self, node, throttle: float = 1.0):
        self.node = node
        self.counts: dict[tuple[str, str], int] = {}
        self.total = 0
        self.last = ""
        self.throttle = throttle

    def reject(self, topic: str, exc: RejectedInput) -> None:
        key = (topic, exc.reason)
        first = key not in self.counts
        self.counts[key] = self.counts.get(key, 0) + 1
        self.total += 1
        self.last = f"{topic}: {exc}"
        self.node.get_logger().warning(
            f"rejected input on {topic} ({exc}); {self.total} rejected so far",
            throttle_duration_sec=self.throttle)
        if first:
            self.node.publish_diagnostics()

    def values(self) -> dict:
        if not self.total:
            return {"rejected_total": 0}
        v = {f"rejected:{t}:{r}": n for (t, r), n in sorted(self.counts.items())}
        v["rejected_total"] = self.total
        v["last_rejected"] = self.last
        return v


# ----------------------------------------------------------------------------- diagnostics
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


def diag_array(ns: int, statuses) -> DiagnosticArray:
    """A DiagnosticArray stamped ``ns`` of ``record.Status`` tuples (events, the plan)."""
    arr = DiagnosticArray()
    set_time(arr.header.stamp, ns)
    out = []
    for s in statuses:
        st = DiagnosticStatus()
        st.level = bytes([s.level])
        st.name, st.message, st.hardware_id = s.name, s.message, s.hardware_id
        st.values = [KeyValue(key=k, value=v) for k, v in s.values]
        out.append(st)
    arr.status = out
    return arr


def statuses_of(msg: DiagnosticArray) -> list[Status]:
    """The ``record.Status`` tuples of a DiagnosticArray (inverse of ``diag_array``)."""
    return [Status(level_of(st), st.name, st.message, st.hardware_id,
                   [(kv.key, kv.value) for kv in st.values]) for st in msg.status]
