"""The one CDR codec of the format: messages as bytes, without ROS.

* rosbags' ROS 2 Jazzy type store: message classes, serialization and the exact message
  definition text (the MCAP schema) — ``typestore``, ``msgdef``, ``joint_state``,
  ``clock_message``;
* ``JointStateEncoder``: CDR bytes of JointStates with fixed names from a template (one
  ``struct.pack`` per message); ``encode_clock``: the CDR bytes of a rosgraph_msgs/Clock;
* ``joint_state_layout`` / ``parse_joint_state``: the strict parser of any CDR JointState (either
  byte order, any frame_id), used by the reader (first and odd messages of a topic) and by the
  input checks;
* ``InputCheck`` / ``decode_checked``: validation of one input message of the node stack
  (names, length, finite values, well-formed, step or stamp order); refusals are
  ``RejectedInput`` with a reason of ``REJECT_REASONS``;
* the stamp layout every message of the format starts with (``STAMP_OFFSET``, ``STAMP_LE``):
  ``cdr_stamp_ns`` for one message, ``cdr_stamps_ns`` for a batch (the reader);
  ``parse_diagnostic_array`` for the event topics.
"""
from __future__ import annotations

import math
import struct
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from hyst_adaptive.record.topics import CLOCK, JOINT_STATE

__all__ = [
    "typestore", "msgdef", "joint_state", "clock_message", "encode_clock", "header",
    "JointStateEncoder",
    "JointStateLayout", "joint_state_layout", "parse_joint_state", "cdr_stamp_ns", "cdr_stamps_ns",
    "STAMP_OFFSET", "STAMP_END", "STAMP_LE", "STAMP_BE",
    "parse_diagnostic_array", "RejectedInput", "REJECT_REASONS", "InputCheck", "decode_checked",
]

_NS = 1_000_000_000
_EMPTY = np.array([], dtype=np.float64)

# ----------------------------------------------------------------------------- the stamp
#: Every message of the format (a JointState's or DiagnosticArray's Header.stamp, a Clock's
#: clock) starts with a builtin_interfaces/Time right after the 4-byte CDR encapsulation header
#: (bytes 0..1 the kind: 00 01 little-endian, 00 00 big-endian): int32 sec, uint32 nanosec at
#: bytes STAMP_OFFSET..STAMP_END. The one definition of that layout.
STAMP_OFFSET = 4
STAMP_LE = struct.Struct("<iI")
STAMP_BE = struct.Struct(">iI")
STAMP_END = STAMP_OFFSET + STAMP_LE.size
_TIME = STAMP_LE.format.lstrip("<")            # "iI", for the whole-message formats below
_CDR_LE = b"\x00\x01\x00\x00"


# ----------------------------------------------------------------------------- type store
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


def _time(ns: int):
    return typestore().types["builtin_interfaces/msg/Time"](
        sec=int(ns // _NS), nanosec=int(ns % _NS))


def header(ns: int):
    return typestore().types["std_msgs/msg/Header"](stamp=_time(ns), frame_id="")


def clock_message(ns: int):
    return typestore().types[CLOCK](clock=_time(ns))


def joint_state(ns: int, names, values):
    """A JointState carrying ``values`` in ``position`` under ``names``."""
    return typestore().types[JOINT_STATE](
        header=header(ns), name=list(names), position=np.asarray(values, dtype=np.float64),
        velocity=_EMPTY, effort=_EMPTY)


# ----------------------------------------------------------------------------- JointState
class JointStateEncoder:
    """CDR bytes of JointState messages with fixed names, from a template made by rosbags.

    The layout of a JointState with a given name list is fixed; only the stamp and the position
    values change. The template is serialized once by rosbags and the offsets of the stamp and of
    the values are located in it, so each message is one struct.pack of the template's fixed
    parts, the stamp and the values (about 20x faster than serializing an object, and half the
    cost of copying the template and packing into it). Tests check the bytes against rosbags'
    own serialization.
    """

    __slots__ = ("names", "template", "values_offset", "_fmt", "_whole", "_head", "_mid",
                 "_tail")

    def __init__(self, names):
        self.names = list(names)
        k = len(self.names)
        sentinel = [1.0e-300 * (7 + i) for i in range(k)]
        tmpl = typestore().serialize_cdr(joint_state(0, self.names, sentinel),
                                         JOINT_STATE).tobytes()
        if tmpl[:2] != _CDR_LE[:2]:
            raise RuntimeError("expected little-endian CDR from rosbags")
        packed = struct.pack(f"<{k}d", *sentinel)
        off = tmpl.find(packed) if k else len(tmpl)
        if k and (off < 0 or tmpl.find(packed, off + 1) >= 0):
            raise RuntimeError("cannot locate JointState positions in the CDR template")
        self.values_offset = off
        self._fmt = struct.Struct(f"<{k}d")
        self.template = tmpl
        # encapsulation header, header.stamp, frame_id + names + position count, positions,
        # velocity and effort (empty): the whole message as one format ("<": no padding)
        tail = len(tmpl) - off - 8 * k
        self._whole = struct.Struct(f"<{STAMP_OFFSET}s{_TIME}{off - STAMP_END}s{k}d{tail}s")
        self._head, self._mid = tmpl[:STAMP_OFFSET], tmpl[STAMP_END:off]
        self._tail = tmpl[off + 8 * k:]

    def encode(self, ns: int, values) -> bytes:
        return self._whole.pack(self._head, ns // _NS, ns % _NS, self._mid, *values, self._tail)


_CLOCK = struct.Struct(f"<{STAMP_OFFSET}s{_TIME}")


def encode_clock(ns: int) -> bytes:
    """The CDR bytes of a rosgraph_msgs/Clock at ``ns`` (what rclpy and rosbags serialize: the
    little-endian encapsulation header and the stamp), without a message object."""
    return _CLOCK.pack(_CDR_LE, ns // _NS, ns % _NS)


def cdr_stamp_ns(data: bytes) -> int:
    """The leading builtin_interfaces/Time of a CDR message (Header.stamp or Clock.clock), in
    either byte order: the recorder stamps raw messages with it, without deserializing them."""
    sec, nsec = (STAMP_LE if data[1] & 1 else STAMP_BE).unpack_from(data, STAMP_OFFSET)
    return sec * _NS + nsec


_STAMP_BYTES = np.arange(STAMP_OFFSET, STAMP_END)


def cdr_stamps_ns(buf: np.ndarray, offsets: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``cdr_stamp_ns`` of a batch of messages at once: ``buf`` (uint8) holds them at
    ``offsets`` with ``lengths``; int64 ns. Little-endian CDR only (what rclpy and rosbags
    write): a message of another encapsulation kind, or too short for a stamp, raises
    ``RejectedInput("malformed", ...)`` naming it (reading its bytes as little-endian would give
    a wrong time, not an error)."""
    offsets = np.asarray(offsets, dtype=np.int64)
    lengths = np.asarray(lengths)
    short = np.nonzero(lengths < STAMP_END)[0]
    if short.size:
        raise RejectedInput("malformed", f"a message of {int(lengths[short[0]])} bytes is too "
                            f"short for the CDR header and stamp ({STAMP_END} bytes)")
    kind = buf[offsets[:, None] + np.arange(2)[None, :]]
    odd = np.nonzero((kind[:, 0] != _CDR_LE[0]) | (kind[:, 1] != _CDR_LE[1]))[0]
    if odd.size:
        head = bytes(kind[odd[0]].tolist()).hex(" ")
        what = "big-endian CDR" if head == "00 00" else "an unknown CDR encapsulation kind"
        raise RejectedInput("malformed", f"{what} (encapsulation header {head}); only "
                            f"little-endian CDR (00 01) is read")
    st = buf[offsets[:, None] + _STAMP_BYTES[None, :]].copy().view("<i4").reshape(-1, 2)
    # nanosec is a uint32: as int64 (an int32 view would turn >= 2^31 negative; < 1e9 anyway)
    return st[:, 0].astype(np.int64) * _NS + st[:, 1].view("<u4").astype(np.int64)


def _al(o: int, a: int) -> int:
    """Align absolute offset o to a, relative to the CDR body (after the 4-byte header)."""
    return 4 + ((o - 4 + a - 1) // a) * a


# ----------------------------------------------------------------------------- parsing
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


class JointStateLayout(NamedTuple):
    """Where the parts of one CDR JointState are: its stamp, names, and the offset and count of
    its positions; ``end`` is the length it uses (rclpy pads up to 8 bytes after it)."""

    stamp_ns: int
    names: list
    little: bool
    position_offset: int
    positions: int
    end: int


def joint_state_layout(data) -> JointStateLayout:
    """The layout of any CDR JointState (either byte order, any frame_id), checked byte by byte:
    anything that is not a complete JointState raises ``RejectedInput("malformed", ...)``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RejectedInput("malformed", f"expected CDR bytes, got {type(data).__name__}")
    end = len(data)
    if end < STAMP_END or data[0] != 0 or data[1] not in (0, 1):
        raise RejectedInput("malformed", f"not a CDR message ({end} bytes, header "
                            f"{bytes(data[:4]).hex() or 'empty'})")
    little = bool(data[1] & 1)
    e = "<" if little else ">"
    sec, nsec = (STAMP_LE if little else STAMP_BE).unpack_from(data, STAMP_OFFSET)
    if nsec >= _NS:
        raise RejectedInput("malformed", f"header.stamp.nanosec = {nsec} >= 1e9")
    _frame, o = _string(data, STAMP_END, end, little)
    names: list = []
    pos_off = pos_n = 0
    for field in ("name", "position", "velocity", "effort"):
        o = _al(o, 4)
        if o + 4 > end:
            raise RejectedInput("malformed", f"truncated at byte {o} ({field} length)")
        count = struct.unpack_from(e + "I", data, o)[0]
        o += 4
        if field == "name":
            if count > (end - o) // 5:
                raise RejectedInput("malformed", f"name count {count} does not fit the message")
            for _ in range(count):
                name, o = _string(data, o, end, little)
                names.append(name)
            continue
        if count:
            o = _al(o, 8)
        if o + 8 * count > end:
            raise RejectedInput("malformed", f"{field} count {count} does not fit the message")
        if field == "position":
            pos_off, pos_n = o, count
        o += 8 * count
    return JointStateLayout(sec * _NS + nsec, names, little, pos_off, pos_n, o)


def parse_joint_state(data) -> tuple[int, list[str], tuple]:
    """(stamp ns, names, positions) of any CDR JointState (``joint_state_layout``'s checks);
    bytes after the message are ignored (rclpy's serializer leaves up to 8 bytes of padding)."""
    lay = joint_state_layout(data)
    fmt = f"{'<' if lay.little else '>'}{lay.positions}d"
    return lay.stamp_ns, lay.names, struct.unpack_from(fmt, data, lay.position_offset)


_U32 = struct.Struct("<I")


def _lenient_string(buf, off: int):
    off = _al(off, 4)
    (n,) = _U32.unpack_from(buf, off)
    s = bytes(buf[off + 4:off + 4 + n]).rstrip(b"\0").decode("utf-8", "replace")
    return s, off + 4 + n


def parse_diagnostic_array(buf: bytes):
    """(stamp ns, [(level, name, message, hardware_id, [(key, value)])]) of a little-endian
    DiagnosticArray CDR (the event topics); raises struct.error / IndexError when cut short."""
    sec, nsec = STAMP_LE.unpack_from(buf, STAMP_OFFSET)
    _, off = _lenient_string(buf, STAMP_END)   # frame_id
    off = _al(off, 4)
    (ns,) = _U32.unpack_from(buf, off)
    off += 4
    out = []
    for _ in range(ns):
        level = buf[off]
        off += 1
        name, off = _lenient_string(buf, off)
        message, off = _lenient_string(buf, off)
        hwid, off = _lenient_string(buf, off)
        off = _al(off, 4)
        (nv,) = _U32.unpack_from(buf, off)
        off += 4
        kvs = []
        for _ in range(nv):
            k, off = _lenient_string(buf, off)
            v, off = _lenient_string(buf, off)
            kvs.append((k, v))
        out.append((level, name, message, hwid, kvs))
    return sec * _NS + nsec, out


# ----------------------------------------------------------------------------- input checks
_isfinite = math.isfinite
_unpack_stamp = STAMP_LE.unpack_from


class InputCheck:
    """Decodes and validates one vector topic's messages: the one place the nodes check inputs.

    The expected names are fixed per topic, so the whole CDR layout of a well-formed message is
    fixed too (``JointStateEncoder``'s template): the fast path compares the message's length and
    its name block (everything between the stamp and the values) with the template (two
    ``bytes`` comparisons, no copy) and unpacks the values. Anything else (another byte order or
    frame_id, an rclpy-serialized message, garbage) takes the general parser once and is then
    judged by its names. Raises ``RejectedInput`` (reason + detail), else returns (ns, values).
    """

    __slots__ = ("topic", "names", "_len", "_off", "_head", "_tail", "_fmt", "_k")

    def __init__(self, topic: str, names):
        self.topic = topic
        self.names = list(names)
        self._k = len(self.names)
        enc = JointStateEncoder(self.names)
        tmpl = enc.template
        self._len = len(tmpl)
        self._off = enc.values_offset
        self._head = tmpl[STAMP_END:self._off]          # frame_id, names, position count
        self._tail = tmpl[self._off + 8 * self._k:]     # velocity and effort: empty
        self._fmt = struct.Struct(f"<{self._k}d")

    def decode(self, data) -> tuple[int, tuple]:
        """(stamp ns, values) of a message with exactly the expected names, all finite."""
        if (type(data) is bytes and len(data) == self._len
                and data.startswith(self._head, STAMP_END) and data.endswith(self._tail)
                and data[:2] == b"\x00\x01"):
            sec, nsec = _unpack_stamp(data, STAMP_OFFSET)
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
