"""recorder_node: writes every topic of the recording format to MCAP (chunked, zstd).

It records its own stack's namespace only: the topics under their full names
(``/rig1/plant/state``) and the namespace in the metadata (``namespace``), which the reader
strips again (docs/recording.md).

Messages are taken as serialized CDR (``raw=True``, no decoding) and written with the core's
``RecordingWriter``; the resolved scenario goes into the MCAP metadata. Subscriptions are
reliable with a deep history (depth 1000: depth 10 dropped messages at 1 kHz here).

Lockstep: MCAP log time = the sample time t_k of the message; the recording is complete when every
per-sample topic has samples 0..K (K = N, or the sample where the plant stopped on divergence)
and every fault event of the plan up to K has arrived. It then writes the end record and exits
(``exit_when_complete``). Realtime: log time = receive time (run time), publish time = the
sender's stamp; the file is finished ``drain`` seconds after the run's duration. Ctrl-C, SIGTERM
or an error finalize the file too (end record ``complete: false``).

Data safety: the header and metadata are flushed to the file at once, and the writer thread closes
the open chunk at least every ``flush_period`` seconds (besides every ``chunk_size`` bytes), so a
recorder killed with SIGKILL leaves a file that is readable up to at most ``flush_period`` before
the kill. The callbacks never wait for the disk: they put the message on a queue bounded by
``queue_limit`` messages; when it is full (slow disk) the message is dropped and counted (WARN on
/diagnostics; ``dropped_messages`` and ``dropped_by_topic`` in the end record, with
``received_messages`` = ``messages`` + ``dropped_messages``). ``write_delay`` (test only) sleeps
that long before each write, to simulate a slow disk.

A write that fails (OSError: disk full, I/O error) stops the recording, not just a message: the
file is cut back to the last synced chunk (``RecordingWriter.salvage``, which appends the end
record ``complete: false`` with the reason if it still fits), the records received but not on
disk are counted (``lost_messages``), the failure is reported at ERROR on /diagnostics (state
``failed``, naming the file and the errno text) and the node exits with ``WRITE_FAILED`` (4), on
which the launcher stops the run. A run that cannot be recorded is not worth continuing.
"""
from __future__ import annotations

import collections
import errno
import json
import os
import sys
import threading
import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from hyst_adaptive import record as R
from hyst_adaptive.core.config import ConfigError
from hyst_adaptive.record import cdr
from hyst_adaptive.stack import messages as M
from hyst_adaptive.stack.base import ERROR, OK, WARN, StackNode, run_node
from hyst_adaptive.stack.params import declare
from hyst_adaptive.record.writer import WRITE_FAILED

__all__ = ["RecorderNode", "main", "WRITE_FAILED"]

#: the writer thread takes what the callbacks queued this often [s]: a callback only appends to
#: a deque, never wakes the thread (a queue.put per message woke it 8 times a sample, two
#: context switches and a GIL hand-over each: ~45 us of CPU per sample, measured)
BATCH_PERIOD = 0.005


class RecorderNode(StackNode):
    role = "recorder"
    #: the recorder ends itself when the recording is complete (``exit_when_complete``), not
    #: through the base class's ``exit_when_finished``
    exits_when_finished = False

    def __init__(self, **kw):
        super().__init__("recorder", **kw)
        sc = self.scenario
        self.output = declare(self, "output", "", "MCAP file to write (its directory must exist).",
                              read_only=True)
        self.exit_when_complete = declare(
            self, "exit_when_complete", True, "Close the file and exit once the run is complete.",
            read_only=True)
        self.drain = declare(self, "drain", 0.3, "Realtime: seconds after the run's duration "
                             "before the file is closed.", read_only=True, lo=0.0, hi=60.0)
        self.record_diagnostics = declare(self, "record_diagnostics", True,
                                          "Also record /diagnostics (health, stale inputs).",
                                          read_only=True)
        self.chunk_size = declare(self, "chunk_size", 1 << 18, "MCAP chunk size [bytes] "
                                  "(zstd-compressed).", read_only=True, lo=1024, hi=1 << 30)
        self.flush_period = declare(
            self, "flush_period", 0.25, "Close the open chunk at least this often [s of wall "
            "time] (0: only every chunk_size bytes), so that a killed recorder loses at most "
            "this much.", read_only=True, lo=0.0, hi=3600.0)
        self.queue_limit = declare(
            self, "queue_limit", 50000, "Messages buffered for the writer thread at most; more "
            "are dropped and counted (a slow disk never blocks the callbacks).", read_only=True,
            lo=1, hi=100_000_000)
        self.close_timeout = declare(
            self, "close_timeout", 3.0, "At close, seconds to let the writer write what is "
            "queued; what is left then is dropped and counted.", read_only=True, lo=0.0, hi=3600.0)
        self.write_delay = declare(
            self, "write_delay", 0.0, "Test only: sleep this long before each write "
            "(simulates a slow disk).", read_only=True, lo=0.0, hi=10.0)
        if not self.output:
            raise ConfigError("parameter output: give the MCAP file, e.g. -p output:=bags/run.mcap")
        out = Path(self.output)
        if not out.resolve().parent.is_dir():
            raise ConfigError(f"parameter output: directory {out.resolve().parent} does not exist")
        names = R.signal_names(sc.n, sc.m, sc.p)
        # the adaptation activity counts as a step topic: the lockstep run is complete only
        # once every sample's flags are in too
        self.step_topics = [R.TOPIC_CLOCK] + [t for t in names] + [R.TOPIC_ADAPTATION]
        self.counts = {t: 0 for t in self.step_topics}
        self.events = 0
        self.expected_events = 0
        self.last_step = None          # set when the plant reports where it stopped
        self.diverged_at = None
        self.complete = False
        self.writer = R.RecordingWriter(
            out, sc.to_dict(), "node_stack", chunk_size=self.chunk_size,
            extra={"dt": self.dt, "mode": self.mode, "executor": self.executor_kind,
                   "scenario_file": self.scenario_path,
                   "ros_domain_id": os.environ.get("ROS_DOMAIN_ID", "0")},
            namespace=self.stack_namespace)
        self.received = 0
        self.dropped = 0
        self.dropped_by_topic: dict[str, int] = {}
        self._abort = False
        # (OSError, log time [ns]) of the first failed write, set by whichever thread wrote;
        # the executor's thread reports it (_write_failed), since only it may end the node
        self._write_error: tuple[OSError, int] | None = None
        self.failure: str | None = None            # the report, once handled
        self.lost = 0
        self._last_ns = 0                          # log time of the last message written
        self._synced_ns = 0                        # ... and of the last one synced to the file
        self._flush_file()                     # header + metadata on disk before any message
        self.writer_thread = declare(
            self, "writer_thread", True, "Write the MCAP in a background thread, so that chunk "
            "compression (~30 ms per 1 MiB chunk here) never blocks this process's executor "
            "(in a composed stack: every node's timers).", read_only=True)
        self._q = None
        self._thread = None
        if self.writer_thread:
            self._q = collections.deque()
            self._wake = threading.Event()     # stop or drain now (never set per message)
            self._thread = threading.Thread(target=self._write_loop, name="mcap_writer",
                                            daemon=True)
            self._thread.start()
        self.subs = []
        #: per step topic, the publishers this reader has matched (DDS matched event): the graph
        #: count alone can see a publisher before its data can reach us, and in realtime the
        #: first samples (a whole short run, once, in CI) were then never recorded
        self._matched: dict[str, int] = {}
        for topic in self.step_topics:
            typ, name = ((ClockMsg, R.CLOCK) if topic == R.TOPIC_CLOCK else
                         (JointState, R.JOINT_STATE))
            self.subs.append(self._step_subscription(typ, topic, self._writer_cb(
                topic, name, count=True)))
        if not self.lockstep:       # every sample's loop delay, as the plant saw it
            self.subs.append(self.create_subscription(
                JointState, R.TOPIC_PLANT_INPUTS, self._writer_cb(R.TOPIC_PLANT_INPUTS,
                                                                  R.JOINT_STATE),
                M.step_qos(False), raw=True))
        self.subs.append(self.create_subscription(
            DiagnosticArray, R.TOPIC_FAULT_EVENTS, self._writer_cb(
                R.TOPIC_FAULT_EVENTS, R.DIAGNOSTIC_ARRAY, event=True), M.EVENTS_QOS, raw=True))
        self.subs.append(self.create_subscription(
            DiagnosticArray, R.TOPIC_LINK_EVENTS, self._writer_cb(
                R.TOPIC_LINK_EVENTS, R.DIAGNOSTIC_ARRAY, event=True), M.EVENTS_QOS, raw=True))
        self._diag_write = self._writer_cb(R.TOPIC_DIAGNOSTICS, R.DIAGNOSTIC_ARRAY)
        self._start_write = self._writer_cb(R.TOPIC_START, R.CLOCK)
        self.diag_sub = self.create_subscription(DiagnosticArray, R.TOPIC_DIAGNOSTICS,
                                                 self._on_diagnostics, M.DIAG_QOS, raw=True)
        self._plan_write = self._writer_cb(R.TOPIC_PLAN, R.DIAGNOSTIC_ARRAY)
        self.plan_sub = self.create_subscription(DiagnosticArray, R.TOPIC_PLAN, self._on_plan,
                                                 M.LATCHED_QOS, raw=True)
        self._plan = None                  # the injector's FaultPlan (events to expect)
        self._timer = self.create_timer(0.05, self._check_done, clock=self._wall)

    def _flush_file(self) -> None:
        try:
            self.writer.sync()
        except OSError as exc:
            self._write_error = self._write_error or (exc, 0)

    def _flush_chunk(self) -> None:
        """Close the open chunk and hand it to the OS (it survives a SIGKILL of this process)."""
        self.writer.sync()
        self._synced_ns = self._last_ns

    def _write_loop(self) -> None:
        q, write, wake = self._q, self.writer.write_raw, self._wake
        popleft = q.popleft
        period, delay = self.flush_period, self.write_delay
        last_flush = time.monotonic()
        pending = 0
        item = False
        while not self._abort:
            if not q:
                wake.wait(BATCH_PERIOD)
                wake.clear()
            try:
                while q and not self._abort:       # everything queued since the last batch
                    item = popleft()
                    if item is None:
                        return
                    if item[0] is None:            # a metadata record
                        self.writer.add_metadata(item[1], item[2])
                        continue
                    if delay:
                        time.sleep(delay)
                    write(*item)
                    self._last_ns = item[3]
                    pending += 1
                if period > 0 and pending and time.monotonic() - last_flush >= period:
                    self._flush_chunk()
                    last_flush = time.monotonic()
                    pending = 0
                elif not pending:
                    last_flush = time.monotonic()
            except OSError as exc:                 # disk full, I/O error: stop writing
                self._write_error = (exc, item[3] if item else self._last_ns)
                return

    def _drop(self, topic: str) -> None:
        self.dropped += 1
        self.dropped_by_topic[topic] = self.dropped_by_topic.get(topic, 0) + 1
        if self.dropped == 1:
            self.get_logger().warning(
                f"writer queue full ({self.queue_limit} messages; the disk is too slow): "
                f"dropping messages, counted in the recording's end record")
        if self.level == OK and not self.complete:
            self.set_state(self.state, WARN, f"writer queue full ({self.queue_limit} messages): "
                           "dropping messages (count in 'dropped')")

    def _writer_cb(self, topic, datatype, count=False, event=False):
        if self._q is None:
            raw_write = self.writer.write_raw

            def write(*item):
                if self._write_error is None:
                    try:
                        raw_write(*item)
                        self._last_ns = item[3]
                    except OSError as exc:
                        self._write_error = (exc, item[3])
                        self._check_done()
        else:
            q, put, limit = self._q, self._q.append, self.queue_limit

            def write(*item):
                if len(q) < limit:
                    put(item)
                else:
                    self._drop(item[0])
        counts = self.counts
        lockstep = self.lockstep
        # the file has the full names, as the topics are in the graph (/rig1/plant/state)
        name = R.in_namespace(self.stack_namespace, topic)
        if lockstep and count and self._q is not None:
            return self._step_cb(topic, name, datatype)

        def cb(data: bytes) -> None:
            if self.complete:
                return
            stamp = R.cdr_stamp_ns(data)
            self.received += 1
            if lockstep:
                write(name, datatype, data, stamp, stamp)
            else:                    # log time: when it arrived, on the stamps' clock
                write(name, datatype, data, self.now_stamp() if self.epoch_ns else 0, stamp)
            if count:
                counts[topic] += 1
                if lockstep and topic in (R.TOPIC_ESTIMATES, R.TOPIC_ADAPTATION):
                    self._check_done()
            elif event:
                self.events += 1
        return cb

    def _step_cb(self, topic: str, name: str, datatype: str):
        """The lockstep per-sample topics (9 messages a sample with m = 2): ``cb`` above in one
        call, with ``record.cdr_stamp_ns`` inlined from the codec's own stamp layout (the call
        itself cost ~10 % of this callback, measured); ``name`` is the topic's full name in the
        file."""
        q, put, limit, counts = self._q, self._q.append, self.queue_limit, self.counts
        check_done = topic in (R.TOPIC_ESTIMATES, R.TOPIC_ADAPTATION)
        le, be, at = cdr.STAMP_LE.unpack_from, cdr.STAMP_BE.unpack_from, cdr.STAMP_OFFSET

        def cb(data: bytes) -> None:
            if self.complete:
                return
            sec, nsec = (le if data[1] & 1 else be)(data, at)
            stamp = sec * 1_000_000_000 + nsec
            self.received += 1
            if len(q) < limit:
                put((name, datatype, data, stamp, stamp))
            else:
                self._drop(name)
            counts[topic] += 1
            if check_done:
                self._check_done()
        return cb

    def _on_diagnostics(self, data: bytes) -> None:
        if self.record_diagnostics:
            self._diag_write(data)
        if self.last_step is not None:
            return
        msg = deserialize_message(data, DiagnosticArray)
        for st in msg.status:
            if st.hardware_id == "plant":
                v = M.values_of(st)
                if v.get("state") == "finished" and "last_step" in v:
                    self.last_step = int(v["last_step"])
                    d = v.get("diverged_at", "none")
                    self.diverged_at = None if d == "none" else float(d)

    def on_start(self) -> None:
        """The run's start goes into the file at once: /stack/start (the wall time of t = 0 in
        realtime, 0 in lockstep) and, in realtime, the metadata record of its epoch and stamps,
        so even a file cut short reads on the run's own time line (docs/recording.md,
        "Times")."""
        super().on_start()
        msg = ClockMsg()
        M.set_time(msg.clock, self.epoch_ns or 0)
        self._start_write(serialize_message(msg))
        if not self.lockstep:
            run = {"epoch_ns": self.epoch_ns, "stamps": self.stamps}
            if self._q is not None:
                self._q.append((None, R.RUN_METADATA_NAME, run, 0, 0))
            else:
                self.writer.add_metadata(R.RUN_METADATA_NAME, run)

    def _on_plan(self, data: bytes) -> None:
        # recorded too (latched on replay, docs/recording.md "Topics"): the plan in force
        self._plan_write(data)
        msg = deserialize_message(data, DiagnosticArray)
        self._plan = R.plan_from_statuses(M.statuses_of(msg), self.scenario.m, self.dt)[0]

    def _step_subscription(self, typ, topic: str, cb):
        qos = self.step_qos

        def matched(status) -> None:
            self._matched[topic] = status.current_count
        try:
            sub = self.create_subscription(typ, topic, cb, qos, raw=True, event_callbacks=(
                SubscriptionEventCallbacks(matched=matched)))
        except UnsupportedEventTypeError:        # an RMW without the event: graph counts only
            return self.create_subscription(typ, topic, cb, qos, raw=True)
        self._matched[topic] = 0
        return sub

    def missing(self) -> list[str]:
        miss = [f"publisher of {s.topic_name}" for s in self.subs if s.get_publisher_count() < 1]
        return miss + [f"matched publisher of {t}" for t, n in self._matched.items()
                       if n < 1 and f"publisher of {t}" not in miss]

    def _check_done(self) -> None:
        if self._write_error is not None and self.failure is None:
            self._write_failed()
            return
        if self.complete:
            return
        if self.lockstep:
            K = self.steps if self.last_step is None else self.last_step
            if min(self.counts.values()) < K + 1:
                return
            # failures and test-rig repairs up to the last sample
            self.expected_events = 0 if self._plan is None else self._plan.events_up_to(K)
            if self.events < self.expected_events:
                return
            if self.last_step is None and K < self.steps:
                return
        else:
            if not self.started or self.run_ns() * 1e-9 < self.duration + self.drain:
                return
        self._finish()

    def _finish(self) -> None:
        self._warn_missing_events()
        self.complete = True
        samples = min(self.counts.values())
        if self.lockstep:
            status = "true" if self.diverged_at is None else "diverged"
        else:
            status = "true" if self.counts[R.TOPIC_STATE] else "false"
        self._drain()
        if self._write_error is None:
            try:
                self.writer.close({"complete": status, "diverged_at": self.diverged_at,
                                   "samples": samples, "messages": self.writer.count,
                                   "mode": self.mode, **self._drop_record()})
            except OSError as exc:                 # the last chunk or the summary did not fit
                self._write_error = (exc, self._last_ns)
        if self._write_error is not None:
            self._write_failed()
            return
        if self.dropped:
            self.set_state("finished", WARN, f"recording complete: {self.output} "
                           f"({self.writer.count} messages; {self.dropped} dropped: disk too slow)")
        else:
            self.set_state("finished", OK, f"recording complete: {self.output} "
                           f"({self.writer.count} messages)")
        if self.exit_when_complete and not self.done.done():
            self.get_logger().info("exiting: the recording is complete (exit_when_complete)")
            self.done.set_result(0)

    def _drop_record(self) -> dict:
        """What every end record carries: the drop counts, and the run's t = 0 (``epoch_ns``:
        wall time in realtime, 0 in lockstep; docs/recording.md, "End record")."""
        return {"received_messages": self.received, "dropped_messages": self.dropped,
                "dropped_by_topic": json.dumps(self.dropped_by_topic, sort_keys=True),
                "queue_limit": self.queue_limit, "epoch_ns": self.epoch_ns or 0}

    def _drain(self) -> None:
        """Let the writer thread write what is queued (for up to ``close_timeout`` s), then stop
        it; what it could not write by then is dropped and counted (lost, after a failed
        write: see _write_failed)."""
        if self._thread is not None:
            self._q.append(None)
            self._wake.set()
            self._thread.join(timeout=self.close_timeout)
            if self._thread.is_alive():
                self._abort = True
                self._thread.join()
            self._thread = None
            while self._q:
                item = self._q.popleft()
                if item and self._write_error is None:
                    self._drop(item[0])

    def _write_failed(self, closing: bool = False) -> None:
        """A write failed: stop recording, keep what is on disk, report, and end the node
        (``closing``: it is ending anyway)."""
        self.complete = True                       # the callbacks stop here
        self._drain()                              # the writer thread has stopped by itself
        exc, ns = self._write_error
        why = exc.strerror or str(exc) or type(exc).__name__
        # received = written to the file + dropped (queue full) + lost to the failure
        self.lost = self.received - self.dropped - self.writer.synced_count
        at = f"write failed at t = {ns * 1e-9:.1f} s: {why}"
        end = {"complete": "false", "reason": at, "write_error": why,
               "errno": errno.errorcode.get(exc.errno, exc.errno), "mode": self.mode,
               "messages": self.writer.synced_count, "lost_messages": self.lost,
               **self._drop_record()}
        try:
            ended = self.writer.salvage(end)
        except OSError:
            ended = False
        kept = (f"the file keeps {self.writer.synced_count} messages up to "
                f"t = {self._synced_ns * 1e-9:.2f} s, "
                + ("with its end record" if ended else "truncated (no room for the end record)"))
        self.failure = (f"recording {self.output}: {at}; {self.lost} records lost ({kept}); "
                        f"stopping")
        self.get_logger().error(self.failure)
        self.set_state("failed", ERROR, self.failure)
        # exit a moment later, so that this report reaches the launcher over /diagnostics
        if not closing and not self.done.done():
            self._exit_timer = self.create_timer(
                0.5, lambda: self.done.done() or self.done.set_result(WRITE_FAILED),
                clock=self._wall)

    def close(self) -> None:
        if not self.complete:
            self._warn_missing_events()
            self.complete = True
            self._drain()
            if self._write_error is None:
                try:
                    self.writer.close({"complete": "false",
                                       "reason": "stopped before the end of the run",
                                       "samples": min(self.counts.values()),
                                       "messages": self.writer.count, "mode": self.mode,
                                       **self._drop_record()})
                except OSError as exc:
                    self._write_error = (exc, self._last_ns)
        if self._write_error is not None and self.failure is None:
            self._write_failed(closing=True)

    # ------------------------------------------------------------------ stopping
    #: on a stop request, messages still arrive for this long after the last one (the nodes
    #: stop at the same moment, but this process may lag behind them: 0.25 s of samples were
    #: once waiting in its reader queues in a realtime run); at most STOP_DRAIN_MAX
    STOP_QUIET = 0.15
    STOP_DRAIN_MAX = 1.0

    def request_stop(self, reason: str) -> None:
        """SIGINT/SIGTERM: take what has already reached this node's readers, then stop (the
        file is finalized in ``close``, end record ``complete: false``)."""
        self.get_logger().info(f"{reason}: stopping (taking the messages still arriving)")
        self.finished = True
        for timer in list(self.timers):
            timer.cancel()
        began = time.monotonic()
        state = {"received": self.received, "at": began}

        def drained() -> None:
            now = time.monotonic()
            if self.received != state["received"]:
                state["received"], state["at"] = self.received, now
            quiet = now - state["at"] >= self.STOP_QUIET and not self._events_missing()
            if quiet or now - began >= self.STOP_DRAIN_MAX:
                timer.cancel()
                if not self.done.done():
                    self.done.set_result(0)
        timer = self.create_timer(0.02, drained, clock=self._wall)

    def stop_watchdog(self) -> float:
        return self.STOP_DRAIN_MAX + self.close_timeout + 2.0

    #: realtime: a fault event is announced when an actuator confirms it, at the latest this
    #: long after its planned time (the injector's fallback, 1 s, and a margin)
    EVENT_LATENESS = 1.25

    def _events_missing(self) -> int:
        """Realtime: how many failures and repairs of the plan, due long enough before now
        that the injector has announced them (``EVENT_LATENESS``), have not been recorded."""
        if self.lockstep or self._plan is None or not self.started:
            return 0
        due = self.run_ns() * 1e-9 - self.EVENT_LATENESS
        expected = sum(1 for e in self._plan.entries if e.time <= due) + sum(
            1 for e in self._plan.entries if e.repaired and e.repaired_time <= due)
        return max(0, expected - self.events)

    def _warn_missing_events(self) -> None:
        n = self._events_missing()
        if n:
            self.get_logger().warning(
                f"the recording lacks {n} fault event(s) that the plan puts more than "
                f"{self.EVENT_LATENESS:g} s before the end (their /faults/events message never "
                f"arrived): the faults themselves are in the actuators' outputs and the plan")

    def extra_values(self) -> dict:
        v = {"messages": self.writer.count, "samples": min(self.counts.values()),
             "events": self.events, "output": self.output, "dropped": self.dropped}
        if self.failure is not None:
            v.update(messages=self.writer.synced_count, lost=self.lost)
        if self._q is not None:
            v["queued"] = len(self._q)
        return v


def main(args=None):
    sys.exit(run_node(RecorderNode, args))


if __name__ == "__main__":
    main()
