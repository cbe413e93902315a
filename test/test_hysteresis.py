"""Backlash-like hysteresis (eq. 2) and the hysteretic actuator with failures (eq. 4).

    dv/dt = alpha |du_c/dt| (c u_c - v) + B1 du_c/dt                                   (2)

Facts derived here from (2) and asserted below. With w = v - c u_c and s = sign(du_c/dt), on a
monotone stretch dw/du_c = -alpha s w + (B1 - c), so w relaxes exponentially in |Delta u_c| to
w_inf(s) = -s W, W = (c - B1)/alpha > 0:
  * going up (s = +1) v tends to c u_c - W, going down to c u_c + W: the ascending branch lies
    BELOW the descending one, so the (u_c, v) loop is traversed counter-clockwise;
  * |w| never exceeds max(|w(0)|, W);
  * for u_c = A sin(t), the periodic loop has w(A) = -W tanh(alpha A) = -w(-A), vertical width at
    u_c = 0 of 2 W (1 - sech(alpha A)), enclosed area 4 W (A - tanh(alpha A)/alpha), and a
    deviation from the periodic loop that shrinks by exp(-2 alpha A) per half cycle.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hyst_adaptive.core.actuator import HystereticActuator
from hyst_adaptive.core.config import ActuatorConfig
from hyst_adaptive.core.failure import Fault, FaultError
from hyst_adaptive.core.hysteresis import BacklashHysteresis, hysteresis_step

PAPER = dict(alpha=1.0, c=3.1635, B1=0.345)
PARAMS = [
    PAPER,
    dict(alpha=2.5, c=1.0, B1=0.2),
    dict(alpha=0.4, c=2.0, B1=-0.5),        # negative B1 is allowed (only c > B1)
    dict(alpha=1.0, c=0.8, B1=0.79),        # c barely above B1
]
PARAM_IDS = ["paper", "fast", "negB1", "thin"]


def chain(h, u_values):
    """v after each command of ``u_values`` (closed form, linear between samples)."""
    return np.array([h.step(u) for u in u_values])


# ----------------------------------------------------------------------------- paths
# (u(t), du/dt, turning points in [0, T], T); turning points are exact so that the sampled path
# is monotone between samples.
def _sine(A=2.0, w=1.3, off=0.4, ph=0.3, T=12.0):
    u = lambda t: off + A * np.sin(w * t + ph)
    du = lambda t: A * w * np.cos(w * t + ph)
    tp = [(math.pi / 2 + k * math.pi - ph) / w for k in range(-2, 40)]
    return u, du, [t for t in tp if 0 < t < T], T


def _decaying(A=3.0, w=2.0, lam=0.15, T=15.0):
    # minor loops nested inside each other: the memory of eq. (2)
    u = lambda t: A * np.exp(-lam * t) * np.sin(w * t)
    du = lambda t: A * np.exp(-lam * t) * (w * np.cos(w * t) - lam * np.sin(w * t))
    tp = [(math.atan(w / lam) + k * math.pi) / w for k in range(0, 40)]
    return u, du, [t for t in tp if 0 < t < T], T


def _parabola(T=3.0):
    u = lambda t: (t - 1.0) ** 2 * (1.0 + 0.5 * t) - 0.5
    du = lambda t: 2 * (t - 1.0) * (1.0 + 0.5 * t) + 0.5 * (t - 1.0) ** 2
    return u, du, [1.0], T


PATHS = {"sine": _sine, "decaying": _decaying, "parabola": _parabola}


def integrate_eq2(u, du, turning, T, v0, alpha, c, B1, t_eval):
    """v(t_eval) by DOP853 on (2) (rtol = atol = 1e-12), integrated from knot to knot where the
    knots are the requested times and the turning points (|du/dt| has a kink there); each value is
    a step end point, not dense-output interpolation."""
    def rhs(t, v):
        d = du(t)
        return [alpha * abs(d) * (c * u(t) - v[0]) + B1 * d]
    knots = np.union1d(np.union1d(t_eval, turning), [0.0, T])
    vals = {0.0: v0}
    v = v0
    for a, b in zip(knots[:-1], knots[1:]):
        sol = solve_ivp(rhs, (a, b), [v], method="DOP853", rtol=1e-12, atol=1e-12)
        assert sol.success
        v = sol.y[0, -1]
        vals[b] = v
    return np.array([vals[tk] for tk in t_eval])


# ----------------------------------------------------------------------------- closed form vs ODE
@pytest.mark.parametrize("params", PARAMS, ids=PARAM_IDS)
@pytest.mark.parametrize("path", list(PATHS), ids=list(PATHS))
@pytest.mark.parametrize("dv0", [0.0, 1.7])
def test_closed_form_matches_numerical_integration(params, path, dv0):
    """One closed-form step per sample is exact when the path is monotone between samples.

    Samples: a coarse uniform grid (step 0.37 s) plus the exact turning points. Reference: DOP853
    with rtol = atol = 1e-12. Tolerance: atol 2e-8 on v (|v| is O(10)).
    """
    u, du, turning, T = PATHS[path]()
    t = np.union1d(np.arange(0.0, T, 0.37), turning)
    t = np.union1d(t, [T])
    v0 = params["c"] * float(u(0.0)) + dv0
    h = BacklashHysteresis(uc0=float(u(0.0)), v0=v0, **params)
    v_closed = np.concatenate([[v0], chain(h, [float(u(tk)) for tk in t[1:]])])
    v_ode = integrate_eq2(u, du, turning, T, v0, t_eval=t, **params)
    np.testing.assert_allclose(v_closed, v_ode, rtol=0, atol=2e-8)


def test_closed_form_needs_the_turning_points():
    """Skipping a turning point is NOT exact (the step assumes a linear, monotone command), so the
    test above is meaningful: without the turning points the error is far above its tolerance."""
    u, du, turning, T = _sine()
    t = np.arange(0.0, T, 0.37)
    h = BacklashHysteresis(uc0=float(u(0.0)), **PAPER)
    v_closed = np.concatenate([[h.v], chain(h, [float(u(tk)) for tk in t[1:]])])
    v_ode = integrate_eq2(u, du, turning, T, PAPER["c"] * float(u(0.0)), t_eval=t, **PAPER)
    assert np.max(np.abs(v_closed - v_ode)) > 1e-3


def test_explicit_closed_form_of_one_step():
    # w(u1) = w_inf + (w(u0) - w_inf) exp(-alpha |u1 - u0|), w_inf = s (B1 - c)/alpha
    a, c, B1 = 1.3, 2.0, 0.5
    v0, u0 = 0.7, -0.2
    for u1 in (1.4, -2.0, -0.2000001):
        s = 1.0 if u1 > u0 else -1.0
        winf = s * (B1 - c) / a
        want = c * u1 + winf + (v0 - c * u0 - winf) * math.exp(-a * abs(u1 - u0))
        np.testing.assert_allclose(hysteresis_step(v0, u0, u1, a, c, B1), want, rtol=1e-14)
    assert hysteresis_step(v0, u0, u0, a, c, B1) == v0          # no motion, no change


# ----------------------------------------------------------------------------- rate independence
@pytest.mark.parametrize("speed", [0.25, 3.0, 40.0])
def test_rate_independence_of_eq2(speed):
    """Eq. (2) traversed at another speed gives the same v at the same u_c (ODE solutions,
    rtol 1e-8)."""
    u, du, turning, T = _decaying()
    t = np.union1d(np.linspace(0.0, T, 60), turning)
    v_a = integrate_eq2(u, du, turning, T, 0.3, t_eval=t, **PAPER)
    us = lambda s: u(speed * s)
    dus = lambda s: speed * du(speed * s)
    v_b = integrate_eq2(us, dus, [x / speed for x in turning], T / speed, 0.3, t_eval=t / speed,
                        **PAPER)
    np.testing.assert_allclose(v_b, v_a, rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("params", PARAMS, ids=PARAM_IDS)
def test_rate_independence_of_the_sampled_element(params):
    """A monotone stretch sampled coarsely or finely gives the same v (semigroup property of the
    closed form; rtol 1e-12)."""
    knots = [0.0, 2.5, -1.0, 0.3, -0.2, 4.0]
    coarse = BacklashHysteresis(**params)
    fine = BacklashHysteresis(**params)
    rng = np.random.default_rng(1)
    for a, b in zip(knots[:-1], knots[1:]):
        coarse.step(b)
        inner = np.sort(rng.uniform(min(a, b), max(a, b), size=200))
        for x in (inner if b > a else inner[::-1]):
            fine.step(x)
        fine.step(b)
        np.testing.assert_allclose(fine.v, coarse.v, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- boundedness
@pytest.mark.parametrize("params", PARAMS, ids=PARAM_IDS)
@pytest.mark.parametrize("w0", [0.0, 9.0, -25.0])
def test_d1_stays_bounded_on_long_random_paths(params, w0):
    """|v - c u_c| <= max(|v0 - c uc0|, (c - B1)/alpha) along 50 000 random steps (steps of every
    size, reversals at every sample), with 1e-12 relative slack for round-off; once the path has
    travelled far, |w| is inside the asymptotic band (c - B1)/alpha."""
    rng = np.random.default_rng(abs(int(w0 * 7)) + int(params["alpha"] * 10))
    h = BacklashHysteresis(uc0=0.5, v0=params["c"] * 0.5 + w0, **params)
    W = h.bound()
    assert W == pytest.approx((params["c"] - params["B1"]) / params["alpha"])
    bound = max(abs(w0), W)
    scale = np.exp(rng.uniform(-6, 1.5, size=50_000))
    steps = rng.normal(size=50_000) * scale
    u = 0.5 + np.cumsum(steps)
    w = np.empty(len(u))
    for k, x in enumerate(u):
        h.step(float(x))
        w[k] = h.d1
    np.testing.assert_array_less(np.abs(w), bound * (1 + 1e-12) + 1e-12)
    travelled = np.cumsum(np.abs(steps))
    far = travelled > travelled[0] + 60.0 / params["alpha"]   # exp(-60) of the initial offset
    assert far.any()
    np.testing.assert_array_less(np.abs(w[far]), W * (1 + 1e-9))
    assert np.max(np.abs(w[far])) > 0.5 * W                  # and the band is actually used


# ----------------------------------------------------------------------------- loop shape
def _sine_run(A, alpha, c, B1, cycles=8, per_quarter=200):
    """u_c = A sin(theta) sampled with the extrema exactly on the grid; returns u, v, phase."""
    N = 4 * per_quarter
    theta = np.arange(cycles * N + 1) * (2 * math.pi / N)
    u = A * np.sin(theta)
    u[per_quarter::2 * per_quarter] = np.tile([A, -A], cycles * 2)[:len(u[per_quarter::2 * per_quarter])]
    h = BacklashHysteresis(alpha, c, B1, uc0=0.0)
    v = np.concatenate([[h.v], chain(h, u[1:])])
    return u, v, N, per_quarter


@pytest.mark.parametrize("A, params", [
    (2.0, PAPER), (0.5, PAPER), (1.0, dict(alpha=2.5, c=1.0, B1=0.2)),
    (3.0, dict(alpha=0.4, c=2.0, B1=-0.5)),
])
def test_sine_loop_shape(A, params):
    alpha, c, B1 = params["alpha"], params["c"], params["B1"]
    W = (c - B1) / alpha
    # enough cycles for the transient exp(-4 alpha A per cycle) to fall below 1e-13
    u, v, N, q = _sine_run(A, alpha, c, B1, cycles=math.ceil(30 / (4 * alpha * A)) + 2)
    w = v - c * u
    last = slice(len(u) - N - 1, len(u))      # the last full cycle, theta in [2 pi k, 2 pi (k+1)]
    uu, ww = u[last], w[last]
    # ascending branch: theta in (-pi/2, pi/2) mod 2 pi; descending: (pi/2, 3 pi/2)
    up_u = np.concatenate([uu[3 * q:], uu[1:q + 1]])
    up_w = np.concatenate([ww[3 * q:], ww[1:q + 1]])
    down_u, down_w = uu[q:3 * q + 1], ww[q:3 * q + 1]
    assert np.all(np.diff(up_u) > 0) and np.all(np.diff(down_u) < 0)

    # 1. the ascending branch lies below the descending one at every interior u_c
    grid = np.linspace(-A, A, 101)[1:-1]
    w_up = np.interp(grid, up_u, up_w)
    w_down = np.interp(grid, down_u[::-1], down_w[::-1])
    assert np.all(w_down - w_up > 0)
    # counter-clockwise traversal: positive signed (shoelace) area in the (u_c, v) plane
    vv = v[last]
    shoelace = 0.5 * np.sum(uu[:-1] * vv[1:] - uu[1:] * vv[:-1])
    area = 4 * W * (A - math.tanh(alpha * A) / alpha)
    np.testing.assert_allclose(shoelace, area, rtol=2e-4)       # trapezoid error O(1/N^2)

    # 2. the periodic loop of the derivation (error exp(-4 alpha A cycles), sampled exactly)
    np.testing.assert_allclose(ww[q], -W * math.tanh(alpha * A), rtol=1e-9, atol=1e-9)   # u = A
    np.testing.assert_allclose(ww[3 * q], W * math.tanh(alpha * A), rtol=1e-9, atol=1e-9)  # u = -A
    width0 = ww[2 * q] - ww[0]                                                          # u = 0
    np.testing.assert_allclose(width0, 2 * W * (1 - 1 / math.cosh(alpha * A)), rtol=1e-9, atol=1e-9)

    # 3. periodicity: the loop closes; the deviation from it shrinks by exp(-2 alpha A) per half cycle
    at_top = w[q::N]                      # w at u = A, one per cycle
    dev = at_top - (-W * math.tanh(alpha * A))
    assert abs(dev[0]) > 1e-3 * W         # the first cycle is not on the periodic loop
    # ratios while the deviation is well above round-off (|dev| > 1e-9 W)
    k = int(np.argmax(np.abs(dev) < 1e-9 * W)) if np.any(np.abs(dev) < 1e-9 * W) else len(dev)
    assert k >= 2
    ratio = dev[1:k] / dev[0:k - 1]
    np.testing.assert_allclose(ratio, math.exp(-4 * alpha * A), rtol=1e-4)


def test_loop_memory_from_the_initial_state():
    """Starting on the branch 'from above' vs 'from below' changes v, and the difference decays as
    exp(-alpha |Delta u|) along a monotone path (rtol 1e-12)."""
    a, c, B1 = PAPER["alpha"], PAPER["c"], PAPER["B1"]
    h1 = BacklashHysteresis(a, c, B1, uc0=0.0, v0=1.0)
    h2 = BacklashHysteresis(a, c, B1, uc0=0.0, v0=-1.0)
    for x in np.linspace(0.0, 3.0, 31)[1:]:
        h1.step(x), h2.step(x)
        np.testing.assert_allclose(h1.v - h2.v, 2.0 * math.exp(-a * x), rtol=1e-12)


# ----------------------------------------------------------------------------- element API
@pytest.mark.parametrize("kw", [dict(alpha=0.0, c=1.0, B1=0.0), dict(alpha=-1.0, c=1.0, B1=0.0),
                                dict(alpha=1.0, c=0.0, B1=-1.0), dict(alpha=1.0, c=1.0, B1=1.0),
                                dict(alpha=1.0, c=1.0, B1=2.0)])
def test_element_refuses_bad_parameters(kw):
    with pytest.raises(ValueError, match=r"alpha > 0, c > 0 and c > B1"):
        BacklashHysteresis(**kw)


def test_element_initial_state():
    h = BacklashHysteresis(1.0, 2.0, 0.5, uc0=1.5)
    assert (h.uc, h.v, h.d1) == (1.5, 3.0, 0.0)
    h = BacklashHysteresis(1.0, 2.0, 0.5, uc0=1.5, v0=2.0)
    assert h.d1 == -1.0


# ----------------------------------------------------------------------------- actuator
def _actuator(**kw):
    cfg = ActuatorConfig(**{**PAPER, "uc0": 0.0, "v0": 0.0, **kw})
    return HystereticActuator(cfg, 1)


COMMANDS = 2.0 * np.sin(np.linspace(0, 4 * math.pi, 401)) + np.linspace(0, 1, 401)


def test_actuator_normal_is_the_hysteresis():
    act = _actuator()
    ref = BacklashHysteresis(**PAPER, uc0=0.0, v0=0.0)
    for uc in COMMANDS:
        u, v = act.step(float(uc))
        assert v == ref.step(float(uc))
        assert u == v
    assert act.failure.health == "normal"
    assert act.output == (v, v)


@pytest.mark.parametrize("fault, expect", [
    (Fault.stuck(1, 0.0, 4.5), lambda v: np.full_like(v, 4.5)),
    (Fault.stuck(1, 0.0, 0.0), lambda v: np.zeros_like(v)),
    (Fault.loss(1, 0.0, 0.3), lambda v: 0.3 * v),
])
def test_actuator_with_fault(fault, expect):
    act = _actuator()
    ref = BacklashHysteresis(**PAPER, uc0=0.0, v0=0.0)
    k_fail = 150
    us, vs = [], []
    for k, uc in enumerate(COMMANDS):
        if k == k_fail:
            act.fail(fault)
        u, v = act.step(float(uc))
        us.append(u), vs.append(v)
        assert v == ref.step(float(uc))                 # v keeps following the command
    us, vs = np.array(us), np.array(vs)
    np.testing.assert_array_equal(us[:k_fail], vs[:k_fail])
    np.testing.assert_allclose(us[k_fail:], expect(vs[k_fail:]), rtol=1e-15, atol=0)
    assert np.ptp(vs[k_fail:]) > 1.0                    # v really moved meanwhile
    assert act.failure.health == fault.kind
    with pytest.raises(FaultError, match=r"already failed"):
        act.fail(Fault.loss(1, 9.0, 0.5))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_actuator_refuses_non_finite_command_and_keeps_state(bad):
    act = _actuator()
    act.step(1.0)
    before = (act.hysteresis.uc, act.hysteresis.v)
    with pytest.raises(ValueError, match=r"actuator 1: command u_c = .* is not finite"):
        act.step(bad)
    assert (act.hysteresis.uc, act.hysteresis.v) == before


def test_actuator_initial_v0_from_config():
    cfg = ActuatorConfig(**PAPER, uc0=1.0)            # v0 defaults to c uc0
    act = HystereticActuator(cfg, 2)
    assert act.output == (PAPER["c"], PAPER["c"])
