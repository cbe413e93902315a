"""The symbolic tuning-functions design (backstepping.py) and the adaptive law (controller.py).

(a) symbolic partial derivatives vs central finite differences;
(b) n = 1: the controller against the Section IV law and update laws (28) written out by hand;
(c) n = 2, 3: the closed-loop error dynamics of the tuning-functions design (Krstic,
    Kanellakopoulos, Kokotovic 1995, Sect. 4.5) hold numerically.
"""
import functools
import math

import numpy as np
import pytest

from hyst_adaptive.core.backstepping import BacksteppingDesign
from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.controller import AdaptiveController, sign_function
from hyst_adaptive.core.plant import StrictFeedbackPlant
from hyst_adaptive.core.reference import Reference

ACT = {"alpha": 1.0, "c": 3.1635, "B1": 0.345}
NO_ROBUST = {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None}

# strict-feedback plants: phi rows for (n, p)
PLANTS = {
    (2, 1): [["sin(x1)"], ["x1*x2 + cos(x2)"]],
    (2, 2): [["sin(x1)", "0.5*x1^2"], ["x1*x2", "exp(-x2^2) + x1"]],
    (3, 1): [["sin(x1)"], ["0.5*x1*x2"], ["cos(x3) + x1*x2*x3"]],
    (3, 2): [["sin(x1)", "0.2*x1"], ["0.5*x1*x2", "tanh(x2)"], ["cos(x3)", "x1*x3 + x2^2"]],
}
THETA = {1: [1.3], 2: [1.3, -0.7]}
GAMMA = {1: 0.8, 2: [[1.0, 0.3], [0.3, 0.5]]}


def strict_scenario(n, p, m=2, phi0="0.3*x1*x2" , K=None, reference="0.5*sin(t) + 0.2*cos(2*t)"):
    if n == 1:
        phi0 = "0.3*cos(x1)"
    return Scenario.from_dict({
        "plant": {"n": n, "phi": PLANTS[(n, p)], "phi0": phi0,
                  "beta": (["2 + cos(x1)", "1.5"] if m == 2 else ["1"]),
                  "theta": THETA[p], "b": [1.0, 0.8][:m], "x0": [0.1] * n},
        "actuators": [ACT] * m,
        "controller": {"K": K or [1.5, 2.0, 2.5][:n], "Gamma": GAMMA[p],
                       "b_min": [0.5] * m, "b_max": [1.5] * m, "robust": NO_ROBUST},
        "reference": reference,
        "simulation": {"dt": 0.001, "duration": 1.0},
    })


# ----------------------------------------------------------------------------- (a) partials
def central_gradient(f, args, rel=1e-5):
    g = np.empty(len(args))
    for k in range(len(args)):
        h = rel * max(1.0, abs(args[k]))
        a, b = list(args), list(args)
        a[k] += h
        b[k] -= h
        g[k] = (f(a) - f(b)) / (2 * h)
    return g


@pytest.mark.parametrize("n, p", [(2, 1), (2, 2), (3, 1), (3, 2)])
def test_partials_match_finite_differences(n, p):
    """Gradient of alpha_i w.r.t. (x, theta_hat, y_r^(0..n)) vs central differences with relative
    step 1e-5: truncation ~1e-10 f''' and round-off ~1e-11, so rtol 1e-6 / atol 1e-7."""
    design = ideal_loop(n, p)[1]
    rng = np.random.default_rng(10 * n + p)
    nargs = n + p + n + 1
    for i in range(1, n):
        grad_fn = design.partials(i)

        def alpha(args):
            return grad_fn(args[:n], args[n:n + p], args[n + p:])[0]
        for _ in range(6):
            pt = list(rng.uniform(-1.5, 1.5, size=nargs))
            out = grad_fn(pt[:n], pt[n:n + p], pt[n + p:])
            assert len(out) == 1 + nargs
            np.testing.assert_allclose(out[1:], central_gradient(alpha, pt), rtol=1e-6, atol=1e-7)
            # strict-feedback structure: alpha_i depends on x1..xi and y_r^(0..i-1) only
            grad = np.array(out[1:])
            assert np.all(grad[i:n] == 0.0)
            assert np.all(grad[n + p + i:] == 0.0)


def test_partials_value_is_the_virtual_control():
    design = ideal_loop(3, 2)[1]
    import sympy as sp
    for i in (1, 2):
        expr = design.virtual_control(i)
        f = sp.lambdify(design.args, expr, modules="math")
        pt = [0.3, -0.2, 0.5, 0.7, -1.1, 0.2, 0.1, -0.4, 0.9]
        np.testing.assert_allclose(design.partials(i)(pt[:3], pt[3:5], pt[5:])[0], f(*pt),
                                   rtol=1e-13)
    with pytest.raises(ValueError, match=r"alpha_1\.\.alpha_2 exist; asked for 3"):
        design.virtual_control(3)
    with pytest.raises(ValueError):
        design.partials(0)


def test_alpha1_is_eq_10():
    """alpha_1 = -K1 z1 - phi_1^T theta_hat (eq. 10), exactly."""
    design = BacksteppingDesign(strict_scenario(2, 2))
    x1, x2 = design.x
    th1, th2 = design.theta_hat
    r0 = design.r[0]
    import sympy as sp
    want = -1.5 * (x1 - r0) - (sp.sin(x1) * th1 + 0.5 * x1 ** 2 * th2)
    assert sp.simplify(design.virtual_control(1) - want) == 0


@pytest.mark.parametrize("n, p", [(1, 1), (2, 1)])
def test_alpha_smooth_is_the_expression_evaluate_uses(n, p):
    """design.alpha_smooth (eq. 23 without the s(z_n) terms; the campaign engine compiles it) is
    the expression whose value evaluate() returns: n = 1 by hand,
    -K1 z1 - phi_1 theta_hat - phi_0 + y_r' (Section IV plant, K1 = 1, phi_0 = 0); n = 2
    against evaluate at a point."""
    design = BacksteppingDesign(paper_scenario() if n == 1 else strict_scenario(n, p))
    x, th, r = [0.3, -0.2][:n], [0.4], [0.1, 0.5, -0.2][:n + 1]
    subs = {**dict(zip(design.x, x)), **dict(zip(design.theta_hat, th)),
            **dict(zip(design.r, r))}
    got = float(design.alpha_smooth.subs(subs))
    if n == 1:
        z1 = 0.3 - 0.1
        want = -z1 - (1 - math.exp(-0.3)) / (1 + math.exp(-0.3)) * 0.4 + 0.5
        np.testing.assert_allclose(got, want, rtol=1e-13)
    np.testing.assert_allclose(got, design.evaluate(x, th, r)[n], rtol=1e-12)


# ----------------------------------------------------------------------------- (b) n = 1 law
def paper_scenario(p=1, phi0="0", Gamma=0.1, Gamma_kappa=1.0, mode="sign", eps=0.02,
                   theta_hat0=None, kappa_hat0=(0.0, 0.0, 0.0), D_hat0=0.0, b_hat0=0.6,
                   robust=NO_ROBUST, K=1.0):
    phi = ["(1 - exp(-x1)) / (1 + exp(-x1))"] + (["sin(x1)"] if p == 2 else [])
    return Scenario.from_dict({
        "plant": {"n": 1, "phi": [phi], "phi0": phi0, "beta": ["1.9 + 0.1*sin(x1)", "2"],
                  "delta": "0.1", "theta": [2.0] * p, "b": [1.0, 1.0], "eta": "0.1*sin(t)",
                  "x0": [0.5]},
        "actuators": [ACT, ACT],
        "controller": {"K": [K], "Gamma": Gamma, "Gamma_kappa": Gamma_kappa, "Gamma_b": 0.1,
                       "eta_d": 0.1, "b_min": [0.5, 0.5], "b_max": [1.5, 1.5],
                       "h_n": "8 + 0.38*sin(x1)", "theta_hat0": theta_hat0 or [0.0] * p,
                       "kappa_hat0": list(kappa_hat0), "D_hat0": D_hat0, "b_hat0": b_hat0,
                       "sign": {"mode": mode, "epsilon": eps}, "robust": robust},
        "reference": "sin(t)",
        "faults": [{"actuator": 2, "time": 2.0, "stuck": 4.5}],
        "simulation": {"dt": 0.001, "duration": 20.0},
    })


def hand_law(x, t, theta_hat, kappa_hat, D_hat, b_hat, p, phi0, K, Gamma, Gk, s, dt,
             eta_d=0.1, Gamma_b=0.1, b_lo=0.25, b_hi=2.25):
    """Section IV written out: alpha, u_c (27) and one forward-Euler step of (28)."""
    phi = np.array([(1 - math.exp(-x)) / (1 + math.exp(-x))] + ([math.sin(x)] if p == 2 else []))
    b1, b2 = 1.9 + 0.1 * math.sin(x), 2.0
    beta = 0.5 * (b1 ** 2 + b2 ** 2)
    h_n = 8 + 0.38 * math.sin(x)
    z = x - math.sin(t)
    alpha = (-K * z - phi @ theta_hat - phi0(x) + math.cos(t)
             - s(z) * (D_hat + b_hat * beta + h_n))
    omega = np.array([alpha, b1, b2])
    uc = np.array([kappa_hat @ omega / b1, kappa_hat @ omega / b2])
    new = dict(D_hat=D_hat + dt * eta_d * abs(z),
               kappa_hat=kappa_hat - dt * Gk @ omega * z,
               theta_hat=theta_hat + dt * Gamma @ phi * z,
               b_hat=min(b_hi, max(b_lo, b_hat + dt * Gamma_b * abs(z) * beta)))
    return dict(z=z, alpha=alpha, omega=omega, uc=uc, beta=beta, h_n=h_n,
                tau=Gamma @ phi * z), new


SIGN_MODES = [("sign", 0.02), ("tanh", 0.05), ("sat", 0.3)]
HAND_SIGN = {"sign": lambda eps: (lambda z: float(np.sign(z))),
             "tanh": lambda eps: (lambda z: math.tanh(z / eps)),
             "sat": lambda eps: (lambda z: float(np.clip(z / eps, -1.0, 1.0)))}


@pytest.mark.parametrize("mode, eps", SIGN_MODES)
@pytest.mark.parametrize("p, phi0", [(1, "0"), (2, "0.3*cos(x1)")])
def test_n1_controller_equals_section_iv_law(mode, eps, p, phi0):
    """AdaptiveController vs the hand-written numpy law at 12 random states and estimates:
    rtol 1e-12 (same arithmetic up to summation order)."""
    rng = np.random.default_rng(["sign", "tanh", "sat"].index(mode) * 10 + p)
    Gamma = 0.1 if p == 1 else [[0.4, 0.1], [0.1, 0.2]]
    Gk = [[1.0, 0.2, 0.0], [0.2, 0.8, 0.1], [0.0, 0.1, 0.5]]
    G = np.atleast_2d(np.array(Gamma, dtype=float)) * (np.eye(p) if p == 1 else 1)
    phi0_fn = (lambda x: 0.0) if phi0 == "0" else (lambda x: 0.3 * math.cos(x))
    design = None
    dt = 0.01
    for _ in range(12):
        th = rng.normal(size=p)
        ka = rng.normal(size=3)
        D = float(rng.uniform(0, 3))
        b = float(rng.uniform(0.25, 2.25))
        sc = paper_scenario(p=p, phi0=phi0, Gamma=Gamma, Gamma_kappa=Gk, mode=mode, eps=eps,
                            theta_hat0=th.tolist(), kappa_hat0=ka.tolist(), D_hat0=D, b_hat0=b)
        ctrl = AdaptiveController(sc, design=design)
        design = ctrl.design
        x = float(rng.uniform(-2, 2))
        t = float(rng.uniform(0, 10))
        r = Reference(sc.reference_expr, 1)(t)
        want, new = hand_law(x, t, th, ka, D, b, p, phi0_fn, 1.0, G, np.array(Gk),
                             HAND_SIGN[mode](eps), dt)
        got = ctrl.step([x], r, dt)
        np.testing.assert_allclose(got.z, [want["z"]], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(got.alpha, want["alpha"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.omega, want["omega"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.uc, want["uc"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.tau, want["tau"], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose([got.beta, got.h_n], [want["beta"], want["h_n"]], rtol=1e-13)
        np.testing.assert_allclose(ctrl.theta_hat, new["theta_hat"], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ctrl.kappa_hat, new["kappa_hat"], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ctrl.D_hat, new["D_hat"], rtol=1e-13)
        np.testing.assert_allclose(ctrl.b_hat, new["b_hat"], rtol=1e-13)
        np.testing.assert_array_equal(ctrl.Gamma_kappa, np.array(Gk))      # the gain as given
        # the estimate vector (recorded on /controller/estimates) is theta, kappa, D, b in order
        assert ctrl.estimates() == [*ctrl.theta_hat, *ctrl.kappa_hat, ctrl.D_hat, ctrl.b_hat]


def test_sign_functions():
    s = sign_function("sign", 1.0)
    assert [s(-2.0), s(0.0), s(1e-300)] == [-1.0, 0.0, 1.0]
    t = sign_function("tanh", 0.1)
    np.testing.assert_allclose(t(0.05), math.tanh(0.5), rtol=1e-15)
    q = sign_function("sat", 0.1)
    assert [q(-1.0), q(0.05), q(0.2)] == [-1.0, 0.5, 1.0]
    with pytest.raises(ValueError, match=r"unknown sign realisation"):
        sign_function("sgn", 0.1)


def test_b_hat_projection_clips_to_b_max():
    sc = paper_scenario(b_hat0=2.2)
    ctrl = AdaptiveController(sc)
    r = Reference(sc.reference_expr, 1)(0.0)
    s = ctrl.step([3.0], r, 0.5)                          # big |z| beta dt: would leave [0.25, 2.25]
    assert ctrl.b_hat == 2.25 and ctrl.projection_active
    assert 2.2 + 0.5 * 0.1 * abs(s.z[0]) * s.beta > 2.25
    ctrl.step([0.0], Reference(sc.reference_expr, 1)(0.0), 1e-6)   # z = 0: no motion
    assert ctrl.b_hat == 2.25 and not ctrl.projection_active
    ctrl.step([3.0], r, 0.5)
    assert ctrl.projection_active is True
    ctrl.reset()                                          # back to the initial estimates
    assert ctrl.estimates() == [0.0, 0.0, 0.0, 0.0, 0.0, 2.2]
    assert ctrl.projection_active is False
    assert AdaptiveController(sc).projection_active is False


@pytest.mark.parametrize("b_hat0", [0.25, 2.25], ids=["at-b_min", "at-b_max"])
def test_b_hat_projection_is_active_only_when_the_step_leaves_the_interval(b_hat0):
    """b_hat exactly on a bound and an update too small to move it (dt = 1e-300, |z| = 0.5):
    b_hat stays on the bound and the projection is not active, at either end (the interval is
    closed: [b_min, b_max] = [0.25, 2.25])."""
    sc = paper_scenario(b_hat0=b_hat0)
    ctrl = AdaptiveController(sc)
    ctrl.step([0.5], Reference(sc.reference_expr, 1)(0.0), 1e-300)
    assert ctrl.b_hat == b_hat0 and ctrl.projection_active is False


@pytest.mark.parametrize("robust, check", [
    ({"dead_zone": 0.6, "sigma": 0.0, "kappa_max": None}, "frozen"),
    ({"dead_zone": 0.0, "sigma": 0.7, "kappa_max": None}, "sigma"),
    ({"dead_zone": 0.0, "sigma": 0.0, "kappa_max": 0.05}, "ball"),
])
def test_robust_modifications(robust, check):
    ka0 = [0.3, -0.2, 0.1]
    sc = paper_scenario(robust=robust, kappa_hat0=ka0, Gamma_kappa=0.5)
    ctrl = AdaptiveController(sc)
    x, t, dt = 0.5, 0.0, 0.01                             # z = 0.5
    before = ctrl.estimates()
    s = ctrl.step([x], Reference(sc.reference_expr, 1)(t), dt)
    if check == "frozen":                                 # |z| = 0.5 <= dead zone: no adaptation
        assert ctrl.estimates() == before
        return
    want = np.array(ka0) - dt * 0.5 * np.array(s.omega) * s.z[0]
    if check == "sigma":                                  # kappa' = -G (omega z + sigma kappa)
        want -= dt * 0.5 * 0.7 * np.array(ka0)
        np.testing.assert_allclose(ctrl.kappa_hat, want, rtol=1e-13)
    else:                                                 # projected onto ||kappa|| <= 0.05
        np.testing.assert_allclose(np.linalg.norm(ctrl.kappa_hat), 0.05, rtol=1e-13)
        np.testing.assert_allclose(ctrl.kappa_hat, want * 0.05 / np.linalg.norm(want), rtol=1e-13)


def test_ideal_kappa_reproduces_alpha():
    """With the ideal kappa of (32) the m actuator channels deliver exactly alpha (eq. 31, in its
    consistent form with rho_i and the stuck terms): sum_i b_i beta_i (rho_i c_i u_ci + u_ki)."""
    from hyst_adaptive.core.lyapunov import ideal_kappa
    sc = paper_scenario()
    c = [a.c for a in sc.actuators]
    b = sc.plant.b
    for failed in ({}, {2: (0.0, 4.5)}, {1: (0.4, 0.0)}, {1: (0.3, 0.0), 2: (0.0, -1.0)}):
        kappa, S = ideal_kappa(sc, failed)
        for x, alpha in ((0.3, 2.0), (-1.2, -7.5)):
            beta = np.array([1.9 + 0.1 * math.sin(x), 2.0])
            omega = np.array([alpha, *beta])
            uc = kappa @ omega / beta
            rho = [failed.get(i + 1, (1.0, 0.0))[0] for i in range(2)]
            uk = [failed.get(i + 1, (1.0, 0.0))[1] for i in range(2)]
            delivered = sum(b[i] * beta[i] * (rho[i] * c[i] * uc[i] + uk[i]) for i in range(2))
            np.testing.assert_allclose(delivered, alpha, rtol=1e-13)


# ----------------------------------------------------------------------------- (c) z-dynamics
def closed_loop_zdot(design, plant, ref, x, theta_hat, t, h=1e-6):
    """z' along the ideal closed loop: plant with true theta, no disturbance, the input channel
    delivering exactly the smooth final control (x_n' = phi_0 + phi_n^T theta + alpha_smooth),
    theta_hat' = tau_n. Central difference along the flow with step h (error O(h^2))."""
    n, p = design.n, design.p
    out = design.evaluate(x, theta_hat, ref(t))
    z = np.array(out[:n])
    alpha_s = out[n]
    tau = np.array(out[n + 1:n + 1 + p])
    xdot = plant.f(t, x, [alpha_s])

    def zs(s):
        return np.array(design.evaluate(list(np.asarray(x) + s * xdot),
                                        list(np.asarray(theta_hat) + s * tau), ref(t + s))[:n])
    return z, (zs(h) - zs(-h)) / (2 * h)


@functools.lru_cache(maxsize=None)
def ideal_loop(n, p):
    """(scenario, design, plant, reference, compiled regressors W(x, theta_hat, r), compiled
    dalpha_1/dtheta_hat) for the m = 1 plant of order n with p parameters, built once."""
    import sympy as sp
    sc = strict_scenario(n, p, m=1)
    design = BacksteppingDesign(sc)
    W = sp.lambdify(design.args, [list(step.w) for step in design.steps], modules="math")
    a1 = design.steps[0].alpha if n > 1 else sp.Integer(0)
    da1 = sp.lambdify(design.args, [sp.diff(a1, v) for v in design.theta_hat], modules="math")
    return (sc, design, StrictFeedbackPlant(sc.plant), Reference(sc.reference_expr, n),
            lambda x, th, r: np.array(W(*x, *th, *r), dtype=float),
            lambda x, th, r: np.array(da1(*x, *th, *r), dtype=float))


@pytest.mark.parametrize("n, p", [(2, 1), (2, 2), (3, 1), (3, 2)])
@pytest.mark.parametrize("theta_err", [0.0, 1.0])
def test_tuning_functions_error_dynamics(n, p, theta_err):
    """Krstic et al. (1995), tuning functions, eq. (4.164) with theta_hat' = tau_n:

        z' = A_z z + W^T theta_tilde,   A_z = -diag(K) + S,   S skew-symmetric,

    derived here for n = 2 and n = 3:
        n = 2:  S = [[0, 1], [-1, 0]];
        n = 3:  S = [[0, 1, 0], [-1, 0, 1 + s23], [0, -(1 + s23), 0]],
                s23 = -dalpha_1/dtheta_hat Gamma w_3,
    where row i of W^T is the regressor w_i^T = phi_i^T - sum_k dalpha_{i-1}/dx_k phi_k^T. With
    theta_tilde = 0 this gives the energy identity z^T z' = -sum K_i z_i^2. Checked at 8 random
    points; tolerance rtol 1e-7 + atol 1e-6 (the central difference along the flow with h = 1e-6
    has relative error ~1e-10; |z| reaches ~20 at the random points)."""
    sc, design, plant, ref, regressors, da1_dth = ideal_loop(n, p)
    Gamma = np.array(sc.controller.Gamma)
    K = np.array(sc.controller.K)
    theta = np.array(sc.plant.theta)
    rng = np.random.default_rng(100 * n + 10 * p + int(theta_err))
    for _ in range(8):
        x = list(rng.uniform(-1.2, 1.2, size=n))
        t = float(rng.uniform(0, 6))
        th_hat = theta + theta_err * rng.normal(size=p)
        z, zdot = closed_loop_zdot(design, plant, ref, x, list(th_hat), t)
        W = regressors(x, list(th_hat), ref(t))                 # rows w_i^T
        s23 = -da1_dth(x, list(th_hat), ref(t)) @ Gamma @ W[2] if n == 3 else 0.0
        S = np.zeros((n, n))
        for i in range(n - 1):
            S[i, i + 1], S[i + 1, i] = 1.0, -1.0
        if n == 3:
            S[1, 2], S[2, 1] = 1.0 + s23, -(1.0 + s23)
        A = -np.diag(K) + S
        want = A @ z + W @ (theta - th_hat)
        np.testing.assert_allclose(zdot, want, rtol=1e-7, atol=1e-6)
        if theta_err == 0.0:
            np.testing.assert_allclose(z @ zdot, -np.sum(K * z * z), rtol=1e-7, atol=1e-6)


@pytest.mark.parametrize("mutation", ["theta_hat_dot=tau_2", "alpha+0.01*z2"])
def test_error_dynamics_check_detects_a_wrong_loop(mutation):
    """The identity above is sensitive: it fails when theta_hat' = tau_{n-1} instead of tau_n (the
    dalpha_k/dtheta_hat (theta_hat' - tau_n) terms no longer vanish), or when the final control
    misses a small cross term."""
    n, p = 3, 1
    sc, design, plant, ref, _, _ = ideal_loop(n, p)
    K = np.array(sc.controller.K)
    theta = list(sc.plant.theta)
    x, t = [0.4, -0.3, 0.8], 1.1
    z, zdot = closed_loop_zdot(design, plant, ref, x, theta, t)
    np.testing.assert_allclose(z @ zdot, -np.sum(K * z * z), atol=1e-6)   # the correct loop
    import sympy as sp
    subs = dict(zip(design.args, [*x, *theta, *ref(t)]))
    out = design.evaluate(x, theta, ref(t))
    if mutation == "theta_hat_dot=tau_2":
        tau = np.array([float(sp.sympify(e).subs(subs)) for e in design.steps[1].tau])
        alpha_s = out[n]
    else:
        tau = np.array(out[n + 1:n + 1 + p])
        alpha_s = out[n] + 0.01 * out[1]
    xdot = plant.f(t, x, [alpha_s])
    h = 1e-6

    def zs(s_):
        return np.array(design.evaluate(list(np.asarray(x) + s_ * xdot),
                                        list(np.asarray(theta) + s_ * tau), ref(t + s_))[:n])
    zdot_bad = (zs(h) - zs(-h)) / (2 * h)
    assert abs(z @ zdot_bad + np.sum(K * z * z)) > 1e-3
