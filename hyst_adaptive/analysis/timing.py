"""Timing of a recording: rates, periods, missed steps per topic, and the latency chain
state -> command -> output (docs/analysis.md, "Timing")."""
from __future__ import annotations

import numpy as np

from hyst_adaptive.analysis.metrics import distribution, json_float
from hyst_adaptive.record import (EVENT_TOPICS, TOPIC_COMMAND, TOPIC_STATE, Recording,
                                  is_actuator_topic)

__all__ = ["timing_report", "latency_report"]


def timing_report(rec: Recording, dt: float) -> dict:
    """Per topic: rates and periods of header.stamp (sample / sender time), MCAP log_time
    (recorder time) and publish_time; missed and duplicated steps; then the latency chain."""
    topics = {}
    for name, tc in sorted(rec.topics.items()):
        row = {"type": tc.datatype, "count": tc.count}
        if tc.count == 0:
            topics[name] = row
            continue
        lg = tc.log_ns
        span_log = (lg.max() - lg.min()) * 1e-9
        row["rate_hz_log"] = json_float((tc.count - 1) / span_log) if span_log > 0 else None
        row["period_log_s"] = distribution(np.diff(np.sort(lg)) * 1e-9)
        row["log_out_of_order"] = int(np.sum(np.diff(lg) < 0))
        if tc.stamp_ns is None or not np.array_equal(tc.publish_ns, tc.stamp_ns):
            if not np.array_equal(tc.publish_ns, lg):
                row["period_publish_s"] = distribution(np.diff(np.sort(tc.publish_ns)) * 1e-9)
        if tc.stamp_ns is not None and tc.stamp_ns.size:
            st = tc.stamp_ns
            uniq = np.unique(st)
            span = (uniq[-1] - uniq[0]) * 1e-9
            row["rate_hz"] = json_float((uniq.size - 1) / span) if span > 0 else None
            row["period_stamp_s"] = distribution(np.diff(uniq) * 1e-9)
            row["duplicated"] = int(st.size - uniq.size)
            row["stamp_out_of_order"] = int(np.sum(np.diff(st) < 0))
            if tc.topic not in EVENT_TOPICS and dt > 0 and uniq.size > 1:
                # a gap of g periods (rounded) between consecutive stamps = g - 1 missed steps
                gaps = np.rint(np.diff(uniq) * 1e-9 / dt).astype(np.int64)
                row["missed_steps"] = int(np.sum(np.clip(gaps - 1, 0, None)))
                steps = np.rint(uniq * 1e-9 / dt).astype(np.int64)
                row["off_grid"] = int(np.sum(np.abs(uniq * 1e-9 - steps * dt) > 0.01 * dt))
                row["expected_steps"] = int(round(span / dt)) + 1
            if not np.array_equal(st, lg):
                off = (lg - st)
                # receive (log) time - stamp: the delivery latency when both are on one clock
                # (realtime stack), else only its spread is meaningful
                row["log_minus_stamp_s"] = distribution(off * 1e-9)
                row["arrival_jitter_s"] = distribution((off - off.min()) * 1e-9)
        topics[name] = row
    return {"dt_nominal": dt, "topics": topics, "latency": latency_report(rec, dt)}





def _send_time(tc):
    """Per-message time of publication distinct from the sample stamp: publish_time if the
    recording carries it, else log_time; (None, None) when both equal the sample stamp."""
    if not np.array_equal(tc.publish_ns, tc.stamp_ns):
        return tc.publish_ns, "publish_time"
    if not np.array_equal(tc.log_ns, tc.stamp_ns):
        return tc.log_ns, "log_time"
    return None, None


def _wall_clock_stamps(rec: Recording) -> bool:
    """Realtime stamps on the recorder's clock: the state's log time follows its stamp by a
    delivery delay (>= 0, well under a second)."""
    tc = rec.topics[TOPIC_STATE]
    lag = (tc.log_ns - tc.stamp_ns) * 1e-9
    return bool(lag.size and np.median(lag) >= 0 and np.median(lag) < 1.0)


def latency_report(rec: Recording, dt: float = 0.0) -> dict:
    """state -> command -> output latency (docs/analysis.md, "Timing").

    * ``matched`` (lockstep-style stamps: the command and the outputs of sample k carry the
      state's stamp t_k): per sample, the difference of the publication times (MCAP
      publish_time, else log_time) of the three messages; needs those to be wall-clock times.
    * ``data_age`` (realtime stack: every node stamps its own tick with the run time and the
      recorder logs the receive time on the same clock): for each command, the age of the newest
      state that had arrived (log_time <= command stamp); for each output, the age of the newest
      command that had arrived; state -> output chains the two.
    """
    need = [TOPIC_STATE, TOPIC_COMMAND]
    acts = sorted(t for t in rec.topics if is_actuator_topic(t))
    if any(t not in rec.topics or rec.topics[t].count == 0 for t in need) or not acts:
        return {"available": False, "reason": "state, command or actuator output topic missing"}
    for topic in need + acts:
        if rec.topics[topic].stamp_ns is None:
            return {"available": False, "reason": f"{topic} has no header stamps"}
    uniq = {t: np.unique(rec.topics[t].stamp_ns, return_index=True) for t in need + acts}
    s_st, c_st = uniq[TOPIC_STATE][0], uniq[TOPIC_COMMAND][0]
    shared = np.intersect1d(s_st, c_st, assume_unique=True).size
    matched = shared >= 0.5 * min(s_st.size, c_st.size)
    if matched:
        series, basis = {}, set()
        for topic in need + acts:
            tc = rec.topics[topic]
            send, what = _send_time(tc)
            if send is None:
                return {"available": False, "method": "matched",
                        "reason": "MCAP publish_time and log_time equal header.stamp "
                                  "(sim-time / lockstep recording): no wall-clock stamps to "
                                  "measure latency"}
            basis.add(what)
            st, idx = uniq[topic]
            series[topic] = (st, send[idx])
        if len(basis) > 1:
            return {"available": False, "method": "matched",
                    "reason": f"topics carry different kinds of stamps ({', '.join(basis)})"}

        def diff(a, b):
            sa, ta = series[a]
            sb, tb = series[b]
            _, ia, ib = np.intersect1d(sa, sb, assume_unique=True, return_indices=True)
            return (tb[ib] - ta[ia]) * 1e-9
        basis = basis.pop()
        if basis == "log_time" and _wall_clock_stamps(rec):
            # the sensor-driven realtime stack: every message of sample k carries the state's
            # sampling time and the recorder logs when it came, on the same clock: the state
            # was sampled at the stamp itself (not when the recorder got it)
            st, _ = uniq[TOPIC_STATE]
            series[TOPIC_STATE] = (st, st)
            basis = "sample stamp + log_time"
        s2c = diff(TOPIC_STATE, TOPIC_COMMAND)
        c2o = {a: diff(TOPIC_COMMAND, a) for a in acts}
        s2o = {a: diff(TOPIC_STATE, a) for a in acts}
        out = {"available": True, "method": "matched", "basis": basis}
    else:
        # data age on the run clock: stamps = sender time, log_time = recorder receive time
        def arrivals(topic):
            tc = rec.topics[topic]
            order = np.argsort(tc.log_ns, kind="stable")
            return tc.log_ns[order], tc.stamp_ns[order]

        def age(src, dst_stamps):
            arr, st = arrivals(src)
            # newest source stamp among messages received at or before each destination time
            newest = np.maximum.accumulate(st)
            k = np.searchsorted(arr, dst_stamps, side="right") - 1
            ok = k >= 0
            return (dst_stamps[ok] - newest[k[ok]]), ok
        lag = np.median(rec.topics[TOPIC_COMMAND].log_ns - rec.topics[TOPIC_COMMAND].stamp_ns)
        if not 0 <= lag * 1e-9 < 1.0:
            return {"available": False, "method": "data_age",
                    "reason": "stamps differ across topics but log_time is not the receive "
                              "time on the stamps' clock (median log - stamp "
                              f"{lag * 1e-9:.3g} s)"}
        c_stamps = c_st
        s2c_ns, _ = age(TOPIC_STATE, c_stamps)
        s2c = s2c_ns * 1e-9
        # the state behind each command (to chain state -> command -> output)
        arr_s, st_s = arrivals(TOPIC_STATE)
        newest_s = np.maximum.accumulate(st_s)
        ks = np.searchsorted(arr_s, c_stamps, side="right") - 1
        c_src = np.where(ks >= 0, newest_s[np.maximum(ks, 0)], -1)
        arr_c, st_c = arrivals(TOPIC_COMMAND)
        newest_c = np.maximum.accumulate(st_c)
        c2o, s2o = {}, {}
        for a in acts:
            o_st = uniq[a][0]
            kc = np.searchsorted(arr_c, o_st, side="right") - 1
            ok = kc >= 0
            cmd = newest_c[kc[ok]]
            c2o[a] = (o_st[ok] - cmd) * 1e-9
            src = c_src[np.searchsorted(c_stamps, cmd)]
            good = src >= 0
            s2o[a] = (o_st[ok][good] - src[good]) * 1e-9
        out = {"available": True, "method": "data_age", "basis": "header.stamp + log_time"}
    out["unit"] = "s"
    out["state_to_command"] = dict(distribution(s2c), samples=int(s2c.size))
    for a in acts:
        out[f"command_to_output{a.split('/')[1][len('actuator'):]}"] = distribution(c2o[a])
    out["command_to_output"] = distribution(np.concatenate(list(c2o.values())))
    allso = np.concatenate(list(s2o.values()))
    out["state_to_output"] = dict(distribution(allso), samples=int(allso.size))
    return out
