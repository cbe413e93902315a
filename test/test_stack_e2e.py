"""End to end with real processes: launch, service-call fault injection, node death, Ctrl-C.

Each test runs on its own ROS_DOMAIN_ID (1..100, a free one: stack_support.fresh_domain) with localhost discovery, and
every process it starts is stopped by PID (timeouts everywhere).
HYST_E2E_DURATION shortens the lockstep comparison run (default: the paper's full 20 s).
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
import warnings

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_STATE, TOPIC_TRACKING_ERROR,  # noqa: E402
                                     actuator_topic, read_recording)
from hyst_adaptive.stack.base import release_executor  # noqa: E402
from stack_support import (CONFIG, ROOT, env_for, fresh_domain, isolate,  # noqa: E402
                           tolerant_realtime_config)

HYST = str(ROOT / ".venv" / "bin" / "hyst-adaptive")
DURATION = float(os.environ.get("HYST_E2E_DURATION", "20"))
#: realtime runs that the test stops itself once it has what it needs (never reached)
RUN_RT = 120.0


def _run(args, domain, timeout):
    p = subprocess.Popen([HYST, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env_for(domain), cwd=ROOT)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGINT)
        try:
            out, err = p.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        pytest.fail(f"hyst-adaptive {' '.join(args)} timed out\n{err[-3000:]}")
    return p.returncode, out, err


def _mcap_ros2_messages(path) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from mcap_ros2.reader import read_ros2_messages
        return sum(1 for _ in read_ros2_messages(str(path)))


@pytest.mark.timeout(300)
def test_lockstep_processes_equal_simulate(tmp_path):
    """paper_stuck through 6 processes == simulate, step for step; same printed summary."""
    from hyst_adaptive.core.simulator import simulate
    from hyst_adaptive.analysis.run import RunData
    from hyst_adaptive.analysis.summary import format_summary, summarize
    dom = fresh_domain()
    out = tmp_path / "lockstep.mcap"
    rc, stdout, stderr = _run(["launch", str(CONFIG), "--out", str(out), "--domain-id", str(dom),
                               "--duration", repr(DURATION), "--log-dir", str(tmp_path / "logs")],
                              dom, timeout=240)
    assert rc == 0, stderr[-3000:]
    assert "6 processes" in stdout and "all 6 nodes connected" in stderr
    # every node left on its own with status 0 at the end of the run (none needed a signal)
    assert "exited with" not in stderr, stderr[-3000:]
    sc = load_scenario(CONFIG).replace(duration=DURATION)
    # the head line: every step of the run, and steps/s = steps / run time as printed
    head = re.search(r"\((\d+) steps in ([0-9.]+) s, ([0-9,]+) steps/s\)", stdout)
    assert head, stdout
    steps, run_s, rate = int(head[1]), float(head[2]), float(head[3].replace(",", ""))
    assert steps == sc.simulation.steps
    assert abs(rate - steps / run_s) <= 0.01 * rate + 1, (rate, steps, run_s)
    ref = simulate(sc)
    rec = read_recording(out)
    z = rec[TOPIC_TRACKING_ERROR].values
    assert z.shape == ref.z.shape == (sc.simulation.steps + 1, 1)
    assert np.max(np.abs(z[:, 0] - ref.z[:, 0])) <= 1e-9
    assert np.max(np.abs(rec[TOPIC_COMMAND].values - ref.uc)) <= 1e-9
    for i in range(sc.m):
        assert np.max(np.abs(rec[actuator_topic(i + 1)].values[:, 0] - ref.u[:, i])) <= 1e-9
    assert [(e["step"], e["actuator"], e["kind"], e["value"]) for e in rec.events] == \
        [(e["step"], e["actuator"], e["kind"], e["value"]) for e in ref.events]
    assert rec.end["complete"] == "true"
    # the same summary as simulate (title line aside)
    s = summarize(RunData.from_simulation(ref))
    want = format_summary(s).splitlines()
    got = [ln for ln in stdout.splitlines() if ln.startswith("  ") and "recording" not in ln]
    assert got == want
    assert _mcap_ros2_messages(out) == _message_count(out)      # mcap_ros2 decodes it all


def _message_count(path) -> int:
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary().statistics.message_count


@pytest.mark.timeout(200)
def test_realtime_fault_injected_by_service_call(tmp_path, monkeypatch):
    """Realtime: refused requests change nothing; an accepted one shows up in the recording."""
    from hyst_adaptive.stack.client import InjectorClient
    from hyst_adaptive.stack.launcher import launch_stack
    dom = isolate(monkeypatch)
    out = tmp_path / "realtime.mcap"
    report: dict = {}
    # the plumbing of injection, not control quality: a boundary layer no load can upset
    config = tolerant_realtime_config(tmp_path)

    def cli_call():
        try:   # the CLI, as a user without ros2cli runs it: its own process, real service calls
            report["inject"] = _run(["inject", "--actuator", "1", "--rho", "0.5",
                                     "--domain-id", str(dom), "--timeout", "30"], dom, timeout=60)
        except Exception as exc:      # reported by the assertions below
            report["error"] = repr(exc)

    def cli_faults():
        try:
            report["faults"] = _run(["faults", "--domain-id", str(dom), "--timeout", "30"], dom,
                                    timeout=60)
        except Exception as exc:
            report["error3"] = repr(exc)

    def refusals():
        try:
            with InjectorClient(timeout=30) as c:
                report["refused"] = [
                    c.inject(2, rho=0.5),                # already stuck (scheduled)
                    c.inject(2, stuck=1.0),               # fails only once
                    c.inject(2, rho=1.5),                # rho outside [0, 1]
                    c.inject(1, at=1e9, rho=0.5),        # after the end of the run
                ]
        except Exception as exc:
            report["error2"] = repr(exc)

    def on_running(res):
        def drive():
            calls = [threading.Thread(target=f, daemon=True) for f in (cli_call, refusals,
                                                                         cli_faults)]
            for th in calls:
                th.start()
            for th in calls:
                th.join(timeout=120)
            report["calls_done_at"] = res.latest_stamp      # run time: for a failure's message
            # every request has been answered: wait until the accepted fault has taken effect
            # (its event on /faults/events), let the run go on for 1 s more (and past the
            # scheduled failure at 2 s), then stop it; the run is long enough that this always
            # happens mid-run, however slow discovery of the CLI's client is on a loaded machine
            ev = res.wait_for_event(lambda e: e["source"] == "service", timeout=60.0)
            if ev is None:
                report["error_event"] = "no event of the accepted fault on /faults/events"
                return res.request_stop()
            res.wait_for_sample(max(ev["t"], res.latest_stamp or 0.0) + 1.0, timeout=120.0)
            res.wait_for_sample(3.0, timeout=120.0)
            report["stopped_after"] = res.latest_stamp
            res.request_stop()
        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        threads.append(driver)

    threads = []
    # 500 Hz: at 1 kHz the stack saturates 2 shared cores and a new client needs ~10 s to
    # discover the injector (see docs/node_stack.md, "Fault injection")
    res = launch_stack(config, mode="realtime", out=out, duration=RUN_RT, dt=0.002,
                       on_running=on_running, follow_state=True,
                       log_dir=tmp_path / "logs", summary=False)
    for th in threads:
        th.join(timeout=30)
    injector_log = (tmp_path / "logs" / "fault_injector.log").read_text(errors="replace")
    assert not [k for k in report if k.startswith("error")], (
        report, res.node_reports.get("fault_injector"), res.fault_events, injector_log[-3000:])
    assert "stopped_after" in report, res.message
    # stopped by the test, file final (a run that ended first: see when the calls were done)
    assert res.status == 130, (res.message, res.summary, report)
    for accepted, reason in report["refused"]:
        assert not accepted and reason
    assert "already failed" in report["refused"][0][1]
    assert "already failed" in report["refused"][1][1]
    assert "range" in report["refused"][2][1]
    assert "out of range" in report["refused"][3][1] or "after the end" in report["refused"][3][1]
    rc, so, se = report["inject"]
    assert rc == 0 and "accepted" in so, se
    assert report["faults"][0] == 0, report["faults"][2]
    assert "actuator 2: stuck at 4.5 from t = 2 s (schedule)" in report["faults"][1]
    rec = read_recording(out)
    evs = sorted(rec.events, key=lambda e: e["t"])
    got = sorted((e["actuator"], e["kind"], e["source"]) for e in evs)
    assert got == [(1, "loss", "service"), (2, "stuck", "schedule")], (
        got, res.fault_events, injector_log[-3000:],
        (tmp_path / "logs" / "recorder.log").read_text(errors="replace")[-2000:])
    t_f = [e["t"] for e in evs if e["source"] == "service"][0]
    assert 0.1 < t_f < report["stopped_after"] - 0.9
    assert rec.end["complete"] == "false"
    a1 = rec[actuator_topic(1)]
    u, v = a1.values[:, 0], a1.values[:, 1]
    # realtime events carry the tick at which the actuator applied the fault: exact split
    before, after = a1.t < t_f - 1e-6, a1.t >= t_f - 1e-6
    assert before.sum() > 20 and after.sum() > 20
    assert np.array_equal(u[before], v[before])                  # healthy: u = v
    assert np.allclose(u[after], 0.5 * v[after], rtol=0, atol=1e-12)   # eq. (4), rho = 0.5
    a2 = rec[actuator_topic(2)]
    assert np.all(a2.values[a2.t > 2.01, 0] == 4.5)              # refused requests changed nothing
    # measured periods are in the recording (stamps of the plant's state)
    st = rec["/plant/state"].t
    # (a timer does not tick faster than its rate; a loaded machine may skip ticks: 10x slack)
    assert 0.9 * 0.002 <= np.median(np.diff(st)) <= 10 * 0.002, np.median(np.diff(st))


@pytest.mark.timeout(120)
def test_killed_node_stops_the_launch(tmp_path, monkeypatch):
    from hyst_adaptive.stack.launcher import launch_stack
    isolate(monkeypatch)
    out = tmp_path / "killed.mcap"

    def on_running(res):
        def kill():
            if res.wait_for_sample(1.0, timeout=60.0):            # 1000 samples recorded
                os.kill(res.pids["actuator_2"], signal.SIGKILL)    # a PID this test started
        threading.Thread(target=kill, daemon=True).start()

    res = launch_stack(CONFIG, out=out, on_running=on_running, log_dir=tmp_path / "logs",
                       summary=False, real_time_factor=1.0, follow_state=True)
    assert res.status == 1
    assert "node actuator_2" in res.message and "SIGKILL" in res.message
    rec = read_recording(out)                                    # readable, marked incomplete
    assert rec.end["complete"] == "false"
    assert len(rec[TOPIC_TRACKING_ERROR].t) >= 1000
    assert _mcap_ros2_messages(out) > 1000
    for pid in res.pids.values():                                # nothing left running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def _wait_for_state(t: float, timeout: float) -> bool:
    """Follow /plant/state on this process's domain (a private Context) until a sample with
    stamp >= t [s] arrives; True if it did."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from hyst_adaptive.record import cdr_stamp_ns
    from hyst_adaptive.stack.messages import LATEST_QOS
    ctx = Context()
    rclpy.init(context=ctx)
    seen = []
    try:
        node = Node("state_watch", context=ctx)
        node.create_subscription(JointState, "/plant/state",
                                 lambda d: seen.append(cdr_stamp_ns(d) * 1e-9), LATEST_QOS,
                                 raw=True)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + timeout
        while not (seen and seen[-1] >= t) and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        release_executor(ex)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    return bool(seen) and seen[-1] >= t


@pytest.mark.timeout(120)
def test_ctrl_c_finalizes_the_recording(tmp_path, monkeypatch):
    dom = isolate(monkeypatch)
    out = tmp_path / "interrupted.mcap"
    p = subprocess.Popen([HYST, "launch", str(CONFIG), "--composed", "--out", str(out),
                          "--real-time-factor", "1.0", "--domain-id", str(dom)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env_for(dom), cwd=ROOT)
    try:
        assert _wait_for_state(0.5, timeout=60.0), "the run never reached t = 0.5 s"
        p.send_signal(signal.SIGINT)
        out_text, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    rec = read_recording(out)
    assert rec.end["complete"] == "false"
    n = len(rec[TOPIC_TRACKING_ERROR].t)
    assert 500 <= n < 20001, n                     # stopped after t = 0.5 s, before the end


def _spans(link_events, link: str, state: str) -> list[tuple[float, float]]:
    """The time intervals over which ``link`` was in ``state`` (/links/events)."""
    spans, start = [], None
    for e in link_events:
        if e["link"] != link or e["event"] != "state":
            continue
        if e["state"] == state and start is None:
            start = e["t"]
        elif e["state"] != state and start is not None:
            spans.append((start, e["t"]))
            start = None
    return spans + ([(start, np.inf)] if start is not None else [])


@pytest.mark.timeout(180)
@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_stop_mid_run_is_clean(tmp_path, monkeypatch, mode):
    """Ctrl-C mid-run (the launcher's SIGINT to every node): each node stops publishing, logs
    that it stopped, and exits 0 on its own; no traceback, no FATAL line, no SIGKILL."""
    from hyst_adaptive.stack.launcher import launch_stack
    isolate(monkeypatch)
    out = tmp_path / "stopped.mcap"

    def on_running(res):
        def stop():
            res.wait_for_sample(1.0, timeout=60.0)
            res.request_stop()
        threading.Thread(target=stop, daemon=True).start()

    kw = dict(mode="realtime", dt=0.002) if mode == "realtime" else dict(real_time_factor=1.0)
    config = tolerant_realtime_config(tmp_path) if mode == "realtime" else CONFIG
    res = launch_stack(config, out=out, duration=RUN_RT,
                       on_running=on_running, follow_state=True, log_dir=tmp_path / "logs",
                       summary=False, **kw)
    assert res.status == 130, res.message
    assert res.exit_codes == {role: 0 for role in res.pids}, res.exit_codes
    # the launcher's numbers for a run stopped early: it learned of the start from the start
    # event, so connect + run time fit in its wall time, and the steps are those recorded
    assert res.connect_time is not None and res.connect_time >= 0.0
    assert 0.0 < res.run_time and res.connect_time + res.run_time <= res.wall_time
    assert 0 < res.steps < int(round(RUN_RT / (0.002 if mode == "realtime" else 0.001)))
    for role in res.pids:
        log = (tmp_path / "logs" / f"{role}.log").read_text(errors="replace")
        assert "Traceback" not in log and "[FATAL]" not in log, f"{role}:\n{log[-3000:]}"
        assert "SIGINT received: stopping" in log and "stopped" in log, f"{role}:\n{log}"
    rec = read_recording(out)
    assert rec.end["complete"] == "false"
    # the recorder took what was on its way when the stop came and lost nothing it received
    end = rec.end
    assert int(end["received_messages"]) == int(end["messages"]) + int(end["dropped_messages"])
    z = rec[TOPIC_TRACKING_ERROR]
    if mode == "lockstep":                 # the samples recorded, not those planned
        assert res.steps < len(rec[TOPIC_STATE].t)
    if mode == "lockstep":
        # every sample up to the one the launcher had seen, no gaps
        assert z.t[-1] >= 1.0 - 1e-9, z.t[-1]
        np.testing.assert_array_equal(np.round(z.t * 1e3), np.arange(len(z.t)))
    else:
        # the controller answered states until it was stopped (on a loaded machine it may lag
        # the plant by a fraction of a second, and it stops at once: what it had not computed
        # by then does not exist). Counted in states, not seconds: a stalled machine stalls
        # the plant too, and then no state goes unanswered
        assert z.t[-1] > 0.2, z.t[-1]
        assert np.all(np.diff(z.t) > 0), "an answer went back in time"
        states = np.round(rec[TOPIC_STATE].t * 1e9)
        answers = np.round(z.t * 1e9)
        # an answer is to a state, or the safe command while the state link was safe
        safe = _spans(rec.link_events, "plant_to_controller", "safe")
        for t in z.t[~np.isin(answers, states)]:
            assert any(a <= t + 1e-9 and t <= b + 1e-9 for a, b in safe), (t, safe)
        before = states[states <= answers[-1]]
        answered = np.isin(before, answers)
        assert answered.mean() >= 0.5, f"{answered.mean():.3f} of {len(before)} states answered"
