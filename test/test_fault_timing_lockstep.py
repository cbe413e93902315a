"""Off-grid fault times on the lockstep node stack (composed in-process): the stack equals
``simulate`` sample for sample and puts each fault at the same sample, the first t_k >= t_f
(see test_fault_timing.py for the rule and for simulate alone).

Two runs of 2.01 s at dt = 1 ms; in each, actuator 2 sticks at a scheduled off-grid time and
actuator 1 loses 40 % of its effectiveness at an off-grid time requested at runtime through the
fault injector's parameters (the "service" path; lockstep releases 0.2 s ahead, so a request for
t >= 0.201 s lands exactly).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hyst_adaptive.analysis.synth import short_scenario  # noqa: E402
from stack_support import composed_lockstep, ctx  # noqa: E402,F401

pytestmark = pytest.mark.timeout(180)


@pytest.mark.parametrize("stuck_at, stuck_step, loss_at, loss_step", [
    (2.0004, 2001, 1.0006, 1001),            # "nearest" would give 2000; "floor" 1000
    (2.001 - 1e-7, 2001, 1.0 + 1e-7, 1001),  # just below / just above a grid point
], ids=["between-samples", "next-to-a-sample"])
def test_lockstep_stack_puts_off_grid_faults_where_simulate_does(ctx, stuck_at, stuck_step,
                                                                loss_at, loss_step):
    from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE,
                                         TOPIC_TRACKING_ERROR, actuator_topic, read_recording)
    from hyst_adaptive.core.simulator import simulate
    stuck = {"actuator": 2, "time": stuck_at, "stuck": 4.5}
    loss = {"actuator": 1, "time": loss_at, "rho": 0.6}
    ref = simulate(short_scenario(duration=2.01, dt=0.001, faults=[loss, stuck]))
    assert [(e["step"], e["actuator"]) for e in ref.events] == [(loss_step, 1), (stuck_step, 2)]

    def request(nodes):
        res = nodes["fault_injector"].set_parameters_atomically([
            Parameter("actuator_1.rho", value=0.6), Parameter("actuator_1.at", value=loss_at)])
        assert res.successful, res.reason

    out = Path(tempfile.mkdtemp()) / "offgrid.mcap"
    composed_lockstep(ctx, short_scenario(duration=2.01, dt=0.001, faults=[stuck]), out,
                      before_spin=request)
    rec = read_recording(out)
    assert rec.end["complete"] == "true"
    # the same samples, bit for bit (one process, the same arithmetic in the same order)
    np.testing.assert_array_equal(rec[TOPIC_STATE].values, ref.x)
    np.testing.assert_array_equal(rec[TOPIC_TRACKING_ERROR].values, ref.z)
    np.testing.assert_array_equal(rec[TOPIC_COMMAND].values, ref.uc)
    np.testing.assert_array_equal(rec[TOPIC_ESTIMATES].values, ref.estimates)
    for i in (1, 2):
        np.testing.assert_array_equal(rec[actuator_topic(i)].values,
                                      np.column_stack([ref.u[:, i - 1], ref.v[:, i - 1]]))
    # the faults at the same samples, stamped with t_k (header stamp, in ns), requested at t_f
    got = [(e["step"], e["actuator"], e["kind"], e["source"]) for e in rec.events]
    assert got == [(loss_step, 1, "loss", "service"), (stuck_step, 2, "stuck", "schedule")]
    for e, r in zip(rec.events, ref.events):
        assert r["t"] == ref.t[r["step"]]
        assert round(e["t"] * 1e9) == round(r["t"] * 1e9)
        assert float(e["requested_time"]) == r["requested_time"]
    u = rec[actuator_topic(2)].values[:, 0]
    assert u[stuck_step - 1] != 4.5 and np.all(u[stuck_step:] == 4.5)
