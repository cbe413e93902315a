"""Deadlines of a realtime run: did each actuator's output for a state sample reach the plant
before the plant's next tick, and how long did the loop take (docs/analysis.md, "Deadlines").

The realtime plant reports at each tick, on /plant/inputs, which state sample each actuator's
output in force answers and when it arrived; with the ticks of /plant/state this gives, for
every tick k and actuator i, the loop delay (state sampled at t_k -> output applied) and the
verdict: in time (arrived by t_{k+1}), late (after t_{k+1}, by how much) or never (lost, or
overtaken by a newer output). The same numbers are the loop timing that ``simulate
--timing-from`` replays (the twin).
"""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis.metrics import distribution, json_float
from hyst_adaptive.core.timing import LoopTiming
from hyst_adaptive.record import TOPIC_PLANT_INPUTS, TOPIC_STATE, Recording

__all__ = ["loop_delays", "loop_timing", "deadline_report"]

#: stamps of one sample agree to a microsecond (they are the same integer ns stamp)
_MATCH = 1e-6


def loop_delays(rec: Recording) -> tuple[np.ndarray, np.ndarray] | None:
    """(ticks [s], delays (ticks, m) [s], NaN = never applied) of a realtime recording, or None
    when it has no /plant/inputs (lockstep, simulate, or older recordings)."""
    tc = rec.topics.get(TOPIC_PLANT_INPUTS)
    if tc is None or tc.count == 0 or TOPIC_STATE not in rec.topics:
        return None
    ticks = np.unique(rec[TOPIC_STATE].t)
    vals = tc.values
    m = vals.shape[1] // 2
    delays = np.full((ticks.size, m), np.nan)
    for i in range(m):
        sample, arrival = vals[:, 2 * i], vals[:, 2 * i + 1]
        ok = sample >= 0
        s, first = np.unique(sample[ok], return_index=True)
        a = arrival[ok][first]
        pos = np.clip(np.searchsorted(ticks, s), 0, max(ticks.size - 1, 0))
        hit = np.abs(ticks[pos] - s) <= _MATCH
        delays[pos[hit], i] = a[hit] - s[hit]
    return ticks, delays


def loop_timing(rec: Recording) -> LoopTiming:
    """The recorded loop timing of a realtime run, for ``simulate(..., timing=...)``."""
    got = loop_delays(rec)
    if got is None:
        from hyst_adaptive.record import RecordingError
        raise RecordingError(f"{rec.path}: no {TOPIC_PLANT_INPUTS} (not a realtime recording "
                             f"of this version): its loop timing is unknown")
    ticks, delays = got
    return LoopTiming.recorded(ticks, delays, source=f"timing of {rec.path}")


def deadline_report(rec: Recording) -> dict:
    """Per actuator and overall: shares of outputs in time / late / never, lateness and loop
    delay distributions (p50, p99, max) [s]."""
    got = loop_delays(rec)
    if got is None:
        return {"available": False, "reason": f"no {TOPIC_PLANT_INPUTS} in the recording"}
    ticks, delays = got
    # the last tick has no next one: its outputs are not judged
    judged = delays[:-1]
    deadline = np.diff(ticks)[:, None]
    out = {"available": True, "ticks": int(ticks.size), "actuators": {}}
    all_delay, all_late = [], []
    totals = np.zeros(3)
    for i in range(delays.shape[1]):
        d = judged[:, i]
        seen = np.isfinite(d)
        in_time = seen & (d <= deadline[:, 0])
        late = seen & ~in_time
        lateness = d[late] - deadline[late, 0]
        n = max(d.size, 1)
        row = {"in_time_share": json_float(in_time.sum() / n),
               "late_share": json_float(late.sum() / n),
               "never_share": json_float((~seen).sum() / n),
               "late": int(late.sum()), "never": int((~seen).sum()),
               "loop_delay_s": distribution(d[seen]), "lateness_s": distribution(lateness)}
        out["actuators"][f"actuator_{i + 1}"] = row
        totals += (in_time.sum(), late.sum(), (~seen).sum())
        all_delay.append(d[seen])
        all_late.append(lateness)
    n = max(totals.sum(), 1)
    out.update(in_time_share=json_float(totals[0] / n), late_share=json_float(totals[1] / n),
               never_share=json_float(totals[2] / n),
               loop_delay_s=distribution(np.concatenate(all_delay) if all_delay else
                                         np.zeros(0)),
               lateness_s=distribution(np.concatenate(all_late) if all_late else np.zeros(0)))
    periods = np.diff(ticks)
    dt = float(np.median(periods)) if periods.size else 0.0
    missed = int(np.sum(np.clip(np.rint(periods / dt).astype(int) - 1, 0, None))) if dt else 0
    out["plant_ticks"] = {"count": int(ticks.size), "missed": missed,
                          "missed_share": json_float(missed / max(ticks.size + missed, 1)),
                          "period_s": distribution(periods)}
    return out
