"""One run's signals, from a recording or from ``simulate``, on the controller's sample grid.

``load_run(path)`` reads a recording (record.reader) and aligns its topics (``RunData``);
``RunData.from_simulation(result)`` holds a ``simulate`` result the same way, so that every
verdict and metric is computed by the same code whichever way the run was made.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from hyst_adaptive.record import (TOPIC_ADAPTATION, TOPIC_COMMAND, TOPIC_ESTIMATES, TOPIC_STATE,
                                  TOPIC_TRACKING_ERROR, Recording, RecordingError,
                                  actuator_topic, read_recording, required_topics)

__all__ = ["GAP_FACTOR", "RunData", "gap_steps", "missing_in_gaps", "load_run"]

#: a step of a topic's stamps longer than GAP_FACTOR x dt is a gap (samples missing: recorder
#: drops, missed ticks); realtime jitter stays well below half a period
GAP_FACTOR = 1.5


class RunData:
    """The signals of one recording on the controller's sample grid (see ``alignment``)."""

    def __init__(self, rec: Recording):
        from hyst_adaptive.core.config import ConfigError, Scenario
        self.rec = rec
        self.meta = rec.metadata
        #: the end record (None: the file has none), and the run's diverged time if marked
        self.end = rec.end
        try:
            self.scenario = Scenario.from_dict(rec.scenario_dict)
        except ConfigError as exc:
            raise RecordingError(f"{rec.path}: the scenario in the metadata is invalid: {exc}"
                                 ) from None
        sc = self.scenario
        self.n, self.m, self.p = sc.n, sc.m, sc.p
        rec.require(required_topics(self.m))
        try:
            self.dt = float(self.meta.get("dt", sc.simulation.dt))
        except (TypeError, ValueError):
            raise RecordingError(f"{rec.path}: the metadata's dt is not a number: "
                                 f"{self.meta.get('dt')!r}") from None
        if str(self.meta.get("format_version")) == "1" and not getattr(rec, "_v1_read", False):
            rec.topics[TOPIC_ESTIMATES] = _estimates_v1(rec[TOPIC_ESTIMATES], sc)
            rec._v1_read = True             # once per Recording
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
        self.t = common * 1e-9               # run time (the reader moved absolute stamps)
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
        self.t_last_controller = max(float(grids[tp][0][-1]) * 1e-9
                                     for tp in series[:3])
        self.t_first_controller = min(float(grids[tp][0][0]) * 1e-9
                                      for tp in series[:3])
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
        self.link_events = list(rec.link_events)
        self.recorded = self._recorded_signals()
        #: the update laws' activity on the grid, name -> bool array (the latest flags at or
        #: before each grid stamp); None for recordings without /controller/adaptation
        self.adaptation = None
        ta = rec.topics.get(TOPIC_ADAPTATION)
        if ta is not None and ta.count:
            st, idx = np.unique(ta.stamp_ns, return_index=True)
            pos = np.clip(np.searchsorted(st, common, side="right") - 1, 0, st.size - 1)
            vals = ta.values[idx[pos]] > 0.5
            self.adaptation = {nm: vals[:, j] for j, nm in enumerate(ta.names)}

    def _recorded_signals(self) -> dict:
        """Every recorded sample of x, z, u_c, u, v and the estimates, by signal name (the
        names of the grid signals): a sample whose partner on another topic was dropped is off
        the grid but still recorded."""
        out = {}
        rec = self.rec
        for topic, prefix in ((TOPIC_STATE, "x"), (TOPIC_TRACKING_ERROR, "z"),
                              (TOPIC_COMMAND, "uc")):
            vals = rec[topic].values
            for i in range(vals.shape[1]):
                out[f"{prefix}{i + 1}"] = vals[:, i]
        for i in range(1, self.m + 1):
            tc = rec[actuator_topic(i)]
            for nm in ("u", "v"):
                out[f"{nm}{i}"] = tc.column(nm) if nm in tc.names else np.full(1, np.nan)
        vals = rec[TOPIC_ESTIMATES].values
        for j, nm in enumerate(self.estimate_names):
            out[nm] = vals[:, j]
        return out

    def tracking_error(self):
        """(y - y_r on the grid, its name): x1 - y_r from the state and the reference where both
        are known (what the plant really did, also while a link held the controller's input),
        else the controller's z1."""
        yr = getattr(self, "y_r", None)
        if yr is None and self.rec is not None:
            from hyst_adaptive.analysis.links import true_tracking_error
            e = true_tracking_error(self)
            if e is not None:
                return e, "x1 - y_r"
        if yr is not None:
            return self.x[:, 0] - yr, "x1 - y_r"
        return self.z[:, 0], "z1"

    @classmethod
    def from_simulation(cls, res) -> "RunData":
        """A ``simulate`` result (core ``SimResult``) as a run: every signal on its own grid,
        nothing missing; the end record is what ``write_simulation`` would write."""
        d = cls.__new__(cls)
        sc = res.scenario
        d.rec = None
        d.meta = {"source": "simulate", "mode": "simulate", "dt": str(sc.simulation.dt)}
        d.end = {"complete": "true" if res.diverged_at is None else "diverged",
                 "diverged_at": res.diverged_at, "samples": res.samples}
        d.scenario = sc
        d.n, d.m, d.p = sc.n, sc.m, sc.p
        d.dt = sc.simulation.dt
        d.t = np.asarray(res.t, dtype=float)
        d.stamp_ns = np.round(d.t * 1e9).astype(np.int64)
        d.z, d.x, d.uc, d.est = res.z, res.x, res.uc, res.estimates
        d.u, d.v = res.u, res.v
        d.z1 = d.z[:, 0]
        d.estimate_names = list(res.estimate_names)
        outputs = {actuator_topic(i + 1): np.column_stack([res.u[:, i], res.v[:, i]])
                   for i in range(d.m)}
        d.values = {TOPIC_TRACKING_ERROR: d.z, TOPIC_STATE: d.x, TOPIC_COMMAND: d.uc,
                    TOPIC_ESTIMATES: d.est, **outputs}
        d.own = {topic: (d.t, vals) for topic, vals in d.values.items()}
        d.alignment = {topic: "exact" for topic in d.values}
        d.hold = {}
        d.gap_steps = np.zeros(0, dtype=np.int64)
        d.t_last_controller, d.t_first_controller = float(d.t[-1]), float(d.t[0])
        from hyst_adaptive.record import signal_names
        names = signal_names(d.n, d.m, d.p)
        d.names = {topic: names[topic] for topic in d.values}
        d.events = sorted(res.events, key=lambda e: e["t"])
        d.link_events = sorted(res.link_events, key=lambda e: e["t"])
        d.adaptation = ({nm: np.asarray(v, dtype=bool) for nm, v in res.adaptation.items()}
                        if getattr(res, "adaptation", None) else None)
        d.y_r = np.asarray(res.r, dtype=float)[:, 0]
        d.recorded = {}
        for prefix, arr in (("x", d.x), ("z", d.z), ("uc", d.uc), ("u", d.u), ("v", d.v)):
            for i in range(arr.shape[1]):
                d.recorded[f"{prefix}{i + 1}"] = arr[:, i]
        for j, nm in enumerate(d.estimate_names):
            d.recorded[nm] = d.est[:, j]
        return d


def _estimates_v1(tc, scenario):
    """Format 1 stamped at t_k the estimates after that sample's update, theta_hat(t_k+1):
    shifted back one sample, each stamp holds the values the law used there, the first one the
    scenario's initial estimates (exact where no estimate message was dropped; a drop shifts
    only the samples after it by one more period)."""
    import dataclasses
    c = scenario.controller
    first = [*c.theta_hat0, *c.kappa_hat0, c.D_hat0, c.b_hat0]
    if tc.values is None or tc.count == 0 or len(first) != tc.values.shape[1]:
        return tc
    order = np.argsort(tc.stamp_ns, kind="stable")
    vals = np.empty_like(tc.values)
    vals[order[0]] = first
    vals[order[1:]] = tc.values[order[:-1]]
    return dataclasses.replace(tc, values=vals)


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
