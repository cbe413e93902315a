"""The recording format shared by ``simulate`` and the node stack, and MCAP I/O without ROS.

Format version 1 (README, "Recording format"): one message per topic per control period,
stamped with the sample time t_k (header.stamp and MCAP log/publish time, in ns of sim time).

| topic                        | type                              | names                    |
|------------------------------|-----------------------------------|--------------------------|
| /clock                       | rosgraph_msgs/msg/Clock           |                          |
| /reference                   | sensor_msgs/msg/JointState        | y_r, y_r_d1 .. y_r_dn    |
| /plant/state                 | sensor_msgs/msg/JointState        | x1 .. xn                 |
| /controller/tracking_error   | sensor_msgs/msg/JointState        | z1 .. zn                 |
| /controller/command          | sensor_msgs/msg/JointState        | uc1 .. ucm               |
| /actuator_<i>/output         | sensor_msgs/msg/JointState        | u, v                     |
| /controller/estimates        | sensor_msgs/msg/JointState        | theta_hat_j, kappa_hat_1, kappa_hat_2_i, D_hat, b_hat |
| /faults/events               | diagnostic_msgs/msg/DiagnosticArray | one status per accepted fault |

Values are in ``position``; ``velocity`` and ``effort`` are empty. The resolved scenario is stored
as MCAP metadata ``hyst_adaptive`` (key ``scenario``, JSON); a metadata record
``hyst_adaptive.end`` written on a clean finish says the run is complete.
"""
from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import struct
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer, Metadata
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer as McapWriter

from . import __version__

__all__ = [
    "FORMAT_VERSION", "TOPIC_CLOCK", "TOPIC_REFERENCE", "TOPIC_STATE", "TOPIC_TRACKING_ERROR",
    "TOPIC_COMMAND", "TOPIC_ESTIMATES", "TOPIC_FAULT_EVENTS", "TOPIC_LINK_EVENTS", "actuator_topic", "JOINT_STATE",
    "CLOCK", "DIAGNOSTIC_ARRAY", "RecordingWriter", "write_simulation", "read_recording",
    "Recording", "RecordingError", "signal_names", "fault_event_values", "link_event_values",
    "link_event_message", "link_event_from_values", "link_event_text",
]

FORMAT_VERSION = "1"
METADATA_NAME = "hyst_adaptive"
END_METADATA_NAME = "hyst_adaptive.end"

TOPIC_CLOCK = "/clock"
TOPIC_REFERENCE = "/reference"
TOPIC_STATE = "/plant/state"
TOPIC_TRACKING_ERROR = "/controller/tracking_error"
TOPIC_COMMAND = "/controller/command"
TOPIC_ESTIMATES = "/controller/estimates"
TOPIC_FAULT_EVENTS = "/faults/events"
#: link-state transitions of the receivers (fresh / held / safe, see links.py)
TOPIC_LINK_EVENTS = "/links/events"

JOINT_STATE = "sensor_msgs/msg/JointState"
CLOCK = "rosgraph_msgs/msg/Clock"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"


class RecordingError(ValueError):
    """A file is not a readable hyst_adaptive recording."""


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


@lru_cache(maxsize=None)
def typestore():
    """rosbags' ROS 2 Jazzy type store: message classes, CDR codec and schema text, no ROS needed."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


@lru_cache(maxsize=None)
def msgdef(datatype: str) -> str:
    """The ROS 2 message definition text (with dependencies) that MCAP stores as the schema."""
    text, _ = typestore().generate_msgdef(datatype, ros_version=2)
    return text


_EMPTY = np.array([], dtype=np.float64)


def _time(ns: int):
    return typestore().types["builtin_interfaces/msg/Time"](
        sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _header(ns: int):
    return typestore().types["std_msgs/msg/Header"](stamp=_time(ns), frame_id="")


def clock_message(ns: int):
    return typestore().types[CLOCK](clock=_time(ns))


def joint_state(ns: int, names, values):
    """A JointState carrying ``values`` in ``position`` under ``names``."""
    return typestore().types[JOINT_STATE](
        header=_header(ns), name=list(names), position=np.asarray(values, dtype=np.float64),
        velocity=_EMPTY, effort=_EMPTY)


def fault_event_values(ev: dict) -> list[tuple[str, str]]:
    """The key/value pairs of one fault event status (see README)."""
    keys = ("actuator", "kind", "value", "rho", "u_stuck", "source", "requested_time", "step")
    return [(k, repr(float(ev[k])) if isinstance(ev[k], float) else str(ev[k]))
            for k in keys if k in ev]


def fault_event_from_values(kvs: dict) -> dict:
    """The typed fault event from a status's key/value strings (inverse of fault_event_values)."""
    ev = dict(kvs)
    for key in ("actuator", "step"):
        if key in ev:
            ev[key] = int(ev[key])
    for key in ("value", "rho", "u_stuck", "requested_time"):
        if key in ev:
            ev[key] = float(ev[key])
    return ev


def fault_event_message(ns: int, ev: dict):
    types = typestore().types
    level = 2 if ev["kind"] == "stuck" else 1   # ERROR for a total failure, WARN for a partial loss
    what = (f"stuck at {ev['u_stuck']:g}" if ev["kind"] == "stuck"
            else f"partial loss of effectiveness rho={ev['rho']:g}")
    kv = types["diagnostic_msgs/msg/KeyValue"]
    status = types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=f"actuator_{ev['actuator']}", message=f"{what} ({ev['source']})",
        hardware_id=f"actuator_{ev['actuator']}",
        values=[kv(key=k, value=v) for k, v in fault_event_values(ev)])
    return types[DIAGNOSTIC_ARRAY](header=_header(ns), status=[status])


#: key order of a /links/events status; "event" is "fault" (injector) or "state" (receiver)
_LINK_EVENT_KEYS = ("event", "link", "phase", "kind", "drop", "delay", "duration", "source",
                    "requested_time", "state", "age", "receiver")
_LINK_EVENT_FLOATS = ("drop", "delay", "duration", "requested_time", "age")


def link_event_values(ev: dict) -> list[tuple[str, str]]:
    """The key/value pairs of one /links/events status (see README, recording format)."""
    return [(k, repr(float(ev[k])) if k in _LINK_EVENT_FLOATS else str(ev[k]))
            for k in _LINK_EVENT_KEYS if k in ev]


def link_event_from_values(kvs: dict) -> dict:
    ev = dict(kvs)
    for key in _LINK_EVENT_FLOATS:
        if key in ev:
            ev[key] = float(ev[key])
    return ev


def link_event_text(ev: dict) -> tuple[int, str, str, str]:
    """(level, name, hardware_id, message) of a link event's status."""
    if ev["event"] == "fault":
        what = ("outage" if ev["kind"] == "outage" else
                f"drop {ev['drop']:g}, delay {ev['delay'] * 1e3:g} ms")
        return (1 if ev["phase"] == "start" else 0, ev["link"], "fault_injector",
                f"link fault {ev['phase']}: {what} ({ev['source']})")
    from .links import STATE_LEVEL
    level = STATE_LEVEL.get(ev["state"], 1)
    return (level, ev["link"], ev["receiver"],
            f"{ev['state']} (input {ev['age'] * 1e3:.1f} ms old)")


def link_event_message(ns: int, ev: dict):
    types = typestore().types
    level, name, hw, text = link_event_text(ev)
    kv = types["diagnostic_msgs/msg/KeyValue"]
    status = types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message=text, hardware_id=hw,
        values=[kv(key=k, value=v) for k, v in link_event_values(ev)])
    return types[DIAGNOSTIC_ARRAY](header=_header(ns), status=[status])


class JointStateEncoder:
    """CDR bytes of JointState messages with fixed names, from a template made by rosbags.

    The layout of a JointState with a given name list is fixed; only the stamp and the position
    values change. The template is serialized once by rosbags and the offsets of the stamp and of
    the values are located in it, so each message is two struct.pack_into calls (about 10x faster
    than serializing an object). Tests check the bytes against rosbags' own serialization.
    """

    def __init__(self, names):
        self.names = list(names)
        k = len(self.names)
        sentinel = [1.0e-300 * (7 + i) for i in range(k)]
        tmpl = typestore().serialize_cdr(joint_state(0, self.names, sentinel), JOINT_STATE).tobytes()
        if tmpl[:2] != b"\x00\x01":
            raise RuntimeError("expected little-endian CDR from rosbags")
        packed = struct.pack(f"<{k}d", *sentinel)
        self._off = tmpl.find(packed) if k else len(tmpl)
        if k and (self._off < 0 or tmpl.find(packed, self._off + 1) >= 0):
            raise RuntimeError("cannot locate JointState positions in the CDR template")
        self._fmt = f"<{k}d"
        self._tmpl = tmpl

    def encode(self, ns: int, values) -> bytes:
        buf = bytearray(self._tmpl)
        struct.pack_into("<iI", buf, 4, ns // 1_000_000_000, ns % 1_000_000_000)  # header.stamp
        struct.pack_into(self._fmt, buf, self._off, *values)
        return bytes(buf)


def time_ns(t: float) -> int:
    return int(round(t * 1e9))


class RecordingWriter:
    """Writes a recording: messages as dicts (encoded here) or as CDR bytes (from rclpy)."""

    def __init__(self, path, scenario_dict: dict, source: str, extra: dict | None = None,
                 chunk_size: int = 1 << 20):
        self._serialize = typestore().serialize_cdr
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._w = McapWriter(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library=f"hyst_adaptive {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.count = 0
        meta = {"format_version": FORMAT_VERSION, "source": source,
                "scenario": json.dumps(scenario_dict),
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                "tool_version": __version__}
        meta.update({k: str(v) for k, v in (extra or {}).items()})
        self._w.add_metadata(METADATA_NAME, meta)
        self._closed = False
        # what sync() last handed to the OS, on a record boundary: a failed write is cut back to it
        self.synced_bytes = 0
        self.synced_count = 0
        self.finished = False           # close() completed: the file has its footer
        self._salvaged = False

    def channel(self, topic: str, datatype: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(datatype)
            if sid is None:
                sid = self._w.register_schema(datatype, SchemaEncoding.ROS2,
                                              msgdef(datatype).encode())
                self._schemas[datatype] = sid
            ch = self._w.register_channel(topic, MessageEncoding.CDR, sid)
            self._channels[topic] = ch
        return ch

    def write_raw(self, topic: str, datatype: str, data: bytes, log_ns: int,
                  publish_ns: int | None = None) -> None:
        self._w.add_message(self.channel(topic, datatype), log_time=log_ns, data=data,
                            publish_time=log_ns if publish_ns is None else publish_ns,
                            sequence=self.count)
        self.count += 1

    def write(self, topic: str, datatype: str, msg, log_ns: int) -> None:
        """Write a rosbags message object (see ``joint_state``, ``clock_message``)."""
        self.write_raw(topic, datatype, self._serialize(msg, datatype).tobytes(), log_ns)

    def close(self, end: dict | None = None) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.add_metadata(END_METADATA_NAME, {k: str(v) for k, v in (end or {}).items()})
        self._w.finish()
        self._fh.close()
        self.finished = True

    def sync(self) -> None:
        """Close the open chunk and hand everything to the OS (it then survives a SIGKILL of this
        process); remembers the file size and message count there for ``salvage``. Raises
        OSError (disk full, I/O error) like any write."""
        self._w.flush()
        self.synced_bytes = self._fh.tell()
        self.synced_count = self.count

    def salvage(self, end: dict | None = None) -> bool:
        """After a write failed (OSError, e.g. ENOSPC): drop what was not synced, so that the file
        ends on a record boundary, then try to append the end record and a footer (no summary).
        Returns whether they fitted; if not, the file ends at the last synced chunk and readers
        see it as truncated. Nothing more is written through this writer."""
        if self.finished or self._salvaged:
            return False
        self._closed = self._salvaged = True
        # The buffered file still holds bytes that did not reach the disk; closing its raw file
        # first makes the buffer's close a no-op, so they are never appended after the cut.
        try:
            self._fh.raw.close()
        except OSError:
            pass
        self._fh.close()
        b = RecordBuilder()
        Metadata(name=END_METADATA_NAME, metadata={k: str(v) for k, v in (end or {}).items()}
                 ).write(b)
        DataEnd(data_section_crc=0).write(b)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
        tail = b.end() + MCAP0_MAGIC
        if not self.synced_bytes:                  # not even the header was synced: leave it
            return False
        try:
            fd = os.open(self.path, os.O_WRONLY)
        except OSError:
            return False
        try:
            os.ftruncate(fd, self.synced_bytes)
            try:
                done = 0
                while done < len(tail):
                    n = os.pwrite(fd, tail[done:], self.synced_bytes + done)
                    if n <= 0:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                    done += n
                os.fsync(fd)
                return True
            except OSError:
                os.ftruncate(fd, self.synced_bytes)   # no room: a clean cut, not half an ending
                return False
        finally:
            os.close(fd)


def write_simulation(result, path, source: str = "simulate") -> Path:
    """Write a SimResult in the recording format (same topics, types and stamps as the nodes)."""
    sc = result.scenario
    n, m, p = sc.n, sc.m, sc.p
    names = signal_names(n, m, p)
    w = RecordingWriter(path, sc.to_dict(), source,
                        extra={"dt": sc.simulation.dt, "mode": "simulate"})
    ev_by_step: dict[int, list] = {}
    for ev in result.events:
        ev_by_step.setdefault(ev["step"], []).append(ev)
    enc = {topic: JointStateEncoder(nm) for topic, nm in names.items()}
    link_events = sorted(((time_ns(ev["t"]), ev) for ev in getattr(result, "link_events", ())),
                         key=lambda p: p[0], reverse=True)     # popped from the end, in order
    clock = typestore().serialize_cdr(clock_message(0), CLOCK).tobytes()
    vector_topics = [(TOPIC_REFERENCE, result.r), (TOPIC_STATE, result.x),
                     (TOPIC_TRACKING_ERROR, result.z), (TOPIC_COMMAND, result.uc)]
    act = [(actuator_topic(i + 1), np.stack([result.u[:, i], result.v[:, i]], axis=1))
           for i in range(m)]
    try:
        for k in range(result.samples):
            ns = time_ns(result.t[k])
            cbuf = bytearray(clock)
            struct.pack_into("<iI", cbuf, 4, ns // 1_000_000_000, ns % 1_000_000_000)
            w.write_raw(TOPIC_CLOCK, CLOCK, bytes(cbuf), ns)
            for topic, arr in vector_topics:
                w.write_raw(topic, JOINT_STATE, enc[topic].encode(ns, arr[k].tolist()), ns)
            for ev in ev_by_step.get(k, ()):
                w.write(TOPIC_FAULT_EVENTS, DIAGNOSTIC_ARRAY, fault_event_message(ns, ev), ns)
            while link_events and link_events[-1][0] <= ns:
                lns, lev = link_events.pop()
                w.write(TOPIC_LINK_EVENTS, DIAGNOSTIC_ARRAY, link_event_message(lns, lev), lns)
            for topic, arr in act:
                w.write_raw(topic, JOINT_STATE, enc[topic].encode(ns, arr[k].tolist()), ns)
            w.write_raw(TOPIC_ESTIMATES, JOINT_STATE,
                        enc[TOPIC_ESTIMATES].encode(ns, result.estimates[k].tolist()), ns)
    finally:
        w.close({"complete": "true" if result.diverged_at is None else "diverged",
                 "diverged_at": result.diverged_at, "samples": result.samples})
    return Path(path)


# ----------------------------------------------------------------------------- reading
@dataclass
class TopicData:
    t: np.ndarray            # header stamp in seconds (Clock: the clock value)
    log_ns: np.ndarray
    names: list
    values: np.ndarray       # (samples, len(names))


@dataclass
class Recording:
    metadata: dict
    end: dict | None
    topics: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    link_events: list = field(default_factory=list)

    @property
    def scenario_dict(self) -> dict:
        return json.loads(self.metadata["scenario"])

    def __getitem__(self, topic) -> TopicData:
        if topic not in self.topics:
            raise RecordingError(f"recording has no topic {topic}")
        return self.topics[topic]


def _stamp_s(st) -> float:
    return st.sec + st.nanosec * 1e-9


def read_recording(path) -> Recording:
    """Decode a whole recording into arrays (small/medium files; the analysis has its own path)."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    deser = typestore().deserialize_cdr
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta, end = {}, None
        for rec in reader.iter_metadata():
            if rec.name == METADATA_NAME:
                meta = dict(rec.metadata)
            elif rec.name == END_METADATA_NAME:
                end = dict(rec.metadata)
        if not meta:
            raise RecordingError(f"{path}: not a hyst_adaptive recording (no '{METADATA_NAME}' "
                                 f"metadata)")
        raw: dict[str, list] = {}
        events, link_events = [], []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            msg = deser(message.data, schema.name)
            if schema.name == CLOCK:
                raw.setdefault(topic, []).append((_stamp_s(msg.clock), message.log_time, None, ()))
            elif schema.name == JOINT_STATE:
                raw.setdefault(topic, []).append((_stamp_s(msg.header.stamp), message.log_time,
                                                  tuple(msg.name), tuple(msg.position)))
            elif schema.name == DIAGNOSTIC_ARRAY and topic == TOPIC_LINK_EVENTS:
                for st in msg.status:
                    ev = link_event_from_values({kv.key: kv.value for kv in st.values})
                    ev["t"] = _stamp_s(msg.header.stamp)
                    link_events.append(ev)
            elif schema.name == DIAGNOSTIC_ARRAY and topic == TOPIC_FAULT_EVENTS:
                for st in msg.status:
                    ev = fault_event_from_values({kv.key: kv.value for kv in st.values})
                    ev["t"] = _stamp_s(msg.header.stamp)
                    events.append(ev)
    rec = Recording(metadata=meta, end=end, events=events,
                    link_events=sorted(link_events, key=lambda e: e["t"]))
    for topic, rows in raw.items():
        rows.sort(key=lambda r: r[1])
        names = list(rows[0][2]) if rows[0][2] is not None else []
        rec.topics[topic] = TopicData(
            t=np.array([r[0] for r in rows]), log_ns=np.array([r[1] for r in rows], dtype=np.int64),
            names=names, values=np.array([r[3] for r in rows], dtype=float).reshape(len(rows), -1))
    return rec
