"""Control analysis of one recording: metrics, fault windows, estimates, verdicts, timing.

Everything is computed from the recording alone (signals, fault events, and the resolved scenario
in the MCAP metadata). See README.md ("Analysing recordings") for the JSON schema and the rules used.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from typing import Callable

import numpy as np

from hyst_adaptive.analysis import metrics as M
from hyst_adaptive.record import (TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_FAULT_EVENTS,
                         TOPIC_STATE, TOPIC_TRACKING_ERROR, RecordingError, actuator_topic)
from hyst_adaptive.record import Recording, read_recording, required_topics

__all__ = ["SCHEMA_VERSION", "DEFAULT_BAND", "GROWTH_FACTOR", "BOUND_LIMIT", "THEOREM_RTOL",
           "THEOREM_ATOL", "RunData", "load_run", "analyze_run", "analyze_file", "BOUNDED_RULE"]

#: version of the JSON document written by ``analyze --json`` (README.md, "JSON schema")
SCHEMA_VERSION = "1"
#: default band for recovery times: |z1| <= DEFAULT_BAND
DEFAULT_BAND = 0.02
#: the "bounded" rule (also printed in the JSON)
BOUND_LIMIT = 1e6          # same limit as simulator.DIVERGENCE_LIMIT
GROWTH_FACTOR = M.GROWTH_FACTOR
GROWTH_FLOOR = M.GROWTH_FLOOR
BOUNDED_RULE = (f"bounded = every recorded sample of x, z, u_c, u, v and the estimates is finite "
                f"and below {BOUND_LIMIT:g} in magnitude, the recording is not marked diverged, "
                f"and, on the part of the run after the last fault, no signal's max |.| over "
                f"the last quarter exceeds {GROWTH_FACTOR:g} x its max |.| over the first three "
                f"quarters + {GROWTH_FLOOR:g} (growth faster than ~t^2.4 is taken as unbounded)")
#: theorem check: inside an interval between failures W = V + int sum K z^2 may rise (above its
#: running minimum) by at most THEOREM_ATOL + THEOREM_RTOL * |W(T_j)|: the absolute part (in units
#: of V; 1e-3 is the V of a z1 of 0.045) absorbs sampling and forward-Euler effects, the relative
#: part only round-off on the large constant terms (D_tilde^2 / (2 eta_d) dominates V here)
THEOREM_RTOL = 1e-6
THEOREM_ATOL = 1e-3
#: a step of a topic's stamps longer than GAP_FACTOR x dt is a gap (samples missing: recorder
#: drops, missed ticks); realtime jitter stays well below half a period
GAP_FACTOR = 1.5
#: gaps listed one by one in the JSON, the largest (the counts cover all of them)
GAPS_LISTED = 20


class RunData:
    """The signals of one recording on the controller's sample grid (see ``alignment``)."""

    def __init__(self, rec: Recording):
        from hyst_adaptive.core.config import ConfigError, Scenario
        self.rec = rec
        self.meta = rec.metadata
        try:
            self.scenario = Scenario.from_dict(rec.scenario_dict)
        except ConfigError as exc:
            raise RecordingError(f"{rec.path}: the scenario in the metadata is invalid: {exc}"
                                 ) from None
        sc = self.scenario
        self.n, self.m, self.p = sc.n, sc.m, sc.p
        rec.require(required_topics(self.m))
        self.dt = float(self.meta.get("dt", sc.simulation.dt))
        series = [TOPIC_TRACKING_ERROR, TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE]
        series += [actuator_topic(i) for i in range(1, self.m + 1)]
        # the grid: stamps common to the controller's topics (z, u_c and the estimates are
        # published together with one stamp, in lockstep and in realtime); each stamp once
        grids = {}
        for topic in series:
            tc = rec[topic]
            st, idx = np.unique(tc.stamp_ns, return_index=True)
            grids[topic] = (st, idx)
        common = None
        for topic in series[:3]:
            st = grids[topic][0]
            common = st if common is None else np.intersect1d(common, st, assume_unique=True)
        if common.size == 0:
            raise RecordingError(f"{rec.path}: {', '.join(series[:3])} share no sample stamp")
        self.stamp_ns = common
        self.t = common * 1e-9
        self.values = {}
        #: per topic: its own samples, each stamp once, sorted: (t [s], values). Metrics of one
        #: signal use these, so a drop on another topic does not cost it samples
        self.own = {topic: (st * 1e-9, rec[topic].values[idx]) for topic, (st, idx)
                    in grids.items()}
        #: per topic: 'exact' (every grid stamp present) or 'zoh' (latest sample at or before
        #: the grid time, as in a realtime stack where each node stamps its own tick)
        self.alignment = {}
        #: per held topic: grid samples without a sample of that stamp, the oldest value used
        #: (age in s) and grid samples before the topic's first sample (its first value used)
        self.hold = {}
        for topic, (st, idx) in grids.items():
            pos = np.searchsorted(st, common)
            exact = bool(np.all(pos < st.size) and np.array_equal(st[np.minimum(
                pos, st.size - 1)], common))
            if not exact:
                raw = np.searchsorted(st, common, side="right") - 1
                pos = np.clip(raw, 0, st.size - 1)
                age = (common - st[pos]) * 1e-9
                self.hold[topic] = {
                    "held": int(np.sum(st[pos] != common)),
                    "max_age_s": float(age[raw >= 0].max()) if np.any(raw >= 0) else None,
                    "before_first": int(np.sum(raw < 0))}
            self.alignment[topic] = "exact" if exact else "zoh"
            self.values[topic] = rec[topic].values[idx[pos]]
        #: gaps of the grid: step i (t[i] -> t[i+1]) longer than GAP_FACTOR * dt
        self.gap_steps = gap_steps(self.t, self.dt)
        #: the latest sample of any controller topic (a run whose last grid samples were
        #: dropped on one topic still reached the end)
        self.t_last_controller = max(float(grids[tp][0][-1]) * 1e-9 for tp in series[:3])
        self.t_first_controller = min(float(grids[tp][0][0]) * 1e-9 for tp in series[:3])
        self.names = {topic: rec[topic].names for topic in series}
        self.z = self.values[TOPIC_TRACKING_ERROR]
        self.x = self.values[TOPIC_STATE]
        self.uc = self.values[TOPIC_COMMAND]
        self.est = self.values[TOPIC_ESTIMATES]
        self.estimate_names = self.names[TOPIC_ESTIMATES]
        u_cols, v_cols = [], []
        for i in range(1, self.m + 1):
            tp = actuator_topic(i)
            nm = self.names[tp]
            vals = self.values[tp]
            u_cols.append(vals[:, nm.index("u")] if "u" in nm else np.full(len(common), np.nan))
            v_cols.append(vals[:, nm.index("v")] if "v" in nm else np.full(len(common), np.nan))
        self.u = np.column_stack(u_cols)
        self.v = np.column_stack(v_cols)
        self.z1 = self.z[:, 0]
        self.events = sorted(rec.events, key=lambda e: e["t"])


def gap_steps(t: np.ndarray, dt: float) -> np.ndarray:
    """Indices i of the steps t[i] -> t[i+1] longer than GAP_FACTOR * dt (samples missing)."""
    if t.size < 2 or not dt > 0:
        return np.zeros(0, dtype=np.int64)
    return np.nonzero(np.diff(t) > GAP_FACTOR * dt)[0]


def missing_in_gaps(t: np.ndarray, steps: np.ndarray, dt: float) -> int:
    """Samples missing in the gaps ``steps`` of ``t``: a gap of g periods (rounded) lacks g - 1."""
    if steps.size == 0:
        return 0
    g = np.rint((t[steps + 1] - t[steps]) / dt).astype(np.int64)
    return int(np.sum(np.clip(g - 1, 1, None)))


def load_run(path, progress: Callable[[int, int], None] | None = None) -> RunData:
    return RunData(read_recording(path, progress=progress))


# ----------------------------------------------------------------------------- pieces
def _f(x):
    """float or None for JSON (NaN/inf -> None)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "min": None, "mean": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": _f(p50), "p99": _f(p99), "max": _f(a.max()), "min": _f(a.min()),
            "mean": _f(a.mean())}


def fault_report(t, z1, events, band: float, window: float | None) -> list[dict]:
    out = []
    if t.size == 0:
        return out
    wins = M.fault_windows(float(t[-1]), [e["t"] for e in events], window)
    for (t0, t1), ev in zip(wins, events):
        sel = (t >= t0) & (t <= t1)
        out.append({
            "t": float(ev["t"]), "actuator": int(ev.get("actuator", 0)),
            "kind": ev.get("kind"), "value": _f(ev.get("value")),
            "rho": _f(ev.get("rho")), "u_stuck": _f(ev.get("u_stuck")),
            "source": ev.get("source", "schedule"),
            "requested_time": _f(ev.get("requested_time")),
            "window": [float(t0), float(t1)],
            "max_abs_z1_window": _f(M.max_abs(z1[sel])) if sel.any() else None,
            "recovery_time": _f(M.recovery_time(t, z1, t0, band, t1)),
        })
    return out


def estimate_report(d: RunData) -> dict:
    # the estimates' own samples (not the grid): a z or u_c message dropped by the recorder
    # does not move the final value or hide a sample of b_hat
    t, est = d.own[TOPIC_ESTIMATES]
    names = d.estimate_names
    ctrl = d.scenario.controller
    lo, hi = ctrl.b_bounds
    out = {"final_estimates": dict(zip(names, [_f(v) for v in est[-1]]))}
    if "b_hat" in names:
        b = est[:, names.index("b_hat")]
        tol = 1e-12 * max(1.0, abs(hi))
        out["b_hat_bounds"] = [lo, hi]
        out["b_hat_within_bounds"] = bool(np.all((b >= lo - tol) & (b <= hi + tol)))
        out["b_hat_range"] = [_f(np.nanmin(b)), _f(np.nanmax(b))]
        # b_hat' = Gamma_b |z_n| beta(x) >= 0, so only the upper bound can clip; inside the dead
        # zone the law does not adapt and the projection is not active. Needs b_hat and z_n of
        # one sample: on the grid
        bg = d.est[:, names.index("b_hat")]
        zn = np.abs(d.z[:, -1])
        active = (bg >= hi - tol) & (zn > ctrl.robust.dead_zone)
        out["projection_active_share"] = _f(active.mean())
    last = M.last_fraction(t)
    t_last = t[last]
    growth, rate = {}, {}
    for j, nm in enumerate(names):
        if nm.startswith("kappa_hat"):
            col = est[last, j]
            g = float(col[-1] - col[0]) if col.size else float("nan")
            span = float(t_last[-1] - t_last[0]) if t_last.size > 1 else float("nan")
            growth[nm] = _f(g)
            rate[nm] = _f(g / span) if span and span > 0 else None
    out["kappa_hat_growth_last25"] = growth
    out["kappa_hat_growth_rate_last25"] = rate
    out["kappa_hat_norm_final"] = _f(np.linalg.norm(
        [est[-1, j] for j, nm in enumerate(names) if nm.startswith("kappa_hat")]))
    return out


def _recorded_signals(d: RunData) -> dict:
    """Every recorded sample of x, z, u_c, u, v and the estimates, by signal name (the same
    names as the grid signals of bounded_verdict)."""
    out = {}
    for topic, prefix in ((TOPIC_STATE, "x"), (TOPIC_TRACKING_ERROR, "z"),
                          (TOPIC_COMMAND, "uc")):
        vals = d.rec[topic].values
        for i in range(vals.shape[1]):
            out[f"{prefix}{i + 1}"] = vals[:, i]
    for i in range(1, d.m + 1):
        tc = d.rec[actuator_topic(i)]
        for nm in ("u", "v"):
            out[f"{nm}{i}"] = tc.column(nm) if nm in tc.names else np.full(1, np.nan)
    vals = d.rec[TOPIC_ESTIMATES].values
    for j, nm in enumerate(d.estimate_names):
        out[nm] = vals[:, j]
    return out


def _tv_per_s(y, t, dt: float) -> float:
    """Total variation per second over the consecutive samples only: a step across a gap
    (dropped samples) neither counts its jump nor its time, so drops do not lower the rate."""
    steps = gap_steps(t, dt)
    if steps.size == 0:
        return M.total_variation_per_s(y, t)      # exactly simulate's summary
    ok = np.ones(t.size - 1, dtype=bool)
    ok[steps] = False
    span = float(np.sum(np.diff(t)[ok]))
    return float(np.sum(np.abs(np.diff(y))[ok]) / span) if span > 0 else 0.0


def _end_int(end, key):
    try:
        return int((end or {}).get(key))
    except (TypeError, ValueError):
        return None


def drop_report_counts(d: RunData) -> dict | None:
    """{topic: dropped} from the end record, None if it has none (or not a JSON object)."""
    raw = (d.rec.end or {}).get("dropped_by_topic")
    if raw in (None, ""):
        return None
    try:
        return {str(k): int(v) for k, v in json.loads(raw).items()}
    except (ValueError, TypeError, AttributeError):
        return None


def drop_report(d: RunData) -> dict:
    """What is missing: the recorder's drop counts (end record) and the gaps of the grid."""
    end = d.rec.end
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
    out["largest_gap_s"] = _f(max((g["t_after"] - g["t_before"] for g in every), default=0.0))
    # the largest ones, in time order (every-k-th drops make thousands of 1-sample gaps)
    out["gaps"] = sorted(sorted(every, key=lambda g: g["t_before"] - g["t_after"])[:GAPS_LISTED],
                         key=lambda g: g["t_before"])
    out["held"] = d.hold
    fe = (out["dropped_by_topic"] or {}).get(TOPIC_FAULT_EVENTS, 0)
    out["fault_events_dropped"] = fe if out["dropped_by_topic"] is not None else None
    out["any"] = bool((out["recorder_dropped"] or 0) > 0 or every)
    out["problems"] = problems
    return out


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
    growth_checked, ratios, growing = g["checked"], {k: _f(v) for k, v in g["ratios"].items()}, \
        {k: _f(v) for k, v in g["growing"].items()}
    nonfinite, over = [], []
    # rule 1 on every recorded sample, not only the grid: a sample whose partner on another
    # topic was dropped is off the grid but still recorded
    for nm, s in _recorded_signals(d).items():
        if not np.all(np.isfinite(s)):
            nonfinite.append(nm)
            continue
        if s.size and np.abs(s).max() >= BOUND_LIMIT:
            over.append(nm)
    end = d.rec.end or {}
    diverged = end.get("complete") == "diverged" or end.get("diverged_at") not in (None, "None",
                                                                                     "")
    ok = not (nonfinite or over or growing or diverged)
    return {"bounded": ok, "rule": BOUNDED_RULE,
            # the simulator's own criterion (summary.py): finite, below the limit, not diverged
            "finite_and_below_limit": not (nonfinite or over or diverged),
            "nonfinite": nonfinite, "over_limit": over, "growing": growing,
            "growth_checked": growth_checked, "growth_ratio": ratios,
            "growth_segment": [_f(t_last_fault), _f(t[-1])], "marked_diverged": bool(diverged),
            "diverged_at": _f(end.get("diverged_at")) if diverged and end.get(
                "diverged_at") not in (None, "None", "") else None}


def theorem_check(d: RunData, rtol: float = THEOREM_RTOL, atol: float = THEOREM_ATOL):
    from hyst_adaptive.core.lyapunov import lyapunov_trace
    sc = d.scenario
    evs = [e for e in d.events if "rho" in e and "u_stuck" in e and "actuator" in e]
    if len(evs) != len(d.events):
        return {"checked": False, "reason": "fault events lack rho/u_stuck", "holds": None}, None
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
        row = {"t_start": t0, "t_end": t1, "W_start": _f(w0), "max_increase": _f(rise),
               "t_of_max_increase": t_rise, "tolerance": _f(tol), "within": bool(rise <= tol)}
        if steps.size:
            idx = np.nonzero(sel)[0]
            # gap steps with both ends in this interval (a gap over a failure time is the
            # jump between two intervals and is not checked at all)
            inside = steps[(steps >= idx[0]) & (steps + 1 <= idx[-1])] if idx.size else steps[:0]
            row["spans_gap"] = bool(inside.size)
            row["gaps"] = int(inside.size)
            row["missing_samples"] = missing_in_gaps(d.t, inside, d.dt)
            row["largest_gap_s"] = _f(np.max(d.t[inside + 1] - d.t[inside])
                                      if inside.size else 0.0)
            row["integral_not_integrated"] = _f(np.sum(skipped[inside]))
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
            "sign_mode": sign.mode, "epsilon": sign.epsilon, "D_bound": _f(tr.D),
            "V_start": _f(tr.V[0]), "V_end": _f(tr.V[-1]), "V_max": _f(tr.V.max()),
            "intervals": intervals, "violations": violations, "note": note}, tr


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
        row["rate_hz_log"] = _f((tc.count - 1) / span_log) if span_log > 0 else None
        row["period_log_s"] = _pct(np.diff(np.sort(lg)) * 1e-9)
        row["log_out_of_order"] = int(np.sum(np.diff(lg) < 0))
        if tc.stamp_ns is None or not np.array_equal(tc.publish_ns, tc.stamp_ns):
            if not np.array_equal(tc.publish_ns, lg):
                row["period_publish_s"] = _pct(np.diff(np.sort(tc.publish_ns)) * 1e-9)
        if tc.stamp_ns is not None and tc.stamp_ns.size:
            st = tc.stamp_ns
            uniq = np.unique(st)
            span = (uniq[-1] - uniq[0]) * 1e-9
            row["rate_hz"] = _f((uniq.size - 1) / span) if span > 0 else None
            row["period_stamp_s"] = _pct(np.diff(uniq) * 1e-9)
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
                row["log_minus_stamp_s"] = _pct(off * 1e-9)
                row["arrival_jitter_s"] = _pct((off - off.min()) * 1e-9)
        topics[name] = row
    return {"dt_nominal": dt, "topics": topics, "latency": latency_report(rec, dt)}


EVENT_TOPICS = {TOPIC_FAULT_EVENTS, "/diagnostics", "/faults/plan", "/stack/start",
                "/links/events"}


def _send_time(tc):
    """Per-message time of publication distinct from the sample stamp: publish_time if the
    recording carries it, else log_time; (None, None) when both equal the sample stamp."""
    if not np.array_equal(tc.publish_ns, tc.stamp_ns):
        return tc.publish_ns, "publish_time"
    if not np.array_equal(tc.log_ns, tc.stamp_ns):
        return tc.log_ns, "log_time"
    return None, None


def latency_report(rec: Recording, dt: float = 0.0) -> dict:
    """state -> command -> output latency (README.md, "Timing").

    * ``matched`` (lockstep-style stamps: the command and the outputs of sample k carry the
      state's stamp t_k): per sample, the difference of the publication times (MCAP
      publish_time, else log_time) of the three messages; needs those to be wall-clock times.
    * ``data_age`` (realtime stack: every node stamps its own tick with the run time and the
      recorder logs the receive time on the same clock): for each command, the age of the newest
      state that had arrived (log_time <= command stamp); for each output, the age of the newest
      command that had arrived; state -> output chains the two.
    """
    need = [TOPIC_STATE, TOPIC_COMMAND]
    acts = sorted(t for t in rec.topics if t.startswith("/actuator_") and t.endswith("/output"))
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
        s2c = diff(TOPIC_STATE, TOPIC_COMMAND)
        c2o = {a: diff(TOPIC_COMMAND, a) for a in acts}
        s2o = {a: diff(TOPIC_STATE, a) for a in acts}
        out = {"available": True, "method": "matched", "basis": basis.pop()}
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
    out["state_to_command"] = dict(_pct(s2c), samples=int(s2c.size))
    for a in acts:
        out[f"command_to_output{a.split('/')[1][len('actuator'):]}"] = _pct(c2o[a])
    out["command_to_output"] = _pct(np.concatenate(list(c2o.values())))
    allso = np.concatenate(list(s2o.values()))
    out["state_to_output"] = dict(_pct(allso), samples=int(allso.size))
    return out


# ----------------------------------------------------------------------------- one run
def analyze_run(d: RunData, band: float = DEFAULT_BAND, window: float | None = None,
                theorem_rtol: float = THEOREM_RTOL, theorem_atol: float = THEOREM_ATOL,
                keep_trace: bool = False) -> dict:
    rec, sc = d.rec, d.scenario
    t = d.t
    # each signal's metrics on its own topic's samples (by stamp): a message dropped on
    # another topic does not remove a sample from them
    tz, zz = d.own[TOPIC_TRACKING_ERROR]
    z1 = zz[:, 0]
    tu, uc = d.own[TOPIC_COMMAND]
    last = M.last_fraction(tz)
    last_u = M.last_fraction(tu)
    end = rec.end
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
        "rms_z1": _f(M.rms(z1, tz)), "iae_z1": _f(M.iae(z1, tz)),
        "ise_z1": _f(M.ise(z1, tz)), "max_abs_z1": _f(M.max_abs(z1)),
        "rms_z1_last25": _f(M.rms(z1[last], tz[last])),
        "iae_z1_last25": _f(M.iae(z1[last], tz[last])),
        "ise_z1_last25": _f(M.ise(z1[last], tz[last])),
        "max_abs_z1_last25": _f(M.max_abs(z1[last])),
        "band": band, "window": window,
        "faults": fault_report(tz, z1, d.events, band, window),
        "tv_uc_per_s": [_f(_tv_per_s(uc[:, i], tu, d.dt)) for i in range(d.m)],
        "tv_uc_per_s_last25": [_f(_tv_per_s(uc[last_u, i], tu[last_u], d.dt))
                               for i in range(d.m)],
        "effort_uc": [_f(M.effort(uc[:, i], tu)) for i in range(d.m)],
        "max_abs_uc": [_f(M.max_abs(uc[:, i])) for i in range(d.m)],
        "max_abs_u": [_f(M.max_abs(d.own[actuator_topic(i + 1)][1][
            :, d.names[actuator_topic(i + 1)].index("u")])) if "u" in d.names[
                actuator_topic(i + 1)] else None for i in range(d.m)],
        "drops": drop_report(d),
    }
    r.update(estimate_report(d))
    bv = bounded_verdict(d)
    th, trace = theorem_check(d, rtol=theorem_rtol, atol=theorem_atol)
    r["bounded"] = bv["bounded"]
    r["theorem_holds"] = th.get("holds")
    r["verdicts"] = {"bounded": bv, "theorem": th}
    r["timing"] = timing_report(rec, d.dt)
    from hyst_adaptive.analysis.links import link_report
    r["links"] = link_report(d)
    if keep_trace:
        r["_trace"] = trace
    return r


def analyze_file(path, band: float = DEFAULT_BAND, window: float | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 theorem_rtol: float = THEOREM_RTOL, theorem_atol: float = THEOREM_ATOL,
                 keep: bool = False):
    """Analyse one recording; returns the run dict (and the RunData if ``keep``)."""
    t0 = time.perf_counter()
    d = load_run(path, progress=progress)
    t1 = time.perf_counter()
    r = analyze_run(d, band=band, window=window, theorem_rtol=theorem_rtol,
                    theorem_atol=theorem_atol, keep_trace=keep)
    r["analysis_wall_s"] = {"read": t1 - t0, "metrics": time.perf_counter() - t1}
    return (r, d) if keep else r
