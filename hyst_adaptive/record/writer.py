"""Writing recordings: the MCAP writer (chunked, zstd, salvage after a failed write), a
``simulate`` result as a recording, and the output preflight every command runs before a run.

The layout is the recording format (docs/recording.md): per-sample topics stamped with t_k,
event topics, the resolved scenario as metadata, an end record on a clean finish.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer, MessageIndex, Metadata
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer as McapWriter

from hyst_adaptive import __version__
from hyst_adaptive.core.config import ConfigError, Scenario
from hyst_adaptive.core.timebase import time_ns
from hyst_adaptive.record.cdr import JointStateEncoder, encode_clock, msgdef, typestore
from hyst_adaptive.record.events import (diagnostic_array, fault_event_status,
                                         link_event_status)
from hyst_adaptive.record.qos import QOS_KEY, offered_qos_profiles
from hyst_adaptive.record.topics import (CLOCK, DIAGNOSTIC_ARRAY, END_METADATA_NAME,
                                         FORMAT_VERSION, JOINT_STATE, METADATA_NAME,
                                         NAMESPACE_KEY, TOPIC_ADAPTATION, TOPIC_CLOCK,
                                         TOPIC_COMMAND, TOPIC_ESTIMATES, adaptation_names,
                                         TOPIC_FAULT_EVENTS, TOPIC_LINK_EVENTS, TOPIC_REFERENCE,
                                         TOPIC_STATE, TOPIC_TRACKING_ERROR, actuator_topic,
                                         in_namespace, normalize_namespace, signal_names,
                                         strip_namespace, topic_qos)

__all__ = ["RecordingWriter", "write_simulation", "check_output", "check_output_dir",
           "estimate_recording_bytes", "OutputError", "writing",
           "BYTES_PER_MESSAGE", "RECORDING_OVERHEAD", "WRITE_FAILED"]

#: exit status of the recorder, and of ``launch``, when writing the recording failed mid-run;
#: also of every command whose output (a recording, JSON, figures, a report) could not be written
WRITE_FAILED = 4


class OutputError(Exception):
    """An output could not be written (disk full, I/O error) after the preflight passed: the
    message names the option, the file and the error. The command exits with WRITE_FAILED; what
    it wrote before stays as it is."""


@contextlib.contextmanager
def writing(path, option: str):
    """Turns an OSError raised while writing ``path`` (a file, or the directory figures go to)
    into an OutputError naming ``option``, the file (the one the error names, if any) and the
    errno text."""
    try:
        yield
    except OSError as exc:
        where = exc.filename or path
        raise OutputError(f"{option}: cannot write {where}: {exc.strerror or exc}") from None

# Recording size, measured on paper_stuck (m = 2) through the stack: lockstep 251-256 B per step
# for its 8 per-sample messages + /diagnostics (zstd chunks of 256 KiB), i.e. ~32 B per message;
# realtime (irregular stamps compress worse) ~330 B per step, ~41 B per message. The estimate
# allows 48 B per message per step and a fixed overhead.
BYTES_PER_MESSAGE = 48
RECORDING_OVERHEAD = 1 << 20

#: an MCAP Message record's opcode, length, channel id, sequence, log and publish time
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_OP = int(Opcode.MESSAGE)


class RecordingWriter:
    """Writes a recording: messages as dicts (encoded here) or as CDR bytes (from rclpy).

    Every channel carries the QoS its publishers offer (``offered_qos_profiles``, rosbag2's
    form, record/qos.py) for the run's ``mode`` (``extra["mode"]``: lockstep, realtime or
    simulate).

    ``namespace``: the ROS namespace of the recorded stack, stored as the metadata key
    ``namespace``; the topics are written under their full names (``/rig1/plant/state``, the
    caller's), and the reader strips the namespace again."""

    def __init__(self, path, scenario_dict: dict, source: str, extra: dict | None = None,
                 chunk_size: int = 1 << 20, namespace: str = "/"):
        self.namespace = normalize_namespace(namespace)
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
                "tool_version": __version__, NAMESPACE_KEY: self.namespace}
        meta.update({k: str(v) for k, v in (extra or {}).items()})
        self.mode = str((extra or {}).get("mode", "lockstep"))
        self._w.add_metadata(METADATA_NAME, meta)
        self._closed = False
        # what sync() last handed to the OS, on a record boundary: a failed write is cut back to it
        self.synced_bytes = 0
        self.synced_count = 0
        self.finished = False           # close() completed: the file has its footer
        self._salvaged = False
        # The message path of mcap's Writer.add_message (mcap 1.6.0, pinned) without a Message
        # object and a dozen stream calls per message: the same record bytes, chunk index and
        # statistics, from its chunk builder and statistics (a third of the cost per message;
        # test_recording_codec checks the file is byte for byte the one add_message writes).
        # Any other mcap layout falls back to add_message.
        self._chunk_size = chunk_size
        self._chunk = getattr(self._w, "_Writer__chunk_builder", None)
        self._stats = getattr(self._w, "_Writer__statistics", None)
        self._finalize = getattr(self._w, "_Writer__finalize_chunk", None)
        self.fast = (type(self._chunk) is ChunkBuilder and self._finalize is not None
                     and hasattr(self._stats, "channel_message_counts")
                     and hasattr(self._chunk.record_writer, "_buffer"))

    def channel(self, topic: str, datatype: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(datatype)
            if sid is None:
                sid = self._w.register_schema(datatype, SchemaEncoding.ROS2,
                                              msgdef(datatype).encode())
                self._schemas[datatype] = sid
            ch = self._w.register_channel(topic, MessageEncoding.CDR, sid, metadata={
                QOS_KEY: offered_qos_profiles(topic_qos(strip_namespace(self.namespace, topic),
                                                        self.mode))})
            self._channels[topic] = ch
        return ch

    def write_raw(self, topic: str, datatype: str, data: bytes, log_ns: int,
                  publish_ns: int | None = None) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self.channel(topic, datatype)
        pub = log_ns if publish_ns is None else publish_ns
        if not self.fast:
            self._w.add_message(ch, log_time=log_ns, data=data, publish_time=pub,
                                sequence=self.count)
            self.count += 1
            return
        st = self._stats                   # Writer.add_message
        if st.message_count == 0 or log_ns < st.message_start_time:
            st.message_start_time = log_ns
        if log_ns > st.message_end_time:
            st.message_end_time = log_ns
        st.channel_message_counts[ch] += 1
        st.message_count += 1
        cb = self._chunk                   # ChunkBuilder.add_message
        if cb.num_messages == 0 or log_ns < cb.message_start_time:
            cb.message_start_time = log_ns
        if log_ns > cb.message_end_time:
            cb.message_end_time = log_ns
        index = cb.message_indices.get(ch)
        if index is None:
            index = cb.message_indices[ch] = MessageIndex(channel_id=ch, records=[])
        buf = cb.record_writer._buffer     # replaced at each chunk's end
        at = buf.tell()
        index.records.append((log_ns, at))
        cb.num_messages += 1
        buf.write(_MESSAGE.pack(_MESSAGE_OP, 22 + len(data), ch, self.count, log_ns, pub))
        buf.write(data)                    # Message.write
        self.count += 1
        if at + 31 + len(data) > self._chunk_size:      # Writer.__maybe_finalize_chunk
            self._finalize()

    def write(self, topic: str, datatype: str, msg, log_ns: int) -> None:
        """Write a rosbags message object (see ``joint_state``, ``clock_message``)."""
        self.write_raw(topic, datatype, self._serialize(msg, datatype).tobytes(), log_ns)

    def add_metadata(self, name: str, values: dict) -> None:
        """Another metadata record (e.g. the realtime run's epoch once it starts)."""
        self._w.add_metadata(name, {k: str(v) for k, v in values.items()})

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


def write_simulation(result, path, source: str = "simulate", namespace: str = "/") -> Path:
    """Write a SimResult in the recording format (same topics, types and stamps as the nodes;
    ``namespace``: under it, as the stack's recorder in that namespace writes them)."""
    sc = result.scenario
    n, m, p = sc.n, sc.m, sc.p
    names = signal_names(n, m, p)
    w = RecordingWriter(path, sc.to_dict(), source,
                        extra={"dt": sc.simulation.dt, "mode": "simulate"}, namespace=namespace)
    full = {t: in_namespace(w.namespace, t)
            for t in (*names, TOPIC_CLOCK, TOPIC_FAULT_EVENTS, TOPIC_LINK_EVENTS,
                      TOPIC_ADAPTATION)}
    ev_by_step: dict[int, list] = {}
    for ev in result.events:
        ev_by_step.setdefault(ev["step"], []).append(ev)
    enc = {topic: JointStateEncoder(nm) for topic, nm in names.items()}
    link_events = sorted(((time_ns(ev["t"]), ev) for ev in getattr(result, "link_events", ())),
                         key=lambda p: p[0], reverse=True)     # popped from the end, in order
    vector_topics = [(TOPIC_REFERENCE, result.r), (TOPIC_STATE, result.x),
                     (TOPIC_TRACKING_ERROR, result.z), (TOPIC_COMMAND, result.uc)]
    act = [(actuator_topic(i + 1), np.stack([result.u[:, i], result.v[:, i]], axis=1))
           for i in range(m)]
    activity = getattr(result, "adaptation", None) or {}
    if activity:
        a_names = adaptation_names()
        enc[TOPIC_ADAPTATION] = JointStateEncoder(a_names)
        flags = np.column_stack([np.asarray(activity[nm], dtype=float) for nm in a_names])
    end = {"complete": "true" if result.diverged_at is None else "diverged",
           "diverged_at": result.diverged_at, "samples": result.samples}
    try:
        for k in range(result.samples):
            ns = time_ns(result.t[k])
            w.write_raw(full[TOPIC_CLOCK], CLOCK, encode_clock(ns), ns)
            for topic, arr in vector_topics:
                w.write_raw(full[topic], JOINT_STATE, enc[topic].encode(ns, arr[k].tolist()), ns)
            for ev in ev_by_step.get(k, ()):
                w.write(full[TOPIC_FAULT_EVENTS], DIAGNOSTIC_ARRAY,
                        diagnostic_array(ns, [fault_event_status(ev)]), ns)
            while link_events and link_events[-1][0] <= ns:
                lns, lev = link_events.pop()
                w.write(full[TOPIC_LINK_EVENTS], DIAGNOSTIC_ARRAY,
                        diagnostic_array(lns, [link_event_status(lev)]), lns)
            for topic, arr in act:
                w.write_raw(full[topic], JOINT_STATE, enc[topic].encode(ns, arr[k].tolist()), ns)
            if activity:
                w.write_raw(full[TOPIC_ADAPTATION], JOINT_STATE,
                            enc[TOPIC_ADAPTATION].encode(ns, flags[k].tolist()), ns)
            w.write_raw(full[TOPIC_ESTIMATES], JOINT_STATE,
                        enc[TOPIC_ESTIMATES].encode(ns, result.estimates[k].tolist()), ns)
        w.close(end)
    except OSError:
        # disk full or an I/O error: close the file without writing into it again (what
        # reached the disk stays, read as truncated); the caller names the file
        w.salvage()
        raise
    finally:
        w.close(end)                # interrupted (a no-op once closed or salvaged)
    return Path(path)



def estimate_recording_bytes(scenario: Scenario) -> int:
    """Upper estimate of the stack's MCAP size: (7 + m) messages per step (/clock, reference,
    state, tracking error, command, estimates, adaptation, one output per actuator) of 48 B
    each."""
    steps = scenario.simulation.steps + 1
    return steps * (7 + scenario.m) * BYTES_PER_MESSAGE + RECORDING_OVERHEAD


def check_output(path, need: int | None = None, option: str = "--out") -> Path:
    """Check before a run that ``path`` can be written: its directory exists and takes a new
    file, an existing file can be rewritten, and (with ``need`` bytes) there is room for it.
    Raises ConfigError naming the path and the reason; creates nothing that stays."""
    path = Path(path).resolve()
    parent = path.parent
    if path.is_dir():
        raise ConfigError(f"{option}: {path} is a directory, give a file name")
    if not parent.exists():
        # a component that is a regular file makes every path under it "not a directory"
        up = parent
        while not up.exists() and up != up.parent:
            up = up.parent
        if up.exists() and not up.is_dir():
            raise ConfigError(f"{option}: cannot write {path}: {up} is not a directory")
        raise ConfigError(f"{option}: directory {parent} does not exist (cannot write {path})")
    if not parent.is_dir():
        raise ConfigError(f"{option}: cannot write {path}: {parent} is not a directory")
    try:
        if path.exists():       # rewritten in place: its directory need not take a new file
            with open(path, "r+b"):
                pass
        else:
            fd, probe = tempfile.mkstemp(prefix=".hyst_adaptive_probe_", dir=parent)
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{option}: cannot write {path}: "
                          f"{exc.strerror or exc} (in {parent})") from None
    if need is not None:
        try:
            free = shutil.disk_usage(parent).free
        except OSError as exc:
            raise ConfigError(f"{option}: cannot check the free space of {parent}: "
                              f"{exc.strerror or exc}") from None
        if path.exists():
            free += path.stat().st_size                    # it will be replaced
        if free < need:
            raise ConfigError(f"{option}: not enough free space for {path}: the recording "
                              f"needs about {need / 1e6:.1f} MB, {parent} has "
                              f"{free / 1e6:.1f} MB free")
    return path


def check_output_dir(path, option: str = "--plots") -> Path:
    """Check before a run that ``path`` is, or can be made, a writable directory (the figures
    go there after the run, so a bad path must not cost the whole run). Raises ConfigError
    naming the option, the path and the reason; creates nothing."""
    path = Path(path).resolve()
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option}: {path} is a file, not a directory")
    up = path
    while not up.exists() and up != up.parent:
        up = up.parent
    if not up.is_dir():
        raise ConfigError(f"{option}: cannot make the directory {path}: {up} is not a directory")
    if not os.access(up, os.W_OK | os.X_OK):
        raise ConfigError(f"{option}: cannot write in {up}: permission denied"
                          + ("" if up == path else f" (to make {path})"))
    return path
