"""Fast, read-only, columnar reader of hyst_adaptive recordings (MCAP, recording format v1).

The file is scanned record by record from the start (no footer or summary is needed), so a
recording cut off by a crash is read as far as it goes and reported as truncated, with the byte
offset and the last sample time reached. Chunks are decompressed one at a time; inside a chunk the
messages of each channel are gathered with numpy and, because every JointState of a topic has the
same CDR layout (same frame_id and names), decoded as fixed-offset columns: a float64 sample costs
8 bytes in ``values`` plus 24 bytes per *message* for the three int64 time stamps, not a Python
object per value. Messages whose layout differs from the topic's are decoded one by one.

Nothing is ever written: the file is opened ``rb`` and memory-mapped read-only.
"""
from __future__ import annotations

import json
import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..recording import (CLOCK, DIAGNOSTIC_ARRAY, END_METADATA_NAME, JOINT_STATE, METADATA_NAME,
                         TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_FAULT_EVENTS, TOPIC_STATE,
                         TOPIC_TRACKING_ERROR, RecordingError, actuator_topic)

__all__ = ["MAGIC", "TopicColumns", "ColumnarRecording", "read_columnar", "RecordingError",
           "required_topics", "RawMessages", "read_raw_messages"]

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = (
    0x0B, 0x0C, 0x0D, 0x0E, 0x0F)

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_CHUNK = struct.Struct("<QQQI")

#: types whose first field is a std_msgs/Header (stamp at CDR offset 4)
_HEADER_TYPES = {JOINT_STATE, DIAGNOSTIC_ARRAY}


@dataclass
class TopicColumns:
    """All messages of one topic in file (arrival) order. The arrays are read-only (time columns
    that repeat another one are the same array)."""

    topic: str
    datatype: str
    log_ns: np.ndarray                 # int64, MCAP log_time
    publish_ns: np.ndarray             # int64, MCAP publish_time
    stamp_ns: np.ndarray | None        # int64, header.stamp (Clock: the clock value); None if unknown
    names: list = field(default_factory=list)
    values: np.ndarray | None = None   # float64 (count, len(names)) for JointState
    irregular: int = 0                 # messages decoded one by one (layout differed)

    @property
    def count(self) -> int:
        return int(self.log_ns.size)

    def column(self, name: str) -> np.ndarray:
        if self.values is None or name not in self.names:
            raise RecordingError(f"topic {self.topic} has no signal {name!r} "
                                 f"(names: {', '.join(self.names) or 'none'})")
        return self.values[:, self.names.index(name)]

    @property
    def nbytes(self) -> int:
        """Memory held by the columns (an array shared by two time columns counted once)."""
        arrays = {id(a): a for a in (self.log_ns, self.publish_ns, self.stamp_ns, self.values)
                  if a is not None}
        return sum(a.nbytes for a in arrays.values())


@dataclass
class ColumnarRecording:
    path: Path
    file_size: int
    metadata: dict                     # the 'hyst_adaptive' metadata record
    end: dict | None                   # 'hyst_adaptive.end' (None: no clean finish)
    topics: dict                       # topic -> TopicColumns
    events: list                       # fault events (dicts), in file order
    truncated: bool = False
    truncation: dict | None = None     # {offset, file_size, reason, last_log_time_s}
    other_metadata: dict = field(default_factory=dict)
    message_count: int = 0

    @property
    def scenario_dict(self) -> dict:
        try:
            return json.loads(self.metadata["scenario"])
        except (KeyError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{self.path}: metadata '{METADATA_NAME}' has no valid "
                                 f"'scenario' JSON ({exc})") from None

    def __getitem__(self, topic: str) -> TopicColumns:
        tc = self.topics.get(topic)
        if tc is None or tc.count == 0:
            raise RecordingError(f"{self.path}: recording lacks topic {topic} "
                                 f"(present: {', '.join(sorted(self.topics)) or 'none'})")
        return tc

    def require(self, topics) -> None:
        missing = [t for t in topics if t not in self.topics or self.topics[t].count == 0]
        if missing:
            raise RecordingError(f"{self.path}: recording lacks topic(s) {', '.join(missing)} "
                                 f"needed for the analysis (present: "
                                 f"{', '.join(sorted(self.topics)) or 'none'})")


def required_topics(m: int) -> list[str]:
    """The topics the control analysis needs for m actuators."""
    return ([TOPIC_TRACKING_ERROR, TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE]
            + [actuator_topic(i) for i in range(1, m + 1)])


# ----------------------------------------------------------------------------- CDR helpers
def _align(off: int, n: int) -> int:
    # CDR alignment is relative to the payload after the 4-byte encapsulation header
    r = (off - 4) % n
    return off if r == 0 else off + n - r


def _cdr_string(buf, off: int):
    off = _align(off, 4)
    (n,) = _U32.unpack_from(buf, off)
    s = bytes(buf[off + 4:off + 4 + n]).rstrip(b"\0").decode("utf-8", "replace")
    return s, off + 4 + n


def _joint_state_layout(buf) -> tuple[list, int, int, int]:
    """(names, position offset, position count, total length consumed) of one JointState CDR."""
    off = 12                                   # encapsulation(4) + stamp sec/nanosec (8)
    _, off = _cdr_string(buf, off)             # frame_id
    off = _align(off, 4)
    (nn,) = _U32.unpack_from(buf, off)
    off += 4
    names = []
    for _ in range(nn):
        s, off = _cdr_string(buf, off)
        names.append(s)
    off = _align(off, 4)
    (npos,) = _U32.unpack_from(buf, off)
    off += 4
    if npos:
        off = _align(off, 8)
    pos_off = off
    off += 8 * npos
    for _ in range(2):                         # velocity, effort
        off = _align(off, 4)
        (k,) = _U32.unpack_from(buf, off)
        off += 4
        if k:
            off = _align(off, 8) + 8 * k
    return names, pos_off, npos, off


class _Channel:
    """Accumulates the decoded columns of one channel chunk by chunk."""

    def __init__(self, topic: str, datatype: str):
        self.topic, self.datatype = topic, datatype
        self.log, self.pub, self.stamp, self.vals = [], [], [], []
        self.names: list | None = None
        self.layout: tuple | None = None       # (length, template bytes, pos_off, npos)
        self.irregular = 0
        self.raw: list = []                    # (log, pub, bytes) of DiagnosticArray messages

    def add(self, buf: np.ndarray, data_off: np.ndarray, data_len: np.ndarray, log, pub):
        self.log.append(log)
        self.pub.append(pub)
        dt = self.datatype
        if dt == CLOCK or dt in _HEADER_TYPES:
            idx = data_off[:, None] + np.arange(4, 12)[None, :]
            st = buf[idx].copy().view("<i4").reshape(-1, 2).astype(np.int64)
            self.stamp.append(st[:, 0] * 1_000_000_000 + st[:, 1])
        if dt == JOINT_STATE:
            self._joint_states(buf, data_off, data_len)
        elif dt == DIAGNOSTIC_ARRAY:
            for o, n, lg, pb in zip(data_off.tolist(), data_len.tolist(), log.tolist(),
                                    pub.tolist()):
                self.raw.append((lg, pb, bytes(buf[o:o + n])))

    def _joint_states(self, buf, data_off, data_len):
        if self.layout is None:
            o, n = int(data_off[0]), int(data_len[0])
            first = buf[o:o + n].tobytes()
            names, pos_off, npos, used = _joint_state_layout(first)
            self.names = names
            self.layout = (n, np.frombuffer(first, np.uint8), pos_off, npos)
        L, tmpl, pos_off, npos = self.layout
        out = np.empty((data_off.size, npos), dtype=np.float64)
        same = data_len == L
        if same.any():
            rows = buf[data_off[same][:, None] + np.arange(L)[None, :]]
            # everything but the stamp (bytes 4..12) and the values must match the template
            fixed = np.ones(L, dtype=bool)
            fixed[4:12] = False
            fixed[pos_off:pos_off + 8 * npos] = False
            ok = np.all(rows[:, fixed] == tmpl[fixed], axis=1)
            vals = rows[:, pos_off:pos_off + 8 * npos].copy().view("<f8").reshape(-1, npos)
            sel = np.nonzero(same)[0]
            out[sel] = vals
            bad = sel[~ok]
        else:
            bad = np.zeros(0, dtype=np.int64)
        bad = np.concatenate([bad, np.nonzero(~same)[0]])
        for k in bad.tolist():                 # odd ones: decode with names mapped to columns
            o, n = int(data_off[k]), int(data_len[k])
            msg = buf[o:o + n].tobytes()
            names, po, npos_k, _ = _joint_state_layout(msg)
            row = np.full(npos, np.nan)
            v = np.frombuffer(msg, "<f8", count=npos_k, offset=po)
            for nm, x in zip(names, v):
                if nm in self.names:
                    row[self.names.index(nm)] = x
            out[k] = row
            self.irregular += 1
        self.vals.append(out)

    def finish(self) -> TopicColumns:
        cat = (lambda xs, dt: np.concatenate(xs).astype(dt, copy=False) if xs
               else np.zeros(0, dtype=dt))
        vals = None
        if self.datatype == JOINT_STATE:
            vals = (np.concatenate(self.vals) if self.vals
                    else np.zeros((0, len(self.names or [])), dtype=np.float64))
        log, pub = cat(self.log, np.int64), cat(self.pub, np.int64)
        stamp = cat(self.stamp, np.int64) if self.stamp else (
            np.zeros(0, np.int64) if (self.datatype == CLOCK or self.datatype in _HEADER_TYPES)
            else None)
        # publish_time usually repeats log_time (simulate, lockstep) or the stamp (realtime
        # recorder): share the array then (read-only columns, 8 B per message saved)
        if np.array_equal(pub, log):
            pub = log
        elif stamp is not None and np.array_equal(pub, stamp):
            pub = stamp
        if stamp is not None and np.array_equal(stamp, log):
            stamp = log
        for a in (log, pub, stamp, vals):
            if a is not None:
                a.flags.writeable = False
        return TopicColumns(topic=self.topic, datatype=self.datatype, log_ns=log,
                            publish_ns=pub, stamp_ns=stamp, names=list(self.names or []),
                            values=vals, irregular=self.irregular)


def _parse_map(buf, off: int) -> tuple[dict, int]:
    (nbytes,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + nbytes
    out = {}
    while off < end:
        (n,) = _U32.unpack_from(buf, off)
        k = bytes(buf[off + 4:off + 4 + n]).decode()
        off += 4 + n
        (n,) = _U32.unpack_from(buf, off)
        v = bytes(buf[off + 4:off + 4 + n]).decode()
        off += 4 + n
        out[k] = v
    return out, end


def _parse_str(buf, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    return bytes(buf[off + 4:off + 4 + n]).decode(), off + 4 + n


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise RecordingError(f"unsupported chunk compression {compression!r}")


class _Scanner:
    def __init__(self, path: Path, progress: Callable[[int, int], None] | None):
        self.path = path
        self.progress = progress
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, dict] = {}
        self.message_count = 0
        self.last_log = None
        self.truncation = None
        self.data_end = False
        self.footer = False

    # records: content of an opcode at [off, end) in buffer ``buf`` (bytes-like)
    def _schema(self, buf, off):
        (sid,) = _U16.unpack_from(buf, off)
        name, _ = _parse_str(buf, off + 2)
        self.schemas[sid] = name

    def _channel(self, buf, off):
        cid, sid = struct.unpack_from("<HH", buf, off)
        topic, _ = _parse_str(buf, off + 4)
        if cid not in self.channels:
            self.channels[cid] = _Channel(topic, self.schemas.get(sid, ""))

    def _metadata(self, buf, off):
        name, off = _parse_str(buf, off)
        meta, _ = _parse_map(buf, off)
        self.metadata[name] = meta

    def _messages(self, buf: np.ndarray, starts: list, lens: list, heads: list):
        """Dispatch messages (record content offsets) of one buffer to their channels."""
        if not starts:
            return
        head = np.array(heads, dtype=np.uint64)      # (k, 3): channel, log, pub
        data_off = np.array(starts, dtype=np.int64) + _MSG.size
        data_len = np.array(lens, dtype=np.int64) - _MSG.size
        ch = head[:, 0].astype(np.int64)
        for cid in np.unique(ch).tolist():
            c = self.channels.get(cid)
            if c is None:
                raise RecordingError(f"{self.path}: message on undeclared channel {cid}")
            sel = ch == cid
            c.add(buf, data_off[sel], data_len[sel], head[sel, 1].astype(np.int64),
                  head[sel, 2].astype(np.int64))
        self.message_count += len(starts)
        self.last_log = max(self.last_log or 0, int(head[:, 1].max()))

    def _walk(self, buf, start: int, end: int, top: bool):
        """Walk records in buf[start:end]; returns the offset where reading stopped."""
        starts, lens, heads = [], [], []
        unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
        off = start
        size = end
        arr = None
        next_report = off + (1 << 22)
        try:
            while off < end:
                if off + 9 > size:
                    if top:
                        self._truncate(off, "record header cut off")
                    break
                op, ln = unpack_rec(buf, off)
                c0 = off + 9
                c1 = c0 + ln
                if c1 > size:
                    if not top:
                        break
                    self._truncate(off, f"record (opcode 0x{op:02x}) of {ln} bytes cut off "
                                        f"after {size - c0} bytes")
                    if op == OP_CHUNK and top:
                        self._partial_chunk(buf, c0, size)
                    break
                if op == OP_MESSAGE:
                    cid, _seq, lg, pb = unpack_msg(buf, c0)
                    starts.append(c0)
                    lens.append(ln)
                    heads.append((cid, lg, pb))
                else:
                    if starts:                  # keep message order relative to other records
                        if arr is None:
                            arr = np.frombuffer(buf, dtype=np.uint8)
                        self._messages(arr, starts, lens, heads)
                        starts, lens, heads = [], [], []
                    if op == OP_CHUNK and top:
                        self._chunk(buf, c0, c1, off)
                    elif op == OP_SCHEMA:
                        self._schema(buf, c0)
                    elif op == OP_CHANNEL:
                        self._channel(buf, c0)
                    elif op == OP_METADATA:
                        self._metadata(buf, c0)
                    elif op == OP_DATA_END and top:
                        self.data_end = True
                    elif op == OP_FOOTER and top:
                        self.footer = True
                        off = c1
                        break
                off = c1
                if top and self.progress is not None and off >= next_report:
                    self.progress(off, size)
                    next_report = off + (1 << 22)
        finally:
            if starts:
                if arr is None:
                    arr = np.frombuffer(buf, dtype=np.uint8)
                self._messages(arr, starts, lens, heads)
        return off

    def _chunk(self, buf, c0, c1, rec_off):
        _start, _end, usize, crc = _CHUNK.unpack_from(buf, c0)
        comp, off = _parse_str(buf, c0 + _CHUNK.size)
        (rlen,) = struct.unpack_from("<Q", buf, off)
        off += 8
        if off + rlen > c1:
            raise RecordingError(f"{self.path}: malformed chunk at byte {rec_off}")
        try:
            data = _decompress(comp, buf[off:off + rlen], usize)
        except RecordingError:
            raise
        except Exception as exc:                # corrupt compressed data
            self._truncate(rec_off, f"chunk cannot be decompressed ({exc})")
            raise _Stop from None
        if len(data) != usize or (crc and zlib.crc32(data) != crc):
            self._truncate(rec_off, "chunk fails its CRC / size check")
            raise _Stop
        self._walk(data, 0, len(data), top=False)

    def _partial_chunk(self, buf, c0, size):
        """Salvage the complete records at the start of a chunk cut off by the end of file."""
        try:
            _start, _end, usize, _crc = _CHUNK.unpack_from(buf, c0)
            comp, off = _parse_str(buf, c0 + _CHUNK.size)
            off += 8
            data = bytes(buf[off:size])
            if comp == "zstd":
                import zstandard
                data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            elif comp == "lz4":
                import lz4.frame
                data = lz4.frame.LZ4FrameDecompressor().decompress(data)
            elif comp != "":
                return
        except Exception:                       # too little left to decode anything
            return
        n_before = self.message_count
        self._walk(data, 0, len(data), top=False)
        if self.truncation is not None:
            self.truncation["salvaged_messages"] = self.message_count - n_before

    def _truncate(self, off, reason):
        if self.truncation is None:
            self.truncation = {"offset": int(off), "reason": reason}

    def run(self):
        path = self.path
        with open(path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(0)
            if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
                raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
            if size == len(MAGIC):
                self._truncate(len(MAGIC), "file ends after the magic")
                return size
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                try:
                    stop = self._walk(mm, len(MAGIC), size, top=True)
                except _Stop:
                    stop = self.truncation["offset"]
                if self.truncation is None and not self.footer:
                    self._truncate(stop, "file ends without a footer")
                elif self.truncation is None and mm[size - len(MAGIC):] != MAGIC:
                    self._truncate(size, "no closing MCAP magic")
            finally:
                try:
                    mm.close()
                except BufferError:         # a view still referenced by a traceback: GC closes
                    pass
        if self.progress is not None:
            self.progress(size, size)
        return size


class _Stop(Exception):
    pass


def _diagnostic_array(buf: bytes):
    """(stamp_s, [(level, name, message, hardware_id, [(key, value)])]) of a DiagnosticArray CDR."""
    sec, nsec = struct.unpack_from("<iI", buf, 4)
    _, off = _cdr_string(buf, 12)              # frame_id
    off = _align(off, 4)
    (ns,) = _U32.unpack_from(buf, off)
    off += 4
    out = []
    for _ in range(ns):
        level = buf[off]
        off += 1
        name, off = _cdr_string(buf, off)
        message, off = _cdr_string(buf, off)
        hwid, off = _cdr_string(buf, off)
        off = _align(off, 4)
        (nv,) = _U32.unpack_from(buf, off)
        off += 4
        kvs = []
        for _ in range(nv):
            k, off = _cdr_string(buf, off)
            v, off = _cdr_string(buf, off)
            kvs.append((k, v))
        out.append((level, name, message, hwid, kvs))
    return sec + nsec * 1e-9, out


def _parse_events(ch: _Channel) -> list:
    events = []
    for lg, _pb, data in ch.raw:
        t, statuses = _diagnostic_array(data)
        for level, _name, message, _hw, kvs in statuses:
            ev = dict(kvs)
            ev["t"] = t
            ev["log_ns"] = int(lg)
            ev["level"] = int(level)
            ev["message"] = message
            for key in ("actuator", "step"):
                if key in ev:
                    ev[key] = int(ev[key])
            for key in ("value", "rho", "u_stuck", "requested_time"):
                if key in ev:
                    ev[key] = float(ev[key])
            events.append(ev)
    return events


def read_columnar(path, progress: Callable[[int, int], None] | None = None,
                  require_hyst: bool = True) -> ColumnarRecording:
    """Read a recording into columns. Raises RecordingError for files that are not MCAP or not
    hyst_adaptive recordings (no '{METADATA_NAME}' metadata); a truncated file is not an error."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        raise RecordingError(f"{path}: is a directory, not an MCAP recording")
    sc = _Scanner(path, progress)
    try:
        size = sc.run()
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise RecordingError(f"{path}: malformed MCAP ({exc})") from None
    meta = sc.metadata.get(METADATA_NAME)
    if require_hyst and meta is None and sc.truncation is not None:
        raise RecordingError(f"{path}: truncated at byte {sc.truncation['offset']} of {size} "
                             f"({sc.truncation['reason']}) before the '{METADATA_NAME}' metadata "
                             f"record: nothing to analyse")
    if require_hyst and meta is None:
        what = ("no metadata record at all" if not sc.metadata
                else f"metadata records: {', '.join(sorted(sc.metadata))}")
        raise RecordingError(f"{path}: not a hyst_adaptive recording (no '{METADATA_NAME}' "
                             f"metadata record; {what})")
    topics, events = {}, []
    for c in sc.channels.values():
        if c.datatype == DIAGNOSTIC_ARRAY and c.topic == TOPIC_FAULT_EVENTS:
            events = _parse_events(c)
        topics[c.topic] = c.finish()
    trunc = None
    if sc.truncation is not None:
        trunc = dict(sc.truncation, file_size=size,
                     last_log_time_s=None if sc.last_log is None else sc.last_log * 1e-9,
                     messages_read=sc.message_count, data_section_complete=sc.data_end)
    return ColumnarRecording(
        path=path, file_size=size, metadata=dict(meta or {}),
        end=sc.metadata.get(END_METADATA_NAME), topics=topics, events=events,
        truncated=trunc is not None, truncation=trunc,
        other_metadata={k: v for k, v in sc.metadata.items()
                        if k not in (METADATA_NAME, END_METADATA_NAME)},
        message_count=sc.message_count)


@dataclass
class RawMessages:
    """Undecoded messages (for replay): ``messages`` = [(log_ns, publish_ns, topic, bytes)]
    sorted by log time (stable), ``types`` = {topic: datatype}."""

    path: Path
    metadata: dict
    types: dict
    messages: list
    truncation: dict | None


class _RawScanner(_Scanner):
    def __init__(self, path, topics=None):
        super().__init__(path, None)
        self.topics = None if topics is None else set(topics)
        self.raw: list = []

    def _messages(self, buf, starts, lens, heads):
        chans = self.channels
        keep = self.topics
        for s, ln, (cid, lg, pb) in zip(starts, lens, heads):
            c = chans.get(cid)
            if c is None:
                raise RecordingError(f"{self.path}: message on undeclared channel {cid}")
            if keep is None or c.topic in keep:
                self.raw.append((lg, pb, c.topic, buf[s + _MSG.size:s + ln].tobytes()))
        self.message_count += len(starts)
        if heads:
            self.last_log = max(self.last_log or 0, max(h[1] for h in heads))


def read_raw_messages(path, topics=None, require_hyst: bool = True) -> RawMessages:
    """All messages (optionally only ``topics``) as raw CDR bytes, for republishing."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    sc = _RawScanner(path, topics)
    try:
        size = sc.run()
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise RecordingError(f"{path}: malformed MCAP ({exc})") from None
    meta = sc.metadata.get(METADATA_NAME)
    if require_hyst and meta is None:
        raise RecordingError(f"{path}: not a hyst_adaptive recording (no '{METADATA_NAME}' "
                             f"metadata record)")
    types = {c.topic: c.datatype for c in sc.channels.values()}
    if topics is not None:
        missing = [t for t in topics if t not in types]
        if missing:
            raise RecordingError(f"{path}: recording has no topic(s) {', '.join(missing)} "
                                 f"(present: {', '.join(sorted(types))})")
        types = {t: types[t] for t in topics}
    sc.raw.sort(key=lambda r: r[0])
    trunc = None if sc.truncation is None else dict(
        sc.truncation, file_size=size,
        last_log_time_s=None if sc.last_log is None else sc.last_log * 1e-9)
    return RawMessages(path=path, metadata=dict(meta or {}), types=types, messages=sc.raw,
                       truncation=trunc)
