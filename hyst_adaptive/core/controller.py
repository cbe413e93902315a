"""The adaptive failure-compensating controller: control law (27) and update laws (28)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hyst_adaptive.core.backstepping import BacksteppingDesign
from hyst_adaptive.core.config import Scenario

__all__ = ["AdaptiveController", "ControlSample", "sign_function", "switching_sigma", "LAWS",
           "ACTIVITY_NAMES"]

#: the update laws of (28), in the order of the activity flags
LAWS = ("theta", "kappa", "D", "b")
#: per-sample adaptation activity: for each law frozen (dead zone or stale input), projected
#: (the step was clipped onto its bound), sigma (leakage active); then "stale" (input stale)
ACTIVITY_NAMES = (tuple(f"{law}_frozen" for law in LAWS) + tuple(f"{law}_projected" for law in LAWS)
                  + tuple(f"{law}_sigma" for law in LAWS) + ("stale",))


def sign_function(mode: str, epsilon: float):
    """The realisation s(z) of sign(z_n) in eq. (23)."""
    if mode == "sign":
        return lambda z: 1.0 if z > 0 else (-1.0 if z < 0 else 0.0)
    if mode == "tanh":
        return lambda z: math.tanh(z / epsilon)
    if mode == "sat":
        return lambda z: max(-1.0, min(1.0, z / epsilon))
    raise ValueError(f"unknown sign realisation {mode!r}")


def switching_sigma(norm: float, radius: float, sigma0: float) -> float:
    """Switching sigma (Ioannou & Kokotovic): no leakage inside the known ball ||.|| <= M, so no
    bias there; a continuous ramp to sigma0 between M and 2M; sigma0 beyond."""
    if norm <= radius:
        return 0.0
    if norm <= 2.0 * radius:
        return sigma0 * (norm / radius - 1.0)
    return sigma0


def _clip(values, box):
    """values clipped onto the box [(lo, hi), ...]; and whether any entry moved."""
    out = [lo if v < lo else (hi if v > hi else v) for v, (lo, hi) in zip(values, box)]
    return out, out != values


@dataclass
class ControlSample:
    """Everything the controller computed at one sample t_k (before the estimates move)."""

    uc: list        # u_c1..u_cm, eq. (27)
    z: list         # z_1..z_n, eq. (7)
    alpha: float    # final virtual control alpha, eq. (23)
    omega: list     # omega = [alpha, beta_1..beta_m], eq. (32)
    tau: list       # tau_n, eq. (24)
    beta: float     # beta(x), eq. (19)
    h_n: float      # h_n(x), eq. (22)


class AdaptiveController:
    """Estimates theta_hat (p), kappa_hat (m+1), D_hat, b_hat and the law that uses them.

    ``compute(x, r)`` evaluates the law at the sample; ``update(sample, dt)`` advances the
    estimates over the period by forward Euler of (28) with the robust options of
    ``controller.robust``; ``hold()`` records a sample at which the estimates do not move (stale
    input). ``step`` does compute and update.

    After each update ``activity`` holds the flags of :data:`ACTIVITY_NAMES` for that sample
    (``frozen``, ``projected``, ``sigma`` per law in :data:`LAWS`, then ``stale``), and
    ``frozen`` / ``projected`` / ``leaking`` the same per law as lists of 4 bools.
    """

    def __init__(self, scenario: Scenario, design: BacksteppingDesign | None = None):
        self.scenario = scenario
        ctrl = scenario.controller
        self.design = design or BacksteppingDesign(scenario)
        self.n, self.p, self.m = scenario.n, scenario.p, scenario.m
        self.Gamma_kappa = np.array(ctrl.Gamma_kappa, dtype=float)
        self._Gk = [list(map(float, row)) for row in ctrl.Gamma_kappa]
        self._G = [list(map(float, row)) for row in ctrl.Gamma]
        self.Gamma_b, self.eta_d = ctrl.Gamma_b, ctrl.eta_d
        self.b_lo, self.b_hi = ctrl.b_bounds
        self.s = sign_function(ctrl.sign.mode, ctrl.sign.epsilon)
        rb = ctrl.robust
        self.dead_zone = rb.dead_zone
        self.dead_zone_on = rb.dead_zone_on
        # for n = 1 every mode tests |z_1|; the z_n mode tests nothing else
        self._zn_only = rb.dead_zone_on == "z_n" or self.n == 1
        self._weights = (list(rb.dead_zone_weights) if rb.dead_zone_weights is not None
                         else [1.0] * self.n)
        self.sigma = rb.sigma
        self.kappa_max = rb.kappa_max
        self.theta_box = None if rb.theta_bounds is None else [tuple(b) for b in rb.theta_bounds]
        self.kappa_box = None if rb.kappa_bounds is None else [tuple(b) for b in rb.kappa_bounds]
        self.D_max = rb.D_max
        sw = rb.sigma_switch or {}
        self.sigma0 = sw.get("sigma0", 0.0)
        self.theta_radius = sw.get("theta_radius")
        self.kappa_radius = sw.get("kappa_radius")
        self.D_radius = sw.get("D_radius")
        self.reset()

    def set_epsilon(self, epsilon: float) -> None:
        """A new boundary-layer width of the sign realisation (delay-aware control widens it
        for a measured loop delay: core/delay.py)."""
        sign = self.scenario.controller.sign
        self.s = sign_function(sign.mode, epsilon)

    def reset(self):
        c = self.scenario.controller
        # plain lists: the loop runs on small vectors, where numpy's per-call cost dominates
        self._theta = [float(v) for v in c.theta_hat0]
        self._kappa = [float(v) for v in c.kappa_hat0]
        self.D_hat = float(c.D_hat0)
        self.b_hat = float(c.b_hat0)
        self.projection_active = False
        #: flags of ACTIVITY_NAMES for the last sample (frozen, projected, sigma per law; stale)
        self.activity = [False] * len(ACTIVITY_NAMES)

    @property
    def theta_hat(self) -> np.ndarray:
        return np.array(self._theta)

    @property
    def kappa_hat(self) -> np.ndarray:
        return np.array(self._kappa)

    @property
    def theta_hat_list(self) -> list[float]:
        """theta_hat as the plain list the law uses (no copy into numpy)."""
        return self._theta

    def tracking_errors(self, x, r) -> list[float]:
        """z_1..z_n (eq. 7) at state x and reference r with the current estimates."""
        return list(self.design.evaluate([float(v) for v in x], self._theta, r)[:self.n])

    # ------------------------------------------------------------------ the law
    def compute(self, x, r) -> ControlSample:
        n, p, m = self.n, self.p, self.m
        out = self.design.evaluate([float(v) for v in x], self._theta, r)
        z = out[:n]
        alpha_s = out[n]
        tau = out[n + 1:n + 1 + p]
        beta_i = out[n + 1 + p:n + 1 + p + m]
        beta, h_n = out[-2], out[-1]
        zn = z[-1]
        alpha = alpha_s - self.s(zn) * (self.D_hat + self.b_hat * beta + h_n)   # eq. (23)
        omega = [alpha, *beta_i]                                                # eq. (32)
        k_omega = sum(k * w for k, w in zip(self._kappa, omega))
        uc = [k_omega / b for b in beta_i]                                      # eq. (27)
        return ControlSample(uc=uc, z=list(z), alpha=alpha, omega=omega, tau=list(tau),
                             beta=beta, h_n=h_n)

    # ------------------------------------------------------------------ the update laws
    @property
    def frozen(self) -> list[bool]:
        """Per law (LAWS): no update at the last sample (dead zone or stale input)."""
        return self.activity[0:4]

    @property
    def projected(self) -> list[bool]:
        """Per law (LAWS): the last update was clipped onto its bound."""
        return self.activity[4:8]

    @property
    def leaking(self) -> list[bool]:
        """Per law (LAWS): sigma-leakage acted in the last update."""
        return self.activity[8:12]

    @property
    def stale(self) -> bool:
        return self.activity[12]

    def hold(self) -> None:
        """No adaptation at this sample: the input in use is stale (links policy)."""
        self.projection_active = False
        self.activity = [True, True, True, True] + [False] * 8 + [True]

    def update(self, s: ControlSample, dt: float) -> None:
        zn = s.z[-1]
        azn = abs(zn)
        # dead zone: which laws are frozen at this sample (RobustConfig.dead_zone_on)
        d = self.dead_zone
        if not d:
            f_th = f_zn = False
        elif self._zn_only:
            f_th = f_zn = azn <= d
        else:
            f_th = math.sqrt(sum(w * v * v for w, v in zip(self._weights, s.z))) <= d
            f_zn = f_th if self.dead_zone_on == "norm" else azn <= d
        p_th = p_k = p_D = p_b = l_th = l_k = l_D = False
        if not f_zn:
            # D_hat' = eta_d |z_n| (28); switching sigma: - eta_d sigma D_hat outside its ball
            sD = (switching_sigma(self.D_hat, self.D_radius, self.sigma0)
                  if self.D_radius is not None else 0.0)
            if sD:
                l_D = True
                self.D_hat += dt * self.eta_d * (azn - sD * self.D_hat)
            else:
                self.D_hat += dt * self.eta_d * abs(zn)
            if self.D_max is not None and not 0.0 <= self.D_hat <= self.D_max:
                p_D = True
                self.D_hat = min(self.D_max, max(0.0, self.D_hat))
            # kappa_hat' = -Gamma_k (omega z_n + sigma kappa_hat) (28); sigma fixed and/or switching
            G = self._Gk
            kappa = self._kappa
            sig = self.sigma
            if self.kappa_radius is not None:
                sig += switching_sigma(math.sqrt(sum(k * k for k in kappa)), self.kappa_radius,
                                       self.sigma0)
            if sig:
                l_k = True
                drive = [w * zn + sig * k for w, k in zip(s.omega, kappa)]
            else:
                drive = [w * zn for w in s.omega]
            kappa = [k - dt * sum(g * d for g, d in zip(row, drive))
                     for k, row in zip(kappa, G)]
            if self.kappa_box is not None:
                kappa, p_k = _clip(kappa, self.kappa_box)
            if self.kappa_max is not None:
                norm = math.sqrt(sum(k * k for k in kappa))
                if norm > self.kappa_max:
                    kappa = [k * self.kappa_max / norm for k in kappa]
                    p_k = True
            self._kappa = kappa
        if not f_th:
            # theta_hat' = tau_n (28); switching sigma: - sigma Gamma theta_hat outside its ball
            theta = self._theta
            st = (switching_sigma(math.sqrt(sum(v * v for v in theta)), self.theta_radius,
                                  self.sigma0) if self.theta_radius is not None else 0.0)
            if st:
                l_th = True
                theta = [th + dt * (ta - st * sum(g * v for g, v in zip(row, theta)))
                         for th, ta, row in zip(theta, s.tau, self._G)]
            else:
                theta = [th + dt * ta for th, ta in zip(theta, s.tau)]
            if self.theta_box is not None:
                theta, p_th = _clip(theta, self.theta_box)
            self._theta = theta
        if not f_zn:
            # b_hat' = proj(Gamma_b |z_n| beta) (28): clipped onto [b_min, b_max]
            b_new = self.b_hat + dt * self.Gamma_b * abs(zn) * s.beta
            p_b = not (self.b_lo <= b_new <= self.b_hi)
            self.b_hat = min(self.b_hi, max(self.b_lo, b_new))
        self.projection_active = p_b
        self.activity = [f_th, f_zn, f_zn, f_zn, p_th, p_k, p_D, p_b, l_th, l_k, l_D, False, False]

    def step(self, x, r, dt: float) -> ControlSample:
        sample = self.compute(x, r)
        self.update(sample, dt)
        return sample

    # ------------------------------------------------------------------ state as a vector
    def estimates(self) -> list[float]:
        """[theta_hat_1..p, kappa_hat_1, kappa_hat_21..2m, D_hat, b_hat]."""
        return [*self._theta, *self._kappa, self.D_hat, self.b_hat]

    def estimate_names(self) -> list[str]:
        return ([f"theta_hat_{j}" for j in range(1, self.p + 1)] + ["kappa_hat_1"]
                + [f"kappa_hat_2_{i}" for i in range(1, self.m + 1)] + ["D_hat", "b_hat"])
