"""Scenario configuration: loading, the resolved round trip, and every validation rule.

Each rule is exercised by a mutation of a valid scenario and must raise ConfigError whose message
starts with (or contains) the dotted path of the offending field.
"""
import copy
import json
import math
from pathlib import Path

import pytest
import yaml

from hyst_adaptive.cli import app as cli
from hyst_adaptive.core.config import (ConfigError, ControllerConfig, RobustConfig, Scenario,
                                       SignConfig, load_scenario)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper_stuck.yaml"
NAN, INF = float("nan"), float("inf")
DELETE = object()

ACT = {"alpha": 1.0, "c": 3.1635, "B1": 0.345, "uc0": 0.0, "v0": 0.0}

# Self-contained copies of the paper's Section IV scenario (n = 1, p = 1, m = 2) and of a
# second-order plant (n = 2, p = 2, m = 2), so that the validation tests do not depend on the
# shipped files' tuning.
BASE1 = {
    "name": "t1",
    "plant": {"n": 1, "phi": [["(1 - exp(-x1)) / (1 + exp(-x1))"]],
              "beta": ["1.9 + 0.1*sin(x1)", "2"], "delta": "0.1", "theta": [2.0],
              "b": [1.0, 1.0], "eta": "0.1*sin(t)", "x0": [0.5]},
    "actuators": [dict(ACT), dict(ACT)],
    "controller": {"K": [1.0], "Gamma": 0.1, "Gamma_kappa": 1.0, "Gamma_b": 0.1, "eta_d": 0.1,
                   "b_min": [0.5, 0.5], "b_max": [1.5, 1.5], "h_n": "8 + 0.38*sin(x1)",
                   "theta_hat0": [0.0], "kappa_hat0": [0.0, 0.0, 0.0], "D_hat0": 0.0,
                   "b_hat0": 0.6, "sign": {"mode": "tanh", "epsilon": 0.02},
                   "robust": {"dead_zone": 0.0, "sigma": 0.0, "kappa_max": None}},
    "reference": "sin(t)",
    "faults": [{"actuator": 2, "time": 2.0, "stuck": 4.5}],
    "simulation": {"dt": 0.001, "duration": 20.0},
}
BASE2 = {
    "name": "t2",
    "plant": {"n": 2, "phi": [["sin(x1)", "0"], ["-x1", "x2*(1 + x1^2)"]],
              "beta": ["2 + cos(x1)", "1.5"], "theta": [1.0, -0.5], "b": [1.0, 0.8],
              "x0": [0.5, 0.0]},
    "actuators": [dict(ACT), dict(ACT)],
    "controller": {"K": [1.0, 2.0], "Gamma": [[1.0, 0.0], [0.0, 0.5]],
                   "b_min": [0.5, 0.5], "b_max": [1.5, 1.5]},
    "reference": "0.5*sin(t)",
    "faults": [{"actuator": 1, "time": 1.0, "rho": 0.5}],
    "simulation": {"dt": 0.001, "duration": 2.0},
}


def mutate(base, path, value):
    """A deep copy of ``base`` with ``path`` (dots; integers index lists) set or deleted."""
    d = copy.deepcopy(base)
    keys = [int(k) if k.isdigit() else k for k in path.split(".")]
    node = d
    for k in keys[:-1]:
        node = node[k]
    if value is DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return d


def test_bases_are_valid():
    for base in (BASE1, BASE2):
        sc = Scenario.from_dict(copy.deepcopy(base))
        assert (sc.n, sc.m) == (base["plant"]["n"], 2)


# ----------------------------------------------------------------------------- loading
def test_load_paper_stuck():
    sc = load_scenario(PAPER)
    assert (sc.n, sc.p, sc.m) == (1, 1, 2)
    assert sc.plant.theta == (2.0,) and sc.plant.b == (1.0, 1.0)
    assert sc.controller.b_bounds == (0.25, 2.25)     # min b_imin^2, max b_imax^2
    assert len(sc.faults) == 1
    f = sc.faults[0]
    assert (f.actuator, f.time, f.total, f.u_stuck) == (2, 2.0, True, 4.5)
    assert [(a.alpha, a.c, a.B1) for a in sc.actuators] == [(1.0, 3.1635, 0.345)] * 2


@pytest.mark.parametrize("base", [BASE1, BASE2], ids=["n1", "n2"])
def test_round_trip_to_dict_from_dict(base):
    sc = Scenario.from_dict(copy.deepcopy(base))
    d = sc.to_dict()
    again = Scenario.from_dict(d)
    assert again.to_dict() == d
    # through JSON too (that is how recordings store it)
    assert Scenario.from_dict(json.loads(json.dumps(d))).to_dict() == d
    # the resolved form has every default filled in
    assert set(d["controller"]) >= {"K", "Gamma", "Gamma_kappa", "Gamma_b", "eta_d", "b_min",
                                    "b_max", "h_n", "theta_hat0", "kappa_hat0", "D_hat0",
                                    "b_hat0", "sign", "robust"}
    assert set(d["simulation"]) == {"dt", "duration", "integrator", "substeps"}
    # and describes the same plant
    assert again.plant.phi_expr == sc.plant.phi_expr
    assert again.plant.beta_expr == sc.plant.beta_expr
    assert again.controller.h_n_expr == sc.controller.h_n_expr


def test_round_trip_of_the_shipped_file():
    sc = load_scenario(PAPER)
    assert Scenario.from_dict(sc.to_dict()).to_dict() == sc.to_dict()


def test_defaults_resolved():
    sc = Scenario.from_dict(copy.deepcopy(BASE2))
    c = sc.controller
    assert c.theta_hat0 == (0.0, 0.0)
    assert c.kappa_hat0 == (0.0, 0.0, 0.0)
    assert c.b_hat0 == 0.25                      # defaults to b_min
    assert c.Gamma_kappa == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    assert c.h_n == {"auto": True, "epsilon": 0.01}
    assert sc.actuators[0].v0 == 0.0


def test_replace_changes_simulation_and_revalidates():
    sc = Scenario.from_dict(copy.deepcopy(BASE1))
    sc2 = sc.replace(dt=1e-4, duration=3.0)
    assert (sc2.simulation.dt, sc2.simulation.duration, sc2.simulation.steps) == (1e-4, 3.0, 30000)
    assert sc.simulation.dt == 0.001             # the original is unchanged
    with pytest.raises(ConfigError, match=r"^simulation\.dt: dt = 0\.5 is longer"):
        sc.replace(dt=0.5, duration=0.1)


def test_fault_after_the_end_is_allowed():
    # Since a8eb65c a scheduled fault after the end of the run is accepted (it simply never takes
    # effect), so that one schedule can serve runs of several durations.
    sc = Scenario.from_dict(mutate(BASE1, "faults.0", {"actuator": 2, "time": 25.0, "stuck": 1.0}))
    assert sc.faults[0].time == 25.0 > sc.simulation.duration


def test_auto_h_n_is_eq_22():
    sc = Scenario.from_dict(mutate(BASE1, "controller.h_n", {"auto": True, "epsilon": 0.04}))
    import sympy as sp
    x1 = sp.Symbol("x1", real=True)
    beta = ((1.9 + 0.1 * sp.sin(x1)) ** 2 + 4) / 2
    want = sp.sqrt(((2.25 - 0.25) * beta + 0.1) ** 2 + 0.04)
    for xv in (-2.0, 0.0, 0.7, 3.0):
        assert math.isclose(float(sc.controller.h_n_expr.subs(x1, xv)), float(want.subs(x1, xv)),
                            rel_tol=1e-12)


# ----------------------------------------------------------------------------- validation rules
# (base, path, value, message regex); the regex must name the field.
RULES = [
    # plant order and actuator count
    (BASE1, "plant.n", 0, r"^plant\.n: plant order must be an integer >= 1"),
    (BASE1, "plant.n", 10 ** 9, r"^plant\.n: plant order 1000000000 is above the supported maximum"),
    (BASE1, "plant.n", -1, r"^plant\.n: "),
    (BASE1, "plant.n", 1.0, r"^plant\.n: "),
    (BASE1, "plant.n", True, r"^plant\.n: "),
    (BASE1, "plant.beta", [], r"^plant\.beta: must list one function beta_i\(x\) per actuator \(m >= 1\)"),
    (BASE1, "actuators", [], r"^actuators: must be a non-empty list \(m >= 1\)"),
    (BASE1, "actuators", [dict(ACT)] * 3, r"^actuators: 3 actuators listed, .* m = 2"),
    # strict-feedback structure and symbols
    (BASE2, "plant.phi.0.0", "sin(x2)", r"^plant\.phi\[0\]\[0\]: phi_1 depends on x2, .*strict-feedback"),
    (BASE2, "plant.phi.0.1", "x1*x2", r"^plant\.phi\[0\]\[1\]: phi_1 depends on x2"),
    (BASE2, "plant.phi.1.0", "x3", r"^plant\.phi\[1\]\[0\]: unknown symbol 'x3'"),
    (BASE1, "plant.beta.0", "1 + y", r"^plant\.beta\[0\]: unknown symbol 'y'"),
    (BASE1, "plant.phi.0.0", "sin(t)", r"^plant\.phi\[0\]\[0\]: unknown symbol 't'"),
    (BASE1, "plant.eta", "0.1*sin(w)", r"^plant\.eta: unknown symbol 'w'"),
    (BASE1, "plant.disturbance", "x1", r"^plant\.disturbance: unknown symbol 'x1'"),
    (BASE1, "reference", "sin(x1)", r"^reference: unknown symbol 'x1'"),
    (BASE1, "controller.h_n", "8 + z", r"^controller\.h_n: unknown symbol 'z'"),
    (BASE1, "plant.beta.1", "abs(x1) + 1", r"^plant\.beta\[1\]: abs\(\) is not smooth"),
    (BASE1, "plant.phi.0.0", "sign(x1)", r"^plant\.phi\[0\]\[0\]: sign\(\) is not smooth"),
    (BASE1, "reference", "abs(sin(t))", r"^reference: abs\(\) is not smooth"),
    (BASE1, "plant.beta.0", "__import__('os')", r"^plant\.beta\[0\]: function '__import__' is not allowed"),
    # hysteresis parameters (eq. 2)
    (BASE1, "actuators.0.c", 0.0, r"^actuators\[0\]\.c: must be > 0"),
    (BASE1, "actuators.1.c", -1.0, r"^actuators\[1\]\.c: must be > 0"),
    (BASE1, "actuators.0.c", 0.345, r"^actuators\[0\]\.c: c = 0\.345 must be greater than B1 = 0\.345"),
    (BASE1, "actuators.1.c", 0.2, r"^actuators\[1\]\.c: c = 0\.2 must be greater than B1"),
    (BASE1, "actuators.0.alpha", 0.0, r"^actuators\[0\]\.alpha: must be > 0"),
    # bounds of b_i (Assumption 2)
    (BASE1, "controller.b_min.0", 0.0, r"^controller\.b_min\[0\]: b_1min = 0 must be > 0"),
    (BASE1, "controller.b_min.1", -0.5, r"^controller\.b_min\[1\]: b_2min = -0\.5 must be > 0"),
    (BASE1, "controller.b_min.1", 2.0, r"^controller\.b_min\[1\]: b_2min = 2 exceeds b_2max = 1\.5"),
    # failures (eq. 4, Remark 2, Assumption 1)
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0, "rho": 1.5}, r"^faults\[0\]: .*rho = 1\.5 is outside \[0, 1\]"),
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0, "rho": -0.1}, r"^faults\[0\]: .*rho = -0\.1 is outside \[0, 1\]"),
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0, "rho": 1.0}, r"^faults\[0\]: .*rho = 1 is the normal actuator"),
    (BASE1, "faults", [{"actuator": 1, "time": 1.0, "rho": 0.5}, {"actuator": 1, "time": 3.0, "stuck": 1.0}],
     r"^faults\[1\]: actuator 1 already fails in faults\[0\].*only once"),
    (BASE1, "faults", [{"actuator": 1, "time": 1.0, "stuck": 0.0}, {"actuator": 2, "time": 3.0, "stuck": 1.0}],
     r"^faults: 2 of 2 actuators fail totally; at most m - 1 = 1 may \(Assumption 1"),
    (BASE1, "faults.0", {"actuator": 3, "time": 1.0, "stuck": 1.0}, r"^faults\[0\]: actuator 3 does not exist"),
    (BASE1, "faults.0", {"actuator": 0, "time": 1.0, "stuck": 1.0}, r"^faults\[0\]: .*actuator must be an integer index starting at 1"),
    (BASE1, "faults.0", {"actuator": 2, "time": -1.0, "stuck": 1.0}, r"^faults\[0\]\.time: must be >= 0"),
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0, "stuck": 4.5, "rho": 0.5}, r"^faults\[0\]: give exactly one of 'stuck' .* or 'rho'"),
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0}, r"^faults\[0\]: give exactly one of"),
    (BASE1, "faults.0", {"actuator": 2, "stuck": 4.5}, r"^faults\[0\]: missing required field\(s\) time"),
    (BASE1, "faults.0", {"actuator": 2, "time": 2.0, "stuk": 4.5}, r"^faults\[0\]: unknown field\(s\) stuk"),
    (BASE1, "faults.0", {"actuator": "2", "time": 2.0, "stuck": 4.5}, r"^faults\[0\]\.actuator: must be an integer"),
    (BASE1, "faults", {"actuator": 2}, r"^faults: must be a list"),
    # NaN / inf in numbers
    (BASE1, "plant.theta", [NAN], r"^plant\.theta\[0\]: nan is not finite"),
    (BASE1, "plant.theta", [INF], r"^plant\.theta\[0\]: inf is not finite"),
    (BASE1, "plant.b.1", NAN, r"^plant\.b\[1\]: nan is not finite"),
    (BASE1, "plant.x0", [-INF], r"^plant\.x0\[0\]: -inf is not finite"),
    (BASE1, "controller.K", [NAN], r"^controller\.K\[0\]: nan is not finite"),
    (BASE1, "controller.Gamma", INF, r"^controller\.Gamma: inf is not finite"),
    (BASE1, "controller.Gamma_b", NAN, r"^controller\.Gamma_b: nan is not finite"),
    (BASE1, "controller.eta_d", NAN, r"^controller\.eta_d: nan is not finite"),
    (BASE1, "controller.kappa_hat0.2", NAN, r"^controller\.kappa_hat0\[2\]: nan is not finite"),
    (BASE1, "controller.D_hat0", INF, r"^controller\.D_hat0: inf is not finite"),
    (BASE1, "controller.b_hat0", NAN, r"^controller\.b_hat0: nan is not finite"),
    (BASE1, "controller.b_max.0", INF, r"^controller\.b_max\[0\]: inf is not finite"),
    (BASE1, "simulation.dt", NAN, r"^simulation\.dt: nan is not finite"),
    (BASE1, "simulation.duration", INF, r"^simulation\.duration: inf is not finite"),
    (BASE1, "actuators.0.B1", NAN, r"^actuators\[0\]\.B1: nan is not finite"),
    (BASE1, "actuators.1.v0", INF, r"^actuators\[1\]\.v0: inf is not finite"),
    (BASE1, "faults.0.stuck", NAN, r"^faults\[0\]\.stuck: nan is not finite"),
    (BASE1, "faults.0.time", NAN, r"^faults\[0\]\.time: nan is not finite"),
    (BASE1, "plant.delta", NAN, r"^plant\.delta: value nan is not finite"),
    (BASE1, "plant.beta.1", "1e999", r"^plant\.beta\[1\]: constant inf is not finite"),
    # numbers of the wrong type
    (BASE1, "plant.theta", ["2"], r"^plant\.theta\[0\]: must be a number"),
    (BASE1, "controller.K", "1", r"^controller\.K: must be a list of numbers"),
    (BASE1, "controller.eta_d", True, r"^controller\.eta_d: must be a number"),
    # vector lengths
    (BASE2, "plant.theta", [1.0], r"^plant\.phi\[0\]: phi_1 must have p = 1 entries \(the length of plant\.theta\), got 2"),
    (BASE1, "plant.theta", [2.0, 1.0], r"^plant\.phi\[0\]: phi_1 must have p = 2 entries"),
    (BASE1, "plant.theta", [], r"^plant\.theta: needs at least one unknown parameter"),
    (BASE2, "plant.phi", [["sin(x1)", "0"]], r"^plant\.phi: must list n = 2 rows"),
    (BASE1, "plant.b", [1.0], r"^plant\.b: must have 2 entries, got 1"),
    (BASE1, "plant.b", [1.0, 1.0, 1.0], r"^plant\.b: must have 2 entries, got 3"),
    (BASE1, "controller.K", [1.0, 1.0], r"^controller\.K: must have 1 entries, got 2"),
    (BASE2, "controller.K", [1.0], r"^controller\.K: must have 2 entries, got 1"),
    (BASE1, "controller.K", [0.0], r"^controller\.K\[0\]: must be > 0"),
    (BASE1, "controller.kappa_hat0", [0.0, 0.0], r"^controller\.kappa_hat0: must have 3 entries, got 2"),
    (BASE1, "controller.theta_hat0", [0.0, 0.0], r"^controller\.theta_hat0: must have 1 entries"),
    (BASE1, "controller.b_min", [0.5], r"^controller\.b_min: must have 2 entries"),
    (BASE1, "controller.b_max", [1.5, 1.5, 1.5], r"^controller\.b_max: must have 2 entries"),
    (BASE1, "plant.x0", [0.5, 0.0], r"^plant\.x0: must have 1 entries, got 2"),
    (BASE2, "plant.x0", [0.5], r"^plant\.x0: must have 2 entries, got 1"),
    (BASE2, "controller.Gamma", [[1.0, 0.0]], r"^controller\.Gamma: must be a positive number or a 2x2 matrix"),
    (BASE1, "controller.Gamma_kappa", [[1.0, 0.0], [0.0, 1.0]], r"^controller\.Gamma_kappa: must be a positive number or a 3x3 matrix"),
    # simulation timing
    (BASE1, "simulation.dt", -0.001, r"^simulation\.dt: must be > 0"),
    (BASE1, "simulation.dt", 0.0, r"^simulation\.dt: must be > 0"),
    (BASE1, "simulation.duration", -5.0, r"^simulation\.duration: must be > 0"),
    (BASE1, "simulation.dt", 30.0, r"^simulation\.dt: dt = 30 is longer than the duration 20"),
    (BASE1, "simulation.integrator", "euler", r"^simulation\.integrator: only 'rk4'"),
    (BASE1, "simulation.duration", 20.0005, r"^simulation\.duration: 20\.0005 s is not a whole number of steps"),
    (BASE1, "plant.delta", "-0.1", r"^plant\.delta: delta\(x0\) = -0\.1; delta\(x\) bounds \|eta\| and must be >= 0"),
    (BASE1, "plant.beta", ["sqrt(x1 - 1)", "2"], r"^plant\.beta\[0\]: beta_1\(x0\) = .* is not a finite real number"),
    (BASE1, "simulation.substeps", 0, r"^simulation\.substeps: must be an integer >= 1"),
    # unknown fields (typos) at every level
    (BASE1, "simluation", {"dt": 0.001}, r"^scenario: unknown field\(s\) simluation"),
    (BASE1, "plant.thet", [1.0], r"^plant: unknown field\(s\) thet"),
    (BASE1, "controller.Gama", 1.0, r"^controller: unknown field\(s\) Gama"),
    (BASE1, "actuators.1.alpah", 1.0, r"^actuators\[1\]: unknown field\(s\) alpah"),
    (BASE1, "simulation.dtt", 0.01, r"^simulation: unknown field\(s\) dtt"),
    (BASE1, "controller.sign", {"mode": "tanh", "epsilno": 0.1}, r"^controller\.sign: unknown field\(s\) epsilno"),
    (BASE1, "controller.robust", {"dead_zon": 0.1}, r"^controller\.robust: unknown field\(s\) dead_zon"),
    (BASE1, "controller.h_n", {"auto": True, "eps": 0.1}, r"^controller\.h_n: unknown field\(s\) eps"),
    # missing required fields
    (BASE1, "plant.theta", DELETE, r"^plant: missing required field\(s\) theta"),
    (BASE1, "controller.K", DELETE, r"^controller: missing required field\(s\) K"),
    (BASE1, "actuators.0.c", DELETE, r"^actuators\[0\]: missing required field\(s\) c"),
    (BASE1, "plant", DELETE, r"^scenario: missing required field\(s\) plant"),
    # b_hat0 inside the projection interval [min b_imin^2, max b_imax^2] = [0.25, 2.25]
    (BASE1, "controller.b_hat0", 0.2, r"^controller\.b_hat0: 0\.2 is outside the projection interval \[b_min, b_max\] = \[0\.25, 2\.25\]"),
    (BASE1, "controller.b_hat0", 2.3, r"^controller\.b_hat0: 2\.3 is outside"),
    # gain matrices symmetric positive definite
    (BASE2, "controller.Gamma", [[1.0, 2.0], [2.0, 1.0]], r"^controller\.Gamma: matrix must be positive definite"),
    (BASE2, "controller.Gamma", [[1.0, 0.0], [0.0, 0.0]], r"^controller\.Gamma: matrix must be positive definite"),
    (BASE2, "controller.Gamma", [[1.0, 0.5], [0.0, 1.0]], r"^controller\.Gamma: matrix must be symmetric"),
    (BASE1, "controller.Gamma", 0.0, r"^controller\.Gamma: must be > 0"),
    (BASE1, "controller.Gamma", -0.1, r"^controller\.Gamma: must be > 0"),
    (BASE1, "controller.Gamma_kappa", [[1, 0, 0], [0, -1, 0], [0, 0, 1]], r"^controller\.Gamma_kappa: matrix must be positive definite"),
    (BASE1, "controller.Gamma_b", 0.0, r"^controller\.Gamma_b: must be > 0"),
    (BASE1, "controller.eta_d", -1.0, r"^controller\.eta_d: must be > 0"),
    (BASE1, "controller.D_hat0", -1.0, r"^controller\.D_hat0: must be >= 0"),
    # beta_i(x0) != 0 (Assumption 2)
    (BASE1, "plant.beta.0", "x1 - 0.5", r"^plant\.beta\[0\]: beta_1\(x0\) = 0; .*nonzero \(Assumption 2\)"),
    (BASE2, "plant.beta.1", "x2", r"^plant\.beta\[1\]: beta_2\(x0\) = 0"),
    (BASE1, "plant.beta.1", "0", r"^plant\.beta\[1\]: beta_2\(x0\) = 0"),
    # h_n and the sign realisation
    (BASE1, "controller.h_n", "sin(x1) - 1", r"^controller\.h_n: h_n\(x0\) = .* must be > 0"),
    (BASE1, "controller.h_n", "sqrt(x1 - 1)", r"^controller\.h_n: h_n\(x0\) .* must be > 0"),
    (BASE1, "controller.h_n", "1/(x1 - 0.5)", r"^controller\.h_n: h_n\(x0\) .* must be > 0"),
    (BASE1, "controller.h_n", {"auto": True, "epsilon": 0.0}, r"^controller\.h_n\.epsilon: must be > 0"),
    (BASE1, "controller.h_n", {"auto": False}, r"^controller\.h_n: give an expression"),
    (BASE1, "controller.sign", {"mode": "sgn"}, r"^controller\.sign\.mode: must be one of sign, tanh, sat"),
    (BASE1, "controller.sign", {"mode": "tanh", "epsilon": 0.0}, r"^controller\.sign\.epsilon: must be > 0"),
    (BASE1, "controller.robust", {"dead_zone": -0.1}, r"^controller\.robust\.dead_zone: must be >= 0"),
    (BASE1, "controller.robust", {"kappa_max": 0.0}, r"^controller\.robust\.kappa_max: must be > 0"),
]


def _rule_id(rule):
    base, path, value, _ = rule
    tag = "n1" if base is BASE1 else "n2"
    v = "DELETE" if value is DELETE else repr(value)
    return f"{tag}:{path}={v[:40]}"


@pytest.mark.parametrize("base, path, value, message", RULES, ids=[_rule_id(r) for r in RULES])
def test_validation_rule(base, path, value, message):
    data = mutate(base, path, value)
    with pytest.raises(ConfigError, match=message):
        Scenario.from_dict(data)


def test_config_error_is_a_value_error():
    with pytest.raises(ValueError):
        Scenario.from_dict(mutate(BASE1, "plant.n", 0))


@pytest.mark.parametrize("faults", [
    [],                                                                       # no failure
    [{"actuator": 2, "time": 2.0, "stuck": 4.5}],                             # m - 1 total
    [{"actuator": 1, "time": 1.0, "rho": 0.3}, {"actuator": 2, "time": 1.0, "rho": 0.0001}],
    [{"actuator": 1, "time": 0.0, "rho": 0.5}, {"actuator": 2, "time": 20.0, "stuck": -1.0}],
    [{"actuator": 1, "time": 1.0, "stuck": 0.0}, {"actuator": 2, "time": 5.0, "rho": 0.2}],
])
def test_valid_fault_schedules_accepted(faults):
    sc = Scenario.from_dict(mutate(BASE1, "faults", faults))
    assert len(sc.faults) == len(faults)
    assert sum(f.total for f in sc.faults) <= sc.m - 1


# ----------------------------------------------------------------------------- files and CLI
def test_load_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"cannot read scenario .*nope\.yaml"):
        load_scenario(tmp_path / "nope.yaml")


@pytest.mark.parametrize("text, message", [
    ("plant: [1, 2\n", r"not valid YAML"),
    ("a: b: c\n", r"not valid YAML"),
    ("- 1\n- 2\n", r"a scenario must be a YAML mapping"),
    ("", r"a scenario must be a YAML mapping"),
])
def test_load_invalid_yaml(tmp_path, text, message):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_scenario(p)


def test_yaml_nan_is_rejected(tmp_path):
    d = copy.deepcopy(BASE1)
    text = yaml.safe_dump(d).replace("- 2.0\n", "- .nan\n", 1)   # theta: [2.0] -> [.nan]
    assert ".nan" in text
    p = tmp_path / "nan.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"^plant\.theta\[0\]: nan is not finite"):
        load_scenario(p)


@pytest.mark.parametrize("path, value, field", [
    ("plant.theta", [NAN], r"plant\.theta\[0\]"),
    ("controller.b_hat0", 5.0, r"controller\.b_hat0"),
    ("simluation", {}, r"scenario: unknown field\(s\) simluation"),
    ("faults", [{"actuator": 1, "time": 1.0, "stuck": 0.0}, {"actuator": 2, "time": 3.0, "stuck": 1.0}],
     r"faults: 2 of 2 actuators fail totally"),
])
@pytest.mark.parametrize("command", ["check", "simulate"])
def test_cli_config_error_exit_code_2(tmp_path, capsys, path, value, field, command):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(mutate(BASE1, path, value)))
    rc = cli.main([command, str(p)] + (["--quiet"] if command == "simulate" else []))
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("hyst-adaptive: error: ")
    assert "Traceback" not in err
    import re
    assert re.search(field, err), err


def test_cli_missing_file_exit_code_2(tmp_path, capsys):
    rc = cli.main(["check", str(tmp_path / "missing.yaml")])
    err = capsys.readouterr().err
    assert rc == 2 and "hyst-adaptive: error: cannot read scenario" in err


def test_cli_check_prints_the_resolved_scenario(tmp_path, capsys):
    p = tmp_path / "ok.yaml"
    p.write_text(yaml.safe_dump(copy.deepcopy(BASE2)))
    assert cli.main(["check", str(p)]) == 0
    out = capsys.readouterr().out
    resolved = yaml.safe_load(out)
    assert Scenario.from_dict(resolved).to_dict() == Scenario.from_dict(copy.deepcopy(BASE2)).to_dict()


def _controller_table() -> dict[str, str]:
    """The `controller` section's field table of docs/scenarios.md: field -> default column."""
    text = (ROOT / "docs" / "scenarios.md").read_text()
    section = text.split("### `controller` (Sect. III)", 1)[1].split("\n### ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].startswith("`"):
            for name in cells[0].split(","):
                rows[name.strip().strip("`")] = cells[2]
    return rows


@pytest.mark.parametrize("field, default", [
    ("Gamma", lambda: ControllerConfig.__dataclass_fields__["Gamma"].default),
    ("Gamma_kappa", lambda: ControllerConfig.__dataclass_fields__["Gamma_kappa"].default),
    ("Gamma_b", lambda: ControllerConfig.__dataclass_fields__["Gamma_b"].default),
    ("eta_d", lambda: ControllerConfig.__dataclass_fields__["eta_d"].default),
    ("sign.epsilon", lambda: SignConfig().epsilon),
    ("robust.dead_zone", lambda: RobustConfig().dead_zone),
    ("robust.sigma", lambda: RobustConfig().sigma),
])
def test_documented_controller_defaults_are_the_code_defaults(field, default):
    """docs/scenarios.md once listed epsilon 0.005 and dead zone 0.0025 after the code's defaults
    had moved to 0.02 and 0.004: the reference table is checked against the dataclasses."""
    documented = _controller_table()[field]
    assert float(documented) == float(default()), (field, documented)


def test_documented_dead_zone_test_is_the_code_default():
    assert _controller_table()["robust.dead_zone_on"] == f"`{RobustConfig().dead_zone_on}`"
