"""Adaptation activity of a run: per update law of (28), how often it was frozen (dead zone,
stale input), projected onto a bound or leaking (sigma), over the run and per fault interval,
and a warning for every interval through most of which a law was frozen while the plant was not
tracking (docs/analysis.md, "Adaptation activity").

The flags come from ``/controller/adaptation`` (``simulate``'s ``SimResult.adaptation``), one set
per sample: the update at t_k. Recordings made before that topic existed report
``recorded: false``.
"""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.core.controller import LAWS

__all__ = ["FROZEN_WARNING_SHARE", "adaptation_report", "format_adaptation"]

#: warn when a law was frozen while |y - y_r| > tolerance on more than this share of an
#: interval's samples ("through most of the interval")
FROZEN_WARNING_SHARE = 0.5
#: intervals shorter than this many samples are reported but not warned about
MIN_INTERVAL_SAMPLES = 20


def _share(mask) -> float | None:
    return json_float(float(np.mean(mask))) if mask.size else None


def _law_shares(a: dict, sel) -> dict:
    out = {}
    for law in LAWS:
        out[law] = {kind: _share(a[f"{law}_{kind}"][sel]) for kind in
                    ("frozen", "projected", "sigma") if f"{law}_{kind}" in a}
    if "stale" in a:
        out["stale"] = _share(a["stale"][sel])
    return out


def adaptation_report(d, tolerance: float) -> dict:
    """``recorded``, ``overall`` {law: {frozen, projected, sigma}} shares of the samples, and per
    interval between actuator failures (``intervals``: t_start, t_end, samples, the share with
    |y - y_r| > tolerance, the per-law shares, ``frozen_off_track`` {law: share of samples frozen
    while |y - y_r| > tolerance}); ``warnings`` name each interval and law above
    FROZEN_WARNING_SHARE."""
    a = getattr(d, "adaptation", None)
    if not a:
        return {"recorded": False, "warnings": []}
    t = d.t
    e, signal = d.tracking_error()
    off = ~(np.abs(e) <= tolerance)                  # NaN counts as not tracking
    bounds = [float(t[0])] + sorted(float(ev["t"]) for ev in d.events
                                    if float(t[0]) < float(ev["t"]) <= float(t[-1]))
    bounds.append(float(t[-1]))
    intervals, warnings = [], []
    for j, (t0, t1) in enumerate(zip(bounds[:-1], bounds[1:])):
        last = j == len(bounds) - 2
        sel = (t >= t0) & ((t <= t1) if last else (t < t1))
        k = int(sel.sum())
        if k == 0:
            continue
        row = {"t_start": t0, "t_end": t1, "samples": k,
               "share_off_track": _share(off[sel]), "laws": _law_shares(a, sel),
               "frozen_off_track": {}}
        above = []
        for law in LAWS:
            key = f"{law}_frozen"
            if key not in a:
                continue
            share = float(np.mean(a[key][sel] & off[sel]))
            row["frozen_off_track"][law] = json_float(share)
            if k >= MIN_INTERVAL_SAMPLES and share > FROZEN_WARNING_SHARE:
                above.append(f"{law}_hat {100 * share:.0f} %")
        if above:
            what = "before the first failure" if j == 0 and len(bounds) > 2 else (
                "after the last failure" if last and j > 0 else
                "between failures" if j > 0 else "no failure")
            warnings.append(
                f"adaptation frozen while |{signal}| > {tolerance:g} on most of the interval "
                f"[{t0:g}, {t1:g}] s ({what}): {', '.join(above)} of its samples; the "
                f"estimators did not adapt while the plant was not tracking")
        intervals.append(row)
    return {"recorded": True, "tolerance": tolerance, "signal": signal,
            "overall": _law_shares(a, np.ones(t.size, dtype=bool)),
            "intervals": intervals, "warnings": warnings}


def format_adaptation(rep: dict) -> str:
    """One line: the share of samples each law adapted (not frozen) over the run."""
    if not rep.get("recorded"):
        return "not recorded (a recording made before /controller/adaptation existed)"
    parts = []
    for law in LAWS:
        fr = rep["overall"].get(law, {}).get("frozen")
        if fr is not None:
            pr = rep["overall"][law].get("projected") or 0.0
            parts.append(f"{law} {100 * (1 - fr):.0f} %" + (f" (projected {100 * pr:.0f} %)"
                                                            if pr >= 0.005 else ""))
    return "adapting on " + ", ".join(parts) + " of the samples"
