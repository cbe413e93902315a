"""What a recording is missing: the recorder's drop counts (end record) and the grid's gaps."""
from __future__ import annotations

import json

import numpy as np

from hyst_adaptive.analysis.metrics import json_float
from hyst_adaptive.analysis.run import RunData, missing_in_gaps
from hyst_adaptive.record import TOPIC_FAULT_EVENTS

__all__ = ["GAPS_LISTED", "drop_report_counts", "drop_report"]

#: gaps listed one by one in the JSON, the largest (the counts cover all of them)
GAPS_LISTED = 20


def _end_int(end, key):
    try:
        return int((end or {}).get(key))
    except (TypeError, ValueError):
        return None


def drop_report_counts(d: RunData) -> dict | None:
    """{topic: dropped} from the end record, None if it has none (or not a JSON object)."""
    raw = (d.end or {}).get("dropped_by_topic")
    if raw in (None, ""):
        return None
    try:
        return {str(k): int(v) for k, v in json.loads(raw).items()}
    except (ValueError, TypeError, AttributeError):
        return None


def drop_report(d: RunData) -> dict:
    """What is missing: the recorder's drop counts (end record) and the gaps of the grid."""
    end = d.end
    t, dt = d.t, d.dt
    out = {"end_record": end is not None,
           "recorder_dropped": _end_int(end, "dropped_messages"),
           "recorder_received": _end_int(end, "received_messages"),
           "dropped_by_topic": None}
    problems = []
    raw = (end or {}).get("dropped_by_topic")
    out["dropped_by_topic"] = drop_report_counts(d)
    if raw not in (None, "") and out["dropped_by_topic"] is None:
        problems.append(f"end record: dropped_by_topic is not a JSON object of counts "
                        f"({raw!r})")
    if end is None:
        problems.append("no end record: the recorder's drop counts are unknown")
    steps = d.gap_steps
    gaps = [{"t_before": float(t[i]), "t_after": float(t[i + 1]),
             "missing": missing_in_gaps(t, np.array([i]), dt)} for i in steps.tolist()]
    # grid samples missing before the first / after the last common stamp (present on some
    # controller topic only)
    edge = []
    if dt > 0:
        lead = int(round((t[0] - d.t_first_controller) / dt))
        trail = int(round((d.t_last_controller - t[-1]) / dt))
        if lead > 0:
            edge.append({"t_before": d.t_first_controller, "t_after": float(t[0]),
                         "missing": lead, "at": "start"})
        if trail > 0:
            edge.append({"t_before": float(t[-1]), "t_after": d.t_last_controller,
                         "missing": trail, "at": "end"})
    every = gaps + edge
    out["grid_gaps"] = int(sum(g["missing"] for g in every))
    out["grid_gap_count"] = len(every)
    out["largest_gap_s"] = json_float(max((g["t_after"] - g["t_before"] for g in every), default=0.0))
    # the largest ones, in time order (every-k-th drops make thousands of 1-sample gaps)
    out["gaps"] = sorted(sorted(every, key=lambda g: g["t_before"] - g["t_after"])[:GAPS_LISTED],
                         key=lambda g: g["t_before"])
    out["held"] = d.hold
    fe = (out["dropped_by_topic"] or {}).get(TOPIC_FAULT_EVENTS, 0)
    out["fault_events_dropped"] = fe if out["dropped_by_topic"] is not None else None
    out["any"] = bool((out["recorder_dropped"] or 0) > 0 or every)
    out["problems"] = problems
    return out
