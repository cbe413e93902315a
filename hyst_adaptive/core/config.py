"""Scenario configuration: one YAML file per scenario, validated field by field.

Every dataclass validates itself in ``__post_init__`` and raises :class:`ConfigError` (a
``ValueError``) whose message starts with the dotted path of the offending field and states the
rule it breaks. ``Scenario.to_dict()`` gives the resolved configuration (every default filled in),
which ``Scenario.from_dict`` reads back unchanged; recordings store it as MCAP metadata.
"""
from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sympy as sp
import yaml

from hyst_adaptive.core.expressions import T, ExpressionError, parse_expression, state_symbols
from hyst_adaptive.core.failure import Fault, FaultError, check_faults
from hyst_adaptive.core.links import CommConfig, LinkError

__all__ = [
    "ConfigError", "PlantConfig", "ActuatorConfig", "ControllerConfig", "SignConfig",
    "RobustConfig", "DelayConfig", "SimulationConfig", "Scenario", "load_scenario", "yaml_load",
    "paper_checks", "check_h_n", "derived_state_range", "TrackingConfig", "check_keys",
]

SIGN_MODES = ("sign", "tanh", "sat")


#: highest plant order accepted (the design for n = 5 already takes a minute to derive)
MAX_ORDER = 10


class ConfigError(ValueError):
    """A scenario field is missing, malformed or breaks a rule of the paper."""


# ----------------------------------------------------------------------------- field helpers
def _number(value, where: str, *, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
            except ValueError:
                pass
            else:           # a number written as a string: quoted (docs/scenarios.md, "Numbers")
                hint = " (a quoted string: write the number without quotes)"
        raise ConfigError(f"{where}: must be a number, got {value!r}{hint}")
    try:
        value = float(value)
    except OverflowError:             # an int beyond the float range
        raise ConfigError(f"{where}: {value!r} is not finite (too large for a float)") from None
    if not math.isfinite(value):
        raise ConfigError(f"{where}: {value!r} is not finite (NaN/inf are not allowed)")
    if positive and value <= 0:
        raise ConfigError(f"{where}: must be > 0, got {value:g}")
    if nonneg and value < 0:
        raise ConfigError(f"{where}: must be >= 0, got {value:g}")
    return value


def _vector(value, where: str, length: int | None = None, **kw) -> tuple[float, ...]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise ConfigError(f"{where}: must be a list of numbers, got {value!r}")
    if length is not None and len(value) != length:
        raise ConfigError(f"{where}: must have {length} entries, got {len(value)}")
    return tuple(_number(v, f"{where}[{k}]", **kw) for k, v in enumerate(value))


def _gain_matrix(value, where: str, dim: int) -> tuple[tuple[float, ...], ...]:
    """A positive scalar (times identity) or a symmetric positive definite dim x dim matrix."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        g = _number(value, where, positive=True)
        return tuple(tuple(g if r == c else 0.0 for c in range(dim)) for r in range(dim))
    if not isinstance(value, (list, tuple)) or len(value) != dim:
        raise ConfigError(f"{where}: must be a positive number or a {dim}x{dim} matrix")
    rows = tuple(_vector(r, f"{where}[{k}]", dim) for k, r in enumerate(value))
    mat = np.array(rows)
    if not np.allclose(mat, mat.T, rtol=0, atol=1e-12):
        raise ConfigError(f"{where}: matrix must be symmetric")
    if np.min(np.linalg.eigvalsh(mat)) <= 0:
        raise ConfigError(f"{where}: matrix must be positive definite")
    return rows


def check_keys(data: dict, allowed: set[str], where: str, required: set[str] = frozenset()):
    """``data`` is a mapping with only ``allowed`` keys and every ``required`` one; a
    ConfigError naming ``where`` and the keys otherwise."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a mapping, got {type(data).__name__}")
    unknown = set(data) - allowed
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(sorted(map(str, unknown)))} "
                          f"(allowed: {', '.join(sorted(allowed))})")
    missing = required - set(data)
    if missing:
        raise ConfigError(f"{where}: missing required field(s) {', '.join(sorted(missing))}")


def _expr(text, where, allowed, smooth=False) -> sp.Expr:
    try:
        return parse_expression(text, allowed, where, smooth=smooth)
    except ExpressionError as exc:
        raise ConfigError(str(exc)) from None


def _expr_text(value) -> str:
    return repr(value) if isinstance(value, float) else str(value)


# ----------------------------------------------------------------------------- plant (eq. 1)
@dataclass
class PlantConfig:
    """Plant (eq. 1): order n, p unknown parameters, m actuators.

    ``phi[i-1]`` is phi_i (p expressions in x1..xi; phi_n may use all of x), ``phi0`` is phi_0(x),
    ``beta[j]`` is beta_{j+1}(x), ``delta`` the known bound of |eta|. ``theta``, ``b``,
    ``disturbance`` (d̄̄(t)) and ``eta`` (η(x, t)) are the true values, hidden from the controller.
    """

    n: int
    phi: list
    beta: list
    theta: tuple
    b: tuple
    x0: tuple
    phi0: Any = "0"
    delta: Any = "0"
    disturbance: Any = "0"
    eta: Any = "0"

    def __post_init__(self):
        w = "plant"
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise ConfigError(f"{w}.n: plant order must be an integer >= 1, got {self.n!r}")
        if self.n > MAX_ORDER:
            # the symbolic design grows explosively with n (docs/results.md, "Symbolic design compile times": n <= 4 is practical)
            raise ConfigError(f"{w}.n: plant order {self.n} is above the supported maximum "
                              f"{MAX_ORDER}")
        n = self.n
        xs = state_symbols(n)
        self.theta = _vector(self.theta, f"{w}.theta")
        if len(self.theta) < 1:
            raise ConfigError(f"{w}.theta: needs at least one unknown parameter")
        p = len(self.theta)
        if not isinstance(self.phi, (list, tuple)) or len(self.phi) != n:
            raise ConfigError(f"{w}.phi: must list n = {n} rows phi_1..phi_n, "
                              f"got {self.phi!r}")
        self.phi = [list(r) if isinstance(r, (list, tuple)) else [r] for r in self.phi]
        self.phi_expr = []
        for i, row in enumerate(self.phi, start=1):
            if len(row) != p:
                raise ConfigError(f"{w}.phi[{i - 1}]: phi_{i} must have p = {p} entries "
                                  f"(the length of plant.theta), got {len(row)}")
            # strict-feedback form: phi_i may depend on x1..xi only (phi_n on all of x)
            allowed = xs[:i]
            exprs = []
            for j, txt in enumerate(row):
                where = f"{w}.phi[{i - 1}][{j}]"
                try:
                    e = parse_expression(txt, xs, where, smooth=True)
                except ExpressionError as exc:
                    raise ConfigError(str(exc)) from None
                bad = sorted((s for s in e.free_symbols if s not in allowed), key=str)
                if bad:
                    raise ConfigError(
                        f"{where}: phi_{i} depends on {', '.join(map(str, bad))}, but in "
                        f"strict-feedback form (eq. 1) phi_{i} may only use x1..x{i}")
                exprs.append(e)
            self.phi_expr.append(exprs)
        if not isinstance(self.beta, (list, tuple)) or len(self.beta) < 1:
            raise ConfigError(f"{w}.beta: must list one function beta_i(x) per actuator (m >= 1)")
        self.beta = list(self.beta)
        m = len(self.beta)
        self.beta_expr = [_expr(b, f"{w}.beta[{k}]", xs, smooth=True)
                          for k, b in enumerate(self.beta)]
        self.b = _vector(self.b, f"{w}.b", m)
        self.x0 = _vector(self.x0, f"{w}.x0", n)
        self.phi0_expr = _expr(self.phi0, f"{w}.phi0", xs, smooth=True)
        self.delta_expr = _expr(self.delta, f"{w}.delta", xs)
        dv = complex(self.delta_expr.subs(dict(zip(xs, self.x0))).evalf())
        if dv.imag != 0 or not dv.real >= 0:
            raise ConfigError(f"{w}.delta: delta(x0) = {dv.real:g}; delta(x) bounds |eta| and must "
                              f"be >= 0")
        self.disturbance_expr = _expr(self.disturbance, f"{w}.disturbance", [T])
        self.eta_expr = _expr(self.eta, f"{w}.eta", xs + [T])
        x0 = dict(zip(xs, self.x0))
        for k, be in enumerate(self.beta_expr):
            val = complex(be.subs(x0).evalf())
            if val.imag != 0 or not math.isfinite(val.real):
                raise ConfigError(f"{w}.beta[{k}]: beta_{k + 1}(x0) = {val} is not a finite real "
                                  f"number")
            if val.real == 0:
                raise ConfigError(f"{w}.beta[{k}]: beta_{k + 1}(x0) = {val.real:g}; "
                                  f"beta_i(x) must be nonzero (Assumption 2)")

    @property
    def p(self) -> int:
        return len(self.theta)

    @property
    def m(self) -> int:
        return len(self.beta)

    def to_dict(self) -> dict:
        return {"n": self.n, "phi0": _expr_text(self.phi0),
                "phi": [[_expr_text(e) for e in row] for row in self.phi],
                "beta": [_expr_text(b) for b in self.beta], "delta": _expr_text(self.delta),
                "theta": list(self.theta), "b": list(self.b),
                "disturbance": _expr_text(self.disturbance), "eta": _expr_text(self.eta),
                "x0": list(self.x0)}

    @classmethod
    def from_dict(cls, d: dict) -> "PlantConfig":
        check_keys(d, {"n", "phi0", "phi", "beta", "delta", "theta", "b", "disturbance",
                        "eta", "x0"}, "plant", {"n", "phi", "beta", "theta", "b", "x0"})
        return cls(**d)


# ----------------------------------------------------------------------------- actuators (eq. 2)
@dataclass
class ActuatorConfig:
    """Backlash-like hysteresis (eq. 2): dv/dt = alpha |du_c/dt| (c u_c - v) + B1 du_c/dt."""

    alpha: float
    c: float
    B1: float
    uc0: float = 0.0
    v0: float | None = None
    index: int = 1

    def __post_init__(self):
        w = f"actuators[{self.index - 1}]"
        self.alpha = _number(self.alpha, f"{w}.alpha", positive=True)
        self.c = _number(self.c, f"{w}.c", positive=True)
        self.B1 = _number(self.B1, f"{w}.B1")
        if self.c <= self.B1:
            raise ConfigError(f"{w}.c: c = {self.c:g} must be greater than B1 = {self.B1:g} "
                              f"(eq. 2 requires c > B1)")
        self.uc0 = _number(self.uc0, f"{w}.uc0")
        self.v0 = self.c * self.uc0 if self.v0 is None else _number(self.v0, f"{w}.v0")

    def to_dict(self) -> dict:
        return {"alpha": self.alpha, "c": self.c, "B1": self.B1, "uc0": self.uc0, "v0": self.v0}


# ----------------------------------------------------------------------------- controller (Sect. III)
@dataclass
class SignConfig:
    """How sign(z_n) in eq. (23) is realised.

    ``sign``: the paper-exact discontinuous sign. ``tanh``: tanh(z_n / epsilon). ``sat``:
    saturation z_n / epsilon clipped to [-1, 1]. The smooth forms trade the ideal switching that
    the theorem assumes for a boundary layer of width ~epsilon (no chattering in a sampled loop).

    Default tanh with epsilon = 0.02: the boundary layer's slope (D_hat + b_hat beta + h_n)/epsilon
    sets the sampled loop's gain; at dt = 1 ms epsilon = 0.005 is close to the stability edge and
    diverges with one sample of command delay, 0.02 holds 1 ms (docs/adaptation.md).
    """

    mode: str = "tanh"
    epsilon: float = 0.02

    def __post_init__(self):
        if self.mode not in SIGN_MODES:
            raise ConfigError(f"controller.sign.mode: must be one of {', '.join(SIGN_MODES)}, "
                              f"got {self.mode!r}")
        self.epsilon = _number(self.epsilon, "controller.sign.epsilon", positive=True)

    def to_dict(self):
        return {"mode": self.mode, "epsilon": self.epsilon}


DEAD_ZONE_ON = ("z_n", "norm", "per_law")
ROBUST_FIELDS = ("dead_zone", "dead_zone_on", "dead_zone_weights", "sigma", "kappa_max",
                 "theta_bounds", "kappa_bounds", "D_max", "sigma_switch")
SIGMA_SWITCH_FIELDS = ("sigma0", "theta_radius", "kappa_radius", "D_radius")


def _bounds(value, where: str, length: int) -> tuple[tuple[float, float], ...]:
    """A list of ``length`` intervals [lo, hi] with lo < hi (box of a projection)."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise ConfigError(f"{where}: must list {length} intervals [lo, hi], got {value!r}")
    out = []
    for k, iv in enumerate(value):
        lo, hi = _vector(iv, f"{where}[{k}]", 2)
        if not lo < hi:
            raise ConfigError(f"{where}[{k}]: lower bound {lo:g} must be below the upper "
                              f"bound {hi:g}")
        out.append((lo, hi))
    return tuple(out)


def _is_diagonal(mat) -> bool:
    return all(v == 0.0 for r, row in enumerate(mat) for c, v in enumerate(row) if r != c)


@dataclass
class RobustConfig:
    """Robust modifications of the update laws (28); every option off reproduces the paper.

    Dead zone (``dead_zone`` > 0): no adaptation while the error is inside the zone. What is tested
    (``dead_zone_on``):

    * ``norm`` (default): every law frozen while ||z||_w <= dead_zone: no law is frozen while any
      z_i is outside the zone, however tightly the boundary layer holds z_n.
    * ``per_law``: each law by the errors that drive it. theta_hat' = tau_n is driven by z_1..z_n
      (eqs. 12, 15, 24), so it is frozen while ||z||_w <= dead_zone; kappa_hat, D_hat and b_hat
      are driven by z_n alone and are frozen while |z_n| <= dead_zone. (Measured: for n >= 2 this
      also stops kappa_hat learning what z_n, held small by the boundary layer, still tells it.)
    * ``z_n``: every law frozen while |z_n| <= dead_zone (the earlier default; for n >= 2 it can
      freeze theta_hat for good while z_1 is large, issue 11).

    ``dead_zone_weights`` (n numbers >= 0, default all 1): ||z||_w = sqrt(sum_i w_i z_i^2).
    ``sigma``: fixed leakage -sigma Gamma_k kappa_hat on the kappa law. ``kappa_max``: projection of
    kappa_hat onto the ball ||kappa_hat|| <= kappa_max. ``theta_bounds`` (p intervals),
    ``kappa_bounds`` (m + 1 intervals), ``D_max``: projection of theta_hat, kappa_hat and D_hat onto
    known boxes ([0, D_max] for D_hat), like proj() of b_hat in (28). ``sigma_switch``: switching
    sigma-modification {sigma0, theta_radius, kappa_radius, D_radius}: leakage on an estimate only
    while it is outside its known ball (Ioannou): sigma = 0 inside radius M, sigma0 (|.|/M - 1)
    between M and 2M, sigma0 beyond.

    Default: ``norm`` with 0.004 (epsilon / 5 of the default boundary layer): the paper's laws keep
    adapting on anything larger, and once every z_i is inside the zone D_hat and b_hat (which only
    grow) and kappa_hat stop instead of creeping (docs/adaptation.md). Bounds are scenario
    knowledge and default to none.
    """

    dead_zone: float = 0.004
    dead_zone_on: str = "norm"
    dead_zone_weights: tuple | None = None
    sigma: float = 0.0
    kappa_max: float | None = None
    theta_bounds: tuple | None = None
    kappa_bounds: tuple | None = None
    D_max: float | None = None
    sigma_switch: dict | None = None

    def __post_init__(self):
        w = "controller.robust"
        self.dead_zone = _number(self.dead_zone, f"{w}.dead_zone", nonneg=True)
        if self.dead_zone_on not in DEAD_ZONE_ON:
            raise ConfigError(f"{w}.dead_zone_on: must be one of {', '.join(DEAD_ZONE_ON)}, "
                              f"got {self.dead_zone_on!r}")
        self.sigma = _number(self.sigma, f"{w}.sigma", nonneg=True)
        if self.kappa_max is not None:
            self.kappa_max = _number(self.kappa_max, f"{w}.kappa_max", positive=True)
        if self.D_max is not None:
            self.D_max = _number(self.D_max, f"{w}.D_max", positive=True)
        if self.sigma_switch is not None:
            check_keys(self.sigma_switch, set(SIGMA_SWITCH_FIELDS), f"{w}.sigma_switch",
                        {"sigma0"})
            sw = {"sigma0": _number(self.sigma_switch["sigma0"], f"{w}.sigma_switch.sigma0",
                                    positive=True)}
            for key in SIGMA_SWITCH_FIELDS[1:]:
                v = self.sigma_switch.get(key)
                sw[key] = None if v is None else _number(v, f"{w}.sigma_switch.{key}",
                                                         positive=True)
            if all(sw[key] is None for key in SIGMA_SWITCH_FIELDS[1:]):
                raise ConfigError(f"{w}.sigma_switch: give at least one of theta_radius, "
                                  f"kappa_radius, D_radius (the ball outside which sigma acts)")
            self.sigma_switch = sw

    def bind(self, n: int, p: int, m: int, Gamma, Gamma_kappa):
        """Lengths against the plant, and what a projection needs of the gain matrices."""
        w = "controller.robust"
        if self.dead_zone_weights is not None:
            self.dead_zone_weights = _vector(self.dead_zone_weights, f"{w}.dead_zone_weights", n,
                                             nonneg=True)
            if self.dead_zone_weights[-1] <= 0:
                # |z_n| must count: the kappa, D and b laws are driven by it alone
                raise ConfigError(f"{w}.dead_zone_weights[{n - 1}]: the weight of z_n must be > 0")
        if self.theta_bounds is not None:
            self.theta_bounds = _bounds(self.theta_bounds, f"{w}.theta_bounds", p)
            if not _is_diagonal(Gamma):
                # clipping each entry is the Gamma^-1-weighted projection (which keeps the
                # Lyapunov function (29) non-increasing) only for a diagonal gain
                raise ConfigError(f"{w}.theta_bounds: box projection needs a diagonal "
                                  f"controller.Gamma")
        if self.kappa_bounds is not None:
            self.kappa_bounds = _bounds(self.kappa_bounds, f"{w}.kappa_bounds", m + 1)
            if not _is_diagonal(Gamma_kappa):
                raise ConfigError(f"{w}.kappa_bounds: box projection needs a diagonal "
                                  f"controller.Gamma_kappa")
        return self

    @property
    def active(self) -> bool:
        """True when any option changes the paper's laws (28)."""
        return bool(self.dead_zone or self.sigma or self.kappa_max is not None
                    or self.theta_bounds is not None or self.kappa_bounds is not None
                    or self.D_max is not None or self.sigma_switch is not None)

    def to_dict(self):
        return {"dead_zone": self.dead_zone, "dead_zone_on": self.dead_zone_on,
                "dead_zone_weights": (None if self.dead_zone_weights is None
                                      else list(self.dead_zone_weights)),
                "sigma": self.sigma, "kappa_max": self.kappa_max,
                "theta_bounds": (None if self.theta_bounds is None
                                 else [list(b) for b in self.theta_bounds]),
                "kappa_bounds": (None if self.kappa_bounds is None
                                 else [list(b) for b in self.kappa_bounds]),
                "D_max": self.D_max,
                "sigma_switch": None if self.sigma_switch is None else dict(self.sigma_switch)}


@dataclass
class DelayConfig:
    """Delay-aware control where the loop has a delay (the realtime stack, ``simulate`` with a
    loop timing); lockstep has none, so these never change a lockstep run.

    ``predictor``: compute the law at the state predicted over the measured loop delay
    (core/delay.py, predictor feedback). ``widen_layer``: widen the boundary layer of the sign
    realisation in proportion to a loop delay beyond what it tolerates (core/delay.py,
    ``layer_factor``). ``freeze_when_late``: no adaptation while an actuator's output for the
    previous sample has not reached the plant by the current one.
    """

    predictor: bool = False
    widen_layer: bool = True
    freeze_when_late: bool = False

    def __post_init__(self):
        for name in ("predictor", "widen_layer", "freeze_when_late"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"controller.delay.{name}: must be true or false, got "
                                  f"{getattr(self, name)!r}")

    def to_dict(self):
        return {"predictor": self.predictor, "widen_layer": self.widen_layer,
                "freeze_when_late": self.freeze_when_late}


@dataclass
class ControllerConfig:
    """Adaptive backstepping controller: gains, adaptation gains, bounds and initial estimates.

    ``h_n`` is an expression in x, or ``{"auto": true, "epsilon": eps}`` for eq. (22).
    ``b_min`` / ``b_max`` are the per-actuator bounds b_imin / b_imax of Assumption 2.
    """

    K: tuple
    b_min: tuple
    b_max: tuple
    Gamma: Any = 1.0
    Gamma_kappa: Any = 1.0
    Gamma_b: float = 1.0
    eta_d: float = 1.0
    h_n: Any = None
    theta_hat0: tuple | None = None
    kappa_hat0: tuple | None = None
    D_hat0: float = 0.0
    b_hat0: float | None = None
    sign: SignConfig = field(default_factory=SignConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    delay: DelayConfig = field(default_factory=DelayConfig)
    #: expected range of each state [lo, hi] for the config checks (h_n bound); None: derived
    state_range: tuple | None = None

    def bind(self, plant: PlantConfig):
        """Validate against the plant (vector lengths, bounds) and resolve defaults."""
        w = "controller"
        n, p, m = plant.n, plant.p, plant.m
        self.K = _vector(self.K, f"{w}.K", n, positive=True)
        self.Gamma = _gain_matrix(self.Gamma, f"{w}.Gamma", p)
        self.Gamma_kappa = _gain_matrix(self.Gamma_kappa, f"{w}.Gamma_kappa", m + 1)
        self.Gamma_b = _number(self.Gamma_b, f"{w}.Gamma_b", positive=True)
        self.eta_d = _number(self.eta_d, f"{w}.eta_d", positive=True)
        self.b_min = _vector(self.b_min, f"{w}.b_min", m)
        self.b_max = _vector(self.b_max, f"{w}.b_max", m)
        for i, (lo, hi) in enumerate(zip(self.b_min, self.b_max)):
            if lo <= 0:
                raise ConfigError(f"{w}.b_min[{i}]: b_{i + 1}min = {lo:g} must be > 0 "
                                  f"(Assumption 2: the interval must not include zero)")
            if lo > hi:
                raise ConfigError(f"{w}.b_min[{i}]: b_{i + 1}min = {lo:g} exceeds "
                                  f"b_{i + 1}max = {hi:g}")
        xs = state_symbols(n)
        if self.h_n is None:
            self.h_n = {"auto": True, "epsilon": 0.01}
        if isinstance(self.h_n, dict):
            check_keys(self.h_n, {"auto", "epsilon"}, f"{w}.h_n")
            if self.h_n.get("auto", True) is not True:
                raise ConfigError(f"{w}.h_n: give an expression, or {{auto: true, epsilon: e}}")
            eps = _number(self.h_n.get("epsilon", 0.01), f"{w}.h_n.epsilon", positive=True)
            self.h_n = {"auto": True, "epsilon": eps}
            beta = sum(be ** 2 for be in plant.beta_expr) / 2   # beta(x), eq. (19)
            self.h_n_expr = sp.sqrt(((self.b_bounds[1] - self.b_bounds[0]) * beta
                                     + plant.delta_expr) ** 2 + eps)  # eq. (22)
        else:
            self.h_n_expr = _expr(self.h_n, f"{w}.h_n", xs, smooth=True)
            # complex(): float() raises TypeError when h_n(x0) is complex or undefined
            hv = complex(self.h_n_expr.subs(dict(zip(xs, plant.x0))).evalf())
            if not (hv.imag == 0 and hv.real > 0):
                shown = f"{hv.real:g}" if hv.imag == 0 else f"{hv:g}"
                raise ConfigError(f"{w}.h_n: h_n(x0) = {shown} must be > 0 (eq. 22)")
        self.theta_hat0 = _vector(self.theta_hat0 if self.theta_hat0 is not None else [0.0] * p,
                                  f"{w}.theta_hat0", p)
        self.kappa_hat0 = _vector(self.kappa_hat0 if self.kappa_hat0 is not None
                                  else [0.0] * (m + 1), f"{w}.kappa_hat0", m + 1)
        self.D_hat0 = _number(self.D_hat0, f"{w}.D_hat0", nonneg=True)
        lo, hi = self.b_bounds
        if self.b_hat0 is None:
            self.b_hat0 = lo
        self.b_hat0 = _number(self.b_hat0, f"{w}.b_hat0")
        if not lo <= self.b_hat0 <= hi:
            raise ConfigError(f"{w}.b_hat0: {self.b_hat0:g} is outside the projection interval "
                              f"[b_min, b_max] = [{lo:g}, {hi:g}] (b_min = min b_imin^2, "
                              f"b_max = max b_imax^2)")
        if self.sign is None:
            self.sign = SignConfig()
        if not isinstance(self.sign, SignConfig):   # a mapping, or check_keys says what's wrong
            check_keys(self.sign, {"mode", "epsilon"}, f"{w}.sign")
            self.sign = SignConfig(**self.sign)
        if self.robust is None:
            self.robust = RobustConfig()
        if not isinstance(self.robust, RobustConfig):
            check_keys(self.robust, set(ROBUST_FIELDS), f"{w}.robust")
            self.robust = RobustConfig(**self.robust)
        if self.delay is None:
            self.delay = DelayConfig()
        if not isinstance(self.delay, DelayConfig):
            check_keys(self.delay, {"predictor", "widen_layer", "freeze_when_late"},
                        f"{w}.delay")
            self.delay = DelayConfig(**self.delay)
        self.robust.bind(n, p, m, self.Gamma, self.Gamma_kappa)
        if self.state_range is not None:
            self.state_range = _bounds(self.state_range, f"{w}.state_range", n)
        rb = self.robust
        # a projection keeps an estimate in its box only if it starts there (as b_hat0 above)
        for name, start, box in (("theta_hat0", self.theta_hat0, rb.theta_bounds),
                                 ("kappa_hat0", self.kappa_hat0, rb.kappa_bounds)):
            for k, (v, (lo, hi)) in enumerate(zip(start, box or ())):
                if not lo <= v <= hi:
                    raise ConfigError(f"{w}.{name}[{k}]: {v:g} is outside the projection "
                                      f"interval [{lo:g}, {hi:g}] of {w}.robust."
                                      f"{name[:-1].replace('_hat', '')}_bounds[{k}]")
        if rb.D_max is not None and self.D_hat0 > rb.D_max:
            raise ConfigError(f"{w}.D_hat0: {self.D_hat0:g} is above {w}.robust.D_max = "
                              f"{rb.D_max:g} (D_hat is projected onto [0, D_max])")
        return self

    @property
    def b_bounds(self) -> tuple[float, float]:
        """[b_min, b_max] for b = max |b_i|^2 (after eq. 20)."""
        return min(v * v for v in self.b_min), max(v * v for v in self.b_max)

    def to_dict(self) -> dict:
        return {"K": list(self.K), "Gamma": [list(r) for r in self.Gamma],
                "Gamma_kappa": [list(r) for r in self.Gamma_kappa], "Gamma_b": self.Gamma_b,
                "eta_d": self.eta_d, "b_min": list(self.b_min), "b_max": list(self.b_max),
                "h_n": dict(self.h_n) if isinstance(self.h_n, dict) else _expr_text(self.h_n),
                "theta_hat0": list(self.theta_hat0), "kappa_hat0": list(self.kappa_hat0),
                "D_hat0": self.D_hat0, "b_hat0": self.b_hat0, "sign": self.sign.to_dict(),
                "robust": self.robust.to_dict(), "delay": self.delay.to_dict(),
                "state_range": (None if self.state_range is None
                                else [list(b) for b in self.state_range])}

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerConfig":
        check_keys(d, {"K", "Gamma", "Gamma_kappa", "Gamma_b", "eta_d", "b_min", "b_max", "h_n",
                        "theta_hat0", "kappa_hat0", "D_hat0", "b_hat0", "sign", "robust",
                        "delay", "state_range"},
                    "controller", {"K", "b_min", "b_max"})
        return cls(**d)


# ----------------------------------------------------------------------------- simulation
@dataclass
class SimulationConfig:
    dt: float = 0.001
    duration: float = 20.0
    integrator: str = "rk4"
    substeps: int = 1

    def __post_init__(self):
        w = "simulation"
        self.dt = _number(self.dt, f"{w}.dt", positive=True)
        self.duration = _number(self.duration, f"{w}.duration", positive=True)
        if self.dt > self.duration:
            raise ConfigError(f"{w}.dt: dt = {self.dt:g} is longer than the duration "
                              f"{self.duration:g}")
        ratio = self.duration / self.dt
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ConfigError(f"{w}.duration: {self.duration:g} s is not a whole number of steps of "
                              f"dt = {self.dt:g} s (the run ends at a sample t_N = N dt)")
        if self.integrator != "rk4":
            raise ConfigError(f"{w}.integrator: only 'rk4' is available, got {self.integrator!r}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ConfigError(f"{w}.substeps: must be an integer >= 1, got {self.substeps!r}")

    @property
    def steps(self) -> int:
        """Number of control periods; the run covers t_0 = 0 .. t_steps = steps * dt."""
        return int(round(self.duration / self.dt))

    def to_dict(self):
        return {"dt": self.dt, "duration": self.duration, "integrator": self.integrator,
                "substeps": self.substeps}


@dataclass
class TrackingConfig:
    """What "the run tracks" means (docs/analysis.md, "Verdict tracks").

    Theorem 1 bounds every signal and drives z into a residual set around 0 whose size the
    design sets (the boundary layer epsilon, the dead zone, the disturbance); ``tolerance`` is
    the size of that set the user accepts for |y - y_r|, checked from ``settle`` seconds after
    the last fault (actuator failure, or the end of a link fault) to the end of the run."""

    #: largest |y - y_r| accepted after the settling window [same unit as y]
    tolerance: float = 0.02
    #: settling window after the last fault [s] (after t = 0 when there is none)
    settle: float = 1.0

    def __post_init__(self):
        self.tolerance = _number(self.tolerance, "tracking.tolerance", positive=True)
        self.settle = _number(self.settle, "tracking.settle", nonneg=True)

    def to_dict(self):
        return {"tolerance": self.tolerance, "settle": self.settle}


# ----------------------------------------------------------------------------- paper checks
#: samples of the state range in the h_n check (a grid of about this many points)
H_N_CHECK_POINTS = 20000
#: the derived state range: the hull of x0 and y_r^(i-1)(t) over the run, widened by this much
STATE_RANGE_MARGIN = 1.0


def derived_state_range(plant: "PlantConfig", reference_expr, duration: float):
    """Where the states are expected when no ``controller.state_range`` is given.

    Once the errors z_i are small, x_1 ~ y_r and x_i ~ alpha_{i-1} + y_r^(i-1); the virtual controls
    are not known before the run, so for i >= 2 this is only a guess. The hull of x0_i and
    y_r^(i-1)(t) over [0, duration] (1001 samples), widened by STATE_RANGE_MARGIN on each side.
    """
    t = np.linspace(0.0, duration, 1001)
    out = []
    d = reference_expr
    for i in range(plant.n):
        f = sp.lambdify([T], d, modules="numpy")
        with np.errstate(all="ignore"):
            y = np.broadcast_to(np.asarray(f(t), dtype=float), t.shape)
        y = y[np.isfinite(y)]
        lo = min([plant.x0[i], *([float(y.min())] if y.size else [])])
        hi = max([plant.x0[i], *([float(y.max())] if y.size else [])])
        out.append((lo - STATE_RANGE_MARGIN, hi + STATE_RANGE_MARGIN))
        d = sp.diff(d, T)
    return tuple(out)


def _grid(box, points: int) -> list[np.ndarray]:
    k = max(3, int(round(points ** (1.0 / len(box)))))
    axes = [np.linspace(lo, hi, k) for lo, hi in box]
    return [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]


def check_h_n(plant: "PlantConfig", ctrl: "ControllerConfig", reference_expr,
              duration: float) -> list[str]:
    """h_n(x) >= (b_max - b_min) beta(x) + delta(x) (eqs. 21-22), the bound the proof of
    Theorem 1 uses. Refused (ConfigError) when it fails at x0, where the run starts; a warning when
    it fails elsewhere in the expected state range (sampled on a grid), or when it cannot be checked
    there. The automatic h_n of eq. (22) is sqrt(bound^2 + epsilon) >= bound: nothing to check."""
    if isinstance(ctrl.h_n, dict):
        return []
    xs = state_symbols(plant.n)
    lo_b, hi_b = ctrl.b_bounds
    beta = sum(be ** 2 for be in plant.beta_expr) / 2          # beta(x), eq. (19)
    need = (hi_b - lo_b) * beta + plant.delta_expr             # eq. (21)
    at0 = dict(zip(xs, plant.x0))
    h0 = complex(ctrl.h_n_expr.subs(at0).evalf())
    n0 = complex(need.subs(at0).evalf())
    if n0.imag == 0 and math.isfinite(n0.real) and h0.real < n0.real:
        raise ConfigError(
            f"controller.h_n: h_n(x0) = {h0.real:.6g} is below (b_max - b_min) beta(x0) + "
            f"delta(x0) = {n0.real:.6g} (b_max - b_min = {hi_b - lo_b:g}, beta(x0) = "
            f"{complex(beta.subs(at0).evalf()).real:.6g}); eqs. (21)-(22) need h_n >= that bound. "
            f"Raise h_n or use {{auto: true, epsilon: 0.01}} (eq. 22)")
    given = ctrl.state_range is not None
    box = ctrl.state_range if given else derived_state_range(plant, reference_expr, duration)
    where = ("controller.state_range" if given else
             f"the derived state range (x0 and y_r^(i-1) over the run, +-{STATE_RANGE_MARGIN:g}; "
             f"set controller.state_range to check the range you expect)")
    shown = ", ".join(f"x{i + 1} in [{lo:.4g}, {hi:.4g}]" for i, (lo, hi) in enumerate(box))
    pts = _grid(box, H_N_CHECK_POINTS)
    try:
        f = sp.lambdify(xs, [ctrl.h_n_expr, need], modules="numpy")
        with np.errstate(all="ignore"):
            hv, nv = (np.broadcast_to(np.asarray(v, dtype=float), pts[0].shape)
                      for v in f(*pts))
    except (TypeError, ValueError) as exc:      # e.g. complex values numpy cannot cast
        return [f"controller.h_n: cannot check h_n >= (b_max - b_min) beta(x) + delta(x) over "
                f"{where} ({shown}): evaluating the expressions there failed ({exc})"]
    ok = np.isfinite(hv) & np.isfinite(nv)
    out = []
    if not ok.all():
        out.append(f"controller.h_n: cannot check h_n >= (b_max - b_min) beta(x) + delta(x) at "
                   f"{int((~ok).sum())} of {ok.size} sampled points of {where} ({shown}): h_n or "
                   f"the bound is not a finite real number there")
    gap = np.where(ok, hv - nv, np.inf)
    if ok.any() and gap.min() < 0:
        j = int(np.argmin(gap))
        at = ", ".join(f"x{i + 1} = {p[j]:.4g}" for i, p in enumerate(pts))
        out.append(f"controller.h_n: h_n is below (b_max - b_min) beta(x) + delta(x) at "
                   f"{int((gap < 0).sum())} of {ok.size} sampled points of {where} ({shown}); "
                   f"worst at {at}: h_n = {hv[j]:.6g} < {nv[j]:.6g} (eqs. 21-22: the proof of "
                   f"Theorem 1 needs h_n >= that bound)")
    return out


#: results of check_h_n by its inputs: a campaign validates thousands of scenarios that differ
#: only in fields the check does not read (it samples a 20000-point grid, ~15 ms each)
_H_N_CHECKS: dict = {}
_H_N_CACHE_SIZE = 256


def _check_h_n_cached(plant: "PlantConfig", ctrl: "ControllerConfig", reference_expr,
                      duration: float) -> list[str]:
    """check_h_n, memoised on everything it reads (a refusal is raised again each time)."""
    key = (plant.n, tuple(plant.beta_expr), plant.delta_expr, tuple(plant.x0),
           str(ctrl.h_n) if not isinstance(ctrl.h_n, dict) else "auto", ctrl.h_n_expr,
           ctrl.b_bounds, ctrl.state_range, reference_expr, float(duration))
    hit = _H_N_CHECKS.get(key)
    if hit is None:
        try:
            hit = ("ok", check_h_n(plant, ctrl, reference_expr, duration))
        except ConfigError as exc:
            hit = ("error", str(exc))
        if len(_H_N_CHECKS) >= _H_N_CACHE_SIZE:
            _H_N_CHECKS.pop(next(iter(_H_N_CHECKS)))
        _H_N_CHECKS[key] = hit
    if hit[0] == "error":
        raise ConfigError(hit[1])
    return list(hit[1])


def _ideal_kappas(scenario: "Scenario"):
    """(t_from, kappa of eq. 32) for each interval between the scheduled failures."""
    m = scenario.m
    c = [a.c for a in scenario.actuators]
    b = scenario.plant.b
    rho, u_k = [1.0] * m, [0.0] * m
    out = []
    t_from = 0.0
    faults = sorted(scenario.faults, key=lambda f: f.time)
    for k in range(len(faults) + 1):
        S = sum(rho[i] * c[i] * b[i] for i in range(m) if rho[i] > 0)
        if S > 0:
            kappa = [1.0 / S] + [(-b[i] * u_k[i] / S) if rho[i] == 0.0 else 0.0
                                 for i in range(m)]
            out.append((t_from, kappa))
        if k < len(faults):
            f = faults[k]
            rho[f.actuator - 1], u_k[f.actuator - 1] = f.rho, f.u_stuck
            t_from = f.time
    return out


def paper_checks(scenario: "Scenario") -> list[str]:
    """Warnings about assumptions of the paper the scenario's true values break (the run is still
    allowed: that is how robustness is studied), and the h_n check (see check_h_n)."""
    plant, ctrl = scenario.plant, scenario.controller
    out = _check_h_n_cached(plant, ctrl, scenario.reference_expr, scenario.simulation.duration)
    for i, (bi, lo, hi) in enumerate(zip(plant.b, ctrl.b_min, ctrl.b_max)):
        if not lo <= bi <= hi:
            out.append(f"plant.b[{i}]: the true b_{i + 1} = {bi:g} is outside [b_{i + 1}min, "
                       f"b_{i + 1}max] = [{lo:g}, {hi:g}] (controller.b_min/b_max): Assumption 2 "
                       f"is violated, the projection of b_hat may exclude the true b")
    rb = ctrl.robust
    if rb.theta_bounds is not None:
        for j, (th, (lo, hi)) in enumerate(zip(plant.theta, rb.theta_bounds)):
            if not lo <= th <= hi:
                out.append(f"plant.theta[{j}]: the true theta_{j + 1} = {th:g} is outside "
                           f"controller.robust.theta_bounds[{j}] = [{lo:g}, {hi:g}]: the "
                           f"projection keeps theta_hat away from it")
    if rb.kappa_bounds is not None:
        for t_from, kappa in _ideal_kappas(scenario):
            for j, (kv, (lo, hi)) in enumerate(zip(kappa, rb.kappa_bounds)):
                if not lo <= kv <= hi:
                    out.append(f"controller.robust.kappa_bounds[{j}]: [{lo:g}, {hi:g}] excludes "
                               f"the ideal kappa[{j}] = {kv:.6g} of eq. (32) from t = {t_from:g} s "
                               f"(true b, c, rho and stuck values)")
    return out


# ----------------------------------------------------------------------------- scenario
def _fault_from_dict(d, k: int) -> Fault:
    w = f"faults[{k}]"
    check_keys(d, {"actuator", "time", "stuck", "rho"}, w, {"actuator", "time"})
    if ("stuck" in d) == ("rho" in d):
        raise ConfigError(f"{w}: give exactly one of 'stuck' (total loss, stuck value u_k) or "
                          f"'rho' (partial loss, 0 <= rho < 1)")
    act = d["actuator"]
    if isinstance(act, bool) or not isinstance(act, int):
        raise ConfigError(f"{w}.actuator: must be an integer index starting at 1, got {act!r}")
    t = _number(d["time"], f"{w}.time", nonneg=True)
    try:
        if "stuck" in d:
            return Fault.stuck(act, t, _number(d["stuck"], f"{w}.stuck"))
        return Fault.loss(act, t, _number(d["rho"], f"{w}.rho"))
    except FaultError as exc:
        raise ConfigError(f"{w}: {exc}") from None


def _fault_to_dict(f: Fault) -> dict:
    d = {"actuator": f.actuator, "time": f.time}
    d.update({"stuck": f.u_stuck} if f.total else {"rho": f.rho})
    return d


@dataclass
class Scenario:
    plant: PlantConfig
    actuators: list
    controller: ControllerConfig
    reference: Any = "0"
    faults: list = field(default_factory=list)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    name: str = "scenario"
    description: str = ""
    #: links, their faults and the stale-input policy as written (``comm``: resolved)
    communication: CommConfig = field(default_factory=CommConfig)
    #: the tracking verdict's tolerance and settling window
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def __post_init__(self):
        m = self.plant.m
        if len(self.actuators) != m:
            raise ConfigError(f"actuators: {len(self.actuators)} actuators listed, but plant.beta "
                              f"and plant.b describe m = {m}")
        self.controller.bind(self.plant)
        self.reference_expr = _expr(self.reference, "reference", [T], smooth=True)
        try:
            check_faults(self.faults, m)
        except FaultError as exc:
            raise ConfigError(str(exc)) from None
        try:
            self.comm = self.communication.bind(m, self.simulation.dt)
        except LinkError as exc:
            raise ConfigError(str(exc)) from None
        #: what the scenario breaks of the paper's assumptions (the run is allowed; the CLI
        #: prints these)
        self.warnings: list[str] = paper_checks(self)

    @property
    def n(self):
        return self.plant.n

    @property
    def m(self):
        return self.plant.m

    @property
    def p(self):
        return self.plant.p

    @classmethod
    def from_dict(cls, data: dict) -> "Scenario":
        data = copy.deepcopy(data)
        check_keys(data, {"name", "description", "plant", "actuators", "controller",
                           "reference", "faults", "simulation", "communication", "tracking"},
                    "scenario",
                    {"plant", "actuators", "controller"})
        plant = PlantConfig.from_dict(data["plant"])
        acts = data["actuators"]
        if not isinstance(acts, list) or not acts:
            raise ConfigError("actuators: must be a non-empty list (m >= 1)")
        actuators = []
        for k, a in enumerate(acts):
            check_keys(a, {"alpha", "c", "B1", "uc0", "v0"}, f"actuators[{k}]",
                        {"alpha", "c", "B1"})
            actuators.append(ActuatorConfig(index=k + 1, **a))
        controller = ControllerConfig.from_dict(data["controller"])
        faults = data.get("faults") or []
        if not isinstance(faults, list):
            raise ConfigError("faults: must be a list")
        faults = [_fault_from_dict(f, k) for k, f in enumerate(faults)]
        try:
            comm = CommConfig.from_dict(data.get("communication"))
        except LinkError as exc:
            raise ConfigError(str(exc)) from None
        sim = data.get("simulation") or {}
        check_keys(sim, {"dt", "duration", "integrator", "substeps"}, "simulation")
        tracking = data.get("tracking") or {}
        check_keys(tracking, {"tolerance", "settle"}, "tracking")
        return cls(plant=plant, actuators=actuators, controller=controller,
                   reference=data.get("reference", "0"), faults=faults,
                   simulation=SimulationConfig(**sim), name=str(data.get("name", "scenario")),
                   description=str(data.get("description", "")), communication=comm,
                   tracking=TrackingConfig(**tracking))

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                "plant": self.plant.to_dict(),
                "actuators": [a.to_dict() for a in self.actuators],
                "controller": self.controller.to_dict(),
                "reference": _expr_text(self.reference),
                "faults": [_fault_to_dict(f) for f in self.faults],
                "simulation": self.simulation.to_dict(),
                "communication": self.communication.to_dict(),
                "tracking": self.tracking.to_dict()}

    def replace(self, **changes) -> "Scenario":
        """A validated copy with top-level sections or simulation fields changed.

        ``replace(dt=1e-4, duration=1000)`` changes the simulation; other keys replace whole
        sections of the dict form (e.g. ``faults=[...]``)."""
        d = self.to_dict()
        for key in ("dt", "duration", "substeps"):
            if key in changes:
                d["simulation"][key] = changes.pop(key)
        d.update(changes)
        return Scenario.from_dict(d)


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that also reads YAML 1.2 floats as numbers.

    PyYAML implements YAML 1.1, whose float needs a dot and a signed exponent: ``1.0e12``,
    ``1e-3`` and ``+1.5e3`` are strings there, so ``duration: 1.0e12`` was refused as "must be a
    number, got '1.0e12'". This resolver runs after the built-in ones (integers, 1.1 floats,
    booleans, dates, ...), so it only turns such strings into floats (docs/scenarios.md,
    "Numbers")."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?$"),
    list("-+0123456789."))

#: what a YAML parser may raise on arbitrary input besides YAMLError (a date such as
#: 2001-13-45 raises ValueError from the timestamp constructor; deep nesting RecursionError)
_YAML_ERRORS = (yaml.YAMLError, ValueError, TypeError, OverflowError, RecursionError)


def yaml_load(text: str, where: str = "YAML"):
    """Parse YAML text safely (``safe_load`` plus YAML 1.2 floats, ``_Loader``); any parser
    error becomes a ConfigError naming ``where``."""
    try:
        return yaml.load(text, Loader=_Loader)
    except _YAML_ERRORS as exc:
        raise ConfigError(f"{where}: not valid YAML: {exc}") from None


def load_scenario(path) -> Scenario:
    """Read and validate a scenario YAML file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {path}: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        what = " (it is an MCAP recording)" if raw.startswith(b"\x89MCAP") else ""
        raise ConfigError(f"{path}: not a scenario YAML file: byte {exc.start} "
                          f"(0x{raw[exc.start]:02x}) is not UTF-8 text{what}") from None
    if "\x00" in text:
        raise ConfigError(f"{path}: not a scenario YAML file: it contains NUL bytes (binary)")
    data = yaml_load(text, str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario must be a YAML mapping")
    return Scenario.from_dict(data)
