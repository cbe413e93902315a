"""Node parameters and fault-request refusals, in-process on a private rclpy Context."""
from __future__ import annotations

import math

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive.core.config import ConfigError, load_scenario  # noqa: E402
from hyst_adaptive.stack.base import release_executor  # noqa: E402
from stack_support import CONFIG, ctx, isolate  # noqa: E402,F401  (ctx: fixture)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(CONFIG).replace(duration=3.0)


def _common(**extra):
    p = {"scenario": str(CONFIG), "mode": "lockstep", "duration": 3.0}
    p.update(extra)
    return [Parameter(k, value=v) for k, v in p.items()]


def test_every_parameter_has_a_descriptor(ctx, scenario):
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.controller_node import ControllerNode
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    from hyst_adaptive.stack.plant_node import PlantNode
    from hyst_adaptive.stack.recorder_node import RecorderNode
    import tempfile
    out = tempfile.mktemp(suffix=".mcap")
    nodes = [PlantNode(scenario=scenario, context=ctx, parameter_overrides=_common()),
             ControllerNode(scenario=scenario, context=ctx, parameter_overrides=_common()),
             ActuatorNode(index=2, scenario=scenario, context=ctx,
                          parameter_overrides=_common(index=2)),
             FaultInjectorNode(scenario=scenario, context=ctx, parameter_overrides=_common()),
             RecorderNode(scenario=scenario, context=ctx,
                          parameter_overrides=_common(output=out))]
    try:
        for node in nodes:
            names = [n for n in node._parameters if n not in ("use_sim_time",)]
            descs = node.describe_parameters(names)
            for name, d in zip(names, descs):
                if name.startswith("qos_overrides"):
                    continue
                assert d.description, f"{node.get_name()}.{name} has no description"
            for ro in ("scenario", "mode", "dt", "duration", "executor"):
                assert node.describe_parameter(ro).read_only, f"{ro} must be read-only"
            # lockstep: what a node reports is stamped with its samples' sim time (from 0),
            # without rclpy's /clock time source in every node (measured: ~12 us a step each)
            assert node.get_parameter("use_sim_time").value is False
            assert node.stamp_now() == 0
        plant = nodes[0]
        rtf = plant.describe_parameter("real_time_factor")
        assert rtf.floating_point_range[0].from_value == 0.0
        # structure cannot change at runtime; dynamic values are range-checked with a reason
        r = plant.set_parameters([Parameter("mode", value="realtime")])[0]
        assert not r.successful and "read-only" in r.reason
        r = plant.set_parameters([Parameter("real_time_factor", value=-1.0)])[0]
        assert not r.successful and "range" in r.reason
        r = plant.set_parameters([Parameter("real_time_factor", value=2.0)])[0]
        assert r.successful and plant.real_time_factor == 2.0
        assert nodes[2].get_fully_qualified_name() == "/actuator_2/actuator"
        assert nodes[2].out_pub.topic_name == "/actuator_2/output"
        # the fault injector shows the scheduled fault of the scenario as its parameters
        inj = nodes[3]
        assert inj.get_parameter("actuator_2.stuck").value == 4.5
        assert inj.get_parameter("actuator_2.at").value == 2.0
        assert math.isnan(inj.get_parameter("actuator_1.stuck").value)
        assert inj.get_parameter("actuator_1.rho").value == 1.0
    finally:
        for n in nodes:
            n.close()
            n.destroy_node()


def test_bad_parameters_are_refused_at_startup(ctx, scenario):
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    from hyst_adaptive.stack.plant_node import PlantNode
    with pytest.raises(ConfigError, match="scenario"):
        PlantNode(context=ctx, parameter_overrides=[Parameter("mode", value="lockstep")])
    with pytest.raises(ConfigError, match="mode: must be one of"):
        PlantNode(scenario=scenario, context=ctx, parameter_overrides=_common(mode="fast"))
    with pytest.raises(Exception, match="index"):
        ActuatorNode(scenario=scenario, context=ctx, parameter_overrides=_common(index=3))
    with pytest.raises(ConfigError, match="cannot read scenario"):
        bad = CONFIG.parent / "does_not_exist.yaml"
        PlantNode(context=ctx, parameter_overrides=[Parameter("scenario", value=str(bad))])


def test_plant_reads_scenario_file_and_overrides(ctx):
    from hyst_adaptive.stack.plant_node import PlantNode
    node = PlantNode(context=ctx, parameter_overrides=_common(dt=0.002, duration=1.0))
    try:
        assert node.dt == 0.002 and node.steps == 500
        assert node.scenario.name == "paper_stuck"
    finally:
        node.destroy_node()


def _set(inj, **params):
    return inj.set_parameters_atomically([Parameter(k, value=v) for k, v in params.items()])


def test_fault_requests_validated_refused_with_reason(ctx, scenario):
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    inj = FaultInjectorNode(scenario=scenario, context=ctx, parameter_overrides=_common())
    try:
        before = list(inj.entries)
        cases = [
            ({"actuator_2.rho": 0.5}, "already failed"),                 # second failure, Remark 2
            ({"actuator_1.stuck": 1.0}, "Assumption 1"),                # no working actuator left
            ({"actuator_1.stuck": math.nan}, "not finite"),
            ({"actuator_1.stuck": math.inf}, "not finite"),
            ({"actuator_1.rho": 1.5}, "out of range"),                  # rho outside [0, 1]
            ({"actuator_1.rho": math.nan}, "out of range"),
            ({"actuator_1.rho": 1.0}, "test-rig"),                       # repair not allowed
            ({"actuator_1.at": 1.0}, "together with"),
            ({"actuator_1.rho": 0.5, "actuator_1.at": 99.0}, "after the end"),
            ({"actuator_1.rho": 0.5, "actuator_1.stuck": 2.0}, "rho * u_stuck"),
        ]
        for req, why in cases:
            r = _set(inj, **req)
            assert not r.successful, req
            assert why in r.reason, (req, r.reason)
        assert list(inj.entries) == before                            # nothing changed
        assert math.isnan(inj.get_parameter("actuator_1.stuck").value)
        assert inj.get_parameter("actuator_1.rho").value == 1.0
        with pytest.raises(Exception):                                 # unknown actuator
            inj.set_parameters([Parameter("actuator_3.stuck", value=1.0)])
        # an accepted partial loss at a given time, mirrored back into the parameters
        r = _set(inj, **{"actuator_1.rho": 0.5, "actuator_1.at": 1.0})
        assert r.successful, r.reason
        e = inj.entries[-1]
        assert (e.actuator, e.kind, e.rho, e.source, e.step) == (1, "loss", 0.5, "service", 1000)
        assert inj.get_parameter("actuator_1.at").value == 1.0
        assert inj.get_parameter("actuator_1.rho").value == 0.5
        r = _set(inj, **{"actuator_1.rho": 0.2})                        # fails only once
        assert not r.successful and "only once" in r.reason
        h = inj.health()
        assert [a["state"] for a in h["actuators"]] == ["loss", "stuck"]
        # in effect from the activation step on (the plan's rule), not before
        assert [a["in_effect"] for a in h["actuators"]] == [False, False]   # no sample yet
        inj.k_now = 999
        assert inj.health()["actuators"][0]["in_effect"] is False
        inj.k_now = 10 ** 6
        assert [a["in_effect"] for a in inj.health()["actuators"]] == [True, True]
        inj.k_now = -1
        assert h["refused_requests"] >= 9     # (+2 refused by rclpy's range check)
    finally:
        inj.destroy_node()


def test_fault_now_lands_on_first_unreleased_step(ctx, scenario):
    """Lockstep determinism: 'now' = the first sample not yet released to the actuators."""
    from hyst_adaptive.core.faultplan import activation_step
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    inj = FaultInjectorNode(scenario=scenario, context=ctx,
                            parameter_overrides=_common(fault_lead_steps=50))
    try:
        assert inj.horizon == 50
        r = _set(inj, **{"actuator_1.rho": 0.25})
        assert r.successful, r.reason
        assert inj.entries[-1].step == 51
        assert activation_step(2.0, 0.001) == 2000
        assert activation_step(2.0000000001, 0.001) == 2000      # within the core's 1e-9 s
        assert activation_step(2.0005, 0.001) == 2001
    finally:
        inj.destroy_node()


def test_repair_only_on_a_test_rig(ctx, scenario):
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    inj = FaultInjectorNode(scenario=scenario, context=ctx,
                            parameter_overrides=_common(allow_repair=True))
    try:
        assert not _set(inj, **{"actuator_1.rho": 1.0}).successful     # nothing to repair
        r = _set(inj, **{"actuator_2.rho": 1.0})
        assert r.successful, r.reason
        e = [e for e in inj.entries if e.actuator == 2][0]
        assert e.repaired_step is not None
        assert math.isnan(inj.get_parameter("actuator_2.stuck").value)
        assert _set(inj, **{"actuator_2.stuck": 1.0}).successful       # can fail again
    finally:
        inj.destroy_node()


def test_refusal_reason_reaches_a_service_client(ctx, scenario):
    """The same request through the real rcl_interfaces service, as ros2 param set does."""
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    from hyst_adaptive.stack.client import fault_parameters
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    import json
    inj = FaultInjectorNode(scenario=scenario, context=ctx, parameter_overrides=_common())
    client_node = rclpy.create_node("test_client", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(inj)
    ex.add_node(client_node)
    try:
        cli = client_node.create_client(SetParametersAtomically,
                                        "/fault_injector/set_parameters_atomically")
        assert cli.wait_for_service(timeout_sec=30)

        def call(req):
            fut = cli.call_async(req)
            ex.spin_until_future_complete(fut, timeout_sec=30)
            return fut.result().result
        req = SetParametersAtomically.Request(parameters=fault_parameters(2, stuck=1.0))
        res = call(req)
        assert not res.successful and "fails only once" in res.reason, res.reason
        req = SetParametersAtomically.Request(parameters=fault_parameters(1, rho=0.5, at=2.5))
        res = call(req)
        assert res.successful
        lcli = client_node.create_client(Trigger, "/fault_injector/list_faults")
        assert lcli.wait_for_service(timeout_sec=30)
        fut = lcli.call_async(Trigger.Request())
        ex.spin_until_future_complete(fut, timeout_sec=30)
        h = json.loads(fut.result().message)
        assert h["actuators"][0]["state"] == "loss" and h["actuators"][0]["time"] == 2.5
        assert h["actuators"][1]["state"] == "stuck"
    finally:
        release_executor(ex)
        client_node.destroy_node()
        inj.destroy_node()


def test_params_file_and_command_line_overrides(ctx, tmp_path):
    """--ros-args --params-file and -p name:=value, as ros2 run passes them."""
    import yaml

    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    from hyst_adaptive.stack.plant_node import PlantNode
    f = tmp_path / "stack.yaml"
    f.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "scenario": str(CONFIG), "duration": 2.0, "real_time_factor": 0.5}}}))
    plant = PlantNode(context=ctx, cli_args=["--ros-args", "--params-file", str(f),
                                             "-p", "real_time_factor:=2.0"])
    try:
        assert plant.duration == 2.0 and plant.steps == 2000
        assert plant.real_time_factor == 2.0                     # -p wins over the file
    finally:
        plant.destroy_node()
    # a fault schedule from the command line (validated like a request)
    inj = FaultInjectorNode(context=ctx, cli_args=[
        "--ros-args", "--params-file", str(f), "-p", "actuator_1.rho:=0.5",
        "-p", "actuator_1.at:=1.0"])
    try:
        kinds = sorted((e.actuator, e.kind, e.step) for e in inj.entries)
        assert kinds == [(1, "loss", 1000), (2, "stuck", 2000)]
    finally:
        inj.destroy_node()
    with pytest.raises(ConfigError, match="Assumption 1"):
        FaultInjectorNode(context=ctx, cli_args=["--ros-args", "--params-file", str(f),
                                                 "-p", "actuator_1.stuck:=1.0"])


def test_realtime_events_confirmed_by_the_actuator_or_announced_by_the_fallback(ctx, scenario):
    """Realtime: an accepted fault's /faults/events message carries the time the actuator
    reports having applied it; with no report within 1 s of the planned time, the injector's
    wall tick announces it at the planned time. Each event goes out once. The run's clock is
    set (the epoch moved), not waited on."""
    import time
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rosgraph_msgs.msg import Clock as ClockMsg
    from hyst_adaptive.stack import messages as M
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    inj = FaultInjectorNode(scenario=scenario, context=ctx,
                            parameter_overrides=_common(mode="realtime"))
    sent = []
    inj.events_pub.publish = sent.append          # what goes on /faults/events
    nodes_timers = len(list(inj.timers))

    def run_at(t):                                 # the run's clock reads t [s] now
        inj.epoch_ns = time.time_ns() - int(t * 1e9)

    def events():
        # the stamp in run time (integer ns first: the epoch is ~1.8e18 ns)
        return [(M.values_of(st)["actuator"], M.values_of(st)["kind"],
                 (M.stamp_ns(msg) - inj.stamp_offset) * 1e-9)
                for msg in sent for st in msg.status]
    try:
        start = ClockMsg()
        start.clock.sec, start.clock.nanosec = divmod(time.time_ns() - 500_000_000, 10**9)
        inj._on_start_msg(start)                   # the run began 0.5 s ago
        r = _set(inj, **{"actuator_1.rho": 0.5})  # now: t = 0.5 s
        assert r.successful, r.reason
        assert len(list(inj.timers)) == nodes_timers   # deadlines, no timer made while spinning
        report = DiagnosticArray()
        report.status = [DiagnosticStatus(hardware_id="actuator_1", values=[
            KeyValue(key="health", value="loss"), KeyValue(key="applied_time", value="0.52")])]
        inj._on_diagnostics(report)                # the actuator applied it at t = 0.52 s
        inj._on_diagnostics(report)                # its next report: no second event
        assert [(a, k) for a, k, _ in events()] == [("1", "loss")]
        np.testing.assert_allclose(events()[0][2], 0.52, rtol=0, atol=1e-9)
        run_at(1.6)
        inj.on_wall_tick()                         # past its fallback: already announced
        assert len(events()) == 1
        run_at(2.9)
        inj.on_wall_tick()                         # the scheduled stuck (2 s): not yet due
        assert len(events()) == 1
        run_at(3.05)
        inj.on_wall_tick()                         # no actuator confirmed it within 1 s
        inj.on_wall_tick()
        assert [(a, k) for a, k, _ in events()] == [("1", "loss"), ("2", "stuck")]
        np.testing.assert_allclose(events()[1][2], 2.0, rtol=0, atol=1e-9)
    finally:
        inj.destroy_node()


def test_recorder_counts_the_fault_events_it_lacks(ctx, scenario, tmp_path):
    """Realtime: failures the plan puts more than EVENT_LATENESS s before now, and not recorded,
    are counted (a Ctrl-C waits for them within its drain, and the file's end warns)."""
    import time
    from hyst_adaptive.core.failure import Fault
    from hyst_adaptive.core.faultplan import FaultPlan
    from hyst_adaptive.stack.recorder_node import RecorderNode
    rec = RecorderNode(scenario=scenario, context=ctx, parameter_overrides=_common(
        mode="realtime", output=str(tmp_path / "r.mcap")))
    try:
        rec._plan = FaultPlan(scenario.m, rec.dt, [Fault(2, 2.0, 0.0, 4.5, "schedule")],
                              grid=False)
        rec._plan.request(Fault(1, 0.5, 0.5, 0.0, "service"))
        rec.started = True
        lateness = rec.EVENT_LATENESS
        for now, recorded, missing in [(0.5 + lateness - 0.01, 0, 0), (0.5 + lateness + 0.01, 0, 1),
                                       (2.0 + lateness + 0.01, 0, 2), (2.0 + lateness + 0.01, 1, 1),
                                       (2.0 + lateness + 0.01, 2, 0)]:
            rec.epoch_ns = time.time_ns() - int(now * 1e9)
            rec.events = recorded
            assert rec._events_missing() == missing, (now, recorded)
    finally:
        rec.complete = True
        rec.destroy_node()
