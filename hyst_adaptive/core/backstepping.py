"""Symbolic tuning-functions backstepping design for eq. (1), any order n (Section III-A).

The virtual controls alpha_1..alpha_{n-1}, the tuning functions tau_1..tau_n and the smooth part
of the final virtual control alpha (eq. 23) are built as exact sympy expressions in
x1..xn, theta_hat_1..theta_hat_p and the reference derivatives r0..rn (r_k = y_r^(k)); every
partial derivative they need is taken symbolically, never by finite differences. The result is
compiled once into plain functions of floats.

Printed-equation corrections (PAPER_NOTES, textbook tuning-functions design, Krstić et al. 1995):
- (7): the coordinates run i = 2..n (printed "i = 2, ..., rho").
- (14), (23): the inner sums reuse the index k; the bracket phi_i - sum_k dalpha_{i-1}/dx_k phi_k is
  the regressor w_i, and the last sum is over k = 2..i-1 of z_k dalpha_{k-1}/dtheta_hat Gamma w_i.
- (16): "dalpha_{n-1}/dtheta_hat theta_hat" means times the derivative of theta_hat.
The discontinuous terms -s(z_n)(D_hat + b_hat beta(x) + h_n(x)) of (23) are added numerically by the
controller, so that the realisation s of sign(z_n) can be chosen without re-deriving.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import sympy as sp

from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.expressions import state_symbols

__all__ = ["BacksteppingDesign"]


@dataclass
class _Step:
    z: sp.Expr             # z_i, eq. (7)
    w: sp.Matrix           # regressor w_i (p x 1)
    tau: sp.Matrix         # tuning function tau_i (p x 1), eqs. (12), (15), (24)
    alpha: sp.Expr | None  # virtual control alpha_i, eqs. (10), (14); None at step n


class BacksteppingDesign:
    """The exact design for one scenario's plant structure and gains.

    Symbols: ``x`` (x1..xn), ``theta_hat`` (p), ``r`` (r0..rn, r_k = y_r^(k)).
    After construction ``evaluate(x, theta_hat, r)`` returns the tuple
    ``(z_1..z_n, alpha_smooth, tau_n[0..p-1], beta_1..beta_m, beta(x), h_n(x))``.
    """

    def __init__(self, scenario: Scenario):
        plant, ctrl = scenario.plant, scenario.controller
        n, p, m = plant.n, plant.p, plant.m
        self.n, self.p, self.m = n, p, m
        self.x = state_symbols(n)
        self.theta_hat = [sp.Symbol(f"theta_hat{j}", real=True) for j in range(1, p + 1)]
        self.r = [sp.Symbol(f"r{k}", real=True) for k in range(0, n + 1)]
        x, th, r = self.x, sp.Matrix(self.theta_hat), self.r
        Gamma = sp.Matrix(ctrl.Gamma)
        K = [sp.Float(k) for k in ctrl.K]
        phi = [sp.Matrix(row) for row in plant.phi_expr]   # phi_i as p x 1 columns

        steps: list[_Step] = []
        # Step 1: z1 = x1 - y_r, w1 = phi_1, tau_1 = Gamma phi_1 z1 (12), alpha_1 (10)
        z1 = x[0] - r[0]
        w1 = phi[0]
        tau1 = Gamma * w1 * z1
        alpha1 = -K[0] * z1 - (w1.T * th)[0] if n > 1 else None
        steps.append(_Step(z1, w1, tau1, alpha1))
        alpha_smooth = None
        if n == 1:
            alpha_smooth = -K[0] * z1 - (w1.T * th)[0] - plant.phi0_expr + r[1]
        for i in range(2, n + 1):                            # steps i = 2..n (1-based)
            prev = steps[-1]
            a_prev = prev.alpha                              # alpha_{i-1}
            zi = x[i - 1] - a_prev - r[i - 1]                # eq. (7)
            da_dx = [sp.diff(a_prev, x[k]) for k in range(i - 1)]
            da_dth = sp.Matrix([[sp.diff(a_prev, t) for t in self.theta_hat]])  # 1 x p
            da_dr = [sp.diff(a_prev, r[k]) for k in range(i - 1)]
            wi = phi[i - 1] - sum((da_dx[k] * phi[k] for k in range(i - 1)), sp.zeros(p, 1))
            taui = prev.tau + Gamma * wi * zi                # eqs. (15), (24)
            common = (-K[i - 1] * zi - steps[-1].z - (wi.T * th)[0]
                      + sum(da_dx[k] * x[k + 1] + da_dr[k] * r[k + 1] for k in range(i - 1))
                      + (da_dth * taui)[0])
            for k in range(2, i):                            # k = 2..i-1: z_k dalpha_{k-1}/dth Gamma w_i
                a_km1 = steps[k - 2].alpha
                da_km1_dth = sp.Matrix([[sp.diff(a_km1, t) for t in self.theta_hat]])
                common += steps[k - 1].z * (da_km1_dth * Gamma * wi)[0]
            if i < n:
                steps.append(_Step(zi, wi, taui, common))    # eq. (14)
            else:
                steps.append(_Step(zi, wi, taui, None))
                alpha_smooth = common - plant.phi0_expr + r[n]   # eq. (23) without the s(z_n) terms
        self.steps = steps
        self.alpha_smooth = alpha_smooth
        self.beta_i = list(plant.beta_expr)
        self.beta = sum(b ** 2 for b in self.beta_i) / 2     # beta(x), eq. (19)
        self.h_n = ctrl.h_n_expr
        outputs = ([s.z for s in steps] + [alpha_smooth] + list(steps[-1].tau)
                   + self.beta_i + [self.beta, self.h_n])
        self.args = [*self.x, *self.theta_hat, *self.r]
        self._evaluate = sp.lambdify(self.args, outputs, modules="math", cse=True)

    # ------------------------------------------------------------------ runtime
    def evaluate(self, x, theta_hat, r) -> list[float]:
        """(z_1..z_n, alpha_smooth, tau_n (p), beta_1..beta_m, beta(x), h_n(x)) at one sample."""
        return self._evaluate(*x, *theta_hat, *r)

    # ------------------------------------------------------------------ introspection / tests
    def virtual_control(self, i: int) -> sp.Expr:
        """alpha_i (1 <= i <= n-1) as a sympy expression."""
        if not 1 <= i <= self.n - 1:
            raise ValueError(f"virtual controls alpha_1..alpha_{self.n - 1} exist; asked for {i}")
        return self.steps[i - 1].alpha

    def partials(self, i: int) -> Callable:
        """Compiled gradient of alpha_i with respect to (x, theta_hat, r) at one point."""
        a = self.virtual_control(i)
        grad = [sp.diff(a, s) for s in self.args]
        f = sp.lambdify(self.args, [a] + grad, modules="math", cse=True)
        return lambda x, th, r: f(*x, *th, *r)
