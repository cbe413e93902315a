"""Theorem 1 checked on a run: the Lyapunov function (29) rebuilt from the signals must not rise
inside an interval between failures (docs/analysis.md, "Theorem check")."""
from __future__ import annotations

import dataclasses

import numpy as np

from hyst_adaptive.analysis.drops import drop_report_counts
from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.analysis.run import RunData, missing_in_gaps
from hyst_adaptive.record import TOPIC_FAULT_EVENTS

__all__ = ["THEOREM_RTOL", "THEOREM_ATOL", "theorem_check"]

#: theorem check: inside an interval between failures W = V + int sum K z^2 may rise (above its
#: running minimum) by at most THEOREM_ATOL + THEOREM_RTOL * |W(T_j)|: the absolute part (in units
#: of V; 1e-3 is the V of a z1 of 0.045) absorbs sampling and forward-Euler effects, the relative
#: part only round-off on the large constant terms (D_tilde^2 / (2 eta_d) dominates V here)
THEOREM_RTOL = 1e-6
THEOREM_ATOL = 1e-3


def theorem_check(d: RunData, rtol: float = THEOREM_RTOL, atol: float = THEOREM_ATOL):
    from hyst_adaptive.core.lyapunov import lyapunov_trace
    sc = d.scenario
    evs = [e for e in d.events if "rho" in e and "u_stuck" in e and "actuator" in e]
    if len(evs) != len(d.events):
        return {"checked": False, "reason": "fault events lack rho/u_stuck", "holds": None}, None
    repairs = [e for e in evs if e.get("kind") == "repair"]
    if repairs:
        # (29) and (32) assume an actuator never returns to normal (Remark 2)
        return {"checked": False, "holds": None,
                "reason": f"{len(repairs)} test-rig repair(s) (first at t = "
                          f"{repairs[0]['t']:g} s): outside the paper's failure model "
                          f"(Remark 2), so Theorem 1 does not apply"}, None
    lost = (drop_report_counts(d) or {}).get(TOPIC_FAULT_EVENTS, 0)
    if lost:
        # the failure times and kappa, S of (32) come from the events: V would be wrong
        return {"checked": False, "holds": None,
                "reason": f"the recorder dropped {lost} message(s) of {TOPIC_FAULT_EVENTS} "
                          f"(end record): failure times and ideal kappa unknown"}, None
    tr = lyapunov_trace(sc, d.t, d.z, d.est, evs)
    steps = d.gap_steps
    skipped = np.zeros(0)
    if steps.size:
        # do not integrate sum K z^2 across a gap (its samples are missing): W then holds
        # V + the integral over the gap-free steps only. Theorem 1 makes the true W and this
        # one non-increasing alike (the left-out part is >= 0), so a rise of it is a rise; a
        # true rise can be hidden by at most the left-out integral (listed per interval)
        K = np.array(sc.controller.K)
        q = np.sum(K * d.z * d.z, axis=1)
        inc = 0.5 * (q[1:] + q[:-1]) * np.diff(d.t)
        skipped = np.zeros_like(inc)
        skipped[steps] = inc[steps]               # trapezoid estimate of what is left out
        inc[steps] = 0.0
        tr = dataclasses.replace(tr, W=tr.V + np.concatenate([[0.0], np.cumsum(inc)]))
    sign = sc.controller.sign
    intervals, violations = [], []
    for j, (t0, t1, _rise) in enumerate(tr.intervals):
        # the samples of interval j as lyapunov_trace took them: t in [T_j, T_j+1)
        last_iv = j == len(tr.intervals) - 1
        sel = (tr.t >= t0 - 1e-12) & ((tr.t <= t1 + 1e-12) if last_iv else (tr.t < t1 - 1e-12))
        w = tr.W[sel]
        w0 = float(w[0]) if w.size else float("nan")
        tol = atol + rtol * abs(w0)
        t_rise, rise = None, float("nan")
        if w.size:
            up = w - np.minimum.accumulate(w)
            rise = float(np.max(up))
            if np.all(np.isfinite(w)):
                t_rise = float(tr.t[sel][int(np.argmax(up))])
        row = {"t_start": t0, "t_end": t1, "W_start": json_float(w0), "max_increase": json_float(rise),
               "t_of_max_increase": t_rise, "tolerance": json_float(tol), "within": bool(rise <= tol)}
        if steps.size:
            idx = np.nonzero(sel)[0]
            # gap steps with both ends in this interval (a gap over a failure time is the
            # jump between two intervals and is not checked at all)
            inside = steps[(steps >= idx[0]) & (steps + 1 <= idx[-1])] if idx.size else steps[:0]
            row["spans_gap"] = bool(inside.size)
            row["gaps"] = int(inside.size)
            row["missing_samples"] = missing_in_gaps(d.t, inside, d.dt)
            row["largest_gap_s"] = json_float(np.max(d.t[inside + 1] - d.t[inside])
                                      if inside.size else 0.0)
            row["integral_not_integrated"] = json_float(np.sum(skipped[inside]))
        intervals.append(row)
        if not rise <= tol:
            violations.append(row)
    ideal = sign.mode == "sign"
    note = ("Theorem 1 assumes ideal (continuous-time) sign switching; "
            + ("this run uses the paper-exact sign, but sampled at dt = "
               f"{d.dt:g} s it chatters (and kappa_hat drifts), so W can rise: a rise is "
               "reported, not treated as a failure."
               if ideal else
               f"this run uses a {sign.mode} boundary layer (epsilon = {sign.epsilon:g}), for "
               "which the monotone decrease holds only up to O(epsilon): a rise is reported, "
               "not treated as a failure."))
    out_gaps = None
    if steps.size:
        out_gaps = {"count": int(steps.size),
                    "missing_samples": missing_in_gaps(d.t, steps, d.dt),
                    "intervals_spanning_gaps": sum(1 for r in intervals if r.get("spans_gap")),
                    "rule": "sum K z^2 is not integrated across a gap (its samples are "
                            "missing): W = V + the integral over the gap-free steps, which "
                            "Theorem 1 makes non-increasing as well, so across a gap only the "
                            "change of V counts; a rise of the true W of up to "
                            "integral_not_integrated (trapezoid estimate) can be hidden"}
        note += (f" The grid has {steps.size} gap(s) ({out_gaps['missing_samples']} samples "
                 f"missing): the integral is not taken across them (see 'gaps').")
    return {"checked": True, "holds": not violations, "rtol": rtol, "atol": atol,
            "gaps": out_gaps,
            "tolerance_rule": f"max rise of W = V + int sum K z^2 above its running minimum "
                              f"within an interval between failures <= {atol:g} + {rtol:g} * "
                              f"|W(T_j)|",
            "sign_mode": sign.mode, "epsilon": sign.epsilon, "D_bound": json_float(tr.D),
            "V_start": json_float(tr.V[0]), "V_end": json_float(tr.V[-1]), "V_max": json_float(tr.V.max()),
            "intervals": intervals, "violations": violations, "note": note}, tr
