"""The batch engine: many runs of one scenario structure advanced together, numpy over the runs.

Runs that share a *structure* (``structure_key``: n, m, p, the plant's and the reference's
expressions, dt, duration, substeps, the design gains K and Gamma, h_n, the sign realisation and
which robust options are on) are one group. The symbolic design (core/backstepping.py) is derived
once per structure and compiled for arrays; the plant's right-hand side is compiled once with
theta and b as arguments. Every other numeric field (true theta, b, x0, the actuators' hysteresis
parameters, the fault times and values, the adaptation gains and bounds, initial estimates,
epsilon, the dead zone, the tracking tolerance) is an array over the runs. Each sample follows
``core.simulator.simulate`` operation for operation (compute (23)/(27), update (28) with the
robust options, faults due at t_k, hysteresis (2) and failure map (4), RK4 of (1)); branches are
``np.where`` gates per run.

The metrics are accumulated online (memory O(runs), not O(runs x samples)): trapezoid sums for the
RMS of z1, running maxima, total variation, per-fault maxima and the last sample outside the
recovery band, the tracking window's maximum (``analysis.verdict.tracking_window_start`` /
``tracking_rule``: same window start and same rule), and for the bounded verdict
(``analysis.verdict.bounded_verdict``) the maximum |.| of every signal over the whole run and over
the two parts of the growth rule (the first three quarters and the last quarter of the part after
the last fault; one running maximum, restarted where each part begins). A run that diverges (a
state, command or estimate at or beyond the limit, or not finite) is finalised at that sample and
dropped from the arrays, so it neither slows the others nor produces warnings for them. A run's
row does not depend on the runs beside it (every operation is elementwise over the runs), so
batches can be cut and joined freely.

Where the engine differs from ``simulate`` (docs/campaigns.md, "Engine"): numpy's elementary
functions may differ from ``math``'s in the last bit, and sums are taken in another order, so the
numbers agree to rounding (tested to 1e-6 relative on bounded runs), not bit for bit; a bounded
run that chatters, whose trajectory hangs on the last bit, agreed in its verdicts in every such
row measured but not in its numbers (``simulate`` itself moves them as much when x0 moves by
1e-15). A plant step that overflows is taken as divergence at that sample (``simulate`` stops
there on the exception ``math`` raises); for a diverged run the last-quarter metrics are not
computed (NaN). Rows with communication faults (a link model with random losses per message) are
run by ``simulate`` itself (``run_reference``), one by one.
"""
from __future__ import annotations

import json
import math
import time as _time

import numpy as np
import sympy as sp

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.analysis.analyze import DEFAULT_BAND, fault_report
from hyst_adaptive.analysis.run import RunData
from hyst_adaptive.analysis.summary import summarize
from hyst_adaptive.analysis.verdict import (BOUND_LIMIT, GROWTH_FACTOR, GROWTH_FLOOR,
                                            TRACKING_MIN_SAMPLES, tracking_window_start,
                                            verdict_exit_status)
from hyst_adaptive.core.backstepping import BacksteppingDesign
from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.controller import LAWS
from hyst_adaptive.core.expressions import T, state_symbols
from hyst_adaptive.core.faultplan import activation_step
from hyst_adaptive.core.reference import Reference
from hyst_adaptive.core.simulator import simulate
from hyst_adaptive.core.timebase import step_time

__all__ = ["structure_key", "run_batch", "run_reference", "row_from_simulation", "metric_columns"]

#: the tracking window's tolerance on sample times (tracking_rule: t >= t_start - 1e-9)
_WINDOW_EPS = 1e-9


# ----------------------------------------------------------------------------- structure
def structure_key(sc: Scenario) -> str:
    """What runs must share to be advanced together (everything compiled into the functions,
    the sample grid, the gates that are on or off); a JSON string."""
    pl, c, rb = sc.plant, sc.controller, sc.controller.robust
    sw = rb.sigma_switch or {}
    pd = pl.to_dict()                 # the expressions as written (cheap; no sympy printing)
    h_n = (["auto", c.h_n["epsilon"], list(c.b_bounds), pd["delta"]]
           if isinstance(c.h_n, dict) else str(c.h_n))
    key = {
        "n": sc.n, "m": sc.m, "p": sc.p,
        "phi": pd["phi"], "phi0": pd["phi0"], "beta": pd["beta"],
        "disturbance": pd["disturbance"], "eta": pd["eta"], "reference": str(sc.reference),
        "dt": sc.simulation.dt, "steps": sc.simulation.steps,
        "substeps": sc.simulation.substeps,
        "K": list(c.K), "Gamma": [list(r) for r in c.Gamma], "h_n": h_n,
        "sign": c.sign.mode, "dead_zone_on": rb.dead_zone_on,
        "on": [rb.kappa_max is not None, rb.theta_bounds is not None,
               rb.kappa_bounds is not None, rb.D_max is not None,
               sw.get("theta_radius") is not None, sw.get("kappa_radius") is not None,
               sw.get("D_radius") is not None],
        "links": bool(sc.comm.faults),
    }
    return json.dumps(key, sort_keys=True)


class _Compiled:
    """The design, the plant and the reference of one structure, compiled for arrays."""

    def __init__(self, sc: Scenario):
        design = BacksteppingDesign(sc)
        self.design = design
        outputs = ([s.z for s in design.steps] + [design.alpha_smooth]
                   + list(design.steps[-1].tau) + design.beta_i + [design.beta, design.h_n])
        self.n_out = len(outputs)
        self.design_f = sp.lambdify(design.args, outputs, modules="numpy", cse=True)
        pl = sc.plant
        n, m, p = sc.n, sc.m, sc.p
        xs = state_symbols(n)
        us = [sp.Symbol(f"u{i}", real=True) for i in range(1, m + 1)]
        th = [sp.Symbol(f"theta{j}", real=True) for j in range(1, p + 1)]
        bs = [sp.Symbol(f"b{i}", real=True) for i in range(1, m + 1)]
        rhs = []
        for i in range(n):                              # eq. (1) with theta and b as arguments
            phi_theta = sum((e * t for e, t in zip(pl.phi_expr[i], th)), sp.Integer(0))
            if i < n - 1:
                rhs.append(xs[i + 1] + phi_theta)
            else:
                rhs.append(pl.phi0_expr + phi_theta
                           + sum(b * be * u for b, be, u in zip(bs, pl.beta_expr, us))
                           + pl.disturbance_expr + pl.eta_expr)
        self.plant_f = sp.lambdify([T, *xs, *us, *th, *bs], rhs, modules="numpy", cse=True)
        self.ref = Reference(sc.reference_expr, n)


_COMPILED: dict[str, _Compiled] = {}


def _compiled(sc: Scenario, key: str) -> _Compiled:
    c = _COMPILED.get(key)
    if c is None:
        c = _COMPILED[key] = _Compiled(sc)
    return c


def _rows(values, R, const=None):
    """Outputs of a lambdified function as (R,) float arrays (constants broadcast).

    ``const``: a dict keeping the array of each constant output (by position) from one sample
    to the next; the arrays are only read (every use makes a new array)."""
    out = []
    for i, v in enumerate(values):
        if isinstance(v, np.ndarray) and v.shape == (R,):
            out.append(v)
        elif isinstance(v, (int, float)):
            hit = const.get(i) if const is not None else None
            if hit is None or hit[0] != v or hit[1].shape[0] != R:
                hit = (v, np.full(R, float(v)))       # (np.broadcast_to costs 10x more)
                if const is not None:
                    const[i] = hit
            out.append(hit[1])
        else:
            out.append(np.broadcast_to(np.asarray(v, dtype=float), (R,)).copy())
    return out


def _switching_sigma(norm, radius, sigma0):
    """controller.switching_sigma per run."""
    return np.where(norm <= radius, 0.0,
                    np.where(norm <= 2.0 * radius, sigma0 * (norm / radius - 1.0), sigma0))


def metric_columns(sc: Scenario) -> list[str]:
    """The result columns of one row of this scenario's structure (besides the axes)."""
    cols = ["engine", "bounded", "tracks", "exit_status", "complete", "diverged_at", "growing",
            "rms_z1", "max_abs_z1", "rms_z1_last25", "max_abs_z1_last25",
            "tracking_max_abs_error", "tracking_window_start"]
    cols += [f"tv_uc{i + 1}_per_s" for i in range(sc.m)]
    cols += [f"tv_uc{i + 1}_per_s_last25" for i in range(sc.m)]
    for j in range(len(sc.faults)):
        cols += [f"fault{j}_t", f"fault{j}_max_abs_z1_after", f"fault{j}_recovery_s"]
    cols += ["final_" + nm for nm in _estimate_names(sc)]
    cols += [f"frozen_share_{law}" for law in LAWS] + [f"projected_share_{law}" for law in LAWS]
    return cols


def _estimate_names(sc: Scenario) -> list[str]:
    return ([f"theta_hat_{j}" for j in range(1, sc.p + 1)] + ["kappa_hat_1"]
            + [f"kappa_hat_2_{i}" for i in range(1, sc.m + 1)] + ["D_hat", "b_hat"])


# ----------------------------------------------------------------------------- reference path
def _num(v):
    return float("nan") if v is None else float(v)


def row_from_simulation(res, band: float = DEFAULT_BAND) -> dict:
    """The result row of one ``simulate`` result, through the analysis layer's own code
    (``summarize``, ``fault_report``): what the engine must reproduce, and the per-run path."""
    sc = res.scenario
    d = RunData.from_simulation(res)
    s = summarize(d)
    row = {"engine": "simulate", "bounded": bool(s["bounded"]), "tracks": s["tracks"],
           "exit_status": int(s["exit_status"]), "complete": bool(s["complete"]),
           "diverged_at": _num(s["diverged_at"]), "growing": ",".join(s["growing"]),
           "rms_z1": s["rms_z1"], "max_abs_z1": s["max_abs_z1"],
           "rms_z1_last25": s["rms_z1_last25"], "max_abs_z1_last25": s["max_abs_z1_last25"],
           "tracking_max_abs_error": _num(s["tracking"]["max_abs_error"]),
           "tracking_window_start": _num(s["tracking"]["window"][0])}
    if res.diverged_at is not None:
        # the engine does not compute these for a diverged run (docs/campaigns.md)
        row["rms_z1_last25"] = row["max_abs_z1_last25"] = float("nan")
    for i in range(sc.m):
        row[f"tv_uc{i + 1}_per_s"] = s["tv_uc_per_s"][i]
        row[f"tv_uc{i + 1}_per_s_last25"] = (float("nan") if res.diverged_at is not None
                                            else s["tv_uc_per_s_last25"][i])
    by_act = {f.actuator: j for j, f in enumerate(sc.faults)}
    for j in range(len(sc.faults)):
        row[f"fault{j}_t"] = row[f"fault{j}_max_abs_z1_after"] = float("nan")
        row[f"fault{j}_recovery_s"] = float("nan")
    fr = fault_report(d.t, d.z1, d.events, band, None)
    for f, ff in zip(s["faults"], fr):
        j = by_act[f["actuator"]]
        row[f"fault{j}_t"] = f["t"]
        row[f"fault{j}_max_abs_z1_after"] = _num(f["max_abs_z1_after"])
        row[f"fault{j}_recovery_s"] = _num(ff["recovery_time"])
    for nm, v in s["final_estimates"].items():
        row["final_" + nm] = float(v)
    ov = (s["adaptation"].get("overall") or {}) if s["adaptation"].get("recorded") else {}
    for law in LAWS:
        row[f"frozen_share_{law}"] = _num((ov.get(law) or {}).get("frozen"))
        row[f"projected_share_{law}"] = _num((ov.get(law) or {}).get("projected"))
    return row


def run_reference(sc: Scenario, band: float = DEFAULT_BAND) -> dict:
    """One row by ``simulate`` (rows the batch engine does not take: link faults)."""
    return row_from_simulation(simulate(sc), band)


# ----------------------------------------------------------------------------- batch engine
class _State:
    """Per-run arrays, the run axis last; ``keep`` drops the runs that finished."""

    def keep(self, idx):
        for k, v in list(vars(self).items()):
            if isinstance(v, np.ndarray) and v.ndim and v.shape[-1] == self.R:
                setattr(self, k, v[..., idx])
        self.R = int(idx.size)
        self.minima()

    def minima(self):
        """Earliest window starts over the runs: before them a sample needs no window test."""
        if self.R:
            self.t_start_min = float(self.t_start.min()) - _WINDOW_EPS
            self.w0_min = float(self.w0.min())


def _col(values, R):
    return np.asarray(values, dtype=float).reshape(R)


def run_batch(scenarios: list, band: float = DEFAULT_BAND, progress=None) -> list[dict]:
    """The result rows of ``scenarios`` (in order). Rows with link faults go through
    ``simulate``; the others are grouped by structure and run by the batch engine."""
    out: list = [None] * len(scenarios)
    groups: dict[str, list[int]] = {}
    for i, sc in enumerate(scenarios):
        if sc.comm.faults:
            out[i] = run_reference(sc, band)
            continue
        groups.setdefault(structure_key(sc), []).append(i)
    for key, idx in groups.items():
        rows = _run_group([scenarios[i] for i in idx], key, band)
        for i, r in zip(idx, rows):
            out[i] = r
    return out


def _run_group(scs: list, key: str, band: float) -> list[dict]:
    wall0 = _time.perf_counter()
    sc0 = scs[0]
    comp = _compiled(sc0, key)
    n, m, p = sc0.n, sc0.m, sc0.p
    sim = sc0.simulation
    N, dt, substeps = sim.steps, sim.dt, sim.substeps
    R0 = len(scs)
    c0, rb0 = sc0.controller, sc0.controller.robust
    sw0 = rb0.sigma_switch or {}
    mode = c0.sign.mode
    zn_only = rb0.dead_zone_on == "z_n" or n == 1
    norm_mode = rb0.dead_zone_on == "norm"
    on_kmax, on_thb, on_kb, on_Dmax = (rb0.kappa_max is not None, rb0.theta_bounds is not None,
                                       rb0.kappa_bounds is not None, rb0.D_max is not None)
    on_thr, on_kr, on_Dr = (sw0.get("theta_radius") is not None,
                            sw0.get("kappa_radius") is not None, sw0.get("D_radius") is not None)
    G = [list(map(float, row)) for row in c0.Gamma]          # the design's Gamma (structure)
    any_sigma = on_kr or any(sc.controller.robust.sigma != 0 for sc in scs)
    F = max(len(sc.faults) for sc in scs)
    BIG = N + 10                                             # "never" as a sample index
    s = _State()
    s.R = R0
    s.ids = np.arange(R0)
    s.x = np.array([sc.plant.x0 for sc in scs], dtype=float).T.copy()          # (n, R)
    s.th_true = np.array([sc.plant.theta for sc in scs], dtype=float).T.copy()  # (p, R)
    s.b_true = np.array([sc.plant.b for sc in scs], dtype=float).T.copy()       # (m, R)
    s.theta = np.array([sc.controller.theta_hat0 for sc in scs], dtype=float).T.copy()
    s.kappa = np.array([sc.controller.kappa_hat0 for sc in scs], dtype=float).T.copy()
    s.D = _col([sc.controller.D_hat0 for sc in scs], R0)
    s.b = _col([sc.controller.b_hat0 for sc in scs], R0)
    s.eta_d = _col([sc.controller.eta_d for sc in scs], R0)
    s.Gamma_b = _col([sc.controller.Gamma_b for sc in scs], R0)
    s.b_lo = _col([sc.controller.b_bounds[0] for sc in scs], R0)
    s.b_hi = _col([sc.controller.b_bounds[1] for sc in scs], R0)
    s.eps = _col([sc.controller.sign.epsilon for sc in scs], R0)
    Gk = np.array([sc.controller.Gamma_kappa for sc in scs], dtype=float)     # (R, q, q)
    s.Gk = np.transpose(Gk, (1, 2, 0)).copy()                                 # (q, q, R)
    gk_diag = bool(np.all(Gk * (1 - np.eye(m + 1))[None] == 0.0))
    if gk_diag:
        s.Gk_d = np.array([s.Gk[i, i] for i in range(m + 1)])                # (q, R)
    rbs = [sc.controller.robust for sc in scs]
    s.dz = _col([r.dead_zone for r in rbs], R0)
    s.dz_on = s.dz != 0
    any_dz = bool(s.dz_on.any())
    s.w = np.array([r.dead_zone_weights if r.dead_zone_weights is not None else [1.0] * n
                    for r in rbs], dtype=float).T.copy()
    s.sigma = _col([r.sigma for r in rbs], R0)
    if on_kmax:
        s.kmax = _col([r.kappa_max for r in rbs], R0)
    if on_thb:
        tb = np.array([r.theta_bounds for r in rbs], dtype=float)              # (R, p, 2)
        s.th_lo, s.th_hi = tb[:, :, 0].T.copy(), tb[:, :, 1].T.copy()
    if on_kb:
        kb = np.array([r.kappa_bounds for r in rbs], dtype=float)
        s.k_lo, s.k_hi = kb[:, :, 0].T.copy(), kb[:, :, 1].T.copy()
    if on_Dmax:
        s.Dmax = _col([r.D_max for r in rbs], R0)
    s.sigma0 = _col([(r.sigma_switch or {}).get("sigma0", 0.0) for r in rbs], R0)
    if on_thr:
        s.th_rad = _col([r.sigma_switch["theta_radius"] for r in rbs], R0)
    if on_kr:
        s.k_rad = _col([r.sigma_switch["kappa_radius"] for r in rbs], R0)
    if on_Dr:
        s.D_rad = _col([r.sigma_switch["D_radius"] for r in rbs], R0)
    acts = [sc.actuators for sc in scs]
    s.h_alpha = np.array([[a.alpha for a in aa] for aa in acts], dtype=float).T.copy()
    s.h_c = np.array([[a.c for a in aa] for aa in acts], dtype=float).T.copy()
    s.h_B1 = np.array([[a.B1 for a in aa] for aa in acts], dtype=float).T.copy()
    # sgn * (B1 - c) / alpha with sgn = +-1 is sgn * ((B1 - c) / alpha) exactly
    s.h_wmag = (s.h_B1 - s.h_c) / s.h_alpha
    s.h_nalpha = -s.h_alpha
    s.dt_eta = dt * s.eta_d
    s.dt_Gb = dt * s.Gamma_b
    s.h_uc = np.array([[a.uc0 for a in aa] for aa in acts], dtype=float).T.copy()
    s.h_v = np.array([[a.v0 for a in aa] for aa in acts], dtype=float).T.copy()
    s.rho = np.ones((m, R0))
    s.ustk = np.zeros((m, R0))
    # faults: activation sample of each scenario fault (first t_k >= t_f), per actuator too
    s.fk = np.full((max(F, 1), R0), BIG, dtype=np.int64)
    s.a_k = np.full((m, R0), BIG, dtype=np.int64)
    s.a_rho = np.ones((m, R0))
    s.a_us = np.zeros((m, R0))
    for r, sc in enumerate(scs):
        for j, f in enumerate(sc.faults):
            k = activation_step(f.time, dt)
            s.fk[j, r] = k
            s.a_k[f.actuator - 1, r] = k
            s.a_rho[f.actuator - 1, r] = f.rho
            s.a_us[f.actuator - 1, r] = f.u_stuck
    due_ks = {int(k) for k in s.a_k.ravel() if k <= N}      # samples at which a fault is due
    t_N = step_time(N, dt)
    tk = np.array([step_time(k, dt) for k in range(N + 1)])
    # per-fault windows (fault_windows over the faults that take effect by t_N, by time)
    s.w0 = np.full((max(F, 1), R0), np.inf)
    s.w1 = np.full((max(F, 1), R0), -np.inf)
    s.kend = np.full((max(F, 1), R0), -1, dtype=np.int64)
    tlf = np.zeros(R0)
    for r in range(R0):
        act = [j for j in range(F) if s.fk[j, r] <= N]
        order = sorted(act, key=lambda j: s.fk[j, r])             # stable: scenario order
        for pos, j in enumerate(order):
            s.w0[j, r] = step_time(int(s.fk[j, r]), dt)
            nxt = order[pos + 1] if pos + 1 < len(order) else None
            s.kend[j, r] = N if nxt is None else int(s.fk[nxt, r])
            s.w1[j, r] = step_time(int(s.kend[j, r]), dt)
        tlf[r] = max([step_time(int(s.fk[j, r]), dt) for j in act], default=0.0)
    # growth rule: the part after the last fault (from sample e0: the first t_k >= t_lf) and its
    # last quarter (from sample l0: the first t_k >= g_thr; metrics.growth_check). Its maxima
    # are kept in one running maximum, restarted where each part begins (e0, l0): cheaper than
    # two masked maxima per sample (numpy's where= over a broadcast mask costs 20x more)
    t0g = np.maximum(tlf, 0.0)
    g_thr = t_N - 0.25 * (t_N - t0g)
    s.e0 = np.searchsorted(tk, tlf, side="left").astype(np.int64)
    s.l0 = np.maximum(s.e0, np.searchsorted(tk, g_thr, side="left"))
    part_ks = {int(k) for k in np.concatenate([s.e0, s.l0])}
    # tracking window (tracking_window_start: settle after the last fault)
    s.tol = _col([sc.tracking.tolerance for sc in scs], R0)
    s.t_start = np.array([tracking_window_start(
        [step_time(int(s.fk[j, r]), dt) for j in range(F) if s.fk[j, r] <= N], [],
        scs[r].tracking.settle)[0] for r in range(R0)], dtype=float)
    s.minima()
    # accumulators
    q = p + m + 3
    S_sig = 2 * n + 3 * m + q
    s.acc_all = np.zeros(R0)
    s.acc_run = np.zeros((S_sig, R0))             # since e0 (before l0), since l0 (from l0)
    s.acc_early = np.zeros((S_sig, R0))           # over [e0, l0), filled at l0
    s.trap = np.zeros(R0)
    s.trap25 = np.zeros(R0)
    s.max_z1 = np.zeros(R0)
    s.max_z1_25 = np.zeros(R0)
    s.z1sq_prev = np.zeros(R0)
    s.tv = np.zeros((m, R0))
    s.tv25 = np.zeros((m, R0))
    s.uc_prev = np.zeros((m, R0))
    s.trk_max = np.zeros(R0)
    s.trk_n = np.zeros(R0, dtype=np.int64)
    s.f_max = np.full((max(F, 1), R0), -np.inf)
    s.f_n = np.zeros((max(F, 1), R0), dtype=np.int64)
    s.f_lastout = np.full((max(F, 1), R0), -1, dtype=np.int64)
    # frozen theta, frozen kappa (= D = b: one gate), projected theta, kappa, D, b
    s.cnt = np.zeros((6, R0), dtype=np.int64)
    k25 = next(k for k in range(N + 1) if step_time(k, dt) >= t_N - 0.25 * (t_N - 0.0))
    rows: list = [None] * R0
    const_law, const_plant = {}, {}
    ref = comp.ref
    design_f, plant_f = comp.design_f, comp.plant_f
    h = dt / substeps
    q_idx = n + 1 + p
    t_prev = 0.0

    def finish(mask, k, t, diverged):
        """Rows of the runs in ``mask`` (ended at sample k, time t)."""
        # the estimates the law used at sample k (SimResult.estimates[-1])
        s.est_pre = np.concatenate([th_pre, ka_pre, D_pre[None], b_pre[None]])
        for r in np.nonzero(mask)[0]:
            rows[s.ids[r]] = _row(s, r, k, t, diverged, N, dt, t_N, k25, F, band, m, p,
                                  sim.duration)

    with np.errstate(all="ignore"):
        for k in range(N + 1):
            R = s.R
            if R == 0:
                break
            t = step_time(k, dt)
            r_ref = ref(t)
            th_pre, ka_pre, D_pre, b_pre = s.theta, s.kappa, s.D, s.b
            # ---- the law: (7), (23), (27)
            out = _rows(design_f(*s.x, *s.theta, *r_ref), R, const_law)
            z = out[:n]
            alpha_s = out[n]
            tau = out[n + 1:q_idx]
            beta_i = out[q_idx:q_idx + m]
            beta, h_n = out[-2], out[-1]
            zn = z[-1]
            if mode == "tanh":
                sg = np.tanh(zn / s.eps)
            elif mode == "sat":
                sg = np.maximum(-1.0, np.minimum(1.0, zn / s.eps))
            else:
                sg = np.sign(zn)
            alpha = alpha_s - sg * (s.D + s.b * beta + h_n)                   # eq. (23)
            omega = [alpha, *beta_i]                                         # eq. (32)
            k_omega = s.kappa[0] * omega[0]
            for j in range(1, m + 1):
                k_omega = k_omega + s.kappa[j] * omega[j]
            uc = [k_omega / bi for bi in beta_i]                             # eq. (27)
            # ---- the update laws (28) with the robust options (controller.update)
            azn = np.abs(zn)
            if not any_dz:                    # no dead zone in any run: nothing is frozen
                f_th = f_zn = None
            elif zn_only:
                f_th = f_zn = s.dz_on & (azn <= s.dz)
            else:
                acc = s.w[0] * z[0] * z[0]
                for i in range(1, n):
                    acc = acc + s.w[i] * z[i] * z[i]
                f_th = s.dz_on & (np.sqrt(acc) <= s.dz)
                f_zn = f_th if norm_mode else (s.dz_on & (azn <= s.dz))
            upd = None if f_zn is None else ~f_zn
            if on_Dr:
                sD = _switching_sigma(s.D, s.D_rad, s.sigma0)
                D_new = np.where(sD != 0, s.D + dt * s.eta_d * (azn - sD * s.D),
                                 s.D + s.dt_eta * azn)
            else:
                D_new = s.D + s.dt_eta * azn
            p_D = None
            if on_Dmax:                       # clipped onto [0, D_max] (NaN counts as clipped)
                clipped = np.minimum(s.Dmax, np.maximum(0.0, D_new))
                p_D = clipped != D_new
                D_new = clipped
            sig = s.sigma
            if on_kr:
                kn = s.kappa[0] * s.kappa[0]
                for j in range(1, m + 1):
                    kn = kn + s.kappa[j] * s.kappa[j]
                sig = sig + _switching_sigma(np.sqrt(kn), s.k_rad, s.sigma0)
            if any_sigma:
                leak = sig != 0
                drive = [np.where(leak, w * zn + sig * kj, w * zn)
                         for w, kj in zip(omega, s.kappa)]
            else:                             # no leakage in any run: (28) as printed
                drive = np.array(omega) * zn
            if gk_diag:                       # all rows at once (the same operations)
                ka_new = s.kappa - dt * (s.Gk_d * np.asarray(drive))
            else:
                ka_new = np.empty_like(s.kappa)
                for i in range(m + 1):
                    acc = s.Gk[i, 0] * drive[0]
                    for j in range(1, m + 1):
                        acc = acc + s.Gk[i, j] * drive[j]
                    ka_new[i] = s.kappa[i] - dt * acc
            p_k = None
            if on_kb:
                clipped = np.minimum(np.maximum(ka_new, s.k_lo), s.k_hi)     # lo < hi
                p_k = (clipped != ka_new).any(axis=0)
                ka_new = clipped
            if on_kmax:
                kn = ka_new[0] * ka_new[0]
                for j in range(1, m + 1):
                    kn = kn + ka_new[j] * ka_new[j]
                norm = np.sqrt(kn)
                over = norm > s.kmax
                ka_new = np.where(over, ka_new * s.kmax / norm, ka_new)
                p_k = over if p_k is None else p_k | over
            th_new = np.empty_like(s.theta)
            if on_thr:
                tn = s.theta[0] * s.theta[0]
                for j in range(1, p):
                    tn = tn + s.theta[j] * s.theta[j]
                st = _switching_sigma(np.sqrt(tn), s.th_rad, s.sigma0)
                for i in range(p):
                    gth = G[i][0] * s.theta[0]
                    for j in range(1, p):
                        gth = gth + G[i][j] * s.theta[j]
                    th_new[i] = np.where(st != 0, s.theta[i] + dt * (tau[i] - st * gth),
                                         s.theta[i] + dt * tau[i])
            else:
                for i in range(p):
                    th_new[i] = s.theta[i] + dt * tau[i]
            p_th = None
            if on_thb:
                clipped = np.minimum(np.maximum(th_new, s.th_lo), s.th_hi)
                p_th = (clipped != th_new).any(axis=0)
                th_new = clipped
            b_new = s.b + s.dt_Gb * azn * beta
            clipped = np.minimum(s.b_hi, np.maximum(s.b_lo, b_new))
            p_b = clipped != b_new
            b_new = clipped
            # the gates and the counts of frozen and projected samples (options off: none)
            if upd is None:
                s.D, s.kappa, s.b, s.theta = D_new, ka_new, b_new, th_new
                counts = [None, None, p_th, p_k, p_D, p_b]
            else:
                s.D = np.where(upd, D_new, s.D)
                s.kappa = np.where(upd, ka_new, s.kappa)
                s.b = np.where(upd, b_new, s.b)
                s.theta = np.where(f_th, s.theta, th_new)
                counts = [f_th, f_zn, None if p_th is None else p_th & ~f_th,
                          None if p_k is None else p_k & upd,
                          None if p_D is None else p_D & upd, p_b & upd]
            for j, c in enumerate(counts):
                if c is not None:
                    s.cnt[j] += c
            # ---- faults due at t_k (first t_k >= t_f), hysteresis (2), failure map (4)
            if k in due_ks:
                due = s.a_k == k
                s.rho = np.where(due, s.a_rho, s.rho)
                s.ustk = np.where(due, s.a_us, s.ustk)
            ucs = np.array(uc)
            du = ucs - s.h_uc
            sgn = np.where(du > 0, 1.0, -1.0)
            w_inf = sgn * s.h_wmag
            w0 = s.h_v - s.h_c * s.h_uc
            v_new = np.where(du == 0.0, s.h_v, s.h_c * ucs + w_inf
                             + (w0 - w_inf) * np.exp(s.h_nalpha * np.abs(du)))
            fin = np.isfinite(ucs)
            if fin.all():
                s.h_v = v_new
                s.h_uc = ucs
                v_out = v_new
            else:                             # a command that is not finite is not applied
                s.h_v = np.where(fin, v_new, s.h_v)
                s.h_uc = np.where(fin, ucs, s.h_uc)
                v_out = np.where(fin, v_new, np.nan)
            u_out = s.rho * v_out + s.ustk                                   # eq. (4)
            # ---- online metrics of sample k
            z1 = z[0]
            az1 = np.abs(z1)
            z1sq = z1 * z1
            if k > 0:
                dk = t - t_prev
                d_trap = dk * (z1sq + s.z1sq_prev) / 2.0
                s.trap = s.trap + d_trap
                dtv = np.abs(ucs - s.uc_prev)
                s.tv = s.tv + dtv
                if k - 1 >= k25:
                    s.trap25 = s.trap25 + d_trap
                    s.tv25 = s.tv25 + dtv
            s.max_z1 = np.maximum(s.max_z1, az1)
            if k >= k25:
                s.max_z1_25 = np.maximum(s.max_z1_25, az1)
            s.z1sq_prev = z1sq
            s.uc_prev = ucs
            if t >= s.t_start_min:
                in_trk = t >= s.t_start - _WINDOW_EPS
                e_abs = np.abs(s.x[0] - r_ref[0])
                np.maximum(s.trk_max, e_abs, out=s.trk_max, where=in_trk)
                s.trk_n += in_trk
            if F and t >= s.w0_min:
                in_w = (t >= s.w0) & (t <= s.w1)
                np.maximum(s.f_max, az1, out=s.f_max, where=in_w)
                s.f_n += in_w
                np.copyto(s.f_lastout, k, where=in_w & (az1 > band))
            # every recorded signal of sample k: x, z, u_c, u, v, the estimates the law used
            buf = np.abs(np.concatenate([s.x, z, ucs, u_out, v_out, th_pre, ka_pre,
                                         D_pre[None], b_pre[None]]))
            s.acc_all = np.maximum(s.acc_all, buf.max(axis=0))
            if k in part_ks:                  # a part of the growth rule begins for some runs
                at_l0 = s.l0 == k
                early = at_l0 & (s.e0 < k)
                s.acc_early[:, early] = s.acc_run[:, early]
                restart = at_l0 | ((s.e0 == k) & (s.e0 < s.l0))
                s.acc_run[:, restart] = 0.0
            np.maximum(s.acc_run, buf, out=s.acc_run)
            # ---- divergence (simulator._bounded: x_k, u_c and the updated estimates)
            ok = (np.abs(np.concatenate([s.x, ucs, s.theta, s.kappa, s.D[None], s.b[None]]))
                  < BOUND_LIMIT).all(axis=0)
            if k == N:
                finish(ok, k, t, False)
                finish(~ok, k, t, True)
                break
            # ---- plant (1): RK4 with u_k held over the period
            x = list(s.x)
            u_l = list(u_out)
            th_l, b_l = list(s.th_true), list(s.b_true)
            for sub in range(substeps):
                ts = t + sub * h
                k1 = _rows(plant_f(ts, *x, *u_l, *th_l, *b_l), R, const_plant)
                k2 = _rows(plant_f(ts + h / 2, *[x[i] + h / 2 * k1[i] for i in range(n)],
                                   *u_l, *th_l, *b_l), R, const_plant)
                k3 = _rows(plant_f(ts + h / 2, *[x[i] + h / 2 * k2[i] for i in range(n)],
                                   *u_l, *th_l, *b_l), R, const_plant)
                k4 = _rows(plant_f(ts + h, *[x[i] + h * k3[i] for i in range(n)],
                                   *u_l, *th_l, *b_l), R, const_plant)
                x = [x[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(n)]
            x_new = np.array(x)
            # a plant step that overflows: simulate stops at t_k on math's exception
            ok &= np.isfinite(x_new).all(axis=0)
            s.x = x_new
            t_prev = t
            if not ok.all():
                finish(~ok, k, t, True)
                s.keep(np.nonzero(ok)[0])
    wall = _time.perf_counter() - wall0
    for r in rows:
        r["batch_wall_s"] = wall
    return rows


def _f(v) -> float:
    return float(v)


def _row(s: _State, r: int, k: int, t: float, diverged: bool, N, dt, t_N, k25, F, band, m, p,
         duration) -> dict:
    """One run's row from its accumulators (ended at sample k, time t)."""
    complete = (not diverged) and t >= duration - 1e-9
    finite_below = bool(s.acc_all[r] < BOUND_LIMIT)
    growing = []
    e0, l0 = int(s.e0[r]), int(s.l0[r])
    n_early = max(0, min(l0, k + 1) - e0)               # samples in [e0, l0) up to k
    n_last = max(0, k + 1 - l0)                         # samples in [l0, k]
    checked = n_early >= 20 and n_last >= 20
    if checked and not diverged:
        hi_last, hi_early = s.acc_run[:, r], s.acc_early[:, r]
        grow = hi_last > GROWTH_FACTOR * hi_early + GROWTH_FLOOR
        growing = [int(i) for i in np.nonzero(grow)[0]]
    bounded = finite_below and not diverged and not growing
    n_trk = int(s.trk_n[r])
    trk = float(s.trk_max[r])
    if not math.isfinite(trk):
        trk = float("inf")
    if not bounded:
        tracks = False
    elif n_trk >= TRACKING_MIN_SAMPLES:
        tracks = bool(trk <= s.tol[r])
    else:
        tracks = None
    t_end = t
    row = {"engine": "batch", "bounded": bool(bounded), "tracks": tracks,
           "exit_status": verdict_exit_status(bounded, tracks), "complete": bool(complete),
           "diverged_at": float(t) if diverged else float("nan"),
           "growing": ",".join(sorted(_signal_names(s, m, p)[i] for i in growing)),
           "rms_z1": (math.sqrt(s.trap[r] / t_end) if k > 0 else math.sqrt(s.z1sq_prev[r])),
           "max_abs_z1": _f(s.max_z1[r]),
           "rms_z1_last25": float("nan"), "max_abs_z1_last25": float("nan"),
           "tracking_max_abs_error": trk if n_trk else float("nan"),
           "tracking_window_start": _f(s.t_start[r])}
    span25 = t_N - step_time(k25, dt)
    if not diverged:
        row["rms_z1_last25"] = (math.sqrt(s.trap25[r] / span25) if span25 > 0
                                else math.sqrt(s.z1sq_prev[r]))
        row["max_abs_z1_last25"] = _f(s.max_z1_25[r])
    for i in range(m):
        row[f"tv_uc{i + 1}_per_s"] = _f(s.tv[i, r] / t_end) if t_end > 0 else 0.0
        row[f"tv_uc{i + 1}_per_s_last25"] = (float("nan") if diverged else
                                             (_f(s.tv25[i, r] / span25) if span25 > 0 else 0.0))
    for j in range(F):
        fk = int(s.fk[j, r])
        active = fk <= k
        row[f"fault{j}_t"] = step_time(fk, dt) if active else float("nan")
        if not active or s.f_n[j, r] == 0:
            row[f"fault{j}_max_abs_z1_after"] = float("nan")
            row[f"fault{j}_recovery_s"] = float("nan")
            continue
        row[f"fault{j}_max_abs_z1_after"] = _f(s.f_max[j, r])
        lo = int(s.f_lastout[j, r])
        kend = min(int(s.kend[j, r]), k)
        if lo < 0:
            rec = 0.0
        elif lo >= kend:
            rec = float("nan")                        # outside the band at the window's end
        else:
            rec = step_time(lo + 1, dt) - step_time(fk, dt)
        row[f"fault{j}_recovery_s"] = rec
    names = _estimate_names_pm(p, m)
    for nm, v in zip(names, s.est_pre[:, r]):
        row["final_" + nm] = _f(v)
    samples = k + 1
    for j, law in enumerate(LAWS):
        row[f"frozen_share_{law}"] = s.cnt[min(j, 1), r] / samples
        row[f"projected_share_{law}"] = s.cnt[2 + j, r] / samples
    return row


def _estimate_names_pm(p, m):
    return ([f"theta_hat_{j}" for j in range(1, p + 1)] + ["kappa_hat_1"]
            + [f"kappa_hat_2_{i}" for i in range(1, m + 1)] + ["D_hat", "b_hat"])


def _signal_names(s: _State, m: int, p: int) -> list[str]:
    n = s.x.shape[0]
    return ([f"x{i + 1}" for i in range(n)] + [f"z{i + 1}" for i in range(n)]
            + [f"uc{i + 1}" for i in range(m)] + [f"u{i + 1}" for i in range(m)]
            + [f"v{i + 1}" for i in range(m)] + _estimate_names_pm(p, m))
