"""Closed-loop simulation in one process, with exactly the node stack's discretization.

At each sample t_k = k dt (k = 0..N, N = duration/dt):
  1. the reference r_k = (y_r, y_r', ..., y_r^(n)) at t_k and the plant state x_k are sampled;
  2. the controller computes u_c(k) from (x_k, r_k) and its estimates, which it then advances
     over the period by forward Euler of (28);
  3. faults due at t_k take effect; each actuator moves its hysteresis from u_c(k-1) to u_c(k)
     (eq. 2, exact) and outputs u_k = rho v_k + u_stuck (eq. 4);
  4. the plant is integrated from t_k to t_{k+1} with u_k held (RK4, ``substeps`` sub-steps).
The node stack runs the same four steps in four processes; this module is its reference.
"""
from __future__ import annotations

import heapq
import math
import time as _time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hyst_adaptive.core.actuator import HystereticActuator
from hyst_adaptive.core.config import Scenario
from hyst_adaptive.core.controller import ACTIVITY_NAMES, AdaptiveController
from hyst_adaptive.core.delay import DelayCompensation
from hyst_adaptive.core.faultplan import FaultPlan
from hyst_adaptive.core.links import LinkSet, actuator_input, controller_response
from hyst_adaptive.core.plant import StrictFeedbackPlant
from hyst_adaptive.core.reference import Reference
from hyst_adaptive.core.timebase import step_time, time_ns
from hyst_adaptive.core.timing import LoopTiming

__all__ = ["ClosedLoop", "SimResult", "simulate", "DIVERGENCE_LIMIT", "result_bytes"]

#: A state or command beyond this magnitude counts as unbounded and stops the run.
DIVERGENCE_LIMIT = 1e6


@dataclass
class SimResult:
    scenario: Scenario
    t: np.ndarray          # (N+1,)
    x: np.ndarray          # (N+1, n)
    r: np.ndarray          # (N+1, n+1) reference y_r^(0..n)
    z: np.ndarray          # (N+1, n)
    uc: np.ndarray         # (N+1, m)
    u: np.ndarray          # (N+1, m)
    v: np.ndarray          # (N+1, m)
    estimates: np.ndarray  # (N+1, p + m + 3) at each sample, before its update (28)
    alpha: np.ndarray      # (N+1,) final virtual control
    projection: np.ndarray  # (N+1,) bool: b_hat projection active
    estimate_names: list
    #: per-sample adaptation activity, controller.ACTIVITY_NAMES -> (N+1,) bool: for each law
    #: (theta, kappa, D, b) ``<law>_frozen`` (dead zone or stale input), ``<law>_projected``
    #: (its step was clipped onto a bound), ``<law>_sigma`` (leakage active); ``stale``
    adaptation: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    #: link fault start/end and receiver state changes (links.link_*_event), by time
    link_events: list = field(default_factory=list)
    diverged_at: float | None = None
    wall_time: float = 0.0

    @property
    def samples(self) -> int:
        return len(self.t)


class ClosedLoop:
    """The four parts of the loop wired together, advanced one sample at a time."""

    def __init__(self, scenario: Scenario, controller: AdaptiveController | None = None):
        self.scenario = scenario
        self.plant = StrictFeedbackPlant(scenario.plant)
        self.reference = Reference(scenario.reference_expr, scenario.n)
        self.controller = controller or AdaptiveController(scenario)
        self.actuators = [HystereticActuator(a, i + 1) for i, a in enumerate(scenario.actuators)]
        # the same plan (and activation rule: first t_k >= t_f) as the fault injector node
        self.faults = FaultPlan(scenario.m, scenario.simulation.dt, scenario.faults)
        self.x = np.array(scenario.plant.x0, dtype=float)
        self.dt = scenario.simulation.dt
        self.substeps = scenario.simulation.substeps


def result_bytes(scenario: Scenario) -> int:
    """Memory ``simulate`` allocates for its result before the first step: (N + 1) samples of
    t, x (n), r (n + 1), z (n), u_c, u, v (m each), the estimates (p + m + 3), alpha (float64)
    and the projection flag (1 byte). Callers check it against the machine before a run
    (docs/scenarios.md, "simulation")."""
    n, m, p = scenario.n, scenario.m, scenario.p
    per_sample = 8 * (1 + n + (n + 1) + n + 3 * m + (p + m + 3) + 1) + 1
    return (scenario.simulation.steps + 1) * per_sample


def _bounded(x, uc, ctrl) -> bool:
    # abs(nan) < L is False, so this also catches NaN
    return (all(abs(v) < DIVERGENCE_LIMIT for v in x) and all(abs(v) < DIVERGENCE_LIMIT for v in uc)
            and all(abs(v) < DIVERGENCE_LIMIT for v in ctrl.estimates()))


def simulate(scenario: Scenario, progress: Callable[[int, int], None] | None = None,
             progress_every: float = 0.5, timing: LoopTiming | None = None,
             design=None) -> SimResult:
    """Run the scenario to its duration; stops early (``diverged_at``) if anything blows up.

    ``timing`` (core.timing): the loop's ticks and delays, to model the realtime stack (each
    output applied from its arrival, part-way through a period); None or zero delay is the
    lockstep discretization, exactly as the node stack runs in lockstep.
    ``design``: a BacksteppingDesign of the same plant and gains to reuse (its derivation takes
    seconds at n = 4); by default it is derived from the scenario."""
    if timing is not None and not timing.is_lockstep:
        return _simulate_timed(scenario, timing, progress, progress_every, design)
    loop = ClosedLoop(scenario, AdaptiveController(scenario, design) if design is not None
                      else None)
    sim = scenario.simulation
    n, m = scenario.n, scenario.m
    N = sim.steps
    dt = sim.dt
    ctrl, plant, acts, ref = loop.controller, loop.plant, loop.actuators, loop.reference
    q = len(ctrl.estimates())
    T = np.empty(N + 1)
    X = np.empty((N + 1, n))
    R = np.empty((N + 1, n + 1))
    Z = np.empty((N + 1, n))
    UC = np.empty((N + 1, m))
    U = np.empty((N + 1, m))
    V = np.empty((N + 1, m))
    EST = np.empty((N + 1, q))
    ALPHA = np.empty(N + 1)
    PROJ = np.zeros(N + 1, dtype=bool)
    ACT = np.zeros((N + 1, len(ACTIVITY_NAMES)), dtype=bool)
    events = []
    x = list(loop.x)
    diverged = None
    wall0 = _time.perf_counter()
    next_report = wall0 + progress_every
    last = N
    comm = scenario.comm
    # links only where the scenario degrades one: a healthy link delivers every sample at once
    links = LinkSet(comm, m, x, [a.uc0 for a in scenario.actuators]) if comm.faults else None
    uc_sent = None
    for k in range(N + 1):
        t = step_time(k, dt)
        r = ref(t)
        EST[k] = ctrl.estimates()           # theta_hat(t_k) ...: the values the law uses at t_k
        try:
            if links is None:
                s = ctrl.step(x, r, dt)
            else:
                ns = time_ns(t)
                links.faults_at(t)
                links.state_rx.offer(ns, x, ns)
                xv, st, _ = links.state_rx.poll(ns)
                s, uc_sent = controller_response(ctrl, xv, st, r, dt, comm.safe_command)
        except (OverflowError, ZeroDivisionError, ValueError):  # the law itself blew up here
            T[k], X[k], R[k] = t, x, r
            Z[k] = UC[k] = U[k] = V[k] = ALPHA[k] = math.nan
            diverged = t
            last = k
            break
        for e in loop.faults.due_at_step(k):
            acts[e.actuator - 1].fail(e.fault)
            events.append(e.event())
        T[k] = t
        X[k] = x
        R[k] = r
        Z[k] = s.z
        ALPHA[k] = s.alpha
        if links is None:
            UC[k] = s.uc
            for i, a in enumerate(acts):
                U[k, i], V[k, i] = (a.step(s.uc[i]) if math.isfinite(s.uc[i])
                                    else (math.nan, math.nan))
        else:
            UC[k] = uc_sent
            for i, a in enumerate(acts):
                rx = links.command_rx[i]
                rx.offer(ns, (uc_sent[i],), ns)
                (uv,), st, _ = rx.poll(ns)
                uv = actuator_input(uv, st, comm.safe_command[i])
                U[k, i], V[k, i] = a.step(uv) if math.isfinite(uv) else (math.nan, math.nan)
        PROJ[k] = ctrl.projection_active
        ACT[k] = ctrl.activity
        if not _bounded(x, UC[k], ctrl):
            diverged = t
            last = k
            break
        if k < N:
            try:
                x = plant.step(t, x, U[k], dt, loop.substeps)
            except (OverflowError, ZeroDivisionError, ValueError):  # math range/domain: blew up
                diverged = t
                last = k
                break
        if progress is not None and (k & 1023) == 0:
            now = _time.perf_counter()
            if now >= next_report:
                progress(k, N)
                next_report = now + progress_every
    if progress is not None:
        progress(last, N)
    sl = slice(0, last + 1)
    return SimResult(scenario=scenario, t=T[sl], x=X[sl], r=R[sl], z=Z[sl], uc=UC[sl], u=U[sl],
                     v=V[sl], estimates=EST[sl], alpha=ALPHA[sl], projection=PROJ[sl],
                     adaptation={nm: ACT[sl, j] for j, nm in enumerate(ACTIVITY_NAMES)},
                     estimate_names=ctrl.estimate_names(), events=events,
                     link_events=[] if links is None else sorted(
                         links.events + links.state_events(), key=lambda e: e["t"]),
                     diverged_at=diverged,
                     wall_time=_time.perf_counter() - wall0)


def _simulate_timed(scenario: Scenario, timing: LoopTiming, progress, progress_every,
                    design=None) -> SimResult:
    """The twin of the sensor-driven realtime chain (docs/node_stack.md, "Modes and time").

    At each plant tick t_k the state is sampled; the controller computes at once with the
    reference at t_k and advances its estimates over h = t_k - t_{k-1} (at most 10 dt, as the
    realtime controller does); the actuators move; actuator i's output reaches the plant at
    t_k + d_{k,i} and holds from then on (``StrictFeedbackPlant.advance``). A fault takes
    effect from the first tick t_k >= t_f."""
    if scenario.comm.faults:
        raise ValueError("loop timing: the twin models the loop's own timing; a scenario with "
                         "communication.faults is not supported with a loop timing (the "
                         "recorded timing of a realtime run already holds their effect on "
                         "when outputs arrived)")
    loop = ClosedLoop(scenario, AdaptiveController(scenario, design) if design is not None
                      else None)
    sim = scenario.simulation
    n, m, dt = scenario.n, scenario.m, sim.dt
    K = timing.samples(sim.steps, dt)
    ctrl, plant, acts, ref = loop.controller, loop.plant, loop.actuators, loop.reference
    q = len(ctrl.estimates())
    T = np.empty(K)
    X = np.empty((K, n))
    R = np.empty((K, n + 1))
    Z = np.empty((K, n))
    UC = np.empty((K, m))
    U = np.empty((K, m))
    V = np.empty((K, m))
    EST = np.empty((K, q))
    ALPHA = np.empty(K)
    PROJ = np.zeros(K, dtype=bool)
    ACT = np.zeros((K, len(ACTIVITY_NAMES)), dtype=bool)
    events = []
    # the realtime rule (docs/node_stack.md): from the first tick t_k >= t_f itself, not from the
    # grid time t_f rounds up to (recorded ticks are off the grid)
    pending = sorted(FaultPlan(m, dt, scenario.faults, grid=False).entries,
                     key=lambda e: e.fault.time)
    x = list(loop.x)
    u_plant = [a.v0 for a in scenario.actuators]     # resting outputs until the first arrives
    arrivals: list = []                     # heap of (arrival time, seq, actuator, u, sample t)
    # as the realtime controller: the law (plain at d = 0) behind the delay-aware options
    comp = DelayCompensation(scenario, ctrl, ref)
    # the plant's first tick, as the realtime controller sees it on /plant/inputs: from the
    # next tick on an output not yet arrived is late
    comp.loop.tick(timing.tick(0, dt))
    seq = 0
    diverged = None
    last = K - 1
    wall0 = _time.perf_counter()
    next_report = wall0 + progress_every
    t_prev = None
    for k in range(K):
        t = timing.tick(k, dt)
        h = dt if t_prev is None else min(t - t_prev, 10 * dt)
        EST[k] = ctrl.estimates()           # the values the law uses at t_k
        try:
            s, _uc, r, z = comp.response(x, t, h, "fresh", ())   # at the state predicted for t + d
        except (OverflowError, ZeroDivisionError, ValueError):
            r = ref(t)
            T[k], X[k], R[k] = t, x, r
            Z[k] = UC[k] = U[k] = V[k] = ALPHA[k] = math.nan
            diverged, last = t, k
            break
        while pending and pending[0].due_by(t):
            e = pending.pop(0)
            acts[e.actuator - 1].fail(e.fault)
            ev = e.event()
            ev.update(t=t, step=k)
            events.append(ev)
        T[k], X[k], R[k], Z[k], ALPHA[k] = t, x, r, z, s.alpha
        UC[k] = s.uc
        for i, a in enumerate(acts):
            U[k, i], V[k, i] = (a.step(s.uc[i]) if math.isfinite(s.uc[i])
                                else (math.nan, math.nan))
            d = timing.delay_of(k, i)
            if math.isfinite(d):
                heapq.heappush(arrivals, (t + d, seq, i, U[k, i], t))
                seq += 1
        PROJ[k] = ctrl.projection_active
        ACT[k] = ctrl.activity
        if not _bounded(x, UC[k], ctrl):
            diverged, last = t, k
            break
        if k < K - 1:
            t_next = timing.tick(k + 1, dt)
            changes = []
            while arrivals and arrivals[0][0] <= t_next:
                ta, _, i, ui, ts = heapq.heappop(arrivals)
                changes.append((ta, i, ui))
                comp.loop.observe(i, ts, ta)    # the plant's report of it (/plant/inputs)
            comp.loop.tick(t_next)
            try:
                x, u_plant = plant.advance(t, t_next, x, u_plant, changes,
                                           max_step=dt / loop.substeps)
            except (OverflowError, ZeroDivisionError, ValueError):
                diverged, last = t, k
                break
        t_prev = t
        if progress is not None and (k & 1023) == 0:
            now = _time.perf_counter()
            if now >= next_report:
                progress(k, K - 1)
                next_report = now + progress_every
    if progress is not None:
        progress(last, K - 1)
    sl = slice(0, last + 1)
    return SimResult(scenario=scenario, t=T[sl], x=X[sl], r=R[sl], z=Z[sl], uc=UC[sl], u=U[sl],
                     v=V[sl], estimates=EST[sl], alpha=ALPHA[sl], projection=PROJ[sl],
                     adaptation={nm: ACT[sl, j] for j, nm in enumerate(ACTIVITY_NAMES)},
                     estimate_names=ctrl.estimate_names(), events=events, link_events=[],
                     diverged_at=diverged, wall_time=_time.perf_counter() - wall0)
