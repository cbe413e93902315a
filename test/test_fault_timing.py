"""When a fault takes effect: at the first sample t_k = k dt with t_k >= t_f (simulator docstring,
step 3), never at the nearest sample or the one before.

Fault times here are deliberately off the grid: t_f = 2.0004 s with dt = 1 ms lies between
t_2000 and t_2001 and nearer to t_2000, so "nearest" would say 2000 and "first t_k >= t_f" says
2001; t_f = 2.0006 s is nearer to t_2001, so "floor" would say 2000; a t_f just below a grid
point (2.001 - 1e-7) belongs to that point. The only tolerance is the fault plan's 1e-9 s (ACTIVATION_TOLERANCE), which
absorbs the round-off of t_k = k * dt (a t_f within 1e-9 s above t_k counts as t_k).
The expected steps are written out by hand, not computed by the code under test.
"""
from __future__ import annotations

import numpy as np
import pytest

from hyst_adaptive.analysis.synth import short_scenario
from hyst_adaptive.core.failure import Fault
from hyst_adaptive.core.faultplan import FaultPlan
from hyst_adaptive.core.simulator import simulate
from hyst_adaptive.core.timebase import step_time

DT = 0.001

#: (t_f, dt, k): the fault acts from sample k on
TIMES = [
    (2.0, DT, 2000),                 # on the grid
    (2.0004, DT, 2001),              # nearer to 2000: "nearest" would be wrong
    (2.0006, DT, 2001),              # nearer to 2001: "floor" would be wrong
    (2.001 - 1e-7, DT, 2001),        # just below a grid point: that point
    (2.0 + 1e-7, DT, 2001),          # just above a grid point: the next one
    (2.0 + 5e-10, DT, 2000),         # within the 1e-9 s round-off tolerance: that point
    (2.0 + 1e-9, DT, 2000),          # exactly at the tolerance (t_f <= t_k + 1e-9): that point
    (2.0 + 2e-9, DT, 2001),          # beyond the tolerance: the next one
    (2.0 - 5e-10, DT, 2000),
    (0.0, DT, 0),
    (0.0004, DT, 1),
    (0.123, 0.01, 13),               # another dt
    (0.3, 0.1, 3),                   # 3 * 0.1 = 0.30000000000000004 > 0.3: still sample 3
]
IDS = [f"tf={t!r}-dt={dt:g}" for t, dt, _ in TIMES]


def first_sample_due(plan: FaultPlan, limit: int) -> int | None:
    """Run the plan along the samples k as the loop does; the k at which the fault comes out."""
    for k in range(limit + 1):
        if plan.due_at_step(k):
            return k
    return None


@pytest.mark.parametrize("t_f, dt, k", TIMES, ids=IDS)
def test_the_plan_releases_at_the_first_sample_at_or_after_t_f(t_f, dt, k):
    plan = FaultPlan(2, dt, [Fault.stuck(2, t_f, 4.5)])
    assert first_sample_due(plan, k + 5) == k
    assert sum(len(plan.due_at_step(j)) for j in range(k + 1000)) == 1    # released once
    assert step_time(k, dt) >= t_f - 1e-9 and (k == 0 or step_time(k - 1, dt) < t_f - 1e-9)


@pytest.fixture(scope="module")
def clean():
    return simulate(short_scenario(duration=2.01, dt=DT, faults=[]))


@pytest.mark.parametrize("t_f, k", [(t, k) for t, dt, k in TIMES if dt == DT and t > 1.0],
                         ids=[i for i, (t, dt, _) in zip(IDS, TIMES) if dt == DT and t > 1.0])
def test_simulate_applies_an_off_grid_fault_at_that_sample(clean, t_f, k):
    """A stuck failure of actuator 2 at t_f: the event is at step k (t = t_k, requested t_f), the
    actuator's output is its hysteresis output v up to k - 1 and exactly the stuck value from k
    on, and the run equals the fault-free one up to sample k (the fault first moves x at k + 1)."""
    sc = short_scenario(duration=2.01, dt=DT, faults=[{"actuator": 2, "time": t_f, "stuck": 4.5}])
    res = simulate(sc)
    assert res.diverged_at is None
    (ev,) = res.events
    assert ev == {"t": step_time(k, DT), "step": k, "actuator": 2, "kind": "stuck",
                  "value": 4.5, "rho": 0.0, "u_stuck": 4.5, "source": "schedule",
                  "requested_time": t_f}
    assert ev["t"] == res.t[k]
    np.testing.assert_array_equal(res.u[:k, 1], res.v[:k, 1])     # normal before
    assert res.u[k - 1, 1] != 4.5
    assert np.all(res.u[k:, 1] == 4.5)                             # stuck from sample k on
    np.testing.assert_array_equal(res.x[:k + 1], clean.x[:k + 1])
    assert res.x[k + 1, 0] != clean.x[k + 1, 0]


def test_simulate_partial_loss_off_grid_and_two_faults():
    """A partial loss of actuator 1 at 0.1006 s (-> step 101) and a stuck actuator 2 at 0.2004 s
    (-> step 201) in one run: u_1 = v_1 up to 100 and 0.6 v_1 from 101 on (eq. 4, exactly)."""
    sc = short_scenario(duration=0.25, dt=DT, faults=[
        {"actuator": 1, "time": 0.1006, "rho": 0.6},
        {"actuator": 2, "time": 0.2004, "stuck": -1.0}])
    res = simulate(sc)
    assert [(e["step"], e["actuator"], e["kind"]) for e in res.events] == [
        (101, 1, "loss"), (201, 2, "stuck")]
    np.testing.assert_array_equal(res.u[:101, 0], res.v[:101, 0])
    np.testing.assert_array_equal(res.u[101:, 0], 0.6 * res.v[101:, 0])
    assert np.all(res.u[201:, 1] == -1.0) and np.all(res.u[:201, 1] == res.v[:201, 1])
