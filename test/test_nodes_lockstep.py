"""Lockstep in-process: the release horizon of faults, and a composed run equal to simulate."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive import record as R  # noqa: E402
from hyst_adaptive.core.config import load_scenario  # noqa: E402
from stack_support import (CONFIG, composed_lockstep, ctx, isolate,  # noqa: E402,F401
                           plan_message, spin_composed)

pytestmark = pytest.mark.timeout(120)


def _scenario(duration=0.3, fault_time=0.1):
    sc = load_scenario(CONFIG)
    return sc.replace(duration=duration,
                      faults=[{"actuator": 2, "time": fault_time, "stuck": 4.5}])


def test_actuator_waits_for_the_release_horizon(ctx):
    from hyst_adaptive.core.failure import Fault
    from hyst_adaptive.stack.actuator_node import ActuatorNode
    sc = _scenario()
    act = ActuatorNode(index=2, scenario=sc, context=ctx, parameter_overrides=[
        Parameter("scenario", value=str(CONFIG)), Parameter("index", value=2)])
    try:
        sent = []
        act.out_pub.publish = lambda data: sent.append(
            (R.cdr_stamp_ns(data), R.parse_joint_state(data)[2]))
        cmd = R.JointStateEncoder(["uc1", "uc2"])

        def command(k, uc2):
            return cmd.encode(act.step_ns(k), [0.0, uc2])
        act.cmd_in._on_plan(plan_message(sc, horizon=99))
        act.cmd_in.next_step = 99    # as if commands 0..98 had been handled (steps come in order)
        act.cmd_in._on_lockstep(command(99, 1.0))
        assert len(sent) == 1                                    # released: handled at once
        act.cmd_in._on_lockstep(command(100, 1.5))
        assert len(sent) == 1 and act.cmd_in._pending is not None   # beyond the horizon: waits
        act.cmd_in._on_plan(plan_message(sc, horizon=300, requested=0.05,
                                         faults=[Fault(2, 0.1, 0.0, 4.5, "service")]))
        assert len(sent) == 2
        assert sent[1][1][0] == 4.5                              # fault in force at step 100
        assert sent[1][0] == act.step_ns(100)
        assert act.actuator.failure.fault.u_stuck == 4.5
    finally:
        act.destroy_node()


def test_composed_lockstep_equals_simulate(ctx):
    """All nodes on one executor on a private Context; the recording equals simulate exactly."""
    from hyst_adaptive.record import (TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR, actuator_topic,
                                         read_recording)
    from hyst_adaptive.core.simulator import simulate
    sc = _scenario()
    out = Path(tempfile.mkdtemp()) / "composed.mcap"
    composed_lockstep(ctx, sc, out)
    ref = simulate(sc)
    rec = read_recording(out)
    z = rec[TOPIC_TRACKING_ERROR].values
    assert z.shape == ref.z.shape
    assert np.max(np.abs(z[:, 0] - ref.z[:, 0])) <= 1e-9
    assert np.array_equal(rec[actuator_topic(2)].values[:, 0], ref.u[:, 1])
    assert np.array_equal(rec[TOPIC_ESTIMATES].values, ref.estimates)
    assert [(e["step"], e["actuator"], e["kind"], e["source"]) for e in rec.events] == \
        [(e["step"], e["actuator"], e["kind"], e["source"]) for e in ref.events] == \
        [(100, 2, "stuck", "schedule")]
    assert rec.end["complete"] == "true"


def test_composed_diverging_run_stops_where_simulate_does(ctx):
    """A run that blows up ends at the same sample as simulate, marked diverged."""
    from hyst_adaptive.stack.launcher import build_composed
    from hyst_adaptive.record import TOPIC_TRACKING_ERROR, read_recording
    from hyst_adaptive.core.simulator import simulate
    d = load_scenario(CONFIG).to_dict()
    d["controller"]["Gamma_kappa"] = [[200.0 if i == j else 0.0 for j in range(3)]
                                      for i in range(3)]
    d["controller"]["robust"] = {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None}
    d["simulation"].update(dt=0.01, duration=10.0)
    from hyst_adaptive.core.config import Scenario
    sc = Scenario.from_dict(d)
    ref = simulate(sc)
    assert ref.diverged_at is not None
    out = Path(tempfile.mkdtemp()) / "diverging.mcap"
    common = {"scenario": str(CONFIG), "mode": "lockstep", "executor": "events",
              "dt": 0.01, "duration": 10.0, "startup_timeout": 20.0}
    nodes = build_composed(sc, CONFIG, out, common, {}, ctx)
    assert spin_composed(ctx, nodes)
    assert nodes[0].diverged_at == ref.diverged_at
    rec = read_recording(out)
    assert rec.end["complete"] == "diverged"
    assert float(rec.end["diverged_at"]) == ref.diverged_at
    z = rec[TOPIC_TRACKING_ERROR].values[:, 0]
    assert len(z) == ref.samples
    assert np.array_equal(z, ref.z[:, 0], equal_nan=True)


def test_repair_is_an_event_in_the_recording_and_the_analysis(ctx, tmp_path):
    """Test rig: a repaired actuator is healthy again from the repair's sample, the repair is a
    /faults/events event of kind ``repair``, and ``analyze`` lists it (and does not claim
    Theorem 1, which assumes actuators never recover)."""
    from hyst_adaptive.analysis.analyze import analyze_file
    from hyst_adaptive.record import actuator_topic, read_recording
    sc = _scenario(duration=0.4)
    out = tmp_path / "repair.mcap"

    def repair(nodes):
        r = nodes["fault_injector"].set_parameters_atomically(
            [Parameter("actuator_2.rho", value=1.0)])
        assert r.successful, r.reason
    composed_lockstep(ctx, sc, out, before_spin=repair,
                      node_params={"fault_injector": {"allow_repair": True,
                                                      "fault_lead_steps": 150}})
    rec = read_recording(out)
    evs = [(e["step"], e["actuator"], e["kind"]) for e in rec.events]
    # the repair lands at the first sample not yet released when it was asked for (151)
    assert evs == [(100, 2, "stuck"), (151, 2, "repair")], evs
    u, v = rec[actuator_topic(2)].values[:, 0], rec[actuator_topic(2)].values[:, 1]
    np.testing.assert_array_equal(u[100:151], 4.5)                # stuck (eq. 4, rho = 0)
    np.testing.assert_array_equal(u[151:], v[151:])               # healthy again: u = v
    assert rec.end["complete"] == "true"
    r = analyze_file(out)
    assert [(f["actuator"], f["kind"]) for f in r["faults"]] == [(2, "stuck"), (2, "repair")]
    th = r["verdicts"]["theorem"]
    assert th["checked"] is False and "repair" in th["reason"]
