"""Disk full / write error during a run: the recorder stops, keeps what is on disk, reports.

* ``RecordingWriter.salvage`` after a failed write: the file is cut back to the last synced chunk
  (the half-written record is gone) and ends with the end record and a footer, or, when even
  that does not fit, ends cleanly at the last synced chunk (read as truncated).
* The recorder node, in-process, with a file object that raises ENOSPC: ERROR on /diagnostics
  naming the file and the errno text, the records lost counted, exit status WRITE_FAILED.
* The real thing: a small tmpfs (root only; skipped with the reason otherwise), the lockstep
  paper run through the launcher's processes, and another "process" (this test) filling the
  tmpfs mid-run. The launcher stops the run with status 4 and the recorder's message, the file
  is readable up to about the failure, and no process is left.
"""
from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
import threading

import pytest
from mcap.writer import MCAP0_MAGIC

from hyst_adaptive import record as R
from hyst_adaptive.record import writer as writer_module
from hyst_adaptive.record import read_recording
from stack_support import CONFIG, ctx, isolate  # noqa: F401  (ctx: fixture; rclpy only in it)

ENOSPC_TEXT = os.strerror(errno.ENOSPC)            # "No space left on device"


class FillingStream:
    """Stands between the MCAP writer and its file; once ``full`` is set, a write puts half of
    its bytes into the file (as a disk that just ran out would) and raises OSError(``code``)."""

    def __init__(self, fh, code=errno.ENOSPC):
        self.fh = fh
        self.full = False
        self.code = code

    def write(self, data):
        if self.full:
            self.fh.write(bytes(data[:len(data) // 2]))
            self.fh.flush()
            raise OSError(self.code, os.strerror(self.code))
        return self.fh.write(data)

    def flush(self):
        if self.full:
            raise OSError(self.code, os.strerror(self.code))
        self.fh.flush()

    def tell(self):
        return self.fh.tell()

    def close(self):
        self.fh.close()


def _filling(writer: R.RecordingWriter, code=errno.ENOSPC) -> FillingStream:
    s = FillingStream(writer._fh, code)
    writer._w._Writer__stream = s                  # the mcap Writer's (name-mangled) stream
    return s


def _state_writer(path):
    enc = R.JointStateEncoder(["x1", "x2"])
    w = R.RecordingWriter(path, {"name": "t"}, "test", chunk_size=1 << 12)
    return w, enc


def _write(w, enc, ks):
    for k in ks:
        ns = k * 1_000_000
        w.write_raw(R.TOPIC_STATE, R.JOINT_STATE, enc.encode(ns, [k, -k]), ns)


@pytest.mark.parametrize("room", ["end record fits", "no room at all"])
def test_salvage_after_enospc(tmp_path, monkeypatch, room):
    out = tmp_path / "run.mcap"
    w, enc = _state_writer(out)
    _write(w, enc, range(300))
    w.sync()
    synced, size = w.synced_count, w.synced_bytes
    assert synced == 300 and size == out.stat().st_size
    stream = _filling(w)
    _write(w, enc, range(300, 500))                # crosses chunk_size: a chunk is written
    stream.full = True
    with pytest.raises(OSError):
        _write(w, enc, range(500, 2000))
        w.sync()
    assert out.stat().st_size > size               # half a chunk reached the file
    if room == "no room at all":
        def full(*a):
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        monkeypatch.setattr(writer_module.os, "pwrite", full)
    ended = w.salvage({"complete": "false", "reason": f"write failed: {ENOSPC_TEXT}"})
    assert w.salvage({}) is False                  # once only
    rec = read_recording(out)
    assert rec.message_count == synced             # exactly what was synced, nothing half
    assert rec[R.TOPIC_STATE].count == synced
    if room == "end record fits":
        assert ended is True and not rec.truncated, rec.truncation
        assert rec.end["complete"] == "false" and ENOSPC_TEXT in rec.end["reason"]
        assert out.read_bytes().endswith(MCAP0_MAGIC)      # nothing stale appended after it
        # any MCAP reader takes it (no summary section: the readers fall back to scanning)
        assert R.read_recording(out).end["complete"] == "false"
    else:
        assert ended is False and out.stat().st_size == size
        assert rec.truncated and rec.end is None
        assert rec.truncation["offset"] == size
        assert rec.truncation["reason"] == "file ends without a footer"


# ----------------------------------------------------------------------------- node, in-process
@pytest.fixture
def ros_ctx(request):
    """stack_support's private Context, or a skip where rclpy is missing."""
    pytest.importorskip("rclpy")
    return request.getfixturevalue("ctx")


def _spin_until(ex, condition) -> None:
    """Spin until ``condition()`` holds: an event, not a deadline (the test's timeout mark is
    what ends a hang)."""
    while not condition():
        ex.spin_once(timeout_sec=0.02)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO], ids=["ENOSPC", "EIO"])
def test_recorder_node_reports_and_stops_on_write_error(ros_ctx, tmp_path, code):
    ctx = ros_ctx
    text = os.strerror(code)
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack import messages as M
    from hyst_adaptive.stack.base import ERROR, release_executor
    from hyst_adaptive.stack.recorder_node import WRITE_FAILED, RecorderNode

    out = tmp_path / "run.mcap"
    params = {"scenario": str(CONFIG), "mode": "lockstep", "duration": 3.0, "output": str(out),
              "flush_period": 0.05, "record_diagnostics": False}   # (its own would count)
    node = RecorderNode(scenario=load_scenario(CONFIG).replace(duration=3.0), context=ctx,
                        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    listener = Node("listener", context=ctx)
    reports = []
    listener.create_subscription(
        DiagnosticArray, R.TOPIC_DIAGNOSTICS,
        lambda m: reports.extend(s for s in m.status if s.hardware_id == "recorder"), M.DIAG_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(listener)
    try:
        cb = node._writer_cb(R.TOPIC_STATE, R.JOINT_STATE, count=True)
        enc = R.JointStateEncoder(["x1", "x2"])

        def feed(ks):
            for k in ks:
                cb(enc.encode(k * 1_000_000, [0.0, 0.0]))
        feed(range(100))
        _spin_until(ex, lambda: node.writer.synced_count >= 100)
        assert node.writer.synced_count == 100
        _filling(node.writer, code).full = True
        feed(range(100, 150))
        _spin_until(ex, node.done.done)
        assert node.done.done() and node.done.result() == WRITE_FAILED
        feed(range(150, 160))                      # after the failure: not taken any more
        assert node.received == 150 and node.lost == 50
        assert node.state == "failed" and node.level == ERROR
        assert node.failure.startswith(
            f"recording {out}: write failed at t = 0.1 s: {text}; 50 records lost "
            f"(the file keeps 100 messages up to t = 0.10 s, with its end record)"), node.failure
        _spin_until(ex, lambda: [s for s in reports    # the report on /diagnostics, at ERROR
                                 if M.level_of(s) == ERROR and s.message == node.failure])
        failed = [s for s in reports if M.level_of(s) == ERROR]
        assert failed and failed[-1].message == node.failure
        values = M.values_of(failed[-1])
        assert values["state"] == "failed" and values["lost"] == "50"
    finally:
        node.close()
        release_executor(ex)
        node.destroy_node()
        listener.destroy_node()
    rec = read_recording(out)
    assert not rec.truncated and rec.message_count == 100
    assert rec.end["complete"] == "false" and rec.end["lost_messages"] == "50"
    assert rec.end["errno"] == errno.errorcode[code] and text in rec.end["reason"]


# ----------------------------------------------------------------------------- the real thing
RUN = 20.0                 # s of scenario: preflight wants ~8.7 MB for it, the tmpfs has 12 MiB
FILL_AFTER = 1.5           # s: the disk is filled once the plant has published this sample
MESSAGE = re.compile(
    r"recording (?P<path>\S+): write failed at t = (?P<t>[0-9.]+) s: (?P<why>[^;]+); "
    r"(?P<lost>\d+) records lost \(the file keeps (?P<kept>\d+) messages up to "
    r"t = (?P<t_kept>[0-9.]+) s, (?P<how>with its end record|truncated \(no room for the end "
    r"record\))\); stopping")


@pytest.fixture
def tiny_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=12m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip() or p.returncode}")
    try:
        yield mnt
    finally:
        u = subprocess.run(["umount", str(mnt)], capture_output=True, text=True)
        if u.returncode != 0:                      # still busy: detach it, and say so
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
            pytest.fail(f"umount {mnt}: {u.stderr.strip()}")


def _fill(directory) -> int:
    """Fill the file system like another process would: big blocks, then small ones."""
    n = 0
    with open(directory / "filler", "wb", buffering=0) as fh:
        for block in (1 << 20, 1 << 12, 1 << 9):
            buf = bytes(block)
            try:
                while True:
                    n += fh.write(buf)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
    return n


@pytest.mark.timeout(150)
def test_disk_fills_during_a_run(tiny_disk, tmp_path, monkeypatch, capsys):
    pytest.importorskip("rclpy")
    from hyst_adaptive.analysis.analyze import analyze_file
    from hyst_adaptive.stack.launcher import WRITE_FAILED, estimate_recording_bytes, launch_stack
    from hyst_adaptive.core.config import load_scenario

    isolate(monkeypatch)
    out = tiny_disk / "run.mcap"
    need = estimate_recording_bytes(load_scenario(CONFIG).replace(duration=RUN))
    assert need < 12 << 20                         # preflight passes
    filled: dict = {}

    def on_running(res):
        def fill():
            if not res.wait_for_sample(FILL_AFTER, timeout=60.0):
                return
            filled["size_before"] = out.stat().st_size
            filled["bytes"] = _fill(tiny_disk)
            filled["at_sample"] = res.latest_stamp
        threading.Thread(target=fill, daemon=True).start()

    res = launch_stack(CONFIG, out=out, duration=RUN, real_time_factor=1.0, summary=False,
                       on_running=on_running, log_dir=tmp_path / "logs", stream=sys.stderr,
                       follow_state=True,
                       startup_timeout=30.0, timeout=120.0)
    for pid in res.pids.values():                  # nothing left running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert "bytes" in filled, f"the disk was never filled: {res.message}"
    assert res.status == WRITE_FAILED == 4, res.message
    m = MESSAGE.search(res.message)
    assert m, res.message
    assert m["path"] == str(out) and m["why"] == ENOSPC_TEXT
    # the run stopped because the disk filled, long before its end: in run time (the sample
    # the plant had reached), which a stalled machine cannot stretch as it stretches seconds
    assert res.latest_stamp is not None and res.latest_stamp < RUN - 1.0, (res.latest_stamp,
                                                                           filled)
    t_fail, t_kept, lost = float(m["t"]), float(m["t_kept"]), int(m["lost"])
    assert lost > 0 and 0.2 < t_kept <= t_fail < RUN / 2
    r = analyze_file(out)
    rec = read_recording(out)
    assert rec.message_count == int(m["kept"])
    assert not r["complete"] and r["samples"] > 100
    # samples up to the last synced chunk: at most ~flush_period (0.25 s, paced 1:1) before
    # the failure
    assert t_kept - 0.01 <= r["t_end"] <= t_kept + 0.01, (r["t_end"], t_kept)
    assert t_fail - r["t_end"] < 1.0, (t_fail, r["t_end"])
    if m["how"] == "with its end record":
        assert not rec.truncated and rec.end["complete"] == "false"
        assert out.read_bytes().endswith(MCAP0_MAGIC)
        assert rec.end["reason"] == f"write failed at t = {m['t']} s: {ENOSPC_TEXT}"
        assert rec.end["lost_messages"] == m["lost"]
    else:
        assert r["truncated"] and rec.end is None
        assert rec.truncation["reason"] == "file ends without a footer"
    with capsys.disabled():
        print(f"\n  disk full: filler {filled['bytes'] / 1e6:.1f} MB at file size "
              f"{filled['size_before'] / 1e6:.2f} MB; write failed at t = {t_fail} s, kept up to "
              f"t = {r['t_end']:.3f} s ({rec.message_count} messages, {m['how']}), {lost} lost; "
              f"filled at t = {filled['at_sample']:.3f} s, every process stopped by "
              f"t = {res.latest_stamp:.3f} s (run time)")
