"""Control analysis of one recording: metrics, fault windows, estimates, verdicts, timing.

Everything is computed from the recording alone (signals, fault events, and the resolved scenario
in the MCAP metadata). docs/analysis.md has the JSON schema and the rules used.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.analysis.deadlines import deadline_report
from hyst_adaptive.analysis.drops import drop_report
from hyst_adaptive.analysis.links import link_report
from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.analysis.run import RunData, load_run
from hyst_adaptive.analysis.theorem import THEOREM_ATOL, THEOREM_RTOL, theorem_check
from hyst_adaptive.analysis.timing import timing_report
from hyst_adaptive.analysis.summary import summarize
from hyst_adaptive.record import TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR, actuator_topic

__all__ = ["SCHEMA_VERSION", "DEFAULT_BAND", "analyze_run", "analyze_file", "fault_report",
           "estimate_report"]

#: version of the JSON document written by ``analyze --json`` (docs/analysis.md, "JSON schema")
SCHEMA_VERSION = "1"
#: default band for recovery times: |z1| <= DEFAULT_BAND
DEFAULT_BAND = 0.02


def fault_report(t, z1, events, band: float, window: float | None) -> list[dict]:
    out = []
    if t.size == 0:
        return out
    wins = M.fault_windows(float(t[-1]), [e["t"] for e in events], window)
    for (t0, t1), ev in zip(wins, events):
        sel = (t >= t0) & (t <= t1)
        out.append({
            "t": float(ev["t"]), "actuator": int(ev.get("actuator", 0)),
            "kind": ev.get("kind"), "value": json_float(ev.get("value")),
            "rho": json_float(ev.get("rho")), "u_stuck": json_float(ev.get("u_stuck")),
            "source": ev.get("source", "schedule"),
            "requested_time": json_float(ev.get("requested_time")),
            "window": [float(t0), float(t1)],
            "max_abs_z1_window": json_float(M.max_abs(z1[sel])) if sel.any() else None,
            "recovery_time": json_float(M.recovery_time(t, z1, t0, band, t1)),
        })
    return out


def estimate_report(d: RunData) -> dict:
    # the estimates' own samples (not the grid): a z or u_c message dropped by the recorder
    # does not move the final value or hide a sample of b_hat
    t, est = d.own[TOPIC_ESTIMATES]
    names = d.estimate_names
    ctrl = d.scenario.controller
    lo, hi = ctrl.b_bounds
    out = {"final_estimates": dict(zip(names, [json_float(v) for v in est[-1]]))}
    if "b_hat" in names:
        b = est[:, names.index("b_hat")]
        tol = 1e-12 * max(1.0, abs(hi))
        out["b_hat_bounds"] = [lo, hi]
        out["b_hat_within_bounds"] = bool(np.all((b >= lo - tol) & (b <= hi + tol)))
        out["b_hat_range"] = [json_float(np.nanmin(b)), json_float(np.nanmax(b))]
        # b_hat' = Gamma_b |z_n| beta(x) >= 0, so only the upper bound can clip; inside the dead
        # zone the law does not adapt and the projection is not active. Needs b_hat and z_n of
        # one sample: on the grid
        bg = d.est[:, names.index("b_hat")]
        zn = np.abs(d.z[:, -1])
        active = (bg >= hi - tol) & (zn > ctrl.robust.dead_zone)
        out["projection_active_share"] = json_float(active.mean())
    last = M.last_fraction(t)
    t_last = t[last]
    growth, rate = {}, {}
    for j, nm in enumerate(names):
        if nm.startswith("kappa_hat"):
            col = est[last, j]
            g = float(col[-1] - col[0]) if col.size else float("nan")
            span = float(t_last[-1] - t_last[0]) if t_last.size > 1 else float("nan")
            growth[nm] = json_float(g)
            rate[nm] = json_float(g / span) if span and span > 0 else None
    out["kappa_hat_growth_last25"] = growth
    out["kappa_hat_growth_rate_last25"] = rate
    out["kappa_hat_norm_final"] = json_float(np.linalg.norm(
        [est[-1, j] for j, nm in enumerate(names) if nm.startswith("kappa_hat")]))
    return out


# ----------------------------------------------------------------------------- one run
def analyze_run(d: RunData, band: float = DEFAULT_BAND, window: float | None = None,
                theorem_rtol: float = THEOREM_RTOL, theorem_atol: float = THEOREM_ATOL,
                keep_trace: bool = False, tracking_tol: float | None = None,
                tracking_settle: float | None = None) -> dict:
    rec, sc = d.rec, d.scenario
    t = d.t
    # each signal's metrics on its own topic's samples (by stamp): a message dropped on
    # another topic does not remove a sample from them
    tz, zz = d.own[TOPIC_TRACKING_ERROR]
    z1 = zz[:, 0]
    tu, uc = d.own[TOPIC_COMMAND]
    last = M.last_fraction(tz)
    end = rec.end
    # the headline numbers and verdicts, as simulate prints
    s = summarize(d, tracking_tol, tracking_settle)
    duration = sc.simulation.duration
    complete = bool(end is not None and end.get("complete", "true") == "true"
                    and not rec.truncated and d.t_last_controller >= duration - 1e-9)
    r = {
        "file": str(rec.path), "name": sc.name, "source": d.meta.get("source"),
        "mode": d.meta.get("mode"), "format_version": d.meta.get("format_version"),
        "tool_version": d.meta.get("tool_version"), "created": d.meta.get("created"),
        "n": d.n, "m": d.m, "p": d.p, "dt": d.dt,
        "sign": sc.controller.sign.to_dict(), "duration_configured": duration,
        "complete": complete, "clean_finish": end is not None, "end_metadata": end,
        "truncated": rec.truncated, "truncation": rec.truncation,
        "messages": rec.message_count, "file_size": rec.file_size,
        "samples": int(t.size), "t_start": float(t[0]), "t_end": float(t[-1]),
        "alignment": d.alignment,
        "rms_z1": json_float(s["rms_z1"]), "iae_z1": json_float(M.iae(z1, tz)),
        "ise_z1": json_float(M.ise(z1, tz)), "max_abs_z1": json_float(s["max_abs_z1"]),
        "rms_z1_last25": json_float(s["rms_z1_last25"]),
        "iae_z1_last25": json_float(M.iae(z1[last], tz[last])),
        "ise_z1_last25": json_float(M.ise(z1[last], tz[last])),
        "max_abs_z1_last25": json_float(s["max_abs_z1_last25"]),
        "band": band, "window": window,
        "faults": fault_report(tz, z1, d.events, band, window),
        "tv_uc_per_s": [json_float(v) for v in s["tv_uc_per_s"]],
        "tv_uc_per_s_last25": [json_float(v) for v in s["tv_uc_per_s_last25"]],
        "effort_uc": [json_float(M.effort(uc[:, i], tu)) for i in range(d.m)],
        "max_abs_uc": [json_float(M.max_abs(uc[:, i])) for i in range(d.m)],
        "max_abs_u": [json_float(M.max_abs(d.own[actuator_topic(i + 1)][1][
            :, d.names[actuator_topic(i + 1)].index("u")])) if "u" in d.names[
                actuator_topic(i + 1)] else None for i in range(d.m)],
        "drops": drop_report(d),
    }
    r.update(estimate_report(d))
    bv = s["verdict"]
    th, trace = theorem_check(d, rtol=theorem_rtol, atol=theorem_atol)
    r["bounded"] = bv["bounded"]
    r["tracks"] = s["tracks"]
    r["exit_status"] = s["exit_status"]
    r["theorem_holds"] = th.get("holds")
    r["verdicts"] = {"bounded": bv, "tracking": s["tracking"], "theorem": th}
    r["adaptation"] = s["adaptation"]
    r["timing"] = timing_report(rec, d.dt)
    r["deadlines"] = deadline_report(rec)
    r["links"] = link_report(d)
    if keep_trace:
        r["_trace"] = trace
    return r


def analyze_file(path, band: float = DEFAULT_BAND, window: float | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 theorem_rtol: float = THEOREM_RTOL, theorem_atol: float = THEOREM_ATOL,
                 keep: bool = False, tracking_tol: float | None = None,
                 tracking_settle: float | None = None):
    """Analyse one recording; returns the run dict (and the RunData if ``keep``)."""
    t0 = time.perf_counter()
    d = load_run(path, progress=progress)
    t1 = time.perf_counter()
    r = analyze_run(d, band=band, window=window, theorem_rtol=theorem_rtol,
                    theorem_atol=theorem_atol, keep_trace=keep, tracking_tol=tracking_tol,
                    tracking_settle=tracking_settle)
    r["analysis_wall_s"] = {"read": t1 - t0, "metrics": time.perf_counter() - t1}
    return (r, d) if keep else r
