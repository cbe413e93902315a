"""Robust realisations of the update laws (28) (controller.robust) and the config checks.

(a) one update on a hand-made sample: each dead-zone gate, each projection and the switching sigma
    against hand-computed values;
(b) every option off: exactly the forward-Euler step of (28), written out by hand;
(c) closed loop: the flags in SimResult.adaptation match the signals, adaptation resumes outside
    the zone (also for z_1 large while z_n is held), a stale state freezes every law;
(d) the checks the paper implies (h_n bound, Assumption 2, bounds of the projections) and the
    schema of the new fields.
"""
import copy
import json
import math

import numpy as np
import pytest
import yaml

from hyst_adaptive.cli import app as cli
from hyst_adaptive.core.config import ConfigError, RobustConfig, Scenario, load_scenario
from hyst_adaptive.core.controller import (ACTIVITY_NAMES, LAWS, AdaptiveController, ControlSample,
                                      switching_sigma)
from hyst_adaptive.core.simulator import simulate

ACT = {"alpha": 1.0, "c": 3.1635, "B1": 0.345}
OFF = {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None, "theta_bounds": None,
       "kappa_bounds": None, "D_max": None, "sigma_switch": None}

# n = 2, p = 1, m = 2: cheap to derive; the unit tests drive update() with hand-made samples
BASE2 = {
    "name": "adapt2",
    "plant": {"n": 2, "phi": [["0.2*sin(x1)"], ["-x1"]], "beta": ["1 + 0.2*cos(x1)", "1.5"],
              "delta": "0.1", "theta": [1.0], "b": [1.0, 0.8], "eta": "0.1*sin(2*t)",
              "x0": [0.3, 0.0]},
    "actuators": [ACT, ACT],
    "controller": {"K": [2.0, 2.0], "Gamma": 0.5, "Gamma_kappa": 0.5, "Gamma_b": 0.1,
                   "eta_d": 0.2, "b_min": [0.5, 0.5], "b_max": [1.5, 1.5], "b_hat0": 0.6,
                   "theta_hat0": [0.4], "kappa_hat0": [0.3, -0.2, 0.1], "D_hat0": 0.05,
                   "sign": {"mode": "tanh", "epsilon": 0.02}, "robust": dict(OFF)},
    "reference": "0.5*sin(t)",
    "faults": [{"actuator": 2, "time": 1.0, "stuck": 1.0}],
    "simulation": {"dt": 0.001, "duration": 2.0},
}
# Section IV (n = 1) with the paper's h_n
BASE1 = {
    "name": "adapt1",
    "plant": {"n": 1, "phi": [["(1 - exp(-x1)) / (1 + exp(-x1))"]],
              "beta": ["1.9 + 0.1*sin(x1)", "2"], "delta": "0.1", "theta": [2.0],
              "b": [1.0, 1.0], "eta": "0.1*sin(t)", "x0": [0.5]},
    "actuators": [ACT, ACT],
    "controller": {"K": [1.0], "Gamma": 0.1, "Gamma_kappa": 1.0, "Gamma_b": 0.1, "eta_d": 0.1,
                   "b_min": [0.5, 0.5], "b_max": [1.5, 1.5], "h_n": "8 + 0.38*sin(x1)",
                   "b_hat0": 0.6, "sign": {"mode": "tanh", "epsilon": 0.02},
                   "robust": dict(OFF)},
    "reference": "sin(t)",
    "faults": [{"actuator": 2, "time": 2.0, "stuck": 4.5}],
    "simulation": {"dt": 0.001, "duration": 3.0},
}
DT = 0.01
OMEGA = [-2.0, 1.1, 1.5]     # [alpha, beta_1, beta_2]
TAU = [0.3]
BETA = 1.7


def scenario(base=BASE2, robust=None, **controller):
    d = copy.deepcopy(base)
    d["controller"]["robust"].update(robust or {})
    d["controller"].update(controller)
    return Scenario.from_dict(d)


@pytest.fixture(scope="module")
def design2():
    # one symbolic design for every unit test (the options do not enter it)
    return AdaptiveController(scenario()).design


def controller(design2, robust=None, **kw):
    return AdaptiveController(scenario(robust=robust, **kw), design2)


def sample(z, omega=OMEGA, tau=TAU, beta=BETA):
    return ControlSample(uc=[0.0, 0.0], z=list(z), alpha=omega[0], omega=list(omega),
                         tau=list(tau), beta=beta, h_n=8.0)


def euler_28(c: AdaptiveController, s: ControlSample, dt: float):
    """The forward-Euler step of the update laws (28), written out by hand (same float order)."""
    zn = s.z[-1]
    D = c.D_hat + dt * c.eta_d * abs(zn)                           # D_hat' = eta_d |z_n|
    G = c.scenario.controller.Gamma_kappa
    kappa = [k - dt * sum(G[i][j] * (s.omega[j] * zn) for j in range(len(s.omega)))
             for i, k in enumerate(c._kappa)]                     # kappa_hat' = -G_k omega z_n
    theta = [th + dt * ta for th, ta in zip(c._theta, s.tau)]      # theta_hat' = tau_n
    b = c.b_hat + dt * c.Gamma_b * abs(zn) * s.beta                # b_hat' = proj(G_b |z_n| beta)
    b = min(c.b_hi, max(c.b_lo, b))
    return [*theta, *kappa, D, b]


def flags(c, kind):
    return tuple(c.activity[ACTIVITY_NAMES.index(f"{law}_{kind}")] for law in LAWS)


# ----------------------------------------------------------------------------- (a) gates
GATES = [
    # mode, weights, z, (theta, kappa, D, b) frozen; dead zone 0.01
    ("per_law", None, [0.1, 0.001], (False, True, True, True)),   # z_1 large, z_n held
    ("per_law", None, [0.001, 0.02], (False, False, False, False)),
    ("per_law", None, [0.006, 0.006], (True, True, True, True)),  # ||z|| = 0.0085 inside
    ("per_law", None, [0.0, 0.01], (True, True, True, True)),     # on the edge: inside (<=)
    ("per_law", [0.0, 1.0], [0.1, 0.001], (True, True, True, True)),   # z_1 weighted out
    ("per_law", [4.0, 1.0], [0.004, 0.001], (True, True, True, True)),  # sqrt(6.5e-5) = 0.0081
    ("per_law", [9.0, 1.0], [0.004, 0.001], (False, True, True, True)),  # sqrt(1.45e-4) = 0.012
    ("norm", None, [0.1, 0.001], (False, False, False, False)),
    ("norm", None, [0.006, 0.006], (True, True, True, True)),
    ("z_n", None, [0.1, 0.001], (True, True, True, True)),       # issue 11: z_1 large, all frozen
    ("z_n", None, [0.001, 0.02], (False, False, False, False)),
]


@pytest.mark.parametrize("mode, weights, z, frozen", GATES)
def test_dead_zone_gates(design2, mode, weights, z, frozen):
    c = controller(design2, {"dead_zone": 0.01, "dead_zone_on": mode,
                             "dead_zone_weights": weights})
    s = sample(z)
    before = c.estimates()
    want = euler_28(c, s, DT)
    c.update(s, DT)
    assert flags(c, "frozen") == frozen
    assert c.frozen == list(frozen)
    got = c.estimates()
    p, m = c.p, c.m
    sl = {"theta": slice(0, p), "kappa": slice(p, p + m + 1), "D": slice(p + m + 1, p + m + 2),
          "b": slice(p + m + 2, p + m + 3)}
    for law, fr in zip(LAWS, frozen):
        # a frozen law keeps its value exactly; an adapting one takes the step of (28) exactly
        assert got[sl[law]] == (before if fr else want)[sl[law]], law
    assert not any(flags(c, "projected")) and not any(flags(c, "sigma")) and not c.stale


def test_n1_every_mode_tests_z1(design2):
    for mode in ("per_law", "norm", "z_n"):
        sc = scenario(BASE1, {"dead_zone": 0.004, "dead_zone_on": mode})
        c = AdaptiveController(sc)
        c.update(sample([0.003], omega=OMEGA), DT)
        assert c.frozen == [True] * 4
        c.update(sample([-0.005], omega=OMEGA), DT)
        assert c.frozen == [False] * 4


# ----------------------------------------------------------------------------- (a) projections
def test_kappa_box_clips_only_the_component_that_leaves(design2):
    box = [[0.0, 0.312], [-1.0, 1.0], [-1.0, 1.0]]
    c = controller(design2, {"kappa_bounds": box})
    s = sample([0.0, 0.5])                              # kappa_1' = -0.5 * (-2) * 0.5 = +0.5
    free = euler_28(c, s, DT)                           # kappa_1 -> 0.305: inside
    c.update(s, DT)
    assert c.estimates() == free and flags(c, "projected") == (False,) * 4
    c.update(s, DT)                                     # 0.310: inside
    c.update(s, DT)                                     # 0.315 > 0.312: clipped onto the bound
    k = c.kappa_hat
    assert k[0] == 0.312
    np.testing.assert_allclose(k[1:], [-0.2 - 3 * DT * 0.5 * 1.1 * 0.5,
                                       0.1 - 3 * DT * 0.5 * 1.5 * 0.5], rtol=1e-14)
    assert flags(c, "projected") == (False, True, False, False)


def test_theta_box_and_D_max(design2):
    c = controller(design2, {"theta_bounds": [[-0.5, 0.401]], "D_max": 0.0505})
    s = sample([0.0, 0.5], tau=[0.3])                   # theta 0.4 + 0.003 > 0.401
    c.update(s, DT)
    assert c.theta_hat.tolist() == [0.401]
    assert c.D_hat == 0.0505                            # 0.05 + 0.01 * 0.2 * 0.5 = 0.051 > 0.0505
    assert flags(c, "projected") == (True, False, True, False)
    c.update(sample([0.0, 0.5], tau=[-0.3]), DT)        # back inside the box: not projected
    np.testing.assert_allclose(c.theta_hat, [0.401 - 0.003], rtol=1e-14)
    assert flags(c, "projected") == (False, False, True, False)


def test_b_hat_projection_flag_and_kappa_ball(design2):
    c = controller(design2, {"kappa_max": 0.2}, b_hat0=2.2497)
    s = sample([0.0, 0.5])
    c.update(s, DT)                                     # b 2.2497 + 0.01*0.1*0.5*1.7 > 2.25
    assert c.b_hat == 2.25 and c.projection_active
    np.testing.assert_allclose(np.linalg.norm(c.kappa_hat), 0.2, rtol=1e-14)
    assert flags(c, "projected") == (False, True, False, True)


# ----------------------------------------------------------------------------- (a) switching sigma
@pytest.mark.parametrize("norm, expected", [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (1.25, 0.05),
                                            (1.5, 0.1), (2.0, 0.2), (7.0, 0.2)])
def test_switching_sigma_is_zero_inside_the_ball_and_continuous(norm, expected):
    np.testing.assert_allclose(switching_sigma(norm, 1.0, 0.2), expected, rtol=1e-15, atol=0)


@pytest.mark.parametrize("norm, expected", [(0.5, 0.0), (0.8, 0.12), (1.0, 0.2), (1.2, 0.2),
                                            (1.45, 0.2), (3.0, 0.2)])
def test_switching_sigma_ramps_between_M_and_2M(norm, expected):
    """M = 0.5, sigma0 = 0.2: the ramp sigma0 (||.||/M - 1) ends at 2M = 1.0 (not at 3M, nor at
    2/M = 4), where it reaches sigma0."""
    np.testing.assert_allclose(switching_sigma(norm, 0.5, 0.2), expected, rtol=1e-14, atol=0)


def test_clip_moves_only_what_leaves_the_box():
    """_clip onto [(lo, hi), ...]: below lo -> lo, above hi -> hi, the rest (bounds included)
    unchanged; the flag says whether any entry moved."""
    from hyst_adaptive.core.controller import _clip
    box = [(0.0, 1.0), (-2.0, 2.0), (-1.0, 0.5)]
    assert _clip([-0.5, 3.0, 0.2], box) == ([0.0, 2.0, 0.2], True)
    assert _clip([0.5, -2.5, 0.5], box) == ([0.5, -2.0, 0.5], True)
    assert _clip([0.0, 2.0, -1.0], box) == ([0.0, 2.0, -1.0], False)
    assert _clip([0.3, 0.0, 0.4], box) == ([0.3, 0.0, 0.4], False)


def test_switching_sigma_acts_only_outside_the_balls(design2):
    sw = {"sigma0": 0.4, "theta_radius": 0.25, "kappa_radius": 0.5, "D_radius": 0.04}
    c = controller(design2, {"sigma_switch": sw})
    s = sample([0.0, 0.5])
    th0, k0, D0 = c.theta_hat.copy(), c.kappa_hat.copy(), c.D_hat
    c.update(s, DT)
    # |theta| = 0.4 = 1.6 M: sigma = 0.24; |kappa| = 0.374 < 0.5: none; D = 0.05 = 1.25 M: 0.1
    np.testing.assert_allclose(c.theta_hat, th0 + DT * (0.3 - 0.24 * 0.5 * th0), rtol=1e-14)
    np.testing.assert_allclose(c.kappa_hat, k0 - DT * 0.5 * np.array(OMEGA) * 0.5, rtol=1e-14)
    np.testing.assert_allclose(c.D_hat, D0 + DT * 0.2 * (0.5 - 0.1 * D0), rtol=1e-14)
    assert flags(c, "sigma") == (True, False, True, False)


def test_fixed_sigma_adds_to_the_switching_one(design2):
    c = controller(design2, {"sigma": 0.3, "sigma_switch": {"sigma0": 0.4, "kappa_radius": 0.25}})
    k0 = c.kappa_hat.copy()
    c.update(sample([0.0, 0.5]), DT)
    sig = 0.3 + 0.4 * (np.linalg.norm(k0) / 0.25 - 1.0)        # |kappa| = 0.374: between M and 2M
    np.testing.assert_allclose(c.kappa_hat, k0 - DT * 0.5 * (np.array(OMEGA) * 0.5 + sig * k0),
                               rtol=1e-13)
    assert flags(c, "sigma") == (False, True, False, False)


# ----------------------------------------------------------------------------- (b) the paper's laws
@pytest.mark.parametrize("Gamma_kappa", [0.5, [[1.0, 0.2, 0.0], [0.2, 0.7, 0.1], [0.0, 0.1, 0.4]]])
def test_every_option_off_is_the_euler_step_of_28_exactly(design2, Gamma_kappa):
    c = controller(design2, Gamma_kappa=Gamma_kappa)
    assert not c.scenario.controller.robust.active
    rng = np.random.default_rng(7)
    for _ in range(300):
        zs = rng.normal(0.0, 0.3, size=2)
        if rng.random() < 0.1:
            zs[-1] = 0.0                               # z_n = 0 exactly: theta still adapts
        s = sample(zs.tolist(), omega=rng.normal(size=3).tolist(), tau=rng.normal(size=1).tolist(),
                   beta=float(rng.uniform(1.0, 3.0)))
        want = euler_28(c, s, 1e-3)
        c.update(s, 1e-3)
        assert c.estimates() == want                   # bit for bit
        assert c.activity == [False] * len(ACTIVITY_NAMES) or c.projection_active


@pytest.mark.parametrize("name", ["paper_stuck_sign", "paper_normal_sign"])
def test_paper_exact_files_switch_every_option_off(name):
    from pathlib import Path
    sc = load_scenario(Path(__file__).resolve().parents[1] / "config" / f"{name}.yaml")
    assert sc.controller.sign.mode == "sign"
    assert not sc.controller.robust.active


# ----------------------------------------------------------------------------- (c) closed loop
@pytest.fixture(scope="module")
def runs(design2):
    """n = 2 with a wrong theta_hat and a tight boundary layer: z_n is held inside the zone while
    z_1 is not. The same run with the issue-11 gate (every law by |z_n|) and per law."""
    out = {}
    for mode in ("z_n", "per_law"):
        sc = scenario(robust={"dead_zone": 0.01, "dead_zone_on": mode}, Gamma=50.0,
                      theta_hat0=[-2.0])
        out[mode] = (sc, simulate(sc))
    return out


def test_flags_match_the_signals(runs):
    for mode, (sc, res) in runs.items():
        a = res.adaptation
        assert set(a) == set(ACTIVITY_NAMES)
        assert all(v.dtype == bool and v.shape == (res.samples,) for v in a.values())
        zn_in = np.abs(res.z[:, -1]) <= 0.01
        norm_in = np.sqrt(np.sum(res.z ** 2, axis=1)) <= 0.01
        np.testing.assert_array_equal(a["kappa_frozen"], zn_in)
        np.testing.assert_array_equal(a["D_frozen"], zn_in)
        np.testing.assert_array_equal(a["theta_frozen"], zn_in if mode == "z_n" else norm_in)
        np.testing.assert_array_equal(res.projection, a["b_projected"])
        # a frozen theta_hat does not move over the period that follows (estimates[k] are the
        # values used at t_k, the flags of k describe the update to estimates[k + 1])
        k = np.nonzero(a["theta_frozen"][:-1])[0]
        np.testing.assert_array_equal(res.estimates[k + 1, 0], res.estimates[k, 0])


def test_theta_keeps_adapting_while_z1_is_large(runs):
    """theta_hat0 = -2 (theta = 1): z_1 stays near 0.18 while the boundary layer holds |z_n| inside
    the zone. The issue-11 gate (every law by |z_n|) freezes theta_hat for good; per law it keeps
    adapting on z_1 and the error falls."""
    _, old = runs["z_n"]
    _, new = runs["per_law"]
    late = old.t >= 1.0
    assert np.min(np.abs(old.z[late, 0])) > 0.1
    assert old.adaptation["theta_frozen"][late].all()
    np.testing.assert_array_equal(old.estimates[late, 0], old.estimates[-1, 0])
    assert not new.adaptation["theta_frozen"].any()
    assert new.estimates[-1, 0] - new.estimates[0, 0] > 1.0
    rms = lambda r: float(np.sqrt(np.mean(r.z[r.t >= 1.5, 0] ** 2)))  # noqa: E731
    assert rms(new) < 0.8 * rms(old)


def test_kappa_adapts_again_after_a_failure():
    """n = 1, zone 0.004: the z_n-driven laws stop once |z_1| stays inside it, and move again
    when the failure at 2 s pushes z_1 out."""
    sc = scenario(BASE1, {"dead_zone": 0.004, "dead_zone_on": "per_law"})
    res = simulate(sc)
    a = res.adaptation
    np.testing.assert_array_equal(a["kappa_frozen"], np.abs(res.z[:, 0]) <= 0.004)
    after = (res.t >= 2.0) & (res.t < 2.5)
    assert (~a["kappa_frozen"][after]).mean() > 0.2
    k = res.estimates[:, 1:4]
    assert np.max(np.abs(k[after][-1] - k[after][0])) > 1e-2


def test_stale_state_freezes_every_law():
    sc = scenario(BASE1, {"dead_zone": 0.004}).replace(communication={
        "hold_for": 0.05, "faults": [{"link": "plant_to_controller", "time": 1.0,
                                      "duration": 0.2, "outage": True}]})
    res = simulate(sc)
    a = res.adaptation
    stale = a["stale"]
    # the sample of 1.0 s is the first lost; 0.999 s is older than stale_after (3 ms) from 1.003 s
    np.testing.assert_array_equal(np.nonzero(stale)[0][[0, -1]], [1003, 1199])
    for law in LAWS:
        assert a[f"{law}_frozen"][stale].all() and not a[f"{law}_projected"][stale].any()
    est = res.estimates[stale]
    np.testing.assert_array_equal(est, np.broadcast_to(est[0], est.shape))


# ----------------------------------------------------------------------------- (d) config checks
def with_(base, path, value):
    d = copy.deepcopy(base)
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[int(k) if k.isdigit() else k]
    node[keys[-1]] = value
    return d


def test_h_n_below_the_bound_at_x0_is_refused():
    # beta(0.5) = ((1.9 + 0.1 sin 0.5)^2 + 4)/2 = 3.8972: bound 2 * 3.8972 + 0.1 = 7.8945
    with pytest.raises(ConfigError, match=r"^controller\.h_n: h_n\(x0\) = 7\.8 is below \(b_max "
                                          r"- b_min\) beta\(x0\) \+ delta\(x0\) = 7\.89448"):
        Scenario.from_dict(with_(BASE1, "controller.h_n", "7.8"))


def test_h_n_below_the_bound_elsewhere_is_a_warning_with_numbers(tmp_path, capsys):
    d = with_(BASE1, "controller.h_n", "7.95")
    sc = Scenario.from_dict(d)                    # allowed: bound 8.1 at sin(x1) = 1
    [w] = sc.warnings
    assert w.startswith("controller.h_n: h_n is below (b_max - b_min) beta(x) + delta(x) at ")
    # x0 = 0.5 and y_r = sin(t) over the 3 s run span [0, 1], widened by 1
    assert "derived state range" in w and "x1 in [-1, 2]" in w
    assert "worst at x1 = 1.571: h_n = 7.95 < 8.1" in w
    p = tmp_path / "low_h.yaml"
    p.write_text(yaml.safe_dump(d))
    assert cli.main(["check", str(p)]) == 0
    assert "hyst-adaptive: warning: controller.h_n: h_n is below" in capsys.readouterr().err


def test_h_n_check_over_a_given_state_range():
    d = with_(BASE1, "controller.h_n", "7.95")
    d["controller"]["state_range"] = [[-1.0, 0.5]]      # sin(x1) <= sin(0.5): h_n holds there
    assert Scenario.from_dict(d).warnings == []
    d["controller"]["state_range"] = [[0.0, 3.0]]
    [w] = Scenario.from_dict(d).warnings
    assert "of controller.state_range (x1 in [0, 3])" in w


def test_h_n_check_says_why_it_cannot_check():
    d = with_(BASE1, "controller.h_n", "8 + 0.38*sin(x1) + sqrt(x1 + 0.5)")
    [w] = Scenario.from_dict(d).warnings
    assert w.startswith("controller.h_n: cannot check h_n >= (b_max - b_min) beta(x) + delta(x) "
                        "at ")
    assert "not a finite real number there" in w


def test_auto_h_n_needs_no_check():
    d = with_(BASE1, "controller.h_n", {"auto": True, "epsilon": 0.01})
    assert Scenario.from_dict(d).warnings == []


def test_true_values_outside_the_known_bounds_are_warnings(capsys, tmp_path):
    d = with_(BASE1, "plant.b", [1.0, 1.7])
    d["controller"]["robust"].update(theta_bounds=[[-1.0, 1.0]],
                                     kappa_bounds=[[0.0, 0.3], [-5.0, 5.0], [-1.0, 1.0]])
    sc = Scenario.from_dict(d)
    assert sc.warnings == [
        "plant.b[1]: the true b_2 = 1.7 is outside [b_2min, b_2max] = [0.5, 1.5] "
        "(controller.b_min/b_max): Assumption 2 is violated, the projection of b_hat may exclude "
        "the true b",
        "plant.theta[0]: the true theta_1 = 2 is outside controller.robust.theta_bounds[0] = "
        "[-1, 1]: the projection keeps theta_hat away from it",
        # kappa_1 = 1/(c (b1 + b2)) = 0.1176 before, 1/c = 0.3161 after the failure (actuator 2
        # stuck at 4.5: kappa_22 = -1.7 * 4.5 / 3.1635 = -2.418)
        "controller.robust.kappa_bounds[0]: [0, 0.3] excludes the ideal kappa[0] = 0.316106 of "
        "eq. (32) from t = 2 s (true b, c, rho and stuck values)",
        "controller.robust.kappa_bounds[2]: [-1, 1] excludes the ideal kappa[2] = -2.41821 of "
        "eq. (32) from t = 2 s (true b, c, rho and stuck values)"]
    p = tmp_path / "b.yaml"
    p.write_text(yaml.safe_dump(d))
    assert cli.main(["simulate", str(p), "--quiet", "--duration", "0.01"]) == 0   # still runs
    err = capsys.readouterr().err
    assert err.count("hyst-adaptive: warning: ") == 4


@pytest.mark.parametrize("name", ["paper_normal", "paper_stuck", "second_order", "third_order",
                                  "fourth_order"])
def test_shipped_scenarios_break_no_assumption(name):
    from pathlib import Path
    assert load_scenario(Path(__file__).resolve().parents[1] / "config"
                         / f"{name}.yaml").warnings == []


RULES = [
    ("controller.robust.dead_zone_on", "zn",
     r"^controller\.robust\.dead_zone_on: must be one of z_n, norm, per_law, got 'zn'"),
    ("controller.robust.dead_zone_weights", [1.0],
     r"^controller\.robust\.dead_zone_weights: must have 2 entries"),
    ("controller.robust.dead_zone_weights", [1.0, -1.0],
     r"^controller\.robust\.dead_zone_weights\[1\]: must be >= 0"),
    ("controller.robust.dead_zone_weights", [1.0, 0.0],
     r"^controller\.robust\.dead_zone_weights\[1\]: the weight of z_n must be > 0"),
    ("controller.robust.theta_bounds", [[1.0, 0.0]],
     r"^controller\.robust\.theta_bounds\[0\]: lower bound 1 must be below the upper bound 0"),
    ("controller.robust.theta_bounds", [[0.0, 1.0], [0.0, 1.0]],
     r"^controller\.robust\.theta_bounds: must list 1 intervals \[lo, hi\]"),
    ("controller.robust.theta_bounds", [[0.0, float("nan")]],
     r"^controller\.robust\.theta_bounds\[0\]\[1\]: nan is not finite"),
    ("controller.robust.kappa_bounds", [[0.0, 1.0]] * 2,
     r"^controller\.robust\.kappa_bounds: must list 3 intervals"),
    ("controller.robust.D_max", 0.0, r"^controller\.robust\.D_max: must be > 0"),
    ("controller.robust.sigma_switch", {"kappa_radius": 1.0},
     r"^controller\.robust\.sigma_switch: missing required field\(s\) sigma0"),
    ("controller.robust.sigma_switch", {"sigma0": 0.1},
     r"^controller\.robust\.sigma_switch: give at least one of theta_radius, kappa_radius"),
    ("controller.robust.sigma_switch", {"sigma0": 0.1, "kapa_radius": 1.0},
     r"^controller\.robust\.sigma_switch: unknown field\(s\) kapa_radius"),
    ("controller.robust.sigma_switch", {"sigma0": 0.1, "D_radius": -1.0},
     r"^controller\.robust\.sigma_switch\.D_radius: must be > 0"),
    ("controller.robust.sigma_switch", {"sigma0": 0.0, "D_radius": 1.0},
     r"^controller\.robust\.sigma_switch\.sigma0: must be > 0"),
    ("controller.robust.dead_zon", 0.1, r"^controller\.robust: unknown field\(s\) dead_zon"),
    ("controller.state_range", [[-1.0, 1.0]],
     r"^controller\.state_range: must list 2 intervals"),
    ("controller.theta_hat0", [5.0],
     r"^controller\.theta_hat0\[0\]: 5 is outside the projection interval \[-3, 3\] of "
     r"controller\.robust\.theta_bounds\[0\]"),
    ("controller.kappa_hat0", [0.0, 0.0, 9.0],
     r"^controller\.kappa_hat0\[2\]: 9 is outside the projection interval \[-4, 4\]"),
    ("controller.D_hat0", 20.0, r"^controller\.D_hat0: 20 is above controller\.robust\.D_max = 8"),
    ("controller.Gamma_kappa", [[1.0, 0.1, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 1.0]],
     r"^controller\.robust\.kappa_bounds: box projection needs a diagonal controller\.Gamma_kappa"),
]
BOUNDED = {"theta_bounds": [[-3.0, 3.0]], "kappa_bounds": [[0.0, 2.0], [-4.0, 4.0], [-4.0, 4.0]],
           "D_max": 8.0}


@pytest.mark.parametrize("path, value, message", RULES,
                         ids=[f"{p}={v!r}"[:60] for p, v, _ in RULES])
def test_robust_fields_are_validated(path, value, message):
    base = copy.deepcopy(BASE2)
    if path.split(".")[1] != "robust" or path.endswith("dead_zon"):
        base["controller"]["robust"].update(BOUNDED)
    with pytest.raises(ConfigError, match=message):
        Scenario.from_dict(with_(base, path, value))


def test_new_fields_round_trip():
    d = copy.deepcopy(BASE2)
    d["controller"]["robust"].update(
        BOUNDED, dead_zone=0.004, dead_zone_on="norm", dead_zone_weights=[2.0, 1.0], sigma=0.01,
        kappa_max=5.0, sigma_switch={"sigma0": 0.1, "kappa_radius": 1.5})
    d["controller"]["state_range"] = [[-1.0, 1.0], [-2.0, 2.0]]
    sc = Scenario.from_dict(d)
    out = sc.to_dict()
    assert out["controller"]["robust"]["sigma_switch"] == {
        "sigma0": 0.1, "theta_radius": None, "kappa_radius": 1.5, "D_radius": None}
    assert out["controller"]["state_range"] == [[-1.0, 1.0], [-2.0, 2.0]]
    assert Scenario.from_dict(out).to_dict() == out
    assert Scenario.from_dict(json.loads(json.dumps(out))).to_dict() == out


def test_defaults():
    rb = RobustConfig()
    assert (rb.dead_zone, rb.dead_zone_on) == (0.004, "norm") and rb.active
    assert rb.theta_bounds is rb.kappa_bounds is rb.D_max is rb.sigma_switch is None
    d = copy.deepcopy(BASE2)
    del d["controller"]["sign"], d["controller"]["robust"]
    sc = Scenario.from_dict(d)
    assert sc.controller.sign.to_dict() == {"mode": "tanh", "epsilon": 0.02}
    assert sc.controller.robust.to_dict()["dead_zone"] == 0.004
    assert not RobustConfig(**OFF).active
    assert math.isclose(sc.controller.robust.dead_zone, 0.2 * sc.controller.sign.epsilon)


# ----------------------------------------------------------------------------- the law's helpers
@pytest.mark.parametrize("mode", ["tanh", "sat"])
def test_set_epsilon_changes_only_the_boundary_layer(design2, mode):
    """set_epsilon(e): the law (23) then uses s(z_n) with the new width e and the same
    realisation; z, the smooth part and the bracket D_hat + b_hat beta + h_n are unchanged."""
    c = controller(design2, sign={"mode": mode, "epsilon": 0.02})
    x, r = [0.31, 0.05], [0.0, 0.5, 0.0]
    a = c.compute(x, r)
    zn = a.z[-1]
    bracket = c.D_hat + c.b_hat * a.beta + a.h_n
    s = (lambda v: math.tanh(v)) if mode == "tanh" else (lambda v: max(-1.0, min(1.0, v)))
    alpha_s = a.alpha + s(zn / 0.02) * bracket
    assert abs(zn / 0.02) > 1 and abs(zn / 0.5) < 1           # sat clips at 0.02, not at 0.5
    c.set_epsilon(0.5)
    b = c.compute(x, r)
    assert b.z == a.z and (b.beta, b.h_n) == (a.beta, a.h_n)
    np.testing.assert_allclose(b.alpha, alpha_s - s(zn / 0.5) * bracket, rtol=1e-13, atol=1e-13)
    assert c.scenario.controller.sign.epsilon == 0.02          # the configuration is not changed


def test_tracking_errors_are_the_z_of_the_law(design2):
    """tracking_errors(x, r) = z_1..z_n of eq. (7) with the current theta_hat: z_1 = x_1 - y_r
    and z_2 = x_2 - alpha_1 - y_r' with alpha_1 = -K_1 z_1 - theta_hat phi_1(x_1) (n = 2)."""
    c = controller(design2)
    x, r = [0.31, -0.4], [0.2, 0.5, -0.1]
    z = c.tracking_errors(x, r)
    z1 = 0.31 - 0.2
    alpha1 = -2.0 * z1 - 0.4 * 0.2 * math.sin(0.31)
    np.testing.assert_allclose(z, [z1, -0.4 - alpha1 - 0.5], rtol=1e-13, atol=1e-15)
    assert z == c.compute(x, r).z and isinstance(z, list)


def test_hold_freezes_every_law_and_flags_stale(design2):
    c = controller(design2)
    c.update(sample([0.5, 0.5], beta=1e4), DT)               # b_hat leaves [b_lo, b_hi]: projected
    assert c.projection_active
    before = c.estimates()
    c.hold()
    assert c.estimates() == before and c.projection_active is False
    assert c.frozen == [True] * 4 and c.projected == [False] * 4 and c.leaking == [False] * 4
    assert c.stale is True and len(c.activity) == len(ACTIVITY_NAMES)


def test_D_max_flags_only_a_clipped_step(design2):
    """D_max = 8: a D_hat step that stays inside [0, D_max] (here 0.05 -> 0.051, below 1) is not
    a projection; one that leaves it is clipped onto D_max and flagged."""
    c = controller(design2, {"D_max": 8.0})
    c.update(sample([0.0, 0.5]), DT)
    np.testing.assert_allclose(c.D_hat, 0.05 + DT * 0.2 * 0.5, rtol=1e-14)
    assert flags(c, "projected")[2] is False
    c.D_hat = 7.9999
    c.update(sample([0.0, 0.5]), DT)
    assert c.D_hat == 8.0 and flags(c, "projected")[2] is True
