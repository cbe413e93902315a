"""The parametric strict-feedback plant (eq. 1) with its true, hidden parameters, and RK4."""
from __future__ import annotations

import numpy as np
import sympy as sp

from hyst_adaptive.core.config import PlantConfig
from hyst_adaptive.core.expressions import T, state_symbols

__all__ = ["StrictFeedbackPlant"]


class StrictFeedbackPlant:
    """x' = f(t, x, u) of eq. (1) with the true theta, b, d̄̄(t) and eta(x, t).

    The actuator outputs u (one per actuator) are held over each integration step (zero-order
    hold, as the sampled loop delivers them).
    """

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        n, m = cfg.n, cfg.m
        xs = state_symbols(n)
        us = [sp.Symbol(f"u{i}", real=True) for i in range(1, m + 1)]
        theta = sp.Matrix(cfg.theta)
        rhs = []
        for i in range(n):
            phi_theta = (sp.Matrix(cfg.phi_expr[i]).T * theta)[0]
            if i < n - 1:
                rhs.append(xs[i + 1] + phi_theta)                              # eq. (1), rows 1..n-1
            else:
                rhs.append(cfg.phi0_expr + phi_theta
                           + sum(b * be * u for b, be, u in zip(cfg.b, cfg.beta_expr, us))
                           + cfg.disturbance_expr + cfg.eta_expr)             # eq. (1), row n
        self.rhs_expr = rhs
        self._f = sp.lambdify([T, *xs, *us], rhs, modules="math", cse=True)
        self.n, self.m = n, m

    def f(self, t: float, x, u) -> np.ndarray:
        """x' at time t, state x (n), actuator outputs u (m)."""
        return np.array(self._f(t, *x, *u), dtype=float)

    def step(self, t: float, x, u, dt: float, substeps: int = 1) -> np.ndarray:
        """Integrate from t to t + dt with u held, by classic RK4 in ``substeps`` steps (a list)."""
        f = self._f
        x = [float(v) for v in x]
        u = [float(v) for v in u]
        h = dt / substeps
        n = self.n
        for s in range(substeps):
            ts = t + s * h
            k1 = f(ts, *x, *u)
            k2 = f(ts + h / 2, *[x[i] + h / 2 * k1[i] for i in range(n)], *u)
            k3 = f(ts + h / 2, *[x[i] + h / 2 * k2[i] for i in range(n)], *u)
            k4 = f(ts + h, *[x[i] + h * k3[i] for i in range(n)], *u)
            x = [x[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(n)]
        return x
