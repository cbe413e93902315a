"""The dead zone of the update laws (controller.robust.dead_zone) in closed loop.

The shipped mechanism (hyst_adaptive/core/controller.py, AdaptiveController.update, default
``dead_zone_on: norm``): no adaptation while ||z|| <= dead_zone; outside it every law of (28)
runs. Along a simulated run the estimates recorded at sample k are those the law used at sample k,
before its update, so

    estimates[k+1] == estimates[k]   exactly when   ||z[k]|| <= dead_zone,

and outside the zone D_hat grows by exactly dt * eta_d * |z_n[k]| (forward Euler of
D_hat' = eta_d |z_n|). The runs below leave the zone at a failure and come back: adaptation
resumes while |z_n| is outside and stops again inside.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hyst_adaptive.core.config import Scenario, load_scenario
from hyst_adaptive.core.controller import AdaptiveController
from hyst_adaptive.core.reference import Reference
from hyst_adaptive.core.simulator import simulate

CONFIG = Path(__file__).resolve().parents[1] / "config"

# The shipped zone (0.004) is reached only after tens of seconds (docs/adaptation.md, point 6), so
# these few-second runs widen it: the mechanism, not the tuning, is under test.
RUNS = {
    # Section IV failure scenario as shipped, zone 0.01: the stuck actuator at 2 s throws
    # z_1 = z_n out of the zone
    "paper_stuck": ("paper_stuck.yaml", 0.01, dict(duration=4.0)),
    # n = 2 as shipped, zone 0.015, but with actuator 2 stuck at 6 (not 1) at 5 s: a hard
    # failure that throws z out of the zone
    "second_order": ("second_order.yaml", 0.015, dict(duration=6.0, faults=[
        {"actuator": 2, "time": 5.0, "stuck": 6.0}])),
}


def inside_zone(sc, z):
    """The shipped gate: ||z|| <= dead_zone (unit weights)."""
    rb = sc.controller.robust
    assert rb.dead_zone_on == "norm" and rb.dead_zone_weights is None
    return np.sqrt(np.sum(z ** 2, axis=1)) <= rb.dead_zone


@pytest.fixture(scope="module", params=list(RUNS))
def run(request):
    name, dead_zone, changes = RUNS[request.param]
    d = load_scenario(CONFIG / name).replace(**changes).to_dict()
    d["controller"]["robust"]["dead_zone"] = dead_zone
    sc = Scenario.from_dict(d)
    res = simulate(sc)
    assert res.diverged_at is None
    return sc, res


def test_estimates_freeze_exactly_inside_the_zone(run):
    sc, res = run
    dz = sc.controller.robust.dead_zone
    assert dz > 0
    inside = inside_zone(sc, res.z[:-1])
    frozen = np.all(res.estimates[1:] == res.estimates[:-1], axis=1)
    np.testing.assert_array_equal(frozen, inside)
    # sample 0 holds the initial estimates of the scenario (the law at t = 0 uses them)
    c = sc.controller
    assert list(res.estimates[0]) == [*c.theta_hat0, *c.kappa_hat0, c.D_hat0, c.b_hat0]


def test_adaptation_resumes_outside_the_zone_and_stops_again(run):
    """Inside before the failure, outside after it (adaptation resumes), inside again later."""
    sc, res = run
    dz = sc.controller.robust.dead_zone
    t_f = sc.faults[0].time
    inside = inside_zone(sc, res.z)
    k_f = int(np.searchsorted(res.t, t_f - 1e-12))
    assert inside[k_f - 50:k_f].all()                       # frozen just before the failure
    out = np.nonzero(~inside[k_f:])[0] + k_f
    assert out.size >= 20 and out[0] <= k_f + 5             # the failure pushes z_n out
    assert inside[out[0]:].any()                            # ... and it comes back in
    out = out[out + 1 < len(res.t)]
    moved = np.any(res.estimates[out + 1] != res.estimates[out], axis=1)
    assert moved.all()
    back = np.nonzero(inside[out[0]:-1])[0] + out[0]
    np.testing.assert_array_equal(res.estimates[back + 1], res.estimates[back])


def test_D_hat_grows_by_the_update_law_outside_the_zone(run):
    """D_hat[k+1] - D_hat[k] = dt eta_d |z_n[k]| outside the zone. rtol 1e-9: the increment
    (~1e-6) is the difference of two D_hat values ~1e-2, which loses ~1e-18 / 1e-6 relative."""
    sc, res = run
    j = res.estimate_names.index("D_hat")
    dt, eta_d, dz = sc.simulation.dt, sc.controller.eta_d, sc.controller.robust.dead_zone
    zn = np.abs(res.z[:-1, -1])
    out = ~inside_zone(sc, res.z[:-1])
    inc = np.diff(res.estimates[:, j])
    np.testing.assert_allclose(inc[out], dt * eta_d * zn[out], rtol=1e-9, atol=0)
    assert np.all(inc[~out] == 0.0)


@pytest.mark.parametrize("offset, adapts", [(-1e-12, False), (0.0, False), (1e-12, True)],
                         ids=["inside", "on-the-edge", "outside"])
def test_the_zone_is_closed(offset, adapts):
    """|z_n| = dead_zone exactly is inside (no adaptation, RobustConfig: 'no adaptation while
    |z_n| <= dead_zone'); a hair above it adapts."""
    sc = load_scenario(CONFIG / "paper_stuck.yaml")
    ctrl = AdaptiveController(sc)
    dz = sc.controller.robust.dead_zone
    r = Reference(sc.reference_expr, 1)(0.0)                # y_r(0) = 0: z_1 = x_1
    before = ctrl.estimates()
    s = ctrl.step([dz + offset], r, 0.001)
    assert s.z[0] == dz + offset
    assert (ctrl.estimates() != before) is adapts
    assert ctrl.projection_active is False                  # b_hat far inside its bounds
