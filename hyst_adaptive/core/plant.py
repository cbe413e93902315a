"""The parametric strict-feedback plant (eq. 1) with its true, hidden parameters, and RK4."""
from __future__ import annotations

import math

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

    def advance(self, t0: float, t1: float, x, u, changes=(), max_step: float | None = None):
        """Integrate from t0 to t1 while actuator outputs change at given times, as a physical
        plant sees them: ``u`` (m) holds from t0, and each (t_c, i, u_i) of ``changes`` (sorted
        by t_c, t0 <= t_c <= t1) replaces output i from t_c on. Each segment between changes is
        integrated by RK4 in steps of at most ``max_step`` (default: one step per segment).
        Returns (x(t1), u in force at t1)."""
        u = [float(v) for v in u]
        t = t0
        x = [float(v) for v in x]
        for tc, i, ui in list(changes) + [(t1, None, None)]:
            tc = min(max(tc, t), t1)
            if tc > t:
                n = 1 if max_step is None else max(1, int(math.ceil((tc - t) / max_step - 1e-9)))
                x = self.step(t, x, u, tc - t, n)
                t = tc
            if i is not None:
                u[i] = float(ui)
        return x, u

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
