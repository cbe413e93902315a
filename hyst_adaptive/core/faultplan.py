"""The fault plan of a run: every accepted actuator failure, when it takes effect, its repair.

One typed plan serves ``simulate``, the fault injector and the actuators, so the rule for when a
fault takes effect exists once (``activation_step``): at the first sample t_k = k dt with
t_k >= t_f, the failure time of eq. (4). Validation is the paper's (``failure.check_faults``:
Remark 2, an actuator fails at most once; Assumption 1, at most m - 1 total failures) over the
faults in force. Repairs are a test-rig action outside the paper's model (Remark 2 says an
actuator never returns to normal): a repaired entry stays in the plan with its repair step, and
the actuator may fail again.

In lockstep the injector releases samples to the actuators in blocks; ``horizon`` is the last
sample released, so a fault requested for "now" lands at ``horizon + 1`` on every node.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable

from hyst_adaptive.core.failure import Fault, FaultError, check_faults
from hyst_adaptive.core.timebase import step_time

__all__ = ["ACTIVATION_TOLERANCE", "activation_step", "PlanEntry", "FaultPlan"]

#: a failure time within this of a sample counts as that sample (t_k = k dt in floats)
ACTIVATION_TOLERANCE = 1e-9


def activation_step(t: float, dt: float) -> int:
    """The first sample k with t_k >= t (within ACTIVATION_TOLERANCE): where a fault at t_f = t
    takes effect."""
    eps = ACTIVATION_TOLERANCE
    k = max(0, int(math.ceil((t - eps) / dt)))
    while k > 0 and step_time(k - 1, dt) >= t - eps:
        k -= 1
    while step_time(k, dt) < t - eps:
        k += 1
    return k


@dataclass(frozen=True)
class PlanEntry:
    """One accepted failure. ``step`` is its activation sample; ``time`` when it takes effect
    (the sample time t_step on the lockstep grid, the requested t_f in real time)."""

    fault: Fault
    step: int
    time: float
    requested_time: float
    repaired_step: int | None = None
    repaired_time: float | None = None

    @property
    def actuator(self) -> int:
        return self.fault.actuator

    @property
    def kind(self) -> str:
        return self.fault.kind

    @property
    def rho(self) -> float:
        return self.fault.rho

    @property
    def u_stuck(self) -> float:
        return self.fault.u_stuck

    @property
    def source(self) -> str:
        return self.fault.source

    @property
    def repaired(self) -> bool:
        return self.repaired_step is not None

    def active_at_step(self, k: int) -> bool:
        return self.step <= k and (self.repaired_step is None or self.repaired_step > k)

    def due_by(self, t: float) -> bool:
        """Has the failure taken effect by run time t (a tick at t applies it)? On the grid
        t_k this is the activation rule: k >= ``step``."""
        return self.time <= t + ACTIVATION_TOLERANCE

    def active_at_time(self, t: float) -> bool:
        return self.due_by(t) and (self.repaired_time is None
                                   or self.repaired_time > t + ACTIVATION_TOLERANCE)

    def event(self) -> dict:
        """The /faults/events record of this failure taking effect (recording format)."""
        f = self.fault
        return {"t": self.time, "step": self.step, "actuator": f.actuator, "kind": f.kind,
                "value": f.value, "rho": f.rho, "u_stuck": f.u_stuck, "source": f.source,
                "requested_time": self.requested_time}

    def repair_event(self) -> dict:
        """The /faults/events record of its repair (kind ``repair``: back to rho = 1)."""
        return {"t": self.repaired_time, "step": self.repaired_step,
                "actuator": self.actuator, "kind": "repair", "value": 1.0, "rho": 1.0,
                "u_stuck": 0.0, "source": "service", "requested_time": self.repaired_time}


class FaultPlan:
    """The accepted failures of one run, in acceptance order.

    ``grid=True`` (simulate, lockstep): an entry takes effect at the sample time of its
    activation step; ``grid=False`` (realtime): at the requested time itself.
    """

    def __init__(self, m: int, dt: float, schedule: Iterable[Fault] = (), *, grid: bool = True,
                 horizon: int = -1):
        self.m = m
        self.dt = dt
        self.grid = grid
        self.entries: list[PlanEntry] = []
        #: lockstep release horizon: the last sample released to the actuators
        self.horizon = horizon
        #: bumped on every change, so a receiver can tell plans apart
        self.generation = 0
        for f in schedule:
            self.request(f, field="faults")

    # ------------------------------------------------------------------ queries
    @property
    def in_force(self) -> list[Fault]:
        """The failures accepted and not repaired (what the paper's rules apply to)."""
        return [e.fault for e in self.entries if not e.repaired]

    def active(self, actuator: int, *, step: int | None = None,
               time: float | None = None) -> PlanEntry | None:
        """The entry in force for ``actuator`` at sample ``step`` (or run time ``time``)."""
        found = None
        for e in self.entries:
            if e.actuator != actuator:
                continue
            if (e.active_at_step(step) if step is not None else e.active_at_time(time)):
                found = e
        return found

    def due_at_step(self, k: int) -> list[PlanEntry]:
        """Entries whose failure takes effect at sample k, in acceptance order."""
        return [e for e in self.entries if e.step == k]

    def events_up_to(self, k: int) -> int:
        """How many /faults/events a run up to sample k publishes (failures and repairs)."""
        return (sum(1 for e in self.entries if e.step <= k)
                + sum(1 for e in self.entries if e.repaired_step is not None
                      and e.repaired_step <= k))

    def health(self) -> list[dict]:
        rows = []
        for i in range(1, self.m + 1):
            f = next((f for f in self.in_force if f.actuator == i), None)
            rows.append({"actuator": i, "state": "normal" if f is None else f.kind,
                         "rho": 1.0 if f is None else f.rho,
                         "u_stuck": 0.0 if f is None else f.u_stuck,
                         "time": None if f is None else f.time,
                         "source": None if f is None else f.source})
        return rows

    # ------------------------------------------------------------------ changes
    def check(self, faults: Iterable[Fault], field: str = "fault request") -> None:
        """Raise FaultError unless ``faults`` may join the faults in force (changes nothing)."""
        check_faults(self.in_force + list(faults), self.m, field=field)

    def request(self, fault: Fault, now: float | None = None, requested: float | None = None,
                field: str = "fault request") -> PlanEntry:
        """Accept ``fault`` or raise FaultError and change nothing. A fault asked for before
        ``now`` takes effect at ``now``; ``requested`` is the time asked for (default: the
        fault's own)."""
        req = fault.time if requested is None else float(requested)
        if now is not None and fault.time < now:
            fault = replace(fault, time=float(now))
        self.check([fault], field=field)
        k = activation_step(fault.time, self.dt)
        e = PlanEntry(fault=fault, step=k, time=step_time(k, self.dt) if self.grid
                      else fault.time, requested_time=req)
        self.entries.append(e)
        self.generation += 1
        return e

    def repair(self, actuator: int, now: float) -> PlanEntry:
        """Test rig: actuator back to normal from ``now`` (its failure must be in force)."""
        for idx, e in enumerate(self.entries):
            if e.actuator == actuator and not e.repaired:
                k = activation_step(now, self.dt)
                done = replace(e, repaired_step=k, repaired_time=step_time(k, self.dt)
                               if self.grid else float(now))
                self.entries[idx] = done
                self.generation += 1
                return done
        raise FaultError(f"actuator {actuator} is normal: nothing to repair")

    def release(self, horizon: int) -> None:
        """Lockstep: samples up to ``horizon`` are released to the actuators."""
        if horizon != self.horizon:
            self.horizon = horizon
            self.generation += 1
