"""The Lyapunov function (29) rebuilt from signals and the true parameters (Theorem 1 check).

In each interval (T_j, T_{j+1}) between failures, with S_j = sum over not-totally-failed
actuators of rho_i c_i b_i and the ideal kappa of eq. (32),

    V_j = 1/2 sum z_k^2 + 1/2 theta_tilde' Gamma^-1 theta_tilde
          + S_j/2 kappa_tilde' Gamma_k^-1 kappa_tilde + 1/(2 eta_d) D_tilde^2          (29)

and (34) gives dV_j/dt <= -sum K_k z_k^2, so W = V_j + int_0^t sum K_k z_k^2 is non-increasing
inside each interval (it may jump at a failure, where kappa and S_j change).
(29)-(34) are read with the corrections of PAPER_NOTES: Gamma_k^-1 in (30), c_k = K_k in (34).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp

from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.expressions import T

__all__ = ["ideal_kappa", "disturbance_bound", "LyapunovTrace", "lyapunov_trace"]


def ideal_kappa(scenario: Scenario, failed: dict[int, tuple[float, float]]):
    """(kappa, S) of eq. (32) given ``failed`` = {actuator: (rho, u_stuck)} (1-based)."""
    m = scenario.m
    rho = [failed.get(i + 1, (1.0, 0.0))[0] for i in range(m)]
    u_k = [failed.get(i + 1, (1.0, 0.0))[1] for i in range(m)]
    c = [a.c for a in scenario.actuators]
    b = scenario.plant.b
    S = sum(rho[i] * c[i] * b[i] for i in range(m) if rho[i] > 0)
    kappa = np.zeros(m + 1)
    kappa[0] = 1.0 / S
    for i in range(m):
        if rho[i] == 0.0:
            kappa[1 + i] = -b[i] * u_k[i] / S
    return kappa, S


def disturbance_bound(scenario: Scenario, t: np.ndarray) -> float:
    """A bound D >= |d(t)|, d = sign(z_n) d̄(t) + d̄̄(t) (eq. 20).

    |v_i - c_i u_ci| never exceeds max(|v_i(0) - c_i u_ci(0)|, (c_i - B_i1)/alpha_i) under eq. (2),
    so d̄ <= 1/2 sum of those squared; |d̄̄| is taken as its maximum over the samples ``t``.
    """
    f = sp.lambdify([T], scenario.plant.disturbance_expr, modules="numpy")
    dd = np.abs(np.broadcast_to(np.asarray(f(np.asarray(t, dtype=float)), dtype=float), np.shape(t)))
    dd_max = float(dd.max()) if dd.size else 0.0
    hyst = sum(max(abs(a.v0 - a.c * a.uc0), (a.c - a.B1) / a.alpha) ** 2
               for a in scenario.actuators) / 2
    return dd_max + hyst


@dataclass
class LyapunovTrace:
    t: np.ndarray
    V: np.ndarray           # V_j(t), eq. (29)
    W: np.ndarray           # V_j(t) + int_0^t sum K z^2
    intervals: list         # [(t_start, t_end, max_increase_of_W)] between failures
    D: float                # the bound used for D

    def violations(self, tol: float) -> list:
        """Intervals where W increased by more than ``tol``."""
        return [iv for iv in self.intervals if iv[2] > tol]


def lyapunov_trace(scenario: Scenario, t, z, estimates, events, D: float | None = None
                   ) -> LyapunovTrace:
    """Rebuild (29) along a run. ``estimates`` columns: theta_hat (p), kappa_hat (m+1), D_hat, b_hat;
    ``events``: dicts with ``t``, ``actuator``, ``rho``, ``u_stuck`` (the fault events)."""
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float).reshape(len(t), -1)
    est = np.asarray(estimates, dtype=float)
    p, m = scenario.p, scenario.m
    ctrl = scenario.controller
    theta = np.array(scenario.plant.theta)
    Gi = np.linalg.inv(np.array(ctrl.Gamma))
    Gki = np.linalg.inv(np.array(ctrl.Gamma_kappa))
    K = np.array(ctrl.K)
    if D is None:
        D = disturbance_bound(scenario, t)
    th_t = theta - est[:, :p]
    kap_hat = est[:, p:p + m + 1]
    D_t = D - est[:, p + m + 1]
    V = 0.5 * np.sum(z * z, axis=1) + 0.5 * np.einsum("ij,jk,ik->i", th_t, Gi, th_t) \
        + 0.5 * D_t ** 2 / ctrl.eta_d
    # piecewise: kappa and S change at each failure
    evs = sorted(events, key=lambda e: e["t"])
    bounds = [0.0] + [e["t"] for e in evs] + [np.inf]
    failed: dict[int, tuple[float, float]] = {}
    seg_idx = []
    for j in range(len(bounds) - 1):
        if j > 0:
            e = evs[j - 1]
            failed[int(e["actuator"])] = (float(e["rho"]), float(e["u_stuck"]))
        kappa, S = ideal_kappa(scenario, failed)
        # samples belonging to interval j: t in [T_j, T_{j+1}) (a fault acts from its sample on)
        sel = (t >= bounds[j] - 1e-12) & (t < bounds[j + 1] - 1e-12)
        kt = kappa - kap_hat[sel]
        V[sel] += 0.5 * S * np.einsum("ij,jk,ik->i", kt, Gki, kt)
        seg_idx.append((bounds[j], bounds[j + 1], sel))
    q = np.sum(K * z * z, axis=1)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (q[1:] + q[:-1]) * np.diff(t))])
    W = V + integral
    intervals = []
    for t0, t1, sel in seg_idx:
        w = W[sel]
        if w.size == 0:
            continue
        rise = float(np.max(w - np.minimum.accumulate(w)))
        intervals.append((float(t0), float(min(t1, t[-1])), rise))
    return LyapunovTrace(t=t, V=V, W=W, intervals=intervals, D=D)
