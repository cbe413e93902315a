"""The node stack started one node at a time, exactly as docs/node_stack.md ("Starting the
nodes one by one") tells a user without ros2cli: one parameter file for all, the actuators'
namespace remap and index, ``python -m hyst_adaptive.stack.<node>``, each node its own process.

Every node says what it waits for, that it runs and that it finished (INFO lines on
each change of state), and leaves by itself with status 0 once the run is over and the
recording complete (``exit_when_finished``); the recording is complete.
"""
from __future__ import annotations

import subprocess
import time

import pytest

from hyst_adaptive.record import read_recording

from stack_support import (CONFIG, PYTHON, ROOT, ctx, env_for,  # noqa: F401  (ctx: fixture)
                           fresh_domain, tolerant_realtime_config)

NODES = [  # (log name, module, extra ROS arguments), in the page's order
    ("plant", "plant_node", []),
    ("controller", "controller_node", []),
    ("actuator_1", "actuator_node", ["-r", "__ns:=/actuator_1", "-p", "index:=1"]),
    ("actuator_2", "actuator_node", ["-r", "__ns:=/actuator_2", "-p", "index:=2"]),
    ("fault_injector", "fault_injector_node", []),
    ("recorder", "recorder_node", ["-p", "output:=OUT"]),
]


def _start_by_hand(tmp_path, scenario, mode, duration):
    stack = tmp_path / "stack.yaml"
    stack.write_text(f"""/**:
  ros__parameters:
    scenario: {scenario}
    mode: {mode}            # or realtime
    duration: {duration}             # 0 = the scenario's; also dt
    executor: events          # rclpy.experimental.EventsExecutor; or single
""")
    out = tmp_path / "run.mcap"
    env = env_for(fresh_domain())
    procs, logs = {}, {}
    try:
        for name, module, extra in NODES:
            logs[name] = tmp_path / f"{name}.log"
            args = [str(PYTHON), "-m", f"hyst_adaptive.stack.{module}", "--ros-args",
                    "--params-file", str(stack)] + [a.replace("OUT", str(out)) for a in extra]
            with open(logs[name], "wb") as fh:
                procs[name] = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT,
                                               stdin=subprocess.DEVNULL, env=env, cwd=ROOT)
            if name == "plant":          # the first one waits visibly for the others
                deadline = time.monotonic() + 60
                while "waiting" not in logs[name].read_text() and time.monotonic() < deadline:
                    time.sleep(0.05)
        codes = {}
        for name, p in procs.items():    # nobody is stopped: each leaves by itself
            try:
                codes[name] = p.wait(timeout=240)
            except subprocess.TimeoutExpired:
                codes[name] = "still running"
        return codes, {n: f.read_text() for n, f in logs.items()}, out
    finally:
        for p in procs.values():         # only if a node failed to leave: ours, by PID
            if p.poll() is None:
                p.send_signal(2)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=5)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_nodes_started_by_hand_leave_by_themselves(tmp_path, mode):
    scenario = CONFIG if mode == "lockstep" else tolerant_realtime_config(tmp_path)
    duration = 2.0 if mode == "lockstep" else 3.0
    codes, logs, out = _start_by_hand(tmp_path, scenario, mode, duration)
    assert codes == {name: 0 for name, _m, _e in NODES}, (codes, logs)
    for name, text in logs.items():
        assert "Traceback" not in text, (name, text)
        assert "[INFO]" in text and "running: run started" in text, (name, text)
        assert "finished" in text, (name, text)
        if name != "recorder":
            assert "exiting: the run is over" in text and "recorder finished" in text, \
                (name, text)
    # what the first node waited for, in words
    assert "waiting for " in logs["plant"], logs["plant"]
    assert "ready: waiting for nodes:" in logs["plant"] or "ready: connected" in logs["plant"]
    assert "finished: run complete:" in logs["plant"]
    if mode == "lockstep":       # in realtime the controller finishes on its own clock
        assert "finished: run over: the plant finished" in logs["controller"]
    assert "finished: recording complete:" in logs["recorder"]
    if mode == "lockstep":       # the page's example: the plant's first line, started alone
        page = (ROOT / "docs" / "node_stack.md").read_text()
        example = next(ln for ln in page.splitlines() if ln.startswith("[INFO] [...] [plant]: "))
        first = next(ln for ln in logs["plant"].splitlines() if "[plant]: " in ln)
        assert first.split("[plant]: ", 1)[1] == example.split("[plant]: ", 1)[1], (first, example)
    assert "exiting: the recording is complete" in logs["recorder"]
    # the end of the run is logged at INFO even by a node whose health is ERROR (stuck)
    assert "[ERROR]" not in "".join(ln for ln in logs["actuator_2"].splitlines(True)
                                    if "run over" in ln)
    rec = read_recording(out)
    assert rec.end["complete"] == "true"
    if mode == "lockstep":
        assert rec["/plant/state"].count == int(duration / 0.001) + 1
        assert [(e["actuator"], e["kind"], e["t"]) for e in rec.events] == [(2, "stuck", 2.0)]
    else:
        assert rec["/plant/state"].count > 100


@pytest.mark.timeout(120)
def test_nodes_that_stay_up_still_log_that_the_run_finished(ctx, tmp_path):
    """``exit_when_finished:=false`` (a node kept up, and every node of a composed stack): each
    node still logs its state changes at INFO, the end of the run too, and stays up. The lines
    are read from /rosout, where each node's log goes, until every node has said it finished
    (no deadline of the test's own: the timeout mark ends a hang)."""
    from rcl_interfaces.msg import Log
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.task import Future

    from hyst_adaptive.core.config import load_scenario
    from hyst_adaptive.stack.base import make_executor, release_executor
    from hyst_adaptive.stack.launcher import build_composed
    sc = load_scenario(CONFIG).replace(duration=0.2)
    common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
              "duration": sc.simulation.duration, "startup_timeout": 20.0}
    keep_up = {"exit_when_finished": False}
    params = {"plant": keep_up, "controller": keep_up, "actuator": keep_up,
              "fault_injector": keep_up}
    nodes = build_composed(sc, CONFIG, tmp_path / "run.mcap", common, params, ctx)
    role_of = {n.get_logger().name: n.role for n in nodes}
    staying = [n for n in nodes if n.role != "recorder"]
    assert all(n.get_parameter("exit_when_finished").value is False for n in staying)
    lines: dict[str, list] = {role: [] for role in role_of.values()}
    all_finished = Future()

    def on_log(msg: Log) -> None:
        role = role_of.get(msg.name)
        if role is None:
            return
        lines[role].append((msg.level, msg.msg))
        if all(any(text.startswith("finished: ") for _lv, text in got)
               for got in lines.values()):
            all_finished.done() or all_finished.set_result(True)

    listener = Node("log_listener", context=ctx)
    listener.create_subscription(Log, "/rosout", on_log, QoSProfile(
        depth=1000, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    ex = make_executor("events", ctx)
    for n in nodes + [listener]:
        ex.add_node(n)
    try:
        while not all_finished.done():
            ex.spin_until_future_complete(all_finished, timeout_sec=0.5)
        assert not any(n.done.done() for n in staying), "a node kept up left"
    finally:
        for n in nodes:
            n.close()
        release_executor(ex)    # before the nodes go (base.release_executor)
        for n in nodes + [listener]:
            n.destroy_node()
    for role, got in lines.items():
        info = [text for level, text in got if level == Log.INFO]
        assert "running: run started" in info, (role, got)
        if role == "plant":
            assert "finished: run complete: 200 steps" in info, got
        elif role == "recorder":
            assert any(t.startswith("finished: recording complete: ") for _lv, t in got), got
        else:       # at INFO whatever its health (the stuck actuator is ERROR on /diagnostics)
            assert "finished: run over: the plant finished (run complete: 200 steps)" in info, \
                (role, got)


@pytest.mark.timeout(60)
def test_an_executor_lets_go_of_its_nodes_before_they_are_destroyed(ctx):
    """The teardown order of every node process and composed stack (base.release_executor): the
    executor removes its nodes and shuts down before their entities go. An EventsExecutor left to
    the garbage collector after its nodes were destroyed could deadlock in an event handler's
    ``__exit__`` (a by-hand node that logged "exiting" and never left); the timeout mark ends
    a hang here."""
    import gc

    from rclpy.node import Node
    from std_msgs.msg import String

    from hyst_adaptive.stack.base import make_executor, release_executor
    for kind in ("events", "single"):
        nodes = [Node(f"teardown_{kind}_{i}", context=ctx) for i in range(2)]
        for n in nodes:     # publishers and subscriptions carry rclpy's default event handlers
            n.create_publisher(String, "/teardown", 10)
            n.create_subscription(String, "/teardown", lambda _m: None, 10)
        ex = make_executor(kind, ctx)
        for n in nodes:
            ex.add_node(n)
        ex.spin_once(timeout_sec=0.05)
        release_executor(ex)
        assert list(ex.get_nodes()) == [], kind
        for n in nodes:
            n.destroy_node()
        del ex
        gc.collect()
    release_executor(None)          # nothing to let go of: no error
