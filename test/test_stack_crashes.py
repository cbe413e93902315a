"""Dying nodes and data safety, with real processes (issue 5).

* SIGKILL of each node type in turn, mid-run, lockstep and realtime: the launcher stops the rest,
  names the dead node, exits non-zero, and the recording is readable up to the crash (the recorder
  itself dying leaves a file that ``analyze`` reads as truncated).
* An unwritable or full output location is refused before any node starts.
* A slow disk never blocks the loop: the recorder buffers up to ``queue_limit``, drops and counts
  the rest, and the end record says so.

Each run uses its own ROS_DOMAIN_ID (1..100) with localhost discovery; the only processes killed
are the PIDs the launcher reports it started, and every one is checked to be gone afterwards.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sys
import threading
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hyst_adaptive.analysis.analyze import analyze_file  # noqa: E402
from hyst_adaptive.record import read_recording  # noqa: E402
from hyst_adaptive.core.config import ConfigError  # noqa: E402
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_STATE,  # noqa: E402
                                     TOPIC_TRACKING_ERROR, actuator_topic)
from stack_support import CONFIG, isolate, tolerant_realtime_config  # noqa: E402

KILL_AT = 1.0             # s: the node is killed once the plant has published this sample
RUN = 30.0                # s of scenario: far beyond the kill, so the kill always lands mid-run
FLUSH_PERIOD = 0.25       # the recorder's default flush_period [s]

# the topic the killed node publishes each period (None: publishes no per-sample topic)
OWN_TOPIC = {"plant": TOPIC_STATE, "controller": TOPIC_COMMAND,
             "actuator_1": actuator_topic(1), "fault_injector": None, "recorder": None}

Crash = namedtuple("Crash", "res out kill_stamp shm_before")


def _shm() -> set:
    return set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()


def _launch_and_kill(tmp_path, mode, role):
    """Kill ``role`` with SIGKILL once the plant has published its state of t = KILL_AT (an
    event, not a wall-clock guess: the kill lands mid-run however loaded the machine is)."""
    from hyst_adaptive.stack.launcher import launch_stack
    out = tmp_path / f"{mode}_{role}.mcap"
    killed: dict = {}

    def on_running(res):
        def kill():
            if not res.wait_for_sample(KILL_AT, timeout=120.0):
                return
            pid = res.pids[role]                     # a PID the launcher started
            os.kill(pid, signal.SIGKILL)
            killed["stamp"] = res.latest_stamp
        threading.Thread(target=kill, daemon=True).start()

    kw = dict(out=out, on_running=on_running, log_dir=tmp_path / "logs", summary=False,
              stream=sys.stderr, follow_state=True,
              duration=RUN, startup_timeout=60.0, timeout=180.0)
    before = _shm()
    if mode == "lockstep":
        res = launch_stack(CONFIG, real_time_factor=1.0, **kw)
    else:
        res = launch_stack(tolerant_realtime_config(tmp_path), mode="realtime", dt=0.002, **kw)
    for pid in res.pids.values():                  # nothing left running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert "stamp" in killed, f"the run never reached t = {KILL_AT} s: {res.message}"
    return Crash(res, out, killed["stamp"], before)


CASES = ([("lockstep", r) for r in OWN_TOPIC]
         + [("realtime", r) for r in ("plant", "controller", "actuator_1", "fault_injector",
                                      "recorder")])


@pytest.mark.timeout(240)
@pytest.mark.parametrize("mode,role", CASES, ids=[f"{m}-{r}" for m, r in CASES])
def test_killed_node(tmp_path, monkeypatch, capsys, mode, role):
    isolate(monkeypatch)
    decoy = f"fastrtps_{os.getpid():08x}deadbeef"            # looks orphaned, but is not ours
    (Path("/dev/shm") / decoy).write_bytes(b"")
    try:
        c = _launch_and_kill(tmp_path, mode, role)
        after = _shm()
        assert decoy in after                  # the launcher removes only what its PIDs used
    finally:
        (Path("/dev/shm") / decoy).unlink(missing_ok=True)
    res = c.res
    assert res.status == 1, res.message
    assert f"node {role} (pid {res.pids[role]}) died: killed by signal SIGKILL" in res.message
    # the killed node's own segment (fastrtps_<16 hex>, and its lock file) is gone: removed by
    # the launcher, or by a Fast DDS participant of another process that found it orphaned;
    # the launcher removed only files the killed node had used
    used = set(res.shm_used[role])
    own = {n for n in used if len(n.removesuffix("_el")) == len("fastrtps_") + 16}
    assert own, used
    assert not own & after, own & after
    # (a port segment may be created again by another process of this domain's ports after
    # the launcher removed it; the killed node's own random-named segment never is)
    assert {n.removeprefix("sem.").removesuffix("_mutex") for n in res.shm_removed} <= \
        used | {n + "_el" for n in used} | {n.removesuffix("_el") for n in used}
    # and no participant segment that was there before the launch (other processes' files, or
    # the decoy); a port segment of this domain outlives its users, and the killed node used it
    old = {n for n in res.shm_removed if "port" not in n} & c.shm_before
    assert not old, old
    rec = read_recording(c.out)
    r = analyze_file(c.out)
    assert r["samples"] > 50, r
    z = rec[TOPIC_TRACKING_ERROR]
    if role == "recorder":
        # no end record, no footer: read as truncated, and what reached the file goes up to at
        # most ~flush_period before the kill (10x slack for a loaded machine)
        assert rec.truncated and rec.end is None, rec.truncation
        assert r["truncated"] and not r["complete"] and not r["clean_finish"]
        assert 0.1 <= r["t_end"] <= c.kill_stamp + 0.05, (r["t_end"], c.kill_stamp)
        assert c.kill_stamp - r["t_end"] <= 10 * FLUSH_PERIOD, (r["t_end"], c.kill_stamp)
        from hyst_adaptive.cli import main
        capsys.readouterr()
        # the file ends ~1 s into the run, inside the transient from x0: whether tracking is
        # judged there depends on how far past t = 1 s the kill landed (a CI run reached
        # 1.27 s and exited 5), and the growth rule of the bounded verdict compares the last
        # quarter of that first second with the rest (a quiet-machine run whose plant missed
        # 39 % of its first ticks read "growing": exit 3). Settling beyond the end leaves
        # tracking not judged: what is tested is that a truncated file is read and said so,
        # with the status of the verdict it prints
        status = main(["analyze", str(c.out), "--quiet", "--tracking-settle", str(RUN)])
        cap = capsys.readouterr()
        assert "TRUNCATED at byte" in cap.out and "truncated" in cap.err
        bounded = re.search(r"^  bounded +: (yes|NO)", cap.out, re.M)
        assert bounded and (bounded[1] == "yes") == r["bounded"], cap.out
        assert status == (0 if r["bounded"] else 3), (status, cap.out)
        assert re.search(r"^  tracks +: (not judged|NO \(the run is not bounded\))", cap.out,
                         re.M), cap.out
        return
    # any other node: the recorder finalized the file on the launcher's SIGINT
    assert not rec.truncated, rec.truncation
    assert rec.end["complete"] == "false" and r["complete"] is False
    assert int(rec.end["messages"]) == rec.message_count
    assert int(rec.end["dropped_messages"]) == 0
    own = OWN_TOPIC[role]
    t_crash = rec[own].t[-1] if own else z.t[-1]         # run time (stamps may be ROS time)
    # data up to the crash: in lockstep every sample up to KILL_AT (the chain waits for the
    # recorder); in realtime what the recorder had received when the node died (a node's
    # messages still on their way die with it, and a loaded recorder lags a fraction of a
    # second), long before the end of the run either way
    assert (KILL_AT - 0.01 if mode == "lockstep" else 0.2) <= t_crash < RUN - 1.0, t_crash
    if mode == "lockstep":
        # every sample from 0 up to the crash, none missing
        k = rec[TOPIC_STATE].stamp_ns
        assert (k == np.arange(k.size) * 1_000_000).all()
        # the chain stops at the dead node: nothing after the crash but at most the release
        # horizon (fault_lead_steps = 200 samples) when the fault injector died
        assert r["t_end"] <= t_crash + 0.25
        assert z.count >= rec[TOPIC_STATE].count - 2 or role == "plant"
    else:
        # the others ran on after the start; a loaded CI machine once gave the controller no
        # CPU from t = 0.73 s to the stop at 1.07 s while the plant ran on (its actuators went
        # to the safe command), so "up to the crash" holds only unloaded: require the
        # controller to have answered states well into the run, as the stop test does
        assert z.t[-1] >= min(t_crash - 0.05, 0.2) or role == "plant", (z.t[-1], t_crash)
        if own:
            # no hole of half the run before the crash (a loaded node skips samples, its input
            # keeping only the newest, and a loaded machine can stall a process for a few
            # hundred ms; but it never stops)
            st = rec[own].t
            assert st.size > 10 and np.max(np.diff(st)) < 0.5 * t_crash, \
                (np.max(np.diff(st)), t_crash)


def test_unwritable_output_is_refused_before_any_node_starts(tmp_path, monkeypatch):
    from hyst_adaptive.stack import launcher
    isolate(monkeypatch)

    def no_start(*a, **k):
        raise AssertionError("a node was started")
    monkeypatch.setattr(launcher, "_launch_processes", no_start)
    monkeypatch.setattr(launcher, "_launch_composed", no_start)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cases = [
        (blocker / "run.mcap", "is not a directory"),
        (tmp_path / "missing" / "run.mcap", "does not exist"),
        (tmp_path, "is a directory"),
        (Path("/proc/hyst_adaptive_test.mcap"), "cannot write"),   # root cannot write /proc
    ]
    for out, why in cases:
        with pytest.raises(ConfigError) as ei:
            launcher.launch_stack(CONFIG, out=out, duration=1.0)
        msg = str(ei.value)
        assert why in msg and str(out.resolve()) in msg, msg
    assert not (Path("/proc") / "hyst_adaptive_test.mcap").exists()


def test_full_disk_is_refused_before_any_node_starts(tmp_path, monkeypatch):
    from hyst_adaptive.stack import launcher
    isolate(monkeypatch)
    monkeypatch.setattr(launcher, "_launch_processes",
                        lambda *a, **k: pytest.fail("a node was started"))
    real = shutil.disk_usage
    usage = real(tmp_path)
    from hyst_adaptive.record import writer
    monkeypatch.setattr(writer.shutil, "disk_usage",
                        lambda p: usage._replace(free=3_000_000))
    out = tmp_path / "run.mcap"
    sc_need = launcher.estimate_recording_bytes(launcher.load_scenario(CONFIG))
    assert sc_need > 3_000_000                     # 20 s at 1 kHz: ~6.4 MB estimated
    with pytest.raises(ConfigError, match=r"not enough free space .*run\.mcap.*needs about "
                                          r"[0-9.]+ MB.* 3\.0 MB free"):
        launcher.launch_stack(CONFIG, out=out)
    assert not out.exists()
    # a shorter run fits: the check is against the estimate for this run
    assert launcher.estimate_recording_bytes(
        launcher.load_scenario(CONFIG).replace(duration=2.0)) < 3_000_000


def test_full_tmpfs_is_refused(tmp_path, monkeypatch):
    """A real tiny file system (root: tmpfs of 256 KiB), skipped where mounting is not allowed."""
    import subprocess
    from hyst_adaptive.stack import launcher
    isolate(monkeypatch)
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip() or p.returncode}")
    try:
        monkeypatch.setattr(launcher, "_launch_processes",
                            lambda *a, **k: pytest.fail("a node was started"))
        with pytest.raises(ConfigError, match="not enough free space"):
            launcher.launch_stack(CONFIG, out=mnt / "run.mcap", duration=2.0)
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        with pytest.raises(ConfigError, match="cannot write .*Read-only file system"):
            launcher.launch_stack(CONFIG, out=mnt / "run.mcap", duration=0.01)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


@pytest.mark.timeout(150)
def test_slow_disk_drops_and_counts_without_blocking(tmp_path, monkeypatch):
    from hyst_adaptive.stack.launcher import launch_stack
    isolate(monkeypatch)
    out = tmp_path / "slow.mcap"
    delay, limit, duration = 0.01, 500, 1.0
    res = launch_stack(CONFIG, out=out, duration=duration, log_dir=tmp_path / "logs",
                       summary=False, timeout=120.0, stream=sys.stderr,
                       node_params={"recorder": {"write_delay": delay, "queue_limit": limit}})
    assert res.status in (0, 3, 5), res.message       # 3, 5: verdicts, not a crash
    rec = read_recording(out)
    end = rec.end
    steps = int(round(duration / 0.001))
    # writing every message at 10 ms each would take > 80 s; the loop did not wait for it
    # (1000 steps take 2-4 s here; 50 s leaves > 10x and is still well below 80 s)
    assert res.run_time < 50.0
    dropped = int(end["dropped_messages"])
    by_topic = json.loads(end["dropped_by_topic"])
    assert dropped > 0 and sum(by_topic.values()) == dropped
    assert int(end["messages"]) == rec.message_count
    assert int(end["received_messages"]) == rec.message_count + dropped
    assert end["complete"] == "true"                  # every sample arrived; some not written
    for topic in (TOPIC_STATE, TOPIC_TRACKING_ERROR, TOPIC_COMMAND, actuator_topic(1)):
        present = rec[topic].count if topic in rec.topics else 0
        assert present + by_topic.get(topic, 0) == steps + 1, topic
