"""Communication links in a recording: link faults, time each receiver spent stale, and the
tracking the plant really achieved (x1 - y_r from /plant/state and /reference, not the
controller's view z1, which a late or lost state makes wrong).

Everything comes from /links/events (links.link_fault_event / link_state_event) and the signals;
a recording made before links existed simply reports no link events.
"""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.core.links import STATES, link_names, link_receiver_role, stale_intervals
from hyst_adaptive.record import TOPIC_LINK_EVENTS, TOPIC_REFERENCE
from hyst_adaptive.analysis.metrics import json_float

__all__ = ["link_report", "true_tracking_error", "stale_intervals"]


def true_tracking_error(d) -> np.ndarray | None:
    """x1 - y_r on the run's grid (the reference zero-order held at each grid stamp), or None
    when the recording has no reference topic."""
    rec = d.rec
    if TOPIC_REFERENCE not in rec.topics or rec.topics[TOPIC_REFERENCE].count == 0:
        return None
    tc = rec.topics[TOPIC_REFERENCE]
    st, idx = np.unique(tc.stamp_ns, return_index=True)
    pos = np.clip(np.searchsorted(st, d.stamp_ns, side="right") - 1, 0, st.size - 1)
    yr = tc.values[idx[pos], tc.names.index("y_r") if "y_r" in tc.names else 0]
    return d.x[:, 0] - yr


def _rms(e: np.ndarray) -> float:
    """Sample RMS of the finite values (NaN if none: JSON null)."""
    return M.rms(e[np.isfinite(e)])


def link_report(d) -> dict:
    """The ``links`` section of the analysis (docs/communication.md, "Links in the analysis")."""
    rec = d.rec
    events = list(getattr(rec, "link_events", []) or [])
    recorded = TOPIC_LINK_EVENTS in rec.topics
    t = d.t
    t0, t_end = float(t[0]), float(t[-1])
    span = max(t_end - t0, 0.0)
    e = true_tracking_error(d)
    out = {"recorded": recorded, "events": len(events), "links": {}}
    in_fault = np.zeros(t.size, dtype=bool)
    for link in link_names(d.m):
        evs = [ev for ev in events if ev.get("link") == link]
        starts = [ev for ev in evs if ev.get("event") == "fault" and ev.get("phase") == "start"]
        ends = [ev for ev in evs if ev.get("event") == "fault" and ev.get("phase") == "end"]
        faults = []
        for ev in starts:
            end = next((x["t"] for x in ends if x["t"] > ev["t"] - 1e-12), None)
            dur = ev.get("duration", -1.0)
            if end is None and dur is not None and dur > 0:
                end = ev["t"] + dur if ev["t"] + dur <= t_end else None
            faults.append({"start": float(ev["t"]), "end": None if end is None else float(end),
                           "kind": ev.get("kind"), "drop": ev.get("drop"),
                           "delay": ev.get("delay"), "source": ev.get("source")})
            in_fault |= (t >= ev["t"]) & (t < (t_end + 1.0 if end is None else end))
        states = [ev for ev in evs if ev.get("event") == "state"]
        iv = stale_intervals(states, t0, t_end)
        time_in = {s: 0.0 for s in STATES[1:]}
        for a, b, s in iv:
            time_in[s] += b - a
        stale = sum(time_in.values())
        episodes = sum(1 for k, (a, _b, _s) in enumerate(iv)
                       if k == 0 or iv[k - 1][1] < a - 1e-12)   # held -> safe is one episode
        longest, run_start, run_end = 0.0, None, None
        for a, b, _s in iv:
            if run_end is not None and a <= run_end + 1e-12:
                run_end = b
            else:
                run_start, run_end = a, b
            longest = max(longest, run_end - run_start)
        for f in faults:
            a, b = f["start"], t_end if f["end"] is None else f["end"]
            f["time_stale_s"] = json_float(sum(max(0.0, min(b, y) - max(a, x)) for x, y, _s in iv))
        out["links"][link] = {
            "receiver": link_receiver_role(link), "faults": faults,
            "time_held_s": json_float(time_in["held"]), "time_safe_s": json_float(time_in["safe"]),
            "time_stale_s": json_float(stale),
            "stale_fraction": json_float(stale / span) if span > 0 else None,
            "stale_episodes": int(episodes), "longest_stale_s": json_float(longest),
            "state_changes": len(states)}
    if e is not None:
        q = t >= t0 + 0.75 * span
        out["true_tracking"] = {
            "definition": "x1 - y_r from /plant/state and /reference on the controller's grid",
            "rms": json_float(_rms(e)), "rms_last_quarter": json_float(_rms(e[q])),
            "max_abs": json_float(np.nanmax(np.abs(e))) if e.size else None,
            "rms_during_link_faults": json_float(_rms(e[in_fault])) if in_fault.any() else None,
            "rms_outside_link_faults": json_float(_rms(e[~in_fault])) if (~in_fault).any() else None}
    return out
