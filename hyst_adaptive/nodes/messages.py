"""Conversions between rclpy messages and plain lists, stamps, QoS profiles, topic names.

The recording format (``hyst_adaptive.recording``) fixes topics, types and names; this module
only builds and reads the rclpy objects for it.
"""
from __future__ import annotations

import math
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
    "stamp_ns", "set_time", "cdr_stamp_ns", "RejectedInput", "REJECT_REASONS", "InputCheck",
    "parse_joint_state", "decode_checked", "RejectCounter", "declare_future_limit",
    "status", "values_of", "fault_event_msg", "plan_msg", "parse_plan", "link_event_msg",
    "parse_plan_links",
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


# ----------------------------------------------------------------------------- input validation
#: Why an input message is refused (the ``reason`` of ``RejectedInput`` and of the counters).
REJECT_REASONS = ("malformed", "names", "length", "nonfinite", "step", "duplicate", "past",
                  "future")


class RejectedInput(ValueError):
    """An input message refused before it reaches the math core; ``reason`` is one of
    ``REJECT_REASONS``, the message text says what exactly was wrong."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _string(data, o: int, end: int, little: bool) -> tuple[str, int]:
    o = _al(o, 4)
    if o + 4 > end:
        raise RejectedInput("malformed", f"truncated at byte {o} (string length)")
    n = struct.unpack_from("<I" if little else ">I", data, o)[0]
    o += 4
    if n == 0 or o + n > end:
        raise RejectedInput("malformed", f"bad string length {n} at byte {o - 4}")
    raw = bytes(data[o:o + n])
    if raw[-1:] != b"\0":
        raise RejectedInput("malformed", f"string at byte {o} is not NUL-terminated")
    try:
        text = raw[:-1].decode("utf-8")
    except UnicodeDecodeError:
        raise RejectedInput("malformed", f"string at byte {o} is not UTF-8") from None
    return text, o + n


def parse_joint_state(data) -> tuple[int, list[str], tuple]:
    """(stamp ns, names, positions) of any CDR JointState (either endianness, any frame_id),
    checked byte by byte: anything that is not a complete JointState raises
    ``RejectedInput("malformed", ...)``. The slow, general path of ``InputCheck``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RejectedInput("malformed", f"expected CDR bytes, got {type(data).__name__}")
    end = len(data)
    if end < 12 or data[0] != 0 or data[1] not in (0, 1):
        raise RejectedInput("malformed", f"not a CDR message ({end} bytes, header "
                            f"{bytes(data[:4]).hex() or 'empty'})")
    little = bool(data[1] & 1)
    e = "<" if little else ">"
    sec, nsec = struct.unpack_from(e + "iI", data, 4)
    if nsec >= _NS:
        raise RejectedInput("malformed", f"header.stamp.nanosec = {nsec} >= 1e9")
    _frame, o = _string(data, 12, end, little)
    arrays = []
    for field in ("name", "position", "velocity", "effort"):
        o = _al(o, 4)
        if o + 4 > end:
            raise RejectedInput("malformed", f"truncated at byte {o} ({field} length)")
        count = struct.unpack_from(e + "I", data, o)[0]
        o += 4
        if field == "name":
            if count > (end - o) // 5:
                raise RejectedInput("malformed", f"name count {count} does not fit the message")
            names = []
            for _ in range(count):
                name, o = _string(data, o, end, little)
                names.append(name)
            arrays.append(names)
            continue
        if count:
            o = _al(o, 8)
        if o + 8 * count > end:
            raise RejectedInput("malformed", f"{field} count {count} does not fit the message")
        arrays.append(struct.unpack_from(f"{e}{count}d", data, o))
        o += 8 * count
    # bytes after the message are ignored: rclpy's serializer leaves up to 8 bytes of padding
    return sec * _NS + nsec, arrays[0], arrays[1]


_isfinite = math.isfinite


class InputCheck:
    """Decodes and validates one vector topic's messages: the one place the nodes check inputs.

    The expected names are fixed per topic, so the whole CDR layout of a well-formed message is
    fixed too (the core's ``JointStateEncoder`` template): the fast path compares the message's
    length and its name block (everything between the stamp and the values) with the template
    (two ``bytes`` comparisons, no copy) and unpacks the values. Anything else (another endianness
    or frame_id, an rclpy-serialized message, garbage) takes the general parser once and is then
    judged by its names. Raises ``RejectedInput`` (reason + detail), else returns (ns, values).
    """

    __slots__ = ("topic", "names", "_len", "_off", "_head", "_tail", "_fmt", "_k")

    def __init__(self, topic: str, names):
        self.topic = topic
        self.names = list(names)
        self._k = len(self.names)
        enc = rec.JointStateEncoder(self.names)
        tmpl = enc._tmpl
        self._len = len(tmpl)
        self._off = enc._off
        self._head = tmpl[12:self._off]                 # frame_id, names, position count
        self._tail = tmpl[self._off + 8 * self._k:]     # velocity and effort: empty
        self._fmt = struct.Struct(f"<{self._k}d")

    def decode(self, data) -> tuple[int, tuple]:
        """(stamp ns, values) of a message with exactly the expected names, all finite."""
        if (type(data) is bytes and len(data) == self._len and data.startswith(self._head, 12)
                and data.endswith(self._tail) and data[:2] == b"\x00\x01"):
            sec, nsec = _STAMP.unpack_from(data, 4)
            vals = self._fmt.unpack_from(data, self._off)
            if nsec < _NS:
                s = sum(vals)
                if s - s == 0.0:          # finite sum <=> every value finite (inf/nan propagate)
                    return sec * _NS + nsec, vals
                self._finite(vals)
                return sec * _NS + nsec, vals   # finite values whose sum overflowed
        ns, names, vals = parse_joint_state(data)
        if names != self.names:
            if len(names) != self._k:
                raise RejectedInput("length", f"{len(names)} names, expected {self._k} "
                                    f"[{', '.join(self.names)}]")
            raise RejectedInput("names", f"names [{', '.join(names)}], expected "
                                f"[{', '.join(self.names)}] (unknown or out of order)")
        if len(vals) != self._k:
            raise RejectedInput("length", f"{len(vals)} positions for {self._k} names")
        self._finite(vals)
        return ns, vals

    def _finite(self, vals) -> None:
        for name, v in zip(self.names, vals):
            if not _isfinite(v):
                raise RejectedInput("nonfinite", f"{name} = {v!r}")


def decode_checked(check: InputCheck, data, *, newest_ns: int | None = None,
                   now_ns: int | None = None, future_ns: int | None = None,
                   expected_step: int | None = None, dt_ns: int | None = None):
    """Decode + validate one message: (ns, values) or ``RejectedInput``.

    Lockstep: ``expected_step`` with ``dt_ns``: a stamp of any other sample is refused
    (``step``). Realtime: a stamp older than ``newest_ns`` (the newest accepted) is refused
    (``past``), one more than ``future_ns`` ahead of ``now_ns`` (the node's clock) too
    (``future``).
    """
    ns, vals = check.decode(data)
    if expected_step is not None:
        k = int(round(ns / dt_ns))
        if k != expected_step:
            raise RejectedInput("step", f"sample of step {k} (t = {ns * 1e-9:.9g} s) while at "
                                f"step {expected_step}")
        return ns, vals
    if newest_ns is not None and ns < newest_ns:
        raise RejectedInput("past", f"stamp {ns * 1e-9:.9g} s older than the newest accepted "
                            f"{newest_ns * 1e-9:.9g} s")
    if now_ns is not None and future_ns is not None and ns > now_ns + future_ns:
        raise RejectedInput("future", f"stamp {ns * 1e-9:.9g} s is {(ns - now_ns) * 1e-9:.3g} s "
                            f"ahead of this node's clock (limit {future_ns * 1e-9:g} s)")
    return ns, vals


def declare_future_limit(node) -> int:
    """Declare the ``future_limit`` parameter (seconds); returns it in nanoseconds."""
    from .params import declare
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


def link_event_msg(ns: int, ev: dict) -> DiagnosticArray:
    """One /links/events message (recording format, links.link_*_event)."""
    arr = DiagnosticArray()
    set_time(arr.header.stamp, ns)
    level, name, hw, text = rec.link_event_text(ev)
    st = status(name, hw, level, text, {})
    st.values = [KeyValue(key=k, value=v) for k, v in rec.link_event_values(ev)]
    arr.status = [st]
    return arr


_LINK_PLAN = "link:"


def _link_plan_status(f) -> DiagnosticStatus:
    return status(_LINK_PLAN + f.link, "fault_injector", 0, f.kind,
                  {"link": f.link, "time": repr(float(f.time)),
                   "duration": repr(-1.0 if f.duration is None else float(f.duration)),
                   "drop": repr(float(f.drop)), "delay": repr(float(f.delay)),
                   "source": f.source})


def parse_plan_links(msg: DiagnosticArray) -> list:
    """The link faults of a plan (links.LinkFault), in plan order."""
    from ..links import LinkFault
    out = []
    for st in msg.status[1:]:
        if not st.name.startswith(_LINK_PLAN):
            continue
        v = values_of(st)
        dur = float(v["duration"])
        out.append(LinkFault(v["link"], float(v["time"]), None if dur < 0 else dur,
                             float(v["drop"]), float(v["delay"]), v["source"]))
    return out


def plan_msg(ns: int, horizon: int, generation: int, entries: list,
             link_faults=()) -> DiagnosticArray:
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
        for e in entries] + [_link_plan_status(f) for f in link_faults]
    return arr


def parse_plan(msg: DiagnosticArray) -> tuple[int, int, list]:
    head = values_of(msg.status[0])
    entries = []
    for st in msg.status[1:]:
        if st.name.startswith(_LINK_PLAN):
            continue
        v = values_of(st)
        e = {"actuator": int(v["actuator"]), "kind": v["kind"], "rho": float(v["rho"]),
             "u_stuck": float(v["u_stuck"]), "source": v["source"],
             "requested_time": float(v["requested_time"]), "time": float(v["time"]),
             "step": int(v["step"]),
             "repaired_step": int(v["repaired_step"]) if "repaired_step" in v else None,
             "repaired_time": float(v["repaired_time"]) if "repaired_time" in v else None}
        entries.append(e)
    return int(head["horizon_step"]), int(head["generation"]), entries
