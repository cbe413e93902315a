"""The failure model (eq. 4), Remark 2 (fail once, never back) and Assumption 1 (<= m-1 total)."""
import copy
import math

import numpy as np
import pytest

from hyst_adaptive.core.failure import FailureState, Fault, FaultError, check_faults
from hyst_adaptive.core.faultplan import FaultPlan, activation_step


# ----------------------------------------------------------------------------- Fault
@pytest.mark.parametrize("kwargs, message", [
    (dict(actuator=0, time=1.0), r"actuator must be an integer index starting at 1"),
    (dict(actuator=-2, time=1.0), r"actuator must be an integer index starting at 1"),
    (dict(actuator=1.0, time=1.0), r"actuator must be an integer index starting at 1"),
    (dict(actuator=True, time=1.0), r"actuator must be an integer index starting at 1"),
    (dict(actuator=1, time=-0.5), r"time = -0\.5 must be >= 0"),
    (dict(actuator=1, time=math.nan), r"time = nan is not finite"),
    (dict(actuator=1, time=math.inf), r"time = inf is not finite"),
    (dict(actuator=1, time="1"), r"time must be a number"),
    (dict(actuator=1, time=1.0, rho=1.5), r"rho = 1\.5 is outside \[0, 1\] \(eq\. 4\)"),
    (dict(actuator=1, time=1.0, rho=-1e-9), r"rho = -1e-09 is outside \[0, 1\]"),
    (dict(actuator=1, time=1.0, rho=1.0), r"rho = 1 is the normal actuator"),
    (dict(actuator=1, time=1.0, rho=math.nan), r"rho = nan is not finite"),
    (dict(actuator=1, time=1.0, u_stuck=math.inf), r"u_stuck = inf is not finite"),
    (dict(actuator=1, time=10 ** 400), r"time = 1000.* is not finite"),   # beyond the floats
    (dict(actuator=1, time=1.0, u_stuck=-10 ** 400), r"u_stuck = -1000.* is not finite"),
    (dict(actuator=1, time=1.0, rho=0.5, u_stuck=2.0), r"rho \* u_stuck must be 0 \(eq\. 4\)"),
    (dict(actuator=1, time=1.0, source="ros"), r"source must be one of"),
])
def test_fault_validation(kwargs, message):
    with pytest.raises(FaultError, match=r"^fault on actuator .*: " + message):
        Fault(**kwargs)


def test_fault_constructors_and_properties():
    s = Fault.stuck(2, 1, 4.5)
    assert (s.actuator, s.time, s.rho, s.u_stuck, s.total, s.kind, s.value) == \
        (2, 1.0, 0.0, 4.5, True, "stuck", 4.5)
    assert isinstance(s.time, float)
    p = Fault.loss(1, 0.5, 0.3, source="service")
    assert (p.rho, p.u_stuck, p.total, p.kind, p.value, p.source) == \
        (0.3, 0.0, False, "loss", 0.3, "service")
    z = Fault.stuck(1, 0.0, 0.0)                      # stuck at zero is still a total failure
    assert z.total and z.kind == "stuck"
    assert "stuck at 4.5" in s.describe() and "rho=0.3" in p.describe()
    with pytest.raises(Exception):                    # frozen
        s.rho = 0.5


# ----------------------------------------------------------------------------- check_faults
@pytest.mark.parametrize("faults, m", [
    ([], 1),
    ([Fault.loss(1, 0.0, 0.2)], 1),                  # a partial loss of the only actuator
    ([Fault.stuck(2, 1.0, 4.5)], 2),
    ([Fault.loss(1, 1.0, 0.5), Fault.loss(2, 1.0, 0.5)], 2),   # all partial at once (Remark 1)
    ([Fault.stuck(1, 1.0, 0.0), Fault.stuck(2, 2.0, 1.0), Fault.loss(3, 3.0, 0.1)], 3),
])
def test_check_faults_accepts(faults, m):
    check_faults(faults, m)


@pytest.mark.parametrize("faults, m, message", [
    ([Fault.stuck(1, 1.0, 0.0)], 1, r"^faults: 1 of 1 actuators fail totally; at most m - 1 = 0"),
    ([Fault.stuck(1, 1.0, 0.0), Fault.stuck(2, 2.0, 1.0)], 2, r"^faults: 2 of 2 actuators fail totally"),
    ([Fault.loss(1, 1.0, 0.5), Fault.stuck(1, 2.0, 1.0)], 2,
     r"^faults\[1\]: actuator 1 already fails in faults\[0\]; .*never returns to normal \(Remark 2\)"),
    ([Fault.loss(2, 1.0, 0.5), Fault.loss(2, 1.0, 0.5)], 3, r"^faults\[1\]: actuator 2 already fails"),
    ([Fault.loss(3, 1.0, 0.5)], 2, r"^faults\[0\]: actuator 3 does not exist \(there are 2 actuators"),
])
def test_check_faults_refuses(faults, m, message):
    with pytest.raises(FaultError, match=message):
        check_faults(faults, m)


def test_check_faults_field_name():
    with pytest.raises(FaultError, match=r"^fault request\[0\]: actuator 5 does not exist"):
        check_faults([Fault.stuck(5, 0.0, 1.0)], 2, field="fault request")


# ----------------------------------------------------------------------------- FailureState (eq. 4)
V_VALUES = np.array([-7.3, -1.0, 0.0, 0.25, 3.0, 12.5])


def test_failure_state_normal():
    st = FailureState()
    assert (st.rho, st.u_stuck, st.health, st.fault) == (1.0, 0.0, "normal", None)
    np.testing.assert_allclose([st.output(v) for v in V_VALUES], V_VALUES, rtol=0, atol=0)


@pytest.mark.parametrize("rho", [0.0001, 0.3, 0.5, 0.999])
def test_failure_state_partial_loss(rho):
    st = FailureState()
    st.apply_fault(Fault.loss(1, 1.0, rho))
    assert st.health == "loss"
    np.testing.assert_allclose([st.output(v) for v in V_VALUES], rho * V_VALUES, rtol=1e-15, atol=0)


@pytest.mark.parametrize("u_k", [4.5, 0.0, -2.0])
def test_failure_state_stuck(u_k):
    st = FailureState()
    st.apply_fault(Fault.stuck(2, 2.0, u_k))
    assert st.health == "stuck"
    out = [st.output(v) for v in V_VALUES]
    assert out == [u_k] * len(V_VALUES)              # exactly u_k whatever v does


def test_failure_state_fails_only_once():
    st = FailureState()
    st.apply_fault(Fault.loss(1, 1.0, 0.5))
    with pytest.raises(FaultError, match=r"actuator 1 has already failed .*only once \(Remark 2\)"):
        st.apply_fault(Fault.stuck(1, 2.0, 3.0))
    assert (st.rho, st.u_stuck, st.health) == (0.5, 0.0, "loss")   # unchanged


# ----------------------------------------------------------------------------- FaultPlan
def _snapshot(plan):
    return copy.deepcopy((plan.entries, plan.health(), plan.generation))


def _due_faults(plan, k_max):
    """The faults in the order a run up to sample k_max applies them."""
    return [e.fault for k in range(k_max + 1) for e in plan.due_at_step(k)]


@pytest.mark.parametrize("existing, new, message", [
    ([Fault.loss(1, 1.0, 0.5)], Fault.stuck(1, 3.0, 1.0), r"actuator 1 already fails"),
    ([Fault.stuck(1, 1.0, 0.0)], Fault.stuck(2, 3.0, 1.0), r"2 of 2 actuators fail totally"),
    ([], Fault.loss(3, 1.0, 0.5), r"actuator 3 does not exist"),
    ([Fault.stuck(2, 5.0, 1.0)], Fault.stuck(1, 0.5, 1.0), r"2 of 2 actuators fail totally"),
])
def test_faultplan_request_refused_changes_nothing(existing, new, message):
    plan = FaultPlan(2, 0.1, existing)
    before = _snapshot(plan)
    with pytest.raises(FaultError, match=r"^fault request.*" + message):
        plan.request(new, now=0.7)
    assert _snapshot(plan) == before
    # and the accepted faults still take effect as before
    assert _due_faults(plan, 1000) == sorted(existing, key=lambda f: f.time)


def test_faultplan_schedule_is_validated():
    with pytest.raises(FaultError, match=r"^faults\[1\]: actuator 1 already fails in faults\[0\]"):
        FaultPlan(2, 0.1, [Fault.loss(1, 1.0, 0.5), Fault.loss(1, 2.0, 0.2)])
    plan = FaultPlan(2, 0.1, [Fault.stuck(1, 1.0, 0.5)])
    with pytest.raises(FaultError, match=r"^fault request: 2 of 2 actuators fail totally"):
        plan.check([Fault.stuck(2, 3.0, 1.0)])         # the injector's check, nothing changed
    assert len(plan.entries) == 1 and plan.generation == 1


def test_faultplan_due_order_and_once():
    sched = [Fault.stuck(3, 5.0, 1.0), Fault.loss(1, 1.0, 0.5), Fault.loss(2, 2.0, 0.3),
             Fault.loss(4, 2.0, 0.7)]
    plan = FaultPlan(4, 0.5, sched)
    assert [plan.due_at_step(k) for k in range(2)] == [[], []]        # t = 0, 0.5
    assert [e.fault for e in plan.due_at_step(2)] == [sched[1]]       # t = 1.0
    assert [e.fault for e in plan.due_at_step(4)] == [sched[2], sched[3]]  # ties: acceptance
    assert [e.fault for e in plan.due_at_step(10)] == [sched[0]]
    assert _due_faults(plan, 100) == [sched[1], sched[2], sched[3], sched[0]]   # each once


@pytest.mark.parametrize("t, dt, k", [
    (2.0, 0.001, 2000), (2.0000000001, 0.001, 2000),       # within the 1e-9 s tolerance
    (2.0004, 0.001, 2001), (2.0006, 0.001, 2001),           # off the grid: the next sample
    (1.9996, 0.001, 2000), (5.0 - 1e-10, 0.5, 10), (0.0, 0.001, 0),
    (3 * 0.1, 0.1, 3), (0.3, 0.1, 3),                         # t_k = k dt round-off
])
def test_activation_is_the_first_sample_at_or_after_the_fault(t, dt, k):
    assert activation_step(t, dt) == k
    plan = FaultPlan(2, dt, [Fault.loss(1, t, 0.5)])
    assert plan.entries[0].step == k and plan.due_at_step(k)


def test_faultplan_runtime_request_in_the_past_is_moved_to_now():
    plan = FaultPlan(2, 0.25, [Fault.loss(1, 10.0, 0.5)])
    got = plan.request(Fault.stuck(2, 0.0, 2.5, source="service"), now=3.25)
    assert (got.fault.time, got.actuator, got.u_stuck, got.source) == (3.25, 2, 2.5, "service")
    assert got.requested_time == 0.0
    future = FaultPlan(2, 0.25).request(Fault.loss(1, 8.0, 0.2), now=3.0)
    assert future.fault.time == 8.0                  # a future request keeps its time
    assert plan.due_at_step(13) == [got]             # t = 3.25
    assert plan.due_at_step(40)[0].actuator == 1


def test_faultplan_health():
    plan = FaultPlan(3, 0.1, [Fault.loss(2, 1.0, 0.4)])
    plan.request(Fault.stuck(3, 2.0, -1.5, source="service"))
    h = plan.health()
    assert [r["state"] for r in h] == ["normal", "loss", "stuck"]
    assert [r["rho"] for r in h] == [1.0, 0.4, 0.0]
    assert [r["u_stuck"] for r in h] == [0.0, 0.0, -1.5]
    assert [r["source"] for r in h] == [None, "schedule", "service"]
    assert [r["time"] for r in h] == [None, 1.0, 2.0]
    assert [r["actuator"] for r in h] == [1, 2, 3]
    assert all(set(r) == {"actuator", "state", "rho", "u_stuck", "time", "source"} for r in h)


def test_faultplan_entry_in_force_and_repair():
    plan = FaultPlan(2, 0.1, [Fault.stuck(2, 1.0, 4.5)])
    assert plan.active(2, step=9) is None and plan.active(2, step=10).u_stuck == 4.5
    assert plan.active(2, time=0.95) is None and plan.active(2, time=1.0) is not None
    rep = plan.repair(2, now=2.0)
    assert (rep.repaired_step, rep.repaired_time) == (20, 2.0)
    assert plan.active(2, step=19) is not None and plan.active(2, step=20) is None
    assert plan.in_force == [] and plan.events_up_to(100) == 2        # failure + repair
    with pytest.raises(FaultError, match="nothing to repair"):
        plan.repair(2, now=3.0)
    again = plan.request(Fault.loss(2, 3.0, 0.5, source="service"))  # test rig: fails again
    assert plan.active(2, step=30) == again
    realtime = FaultPlan(2, 0.1, [Fault.loss(1, 1.04, 0.5)], grid=False)
    assert realtime.entries[0].time == 1.04 and realtime.entries[0].step == 11


def test_faultplan_repair_edges_and_event_counts():
    """A repair at R ends the failure at R: active for t < R - 1e-9, not from R - 1e-9 on
    (within the activation tolerance a time counts as R); the /faults/events count includes a
    failure from its step and a repair from its repair step on; an entry is found behind entries
    of other actuators."""
    plan = FaultPlan(3, 0.1, [Fault.loss(1, 0.5, 0.5), Fault.stuck(2, 1.0, 4.5)])
    assert plan.active(2, step=10).actuator == 2 and plan.active(2, time=1.0).actuator == 2
    assert plan.active(1, step=10).actuator == 1 and plan.active(3, step=10) is None
    assert plan.generation == 2
    rep = plan.repair(2, now=2.0)
    assert plan.generation == 3
    e = plan.entries[1]
    assert e is rep and rep.repaired and not plan.entries[0].repaired
    assert e.active_at_time(2.0 - 2e-9) and e.active_at_time(1.5)
    assert not e.active_at_time(2.0 - 1e-9) and not e.active_at_time(2.0 - 0.5e-9)
    assert not e.active_at_time(2.0) and not e.active_at_time(0.99)
    assert e.active_at_time(1.0 - 0.5e-9)                            # due within the tolerance
    assert [plan.events_up_to(k) for k in (4, 5, 9, 10, 19, 20, 100)] == [0, 1, 1, 2, 2, 3, 3]
    assert rep.repair_event() == {"t": 2.0, "step": 20, "actuator": 2, "kind": "repair",
                                  "value": 1.0, "rho": 1.0, "u_stuck": 0.0, "source": "service",
                                  "requested_time": 2.0}
    assert plan.entries[0].event() == {"t": 0.5, "step": 5, "actuator": 1, "kind": "loss",
                                       "value": 0.5, "rho": 0.5, "u_stuck": 0.0,
                                       "source": "schedule", "requested_time": 0.5}


def test_faultplan_off_the_grid_in_real_time():
    """grid=False (realtime): an entry takes effect, and is repaired, at the requested time
    itself; its steps are still the activation samples (first t_k >= t)."""
    plan = FaultPlan(2, 0.1, [Fault.stuck(2, 1.04, 4.5)], grid=False)
    e = plan.entries[0]
    assert (e.step, e.time, e.requested_time) == (11, 1.04, 1.04)
    assert not e.due_by(1.04 - 2e-9) and e.due_by(1.04 - 0.5e-9) and e.due_by(1.05)
    assert (1.04 - 1e-9) + 1e-9 == 1.04 and e.due_by(1.04 - 1e-9)   # the tolerance's edge is in
    rep = plan.repair(2, now=2.07)
    assert (rep.repaired_step, rep.repaired_time) == (21, 2.07)
    assert rep.active_at_time(2.069) and not rep.active_at_time(2.07)
    assert rep.repair_event()["t"] == 2.07 and rep.repair_event()["step"] == 21
    grid = FaultPlan(2, 0.1, [Fault.stuck(2, 1.04, 4.5)])
    rep = grid.repair(2, now=2.07)
    assert (rep.repaired_step, rep.repaired_time) == (21, pytest.approx(2.1, abs=1e-12))


def test_faultplan_release_horizon_and_generation():
    """release(h) moves the lockstep horizon and bumps the generation once per change; every
    accepted request and repair bumps it by one; a refused request does not."""
    plan = FaultPlan(2, 0.1)
    assert (plan.horizon, plan.generation) == (-1, 0)
    plan.release(-1)
    assert (plan.horizon, plan.generation) == (-1, 0)
    plan.release(7)
    assert (plan.horizon, plan.generation) == (7, 1)
    plan.release(7)
    assert (plan.horizon, plan.generation) == (7, 1)
    plan.release(9)
    assert (plan.horizon, plan.generation) == (9, 2)
    plan.request(Fault.stuck(1, 1.0, 1.0))
    assert plan.generation == 3
    with pytest.raises(FaultError):
        plan.request(Fault.stuck(2, 1.0, 1.0))
    assert plan.generation == 3
    plan.repair(1, now=1.5)
    plan.request(Fault.stuck(1, 2.0, 1.0))
    assert plan.generation == 5
    assert FaultPlan(2, 0.1, horizon=4).horizon == 4
