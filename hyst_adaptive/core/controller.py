"""The adaptive failure-compensating controller: control law (27) and update laws (28)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hyst_adaptive.core.backstepping import BacksteppingDesign
from hyst_adaptive.core.config import Scenario

__all__ = ["AdaptiveController", "ControlSample", "sign_function"]


def sign_function(mode: str, epsilon: float):
    """The realisation s(z) of sign(z_n) in eq. (23)."""
    if mode == "sign":
        return lambda z: 1.0 if z > 0 else (-1.0 if z < 0 else 0.0)
    if mode == "tanh":
        return lambda z: math.tanh(z / epsilon)
    if mode == "sat":
        return lambda z: max(-1.0, min(1.0, z / epsilon))
    raise ValueError(f"unknown sign realisation {mode!r}")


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
    estimates over the period by forward Euler of (28). ``step`` does both.
    """

    def __init__(self, scenario: Scenario, design: BacksteppingDesign | None = None):
        self.scenario = scenario
        ctrl = scenario.controller
        self.design = design or BacksteppingDesign(scenario)
        self.n, self.p, self.m = scenario.n, scenario.p, scenario.m
        self.Gamma_kappa = np.array(ctrl.Gamma_kappa, dtype=float)
        self._Gk = [list(map(float, row)) for row in ctrl.Gamma_kappa]
        self.Gamma_b, self.eta_d = ctrl.Gamma_b, ctrl.eta_d
        self.b_lo, self.b_hi = ctrl.b_bounds
        self.s = sign_function(ctrl.sign.mode, ctrl.sign.epsilon)
        self.dead_zone = ctrl.robust.dead_zone
        self.sigma = ctrl.robust.sigma
        self.kappa_max = ctrl.robust.kappa_max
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

    def update(self, s: ControlSample, dt: float) -> None:
        zn = s.z[-1]
        if abs(zn) <= self.dead_zone:          # robust option: no adaptation inside the dead zone
            self.projection_active = False
            return
        # update laws (28), forward Euler over the period
        self.D_hat += dt * self.eta_d * abs(zn)                       # D_hat' = eta_d |z_n|
        G = self._Gk
        kappa = self._kappa
        if self.sigma:                         # sigma-modification: -sigma Gamma_k kappa_hat
            drive = [w * zn + self.sigma * k for w, k in zip(s.omega, kappa)]
        else:
            drive = [w * zn for w in s.omega]
        kappa = [k - dt * sum(g * d for g, d in zip(row, drive))     # kappa_hat' = -Gamma_k omega z_n
                 for k, row in zip(kappa, G)]
        if self.kappa_max is not None:
            norm = math.sqrt(sum(k * k for k in kappa))
            if norm > self.kappa_max:
                kappa = [k * self.kappa_max / norm for k in kappa]
        self._kappa = kappa
        self._theta = [th + dt * ta for th, ta in zip(self._theta, s.tau)]   # theta_hat' = tau_n
        b_new = self.b_hat + dt * self.Gamma_b * abs(zn) * s.beta     # b_hat' = proj(Gamma_b |z_n| beta)
        self.projection_active = not (self.b_lo <= b_new <= self.b_hi)
        self.b_hat = min(self.b_hi, max(self.b_lo, b_new))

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
