"""The run summary: the headline numbers and the verdict, one code for every way a run is made.

``summarize(run)`` takes a ``RunData`` (``RunData.from_simulation`` for ``simulate``,
``load_run`` for a recording from ``launch`` or any other source) and returns the numbers that
``simulate`` and ``launch`` print and ``analyze`` reports: RMS and max |z1| over the run and its
last quarter, total variation of each u_ci per second, max |z1| after each fault, the final
estimates, the "bounded" verdict (``verdict.bounded_verdict``), the "tracks" verdict
(``verdict.tracking_verdict``) and the exit status they give (``verdict.verdict_exit_status``).
"""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis.adaptation import adaptation_report, format_adaptation
from hyst_adaptive.analysis.metrics import (fault_windows, last_fraction, max_abs, rms,
                                            total_variation_rate)
from hyst_adaptive.analysis.run import GAP_FACTOR, RunData
from hyst_adaptive.analysis.verdict import bounded_verdict, tracking_verdict, verdict_exit_status
from hyst_adaptive.record import TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_TRACKING_ERROR

__all__ = ["summarize", "format_summary", "format_tracking"]


def format_tracking(tr: dict) -> str:
    """One line: yes / NO / not judged, with the numbers against the tolerance."""
    w0 = tr["window"][0]
    nums = ""
    if tr.get("max_abs_error") is not None and w0 is not None:
        nums = (f"max |{tr.get('signal', 'y - y_r')}| {tr['max_abs_error']:.3e}, rms "
                f"{tr['rms_error']:.3e} after t = {w0:.4g} s, tolerance {tr['tolerance']:g}")
    if tr["tracks"] is None:
        return f"not judged ({tr['reason']})"
    if tr["tracks"]:
        return f"yes ({nums})"
    return f"NO ({tr['reason']}{'; ' + nums if nums and 'exceeds' not in tr['reason'] else ''})"


def summarize(d: RunData, tracking_tol: float | None = None,
              tracking_settle: float | None = None) -> dict:
    """Numbers for the summary of one run (all plain floats / lists, JSON-ready, but for the
    ``verdict`` dict). Each signal's numbers come from its own topic's samples.
    ``tracking_tol`` / ``tracking_settle`` override the scenario's ``tracking`` section."""
    tz, zz = d.own[TOPIC_TRACKING_ERROR]
    z1 = zz[:, 0]
    tu, uc = d.own[TOPIC_COMMAND]
    _te, est = d.own[TOPIC_ESTIMATES]
    last, last_u = last_fraction(tz), last_fraction(tu)
    faults = []
    for (t0, t1), ev in zip(fault_windows(float(tz[-1]), [e["t"] for e in d.events]),
                            d.events):
        sel = (tz >= t0) & (tz <= t1)
        faults.append({"t": float(ev["t"]), "actuator": int(ev["actuator"]), "kind": ev["kind"],
                       "value": float(ev["value"]), "source": ev.get("source", "schedule"),
                       "max_abs_z1_after": max_abs(z1[sel]) if sel.any() else None})
    verdict = bounded_verdict(d)
    tracking = tracking_verdict(d, verdict["bounded"], tracking_tol, tracking_settle)
    duration = d.scenario.simulation.duration
    diverged_at = verdict["diverged_at"]
    t_end = float(d.t[-1])
    return {
        "t_end": t_end, "samples": int(d.t.size),
        "complete": bool(diverged_at is None and not verdict["marked_diverged"]
                         and d.t_last_controller >= duration - 1e-9),
        "bounded": verdict["bounded"],
        "finite_and_below_limit": verdict["finite_and_below_limit"],
        "growing": sorted(verdict["growing"]), "diverged_at": diverged_at,
        "rms_z1": rms(z1, tz), "max_abs_z1": max_abs(z1),
        "rms_z1_last25": rms(z1[last], tz[last]), "max_abs_z1_last25": max_abs(z1[last]),
        "tv_uc_per_s": [total_variation_rate(uc[:, i], tu, d.dt, GAP_FACTOR)
                        for i in range(uc.shape[1])],
        "tv_uc_per_s_last25": [total_variation_rate(uc[last_u, i], tu[last_u], d.dt, GAP_FACTOR)
                               for i in range(uc.shape[1])],
        "faults": faults,
        "final_estimates": dict(zip(d.estimate_names, np.asarray(est[-1]).tolist()))
        if len(est) else {},
        "verdict": verdict,
        "tracks": tracking["tracks"], "tracking": tracking,
        "adaptation": adaptation_report(d, tracking["tolerance"]),
        "exit_status": verdict_exit_status(verdict["bounded"], tracking["tracks"]),
    }


def format_summary(s: dict, title: str = "") -> str:
    lines = []
    if title:
        lines.append(title)
    status = "complete" if s["complete"] else (
        f"DIVERGED at t = {s['diverged_at']:.4g} s" if s["diverged_at"] is not None
        else f"stopped at t = {s['t_end']:.4g} s")
    lines.append(f"  run            : {s['samples']} samples to t = {s['t_end']:.4g} s, {status}")
    why = ""
    if not s["bounded"] and s.get("growing"):
        why = f" (growing over the last quarter: {', '.join(s['growing'])})"
    lines.append(f"  bounded        : {'yes' if s['bounded'] else 'NO'}{why}")
    tr = s.get("tracking")
    if tr is not None:
        lines.append(f"  tracks         : {format_tracking(tr)}")
    lines.append(f"  |z1| whole run : rms {s['rms_z1']:.3e}   max {s['max_abs_z1']:.3e}")
    lines.append(f"  |z1| last 25%  : rms {s['rms_z1_last25']:.3e}   max {s['max_abs_z1_last25']:.3e}")
    tv = "  ".join(f"uc{i + 1} {v:.3g}" for i, v in enumerate(s["tv_uc_per_s"]))
    tvq = "  ".join(f"uc{i + 1} {v:.3g}" for i, v in enumerate(s["tv_uc_per_s_last25"]))
    lines.append(f"  TV(uc)/s       : {tv}   (last 25%: {tvq})")
    for f in s["faults"]:
        what = (f"stuck at {f['value']:g}" if f["kind"] == "stuck" else
                "repaired (test rig)" if f["kind"] == "repair" else f"rho = {f['value']:g}")
        mz = "n/a" if f["max_abs_z1_after"] is None else f"{f['max_abs_z1_after']:.3e}"
        lines.append(f"  fault t={f['t']:<7.4g}: actuator {f['actuator']} {what} ({f['source']});"
                     f" max |z1| after: {mz}")
    for link, row in (s.get("links") or {}).items():
        lines.append(f"  link           : {link}: {row['faults']} fault(s); input held "
                     f"{row['held_s']:.4g} s, safe command {row['safe_s']:.4g} s")
    est = "  ".join(f"{k} {v:.4g}" for k, v in s["final_estimates"].items())
    lines.append(f"  final estimates: {est}")
    ad = s.get("adaptation")
    if ad is not None and ad.get("recorded"):
        lines.append(f"  adaptation     : {format_adaptation(ad)}")
        for w in ad["warnings"]:
            lines.append(f"  WARNING        : {w}")
    return "\n".join(lines)
