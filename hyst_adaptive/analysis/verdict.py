"""The verdicts of a run, one code for ``simulate``, ``launch`` and ``analyze`` (docs/analysis.md):
``bounded`` (every signal finite, below the limit, not growing) and ``tracks`` (|y - y_r| inside
the scenario's tolerance after the last fault has settled), and the exit status they give."""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.analysis.run import RunData
from hyst_adaptive.core.simulator import DIVERGENCE_LIMIT

__all__ = ["BOUND_LIMIT", "GROWTH_FACTOR", "GROWTH_FLOOR", "BOUNDED_RULE", "bounded_verdict",
           "TRACKING_RULE", "TRACKING_MIN_SAMPLES", "tracking_window_start", "tracking_rule",
           "tracking_verdict", "EXIT_NOT_BOUNDED", "EXIT_NOT_TRACKING", "verdict_exit_status"]

#: a state, command or estimate at or beyond this stops ``simulate`` and fails the verdict
BOUND_LIMIT = DIVERGENCE_LIMIT
GROWTH_FACTOR = M.GROWTH_FACTOR
GROWTH_FLOOR = M.GROWTH_FLOOR
#: the "bounded" rule (also printed in the JSON)
BOUNDED_RULE = (f"bounded = every recorded sample of x, z, u_c, u, v and the estimates is finite "
                f"and below {BOUND_LIMIT:g} in magnitude, the recording is not marked diverged, "
                f"and, on the part of the run after the last fault, no signal's max |.| over "
                f"the last quarter exceeds {GROWTH_FACTOR:g} x its max |.| over the first three "
                f"quarters + {GROWTH_FLOOR:g} (growth faster than ~t^2.4 is taken as unbounded)")


def bounded_verdict(d: RunData) -> dict:
    signals = {}
    for i in range(d.n):
        signals[f"x{i + 1}"] = d.x[:, i]
        signals[f"z{i + 1}"] = d.z[:, i]
    for i in range(d.m):
        signals[f"uc{i + 1}"] = d.uc[:, i]
        signals[f"u{i + 1}"] = d.u[:, i]
        signals[f"v{i + 1}"] = d.v[:, i]
    for j, nm in enumerate(d.estimate_names):
        signals[nm] = d.est[:, j]
    t = d.t
    t_last_fault = max([e["t"] for e in d.events], default=t[0])
    g = M.growth_check(t, signals, t_last_fault, GROWTH_FACTOR, GROWTH_FLOOR)
    growth_checked, ratios, growing = g["checked"], {k: json_float(v) for k, v in g["ratios"].items()}, \
        {k: json_float(v) for k, v in g["growing"].items()}
    nonfinite, over = [], []
    # rule 1 on every recorded sample, not only the grid: a sample whose partner on another
    # topic was dropped is off the grid but still recorded
    for nm, s in d.recorded.items():
        if not np.all(np.isfinite(s)):
            nonfinite.append(nm)
            continue
        if s.size and np.abs(s).max() >= BOUND_LIMIT:
            over.append(nm)
    end = d.end or {}
    diverged = end.get("complete") == "diverged" or end.get("diverged_at") not in (None, "None",
                                                                                     "")
    ok = not (nonfinite or over or growing or diverged)
    return {"bounded": ok, "rule": BOUNDED_RULE,
            # the simulator's own stopping criterion: finite, below the limit, not diverged
            "finite_and_below_limit": not (nonfinite or over or diverged),
            "nonfinite": nonfinite, "over_limit": over, "growing": growing,
            "growth_checked": growth_checked, "growth_ratio": ratios,
            "growth_segment": [json_float(t_last_fault), json_float(t[-1])], "marked_diverged": bool(diverged),
            "diverged_at": _end_time(end.get("diverged_at")) if diverged else None}


def _end_time(raw):
    """The end record's diverged_at as a float, None if absent or not a number (a damaged
    record still says the run diverged; when is then unknown)."""
    try:
        return json_float(raw) if raw not in (None, "None", "") else None
    except (TypeError, ValueError):
        return None


# ----------------------------------------------------------------------------- tracks
#: fewer samples than this in the window after the last fault: tracking is not judged
TRACKING_MIN_SAMPLES = 20
#: exit statuses of the verdicts (simulate, launch, analyze)
EXIT_NOT_BOUNDED = 3
EXIT_NOT_TRACKING = 5
TRACKING_RULE = ("tracks = bounded, and max |y - y_r| <= tracking.tolerance from "
                 "tracking.settle seconds after the last fault (an actuator failure, or the end "
                 "of a link fault; t = 0 when there is none) to the end of the run; not judged "
                 f"(null) when that window holds fewer than {TRACKING_MIN_SAMPLES} samples or a "
                 "link fault lasts to the end")


def tracking_window_start(fault_times, link_events, settle: float):
    """Start of the tracking window: ``settle`` after the last actuator fault or link-fault end
    (after 0 when there is none). None, with the reason, when a link fault never ends."""
    last = max([0.0, *(float(t) for t in fault_times)])
    for ev in link_events or ():
        if ev.get("event", "fault") != "fault":
            continue
        if ev.get("phase") == "end":
            last = max(last, float(ev["t"]))
        elif ev.get("phase") == "start":
            dur = ev.get("duration")
            if dur is not None and float(dur) < 0:
                return None, (f"the link fault on {ev.get('link')} from t = {float(ev['t']):g} s "
                              f"lasts to the end of the run")
            if dur is not None:
                last = max(last, float(ev["t"]) + float(dur))
    return last + settle, ""


def tracking_rule(t, e, t_start, tolerance: float, bounded: bool = True, reason: str = "",
                  signal: str = "y - y_r") -> dict:
    """The rule on arrays: ``e`` the tracking error y - y_r at times ``t``; ``t_start`` the window
    start (None: not judged, ``reason`` says why). The batch engine applies the same rule to its
    online sums, so keep both in step."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    t_end = float(t[-1]) if t.size else float("nan")
    out = {"tracks": None, "tolerance": float(tolerance), "rule": TRACKING_RULE,
           "window": [json_float(t_start), json_float(t_end)], "samples": 0,
           "rms_error": None, "max_abs_error": None, "reason": reason}
    if t_start is not None:
        sel = t >= t_start - 1e-9
        k = int(sel.sum())
        out["samples"] = k
        if k:
            w = e[sel]
            out["max_abs_error"] = json_float(float(np.max(np.abs(w))) if np.all(np.isfinite(w))
                                              else float("inf"))
            out["rms_error"] = json_float(float(np.sqrt(np.mean(w * w))))
        if k < TRACKING_MIN_SAMPLES:
            out["reason"] = (f"only {k} samples after t = {t_start:g} s (the last fault + the "
                             f"settling window): too few to judge")
    if not bounded:
        out["tracks"] = False
        out["reason"] = "the run is not bounded"
    elif t_start is not None and out["samples"] >= TRACKING_MIN_SAMPLES:
        mx = out["max_abs_error"]
        out["tracks"] = bool(mx is not None and mx <= tolerance)
        if not out["tracks"]:
            out["reason"] = (f"max |{signal}| = {mx:.3e} after t = {t_start:g} s exceeds the "
                             f"tolerance {tolerance:g}")
    return out


def tracking_verdict(d: RunData, bounded: bool, tolerance: float | None = None,
                     settle: float | None = None) -> dict:
    """``tracks`` of one run: the scenario's ``tracking`` (or the given tolerance / settle) on
    the tracking error y - y_r (x1 - y_r where the reference was recorded, else z1)."""
    cfg = d.scenario.tracking
    tol = cfg.tolerance if tolerance is None else float(tolerance)
    settle = cfg.settle if settle is None else float(settle)
    t_start, reason = tracking_window_start([ev["t"] for ev in d.events
                                             if ev.get("kind") != "repair"], d.link_events, settle)
    e, signal = d.tracking_error()
    out = tracking_rule(d.t, e, t_start, tol, bounded, reason, signal)
    out["settle"] = settle
    out["signal"] = signal
    return out


def verdict_exit_status(bounded: bool, tracks) -> int:
    """0 bounded and tracking (or tracking not judged), 3 not bounded, 5 bounded but not
    tracking: one rule for simulate, launch and analyze."""
    if not bounded:
        return EXIT_NOT_BOUNDED
    if tracks is False:
        return EXIT_NOT_TRACKING
    return 0
