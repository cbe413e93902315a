"""``hyst-adaptive inject`` says what it did (docs/node_stack.md, "Command line: inject and
faults"): a requested time in the past is refused by the injector naming both times (or, with
``--or-now``, injected now with a warning); the accepted fault is echoed with its effective
time and values as ``~/list_faults`` holds it; ``--rho`` is the effectiveness kept and ``--loss``
its deprecated alias.

A real fault injector node runs in this process (a private rclpy Context, spun in a thread);
the CLI talks to it through its own Context, over DDS, as from another shell.
"""
from __future__ import annotations

import contextlib
import io
import math
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive.cli import main  # noqa: E402
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from hyst_adaptive.stack.base import release_executor  # noqa: E402

from stack_support import ROOT, ctx  # noqa: E402,F401

NORMAL = ROOT / "config" / "paper_normal.yaml"


def run_cli(args) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


@contextlib.contextmanager
def spinning(ctx, node):
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.02)
    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(timeout=5)
        release_executor(ex)
        node.destroy_node()


def _injector(ctx, mode):
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    sc = load_scenario(NORMAL)
    return FaultInjectorNode(scenario=sc, context=ctx, parameter_overrides=[
        Parameter("mode", value=mode), Parameter("scenario", value=str(NORMAL))])


def _run_time(prefix: str, text: str) -> float:
    """The run time the injector quoted after ``prefix`` (``...: the run is at t = T s``)."""
    import re
    m = re.search(prefix + r": the run is at t = ([0-9.]+) s", text)
    assert m, text
    return float(m.group(1))


@pytest.mark.timeout(180)
def test_inject_refuses_the_past_echoes_and_warns(ctx):
    """Realtime injector whose run started 5 s ago (a /stack/start in the past)."""
    from rosgraph_msgs.msg import Clock as ClockMsg

    from hyst_adaptive import record as R
    from hyst_adaptive.stack import messages as M
    node = _injector(ctx, "realtime")
    pub = node.create_publisher(ClockMsg, R.TOPIC_START, M.LATCHED_QOS)
    start = ClockMsg()
    M.set_time(start.clock, time.time_ns() - 5_000_000_000)
    pub.publish(start)
    with spinning(ctx, node):
        deadline = time.monotonic() + 30
        while not node.started and time.monotonic() < deadline:
            time.sleep(0.02)
        assert node.started
        common = ["--timeout", "30"]
        rc, out, err = run_cli(["inject", "--actuator", "1", "--rho", "0.5", "--at", "1"]
                               + common)
        assert rc == 1, (out, err)
        # the run's time when the injector answered: >= 5 s, later on a loaded machine
        assert _run_time(r"refused: actuator_1\.at = 1 s is in the past", err) >= 5.0, err
        assert node.plan.entries == []                       # nothing changed
        rc, out, err = run_cli(["inject", "--actuator", "1", "--rho", "0.5", "--at", "1",
                                "--or-now"] + common)
        assert rc == 0, (out, err)
        assert _run_time(r"warning: actuator_1\.at = 1 s is in the past", err) >= 5.0, err
        assert "injected now instead (--or-now)" in err
        e = node.plan.entries[-1]
        assert (e.actuator, e.kind, e.rho) == (1, "loss", 0.5) and e.time >= 5.0
        assert (f"accepted: actuator 1 partial loss, rho = 0.5 (u = 0.5 v); requested now, "
                f"takes effect at t = {e.time:g} s (step {e.step})") in out, out
        # the deprecated spelling: the same meaning (effectiveness kept), with a warning
        rc, out, err = run_cli(["inject", "--actuator", "2", "--loss", "0.2", "--at", "15"]
                               + common)
        assert rc == 0, (out, err)
        assert err.count("\n") == 1 and "--loss is deprecated; use --rho 0.2" in err, err
        assert ("accepted: actuator 2 partial loss, rho = 0.2 (u = 0.2 v); requested for "
                "t = 15 s, takes effect at t = 15 s (step 15000)") in out and "[pending]" in out
        assert node.plan.entries[-1].rho == 0.2
        # the parameters mirror what was accepted (ros2 param get shows the effective time)
        assert node.get_parameter("actuator_2.at").value == 15.0
        # links: a start time in the past is refused the same way
        rc, out, err = run_cli(["inject", "--link", "plant_to_controller", "--drop", "0.3",
                                "--at", "2"] + common)
        assert rc == 1 and "plant_to_controller.at = 2 s is in the past" in err, err


def test_lockstep_past_is_the_plants_time(ctx):
    """Lockstep: 'the past' is before the latest /clock sample; a time between it and the
    release horizon is still ahead of the loop and takes effect at the first unreleased
    sample (the effective time is mirrored in the parameter)."""
    node = _injector(ctx, "lockstep")
    try:
        node.plan.release(5200)
        node.k_now = 5000                               # the plant is at t = 5 s
        res = node.set_parameters_atomically([Parameter("actuator_1.rho", value=0.5),
                                              Parameter("actuator_1.at", value=1.0)])
        assert not res.successful
        assert res.reason.startswith("actuator_1.at = 1 s is in the past: the run is at "
                                     "t = 5 s"), res.reason
        res = node.set_parameters_atomically([Parameter("actuator_1.rho", value=0.5),
                                              Parameter("actuator_1.at", value=5.1)])
        assert res.successful, res.reason
        e = node.plan.entries[-1]
        assert e.step == 5201 and math.isclose(e.time, 5.201)
        assert math.isclose(node.get_parameter("actuator_1.at").value, 5.201)
    finally:
        node.destroy_node()
