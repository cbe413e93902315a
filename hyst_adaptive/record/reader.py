"""The one reader of hyst_adaptive recordings (MCAP, recording formats 1 and 2): fast,
read-only, columnar.

The records are read with the mcap package's sequential reader
(:class:`mcap.stream_reader.StreamReader`): it reads the file from the start and needs no footer
or summary, decompresses the chunks (zstd/lz4) and checks their CRCs and the data-section CRC.
A recording cut off by a crash is therefore read as far as the library yields complete records
and reported as truncated, with the byte offset where the unreadable part starts (the end of the
last complete record, from the file position) and the last sample time reached. The library
yields the messages of a chunk only once the whole chunk has been read and decompressed, so the
messages of a chunk that was being written when the recording stopped (up to the recorder's
chunk size, 1 MiB uncompressed by default) are lost; a chunk that fails its CRC, or a record that
cannot be read, ends the reading the same way (everything before it is kept).

Decoding is done here, not by the library: the messages are gathered per channel in batches and,
because every JointState of a topic has the same CDR layout (same frame_id and names), decoded
with numpy as fixed-offset columns: a float64 sample costs 8 bytes in ``values`` plus 24 bytes
per *message* for the three int64 time stamps, not a Python object per value. Messages whose
layout differs from the topic's are decoded one by one.

Namespaces: a stack run in a ROS namespace is recorded under its full topic names
(``/rig1/plant/state``) with the namespace in the metadata (``namespace``). The reader strips
it, so that a namespaced recording and a plain one read alike (``Recording.topics`` by the
table's names, ``Recording.namespace`` the namespace); a file without the key (recorded by
another tool) has its namespace found from its topic names (``topics.find_namespace``).

Nothing is ever written: the file is opened ``rb``.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from mcap.exceptions import McapError, RecordLengthLimitExceeded, UnsupportedCompressionError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from hyst_adaptive.record.cdr import (STAMP_END, STAMP_OFFSET, RejectedInput, cdr_stamps_ns,
                                     joint_state_layout, parse_diagnostic_array, parse_joint_state)
from hyst_adaptive.record.events import fault_event_from_values, link_event_from_values
from hyst_adaptive.record.qos import QOS_KEY, parse_offered_qos_profiles
from hyst_adaptive.record.topics import (CLOCK, DIAGNOSTIC_ARRAY, END_METADATA_NAME, JOINT_STATE,
                                         METADATA_NAME, NAMESPACE_KEY,
                                         READABLE_FORMAT_VERSIONS, RUN_METADATA_NAME,
                                         TOPIC_CLOCK, TOPIC_FAULT_EVENTS, TOPIC_LINK_EVENTS,
                                         TOPIC_START, TOPIC_STATE, Qos, find_namespace,
                                         in_namespace, normalize_namespace, strip_namespace)


class RecordingError(ValueError):
    """A file is not a readable hyst_adaptive recording."""


try:                                           # what the library's decompressors raise
    from zstandard import ZstdError as _ZstdError
except ImportError:                            # pragma: no cover
    class _ZstdError(Exception):
        pass

__all__ = ["MAGIC", "TopicData", "Recording", "read_recording", "RecordingError", "RawMessages",
           "read_raw_messages", "ABSOLUTE_NS"]

#: a time column at or beyond this many nanoseconds (~1973) holds absolute (ROS, wall-clock)
#: times, not times since the run's start: no run is that long (durations are < 1e7 s)
ABSOLUTE_NS = 10 ** 17

MAGIC = b"\x89MCAP0\r\n"

#: errors of the mcap reader that end the reading at the current record (cut file, corrupt data)
_READ_ERRORS = (McapError, struct.error, ValueError, RuntimeError, EOFError, _ZstdError)
#: messages gathered before they are handed to their channels' numpy decoding
_BATCH = 8192
#: progress callback interval [bytes]
_PROGRESS_EVERY = 1 << 22

#: types whose first field is a std_msgs/Header (its stamp: cdr.STAMP_OFFSET)
_HEADER_TYPES = {JOINT_STATE, DIAGNOSTIC_ARRAY}


@dataclass
class TopicData:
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
    #: what the publishers offered (channel metadata ``offered_qos_profiles``), if recorded
    offered_qos: Qos | None = None

    @property
    def count(self) -> int:
        return int(self.log_ns.size)

    @property
    def t(self) -> np.ndarray:
        """Sample times [s] of the run (t = 0 at its start): header.stamp (Clock: the clock
        value), else the log time."""
        return (self.log_ns if self.stamp_ns is None else self.stamp_ns) * 1e-9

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
class Recording:
    path: Path
    file_size: int
    metadata: dict                     # the 'hyst_adaptive' metadata record
    end: dict | None                   # 'hyst_adaptive.end' (None: no clean finish)
    topics: dict                       # topic -> TopicData
    events: list                       # fault events (dicts), in file order
    link_events: list = field(default_factory=list)   # /links/events (dicts), by time
    truncated: bool = False
    truncation: dict | None = None     # {offset, file_size, reason, last_log_time_s}
    other_metadata: dict = field(default_factory=dict)
    message_count: int = 0
    #: the absolute time [ns] of the run's t = 0, subtracted from absolute time columns on
    #: reading (0: the file's times were relative already)
    time_origin_ns: int = 0
    #: the ROS namespace the stack ran in ("/": none); ``topics`` are named without it
    namespace: str = "/"

    @property
    def scenario_dict(self) -> dict:
        try:
            return json.loads(self.metadata["scenario"])
        except (KeyError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{self.path}: metadata '{METADATA_NAME}' has no valid "
                                 f"'scenario' JSON ({exc})") from None

    def __getitem__(self, topic: str) -> TopicData:
        tc = self.topics.get(topic)
        if tc is None or tc.count == 0:
            raise RecordingError(f"{self.path}: recording lacks topic {topic} "
                                 f"(present: {', '.join(sorted(self.topics)) or 'none'})")
        return tc

    def require(self, topics) -> None:
        missing = [t for t in topics if t not in self.topics or self.topics[t].count == 0]
        if missing:
            why = ""
            if self.truncation is not None:
                why = (f"; the file is truncated at byte {self.truncation['offset']} "
                       f"({self.truncation['reason']}), the messages of a chunk cut off there "
                       f"are lost")
            raise RecordingError(f"{self.path}: recording lacks topic(s) {', '.join(missing)} "
                                 f"needed for the analysis (present: "
                                 f"{', '.join(sorted(self.topics)) or 'none'}{why})")


class _Channel:
    """Accumulates the decoded columns of one channel chunk by chunk."""

    def __init__(self, topic: str, datatype: str, qos: Qos | None = None):
        self.topic, self.datatype = topic, datatype
        self.qos = qos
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
            self.stamp.append(cdr_stamps_ns(buf, data_off, data_len))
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
            lay = joint_state_layout(first)
            if not lay.little:
                raise RejectedInput("malformed", "big-endian JointState")
            pos_off, npos = lay.position_offset, lay.positions
            self.names = lay.names
            self.layout = (n, np.frombuffer(first, np.uint8), pos_off, npos)
        L, tmpl, pos_off, npos = self.layout
        out = np.empty((data_off.size, npos), dtype=np.float64)
        same = data_len == L
        if same.any():
            rows = buf[data_off[same][:, None] + np.arange(L)[None, :]]
            # everything but the stamp and the values must match the template
            fixed = np.ones(L, dtype=bool)
            fixed[STAMP_OFFSET:STAMP_END] = False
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
            _ns, names, v = parse_joint_state(buf[o:o + n].tobytes())
            row = np.full(npos, np.nan)
            for nm, x in zip(names, v):
                if nm in self.names:
                    row[self.names.index(nm)] = x
            out[k] = row
            self.irregular += 1
        self.vals.append(out)

    def finish(self) -> TopicData:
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
        return TopicData(topic=self.topic, datatype=self.datatype, log_ns=log,
                         publish_ns=pub, stamp_ns=stamp, names=list(self.names or []),
                         values=vals, irregular=self.irregular, offered_qos=self.qos)


class _Records:
    """Reads the records with :class:`mcap.stream_reader.StreamReader` and hands the messages
    to :meth:`_messages` in batches (in file order)."""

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

    def _batch(self, msgs: list):
        self._messages([m.channel_id for m in msgs], [m.log_time for m in msgs],
                       [m.publish_time for m in msgs], [m.data for m in msgs])

    def _messages(self, cids: list, logs: list, pubs: list, datas: list):
        """Dispatch a batch of messages to their channels (decoded per channel with numpy)."""
        buf = np.frombuffer(b"".join(datas), dtype=np.uint8)
        data_len = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
        data_off = np.zeros_like(data_len)
        np.cumsum(data_len[:-1], out=data_off[1:])
        ch = np.array(cids, dtype=np.int64)
        log = np.array(logs, dtype=np.int64)
        pub = np.array(pubs, dtype=np.int64)
        for cid in np.unique(ch).tolist():
            c = self._channel_of(cid)
            sel = ch == cid
            try:
                c.add(buf, data_off[sel], data_len[sel], log[sel], pub[sel])
            except (struct.error, UnicodeDecodeError, IndexError, RejectedInput) as exc:
                raise RecordingError(f"{self.path}: malformed {c.datatype} message on "
                                     f"{c.topic} ({exc})") from None
        self.message_count += len(cids)
        self.last_log = max(self.last_log or 0, int(log.max()))

    def _channel_of(self, cid: int) -> _Channel:
        c = self.channels.get(cid)
        if c is None:
            raise RecordingError(f"{self.path}: message on undeclared channel {cid}")
        return c

    def _record(self, rec):
        t = type(rec)
        if t is Schema:
            self.schemas[rec.id] = rec.name
        elif t is Channel:
            if rec.id not in self.channels:     # the summary repeats the channels
                self.channels[rec.id] = _Channel(
                    rec.topic, self.schemas.get(rec.schema_id, ""),
                    parse_offered_qos_profiles((rec.metadata or {}).get(QOS_KEY)))
        elif t is Metadata:
            if rec.name == METADATA_NAME:
                _check_version(rec.metadata, self.path)
            self.metadata[rec.name] = dict(rec.metadata)
        elif t is DataEnd:
            self.data_end = True
        elif t is Footer:
            self.footer = True

    def _stopped(self, exc: Exception, pos: int, now: int, size: int, finished: bool):
        """The reader raised ``exc``; ``pos`` is the end of the last complete record read, ``now``
        the file position reached, ``finished``: the file ends with the closing MCAP magic (so
        it was not cut off: the data are corrupt)."""
        if isinstance(exc, CRCValidationError):
            what = "chunk" if isinstance(exc.record, Chunk) else "data section"
            reason = (f"{what} fails its CRC check (expected 0x{exc.expected:08x}, "
                      f"calculated 0x{exc.actual:08x})")
        elif self.footer:
            reason = "no closing MCAP magic after the footer"
        elif finished:
            reason = (f"corrupt record (the file ends with the MCAP magic, it is not cut off; "
                      f"{type(exc).__name__}: {exc})")
        elif now >= size and pos >= size:
            reason = ("file ends after the magic" if pos <= len(MAGIC)
                      else "file ends without a footer")
        elif now >= size or isinstance(exc, RecordLengthLimitExceeded):
            # (a record longer than the file (the reader's limit) extends past its end too)
            reason = (f"record cut off by the end of the file ({size - pos} bytes of an "
                      f"incomplete record)")
        elif isinstance(exc, (_ZstdError, RuntimeError)):
            reason = f"chunk cannot be decompressed ({exc})"
        else:
            reason = f"unreadable record ({type(exc).__name__}: {exc})"
        self.truncation = {"offset": int(pos), "reason": reason}

    def run(self) -> int:
        path = self.path
        with open(path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(0)
            if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
                raise RecordingError(f"{path}: not an MCAP file (no MCAP magic at the start)")
            fh.seek(0)
            # no record can be longer than the file: a cut or corrupt length fails at once
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=max(size, 1))
            tell, record, progress = fh.tell, self._record, self.progress
            pos = len(MAGIC)                    # end of the last complete record
            next_report = _PROGRESS_EVERY
            batch: list = []                    # Message records not yet dispatched
            pending = batch.append
            next_record = reader.records.__next__
            while True:
                try:                            # only the library's reading is guarded here
                    rec = next_record()
                except StopIteration:           # footer and closing magic read
                    break
                except UnsupportedCompressionError as exc:
                    raise RecordingError(f"{path}: {exc}") from None
                except _READ_ERRORS as exc:     # cut off, corrupt, CRC failure: stop here
                    now = tell()
                    fh.seek(max(size - len(MAGIC), 0))
                    self._stopped(exc, pos, now, size,
                                  finished=size >= 2 * len(MAGIC) and fh.read() == MAGIC)
                    break
                if type(rec) is Message:
                    pending(rec)
                    if len(batch) >= _BATCH:
                        self._batch(batch)
                        batch = []
                        pending = batch.append
                else:
                    if batch:                   # keep messages after the channels they use
                        self._batch(batch)
                        batch = []
                        pending = batch.append
                    record(rec)
                pos = tell()
                if progress is not None and pos >= next_report:
                    progress(pos, size)
                    next_report = pos + _PROGRESS_EVERY
            if batch:
                self._batch(batch)
        if progress is not None:
            progress(size, size)
        return size


def _parse_events(ch: _Channel, from_values=fault_event_from_values, origin: int = 0) -> list:
    """The events of a channel on the run's time line: ``t`` [s] from the stamp (less
    ``origin`` when the stamp is absolute), ``stamp_ns`` the stamp as recorded."""
    events = []
    for lg, _pb, data in ch.raw:
        ns, statuses = parse_diagnostic_array(data)
        rel = ns - origin if origin and ns >= ABSOLUTE_NS else ns     # exact, in integers
        if origin and lg >= ABSOLUTE_NS:
            lg -= origin
        for level, _name, message, _hw, kvs in statuses:
            ev = from_values(dict(kvs))
            ev["t"] = rel * 1e-9
            ev["stamp_ns"] = ns
            ev["log_ns"] = int(lg)
            ev["level"] = int(level)
            ev["message"] = message
            events.append(ev)
    return events


def _time_origin(topics: dict, end: dict | None, run: dict | None = None, path="") -> int:
    """The absolute time of the run's t = 0 when a recording carries absolute times (ROS time
    stamps in realtime), else 0. From, in order: the metadata record ``hyst_adaptive.run``
    (written by the recorder when the run starts, so a file cut short has it too), the
    recorded /stack/start (its value is the wall time of t = 0), the end record's ``epoch_ns``,
    or the first /clock or /plant/state stamp (the plant's first sample, t = 0 up to a tick).
    Relative recordings (simulate, lockstep, realtime stamped with run time) give 0 and are
    read unchanged."""
    if run:
        try:
            epoch = int(run["epoch_ns"])
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"{path}: metadata '{RUN_METADATA_NAME}' has no valid epoch_ns "
                                 f"({run})") from None
        return epoch if run.get("stamps") == "ros" and epoch >= ABSOLUTE_NS else 0
    start = topics.get(TOPIC_START)
    if start is not None and start.count and start.stamp_ns is not None \
            and int(start.stamp_ns[-1]) >= ABSOLUTE_NS:
        return int(start.stamp_ns[-1])
    try:
        epoch = int((end or {}).get("epoch_ns", 0))
    except (TypeError, ValueError):
        epoch = 0
    if epoch >= ABSOLUTE_NS:
        return epoch
    for topic in (TOPIC_CLOCK, TOPIC_STATE):
        tc = topics.get(topic)
        if tc is not None and tc.count and tc.stamp_ns is not None \
                and int(tc.stamp_ns.min()) >= ABSOLUTE_NS:
            return int(tc.stamp_ns.min())
    return 0


def _shifted(tc: TopicData, origin: int) -> TopicData:
    """``tc`` with each absolute time column moved to the run's time axis (t = 0 at ``origin``);
    relative columns stay (a recorder's receive time may be relative while stamps are not)."""
    done: dict = {}

    def shift(a):
        if a is None or not a.size or int(a.min()) < ABSOLUTE_NS:
            return a
        if id(a) not in done:
            b = a - origin
            b.flags.writeable = False
            done[id(a)] = b
        return done[id(a)]
    return TopicData(topic=tc.topic, datatype=tc.datatype, log_ns=shift(tc.log_ns),
                     publish_ns=shift(tc.publish_ns), stamp_ns=shift(tc.stamp_ns),
                     names=tc.names, values=tc.values, irregular=tc.irregular,
                     offered_qos=tc.offered_qos)


def _namespace_of(meta: dict | None, topics, path) -> str:
    """The recorded stack's namespace: the metadata key, else found from the topic names."""
    recorded = (meta or {}).get(NAMESPACE_KEY)
    if recorded is None:
        return find_namespace(topics)
    try:
        return normalize_namespace(recorded)
    except ValueError as exc:
        raise RecordingError(f"{path}: metadata '{METADATA_NAME}': {exc}") from None


def _strip_channels(channels, ns: str) -> None:
    """Name the channels by the table's names (``ns`` stripped); a channel outside ``ns`` keeps
    its name unless one of the stack's has it."""
    if ns == "/":
        return
    stripped = {strip_namespace(ns, c.topic) for c in channels if c.topic.startswith(ns + "/")}
    for c in channels:
        if c.topic.startswith(ns + "/"):
            c.topic = strip_namespace(ns, c.topic)
        elif c.topic in stripped:
            c.topic = "(outside the namespace) " + c.topic


def _strip_end(end: dict | None, ns: str) -> dict | None:
    """The end record with the recorder's ``dropped_by_topic`` keys by the table's names."""
    if ns == "/" or not end or not end.get("dropped_by_topic"):
        return end
    try:
        counts = json.loads(end["dropped_by_topic"])
    except json.JSONDecodeError:
        return end                   # analysis/drops.py reports the malformed value
    if not isinstance(counts, dict):
        return end
    return dict(end, dropped_by_topic=json.dumps(
        {strip_namespace(ns, k): v for k, v in counts.items()}, sort_keys=True))


def _check_version(meta: dict, path) -> None:
    """A file of a format version this code does not know is refused, at its metadata record
    (the file's start): what changed in that version (the meaning of a topic, as from 1 to 2)
    would otherwise be read wrongly without an error. A record without the key is read."""
    version = meta.get("format_version")
    if version is not None and str(version) not in READABLE_FORMAT_VERSIONS:
        reads = ", ".join(READABLE_FORMAT_VERSIONS)
        raise RecordingError(f"{path}: recording format version {version!r} is unknown to this "
                             f"hyst_adaptive (it reads versions {reads}): read it with the version "
                             f"that wrote it (tool_version {meta.get('tool_version', '?')})")


def _recording_path(path) -> Path:
    """``path`` as a Path, or RecordingError if it is missing or a directory."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        raise RecordingError(f"{path}: is a directory, not an MCAP recording")
    return path


def read_recording(path, progress: Callable[[int, int], None] | None = None,
                  require_hyst: bool = True) -> Recording:
    """Read a recording into columns. Raises RecordingError for files that are not MCAP or not
    hyst_adaptive recordings (no '{METADATA_NAME}' metadata); a truncated file is not an error."""
    path = _recording_path(path)
    sc = _Records(path, progress)
    size = sc.run()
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
    namespace = _namespace_of(meta, [c.topic for c in sc.channels.values()], path)
    _strip_channels(sc.channels.values(), namespace)
    topics, events, link_events = {}, [], []
    try:
        for c in sc.channels.values():
            topics[c.topic] = c.finish()
        origin = _time_origin(topics, sc.metadata.get(END_METADATA_NAME),
                              sc.metadata.get(RUN_METADATA_NAME), path)
        if origin:
            topics = {t: _shifted(tc, origin) for t, tc in topics.items()}
        for c in sc.channels.values():
            if c.datatype == DIAGNOSTIC_ARRAY and c.topic == TOPIC_FAULT_EVENTS:
                events = _parse_events(c, origin=origin)
            elif c.datatype == DIAGNOSTIC_ARRAY and c.topic == TOPIC_LINK_EVENTS:
                link_events = _parse_events(c, link_event_from_values, origin)
    except (struct.error, UnicodeDecodeError, IndexError) as exc:
        raise RecordingError(f"{path}: malformed message ({exc})") from None
    trunc = None
    if sc.truncation is not None:
        last = sc.last_log
        if last is not None and origin and last >= ABSOLUTE_NS:
            last -= origin
        trunc = dict(sc.truncation, file_size=size,
                     last_log_time_s=None if last is None else last * 1e-9,
                     messages_read=sc.message_count, data_section_complete=sc.data_end)
    return Recording(
        path=path, file_size=size, metadata=dict(meta or {}),
        end=_strip_end(sc.metadata.get(END_METADATA_NAME), namespace), topics=topics,
        events=events,
        link_events=sorted(link_events, key=lambda e: e["t"]),
        truncated=trunc is not None, truncation=trunc,
        other_metadata={k: v for k, v in sc.metadata.items()
                        if k not in (METADATA_NAME, END_METADATA_NAME)},
        message_count=sc.message_count, time_origin_ns=origin, namespace=namespace)


@dataclass
class RawMessages:
    """Undecoded messages (for replay): ``messages`` = [(log_ns, publish_ns, topic, bytes)]
    sorted by log time (stable), ``types`` = {topic: datatype}, by the names recorded (full
    names: ``namespace`` not stripped)."""

    path: Path
    metadata: dict
    types: dict
    messages: list
    truncation: dict | None
    #: {topic: Qos offered when it was recorded (None: the file does not say)}
    qos: dict = field(default_factory=dict)
    #: the ROS namespace the stack ran in ("/": none), as ``Recording.namespace``
    namespace: str = "/"


class _RawRecords(_Records):
    def __init__(self, path, topics=None):
        super().__init__(path, None)
        self.topics = None if topics is None else set(topics)
        self.raw: list = []
        #: the metadata's namespace once read (it precedes the channels); None: not known
        #: (yet), every message is kept and the selection made at the end
        self.namespace: str | None = None

    def _record(self, rec):
        super()._record(rec)
        if type(rec) is Metadata and rec.name == METADATA_NAME \
                and rec.metadata.get(NAMESPACE_KEY) is not None:
            try:
                self.namespace = normalize_namespace(rec.metadata[NAMESPACE_KEY])
            except ValueError:
                pass                   # refused with the reason once the file is read

    def wanted(self, topic: str) -> bool:
        """``topic`` may be selected: given by its recorded name or by the table's name."""
        keep, ns = self.topics, self.namespace
        return keep is None or ns is None or topic in keep or strip_namespace(ns, topic) in keep

    def _messages(self, cids, logs, pubs, datas):
        topic_of = {cid: self._channel_of(cid).topic for cid in set(cids)}
        keep = {cid for cid, t in topic_of.items() if self.wanted(t)}
        self.raw.extend((lg, pb, topic_of[cid], data)
                        for cid, lg, pb, data in zip(cids, logs, pubs, datas) if cid in keep)
        self.message_count += len(cids)
        self.last_log = max(self.last_log or 0, max(logs))


def read_raw_messages(path, topics=None, require_hyst: bool = True) -> RawMessages:
    """All messages (optionally only ``topics``) as raw CDR bytes, for republishing."""
    path = _recording_path(path)
    sc = _RawRecords(path, topics)
    size = sc.run()
    meta = sc.metadata.get(METADATA_NAME)
    if require_hyst and meta is None:
        raise RecordingError(f"{path}: not a hyst_adaptive recording (no '{METADATA_NAME}' "
                             f"metadata record)")
    types = {c.topic: c.datatype for c in sc.channels.values()}
    namespace = _namespace_of(meta, list(types), path)
    if topics is not None:
        full = {t: (t if t in types else in_namespace(namespace, t)) for t in topics}
        missing = [t for t, f in full.items() if f not in types]
        if missing:
            raise RecordingError(f"{path}: recording has no topic(s) {', '.join(missing)} "
                                 f"(present: {', '.join(sorted(types))})")
        types = {f: types[f] for f in full.values()}
        if sc.namespace is None:       # kept while the namespace was not known
            sc.raw = [r for r in sc.raw if r[2] in types]
    sc.raw.sort(key=lambda r: r[0])
    trunc = None if sc.truncation is None else dict(
        sc.truncation, file_size=size,
        last_log_time_s=None if sc.last_log is None else sc.last_log * 1e-9)
    qos = {c.topic: c.qos for c in sc.channels.values() if c.topic in types}
    return RawMessages(path=path, metadata=dict(meta or {}), types=types, messages=sc.raw,
                       truncation=trunc, qos=qos, namespace=namespace)
