"""Theorem 1 checked along simulated runs: the Lyapunov function (29) with the true parameters.

Inside each interval between failures, (34) gives dV_j/dt <= -sum_k K_k z_k^2, so

    W(t) = V_j(t) + int_0^t sum_k K_k z_k(s)^2 ds

must be non-increasing (hyst_adaptive.core.lyapunov.lyapunov_trace; it may jump at a failure, where
the ideal kappa and S_j change). The theorem assumes continuous time and ideal switching, so the
runs use controller.sign.mode = "sign" and a small step. What remains is discretization error:
with a sampled sign the loop chatters in a band of width O(dt) around z_n = 0 and kappa_hat, D_hat
drift at a rate O(dt) there (PAPER_NOTES), so W can rise by O(dt). The test therefore asserts
  (1) the largest rise of W inside each interval is at most BOUND_FACTOR = 3 times the rise measured
      at dt = 1e-4 (MEASURED_RISE, per case and interval, relative to W(0)), plus a round-off
      floor of 1e-9 W(0). The runs are deterministic, so the measured value is what the code gives
      today; the factor 3 leaves room for harmless changes of summation order while any change
      of the discretization or of a law that makes W rise more than that fails. (A single 3 %
      of W(0) bound, used before, was up to 10^5 times the measured rise and could not fail.)
  (2) it is discretization error: halving dt (2e-4 -> 1e-4) shrinks it at least to 65 % (first
      order gives 50 %; measured 21-48 % before the failure, 20-24 % after it), up to the same
      round-off floor.
A wrong design or update law leaves a rise that does not shrink with dt; the negative control at the
end shows the check catches such an error (tau_n zeroed or halved in theta_hat' = tau_n).
D_hat(0) is set to the bound D used in (29), so that W(0) = O(1) is not dominated by the constant
D^2 / (2 eta_d) and a bound relative to W(0) is meaningful.
"""

import numpy as np
import pytest
import sympy as sp

from hyst_adaptive.core.backstepping import BacksteppingDesign
from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.expressions import T, state_symbols
from hyst_adaptive.core.lyapunov import disturbance_bound, ideal_kappa, lyapunov_trace
from hyst_adaptive.core.simulator import simulate

ACT = {"alpha": 1.0, "c": 3.1635, "B1": 0.345, "uc0": 0.0, "v0": 0.0}   # Section IV hysteresis
DURATION = 2.0
T_FAULT = 1.0
SHRINK = 0.65
#: largest rise of W / W(0) in (before the failure, after it), measured at dt = 1e-4 on
#: 2026-12-16 with the estimates each sample's law used (recording format 2; with the values
#: after the update, as before, n2p2 happened not to rise at all). 2e-4 gives about 2x these
#: before the failure and 4-5x after it.
MEASURED_RISE = {"n1p1": (2.621e-3, 2.354e-7), "n2p2": (2.234e-7, 5.01e-8),
                 "n3p1": (1.176e-2, 6.676e-7), "n3p2": (1.123e-2, 6.339e-7)}
BOUND_FACTOR = 3.0
FLOOR = 1e-9           # round-off of W ~ 1.5 summed over 2e4 samples is ~1e-12 absolute


def bound(case, j):
    """The allowed rise in interval j (0: before the failure, 1: after), relative to W(0)."""
    return BOUND_FACTOR * MEASURED_RISE[case][j] + FLOOR

CASES = {
    # n = 1: Section IV plant (p = 1) with the paper's h_n
    "n1p1": dict(n=1, phi=[["(1 - exp(-x1)) / (1 + exp(-x1))"]], theta=[2.0],
                 beta=["1.9 + 0.1*sin(x1)", "2"], b=[1.0, 1.0], eta="0.1*sin(t)", delta="0.1",
                 disturbance="0", h_n="8 + 0.38*sin(x1)", x0=[1.0], reference="sin(t)",
                 Gamma=1.0),
    # n = 2, p = 2, with a bounded external disturbance d(t)
    "n2p2": dict(n=2, phi=[["sin(x1)", "0.5*x1"], ["x1*x2", "cos(x2)"]], theta=[1.0, -0.5],
                 beta=["2 + cos(x1)", "1.5"], b=[1.0, 0.8], eta="0.1*sin(t)*cos(x1)",
                 delta="0.1", disturbance="0.05*cos(3*t)", h_n=None, x0=[0.5, 0.0],
                 reference="0.5*sin(t)", Gamma=[[1.0, 0.2], [0.2, 0.8]]),
    # n = 3, p = 1 and p = 2
    "n3p1": dict(n=3, phi=[["sin(x1)"], ["0.5*x1*x2"], ["cos(x3)"]], theta=[1.0],
                 beta=["2 + cos(x1)", "1.5"], b=[1.0, 0.8], eta="0.1*sin(t)*cos(x1)",
                 delta="0.1", disturbance="0", h_n=None, x0=[0.5, 0.0, 0.0],
                 reference="0.5*sin(t)", Gamma=1.0),
    "n3p2": dict(n=3, phi=[["sin(x1)", "0.2*x1"], ["0.5*x1*x2", "0"], ["cos(x3)", "x1*x3"]],
                 theta=[1.0, -0.5], beta=["2 + cos(x1)", "1.5"], b=[1.0, 0.8],
                 eta="0.1*sin(t)*cos(x1)", delta="0.1", disturbance="0", h_n=None,
                 x0=[0.5, 0.0, 0.0], reference="0.5*sin(t)", Gamma=1.0),
}


def scenario(case, dt, D_hat0=None, duration=DURATION):
    c = CASES[case]
    d = {
        "name": f"lyapunov_{case}",
        "plant": {"n": c["n"], "phi": c["phi"], "beta": c["beta"], "delta": c["delta"],
                  "theta": c["theta"], "b": c["b"], "eta": c["eta"],
                  "disturbance": c["disturbance"], "x0": c["x0"]},
        "actuators": [dict(ACT), dict(ACT)],
        "controller": {"K": [2.0] * c["n"], "Gamma": c["Gamma"], "Gamma_kappa": 0.2,
                       "Gamma_b": 0.1, "eta_d": 0.5, "b_min": [0.5, 0.5], "b_max": [1.5, 1.5],
                       "h_n": c["h_n"] or {"auto": True, "epsilon": 0.01}, "b_hat0": 0.6,
                       "D_hat0": 0.0 if D_hat0 is None else D_hat0,
                       "sign": {"mode": "sign", "epsilon": 0.02},
                       "robust": {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None}},
        "reference": c["reference"],
        "faults": [{"actuator": 2, "time": T_FAULT, "stuck": 1.0}],
        "simulation": {"dt": dt, "duration": duration},
    }
    sc = Scenario.from_dict(d)
    if D_hat0 is None:                   # start D_hat at the bound D used in (29)
        t = np.arange(sc.simulation.steps + 1) * dt
        return scenario(case, dt, D_hat0=disturbance_bound(sc, t), duration=duration)
    return sc


def run(case, dt):
    sc = scenario(case, dt)
    res = simulate(sc)
    assert res.diverged_at is None
    tr = lyapunov_trace(sc, res.t, res.z, res.estimates, res.events)
    return sc, res, tr


_RUNS = {}


def cached_run(case, dt):
    if (case, dt) not in _RUNS:
        _RUNS[(case, dt)] = run(case, dt)
    return _RUNS[(case, dt)]


@pytest.mark.parametrize("case", list(CASES))
def test_lyapunov_non_increasing_between_failures(case):
    sc, res, tr = cached_run(case, 1e-4)
    _, _, tr_coarse = cached_run(case, 2e-4)
    W0 = tr.W[0]
    assert [e["t"] for e in res.events] == [pytest.approx(T_FAULT)]
    assert len(tr.intervals) == 2 == len(tr_coarse.intervals)
    # the run is not trivial: V itself falls by a sizeable part of W(0) before the failure
    first = res.t < T_FAULT
    assert tr.V[0] - np.min(tr.V[first]) > 0.05 * W0
    for j, ((t0, t1, rise), (_, _, rise_c)) in enumerate(zip(tr.intervals, tr_coarse.intervals)):
        assert rise <= bound(case, j) * W0, (case, t0, t1, rise / W0, MEASURED_RISE[case][j])
        assert rise <= SHRINK * rise_c + FLOOR * W0, (case, t0, t1, rise, rise_c)
    assert tr.violations(max(bound(case, 0), bound(case, 1)) * W0) == []


@pytest.mark.parametrize("case", list(CASES))
def test_proof_hypotheses_hold_along_the_run(case):
    """What the proof uses: h_n(x) >= (b_max - b_min) beta(x) + delta(x) (eq. 21/22),
    |eta(x, t)| <= delta(x), b_i in [b_imin, b_imax] (Assumption 2), and
    |v_i - c_i u_ci| <= max(|v_i(0) - c_i u_ci(0)|, (c_i - B_i1)/alpha_i) (the bound in D)."""
    sc, res, tr = cached_run(case, 1e-4)
    n = sc.n
    xs = state_symbols(n)
    ctrl = sc.controller
    lo, hi = ctrl.b_bounds
    beta = sum(b ** 2 for b in sc.plant.beta_expr) / 2
    need = sp.lambdify(xs, (hi - lo) * beta + sc.plant.delta_expr, modules="numpy")
    h_n = sp.lambdify(xs, ctrl.h_n_expr, modules="numpy")
    X = [res.x[:, i] for i in range(n)]
    hv = np.broadcast_to(h_n(*X), res.t.shape)
    nv = np.broadcast_to(need(*X), res.t.shape)
    assert np.all(hv >= nv), float(np.min(hv - nv))
    eta = sp.lambdify([*xs, T], sc.plant.eta_expr, modules="numpy")
    delta = sp.lambdify(xs, sc.plant.delta_expr, modules="numpy")
    assert np.all(np.abs(eta(*X, res.t)) <= np.broadcast_to(delta(*X), res.t.shape))
    for b, bmin, bmax in zip(sc.plant.b, ctrl.b_min, ctrl.b_max):
        assert bmin <= b <= bmax
    for i, a in enumerate(sc.actuators):
        bound = max(abs(a.v0 - a.c * a.uc0), (a.c - a.B1) / a.alpha)
        assert np.all(np.abs(res.v[:, i] - a.c * res.uc[:, i]) <= bound * (1 + 1e-12))
    # the estimate b_hat stays in the projection interval
    assert np.all((res.estimates[:, -1] >= lo) & (res.estimates[:, -1] <= hi))


def test_h_n_of_the_paper_is_a_valid_bound_everywhere():
    """Section IV: h_n = 8 + 0.38 sin x >= 2 beta(x) + 0.1 for all x (PAPER_NOTES: eq. 22 gives
    7.71 + 0.38 sin x + 0.01 sin^2 x)."""
    sc = scenario("n1p1", 1e-3)
    x1 = state_symbols(1)[0]
    beta = sum(b ** 2 for b in sc.plant.beta_expr) / 2
    gap = sp.lambdify([x1], sc.controller.h_n_expr - (2.0 * beta + 0.1), modules="numpy")
    xx = np.linspace(-10, 10, 20001)
    assert np.min(gap(xx)) > 0.27


def test_disturbance_bound_and_ideal_kappa_of_the_paper():
    sc = scenario("n1p1", 1e-3)
    # D = |d(t)| bound + 1/2 sum ((c - B1)/alpha)^2 = 0 + (3.1635 - 0.345)^2
    np.testing.assert_allclose(disturbance_bound(sc, np.linspace(0, 2, 11)), 2.8185 ** 2,
                               rtol=1e-14)
    kappa, S = ideal_kappa(sc, {})
    np.testing.assert_allclose([S, *kappa], [2 * 3.1635, 1 / (2 * 3.1635), 0, 0], rtol=1e-14)
    kappa, S = ideal_kappa(sc, {2: (0.0, 4.5)})                  # actuator 2 stuck at 4.5
    np.testing.assert_allclose([S, *kappa], [3.1635, 1 / 3.1635, 0, -4.5 / 3.1635], rtol=1e-14)
    kappa, S = ideal_kappa(sc, {1: (0.25, 0.0)})                 # partial loss
    np.testing.assert_allclose(S, 1.25 * 3.1635, rtol=1e-14)
    sc2 = scenario("n2p2", 1e-3)
    np.testing.assert_allclose(disturbance_bound(sc2, np.linspace(0, 2, 2001)),
                               0.05 + 2.8185 ** 2, rtol=1e-12)


def test_trace_recomputes_eq_29():
    """V of the trace equals (29) written out from the recorded signals (rtol 1e-12)."""
    sc, res, tr = cached_run("n2p2", 1e-4)
    c = sc.controller
    theta = np.array(sc.plant.theta)
    th_t = theta - res.estimates[:, :2]
    Gi = np.linalg.inv(np.array(c.Gamma))
    k = np.searchsorted(res.t, T_FAULT - 1e-12)
    V = 0.5 * np.sum(res.z ** 2, axis=1) + 0.5 * np.einsum("ij,jk,ik->i", th_t, Gi, th_t) \
        + 0.5 * (tr.D - res.estimates[:, 5]) ** 2 / c.eta_d
    for sl, failed in ((slice(0, k), {}), (slice(k, None), {2: (0.0, 1.0)})):
        kappa, S = ideal_kappa(sc, failed)
        kt = kappa - res.estimates[sl, 2:5]
        V[sl] += 0.5 * S * np.sum(kt * kt, axis=1) / 0.2
    np.testing.assert_allclose(tr.V, V, rtol=1e-12)
    integral = np.concatenate([[0], np.cumsum(np.diff(res.t) * 0.5 * (
        np.sum(2.0 * res.z[1:] ** 2, axis=1) + np.sum(2.0 * res.z[:-1] ** 2, axis=1)))])
    np.testing.assert_allclose(tr.W - tr.V, integral, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("case, factor, broken", [
    ("n2p2", 0.0, (0, 1)), ("n3p1", 0.5, (0, 1)), ("n3p2", 0.5, (0, 1)),
    ("n2p2", 0.9, (0, 1)), ("n3p1", 0.9, (1,))])
def test_negative_control_wrong_update_law_is_detected(monkeypatch, case, factor, broken):
    """theta_hat' = factor * tau_n instead of tau_n (no adaptation / a wrong tuning function): W
    then rises beyond twice the bound in the intervals ``broken`` (measured 0.027-0.11 W(0) for
    factors 0 and 0.5, against bounds of at most 0.035 W(0) before the failure and 1.6e-6 W(0)
    after it; a 10 % error, factor 0.9, gives 4e-3 W(0) for n = 2 and 4.8e-4 W(0) after the
    failure for n = 3, which the former 3 % bound could not see), and the rise does not shrink
    with dt. (For n = 1 the sliding mode of the sign law masks such an error: z_1 = z_n is held
    at 0.)"""
    orig = BacksteppingDesign.evaluate

    def scaled_tau(self, x, theta_hat, r):
        out = list(orig(self, x, theta_hat, r))
        for j in range(self.p):
            out[self.n + 1 + j] *= factor
        return out
    monkeypatch.setattr(BacksteppingDesign, "evaluate", scaled_tau)
    rises = {}
    for dt in (2e-4, 1e-4):
        sc, res, tr = run(case, dt)
        rises[dt] = [iv[2] / tr.W[0] for iv in tr.intervals]
    for j in broken:
        assert rises[1e-4][j] > 2 * bound(case, j), (case, j, rises)
        assert rises[1e-4][j] > SHRINK * rises[2e-4][j]
