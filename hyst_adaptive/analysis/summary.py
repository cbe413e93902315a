"""The run summary printed by ``simulate`` (and later by ``launch``)."""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis.metrics import (fault_windows, growth_check, last_fraction, max_abs, rms,
                      total_variation_per_s)

__all__ = ["summarize", "format_summary"]


def summarize(t, z1, uc, estimates, estimate_names, events, diverged_at=None,
              duration=None) -> dict:
    """Numbers for the summary of one run (all plain floats / lists, JSON-ready)."""
    t = np.asarray(t, dtype=float)
    z1 = np.asarray(z1, dtype=float)
    uc = np.asarray(uc, dtype=float).reshape(len(t), -1)
    last = last_fraction(t)
    faults = []
    for (t0, t1), ev in zip(fault_windows(float(t[-1]), [e["t"] for e in events]),
                            sorted(events, key=lambda e: e["t"])):
        sel = (t >= t0) & (t <= t1)
        faults.append({"t": float(ev["t"]), "actuator": int(ev["actuator"]), "kind": ev["kind"],
                       "value": float(ev["value"]), "source": ev.get("source", "schedule"),
                       "max_abs_z1_after": max_abs(z1[sel]) if sel.any() else None})
    est = np.asarray(estimates, dtype=float)
    finite = bool(np.all(np.isfinite(z1)) and np.all(np.isfinite(uc)) and np.all(np.isfinite(est)))
    # same growth rule as `analyze` (metrics.growth_check), on the signals simulate has
    signals = {"z1": z1, **{f"uc{i + 1}": uc[:, i] for i in range(uc.shape[1])},
               **{nm: est[:, j] for j, nm in enumerate(estimate_names)}}
    growth = growth_check(t, signals, max([e["t"] for e in events], default=float(t[0])))
    return {
        "t_end": float(t[-1]), "samples": int(len(t)),
        "complete": bool(diverged_at is None and (duration is None or t[-1] >= duration - 1e-9)),
        "bounded": bool(diverged_at is None and finite and not growth["growing"]),
        "finite_and_below_limit": bool(diverged_at is None and finite),
        "growing": sorted(growth["growing"]), "diverged_at": diverged_at,
        "rms_z1": rms(z1, t), "max_abs_z1": max_abs(z1),
        "rms_z1_last25": rms(z1[last], t[last]), "max_abs_z1_last25": max_abs(z1[last]),
        "tv_uc_per_s": [total_variation_per_s(uc[:, i], t) for i in range(uc.shape[1])],
        "tv_uc_per_s_last25": [total_variation_per_s(uc[last, i], t[last])
                               for i in range(uc.shape[1])],
        "faults": faults,
        "final_estimates": dict(zip(estimate_names, est[-1].tolist())) if len(est) else {},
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
    lines.append(f"  |z1| whole run : rms {s['rms_z1']:.3e}   max {s['max_abs_z1']:.3e}")
    lines.append(f"  |z1| last 25%  : rms {s['rms_z1_last25']:.3e}   max {s['max_abs_z1_last25']:.3e}")
    tv = "  ".join(f"uc{i + 1} {v:.3g}" for i, v in enumerate(s["tv_uc_per_s"]))
    tvq = "  ".join(f"uc{i + 1} {v:.3g}" for i, v in enumerate(s["tv_uc_per_s_last25"]))
    lines.append(f"  TV(uc)/s       : {tv}   (last 25%: {tvq})")
    for f in s["faults"]:
        what = f"stuck at {f['value']:g}" if f["kind"] == "stuck" else f"rho = {f['value']:g}"
        mz = "n/a" if f["max_abs_z1_after"] is None else f"{f['max_abs_z1_after']:.3e}"
        lines.append(f"  fault t={f['t']:<7.4g}: actuator {f['actuator']} {what} ({f['source']});"
                     f" max |z1| after: {mz}")
    for link, row in (s.get("links") or {}).items():
        lines.append(f"  link           : {link}: {row['faults']} fault(s); input held "
                     f"{row['held_s']:.4g} s, safe command {row['safe_s']:.4g} s")
    est = "  ".join(f"{k} {v:.4g}" for k, v in s["final_estimates"].items())
    lines.append(f"  final estimates: {est}")
    return "\n".join(lines)
