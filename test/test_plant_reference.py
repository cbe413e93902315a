"""The plant (eq. 1) against references that share no code with hyst_adaptive.core.plant.

* its right-hand side against eq. (1) written out by hand in ``math`` (every term, including the
  external disturbance d̄̄(t) and the modelling error eta(x, t), whose presence and sign are
  checked on their own);
* ``StrictFeedbackPlant.step`` against scipy's ``solve_ivp`` (DOP853, rtol = 1e-12) on the
  hand-written right-hand side, with the actuator outputs u held constant over each control
  period (zero-order hold, as the sampled loop delivers them), for n = 1 and n = 3;
* its order of convergence: with the hold periods fixed and the RK4 step h halved, the error
  must fall by 2^4 = 16 (forward Euler would give 2, a second-order method 4).

Both plants have a time-varying d̄̄(t) and an eta(x, t) that depends on x and t, so that a
wrong time argument of the RK4 stages or a lost term shows.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hyst_adaptive.core.config import PlantConfig
from hyst_adaptive.core.plant import StrictFeedbackPlant

# ----------------------------------------------------------------------------- the two plants
#: Section IV (n = 1, p = 1, m = 2), with a disturbance and an x-dependent eta added
N1 = dict(n=1, phi=[["(1 - exp(-x1)) / (1 + exp(-x1))"]], beta=["1.9 + 0.1*sin(x1)", "2"],
          theta=[2.0], b=[1.0, 0.8], x0=[0.5], phi0="0.2*cos(x1)", delta="0.2",
          disturbance="0.05*cos(3*t) + 0.02", eta="0.1*sin(t)*cos(x1)")
#: n = 3, p = 2, m = 2: every row has its own phi_i and the last row phi_0, beta_i(x), d, eta
N3 = dict(n=3, phi=[["sin(x1)", "0.2*x1"], ["0.5*x1*x2", "tanh(x2)"],
                    ["cos(x3)", "x1*x3 + 0.3*x2**2"]],
          beta=["2 + cos(x1)", "1.5 + 0.2*sin(x2*x3)"], theta=[1.0, -0.5], b=[1.0, 0.8],
          x0=[0.5, -0.2, 0.1], phi0="-x2 - 0.5*x3", delta="0.2",
          disturbance="0.3*sin(2*t) - 0.1", eta="0.15*cos(1.5*t)*sin(x1 + x3)")
PLANTS = {"n1": N1, "n3": N3}


def d_of(name, t):
    """d̄̄(t) of the plant, by hand."""
    if name == "n1":
        return 0.05 * math.cos(3 * t) + 0.02
    return 0.3 * math.sin(2 * t) - 0.1


def eta_of(name, t, x):
    """eta(x, t) of the plant, by hand."""
    if name == "n1":
        return 0.1 * math.sin(t) * math.cos(x[0])
    return 0.15 * math.cos(1.5 * t) * math.sin(x[0] + x[2])


def rhs_by_hand(name, t, x, u, d=True, eta=True):
    """Eq. (1) written out: x_i' = x_{i+1} + phi_i^T theta (i < n),
    x_n' = phi_0 + phi_n^T theta + sum b_i beta_i u_i + d̄̄(t) + eta(x, t)."""
    extra = (d_of(name, t) if d else 0.0) + (eta_of(name, t, x) if eta else 0.0)
    if name == "n1":
        (x1,) = x
        phi = (1 - math.exp(-x1)) / (1 + math.exp(-x1))
        b1, b2 = 1.9 + 0.1 * math.sin(x1), 2.0
        return [0.2 * math.cos(x1) + 2.0 * phi + 1.0 * b1 * u[0] + 0.8 * b2 * u[1] + extra]
    x1, x2, x3 = x
    th1, th2 = 1.0, -0.5
    b1, b2 = 2 + math.cos(x1), 1.5 + 0.2 * math.sin(x2 * x3)
    return [x2 + math.sin(x1) * th1 + 0.2 * x1 * th2,
            x3 + 0.5 * x1 * x2 * th1 + math.tanh(x2) * th2,
            (-x2 - 0.5 * x3) + math.cos(x3) * th1 + (x1 * x3 + 0.3 * x2 ** 2) * th2
            + 1.0 * b1 * u[0] + 0.8 * b2 * u[1] + extra]


def plant(name, **changes) -> StrictFeedbackPlant:
    return StrictFeedbackPlant(PlantConfig(**dict(PLANTS[name], **changes)))


def random_points(name, count, seed):
    rng = np.random.default_rng(seed)
    n = PLANTS[name]["n"]
    for _ in range(count):
        yield float(rng.uniform(0, 10)), list(rng.uniform(-2, 2, size=n)), \
            list(rng.uniform(-3, 3, size=2))


# ----------------------------------------------------------------------------- right-hand side
@pytest.mark.parametrize("name", list(PLANTS))
def test_rhs_is_eq_1(name):
    """plant.f against eq. (1) by hand at 40 random (t, x, u): rtol 1e-13 / atol 1e-13, a few
    ulps of terms of size ~10 (lambdify's common-subexpression order differs from the hand
    order)."""
    p = plant(name)
    for t, x, u in random_points(name, 40, seed=len(name)):
        np.testing.assert_allclose(p.f(t, x, u), rhs_by_hand(name, t, x, u), rtol=1e-13,
                                   atol=1e-13)


@pytest.mark.parametrize("name", list(PLANTS))
@pytest.mark.parametrize("term, zero", [("d", dict(disturbance="0")), ("eta", dict(eta="0"))])
def test_disturbance_and_eta_enter_the_last_row_with_a_plus_sign(name, term, zero):
    """f(full) - f(term set to 0) = (0, .., 0, term) exactly where it must be: the last row, with
    sign +. A plant that dropped the term gives 0, a mis-signed one -term; so the difference is
    also checked to be far from 0 (|term| >= 1e-3 at the chosen points). rtol 1e-12 / atol 1e-14:
    the difference of two ~10-sized sums loses ~1e-15 absolute."""
    full, without = plant(name), plant(name, **zero)
    n = PLANTS[name]["n"]
    checked = 0
    for t, x, u in random_points(name, 30, seed=7):
        want = d_of(name, t) if term == "d" else eta_of(name, t, x)
        if abs(want) < 1e-3:
            continue
        diff = full.f(t, x, u) - without.f(t, x, u)
        np.testing.assert_allclose(diff[:-1], np.zeros(n - 1), rtol=0, atol=1e-14)
        np.testing.assert_allclose(diff[-1], want, rtol=1e-12, atol=1e-14)
        # the hand-written reference without the term agrees with the plant without it
        np.testing.assert_allclose(without.f(t, x, u), rhs_by_hand(
            name, t, x, u, d=term != "d", eta=term != "eta"), rtol=1e-13, atol=1e-13)
        checked += 1
    assert checked >= 20


@pytest.mark.parametrize("name", list(PLANTS))
def test_disturbance_and_eta_change_the_trajectory(name):
    """Integrated over 1 s, each of d̄̄ and eta moves x_n by far more than the integration error
    (>= 1e-3 vs <= 1e-9): a step that ignored the time argument or a term would show."""
    dt, N = 0.01, 100
    runs = {}
    for key, changes in (("full", {}), ("no_d", dict(disturbance="0")), ("no_eta", dict(eta="0"))):
        p, x = plant(name, **changes), list(PLANTS[name]["x0"])
        for k in range(N):
            x = p.step(k * dt, x, U(k), dt)
        runs[key] = np.array(x)
    assert abs(runs["full"][-1] - runs["no_d"][-1]) > 1e-3
    assert abs(runs["full"][-1] - runs["no_eta"][-1]) > 1e-3


# ----------------------------------------------------------------------------- step vs solve_ivp
def U(k):
    """The actuator outputs held over control period k (piecewise constant, deterministic)."""
    return [1.5 * math.sin(0.7 * k + 0.3), -0.8 + 1.2 * math.cos(0.45 * k)]


def reference_trajectory(name, periods, period):
    """x at t_k = k * period, k = 0..periods: DOP853 on the hand-written eq. (1), restarted at
    every period boundary (u jumps there), rtol 1e-12 / atol 1e-13 (its own error ~1e-12,
    far below the RK4 errors compared with it)."""
    x = list(PLANTS[name]["x0"])
    out = [x]
    for k in range(periods):
        u = U(k)
        sol = solve_ivp(lambda t, y: rhs_by_hand(name, t, y, u), (k * period, (k + 1) * period),
                        x, method="DOP853", rtol=1e-12, atol=1e-13)
        assert sol.success
        x = list(sol.y[:, -1])
        out.append(x)
    return np.array(out)


def rk4_trajectory(name, periods, period, substeps=1, calls=1):
    """x at t_k from plant.step with u held over each period; ``substeps`` per call and
    ``calls`` calls per period (h = period / (substeps * calls))."""
    p = plant(name)
    x = list(PLANTS[name]["x0"])
    out = [x]
    hc = period / calls
    for k in range(periods):
        for j in range(calls):
            x = p.step(k * period + j * hc, x, U(k), hc, substeps)
        out.append(list(x))
    return np.array(out)


PERIODS, PERIOD = 20, 0.1          # 2 s, inputs held for 0.1 s each
_REF = {}


def ref(name):
    if name not in _REF:
        _REF[name] = reference_trajectory(name, PERIODS, PERIOD)
    return _REF[name]


@pytest.mark.parametrize("name", list(PLANTS))
def test_step_matches_solve_ivp(name):
    """RK4 with h = 1e-3 (100 calls per hold period) equals the DOP853 reference to atol 1e-11.
    Measured: max |error| 1.6e-10 (n = 1) and 1.8e-9 (n = 3) at h = 1e-2, so C h^4 predicts
    ~2e-14 at h = 1e-3; the measured 1-2e-13 there is the reference's own error and round-off.
    atol 1e-11 is 50x that, and 10^7 below what forward Euler leaves at h = 1e-3 (4e-4, 9e-4)."""
    got = rk4_trajectory(name, PERIODS, PERIOD, calls=100)
    np.testing.assert_allclose(got, ref(name), rtol=0, atol=1e-11)


@pytest.mark.parametrize("name", list(PLANTS))
@pytest.mark.parametrize("how", ["substeps", "calls"])
def test_order_of_convergence_is_four(name, how):
    """Global error at t = 2 s (max over the period boundaries) for h = 0.05, 0.025, 0.0125,
    0.00625, with the hold periods (0.1 s) fixed: each halving of h divides the error by 2^4 = 16
    for RK4. The ratios must lie in [13, 19.5] (measured 14.4 .. 15.7 for n = 1, 16.0 .. 16.2
    for n = 3) and the
    observed order log2(ratio) within 4 +- 0.3; forward Euler gives ratio 2, a second-order
    method 4. ``substeps``: h = period / s in one call (``step(..., substeps=s)``); ``calls``: s
    calls of step(dt=h) per period."""
    errors = []
    for s in (2, 4, 8, 16):
        kw = dict(substeps=s) if how == "substeps" else dict(calls=s)
        got = rk4_trajectory(name, PERIODS, PERIOD, **kw)
        errors.append(float(np.max(np.abs(got - ref(name)))))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert errors[-1] > 1e-11, errors       # still far above the reference's own error
    assert np.all((ratios > 13.0) & (ratios < 19.5)), (errors, ratios)
    np.testing.assert_allclose(np.log2(ratios), 4.0, rtol=0, atol=0.3)


@pytest.mark.parametrize("name", list(PLANTS))
@pytest.mark.parametrize("substeps", [2, 3, 7])
def test_substeps_are_equal_steps_of_the_same_rk4(name, substeps):
    """step(t, x, u, dt, s) is s RK4 steps of dt/s starting at t, t + dt/s, ...: it equals s
    calls of step(..., dt/s) with those start times to the last bit (same operations), and the
    time-varying d̄̄(t), eta(x, t) make the stage times matter."""
    p = plant(name)
    dt, t0 = 0.3, 1.7
    x = list(PLANTS[name]["x0"])
    u = U(3)
    one = p.step(t0, x, u, dt, substeps)
    h = dt / substeps
    many = x
    for s in range(substeps):
        many = p.step(t0 + s * h, many, u, h)
    np.testing.assert_array_equal(one, many)
    assert p.step(t0 + 0.5, x, u, dt, substeps) != one      # the start time matters


def test_step_does_not_change_its_arguments_and_returns_floats():
    cfg = PlantConfig(**N3)
    p = StrictFeedbackPlant(cfg)
    assert (p.cfg, p.n, p.m) == (cfg, 3, 2)
    # the symbolic right-hand side it keeps is the one it integrates
    import sympy as sp
    from hyst_adaptive.core.expressions import T, state_symbols
    subs = {T: 0.3, **dict(zip(state_symbols(3), [0.5, -0.2, 0.1])),
            sp.Symbol("u1", real=True): 1.0, sp.Symbol("u2", real=True): -1.0}
    np.testing.assert_allclose([float(e.subs(subs)) for e in p.rhs_expr],
                               p.f(0.3, [0.5, -0.2, 0.1], [1.0, -1.0]), rtol=1e-13)
    x, u = [0.5, -0.2, 0.1], [1.0, -1.0]
    out = p.step(0.0, x, u, 0.01, 2)
    assert x == [0.5, -0.2, 0.1] and u == [1.0, -1.0]
    assert len(out) == 3 and all(type(v) is float for v in out)
    f = p.f(0.0, x, u)
    assert f.dtype == np.float64 and f.shape == (3,)


# ------------------------------------------------------------- advance: outputs change mid-period
@pytest.mark.parametrize("name", list(PLANTS))
def test_advance_applies_each_output_from_its_change_time(name):
    """advance(t0, t1, x, u, changes): u holds from t0 and each (t_c, i, u_i) replaces output i
    from t_c on. Against scipy (DOP853, rtol 1e-12) on the hand-written eq. (1) from breakpoint to
    breakpoint, with RK4 steps of at most 1e-4 s (error ~1e-14, atol 1e-11); the outputs in force
    at t1 are returned; a change at t1 itself holds from t1 (returned, not integrated)."""
    p = plant(name)
    x0 = list(PLANTS[name]["x0"])
    t0, t1 = 0.4, 0.4 + 0.006
    u0 = [0.5, -0.2]
    changes = [(0.4013, 0, 1.5), (0.4021, 1, 2.0), (0.4021, 0, -1.0), (0.4047, 1, 0.3),
               (t1, 0, 7.0)]
    edges = [t0, 0.4013, 0.4021, 0.4047, t1]
    held = [[0.5, -0.2], [1.5, -0.2], [-1.0, 2.0], [-1.0, 0.3]]
    x = x0
    for a, b, u in zip(edges[:-1], edges[1:], held):
        sol = solve_ivp(lambda t, y: rhs_by_hand(name, t, y, u), (a, b), x, method="DOP853",
                        rtol=1e-12, atol=1e-13)
        x = list(sol.y[:, -1])
    got, u_end = p.advance(t0, t1, x0, u0, changes, max_step=1e-4)
    np.testing.assert_allclose(got, x, rtol=0, atol=1e-11)
    assert u_end == [7.0, 0.3] and u0 == [0.5, -0.2]


@pytest.mark.parametrize("max_step, steps", [(None, 1), (0.01, 1), (0.0025, 4), (0.003, 4),
                                             (0.004, 3), (0.02, 1)])
def test_advance_takes_the_fewest_rk4_steps_of_at_most_max_step(max_step, steps):
    """With no change, advance over dt is step(t0, x, u, dt, s) to the last bit, with
    s = ceil(dt / max_step) (dt / max_step = 4 in floats counts as 4, not 5), s = 1 without
    max_step; changes before t0 hold from t0, changes after t1 from t1 (they are returned)."""
    p = plant("n3")
    x0, u = list(N3["x0"]), [1.0, -0.5]
    dt, t0 = 0.01, 1.3
    want = p.step(t0, x0, u, (t0 + dt) - t0, steps)      # the span advance sees, in floats
    got, u_end = p.advance(t0, t0 + dt, x0, u, (), max_step=max_step)
    np.testing.assert_array_equal(got, want)
    assert u_end == u
    early = p.advance(t0, t0 + dt, x0, [0.0, 0.0], [(t0 - 1.0, 0, 1.0), (t0 - 0.5, 1, -0.5)],
                      max_step=max_step)
    np.testing.assert_array_equal(early[0], want)
    late = p.advance(t0, t0 + dt, x0, u, [(t0 + 5.0, 1, 9.0)], max_step=max_step)
    np.testing.assert_array_equal(late[0], want)
    assert late[1] == [1.0, 9.0]
