"""Link faults in the node stack: lockstep equals simulate with drops, delays and outages, whether
scheduled or requested from the fault injector; link state changes are recorded."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive.core.config import load_scenario  # noqa: E402
from stack_support import CONFIG, composed_lockstep, ctx, isolate  # noqa: E402,F401

pytestmark = pytest.mark.timeout(180)

LINK_FAULTS = [
    {"link": "plant_to_controller", "time": 0.1, "duration": 0.2, "drop": 0.5},
    {"link": "plant_to_controller", "time": 0.35, "duration": 0.1, "delay": 0.006},
    {"link": "controller_to_actuator_1", "time": 0.2, "duration": 0.15, "outage": True},
]


def _scenario(link_faults, duration=0.6, **comm):
    sc = load_scenario(CONFIG)
    return sc.replace(duration=duration, faults=[{"actuator": 2, "time": 0.05, "stuck": 4.5}],
                      communication=dict(comm, faults=link_faults))


def _run_composed(ctx, sc, before_spin=None):
    from hyst_adaptive.record import read_recording
    out = Path(tempfile.mkdtemp()) / "links.mcap"
    composed_lockstep(ctx, sc, out, before_spin, timeout=90)
    return read_recording(out)


def _assert_equal_to_simulate(rec, ref):
    from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR,
                                         actuator_topic)
    assert rec[TOPIC_TRACKING_ERROR].values.shape == ref.z.shape
    np.testing.assert_array_equal(rec[TOPIC_TRACKING_ERROR].values, ref.z)
    np.testing.assert_array_equal(rec[TOPIC_COMMAND].values, ref.uc)
    np.testing.assert_array_equal(rec[TOPIC_ESTIMATES].values, ref.estimates)
    for i in range(ref.u.shape[1]):
        np.testing.assert_array_equal(rec[actuator_topic(i + 1)].values[:, 0], ref.u[:, i])

    def states(evs):
        return [(round(e["t"], 9), e["link"], e["state"], round(e["age"], 9))
                for e in evs if e["event"] == "state"]

    def faults(evs):
        return [(round(e["t"], 9), e["link"], e["phase"], e["kind"])
                for e in evs if e["event"] == "fault"]
    assert states(rec.link_events) == states(ref.link_events)
    assert sorted(faults(rec.link_events)) == sorted(faults(ref.link_events))


def test_scheduled_link_faults_lockstep_equals_simulate(ctx):
    from hyst_adaptive.core.simulator import simulate
    sc = _scenario(LINK_FAULTS)
    ref = simulate(sc)
    kinds = {e["state"] for e in ref.link_events if e["event"] == "state"}
    assert kinds == {"held", "safe", "fresh"}         # the scenario exercises every state
    rec = _run_composed(ctx, sc)
    _assert_equal_to_simulate(rec, ref)
    assert rec.end["complete"] == "true"


def test_link_fault_requested_from_the_injector_equals_the_scheduled_one(ctx):
    """A service-style request (parameters set atomically on /fault_injector) before the run
    lands exactly where the same fault in the schedule does."""
    from hyst_adaptive.core.simulator import simulate
    # lockstep releases 200 samples (0.2 s) ahead: a request for t >= 0.201 s lands exactly
    req = {"link": "plant_to_controller", "time": 0.3, "duration": 0.1, "drop": 0.7,
           "delay": 0.002}
    ref = simulate(_scenario([req]))

    def request(nodes):
        inj = nodes["fault_injector"]
        res = inj.set_parameters_atomically([
            Parameter("plant_to_controller.drop", value=0.7),
            Parameter("plant_to_controller.delay", value=0.002),
            Parameter("plant_to_controller.at", value=0.3),
            Parameter("plant_to_controller.duration", value=0.1)])
        assert res.successful, res.reason
    rec = _run_composed(ctx, _scenario([]), before_spin=request)
    _assert_equal_to_simulate(rec, ref)
    starts = [e for e in rec.link_events if e["event"] == "fault" and e["phase"] == "start"]
    assert [(e["link"], e["source"]) for e in starts] == [("plant_to_controller", "service")]


@pytest.mark.parametrize("params, match", [
    ({"plant_to_controller.drop": 1.5}, "drop"),                       # descriptor range
    ({"plant_to_controller.at": 0.2}, "alone change nothing"),
    ({"controller_to_actuator_1.delay": 0.01, "controller_to_actuator_1.at": 99.0},
     "after the end of the run"),
    ({"plant_to_controller.drop": 0.5, "plant_to_controller.at": 0.25,
      "plant_to_controller.duration": 0.1}, "overlap"),
])
def test_bad_link_requests_are_refused_with_the_reason(ctx, params, match):
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    sc = _scenario([{"link": "plant_to_controller", "time": 0.3, "duration": 0.1, "drop": 0.2}])
    inj = FaultInjectorNode(scenario=sc, context=ctx, parameter_overrides=[
        Parameter("scenario", value=str(CONFIG))])
    try:
        before = list(inj.links.faults)
        res = inj.set_parameters_atomically([Parameter(k, value=v) for k, v in params.items()])
        assert not res.successful
        assert match in res.reason, res.reason
        assert inj.links.faults == before                 # nothing changed
    finally:
        inj.destroy_node()


def test_clearing_a_link_ends_its_fault_now(ctx):
    from hyst_adaptive.stack.fault_injector_node import FaultInjectorNode
    sc = _scenario([{"link": "controller_to_actuator_2", "time": 0.0, "drop": 0.3}])
    inj = FaultInjectorNode(scenario=sc, context=ctx, parameter_overrides=[
        Parameter("scenario", value=str(CONFIG))])
    try:
        now = inj.now_s()
        res = inj.set_parameters_atomically([Parameter("controller_to_actuator_2.drop",
                                                       value=0.0)])
        assert res.successful, res.reason
        (f,) = inj.links.faults
        np.testing.assert_allclose(f.end, now, atol=1e-12)
    finally:
        inj.destroy_node()
